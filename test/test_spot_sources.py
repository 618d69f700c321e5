"""The driver's spot sources without ROS: the sample schedule, the sampling thread, the simulated
device (spots as the optics predict, sampled on the steady clock or on sim time), the serial device
(frames parsed, bad lines counted)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from oracles import framed, poses_near, spots_by_hand

from dual_psd_calib.core.timebase import Timebase
from dual_psd_calib.device.sampling import SampleSchedule, SampleTimer
from dual_psd_calib.device.serial_source import SerialSpotSource
from dual_psd_calib.device.spots import DeviceConfig
from dual_psd_calib.errors import InputError
from dual_psd_calib.sim.spot_source import SimSpotSource

WAIT_S = 30.0          # generous: a loaded machine may starve a thread for seconds


class FakeSteady:
    """A steady clock the test moves."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def grid(t0: float, rate: float, upto: float, after: float = -math.inf) -> np.ndarray:
    """The times t0 + i / rate in (after, upto], worked out by counting (the schedule divides)."""
    out, i = [], 0
    while t0 + i / rate <= upto + 1e-12:
        if t0 + i / rate > after + 1e-12:
            out.append(t0 + i / rate)
        i += 1
    return np.array(out)


# -- the schedule ----------------------------------------------------------------------------------------

def test_schedule_gives_every_sample_of_the_rate_once_at_its_time(rng):
    rate, t0 = 400.0, 50.0
    s = SampleSchedule(rate)
    got = list(s.due(t0))
    now = t0
    for _ in range(2000):                            # callers at random times, never later than the backlog
        now += rng.uniform(0.0, 0.02)
        got += list(s.due(now))
    np.testing.assert_allclose(got, grid(t0, rate, now), atol=1e-9)
    assert s.n_dropped == 0
    assert s.next_s > now and s.next_s - now <= 1 / rate + 1e-9


def test_schedule_a_late_caller_gets_the_samples_it_missed():
    rate, t0 = 500.0, 10.0
    s = SampleSchedule(rate, max_backlog_s=0.05)
    assert list(s.due(t0)) == [t0]
    assert len(s.due(t0 + 0.0005)) == 0              # the next is not due yet
    late = t0 + 0.0301                               # 30 ms late: within the backlog
    np.testing.assert_allclose(s.due(late), grid(t0, rate, late, after=t0), atol=1e-9)
    assert s.n_dropped == 0


def test_schedule_a_stall_longer_than_the_backlog_re_phases():
    rate, t0 = 500.0, 10.0
    s = SampleSchedule(rate, max_backlog_s=0.05)
    s.due(t0)
    stalled = t0 + 1.2345                           # a stall of over a second
    assert list(s.due(stalled)) == [stalled]        # one sample, now: no burst of old ones
    skipped = len(grid(t0, rate, stalled, after=t0)) - 1
    assert s.n_dropped == skipped
    later = stalled + 0.0101
    np.testing.assert_allclose(s.due(later), grid(stalled, rate, later, after=stalled), atol=1e-9)


def test_schedule_a_clock_going_back_starts_a_new_grid():
    """A sim clock reset (or a replay looping): the samples go on from where the clock now is, at once,
    rather than waiting for it to come back to where it was."""
    s = SampleSchedule(100.0)
    s.due(50.0)
    s.due(50.0301)
    assert list(s.due(20.0)) == [20.0]
    np.testing.assert_allclose(s.due(20.025), grid(20.0, 100.0, 20.025, after=20.0), atol=1e-9)
    assert s.n_dropped == 0


def test_schedule_a_new_rate_starts_a_new_grid_and_bad_rates_are_refused():
    s = SampleSchedule(100.0)
    s.due(1.0)
    s.rate_hz = 1000.0
    assert s.next_s is None
    assert list(s.due(1.00123)) == [1.00123]
    np.testing.assert_allclose(s.due(1.0035), grid(1.00123, 1000.0, 1.0035, after=1.00123), atol=1e-9)
    for bad in (0.0, -5.0, math.nan, math.inf):
        with pytest.raises(InputError, match="rate_hz"):
            SampleSchedule(bad)


# -- the sampling thread ---------------------------------------------------------------------------------

def test_sample_timer_calls_again_after_a_failure_and_reports_it_once():
    calls, errors = [], []
    enough = threading.Event()

    def callback():
        calls.append(1)
        if len(calls) in (3, 4, 5):
            raise RuntimeError("device gone")       # the same failure three times: one report
        if len(calls) >= 12:
            enough.set()
        return 0.0                                   # due at once: as fast as it goes

    timer = SampleTimer(callback, "test_sampler", on_error=errors.append).start()
    try:
        assert enough.wait(WAIT_S), f"{len(calls)} calls"
    finally:
        timer.stop()
    assert not timer.running()
    assert timer.n_errors == 3
    assert [str(e) for e in errors] == ["device gone"]


def test_sample_timer_ends_quietly_when_its_owner_is_shutting_down():
    errors, called = [], threading.Event()
    alive = [True]

    def callback():
        alive[0] = False
        called.set()
        raise RuntimeError("publisher destroyed")

    timer = SampleTimer(callback, on_error=errors.append, alive=lambda: alive[0]).start()
    assert called.wait(WAIT_S)
    assert timer.join(WAIT_S) and errors == []


# -- the simulated device ---------------------------------------------------------------------------------

def _sim(cell, **kw):
    out = []
    steady, clock = FakeSteady(), FakeSteady(1_000_000.0)
    src = SimSpotSource(cell, lambda s1, s2, stamp: out.append((np.array(s1), np.array(s2), stamp)),
                        timebase=Timebase(wall=steady), clock_ns=lambda: int(clock.t * 1e9), **kw)
    return src, out, steady, clock


def _on_sim_time(cell, **kw):
    """A source whose schedule, ages and stamps are on one fake sim clock [ns] (wall: a fake steady one)."""
    out = []
    sim_ns, wall = [0], FakeSteady()
    tb = Timebase(lambda: sim_ns[0], sim=True, wall=wall)
    src = SimSpotSource(cell, lambda s1, s2, stamp: out.append((np.array(s1), np.array(s2), stamp)),
                        timebase=tb, clock_ns=lambda: sim_ns[0], **kw)
    return src, out, sim_ns, wall


def test_sim_source_gives_the_spots_the_optics_predict(cell, rng):
    pl = cell.placements[0]
    src, out, steady, clock = _sim(cell, noise_m=0.0, rate_hz=200.0)
    names = list(cell.model.joint_names)
    order = [3, 1, 5, 0, 2, 4]                      # by name, in any order
    for q in poses_near(cell, pl, 5, 2e-3, rng):
        assert src.on_joint_state([names[i] for i in order] + ["gripper"], [q[i] for i in order] + [0.3])
        out.clear()
        src.tick()
        (s1, s2, _), = out
        h1, h2 = spots_by_hand(cell, pl, q)
        assert np.isfinite(h1).all() and np.isfinite(h2).all()
        np.testing.assert_allclose(s1, h1[0], atol=1e-12)
        np.testing.assert_allclose(s2, h2[0], atol=1e-12)
        steady.t += 0.005
        clock.t += 0.005


def test_sim_source_stamps_each_sample_at_its_scheduled_time(cell):
    src, out, steady, clock = _sim(cell, noise_m=0.0, rate_hz=100.0)
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    src.tick()
    steady.t += 0.0456                               # a late tick: 4 samples owed
    clock.t += 0.0456
    src.tick()
    stamps = np.array([s for _, _, s in out])
    expected = (1_000_000.0 + np.array([0.0, 0.01, 0.02, 0.03, 0.04])) * 1e9
    np.testing.assert_allclose(stamps, expected, atol=2e3)        # the clock's ns rounding
    assert np.all(np.diff(stamps) > 0)
    # a stamping clock that jumps back (sim time restarting) still gives increasing stamps
    steady.t += 0.01
    clock.t -= 10.0
    src.tick()
    assert out[-1][2] > stamps[-1]


def test_sim_source_emits_nothing_before_its_clock_starts(cell):
    """A stamping clock at 0 (sim time before the first /clock) has no time for a sample: none is emitted."""
    src, out, steady, clock = _sim(cell, noise_m=0.0, rate_hz=100.0)
    clock.t = 0.0
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    src.tick()
    steady.t += 0.0301
    src.tick()
    assert out == [] and src.before_clock == 4
    h = src.health()
    assert not h.ok and "clock has not started" in h.message and h.values["samples_before_clock"] == 4
    clock.t = 5000.0
    steady.t += 0.01
    src.tick()
    assert len(out) == 1 and src.health().ok
    assert abs(out[0][2] - (5000e9 - 0.1e6)) < 1e3          # due 0.1 ms before the tick, on the new clock


def test_sim_source_on_sim_time_samples_per_second_of_it(cell, rng):
    """On sim time: rate_hz samples per sim second however the wall clock runs, none before the clock
    starts, none while it stands (and nothing goes stale then), no burst when it goes on; a clock jumping
    ahead gets one sample, not the backlog."""
    rate = 100.0
    src, out, sim_ns, wall = _on_sim_time(cell, noise_m=0.0, rate_hz=rate, stale_timeout_s=0.2)
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    for _ in range(50):                              # no /clock yet: nothing is due, nothing is counted
        wall.t += 0.01
        assert 0 < src.tick() <= 0.001               # wall time to the next look: a poll
    assert out == [] and src.before_clock == 0 and not src.health().ok

    q = cell.first_aimed_pose(cell.placements[0])

    def run(sim_s: float, feed: bool = True) -> None:
        """Sim time goes on by sim_s in random steps of up to 3 ms (at a quarter of wall speed), a tick
        each, with a joint state each (``feed``: like sim_robot's on sim time)."""
        end = sim_ns[0] + int(sim_s * 1e9)
        while sim_ns[0] < end:
            dt = min(int(rng.uniform(0, 3e6)), end - sim_ns[0])
            sim_ns[0] += dt
            wall.t += 4 * dt * 1e-9
            if feed:
                src.on_joint_state(cell.model.joint_names, q)
            assert 0 <= src.tick() <= 0.001

    sim_ns[0] = 5000 * 10**9                         # the first /clock
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    src.tick()                                       # the grid starts here
    run(2.0)
    stamps = np.array([s for _, _, s in out])
    np.testing.assert_allclose(stamps, grid(5000.0, rate, 5001.999) * 1e9, rtol=0, atol=2e3)   # 200 in 2 s
    assert np.isfinite(out[-1][0]).all()

    n, t_stand = len(out), sim_ns[0]
    for _ in range(1000):                            # 10 s of wall time on a standing clock
        wall.t += 0.01
        src.tick()
    assert len(out) == n and src.n_dropped == 0
    assert src.age_s() <= 0.2 and src.health().ok    # no joint state came, none went stale in sim time

    run(0.1)                                         # goes on from where it stood, at the rate
    new = np.array([s for _, _, s in out[n:]])
    assert 9 <= len(new) <= 11 and new.min() > t_stand, (len(new), new.min() - t_stand)
    assert np.isfinite(out[-1][0]).all()
    run(0.25, feed=False)                            # no joint state for 0.25 s of sim time: NaN spots
    assert np.isnan(out[-1][0]).all() and not src.health().ok

    n = len(out)
    sim_ns[0] += 10 * 10**9                          # a clock jumping 10 s ahead: one sample, no backlog
    src.tick()
    assert len(out) == n + 1 and src.n_dropped == pytest.approx(10 * rate, abs=2)


def test_sim_source_follows_a_change_of_clock(cell):
    """use_sim_time set at run time: the schedule, the ages and the stamps go over to sim time, even back
    from the wall clock's far later times; a joint state taken on the old clock is not used on the new."""
    src, out, steady, clock = _sim(cell, noise_m=0.0, rate_hz=100.0)
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    src.tick()
    assert np.isfinite(out[-1][0]).all() and out[-1][2] == pytest.approx(1_000_000e9, abs=1e3)
    sim_ns = [0]
    src.use_timebase(Timebase(lambda: sim_ns[0], sim=True, wall=steady))
    clock.t = 0.0                                    # the node's clock, now sim time before its /clock
    n = len(out)
    steady.t += 0.5
    src.tick()
    assert len(out) == n and src.age_s() is None
    sim_ns[0], clock.t = 5000 * 10**9, 5000.0      # the first /clock: both read it
    src.tick()
    assert out[-1][2] == 5000 * 10**9 and np.isnan(out[-1][0]).all()      # no joint state on this clock yet
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    sim_ns[0] += 10**7
    clock.t += 0.01
    src.tick()
    assert out[-1][2] == 5000 * 10**9 + 10**7 and np.isfinite(out[-1][0]).all()


def test_sim_source_noise_is_the_one_asked_for(cell):
    pl = cell.placements[0]
    q = cell.first_aimed_pose(pl)
    src, out, steady, _ = _sim(cell, noise_m=2e-6, rate_hz=1000.0, seed=3)
    src.on_joint_state(cell.model.joint_names, q)
    src.tick()
    steady.t += 0.0499                               # many samples in one measure() call
    src.tick()
    s1 = np.array([s for s, _, _ in out])
    h1, _ = spots_by_hand(cell, pl, q)
    assert len(s1) == len(grid(100.0, 1000.0, 100.0499))
    err = s1 - h1[0]
    assert abs(err.mean()) < 5 * 2e-6 / math.sqrt(err.size)
    assert 0.7 * 2e-6 < err.std() < 1.3 * 2e-6


def test_sim_source_without_or_with_stale_joint_states_gives_nan(cell):
    src, out, steady, _ = _sim(cell, noise_m=0.0, rate_hz=100.0, stale_timeout_s=0.2, topic="/sim/js")
    src.tick()
    assert np.isnan(out[-1][0]).all() and np.isnan(out[-1][1]).all()
    h = src.health()
    assert not h.ok and h.message == "no joint states on /sim/js" and h.values["joint_state_age_s"] == "never"
    assert not src.on_joint_state(cell.model.joint_names[:5], [0.0] * 5)
    h = src.health()
    assert src.n_rejected == 1 and "ignored 1" in h.message and "joint_6" in h.message, h.message
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    steady.t += 0.1
    src.tick()
    assert np.isfinite(out[-1][0]).all() and src.health().ok
    steady.t += 0.15                                 # 0.25 s after the joint state
    src.tick()
    assert np.isnan(out[-1][0]).all() and np.isnan(out[-1][1]).all()
    h = src.health()
    assert not h.ok and "stale" in h.message


def test_sim_source_settings_at_run_time(cell, rng):
    assert len(cell.placements) >= 2
    other = cell.placements[1]
    src, out, steady, _ = _sim(cell, noise_m=0.0, rate_hz=100.0)
    assert src.problem("placement", "nowhere").startswith("unknown placement 'nowhere'")
    assert src.problem("noise_m", math.nan) and src.problem("rate_hz", 0.0)
    assert src.problem("placement", other.label) is None
    src.set("placement", other.label)
    q = poses_near(cell, other, 1, 1e-3, rng)[0]
    src.on_joint_state(cell.model.joint_names, q)
    src.tick()
    h1, h2 = spots_by_hand(cell, other, q)
    np.testing.assert_allclose(out[-1][0], h1[0], atol=1e-12)
    np.testing.assert_allclose(out[-1][1], h2[0], atol=1e-12)
    assert src.health().values["placement"] == other.label
    src.set("rate_hz", 1000.0)
    assert src.expected_rate_hz() == 1000.0
    with pytest.raises(InputError, match="parameter placement: unknown placement"):
        SimSpotSource(cell, lambda *a: None, placement="nowhere")
    with pytest.raises(InputError, match="parameter joint_names"):
        SimSpotSource(cell, lambda *a: None, joint_names=["a", "a", "b", "c", "d", "e"])


def test_sim_source_samples_in_its_own_thread(cell):
    got, enough = [], threading.Event()

    def emit(s1, s2, stamp):
        got.append(stamp)
        if len(got) >= 50:
            enough.set()
    src = SimSpotSource(cell, emit, rate_hz=1000.0)
    src.on_joint_state(cell.model.joint_names, cell.first_aimed_pose(cell.placements[0]))
    src.start()
    assert src.sampling()
    try:
        assert enough.wait(WAIT_S), len(got)
    finally:
        src.close()
    assert all(b > a for a, b in zip(got, got[1:]))
    assert not src.sampling()                        # closed: the thread has ended


# -- the serial device ----------------------------------------------------------------------------------

def psd2(seq, x1_um, y1_um, s1, x2_um, y2_um, s2, hh=None):
    return framed(f"PSD2,{seq},{x1_um},{y1_um},{s1},{x2_um},{y2_um},{s2}".encode(), hh)


class FakePort:
    """What pyserial's Serial gives the link: the chunks given, then nothing (like a quiet device)."""

    def __init__(self, chunks):
        self.chunks = list(chunks)
        self.idle = threading.Event()

    @property
    def in_waiting(self):
        return len(self.chunks[0]) if self.chunks else 0

    def read(self, n):
        if not self.chunks:
            self.idle.set()
            time.sleep(0.01)                         # a read timeout, as a real port has
            return b""
        return self.chunks.pop(0)

    def close(self):
        pass


def test_serial_source_parses_frames_and_counts_bad_lines():
    good = [psd2(7, 12.5, -3.25, 880, 100, 200, 900), psd2(8, -1000, 0, 50, 0.5, 0.25, 0.5),
            psd2(11, 0, 0, 10, 0, 0, 10)]                      # 9 and 10 lost on the way
    bad = [psd2(9, 1, 2, 3, 4, 5, 6, hh="00"),                  # bad_checksum
           b"PSD2,1,2,3\r\n",                                   # no_start
           b"$" + b"7" * 300 + b"\r\n",                         # too_long (the splitter's)
           framed(b"PSD2,12,x,0,1,0,0,1"),                      # not_numeric
           framed(b"PSQ,13,1,1,1,1,1,1,1,1"),                   # wrong_format: a valid frame of the other type
           psd2(14, 9000, 0, 100, 0, 0, 100)]                  # PSD1 off its active area: NaN, counted
    stream = b"".join([good[0], bad[0], bad[1], good[1], bad[2], bad[3], good[2], bad[4], bad[5]])
    chunks = [stream[i:i + 37] for i in range(0, len(stream), 37)]      # lines cut across reads
    port = FakePort(chunks)
    out, t = [], [5_000]
    src = SerialSpotSource(DeviceConfig(min_intensity=1.0), "/dev/fake", 115200,
                           lambda s1, s2, stamp: out.append((s1, s2, stamp)), opener=lambda p, b: port,
                           clock_ns=lambda: t[0])
    src.start()
    try:
        assert port.idle.wait(WAIT_S) and _wait(lambda: src.link.status().bytes_read == len(stream))
    finally:
        src.close()
    spots = [(s1, s2) for s1, s2, _ in out]
    assert len(spots) == 4
    np.testing.assert_allclose(spots[0], [(12.5e-6, -3.25e-6), (100e-6, 200e-6)], rtol=1e-12)
    assert np.isnan(spots[1][1]).all()                          # PSD2's sum 0.5 is below min_intensity
    np.testing.assert_allclose(spots[1][0], (-1000e-6, 0.0), rtol=1e-12)
    np.testing.assert_allclose(spots[2], [(0.0, 0.0), (0.0, 0.0)])
    assert np.isnan(spots[3][0]).all() and np.array_equal(spots[3][1], (0.0, 0.0))
    stamps = [s for _, _, s in out]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))      # one clock reading, still one stamp each
    drops = {k: v for k, v in src.drop_counts().items() if v}
    assert drops == {"bad_checksum": 1, "no_start": 1, "too_long": 1, "not_numeric": 1, "wrong_format": 1,
                     "off_area": 1}
    assert (src.seq.gaps, src.seq.missing) == (2, 4)           # 7, 8, 11, 14 came: 9, 10 and 12, 13 did not
    h = src.health()
    assert h.values["frames_ok"] == 4 and h.values["lines_dropped"] == 6 and h.values["dropped_too_long"] == 1


def test_serial_source_a_failing_publish_is_reported_once_and_reading_goes_on():
    frames = [psd2(k, 0, 0, 10, 0, 0, 10) for k in range(1, 7)]
    port = FakePort(frames)
    out, logged = [], []

    def emit(s1, s2, stamp):
        out.append(stamp)
        if len(out) in (2, 3):
            raise RuntimeError("publisher busy")        # twice the same: one report

    src = SerialSpotSource(DeviceConfig(), "/dev/fake", 115200, emit, opener=lambda p, b: port,
                           clock_ns=lambda: 7, log=lambda level, text: logged.append((level, text)))
    src.start()
    try:
        assert port.idle.wait(WAIT_S)
    finally:
        src.close()
    assert len(out) == 6 and src.frames == 4 and src.link.line_errors == 2
    assert src.health().values["lines_failed"] == 2
    errors = [text for level, text in logged if level == "error"]
    assert errors == ["handling a device line failed: RuntimeError: publisher busy (the next lines are read)"]


def test_serial_source_ends_quietly_when_its_owner_is_shutting_down():
    """rclpy's SIGINT handler takes the context down before the node stops the reader: a publish then
    fails. That is the shutdown, not a fault: no report, no thread traceback, the reader ends."""
    port = FakePort([psd2(k, 0, 0, 10, 0, 0, 10) for k in range(1, 5)])
    alive, out, logged, hooked = [True], [], [], []

    def emit(s1, s2, stamp):
        out.append(stamp)
        alive[0] = False
        raise RuntimeError("Failed to publish: publisher's context is invalid")

    before, threading.excepthook = threading.excepthook, hooked.append
    try:
        src = SerialSpotSource(DeviceConfig(), "/dev/fake", 115200, emit, opener=lambda p, b: port,
                               clock_ns=lambda: 7, log=lambda level, text: logged.append((level, text)),
                               alive=lambda: alive[0])
        src.start()
        src.link._thread.join(WAIT_S)
        assert not src.link._thread.is_alive()
        src.close()
    finally:
        threading.excepthook = before
    assert len(out) == 1 and hooked == [] and not [t for lv, t in logged if lv == "error"]


def test_serial_source_health_while_silent_and_without_a_port():
    port = FakePort([])
    steady = FakeSteady()
    src = SerialSpotSource(DeviceConfig(), "/dev/fake", 115200, lambda *a: None, opener=lambda p, b: port,
                           silence_timeout_s=0.5, steady=steady)
    src.start()
    try:
        assert _wait(lambda: src.link.status().state == "open")
        h = src.health()
        assert not h.ok and h.message == "port open, no valid frame yet"
        assert src.on_line(psd2(1, 0, 0, 10, 0, 0, 10), 1) and src.health().ok
        assert not src.on_line(b"$garbage\r\n", 2)
        assert not src.on_line(psd2(2, 0, 0, 10, 0, 0, 10), 0)      # a clock at 0 has not started
        assert src.frames == 1 and src.health().values["lines_before_clock"] == 1
        steady.t += 0.6
        h = src.health()
        assert not h.ok and h.message.startswith("port open, no valid frame for 0.6 s (1 lines dropped: "), h.message
    finally:
        src.close()

    def missing(p, b):
        raise OSError(2, "No such file or directory")
    src = SerialSpotSource(DeviceConfig(), "/dev/none", 115200, lambda *a: None, opener=missing, retry_s=0.05)
    src.start()
    try:
        assert _wait(lambda: src.link.status().failures >= 2)
        h = src.health()
        assert not h.ok and h.message.startswith("cannot open /dev/none") and h.values["port_state"] == "error"
    finally:
        src.close()
    assert src.problem("min_intensity", -1.0) and src.problem("min_intensity", 2.0) is None
    src.set("min_intensity", 2.0)
    assert src.config.min_intensity == 2.0


def _wait(pred, timeout=WAIT_S):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())
