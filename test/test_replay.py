"""io.replay (the schedule, on a fake clock) and the bag_replay node over real rclpy."""

import re
import threading
import time

import numpy as np
import pytest

from dual_psd_calib.errors import InputError
from dual_psd_calib.io.bagfile import BagTopic
from dual_psd_calib.io.live_bag import LiveBag
from dual_psd_calib.io.replay import ReplayConfig, replay, topics_to_replay

MS = 1_000_000


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def records(times_ms, topic="/a"):
    return [(topic, int(t * MS), f"m{i}".encode()) for i, t in enumerate(times_ms)]


def run(recs, config=ReplayConfig(), stop=None, on_publish=None):
    clock = FakeClock()
    sent = []

    def publish(topic, data):
        sent.append((clock(), topic, data))
        if on_publish:
            on_publish(len(sent))
    stats = replay(lambda: iter(recs), publish, config, stop=stop, clock=clock, sleep=clock.sleep)
    return sent, stats


def test_messages_go_out_at_their_recorded_offsets():
    sent, stats = run(records([1000, 1010, 1250, 2000]))
    assert [d for _, _, d in sent] == [b"m0", b"m1", b"m2", b"m3"]
    offsets = np.array([t for t, _, _ in sent]) - sent[0][0]
    assert offsets == pytest.approx([0.0, 0.010, 0.250, 1.0], abs=1e-9)
    assert stats.messages == 4 and stats.loops == 1 and stats.bag_span_s == pytest.approx(1.0)
    assert stats.speed == pytest.approx(1.0)


def test_rate_scales_time():
    sent, stats = run(records([0, 100, 400]), ReplayConfig(rate=4.0))
    offsets = np.array([t for t, _, _ in sent]) - sent[0][0]
    assert offsets == pytest.approx([0.0, 0.025, 0.1], abs=1e-9)
    assert stats.speed == pytest.approx(4.0)


def test_loop_until_stopped():
    stop = threading.Event()
    sent, stats = run(records([0, 100]), ReplayConfig(loop=True), stop=stop,
                      on_publish=lambda n: stop.set() if n == 7 else None)
    assert len(sent) == 7 and stats.loops == 3
    assert [d for _, _, d in sent] == [b"m0", b"m1"] * 3 + [b"m0"]


def test_stop_before_a_due_message_publishes_nothing_more():
    stop = threading.Event()
    sent, stats = run(records([0, 5000]), stop=stop, on_publish=lambda n: stop.set())
    assert len(sent) == 1 and stats.stopped


def test_late_messages_do_not_shift_the_schedule():
    clock = FakeClock()
    sent = []

    def slow_publish(topic, data):
        sent.append(clock())
        if data == b"m0":
            clock.t += 0.3                  # the first publish stalls for 300 ms
    stats = replay(lambda: iter(records([0, 100, 500])), slow_publish, clock=clock, sleep=clock.sleep)
    offsets = np.array(sent) - sent[0]
    assert offsets == pytest.approx([0.0, 0.3, 0.5], abs=1e-9)   # m1 late, m2 on time
    assert stats.max_lag_s == pytest.approx(0.2, abs=1e-9)


def test_config_and_topic_selection_errors():
    with pytest.raises(InputError, match="rate"):
        ReplayConfig(rate=0.0)
    with pytest.raises(InputError, match="rate"):
        ReplayConfig(rate=float("nan"))
    topics = [BagTopic("/a", "x/msg/A", 1, False, 10), BagTopic("/b", "x/msg/B", 1, True, 10)]
    assert [t.name for t in topics_to_replay(topics, [])] == ["/a", "/b"]
    assert [t.name for t in topics_to_replay(topics, ["/b"])] == ["/b"]
    with pytest.raises(InputError, match="/c not in the bag"):
        topics_to_replay(topics, ["/c"])


# ------------------------------------------------------------------ the node


def make_bag(directory, n_spots=100, period_ms=10):
    from geometry_msgs.msg import PointStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    bag = LiveBag(directory)
    bag.add_topic("/calibration/joint_sets", "sensor_msgs/msg/JointState", latched=True, depth=1000)
    bag.add_topic("/psd1/spot", "geometry_msgs/msg/PointStamped")
    t0 = 1_700_000_000 * 1_000_000_000
    for i in range(n_spots):
        m = PointStamped()
        m.point.x = float(i)
        bag.write("/psd1/spot", t0 + i * period_ms * MS, serialize_message(m))
        if i % 25 == 0:
            js = JointState()
            js.header.frame_id = "placement_1"
            js.header.stamp.sec = i
            js.name = [f"joint_{k}" for k in range(1, 7)]
            js.position = [0.01 * i] * 6
            bag.write("/calibration/joint_sets", t0 + i * period_ms * MS, serialize_message(js))
    bag.close()
    return bag.path


def test_bag_replay_node_timing_and_latched_joint_sets(ros, tmp_path):
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import JointState

    from dual_psd_calib.nodes.common import LATCHED, STREAM
    bag = make_bag(tmp_path)                                  # 100 spots over 0.99 s, 4 joint sets
    spots = []
    ros.node.create_subscription(PointStamped, "/psd1/spot", lambda m: spots.append((time.monotonic(), m)), STREAM)
    # Volatile spots are lost before discovery: the replay waits for our subscriber (and the latched joint
    # sets' late subscriber below is fine either way).
    ros.node.create_subscription(JointState, "/calibration/joint_sets", lambda _m: None, LATCHED)
    p = ros.procs.start("bag_replay", "-p", f"bag:={bag}", "-p", "rate:=2.0", "-p", "start_delay_s:=0.5",
                        "-p", "wait_for_subscribers:=1")
    assert ros.spin_until(lambda: len(spots) == 100, 20), len(spots)
    xs = [m.point.x for _, m in spots]
    assert xs == [float(i) for i in range(100)]                       # all, in order, bytes as recorded
    # 0.99 s of bag at 2x: the replay sleeps to its schedule, so it cannot take less than 0.495 s (its own
    # account, below); arrivals bunch up on a loaded machine, so they only bound it from above.
    span = spots[-1][0] - spots[0][0]
    assert span < 0.9, span
    # After the end the joint sets stay latched: a subscriber that comes now gets all four.
    time.sleep(0.5)
    late = []
    ros.node.create_subscription(JointState, "/calibration/joint_sets", late.append, LATCHED)
    assert ros.spin_until(lambda: len(late) == 4, 10), len(late)
    assert [m.header.stamp.sec for m in late] == [0, 25, 50, 75]
    assert p.poll() is None
    assert ros.procs.stop_all() == {"bag_replay": 0}
    log = ros.procs.log("bag_replay")
    assert "replayed 104 messages (0.990 s of bag)" in log, log
    wall = float(re.search(r"of bag\) in ([0-9.]+) s", log).group(1))
    assert wall >= 0.99 / 2.0 - 0.005, wall


def test_bag_replay_cli_form_loop_and_exit_at_end(ros, tmp_path):
    import subprocess
    import sys
    bag = make_bag(tmp_path, n_spots=20, period_ms=5)
    p = subprocess.run([sys.executable, "-m", "dual_psd_calib.nodes.bag_replay", str(bag), "--rate", "10",
                        "--exit-at-end", "--ros-args", "-p", "start_delay_s:=0.0"],
                       env=ros.env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "replayed 21 messages" in p.stdout + p.stderr
    from geometry_msgs.msg import PointStamped

    from dual_psd_calib.nodes.common import STREAM
    got = []
    ros.node.create_subscription(PointStamped, "/psd1/spot", got.append, STREAM)
    ros.procs.start("bag_replay", "-p", f"bag:={bag}", "-p", "loop:=true", "-p", "rate:=5.0",
                    "-p", "start_delay_s:=1.5", name="looping")
    assert ros.spin_until(lambda: len(got) >= 50, 30), len(got)       # 20 per pass: it loops
    assert ros.procs.stop_all() == {"looping": 0}


@pytest.mark.parametrize("case", ["missing", "not_a_bag", "unknown_topic", "no_bag"])
def test_bag_replay_bad_input_exits_2_with_one_line(ros, tmp_path, case):
    import subprocess
    import sys
    args = {"missing": [str(tmp_path / "nope")], "not_a_bag": [str(tmp_path)],
            "unknown_topic": [str(make_bag(tmp_path / "b")), "--topics", "/nope"], "no_bag": []}[case]
    p = subprocess.run([sys.executable, "-m", "dual_psd_calib.nodes.bag_replay", *args], env=ros.env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr + p.stdout
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "fatal" in lines[0], p.stderr


def test_replay_with_clock_into_a_service_on_sim_time(ros, tmp_path, cell):
    """bag_replay --clock publishes the bag's time on /clock; a calibration_service with use_sim_time:=true
    identifies from the replayed joint sets and stamps its offsets in the bag's time, not the wall clock."""
    import json

    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from dual_psd_calib.io.bag import write_joint_sets
    from dual_psd_calib.sim.simcell import simulate_campaign
    camp = simulate_campaign(cell)
    t0 = 1_600_000_000_000_000_000                       # 2020: far from the wall clock
    sets = camp.joint_sets
    sets = type(sets)(sets.q_rad, sets.placements, sets.joint_names,
                      stamps_ns=tuple(t0 + k * 200_000_000 for k in range(len(sets.q_rad))))
    bag = write_joint_sets(tmp_path / "bag", sets)
    ros.procs.start("calibration_service", "-p", f"output_dir:={tmp_path / 'results'}", "-p", "use_sim_time:=true")
    clocks, offsets = [], []
    ros.node.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec * 10 ** 9 + m.clock.nanosec), 10)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    ros.node.create_subscription(JointState, "/calibration/offsets", offsets.append, latched)
    results = []
    ros.node.create_subscription(String, "/calibration/result", lambda m: results.append(json.loads(m.data)), latched)
    # /clock is volatile: the replay starts once both the service and this test hear both its topics.
    ros.node.create_subscription(JointState, "/calibration/joint_sets", lambda _m: None, latched)
    ros.procs.start("bag_replay", "-p", f"bag:={bag}", "-p", "clock:=true", "-p", "rate:=4.0",
                    "-p", "wait_for_subscribers:=2", "-p", "start_delay_s:=0.5")
    span = (len(sets.q_rad) - 1) * 200_000_000
    assert ros.spin_until(lambda: clocks and clocks[-1] >= t0 + span, 60.0), clocks[-3:]
    assert clocks == sorted(clocks) and clocks[0] >= t0
    cli = ros.node.create_client(Trigger, "/calibration/identify")
    res = ros.call(cli, Trigger.Request(), 60.0)
    assert res.success, res.message
    assert ros.spin_until(lambda: offsets and results, 10.0)
    stamp = offsets[-1].header.stamp.sec * 10 ** 9 + offsets[-1].header.stamp.nanosec
    assert t0 <= stamp <= t0 + span + 10 ** 9                # the bag's time
    assert results[-1]["n_joint_sets"] == len(sets.q_rad)
