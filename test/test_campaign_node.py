"""The aimer's campaign over ROS on a cell it did not come with: an operator's placement at joint 6 = -175 deg,
best-effort sensor publishers, bad joint states on the wire, an unreachable design point, a cancel."""

import json
import time

import numpy as np
from cells import cell_around_pose
from rostest import wait_aimer_hears_its_streams

STRICT = "0.05"          # sim_robot's max_command_step_rad: the aimer at velocity_scale 0.2 leads by <= 0.025 rad


def _graph(ros, cell_path, tmp_path, *, relay: bool, design=None, extra_aimer=()):
    """sim_robot (strict) + psd_driver + recorder + aimer on the cell; optionally behind a best-effort relay."""
    sim_remap = ["-r", "joint_states:=raw/joint_states"] if relay else []
    psd_remap = ["-r", "psd1/spot:=raw/psd1/spot", "-r", "psd2/spot:=raw/psd2/spot"] if relay else []
    ros.procs.start("sim_robot", "-p", f"cell_file:={cell_path}", "-p", "max_acceleration_rad_s2:=60.0",
                    "-p", f"max_command_step_rad:={STRICT}", *sim_remap)
    ros.procs.start("psd_driver", "-p", f"cell_file:={cell_path}", "-p", "rate_hz:=250.0", *psd_remap)
    # Behind the test process's relay the streams arrive a hop later (and later still on a loaded machine).
    ages = ["-p", "joint_states_max_age_s:=1.0", "-p", "spot_max_age_s:=1.0"] if relay else []
    ros.procs.start("recorder", "-p", f"output_dir:={tmp_path / 'bags'}", "-p", "still_tolerance_rad:=4e-5",
                    "-p", "settle_window_s:=0.2", *ages)
    # The recorder judges the newest settle window it has heard: behind the relay, on a loaded machine, that
    # can still be from before the aimer's last servo correction ([off_centre] once at load 7). Longer still
    # before asking, the relay has caught up.
    settle = "0.6" if relay else "0.22"
    args = ["-p", "spot_samples:=5", "-p", f"record_settle_s:={settle}", "-p", "drift_limit_m:=0.002",
            "-p", "max_iterations:=20", "-p", "velocity_scale:=0.2", "-p", "acceleration_scale:=1.0",
            *extra_aimer]
    if design is not None:
        args += ["-p", f"design_s_m:={list(design[0])}", "-p", f"design_phi_rad:={list(design[1])}"]
    ros.procs.start("aimer", *args)


def _best_effort_relay(ros):
    """Republish the drivers' raw topics with SensorDataQoS (best effort), as most sensor drivers publish."""
    from geometry_msgs.msg import PointStamped
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    n = ros.node
    pubs = {t: n.create_publisher(c, t, qos_profile_sensor_data)
            for t, c in (("/joint_states", JointState), ("/psd1/spot", PointStamped), ("/psd2/spot", PointStamped))}
    for t, c in (("/joint_states", JointState), ("/psd1/spot", PointStamped), ("/psd2/spot", PointStamped)):
        n.create_subscription(c, "/raw" + t, pubs[t].publish, 50)
    return pubs


def _listen(ros):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    seen = {"progress": [], "diag": {}, "sets": [], "campaign": None}
    latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node.create_subscription(String, "/aimer/progress", lambda m: seen["progress"].append(m.data), 50)
    ros.node.create_subscription(String, "/aimer/campaign", lambda m: seen.update(campaign=json.loads(m.data)),
                                 latched)
    ros.node.create_subscription(JointState, "/calibration/joint_sets", lambda m: seen["sets"].append(m), latched)

    from geometry_msgs.msg import PointStamped
    seen["spot"] = False
    from rclpy.qos import qos_profile_sensor_data  # hears best-effort and reliable publishers
    ros.node.create_subscription(PointStamped, "/psd2/spot",
                                 lambda m: seen.update(spot=seen["spot"] or bool(np.isfinite(m.point.x))),
                                 qos_profile_sensor_data)

    def diag(msg):
        for st in msg.status:
            seen["diag"][st.name] = (st.level, st.message, {v.key: v.value for v in st.values})
    ros.node.create_subscription(DiagnosticArray, "/diagnostics", diag, 50)
    return seen


def _hears_streams(seen) -> bool:
    """The recorder's status is OK: it warns while it has no joint_states/spots or they are stale."""
    st = seen["diag"].get("recorder: recording")
    return st is not None and st[0] in (b"\x00", 0)


def test_campaign_across_joint_6_half_turn_with_best_effort_sensors_and_an_unreachable_point(ros, cell, tmp_path):
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    q_near = np.radians([10.0, 5.0, 20.0, 0.0, 60.0, -175.0])
    design = ((-0.05, 0.0, 0.05, -0.4), (-0.6, 0.0, 0.6))        # s = -0.4 m runs into a joint limit
    c = cell_around_pose(tmp_path, cell, q_near, design=design)
    _graph(ros, c.path, tmp_path, relay=True, design=design)
    _best_effort_relay(ros)
    seen = _listen(ros)
    # A broken publisher on /joint_states: 6 names, 5 positions. The aimer must drop these, not die.
    bad = ros.node.create_publisher(JointState, "/joint_states", 10)
    ros.node.create_timer(0.1, lambda: bad.publish(JointState(name=list(c.model.joint_names),
                                                              position=[0.1] * 5)))
    run = ros.node.create_client(Trigger, "/aimer/run_campaign")
    assert ros.spin_until(lambda: seen["spot"], 60.0)           # discovery done, the beam on the device
    wait_aimer_hears_its_streams(ros)
    # The recorder hears the relay too (its diagnostics no longer say no_data/stale), as an operator
    # would check before a campaign; on a loaded machine its discovery of the relay can take seconds.
    assert ros.spin_until(lambda: _hears_streams(seen), 60.0), seen["diag"].get("recorder: recording")
    res = ros.call(run, Trigger.Request(), 240.0)
    assert res.success, res.message
    assert "9 of 12 poses recorded, 3 skipped" in res.message, res.message
    assert res.message.count("s = -0.400 m") == 3
    assert len(seen["sets"]) == 9
    q6 = np.degrees([m.position[5] for m in seen["sets"]])
    assert q6.min() < -180.0 < q6.max(), q6                       # joint 6 went past -180 deg and back
    assert sum("skipped" in m for m in seen["progress"]) == 3
    ros.spin_until(lambda: seen["campaign"] is not None and seen["campaign"]["runs"]
                   and seen["campaign"]["runs"][-1].get("total") == 12, 5.0)
    run_doc = seen["campaign"]["runs"][-1]
    assert len(run_doc["recorded"]) == 9 and [p["s_m"] for p in run_doc["skipped"]] == [-0.4] * 3
    assert all(p["reason"] for p in run_doc["skipped"])
    # The strict driver never saw a set point too far from the arm; the aimer's steps stayed within one period.
    ros.spin_until(lambda: "sim_robot: robot" in seen["diag"] and "aimer: servo" in seen["diag"], 5.0)
    time.sleep(1.1)
    ros.spin_until(lambda: False, 1.2)
    sim = seen["diag"]["sim_robot: robot"][2]
    aim = seen["diag"]["aimer: servo"][2]
    assert sim["commands too far from the arm"] == "0", sim
    v_limit = 0.2 * float(np.max(c.model.max_velocity_rad_s)) / 250.0
    assert 0 < float(aim["largest_command_step_rad"]) <= v_limit * (1 + 1e-6), aim
    assert int(aim["joint_states_dropped"]) > 10
    # The campaign's poses and outcome as values of their own (what dual-psd-calib watch reads).
    assert (aim["poses_recorded"], aim["poses_skipped"], aim["poses_total"]) == ("9", "3", "12"), aim
    assert aim["state"] == "idle" and aim["last"] == res.message, aim
    assert ros.procs.procs[3][1].poll() is None                   # the aimer is alive
    assert "5 positions for 6 joint names; dropped" in ros.procs.log("aimer")


def test_cancel_mid_campaign_keeps_what_was_recorded_and_services_answer_meanwhile(ros, cell, tmp_path):
    from std_srvs.srv import Trigger
    c = cell_around_pose(tmp_path, cell, np.radians([10.0, 5.0, 20.0, 0.0, 60.0, 40.0]),
                         design=((-0.05, 0.0, 0.05), (-0.6, 0.0, 0.6)))
    _graph(ros, c.path, tmp_path, relay=False)
    seen = _listen(ros)
    check = ros.node.create_client(Trigger, "/aimer/check_campaign")
    run = ros.node.create_client(Trigger, "/aimer/run_campaign")
    cancel = ros.node.create_client(Trigger, "/aimer/cancel")
    res = ros.call(cancel, Trigger.Request(), 30.0)
    assert not res.success and res.message.startswith("[idle]")
    assert ros.spin_until(lambda: seen["spot"], 60.0)
    wait_aimer_hears_its_streams(ros)
    assert run.wait_for_service(timeout_sec=30.0)
    fut = run.call_async(Trigger.Request())
    assert ros.spin_until(lambda: len(seen["sets"]) >= 2, 120.0), seen["progress"]
    # While the campaign runs: check_campaign, a second run (refused: busy) and cancel all answer.
    t0 = time.monotonic()
    busy = ros.call(run, Trigger.Request(), 10.0)
    assert not busy.success and busy.message.startswith("[busy]")
    chk = ros.call(check, Trigger.Request(), 10.0)
    assert "design points reachable" in chk.message
    res = ros.call(cancel, Trigger.Request(), 10.0)
    assert res.success, res.message
    assert time.monotonic() - t0 < 10.0
    n_at_cancel = len(seen["sets"])
    assert ros.spin_until(fut.done, 30.0)
    out = fut.result()
    assert not out.success and out.message.startswith("[cancelled]"), out.message
    ros.spin_until(lambda: False, 1.0)
    assert n_at_cancel <= len(seen["sets"]) <= n_at_cancel + 1 < 9          # it stopped within one pose
    assert f"{len(seen['sets'])} of 9 poses recorded" in out.message
    # What was recorded stays: in the bag, as acknowledged (read once the recorder has closed it).
    from dual_psd_calib.io.bag import read_joint_sets
    ros.procs.stop(next(p for n, p, _ in ros.procs.procs if n == "recorder"))
    bag = next((tmp_path / "bags").glob("calib_*"))
    assert len(read_joint_sets(bag).q_rad) == len(seen["sets"])


def test_params_file_applies_under_a_namespace_and_unknown_names_are_warned(ros, tmp_path):
    """The packaged params files are keyed /**/<node>: they apply to a namespaced node; a misspelt name is told."""
    from pathlib import Path

    import yaml
    from rcl_interfaces.srv import GetParameters
    raw = yaml.safe_load((Path(__file__).resolve().parent.parent / "config" / "aimer.params.yaml").read_text())
    (key,) = raw
    assert key == "/**/aimer"
    raw[key]["ros__parameters"]["velocity_scale"] = 0.3
    raw[key]["ros__parameters"]["velocity_scal"] = 0.5               # a typo
    params = tmp_path / "aimer.yaml"
    params.write_text(yaml.safe_dump(raw))
    ros.procs.start("aimer", "--params-file", str(params), "-r", "__ns:=/cell1")
    get = ros.node.create_client(GetParameters, "/cell1/aimer/get_parameters")
    res = ros.call(get, GetParameters.Request(names=["velocity_scale", "command_rate_hz"]), 30.0)
    assert [v.double_value for v in res.values] == [0.3, 250.0]
    assert ros.spin_until(lambda: "velocity_scal' is not one of this node's" in ros.procs.log("aimer"), 10.0)
    assert ros.procs.log("aimer").count("is not one of this node's") == 1


def test_abb_ros2_params_file_is_known_to_every_node_it_names(ros, tmp_path):
    """config/abb_ros2.params.yaml: every name in it is a parameter of its node (no 'not one of' warning)."""
    from pathlib import Path

    import yaml
    path = Path(__file__).resolve().parent.parent / "config" / "abb_ros2.params.yaml"
    raw = yaml.safe_load(path.read_text())
    assert set(raw) == {"/**/aimer", "/**/recorder", "/**/psd_driver"}
    assert raw["/**/aimer"]["ros__parameters"]["position_command_topic"] == \
        "forward_command_controller_position/commands"
    for key in raw:
        node = key.split("/")[-1]
        extra = ["-p", f"output_dir:={tmp_path / 'bags'}"] if node == "recorder" else []
        ros.procs.start(node, "--params-file", str(path), *extra, "-r", "__ns:=/irb120")
    for key in raw:
        node = key.split("/")[-1]
        assert ros.spin_until(lambda: "[INFO]" in ros.procs.log(node), 30.0), ros.procs.log(node)
        assert "is not one of this node's" not in ros.procs.log(node), ros.procs.log(node)
    # The aimer publishes where abb_ros2's forward controller listens, under the namespace.
    assert ros.spin_until(
        lambda: ros.node.count_publishers("/irb120/forward_command_controller_position/commands") == 1, 15.0)
    assert ros.node.count_publishers("/irb120/forward_position_controller/commands") == 0


def test_trajectory_interface_times_its_points_from_the_limits(ros, cell):
    """command_interface trajectory: /aimer/aim through sim_robot's trajectory interface; every point's
    time_from_start keeps every joint within velocity_scale x its rated speed."""
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory
    ros.procs.start("sim_robot", "-p", "command_interface:=trajectory", "-p", "max_acceleration_rad_s2:=60.0")
    ros.procs.start("psd_driver", "-p", "rate_hz:=250.0")
    ros.procs.start("aimer", "-p", "command_interface:=trajectory", "-p", "velocity_scale:=0.2",
                    "-p", "acceleration_scale:=1.0")
    seen = _listen(ros)
    trajs = []
    ros.node.create_subscription(JointTrajectory, "/joint_trajectory_controller/joint_trajectory", trajs.append, 100)
    assert ros.spin_until(lambda: seen["spot"], 60.0)
    wait_aimer_hears_its_streams(ros)
    res = ros.call(ros.node.create_client(Trigger, "/aimer/aim"), Trigger.Request(), 120.0)
    assert res.success, res.message
    assert len(trajs) >= 5                                      # the 4 probing moves, then the servo steps
    v_lim = 0.2 * cell.model.max_velocity_rad_s
    for tr in trajs:
        assert list(tr.joint_names) == list(cell.model.joint_names)
        t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in tr.points])
        q = np.array([p.positions for p in tr.points])
        assert np.all(np.diff(t) > 0) and t[0] > 0
        if len(q) > 1:
            assert np.all(np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None] <= v_lim * (1 + 1e-3))


def _jog(ros, q_goal, velocity_scale=0.2):
    """Stream set points to q_goal as an operator's jog would (sim_robot is strict), and wait until still there."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from dual_psd_calib.core.model import load_model
    from dual_psd_calib.core.motion import CommandStreamer, JointMove, MotionLimits
    state = {"q": None, "qd": None}

    def on(m):
        state.update(q=np.array(m.position), qd=np.array(m.velocity))
    sub = ros.node.create_subscription(JointState, "/joint_states", on, 10)
    cmd = ros.node.create_publisher(Float64MultiArray, "/forward_position_controller/commands", 10)
    assert ros.spin_until(lambda: state["q"] is not None, 10.0)
    limits = MotionLimits.from_model(load_model(), velocity_scale, 1.0)
    streamer = CommandStreamer(JointMove.plan(state["q"], q_goal, limits), limits, 1.0 / 250)
    hold = 2
    while not streamer.done or hold:
        hold -= streamer.done
        cmd.publish(Float64MultiArray(data=[float(v) for v in streamer.next(state["q"])]))
        t = time.monotonic() + 1.0 / 250
        ros.spin_until(lambda: time.monotonic() >= t, 1.0, step=0.002)
    assert ros.spin_until(lambda: np.max(np.abs(state["q"] - q_goal)) < 2e-4 and np.max(np.abs(state["qd"])) < 1e-3,
                          60.0)
    ros.node.destroy_subscription(sub)
    ros.node.destroy_publisher(cmd)


def _counts(message):
    """(moves, probes, servo iterations, predicted moves) from run_campaign's answer."""
    import re
    m = re.search(r"\((\d+) moves, (\d+) probe, (\d+) servo iterations, (\d+) predicted moves", message)
    assert m, message
    return tuple(int(v) for v in m.groups())


def test_two_placements_over_ros_take_at_most_3_moves_per_pose_after_the_first_probe(ros, cell, tmp_path):
    """The packaged cell's first two placements, one run_campaign each (sim_robot strict, ringing down 0.2 s
    after each stop): after the first placement's probing, at most 3 moves per recorded pose, counted by the
    aimer's answers and cross-checked with its per-pose progress and the campaign record in the bag's metadata."""
    from rcl_interfaces.msg import Parameter as ParamMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from std_srvs.srv import Trigger
    _graph(ros, cell.path, tmp_path, relay=False)
    seen = _listen(ros)
    run = ros.node.create_client(Trigger, "/aimer/run_campaign")
    assert ros.spin_until(lambda: seen["spot"], 60.0)
    answers = []
    for k, pl in enumerate(cell.placements[:2]):
        if k:
            req = SetParameters.Request(parameters=[ParamMsg(name="placement", value=ParameterValue(
                type=ParameterType.PARAMETER_STRING, string_value=pl.label))])
            assert ros.call(ros.node.create_client(SetParameters, "/psd_driver/set_parameters"), req,
                            10.0).results[0].successful
            assert ros.call(ros.node.create_client(Trigger, "/recorder/next_placement"), Trigger.Request(),
                            10.0).success
            _jog(ros, cell.start_pose(pl, near=np.array(seen["sets"][-1].position)))
        wait_aimer_hears_its_streams(ros)
        res = ros.call(run, Trigger.Request(), 300.0)
        assert res.success and "9 of 9 poses recorded" in res.message, res.message
        answers.append(_counts(res.message))
    (m1, p1, i1, pr1), (m2, p2, i2, pr2) = answers
    assert p1 == 1 and p2 <= 1                                   # at most one probe per placement
    assert (m1 - 4 * p1 + m2) / 18 <= 3.0, answers               # a probe by deviations is 4 moves
    assert pr1 >= 6 and pr2 == 8, answers                        # the second placement: every move predicted
    assert len(seen["sets"]) == 18
    # The per-pose progress counts the same moves (the last pose's count is the answer's).
    posed = [m for m in seen["progress"] if " recorded (" in m]
    assert len(posed) == 18
    import re
    so_far = [int(re.search(r"; (\d+) moves", m).group(1)) for m in posed]
    assert so_far[8] == m1 and so_far[17] == m2 and all(b >= a for a, b in zip(so_far[9:], so_far[10:]))
    ros.spin_until(lambda: seen["campaign"] is not None and len(seen["campaign"]["runs"]) == 2
                   and "moves" in seen["campaign"]["runs"][-1], 5.0)
    runs = seen["campaign"]["runs"]
    assert [r["moves"] for r in runs] == [m1, m2] and [r["servo_iterations"] for r in runs] == [i1, i2]
    assert all(r["motion_s"] > 0 for r in runs)
