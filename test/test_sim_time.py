"""Nodes on sim time (use_sim_time:=true): the recorder's bag times and staleness, psd_driver's stamps
and sampling follow /clock, not the wall clock."""

import math
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from feeds import SimClock
from geometry_msgs.msg import PointStamped
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from dual_psd_calib.io.bag import read_joint_sets
from dual_psd_calib.nodes.common import STREAM
from dual_psd_calib.sim.virtual_psd import VirtualPSD

NAMES = [f"joint_{i}" for i in range(1, 7)]
Q0 = np.array([0.05, 0.3, -0.2, 0.4, 0.6, -0.5])
SIM0_NS = 5_000 * 1_000_000_000         # sim time starts at 5000 s: decades before the wall clock
TRANSIENT = ("[stale]", "[window]", "[no_data]")
DEEP = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)


class SimWorld:
    """/clock, joint states and spots on the test's node, all stamped on one sim time base.

    Sim time runs at wall speed from SIM0 while ``running``; ``paused`` holds it (the /clock keeps
    coming, with the same time); ``feeding`` is whether joint states and spots are published.
    """

    def __init__(self, node, rng, joint_states="/joint_states", q=Q0, noise_rad=2e-6):
        self.node, self.rng = node, rng
        self.q, self.noise_rad = np.asarray(q, dtype=float), noise_rad
        self.sim_ns = SIM0_NS
        self.running = self.feeding = False
        self.paused = False
        self._last = time.monotonic()
        self.clock_pub = node.create_publisher(Clock, "/clock", 10)
        self.js_pub = node.create_publisher(JointState, joint_states, STREAM)
        self.spot_pubs = [node.create_publisher(PointStamped, f"/psd{k}/spot", STREAM) for k in (1, 2)]
        node.create_timer(1 / 250, self._tick)
        self.diag_stamp_ns = 0            # the recorder's clock, as its /diagnostics stamp it
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)

    def _on_diag(self, msg):
        if any(s.name.startswith("recorder") for s in msg.status):
            self.diag_stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    def _stamp(self):
        sec, ns = divmod(self.sim_ns, 1_000_000_000)
        return sec, ns

    def _tick(self):
        now = time.monotonic()
        if self.running and not self.paused:
            self.sim_ns += int((now - self._last) * 1e9)
        self._last = now
        sec, ns = self._stamp()
        if self.running:
            c = Clock()
            c.clock.sec, c.clock.nanosec = sec, ns
            self.clock_pub.publish(c)
        if not self.feeding:
            return
        js = JointState()
        js.header.stamp.sec, js.header.stamp.nanosec = sec, ns
        js.name = NAMES
        js.position = [float(v) for v in self.q + self.rng.normal(0, self.noise_rad, 6)]
        self.js_pub.publish(js)
        for k, pub in enumerate(self.spot_pubs):
            m = PointStamped()
            m.header.stamp.sec, m.header.stamp.nanosec = sec, ns
            m.header.frame_id = f"psd{k + 1}"
            m.point.x, m.point.y = (float(v) for v in self.rng.normal(0, 0.5e-6, 2))
            pub.publish(m)


def _wall_wait(ros, seconds):
    end = time.monotonic() + seconds
    ros.spin_until(lambda: time.monotonic() > end, seconds + 1)


def test_recorder_on_sim_time_stamps_and_ages_by_clock(ros, tmp_path):
    out = tmp_path / "bags"
    ros.procs.start("recorder", "-p", "use_sim_time:=true", "-p", f"output_dir:={out}",
                    "-p", "spot_max_age_s:=0.6", "-p", "joint_states_max_age_s:=0.6", "-p", "settle_window_s:=0.2")
    world = SimWorld(ros.node, np.random.default_rng(7))
    record = ros.node.create_client(Trigger, "/recorder/record")
    assert record.wait_for_service(timeout_sec=30)

    # Streams before any /clock: the recorder has no time for them; it says so and records none of them.
    world.feeding = True
    _wall_wait(ros, 0.5)
    r = ros.call(record, Trigger.Request())
    assert not r.success and r.message.startswith("[no_clock] ") and "/clock" in r.message, r.message

    # Sim time runs: recorded, the joint set stamped in sim time.
    world.running = True
    assert ros.spin_until(lambda: world.diag_stamp_ns >= SIM0_NS, 30), "the recorder never followed /clock"

    def record_when_ready(tries=20):
        for _ in range(tries):
            r = ros.call(record, Trigger.Request())
            if r.success or not r.message.startswith(TRANSIENT):
                return r
            _wall_wait(ros, 0.2)
        return r
    r = record_when_ready()
    assert r.success, r.message
    t_first = world.sim_ns

    # The data stop and sim time stands still: a wall second later the data are not stale in sim time.
    world.feeding = False
    world.paused = True
    _wall_wait(ros, 1.0)                               # > the 0.6 s max ages, on the wall clock
    r = ros.call(record, Trigger.Request())
    assert r.success, r.message
    # Sim time moves on by a second (and the recorder has seen it): now they are.
    world.sim_ns += 1_000_000_000
    target = world.sim_ns
    assert ros.spin_until(lambda: world.diag_stamp_ns >= target, 30)
    r = ros.call(record, Trigger.Request())
    assert not r.success and r.message.startswith("[stale] "), r.message
    t_end = world.sim_ns

    assert ros.procs.stop_all() == {"recorder": 0}, ros.procs.log("recorder")
    (bag,) = sorted(out.glob("calib_*"))
    data = read_joint_sets(bag)
    assert len(data) == 2
    # Joint sets stamped in sim time: after sim time started, by the time of the records (not the wall clock).
    for stamp in data.stamps_ns:
        assert SIM0_NS < stamp <= t_first + 100_000_000, (stamp, t_first)
    assert data.stamps_ns[1] - data.stamps_ns[0] < 500_000_000       # sim time stood still between them
    # Every message in the bag at a sim time: none at 0 (before /clock), none at a wall time.
    with Reader(bag) as reader:
        times = {}
        for conn, t, _ in reader.messages():
            times.setdefault(conn.topic, []).append(t)
    assert {"/joint_states", "/psd1/spot", "/psd2/spot", "/calibration/joint_sets"} <= set(times), set(times)
    for topic, ts in times.items():
        assert len(ts) > 0 and SIM0_NS <= min(ts) and max(ts) <= t_end, (topic, min(ts), max(ts))
    log = ros.procs.log("recorder")
    assert "Traceback" not in log, log


def test_psd_driver_on_sim_time_stamps_by_clock(ros, cell):
    pl = cell.placements[0]
    q = cell.first_aimed_pose(pl)
    expected = np.concatenate(VirtualPSD(cell, pl.label, noise_m=0.0).measure(q))
    # stale_timeout_s well above any stall of this test's process (sim time jumps by the stall when the
    # test's timer comes back, and the driver would rightly call the last joint state stale): staleness is
    # test_psd_driver_node's; this test is about stamps and values.
    ros.procs.start("psd_driver", "-p", "use_sim_time:=true", "-p", "noise_m:=0.0", "-p", "rate_hz:=200.0",
                    "-p", "stale_timeout_s:=5.0")
    # Its own spots stay off the test's spot topics: the sim world publishes true joint states only.
    world = SimWorld(ros.node, np.random.default_rng(1), joint_states="/sim/true_joint_states", q=q, noise_rad=0.0)
    world.spot_pubs = []
    got = {1: [], 2: []}
    lit = {1: 0, 2: 0}

    def on_spot(k, m):
        got[k].append(m)
        lit[k] += math.isfinite(m.point.x)
    for k in (1, 2):
        ros.node.create_subscription(PointStamped, f"/psd{k}/spot", lambda m, k=k: on_spot(k, m), DEEP)
    world.feeding = True
    # No /clock yet: no time to stamp a sample with, so none is published.
    _wall_wait(ros, 1.5)
    assert got == {1: [], 2: []}, (len(got[1]), ros.procs.log("psd_driver"))
    world.running = True
    assert ros.spin_until(lambda: min(lit.values()) >= 100, 30), ros.procs.log("psd_driver")
    t_now = world.sim_ns
    stamps = {k: [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in got[k]] for k in (1, 2)}
    for k in (1, 2):
        assert SIM0_NS <= min(stamps[k]) and max(stamps[k]) <= t_now + 100_000_000, (k, min(stamps[k]), t_now)
        assert all(b > a for a, b in zip(stamps[k], stamps[k][1:]))
        # The joint states that came before the clock were received at no time: at its first tick they are
        # 5000 s old, and the samples before the next joint state comes are NaN. Only there: a NaN prefix.
        finite = [math.isfinite(m.point.x) for m in got[k]]
        first = finite.index(True)
        assert all(finite[first:]), (k, first, finite.count(False))
    pairs = dict(zip(stamps[2], got[2]))
    both = [(m, pairs[t]) for t, m in zip(stamps[1], got[1]) if t in pairs and math.isfinite(m.point.x)]
    assert len(both) >= 90
    for m1, m2 in both:
        xy = np.array([m1.point.x, m1.point.y, m2.point.x, m2.point.y])
        np.testing.assert_allclose(xy, expected, rtol=0, atol=1e-12)
    assert ros.procs.stop_all() == {"psd_driver": 0}, ros.procs.log("psd_driver")


def _stamp_ns(m) -> int:
    return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec


@pytest.mark.parametrize("when", ["at start", "at run time"])
def test_psd_driver_on_sim_time_samples_at_its_rate_per_sim_second(ros, cell, when):
    """use_sim_time with a /clock at a quarter of wall speed: rate_hz spots per second of sim time (on the
    wall clock's schedule it was four times as many), none while the clock stands, no burst after it,
    and /diagnostics give the rate per second of sim time."""
    rate = 200.0
    clock = SimClock(ros.node, rate=0.25)
    clock.running = True
    sim = ("-p", "use_sim_time:=true") if when == "at start" else ()
    proc = ros.procs.start("psd_driver", *sim, "-p", "noise_m:=0.0", "-p", f"rate_hz:={rate}")
    q = [float(v) for v in cell.first_aimed_pose(cell.placements[0])]
    js = ros.node.create_publisher(JointState, "/sim/true_joint_states", STREAM)
    ros.node.create_timer(0.02, lambda: js.publish(JointState(name=NAMES, position=q)))
    got = []                                     # stamps of psd1/spot [ns], in sim time (< 1e17)
    ros.node.create_subscription(PointStamped, "/psd1/spot", lambda m: got.append(_stamp_ns(m)), DEEP)
    diag = []
    ros.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diag.extend(
        s for s in m.status if s.name.startswith("psd_driver")), 10)
    if not sim:
        assert ros.spin_until(lambda: got or proc.poll() is not None, 20), ros.procs.log("psd_driver")
        setp = ros.node.create_client(SetParameters, "/psd_driver/set_parameters")
        req = SetParameters.Request(parameters=[Parameter("use_sim_time", value=True).to_parameter_msg()])
        assert ros.call(setp, req).results[0].successful
        assert ros.spin_until(lambda: got[-1] < 10**17, 20), ("not on sim time", got[-3:], ros.procs.log("psd_driver"))
        del got[:]

    # One second of sim time (four of wall time): the samples stamped in it.
    assert ros.spin_until(lambda: len(got) >= 10 or proc.poll() is not None, 30), ros.procs.log("psd_driver")
    assert proc.poll() is None, ros.procs.log("psd_driver")
    t_a = got[-1]
    assert ros.spin_until(lambda: got[-1] > t_a + 1_200_000_000, 30)
    n = sum(t_a <= t < t_a + 1_000_000_000 for t in got)
    assert 0.7 * rate <= n <= 1.3 * rate, n

    # The clock stands: once what is in flight has come, nothing more.
    clock.paused = True
    t_stand = clock.sim_ns
    seen = [len(got), time.monotonic()]

    def quiet():
        if len(got) != seen[0]:
            seen[:] = [len(got), time.monotonic()]
        return time.monotonic() - seen[1] > 0.5
    assert ros.spin_until(quiet, 10.0), f"still publishing with sim time standing ({len(got)})"
    n_stand = len(got)
    _wall_wait(ros, 2.0)
    assert len(got) == n_stand and max(got) <= t_stand, (len(got) - n_stand, max(got) - t_stand)

    # It goes on: from where it stood, at the rate (no catch-up burst).
    clock.paused = False
    assert ros.spin_until(lambda: got[-1] > t_stand + 300_000_000, 30)
    after = got[n_stand:]
    assert min(after) > t_stand
    first = sum(t <= t_stand + 200_000_000 for t in after)
    assert first <= 0.2 * rate * 1.3 + 2, first

    # /diagnostics: the rate per second of sim time (a window on another clock, or unstarted, gives none).
    def rated():
        return [s for s in diag if next(kv.value for kv in s.values if kv.key == "publish_rate_hz") != "n/a"]
    assert ros.spin_until(lambda: rated(), 30), [(s.message, s.values) for s in diag]
    st = rated()[-1]
    values = {kv.key: kv.value for kv in st.values}
    assert 0.7 * rate <= float(values["publish_rate_hz"]) <= 1.3 * rate, values
    assert "below" not in st.message, st.message
    if not sim:
        # Back on the wall clock: its stamps, and no jump of decades counted as dropped samples.
        req = SetParameters.Request(parameters=[Parameter("use_sim_time", value=False).to_parameter_msg()])
        assert ros.call(setp, req).results[0].successful
        assert ros.spin_until(lambda: got[-1] > 10**17, 20), "not back on the wall clock"
        n_diag = len(diag)
        assert ros.spin_until(lambda: len(diag) > n_diag + 1, 20)
        values = {kv.key: kv.value for kv in diag[-1].values}
        assert int(values["dropped_samples"]) < rate, values
    assert ros.procs.stop_all() == {"psd_driver": 0}, ros.procs.log("psd_driver")


def test_a_sim_timebase_of_a_node_stops_when_the_node_leaves_sim_time(ros):
    """use_sim_time set false: until the source has its new timebase, the old one says 'not started'
    rather than read the system clock as sim time (a jump of decades: every sample in it dropped)."""
    from dual_psd_calib.nodes.common import node_timebase

    node = ros.node
    assert node.set_parameters([Parameter("use_sim_time", value=True)])[0].successful
    tb = node_timebase(node)
    assert tb.sim and not tb.started()                  # no /clock yet
    pub = node.create_publisher(Clock, "/clock", 10)
    c = Clock()
    c.clock.sec = SIM0_NS // 1_000_000_000
    assert ros.spin_until(lambda: pub.publish(c) or tb.started(), 10)
    assert tb.now_s() == SIM0_NS * 1e-9
    assert node.set_parameters([Parameter("use_sim_time", value=False)])[0].successful
    assert not tb.started() and not node_timebase(node).sim


def test_recorder_follows_use_sim_time_set_at_run_time(ros, tmp_path):
    out = tmp_path / "bags"
    ros.procs.start("recorder", "-p", f"output_dir:={out}", "-p", "spot_max_age_s:=0.6",
                    "-p", "joint_states_max_age_s:=0.6", "-p", "settle_window_s:=0.2")
    world = SimWorld(ros.node, np.random.default_rng(8))
    setp = ros.node.create_client(SetParameters, "/recorder/set_parameters")
    req = SetParameters.Request(parameters=[Parameter("use_sim_time", value=True).to_parameter_msg()])
    assert ros.call(setp, req).results[0].successful
    world.running = world.feeding = True
    assert ros.spin_until(lambda: world.diag_stamp_ns >= SIM0_NS, 30), "the recorder never followed /clock"
    record = ros.node.create_client(Trigger, "/recorder/record")
    for _ in range(20):
        r = ros.call(record, Trigger.Request())
        if r.success or not r.message.startswith(TRANSIENT):
            break
        _wall_wait(ros, 0.2)
    assert r.success, r.message
    t_end = world.sim_ns
    assert ros.procs.stop_all() == {"recorder": 0}, ros.procs.log("recorder")
    (bag,) = sorted(out.glob("calib_*"))
    (stamp,) = read_joint_sets(bag).stamps_ns
    assert SIM0_NS < stamp <= t_end
    with Reader(bag) as reader:
        spots = [t for conn, t, _ in reader.messages() if conn.topic == "/psd1/spot"]
    # recorded from the switch on: at sim times once the clock came (none at a wall time: > 1e18 ns)
    assert spots and max(spots) <= t_end, (min(spots), max(spots), t_end)
