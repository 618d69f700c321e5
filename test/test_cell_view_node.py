"""calibration_service's markers and robot_description over ROS, decoded and checked against the core."""

import time

import numpy as np
import pytest
from bags import ros_joint_state as joint_set_msg
from cells import simulated
from geometry_msgs.msg import PointStamped
from oracles import urdf_chain
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from dual_psd_calib.core.geometry import distance_to_line, perpendicular_basis, unit
from dual_psd_calib.core.identification import IdentificationConfig, identify
from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.nodes.common import LATCHED, LATEST

NAMES = [f"joint_{i}" for i in range(1, 7)]


def _pts(m):
    return np.array([[p.x, p.y, p.z] for p in m.points])


def _by_key(msg):
    return {(m.ns, m.id): m for m in msg.markers if m.action == Marker.ADD}


def test_markers_and_robot_description(ros, tmp_path, cell):
    t_start = time.monotonic()
    data = simulated(cell, 5).joint_sets
    config = IdentificationConfig(station_offsets_m=(0.18, 0.26))     # the service below: separation_m 0.08
    expected = identify(cell.model, data, config)
    assert expected.ok

    pub = ros.node.create_publisher(JointState, "/calibration/joint_sets", LATCHED)
    for j, (q, label) in enumerate(zip(data.q_rad, data.placements)):
        pub.publish(joint_set_msg(q, label, 1_700_000_000_000_000_000 + j * 10_000_000))
    joints = ros.node.create_publisher(JointState, "/joint_states", qos_profile_sensor_data)   # best effort
    spot1 = ros.node.create_publisher(PointStamped, "/psd1/spot", qos_profile_sensor_data)
    spot2 = ros.node.create_publisher(PointStamped, "/psd2/spot", qos_profile_sensor_data)
    markers, descriptions = [], []
    ros.node.create_subscription(MarkerArray, "/calibration/markers", markers.append, LATEST)
    ros.node.create_subscription(String, "/robot_description", descriptions.append, LATEST)

    ros.procs.start("calibration_service", "-p", f"output_dir:={tmp_path / 'out'}", "-p", "base_frame:=cell_base",
                    "-p", "separation_m:=0.08")
    q_now = data.q_rad[-1] + 0.01
    order = [3, 1, 0, 5, 4, 2]                                             # any name order, extra joints
    msg = JointState(name=[NAMES[i] for i in order] + ["gripper"], position=[*map(float, q_now[order]), 0.3])
    s1 = PointStamped()
    s1.point.x, s1.point.y = 1e-3, -2e-3
    s2 = PointStamped()
    s2.point.x = s2.point.y = float("nan")                                 # no spot on PSD2

    def beam_now_seen():
        joints.publish(msg)
        spot1.publish(s1)
        spot2.publish(s2)
        return markers and (("beam_now", 0) in _by_key(markers[-1]))
    assert ros.spin_until(beam_now_seen, 15), ros.procs.log("calibration_service")

    # Before identification: the nominal arm, the nominal beam now, every joint set's nominal beam.
    assert ros.spin_until(lambda: descriptions, 5)
    assert "nominal geometry" in descriptions[-1].data
    got = _by_key(markers[-1])
    assert all(m.header.frame_id == "cell_base" for m in got.values())
    o, d = beam(cell.model, q_now)
    seg = _pts(got[("beam_now", 0)])
    assert np.allclose(seg[0], o, atol=1e-9) and np.allclose(unit(seg[1] - seg[0]), d, atol=1e-9)
    assert ("beam_now", 1) not in got and not any(k[0] == "fitted_lines" for k in got)
    # The latched joint sets may come after the first joint states: the beams are drawn once they are there.
    def all_beams():
        m = _by_key(markers[-1]).get(("joint_set_beams", 0))
        return m is not None and len(m.points) == 2 * len(data)
    assert ros.spin_until(all_beams, 10)

    r = ros.call(ros.node.create_client(Trigger, "/calibration/identify"), Trigger.Request())
    assert r.success, r.message
    assert ros.spin_until(lambda: "calibrated geometry" in descriptions[-1].data, 10)
    assert ros.spin_until(lambda: ("residuals", 0) in _by_key(markers[-1]), 10)
    joints.publish(msg)
    spot1.publish(s1)
    ros.spin_until(lambda: False, 0.5)
    got = _by_key(markers[-1])

    # The calibrated beam now and the recorded beams: kinematics.beam with the identified offsets.
    o, d = beam(cell.model, q_now, expected.offsets_rad, expected.mount)
    seg = _pts(got[("beam_now", 1)])
    assert np.allclose(seg[0], o, atol=1e-9) and np.allclose(unit(seg[1] - seg[0]), d, atol=1e-9)
    segs = _pts(got[("joint_set_beams", 0)]).reshape(-1, 2, 3)
    o, d = beam(cell.model, data.q_rad, expected.offsets_rad, expected.mount)
    assert np.allclose(segs[:, 0], o, atol=1e-9) and np.allclose(unit(segs[:, 1] - segs[:, 0]), d, atol=1e-9)

    # Each placement's fitted line: the identification's line, in the order of first appearance.
    for k, label in enumerate(data.placement_labels):
        a, u = expected.lines[label]
        seg = _pts(got[("fitted_lines", k)])
        assert distance_to_line(seg, a, u).max() < 1e-9 and abs(unit(seg[1] - seg[0]) @ unit(u)) > 1 - 1e-12
        assert got[("labels", k)].text == label
        # PSD1's square: centred on the line at its first station, normal to it, 10 mm a side.
        sq = _pts(got[("device", 2 * k)])
        assert np.allclose(sq[:4].mean(axis=0), a, atol=1e-9)
        assert np.abs((sq - a) @ unit(u)).max() < 1e-9
        assert np.allclose(np.linalg.norm(np.diff(sq, axis=0), axis=1), 0.01, atol=1e-9)
        # PSD2's, unfolded: the separation further along the line.
        assert np.allclose(_pts(got[("device", 2 * k + 1)])[:4].mean(axis=0), a + 0.08 * unit(u), atol=1e-9)

    # Residual arrows, two per joint set, 1000x: their lengths are the identification's residuals.
    n = len(data)
    arrows = np.array([_pts(got[("residuals", i)]) for i in range(2 * n)]).reshape(n, 2, 2, 3)
    lengths = np.linalg.norm(arrows[:, :, 1] - arrows[:, :, 0], axis=-1) / 1000.0
    want = np.linalg.norm(expected.residuals_m.reshape(n, 2, 2), axis=-1)
    assert want.max() > 1e-6                          # noisy data: arrows to see
    assert np.allclose(lengths, want, rtol=1e-6, atol=1e-12)
    # ... each starting on its placement's line.
    for j, label in enumerate(data.placements):
        a, u = expected.lines[label]
        assert distance_to_line(arrows[j, :, 0], a, u).max() < 1e-9

    # The PSD1 spot (1, -2) mm in the square of the last placement; PSD2's NaN spot is not drawn.
    spots = _pts(got[("spots", 0)])
    a, u = expected.lines[data.placements[-1]]
    assert spots.shape == (1, 3)
    assert np.allclose(perpendicular_basis(unit(u)).T @ (spots[0] - a), [1e-3, -2e-3], atol=1e-9)

    # robot_description: FK through the URDF is the calibrated model's.
    poses = urdf_chain(descriptions[-1].data, q_now)
    o, d = beam(cell.model, q_now, expected.offsets_rad, expected.mount)
    assert np.allclose(poses["laser"][:3, 3], o, atol=1e-9) and np.allclose(poses["laser"][:3, 0], d, atol=1e-9)

    # The kinematics YAML and the whole URDF (what robot_description carries) beside the result YAML.
    out = tmp_path / "out"
    assert len(list(out.glob("calibration_*_kinematics.yaml"))) == 1
    assert [p.read_text() for p in out.glob("calibration_*_robot.urdf")] == [descriptions[-1].data]
    codes = ros.procs.stop_all()
    assert codes == {"calibration_service": 0}, ros.procs.log("calibration_service")
    assert time.monotonic() - t_start < 60


@pytest.fixture(autouse=True)
def _need_urdfdom():
    pytest.importorskip("urdf_parser_py.urdf", reason="urdfdom-py (requirements-dev.txt) is not installed")


def test_rviz_config_is_installed_and_shows_what_is_published():
    """config/*.rviz goes to share/ (setup.py) and names the topics and namespaces the service publishes."""
    from pathlib import Path

    import yaml

    from dual_psd_calib.nodes import markers

    root = Path(__file__).resolve().parent.parent
    assert 'glob("config/*.rviz")' in (root / "setup.py").read_text()
    doc = yaml.safe_load((root / "config" / "dual_psd_calib.rviz").read_text())
    displays = {d["Class"]: d for d in doc["Visualization Manager"]["Displays"]}
    assert {"rviz_default_plugins/RobotModel", "rviz_default_plugins/TF",
            "rviz_default_plugins/MarkerArray"} <= set(displays)
    assert displays["rviz_default_plugins/RobotModel"]["Description Topic"]["Value"] == "/" + markers.ROBOT_DESCRIPTION
    shown = displays["rviz_default_plugins/MarkerArray"]
    assert shown["Topic"]["Value"] == "/" + markers.MARKERS
    assert shown["Topic"]["Durability Policy"] == "Transient Local"
    assert set(shown["Namespaces"]) == {v for k, v in vars(markers).items() if k.startswith("NS_")}


def test_stream_remaps_reach_the_side_node(ros, tmp_path):
    """The streams are read by _calibration_service_view: a global remap moves its subscription too."""
    ros.procs.start("calibration_service", "-p", f"output_dir:={tmp_path / 'out'}",
                    "-r", "joint_states:=/arm/joint_states")

    def subscribed():
        try:
            topics = dict(ros.node.get_subscriber_names_and_types_by_node("_calibration_service_view", "/"))
        except Exception:  # noqa: BLE001 - the node is not up yet
            return False
        return "/arm/joint_states" in topics and "/psd1/spot" in topics and "/joint_states" not in topics
    assert ros.spin_until(subscribed, 15), ros.procs.log("calibration_service")
    assert ros.procs.stop_all() == {"calibration_service": 0}, ros.procs.log("calibration_service")
