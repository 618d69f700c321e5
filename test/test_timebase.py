"""core.timebase without ROS: a fake sim clock and a fake wall clock, stepped by the fake sleep."""

import time

import pytest

from dual_psd_calib.core.timebase import StepPacer, Timebase, WaitEnded


class Fake:
    """A wall clock that moves only when slept on; a sim clock at ``rate`` times it (0 = standing)."""

    def __init__(self, rate=1.0, sim0_ns=0):
        self.wall = 100.0
        self.sim_ns = sim0_ns
        self.rate = rate
        self.sleeps = []

    def sleep(self, dt):
        self.sleeps.append(dt)
        self.wall += dt
        self.sim_ns += int(round(dt * self.rate * 1e9))

    def tb(self, **kw):
        return Timebase(lambda: self.sim_ns, sim=True, wall=lambda: self.wall, sleep=self.sleep, **kw)


def test_steady_timebase_is_the_monotonic_clock_and_sleeps_what_is_left():
    tb = Timebase.steady()
    assert not tb.sim and tb.started() and not tb.standing()
    a, now, b = time.monotonic(), tb.now_s(), time.monotonic()
    assert a <= now <= b
    assert tb.wall_timeout(0.3) == 0.3 and tb.wall_timeout(-1.0) == 0.0
    t0 = time.monotonic()
    tb.sleep(0.02)
    assert time.monotonic() - t0 >= 0.02
    with pytest.raises(ValueError):
        Timebase(sim=True)


def test_sim_timebase_follows_the_sim_clock_and_polls_it():
    f = Fake(rate=0.5, sim0_ns=5_000 * 10**9)
    tb = f.tb(poll_s=0.001)
    assert tb.sim and tb.started() and tb.now_s() == 5000.0
    tb.sleep_until(5000.1)
    # 0.1 s of sim time at half speed: 0.2 s of wall time, in looks no longer than poll_s
    assert tb.now_s() >= 5000.1 and f.wall - 100.0 == pytest.approx(0.2, abs=0.002)
    assert max(f.sleeps) <= 0.001 + 1e-12
    assert tb.wall_timeout(0.3) == 0.001


def test_sim_clock_at_zero_has_not_started():
    f = Fake(sim0_ns=0)
    tb = f.tb()
    assert not tb.started()
    f.sim_ns = 1
    assert tb.started()


def test_a_standing_sim_clock_is_told_after_stall_s_and_a_stop_ends_the_wait():
    f = Fake(rate=0.0, sim0_ns=7 * 10**9)
    tb = f.tb(poll_s=0.01, stall_s=0.5)
    assert not tb.standing()                       # first look: it has not been seen standing yet
    asked = []

    def stop():
        asked.append(f.wall)
        return "cancelled" if tb.standing() else ""

    with pytest.raises(WaitEnded, match="cancelled"):
        tb.sleep_until(8.0, stop)                   # sim time never gets there
    # ended once it had stood for stall_s of wall time, not before
    assert f.wall - 100.0 == pytest.approx(0.5, abs=0.011)
    assert tb.now_s() == 7.0
    # it moves again: no longer standing
    f.sim_ns += 1
    assert not tb.standing()


def test_a_running_sim_clock_is_never_standing_and_stop_is_not_consulted_after_arrival():
    f = Fake(rate=1.0, sim0_ns=10**9)
    tb = f.tb(poll_s=0.005, stall_s=0.05)
    tb.sleep_until(2.0, lambda: "stop" if tb.standing() else "")   # would raise if it thought so
    assert tb.now_s() >= 2.0
    tb.sleep_until(1.5, lambda: "never asked")     # already past: returns at once
    with pytest.raises(WaitEnded, match="stopped"):
        tb.sleep_until(3.0, lambda: "stopped")



def test_step_pacer_steps_on_elapsed_clock_time_not_on_calls():
    p = StepPacer(0.004)
    assert p.due(5000.0) == 0                   # the origin
    assert p.due(5000.0) == 0                   # a standing clock: no step, however often asked
    assert p.due(5000.0039) == 0
    assert p.due(5000.0041) == 1
    assert p.due(5000.0121) == 2                # a late call gets the steps it missed
    total = 3 + sum(p.due(5000.0121 + k * 0.001) for k in range(1, 1001))    # 1 s later, in 1 ms calls
    assert total == 253                         # 5000.0 .. 5001.0121: int(1.0121 / 0.004) steps


def test_step_pacer_drops_a_backlog_and_restarts_on_a_clock_going_back():
    p = StepPacer(0.01, max_steps=5)
    p.due(10.0)
    assert p.due(12.0) == 5                     # 200 owed: 5 taken, the rest dropped
    assert p.due(12.03) == 3                    # counting on from there
    assert p.due(3.0) == 0                      # back in time: a new origin
    assert p.due(3.02) == 2
    p.restart()
    assert p.due(1e9) == 0                      # another clock: its first reading is the origin
    assert p.due(1e9 + 0.05) == 5
    with pytest.raises(ValueError):
        StepPacer(0.0)
