"""io.urdf: the whole arm's URDF and kinematics YAML, read back by urdfdom-py / check_urdf / xacro, give the
model's FK."""

import dataclasses
import shutil
import subprocess

import numpy as np
import pytest
import yaml
from cells import simulated
from oracles import urdf_chain
from scipy.spatial.transform import Rotation

from dual_psd_calib.core.kinematics import beam, fk, frames
from dual_psd_calib.core.model import LaserMount
from dual_psd_calib.io.urdf import kinematics_yaml, robot_urdf

urdf_mod = pytest.importorskip("urdf_parser_py.urdf", reason="urdfdom-py (requirements-dev.txt) is not installed")

DELTA = np.radians([0.0, 1.2, 0.8, -1.4, -0.6, -1.0])
MOUNT = LaserMount.from_params(b1=0.01, b2=-0.02, oy_m=0.004, oz_m=-0.003)


def dh_errors(model, rng):
    """The model off by DH errors of a few mm / tenths of a degree (what a full-model result corrects)."""
    return dataclasses.replace(model, a_m=model.a_m + rng.normal(0, 2e-3, 6), d_m=model.d_m + rng.normal(0, 2e-3, 6),
                               alpha_rad=model.alpha_rad + rng.normal(0, 3e-3, 6),
                               theta_home_rad=model.theta_home_rad + rng.normal(0, 3e-3, 6))


def full_model_fields(model, rng):
    """DH errors plus zero_offsets_rad and beta_rad (the full model scope's)."""
    return dataclasses.replace(dh_errors(model, rng), zero_offsets_rad=rng.normal(0, 0.01, 6),
                               beta_rad=np.r_[0.0, rng.normal(0, 2e-3), 0.0, 0.0, 0.0, 0.0])


CASES = ["nominal", "offsets", "offsets_and_mount", "dh_errors", "full_model"]


def geometry(case, model, rng):
    """(calibrated model or None, delta, mount) of each case."""
    if case == "nominal":
        return None, None, None
    if case == "offsets":
        return None, DELTA, None
    if case == "offsets_and_mount":
        return None, DELTA, MOUNT
    if case == "dh_errors":
        return dh_errors(model, rng), DELTA, MOUNT
    return dataclasses.replace(full_model_fields(model, rng), laser=MOUNT), None, None


@pytest.mark.parametrize("case", CASES)
def test_fk_through_the_urdf_is_the_models(model, rng, case):
    calibrated, delta, mount = geometry(case, model, rng)
    m = model if calibrated is None else calibrated
    text = robot_urdf(model, calibrated, delta, mount)
    robot = urdf_mod.URDF.from_xml_string(text.encode())
    assert robot.get_root() == "base_link"
    assert {"base_link", "base", "flange", "tool0", "laser"} <= {link.name for link in robot.links}
    revolute = [j for j in robot.joints if j.type == "revolute"]
    assert [j.name for j in revolute] == list(model.joint_names)
    for i, j in enumerate(revolute):
        assert j.limit.lower == pytest.approx(model.lower_rad[i], abs=1e-12)
        assert j.limit.upper == pytest.approx(model.upper_rad[i], abs=1e-12)
        assert j.limit.velocity == pytest.approx(model.max_velocity_rad_s[i], abs=1e-12)
        # The calibration is all in the origins: every axis is the nominal (ROS-Industrial's) x, y or z.
        assert np.allclose(j.axis, ROS_INDUSTRIAL_IRB120[j.name][1], atol=1e-12), (j.name, j.axis)
    for q in np.vstack([np.zeros(6), rng.uniform(model.lower_rad, model.upper_rad, (25, 6))]):
        P = urdf_chain(text, q)
        T = fk(m, q, delta)
        assert np.allclose(P["tool0"], T, atol=1e-9)
        # REP-199: flange X and tool0 Z both out of the flange, at the same point.
        assert np.allclose(P["flange"][:3, 3], T[:3, 3], atol=1e-9)
        assert np.allclose(P["flange"][:3, 0], T[:3, 2], atol=1e-9)
        assert np.allclose(P["base"], np.eye(4))
        o, d = beam(m, q, delta, mount)
        assert np.allclose(P["laser"][:3, 3], o, atol=1e-9) and np.allclose(P["laser"][:3, 0], d, atol=1e-9)
        # Each link moves with its DH frame (a mesh stays on it) and turns about its joint's axis.
        F = frames(m, q, delta)
        for i in range(1, 7):
            rel = np.linalg.solve(F[i], P[f"link_{i}"])
            link = urdf_chain(text, np.zeros(6))[f"link_{i}"]
            assert np.allclose(rel, np.linalg.solve(frames(m, np.zeros(6), delta)[i], link), atol=1e-9)
            assert np.linalg.norm(np.cross(P[f"link_{i}"][:3, 3] - F[i - 1][:3, 3], F[i - 1][:3, 2])) < 1e-9


# ROS-Industrial's abb_irb120_support/urdf/irb120_3_58_macro.xacro (github.com/ros-industrial/abb): every joint's
# origin (rpy 0 0 0 except tool0's) and axis. Its joint_6 origin is 0.072 m; the paper's d6 (our model) is 0.075 m.
ROS_INDUSTRIAL_IRB120 = {
    "joint_1": ((0, 0, 0), (0, 0, 1)), "joint_2": ((0, 0, 0.29), (0, 1, 0)), "joint_3": ((0, 0, 0.27), (0, 1, 0)),
    "joint_4": ((0, 0, 0.07), (1, 0, 0)), "joint_5": ((0.302, 0, 0), (0, 1, 0)), "joint_6": ((0.072, 0, 0), (1, 0, 0)),
    "base_link-base": ((0, 0, 0), None), "joint_6-flange": ((0, 0, 0), None), "link_6-tool0": ((0, 0, 0), None),
}


def test_nominal_urdf_is_ros_industrials_irb120(model):
    """Same links, joints, origins and axes as ROS-Industrial's IRB120 (its meshes would sit on our links)."""
    robot = urdf_mod.URDF.from_xml_string(robot_urdf(model).encode())
    joints = robot.joint_map
    assert set(ROS_INDUSTRIAL_IRB120) <= set(joints)
    for name, (xyz, axis) in ROS_INDUSTRIAL_IRB120.items():
        want = np.array(xyz, dtype=float)
        if name == "joint_6":
            want[0] = model.d_m[5]
        assert np.allclose(joints[name].origin.xyz, want, atol=1e-12), name
        if name != "link_6-tool0":
            assert np.allclose(joints[name].origin.rpy, 0, atol=1e-12), name
        if axis is not None:
            assert np.allclose(joints[name].axis, axis, atol=1e-12), name
    assert np.allclose(joints["link_6-tool0"].origin.rpy, [0, np.pi / 2, 0], atol=1e-12)
    assert (joints["link_6-tool0"].parent, joints["joint_6-flange"].parent) == ("flange", "link_6")


def test_nominal_links_are_base_aligned_at_zero(model):
    """ROS-Industrial's layout: at zero readings every nominal link frame is aligned with base_link."""
    P = urdf_chain(robot_urdf(model), np.zeros(6))
    for name in ("link_1", "link_2", "link_3", "link_4", "link_5", "link_6", "flange"):
        assert np.allclose(P[name][:3, :3], np.eye(3), atol=1e-12), name
    # tool0 = flange * rpy(0, 90 deg, 0), as in ROS-Industrial's ABB support packages.
    assert np.allclose(np.linalg.solve(P["flange"], P["tool0"])[:3, :3],
                       Rotation.from_euler("xyz", [0, np.pi / 2, 0]).as_matrix(), atol=1e-12)


@pytest.mark.skipif(shutil.which("check_urdf") is None, reason="check_urdf (Debian liburdfdom-tools) is not installed")
@pytest.mark.parametrize("case", CASES)
def test_check_urdf_accepts_it(model, rng, tmp_path, case):
    path = tmp_path / "arm.urdf"
    path.write_text(robot_urdf(model, *geometry(case, model, rng)))
    r = subprocess.run(["check_urdf", str(path)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "robot name is: ABB_IRB120" in r.stdout and "root Link: base_link has 2 child(ren)" in r.stdout


@pytest.mark.parametrize("case", CASES)
def test_kinematics_yaml_gives_the_same_chain(model, rng, case):
    calibrated, delta, mount = geometry(case, model, rng)
    doc = yaml.safe_load(kinematics_yaml(model, calibrated, delta, mount))["kinematics"]
    assert doc.pop("hash").startswith("calib_")
    m = model if calibrated is None else calibrated
    for q in rng.uniform(-2, 2, (10, 6)):
        poses = {"base_link": np.eye(4)}
        qmap = dict(zip(model.joint_names, q))
        for name, j in doc.items():          # chain order
            M = np.eye(4)
            M[:3, :3] = Rotation.from_euler("xyz", [j["roll"], j["pitch"], j["yaw"]]).as_matrix()
            M[:3, 3] = [j["x"], j["y"], j["z"]]
            if "axis" in j:
                R = np.eye(4)
                R[:3, :3] = Rotation.from_rotvec(np.asarray(j["axis"]) * qmap[name]).as_matrix()
                M = M @ R
            poses[j["child"]] = poses[j["parent"]] @ M
        assert np.allclose(poses["tool0"], fk(m, q, delta), atol=1e-9)


def test_xacro_reads_the_kinematics_yaml(model, tmp_path):
    """The README's xacro pattern: a user's xacro puts the YAML's values into its joint origins."""
    xacro = pytest.importorskip("xacro")
    kin = tmp_path / "kin.yaml"
    kin.write_text(kinematics_yaml(model, None, DELTA, MOUNT))
    src = tmp_path / "arm.urdf.xacro"
    src.write_text(f"""<?xml version="1.0"?>
<robot xmlns:xacro="http://www.ros.org/wiki/xacro" name="arm">
  <xacro:property name="kin" value="${{xacro.load_yaml('{kin}')['kinematics']}}"/>
  <link name="link_1"/><link name="link_2"/>
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <xacro:property name="j" value="${{kin['joint_2']}}"/>
    <origin xyz="${{j['x']}} ${{j['y']}} ${{j['z']}}" rpy="${{j['roll']}} ${{j['pitch']}} ${{j['yaw']}}"/>
    <axis xyz="${{' '.join(str(v) for v in j['axis'])}}"/>
    <limit lower="-1" upper="1" effort="0" velocity="1"/>
  </joint>
</robot>
""")
    doc = xacro.process_file(str(src))
    robot = urdf_mod.URDF.from_xml_string(doc.toxml().encode())
    j = robot.joint_map["joint_2"]
    ref = urdf_mod.URDF.from_xml_string(robot_urdf(model, None, DELTA, MOUNT).encode()).joint_map["joint_2"]
    assert np.allclose(j.origin.xyz, ref.origin.xyz, atol=1e-12)
    assert np.allclose(j.origin.rpy, ref.origin.rpy, atol=1e-12)
    assert np.allclose(j.axis, ref.axis, atol=1e-12)


def test_identify_writes_kinematics_yaml_and_robot_urdf_never_over_a_file(tmp_path, cell, capsys):
    from dual_psd_calib.cli.main import main
    from dual_psd_calib.core.identification import IdentificationConfig, identify
    from dual_psd_calib.io.bag import write_joint_sets

    data = simulated(cell, 3).joint_sets
    bag = write_joint_sets(tmp_path / "bag", data)
    kin, urdf = tmp_path / "kin.yaml", tmp_path / "arm.urdf"
    assert main(["identify", str(bag), "--estimate-mount", "--kinematics-yaml", str(kin),
                 "--robot-urdf", str(urdf)]) == 0
    res = identify(cell.model, data, IdentificationConfig(parameters=("delta_2", "delta_3", "delta_4", "delta_5",
                                                                      "delta_6", "b2", "oy", "oz")))
    q = data.q_rad[0]
    P = urdf_chain(urdf.read_text(), q)
    o, d = beam(cell.model, q, res.offsets_rad, res.mount)
    assert np.allclose(P["laser"][:3, 3], o, atol=1e-9) and np.allclose(P["laser"][:3, 0], d, atol=1e-9)
    doc = yaml.safe_load(kin.read_text())["kinematics"]
    ref = urdf_mod.URDF.from_xml_string(urdf.read_text().encode()).joint_map["joint_3"]
    assert np.allclose([doc["joint_3"][k] for k in ("x", "y", "z")], ref.origin.xyz, atol=1e-12)
    before = kin.read_bytes()
    capsys.readouterr()
    assert main(["identify", str(bag), "--kinematics-yaml", str(kin)]) == 2          # never overwritten
    assert "exists already" in capsys.readouterr().err and kin.read_bytes() == before


@pytest.mark.parametrize("case", CASES)
def test_roboticstoolbox_urdf_loader_agrees(model, rng, tmp_path, case):
    """A second, independent URDF reader: Robotics Toolbox's loader and its own fkine.

    (Its loader takes an axis other than +-x, +-y, +-z wrongly: it turns the joint frame by 1 rad about it;
    ours are principal, so it can read every case.)"""
    rtb = pytest.importorskip("roboticstoolbox")
    calibrated, delta, mount = geometry(case, model, rng)
    m = model if calibrated is None else calibrated
    path = tmp_path / "arm.urdf"
    path.write_text(robot_urdf(model, calibrated, delta, mount))
    robot = rtb.Robot.URDF(str(path))
    assert robot.n == 6
    for q in rng.uniform(-2, 2, (10, 6)):
        assert np.allclose(robot.fkine(q, end="tool0").A, fk(m, q, delta), atol=1e-9)
        o, d = beam(m, q, delta, mount)
        L = robot.fkine(q, end="laser").A
        assert np.allclose(L[:3, 3], o, atol=1e-9) and np.allclose(L[:3, 0], d, atol=1e-9)
