"""The simulated dual-PSD shows the arm where it was at each sample's stamp, however late its sampler
runs or its joint states come (a starved process): never a pose that came later, never one older
than the joint-state stream's period once the joint states of the sample's time have come.
Core level, no ROS: a fake steady clock for the schedule, a fake node clock for the stamps."""

from __future__ import annotations

import numpy as np
import pytest
from oracles import poses_near, spots_by_hand

from dual_psd_calib.core.timebase import Timebase
from dual_psd_calib.sim.spot_source import SimSpotSource

T0 = 100.0                   # the steady clock [s] when the test starts
CLOCK0 = 1_000_000.0         # the node's clock [s] then (the stamps' clock: another origin)


class Clocks:
    """The steady clock and the node's clock, moved together by the test."""

    def __init__(self):
        self.dt = 0.0

    def steady(self) -> float:
        return T0 + self.dt

    def node_ns(self) -> int:
        return round((CLOCK0 + self.dt) * 1e9)

    def at_ns(self, dt: float) -> int:
        """The node clock's reading ``dt`` after the start [ns]: a joint state's stamp."""
        return round((CLOCK0 + dt) * 1e9)


def _source(cell, clocks: Clocks, **kw):
    out: list[tuple[np.ndarray, int]] = []
    src = SimSpotSource(cell, lambda s1, s2, stamp: out.append((np.concatenate([s1, s2]), stamp)),
                        timebase=Timebase(wall=clocks.steady), clock_ns=clocks.node_ns, noise_m=0.0, **kw)
    return src, out


def _two_poses(cell, rng):
    pl = cell.placements[0]
    a, b = poses_near(cell, pl, 2, 1e-3, rng)
    spot = {}
    for name, q in (("a", a), ("b", b)):
        h1, h2 = spots_by_hand(cell, pl, q)
        spot[name] = np.concatenate([h1[0], h2[0]])
        assert np.isfinite(spot[name]).all()
    assert np.max(np.abs(spot["a"] - spot["b"])) > 1e-5       # the two poses are told apart by their spots
    return a, b, spot


def _shown(out, spot) -> list[str]:
    """Which pose each emitted sample shows ('a', 'b', or '?')."""
    names = []
    for s, _ in out:
        near = [n for n, ref in spot.items() if np.allclose(s, ref, rtol=0, atol=1e-12)]
        names.append(near[0] if near else "?")
    return names


def test_a_late_tick_shows_no_sample_a_joint_state_that_came_after_its_time(cell, rng):
    """Joint states without a stamp: each holds from its arrival. A tick 45 ms late owes 4 samples; those
    due before a joint state came show the one before it, not the one that came after their time."""
    a, b, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=100.0)
    names = cell.model.joint_names
    src.on_joint_state(names, a)
    src.tick()                                       # the sample of 0 ms
    clocks.dt = 0.025
    src.on_joint_state(names, b)                     # the arm is at b from 25 ms on
    clocks.dt = 0.045
    src.tick()                                       # late: the samples of 10, 20, 30 and 40 ms
    stamps = np.array([st for _, st in out])
    np.testing.assert_allclose(stamps, [clocks.at_ns(t) for t in (0.0, 0.01, 0.02, 0.03, 0.04)], rtol=0, atol=2e3)
    assert _shown(out, spot) == ["a", "a", "a", "b", "b"]


def test_a_sample_stamped_after_a_joint_state_shows_it_even_when_it_came_late(cell, rng):
    """sim_robot publishes every 4 ms, the arm at a up to 8 ms and at b (arrived) from 12 ms on; the
    joint states of 12 to 20 ms reach the source only at 22 ms (its executor starved), while its sampler
    ticks every 2 ms. The aimer takes spots stamped after the joint state that showed the arm arrived
    as spots of the arm there: every sample stamped from 12 ms on must show b, none a."""
    a, b, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=500.0)
    names = cell.model.joint_names
    published = {round(t_ms): (a if t_ms < 12 else b) for t_ms in range(0, 41, 4)}
    delivered = {0: [0], 4: [4], 8: [8], 22: [12, 16, 20], 24: [24], 28: [28], 32: [32], 36: [36], 40: [40]}
    for t_ms in range(0, 41, 2):
        clocks.dt = t_ms * 1e-3
        for js_ms in delivered.get(t_ms, []):
            assert src.on_joint_state(names, published[js_ms], stamp_ns=clocks.at_ns(js_ms * 1e-3))
        src.tick()
    stamps = np.array([st for _, st in out])
    np.testing.assert_allclose(stamps, [clocks.at_ns(t * 1e-3) for t in range(0, len(out) * 2, 2)], rtol=0, atol=2e3)
    assert np.all(np.diff(stamps) > 0)
    assert len(out) == 21                            # all, the held ones too once their joint states came
    arrived_ns = clocks.at_ns(0.012)
    shown = _shown(out, spot)
    assert [n for n, (_, st) in zip(shown, out) if st >= arrived_ns] == ["b"] * sum(st >= arrived_ns for _, st in out)
    assert [n for n, (_, st) in zip(shown, out) if st < arrived_ns] == ["a"] * 6


def test_a_stamped_joint_state_holds_from_its_stamp_not_its_arrival(cell, rng):
    """A joint state stamped 22 ms that arrives at 25 ms: the sample of 20 ms shows the one before,
    those of 30 and 40 ms show it."""
    a, b, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=100.0)
    names = cell.model.joint_names
    src.on_joint_state(names, a, stamp_ns=clocks.at_ns(0.0))
    src.tick()
    clocks.dt = 0.025
    src.on_joint_state(names, b, stamp_ns=clocks.at_ns(0.022))
    clocks.dt = 0.045
    src.tick()
    assert _shown(out, spot) == ["a", "a", "a", "b", "b"]


def test_when_the_joint_states_stop_the_samples_come_at_most_the_backlog_late_then_nan(cell, rng):
    """A sample waits for the joint state of its time at most ``max_backlog_s``: a stream that stops
    (sim_robot gone) still gives samples at the rate, of the last pose, then NaN once it is stale."""
    a, _, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=500.0, stale_timeout_s=0.2, max_backlog_s=0.02)
    names = cell.model.joint_names
    for t_ms in range(0, 401, 2):
        clocks.dt = t_ms * 1e-3
        if t_ms <= 40 and t_ms % 4 == 0:
            src.on_joint_state(names, a, stamp_ns=clocks.at_ns(t_ms * 1e-3))
        src.tick()
        due = [t for t in range(0, t_ms + 1, 2)]
        assert len(out) >= len([t for t in due if t <= t_ms - 22]), t_ms     # at most 20 ms (+ a tick) late
    stamps = np.array([st for _, st in out])
    np.testing.assert_allclose(stamps, [clocks.at_ns(t * 1e-3) for t in range(0, len(out) * 2, 2)], rtol=0, atol=2e3)
    shown = _shown(out, spot)
    assert {n for n, (_, st) in zip(shown, out) if st < clocks.at_ns(0.235)} == {"a"}   # up to 0.2 s after the last
    assert all(np.isnan(s).all() for s, st in out if st > clocks.at_ns(0.245))           # then NaN, never stale
    assert not src.health().ok


@pytest.mark.parametrize("stamp_ns", [0, None])
def test_a_joint_state_without_a_stamp_holds_from_its_arrival(cell, rng, stamp_ns):
    """An unset stamp (0) is no time: the arrival is used, as for a caller that gives none."""
    a, _, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=100.0)
    kw = {} if stamp_ns is None else {"stamp_ns": stamp_ns}
    src.on_joint_state(cell.model.joint_names, a, **kw)
    src.tick()
    clocks.dt = 0.035
    src.tick()
    assert _shown(out, spot) == ["a"] * 4


def test_joint_states_stamped_on_another_clock_hold_from_their_arrival(cell, rng):
    """Stamps of another clock (sim time against the node's system clock) say nothing about when the arm
    was there: the samples neither wait for the next joint state nor go NaN, as without stamps."""
    a, _, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=500.0)
    names = cell.model.joint_names
    for t_ms in (0, 4):
        clocks.dt = t_ms * 1e-3
        src.on_joint_state(names, a, stamp_ns=5_000_000_000 + t_ms * 1_000_000)
        src.tick()
    clocks.dt = 0.021
    src.tick()
    assert _shown(out, spot) == ["a"] * 11                  # 0 to 20 ms, none waiting


def test_samples_waiting_when_sim_time_goes_back_are_given_up(cell, rng):
    """A simulator reset while samples wait for their joint state: those are of the run before (given up,
    counted); the new run's samples come, of its joint states, stamped after the old ones."""
    a, b, spot = _two_poses(cell, rng)
    sim_ns = [5000 * 10**9]
    src = SimSpotSource(cell, lambda s1, s2, stamp: out.append((np.concatenate([s1, s2]), stamp)), noise_m=0.0,
                        rate_hz=500.0, timebase=Timebase(lambda: sim_ns[0], sim=True), clock_ns=lambda: sim_ns[0])
    out: list[tuple[np.ndarray, int]] = []
    names = cell.model.joint_names

    def step(t0_ns: int, t_ms: int, q=None) -> None:
        """A joint state of t_ms (if q), then a tick half a millisecond later (the grid starts at 0)."""
        if q is not None:
            sim_ns[0] = t0_ns + t_ms * 1_000_000
            src.on_joint_state(names, q, stamp_ns=sim_ns[0])
        sim_ns[0] = t0_ns + t_ms * 1_000_000 + (500_000 if t_ms else 0)
        src.tick()
    for t_ms in range(0, 21, 2):                     # joint states up to 8 ms, then none: 12 to 20 ms wait
        step(5000 * 10**9, t_ms, a if t_ms <= 8 and t_ms % 4 == 0 else None)
    n, waiting = len(out), 5
    assert n == 11 - waiting
    for t_ms in range(0, 11, 2):                     # reset: sim time starts again at 1 s
        step(10**9, t_ms, b)
    assert src.n_dropped == waiting
    assert _shown(out[n:], spot) == ["b"] * 6
    stamps = [st for _, st in out]
    assert all(y > x for x, y in zip(stamps, stamps[1:]))


def test_joint_states_kept_are_bounded_while_the_clock_stands(cell, rng):
    """Sim time paused, a publisher going on: nothing ages, yet the source keeps at most _MAX_POSES joint
    states (each message copies them), and the newest is the one shown."""
    from dual_psd_calib.sim import spot_source
    a, b, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=100.0)
    names = cell.model.joint_names
    for k in range(3 * spot_source._MAX_POSES):
        src.on_joint_state(names, a if k % 2 else b, stamp_ns=clocks.at_ns(0.0))
    assert len(src._poses) == spot_source._MAX_POSES
    src.tick()
    assert _shown(out, spot) == ["a"]


def test_a_stamp_a_little_back_is_no_clock_reset(cell, rng):
    """A joint state stamped 1 ms before the last one (a republished stamp, two clocks read apart): it holds
    from where the last began, and the history stays; 2 s back (a simulator reset) the history goes."""
    a, b, spot = _two_poses(cell, rng)
    clocks = Clocks()
    src, out = _source(cell, clocks, rate_hz=100.0)
    names = cell.model.joint_names
    clocks.dt = 3.0
    src.on_joint_state(names, a, stamp_ns=clocks.at_ns(2.990))
    src.on_joint_state(names, b, stamp_ns=clocks.at_ns(2.989))
    assert len(src._poses) == 2 and src._poses[1].valid_s == src._poses[0].valid_s
    src.tick()
    assert _shown(out, spot) == ["b"]
    clocks.dt = 1.0                                  # both clocks 2 s back
    src.on_joint_state(names, a, stamp_ns=clocks.at_ns(0.99))
    assert len(src._poses) == 1
