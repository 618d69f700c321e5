"""sim_robot over real rclpy: commands in, joint states and diagnostics out, clean shutdown."""

import time

import numpy as np
import pytest
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from feeds import DEEP, SimClock
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from dual_psd_calib.nodes import common

NAMES = [f"joint_{i}" for i in range(1, 7)]
EXACT = ("-p", "rate_hz:=200.0", "-p", "encoder_noise_rad:=0.0", "-p", "encoder_bias_rad:=0.0")


class Latest:
    """Keeps the last message of a topic and counts them."""

    def __init__(self, ros, msg_type, topic, qos=common.STREAM):
        self.msg, self.count = None, 0
        self.sub = ros.node.create_subscription(msg_type, topic, self._cb, qos)

    def _cb(self, msg):
        self.msg, self.count = msg, self.count + 1

    def position(self, names=NAMES):
        idx = [list(self.msg.name).index(n) for n in names]
        return np.array(self.msg.position)[idx]


def start(ros, *args):
    p = ros.procs.start("sim_robot", *args)
    states = Latest(ros, JointState, common.JOINT_STATES)
    assert ros.spin_until(lambda: states.count > 0 or p.poll() is not None, 8.0), "no joint_states"
    assert p.poll() is None, ros.procs.log("sim_robot")
    return p, states


def at_rest_at(states, goal):
    return lambda: (np.abs(states.position() - goal).max() <= 1e-9
                    and np.abs(np.array(states.msg.velocity)).max() == 0.0)


def send_until(ros, pub, msg, pred, timeout=5.0, resend_s=0.5):
    """Publish msg once the node subscribes, again every resend_s until pred() holds (a lost first message)."""
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0, 5.0), "sim_robot did not subscribe"
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pub.publish(msg)
        if ros.spin_until(pred, min(resend_s, end - time.monotonic())):
            return True
    return bool(pred())


def test_position_command_converges_exactly(ros, cell):
    p, states = start(ros, *EXACT)
    # starts at rest at the start pose of the cell's first placement
    assert states.position() == pytest.approx(cell.start_pose(cell.placements[0]), abs=1e-12)
    truth = Latest(ros, JointState, common.SIM_TRUE_JOINT_STATES)
    assert ros.spin_until(lambda: truth.count > 0, 3.0), "no sim/true_joint_states"
    assert list(states.msg.name) == NAMES
    assert len(states.msg.velocity) == 6
    start_q = states.position()
    target = start_q + np.array([0.05, -0.04, 0.03, 0.1, -0.1, 0.2])
    pub = ros.node.create_publisher(Float64MultiArray, common.POSITION_COMMANDS, common.STREAM)
    assert send_until(ros, pub, Float64MultiArray(data=target.tolist()), at_rest_at(states, target), 6.0), \
        f"readings {states.position()} did not reach {target}"
    assert ros.spin_until(lambda: np.abs(truth.position() - target).max() <= 1e-9, 1.0)
    assert ros.procs.stop(p) == 0
    assert "Traceback" not in ros.procs.log("sim_robot")


def test_malformed_command_ignored_and_diagnosed(ros):
    p, states = start(ros, *EXACT)
    diags = []
    ros.node.create_subscription(DiagnosticArray, common.DIAGNOSTICS,
                                 lambda m: diags.extend(s for s in m.status if s.name.startswith("sim_robot")), 10)
    before = states.position()
    pub = ros.node.create_publisher(Float64MultiArray, common.POSITION_COMMANDS, common.STREAM)

    def warned():
        return any(s.level == DiagnosticStatus.WARN for s in diags)

    assert send_until(ros, pub, Float64MultiArray(data=[0.3] * 5), warned, 4.0), \
        "no WARN diagnostics after a malformed command"
    ros.spin_until(lambda: False, 0.3)
    assert np.abs(states.position() - before).max() == 0.0
    warn = next(s for s in diags if s.level == DiagnosticStatus.WARN)
    values = {kv.key: kv.value for kv in warn.values}
    assert int(values["commands rejected"]) >= 1
    assert int(values["commands received"]) >= int(values["commands rejected"])
    assert values["moving"] == "False"
    assert float(values["publish rate achieved [Hz]"]) > 20.0   # 200 requested; loose under load
    assert "rejected" in warn.message
    assert "command ignored" in ros.procs.log("sim_robot")
    # a target beyond the joint limits is clamped, counted and warned about
    far = before.copy()
    far[1] = 5.0                                           # joint 2: +-110 deg
    diags.clear()
    assert send_until(ros, pub, Float64MultiArray(data=far.tolist()),
                      lambda: any(int({kv.key: kv.value for kv in s.values}["commands clamped"]) >= 1
                                  and s.level == DiagnosticStatus.WARN for s in diags), 4.0)
    assert ros.spin_until(lambda: states.position()[1] > 1.5, 3.0)
    assert "clamped" in ros.procs.log("sim_robot")


def test_trajectory_interface_by_name(ros):
    p, states = start(ros, *EXACT, "-p", "command_interface:=trajectory")
    q0 = states.position()
    goal = q0 + np.array([0.02, 0.03, -0.02, 0.05, 0.04, -0.06])
    order = NAMES[::-1]                                    # any order: matched by name
    pub = ros.node.create_publisher(JointTrajectory, common.TRAJECTORY_COMMANDS, common.STREAM)
    msg = JointTrajectory(joint_names=order)
    for t, frac in ((0.2, 0.5), (0.4, 1.0)):
        q = q0 + frac * (goal - q0)
        msg.points.append(JointTrajectoryPoint(positions=[float(q[NAMES.index(n)]) for n in order],
                                               time_from_start=Duration(sec=0, nanosec=int(t * 1e9))))
    # resent (restarting the trajectory) only if it was lost: it takes 0.4 s
    assert send_until(ros, pub, msg, at_rest_at(states, goal), 6.0, resend_s=2.0), \
        f"readings {states.position()} did not reach {goal}"
    # unknown joint names are ignored
    bad = JointTrajectory(joint_names=["a", "b", "c", "d", "e", "f"],
                          points=[JointTrajectoryPoint(positions=[0.0] * 6, time_from_start=Duration(sec=1))])
    for _ in range(5):
        pub.publish(bad)
        ros.spin_until(lambda: False, 0.05)
    assert np.abs(states.position() - goal).max() <= 1e-9
    assert ros.procs.stop(p) == 0


def test_empty_trajectory_stops_the_arm_only_when_it_names_the_joints(ros):
    """ros2_control: an empty trajectory means stop and hold; one naming other joints is refused."""
    p, states = start(ros, *EXACT, "-p", "command_interface:=trajectory")
    q0 = states.position()
    goal = q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    pub = ros.node.create_publisher(JointTrajectory, common.TRAJECTORY_COMMANDS, common.STREAM)
    slow = JointTrajectory(joint_names=NAMES, points=[JointTrajectoryPoint(positions=goal.tolist(),
                                                                           time_from_start=Duration(sec=30))])
    assert send_until(ros, pub, slow, lambda: abs(states.position()[0] - q0[0]) > 1e-3, 5.0)
    for names in (NAMES[:5] + ["gripper"], NAMES[:5] + [NAMES[0]]):
        pub.publish(JointTrajectory(joint_names=names))
    was = states.position()[0]
    assert ros.spin_until(lambda: states.position()[0] > was + 1e-3, 5.0), "the refused stops stopped the arm"
    assert "command ignored: joint names" in ros.procs.log("sim_robot")        # (then throttled)
    assert send_until(ros, pub, JointTrajectory(joint_names=NAMES[::-1]),
                      lambda: np.abs(np.array(states.msg.velocity)).max() == 0.0, 5.0)
    assert states.position()[0] < goal[0] - 0.1                          # stopped on the way
    assert ros.procs.stop(p) == 0


def test_noisy_readings_and_truth(ros):
    p, states = start(ros, "-p", "encoder_noise_rad:=1e-4", "-p", "seed:=3")
    truth = Latest(ros, JointState, common.SIM_TRUE_JOINT_STATES)
    readings, truths = [], []

    def collect():
        if states.msg is not None and truth.msg is not None:
            readings.append(states.position())
            truths.append(truth.position())
        return len(readings) >= 60

    assert ros.spin_until(collect, 5.0)
    r, t = np.array(readings), np.array(truths)
    assert np.ptp(t, axis=0).max() == 0.0                  # the arm stands still
    assert 2e-5 < np.std(r - t) < 5e-4                     # the readings are noisy
    assert ros.procs.stop(p) == 0


def test_sigint_exits_zero_and_bad_parameter_exits_two(ros):
    p, states = start(ros, "-p", "initial_positions:=[0.1, -0.2, 0.3, 0.0, 0.5, 0.0]", "-p", "rate_hz:=100.0")
    assert states.position() == pytest.approx([0.1, -0.2, 0.3, 0.0, 0.5, 0.0], abs=2e-4)
    assert ros.procs.stop(p) == 0
    log = ros.procs.log("sim_robot")
    assert "Traceback" not in log and "initial_positions" in log
    bad = ros.procs.start("sim_robot", "-p", "initial_placement:=nowhere", name="bad")
    assert bad.wait(10) == 2
    assert "no placement 'nowhere'" in ros.procs.log("bad")
    assert "Traceback" not in ros.procs.log("bad")


@pytest.mark.parametrize("arg", ["rate_hz:=200", "velocity_scale:=2.0"])
def test_bad_parameter_types_one_line(ros, arg):
    bad = ros.procs.start("sim_robot", "-p", arg, name="bad")
    assert bad.wait(10) == 2
    log = ros.procs.log("bad")
    assert "fatal" in log and "Traceback" not in log


def test_strict_mode_rejects_a_set_point_too_far_from_the_arm(ros, cell):
    """max_command_step_rad > 0, like a real driver: a step command is rejected (ERROR), a near one taken."""
    p, states = start(ros, *EXACT, "-p", "max_command_step_rad:=0.01")
    diag = Latest(ros, DiagnosticArray, "/diagnostics", 10)
    assert ros.spin_until(lambda: states.msg is not None, 5.0)
    q0 = states.position()
    pub = ros.node.create_publisher(Float64MultiArray, common.POSITION_COMMANDS, 10)
    far = q0 + np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.05]
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0, 5.0)
    pub.publish(Float64MultiArray(data=far.tolist()))

    def robot_status():
        if diag.msg is None:
            return None
        return next((s for s in diag.msg.status if s.name == "sim_robot: robot"), None)

    assert ros.spin_until(lambda: robot_status() is not None and robot_status().level == DiagnosticStatus.ERROR, 5.0)
    values = {v.key: v.value for v in robot_status().values}
    assert values["commands too far from the arm"] == "1"
    assert np.abs(states.position() - q0).max() < 1e-12                 # the arm did not move
    near = q0 + np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.005]
    assert send_until(ros, pub, Float64MultiArray(data=near.tolist()), at_rest_at(states, near))
    assert "over max_command_step_rad" in ros.procs.log("sim_robot")


def _move_time_s(distance_rad, v_max, a_max):
    """The time of the fastest rest-to-rest move under a speed and an acceleration limit."""
    d = np.abs(distance_rad)
    return float(np.max(np.where(d >= v_max ** 2 / a_max, d / v_max + v_max / a_max, 2 * np.sqrt(d / a_max))))


@pytest.mark.parametrize("when", ["at start", "at run time"])
def test_on_sim_time_the_arm_moves_in_sim_time_and_stands_while_it_stands(ros, cell, when):
    """use_sim_time with a /clock at a quarter of wall speed: a move takes the sim time its limits
    predict (on the wall clock it would take a quarter of it in sim time), and a standing clock holds the arm."""
    clock = SimClock(ros.node, rate=0.25)
    clock.running = True
    sim = ("-p", "use_sim_time:=true") if when == "at start" else ()
    p, states = start(ros, *EXACT, *sim, "-p", "settle_time_s:=0.0",
                      "-p", "velocity_scale:=0.1", "-p", "max_acceleration_rad_s2:=5.0")
    if not sim:
        setp = ros.node.create_client(SetParameters, "/sim_robot/set_parameters")
        req = SetParameters.Request(parameters=[Parameter("use_sim_time", value=True).to_parameter_msg()])
        assert ros.call(setp, req).results[0].successful
    heard = []                                   # (stamp [ns], positions) of every reading
    ros.node.create_subscription(JointState, common.JOINT_STATES, lambda m: heard.append(
        (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
         np.array(m.position)[[list(m.name).index(n) for n in NAMES]])), DEEP)
    assert ros.spin_until(lambda: len(heard) >= 5, 10.0)
    q0 = heard[-1][1]
    step = np.array([0.3, -0.1, 0.0, 0.2, 0.0, 0.0])
    goal = q0 + step
    predicted_s = _move_time_s(step, np.asarray(cell.model.max_velocity_rad_s) * 0.1, 5.0)
    assert predicted_s > 0.5                    # long enough to stop the clock in the middle of it
    pub = ros.node.create_publisher(Float64MultiArray, common.POSITION_COMMANDS, common.STREAM)
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0, 5.0)
    pub.publish(Float64MultiArray(data=goal.tolist()))
    assert ros.spin_until(lambda: np.abs(heard[-1][1] - q0).max() > 0.05, 20.0), "the arm did not move"

    # The clock stands: so does the arm (no step for the wall time that passes), and it goes on from there.
    clock.paused = True
    ros.spin_until(lambda: False, 0.3)          # what is in flight
    n_paused, q_paused = len(heard), heard[-1][1]
    ros.spin_until(lambda: False, 1.5)
    assert all(np.abs(q - q_paused).max() == 0.0 for _t, q in heard[n_paused:])
    clock.paused = False
    assert ros.spin_until(lambda: any(np.abs(q - q_paused).max() > 0 for _t, q in heard[n_paused:]), 10.0)
    first = next(q for _t, q in heard[n_paused:] if np.abs(q - q_paused).max() > 0)
    # A few steps of the top speed at most (on the wall clock: 50 catch-up steps, 0.25 s of motion at once).
    v_top = np.max(np.asarray(cell.model.max_velocity_rad_s) * 0.1)
    assert np.abs(first - q_paused).max() < 4 * v_top / 200.0, np.abs(first - q_paused).max()

    assert ros.spin_until(lambda: np.abs(heard[-1][1] - goal).max() <= 1e-9, 60.0), heard[-1][1] - goal
    k_end = next(k for k, (_t, q) in enumerate(heard) if np.abs(q - goal).max() <= 1e-9)
    k_start = next(k for k, (_t, q) in enumerate(heard) if np.abs(q - q0).max() > 0) - 1
    span_s = (heard[k_end][0] - heard[k_start][0]) * 1e-9
    # Within a few steps of 5 ms (200 Hz) of the limits' prediction; on the wall clock it measured a quarter.
    assert abs(span_s - predicted_s) < 0.05 * predicted_s + 4 / 200.0, (span_s, predicted_s)
    assert ros.procs.stop(p) == 0
