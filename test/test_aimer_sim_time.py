"""The aimer on sim time (use_sim_time:=true) over ROS: sim_robot, psd_driver and the aimer follow a
/clock the test publishes at a quarter of the wall clock's speed from 5000 s.

Before the first /clock the aimer refuses to move ([no_clock]); on sim time it aims, its command stream
is paced by sim time (250 set points per sim second: a quarter as many per wall second as on the
steady clock), the ages of its data are ages in sim time (none while sim time stands still), and a cancel or a
shutdown ends a wait on a standing clock.
"""

import time

from diagnostic_msgs.msg import DiagnosticArray
from feeds import SimClock
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from dual_psd_calib.core.refusals import Refusal, code_of

PERIOD_S = 1 / 250                      # the aimer's command_rate_hz (default)


class AimerView:
    """The aimer's /diagnostics (published on its steady clock) and its position commands, as heard."""

    def __init__(self, node, clock):
        self.values: dict[str, str] = {}
        self.n_diag = 0
        self.clock = clock
        self.commands: list[tuple] = []          # (wall time, sim time [ns], set point) of each, as received
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        node.create_subscription(Float64MultiArray, "/forward_position_controller/commands", self._on_cmd, 1000)

    def _on_diag(self, msg):
        for s in msg.status:
            if s.name == "aimer: servo":
                self.values = {kv.key: kv.value for kv in s.values}
                self.values["message"] = s.message
                self.n_diag += 1

    def _on_cmd(self, msg):
        self.commands.append((time.monotonic(), self.clock.now_ns(), tuple(msg.data)))

    def next_report(self, ros, pred=lambda v: True, timeout=30.0):
        """The first diagnostics report from now on that satisfies pred (or fail)."""
        seen = self.n_diag
        assert ros.spin_until(lambda: self.n_diag > seen and pred(self.values), timeout), self.values
        return dict(self.values)


def _sim_s(values) -> float:
    # "sim time 5012.345 s" (maybe "... (standing still)")
    return float(values["clock"].split()[2])


def test_aimer_on_sim_time(ros):
    for node in ("sim_robot", "psd_driver"):
        ros.procs.start(node, "-p", "use_sim_time:=true")
    ros.procs.start("aimer", "-p", "use_sim_time:=true")
    clock = SimClock(ros.node)
    view = AimerView(ros.node, clock)
    aim = ros.node.create_client(Trigger, "/aimer/aim")
    cancel = ros.node.create_client(Trigger, "/aimer/cancel")

    # No /clock yet: the aimer says so and moves nothing.
    v = view.next_report(ros, lambda v: "no /clock" in v.get("clock", ""), 60.0)
    assert "no /clock has come yet" in v["message"], v
    r = ros.call(aim, Trigger.Request())
    assert not r.success and code_of(r.message) is Refusal.NO_CLOCK, r.message
    assert view.commands == []

    # Sim time runs: the aimer's clock, and the ages of its data, follow it.
    clock.running = True
    v = view.next_report(ros, lambda v: v.get("clock", "").startswith("sim time 5")
                         and float(v["joint_states_age_s"]) < 0.5 and float(v["spots_age_s"]) < 0.5, 60.0)
    assert abs(_sim_s(v) - clock.sim_ns * 1e-9) < 2.0, (v, clock.sim_ns)

    # Sim time stands still: no age grows (on the wall clock sim_robot has been silent for seconds, as
    # its timer runs on sim time), and an aim waits on it until cancelled.
    clock.paused = True
    stood = clock.sim_ns * 1e-9
    v = view.next_report(ros, lambda v: "standing still" in v["clock"], 30.0)
    t_wall = time.monotonic()
    v = view.next_report(ros, lambda v: time.monotonic() - t_wall > 1.5, 30.0)
    assert float(v["joint_states_age_s"]) < 0.1 and float(v["spots_age_s"]) < 0.1, v
    assert abs(_sim_s(v) - stood) < 0.05, (v, stood)
    fut = aim.call_async(Trigger.Request())
    view.next_report(ros, lambda v: v["state"] == "aim", 30.0)
    assert not fut.done()
    r = ros.call(cancel, Trigger.Request())
    assert r.success, r.message
    assert ros.spin_until(fut.done, 30.0), "a cancel did not end the aim while sim time stood still"
    r = fut.result()
    assert not r.success and code_of(r.message) is Refusal.CANCELLED and "stood still" in r.message, r.message

    # Sim time runs again: an aim succeeds, its set points paced by sim time.
    clock.paused = False
    view.next_report(ros, lambda v: float(v["joint_states_age_s"]) < 0.5 and float(v["spots_age_s"]) < 0.5, 60.0)
    n0 = len(view.commands)
    r = ros.call(aim, Trigger.Request(), 300.0)
    assert r.success, r.message
    ros.spin_until(lambda: False, 0.2)                    # the last set points in flight
    got = view.commands[n0:]
    assert len(got) > 50, (len(got), r.message)           # it moved
    # A move is a run of set points each different from the last (holds repeat one): within the runs,
    # one per period of sim time; paced by the steady clock they would come one per period of wall
    # time, four times as many per sim second (measured with the stream put on the steady clock: 3.9).
    runs, cur = [], [got[0]]
    for a, b in zip(got, got[1:]):
        if b[2] == a[2] or b[0] - a[0] > 0.05:
            runs.append(cur)
            cur = []
        cur.append(b)
    runs.append(cur)
    runs = [r for r in runs if len(r) >= 5]
    n = sum(len(r) - 1 for r in runs)
    sim_span_s = sum(r[-1][1] - r[0][1] for r in runs) * 1e-9
    assert n >= 30, [len(r) for r in runs]
    per_period = n / sim_span_s * PERIOD_S
    assert 0.4 < per_period < 2.0, (per_period, n, sim_span_s, [len(r) for r in runs])

    # A shutdown ends a wait on a standing clock too: every node exits cleanly.
    clock.paused = True
    view.next_report(ros, lambda v: "standing still" in v["clock"], 30.0)
    aim.call_async(Trigger.Request())
    view.next_report(ros, lambda v: v["state"] == "aim", 30.0)
    codes = ros.procs.stop_all()
    assert codes == {"sim_robot": 0, "psd_driver": 0, "aimer": 0}, ros.procs.log("aimer")[-3000:]
    assert "Traceback" not in ros.procs.log("aimer"), ros.procs.log("aimer")[-4000:]
