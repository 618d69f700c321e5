"""core.recording: stillness, centred spots, placement labels."""

import numpy as np
import pytest

from dual_psd_calib.core.recording import PlacementLabels, SampleClock, SpotMonitor, StillnessDetector
from dual_psd_calib.core.refusals import Refusal
from dual_psd_calib.errors import InputError

NAMES = tuple(f"joint_{i}" for i in range(1, 7))
Q0 = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])


def feed_joints(det, t0, t1, rate, q_of_t, rng=None, noise=0.0):
    for t in np.arange(t0, t1, 1.0 / rate):
        q = q_of_t(t)
        if rng is not None:
            q = q + rng.normal(0, noise, 6)
        det.add(t, q)


# ---------------------------------------------------------------- stillness


def test_still_when_constant():
    det = StillnessDetector(0.3, 2e-5, joint_names=NAMES)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0)
    v = det.still(1.0)
    assert v and v.reason == ""
    assert np.allclose(det.mean(1.0), Q0)


def test_moving_is_not_still():
    det = StillnessDetector(0.3, 2e-5, joint_names=NAMES)
    vel = np.array([0, 0, 1e-3, 0, 0, 0])        # 1 mrad/s on joint_3
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0 + vel * t)
    v = det.still(1.0)
    assert not v
    assert "moving" in v.reason and "joint_3" in v.reason


def test_reading_noise_below_tolerance_is_still(rng):
    """Encoder noise at the sim's level (0.001 deg = 17.5 urad) is not motion; the mean averages it out."""
    det = StillnessDetector(0.3, 2e-5, joint_names=NAMES)
    for k in range(20):
        feed_joints(det, k, k + 1.0, 200, lambda t: Q0, rng, 1.745e-5)
        assert det.still(k + 1.0), det.still(k + 1.0).reason
    assert np.abs(det.mean(20.0) - Q0).max() < 1.5e-5


def test_window_not_full_then_full():
    det = StillnessDetector(0.3, 2e-5)
    assert det.still(0.0).reason == "no joint_states yet"
    feed_joints(det, 0.0, 0.1, 200, lambda t: Q0)
    v = det.still(0.1)
    assert not v and "not full" in v.reason
    feed_joints(det, 0.1, 0.35, 200, lambda t: Q0)
    assert det.still(0.35)


def test_stale_joint_states():
    det = StillnessDetector(0.3, 2e-5, max_age_s=0.2)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0)
    v = det.still(1.8)
    assert not v and "stale" in v.reason and "0.8 s old" in v.reason


def test_motion_that_stopped_inside_the_window():
    det = StillnessDetector(0.3, 2e-5)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0 + 1e-3 * min(t, 0.9))
    assert not det.still(1.0)
    feed_joints(det, 1.0, 1.4, 200, lambda t: Q0 + 9e-4)
    assert det.still(1.4)
    assert np.allclose(det.mean(1.4), Q0 + 9e-4)


def test_velocity_check():
    det = StillnessDetector(0.3, 2e-5, velocity_tol_rad_s=1e-3)
    for t in np.arange(0, 1, 0.005):
        det.add(t, Q0, velocity=[0, 0, 0, 0, 5e-3, 0])
    v = det.still(1.0)
    assert not v and "velocity" in v.reason
    for t in np.arange(1, 2, 0.005):
        det.add(t, Q0, velocity=np.zeros(6))
    assert det.still(2.0)


def test_lagging_reader_sees_a_full_window():
    """A node that is behind its stream (queue backlog) judges the window ending at its newest sample."""
    det = StillnessDetector(0.3, 2e-5, max_age_s=0.2)
    feed_joints(det, 0.0, 1.0, 200, lambda t: Q0)
    assert det.still(1.15) and np.allclose(det.mean(1.15), Q0)
    mon = SpotMonitor(5e-6, 0.2, window_s=0.3)
    feed_spots(mon, 0, 1, 500, (1e-6, 0.0), (0.0, 1e-6))
    assert mon.centred(1.15) and np.allclose(mon.mean(1.15)[0], (1e-6, 0.0))


def test_clock_going_back_restarts():
    det = StillnessDetector(0.3, 2e-5)
    feed_joints(det, 10.0, 11.0, 200, lambda t: Q0)
    det.add(0.0, Q0)
    assert "not full" in det.still(0.0).reason


# -------------------------------------------------------------------- spots


def feed_spots(mon, t0, t1, rate, s1, s2, rng=None, noise=0.0):
    for t in np.arange(t0, t1, 1.0 / rate):
        a, b = np.asarray(s1, float), np.asarray(s2, float)
        if rng is not None:
            a, b = a + rng.normal(0, noise, 2), b + rng.normal(0, noise, 2)
        mon.add(t, a, b)


def test_spots_centred_with_noise(rng):
    mon = SpotMonitor(5e-6, 0.2, window_s=0.3)
    feed_spots(mon, 0, 1, 500, (0.5e-6, 0.0), (0.0, -0.8e-6), rng, 2e-6)
    assert mon.centred(1.0)
    m1, m2 = mon.mean(1.0)
    assert abs(m1[0] - 0.5e-6) < 0.5e-6 and abs(m2[1] + 0.8e-6) < 0.5e-6


def test_spot_reasons():
    mon = SpotMonitor(5e-6, 0.2)
    assert mon.centred(0.0).reason == "no spots yet"
    feed_spots(mon, 0, 1, 500, (12.3e-6, 0.0), (0.0, 0.0))
    assert mon.centred(1.0).reason == "PSD1 spot 12.3 um off centre (tolerance 5.0 um; newest spot 2 ms old)"
    # Judged late (still within max_age_s): the refusal says how old its window is.
    assert mon.centred(1.15).reason == "PSD1 spot 12.3 um off centre (tolerance 5.0 um; newest spot 152 ms old)"
    assert mon.centred(1.8).reason == "spots stale (0.8 s old)"
    feed_spots(mon, 1, 2, 500, (0.0, 0.0), (np.nan, np.nan))
    assert mon.centred(2.0).reason == "PSD2 spot invalid (NaN)"
    feed_spots(mon, 2, 2.1, 500, (0.0, 0.0), (0.0, 0.0))
    v = mon.centred(2.1)
    assert not v and "PSD2 spot invalid (NaN)" in v.reason       # still NaN within the window
    feed_spots(mon, 2.1, 2.5, 500, (0.0, 0.0), (0.0, 0.0))
    assert mon.centred(2.5)


def test_one_psd_missing_or_stale():
    mon = SpotMonitor(5e-6, 0.2)
    mon.add_one(1, 0.0, (0.0, 0.0))
    assert mon.centred(0.0).reason == "no PSD2 spot yet"
    mon.add_one(2, 0.0, (0.0, 0.0))
    mon.add_one(1, 1.0, (0.0, 0.0))
    assert mon.centred(1.0).reason == "PSD2 spot stale (1.0 s old)"


def test_sample_clock_times_a_stream_by_its_stamps_once_they_show_they_are_on_the_receivers_clock():
    ns = 1_000_000_000
    now = 1_800_000_000 * ns                    # the receiver's clock at arrival (wall time)
    c = SampleClock()
    assert c(now - ns // 100, now) == (now - ns // 100) * 1e-9       # 10 ms of transport: the stamp
    # The receiver stalled (a slow disk): samples stamped 3 s ago arrive now. They are 3 s old, not fresh.
    assert c(now - 3 * ns, now) == (now - 3 * ns) * 1e-9 and c.lag_s == 3.0
    assert c(now + ns, now) == now * 1e-9                            # a stamp from the future: its arrival
    assert c(0, now) == now * 1e-9                                  # not stamped: its arrival
    # A stream stamped on another clock (a device's time, sim time vs wall) is timed by its arrival.
    other = SampleClock()
    for k in range(3):
        assert other(5_000 * ns + k * ns, now + k * ns) == (now + k * ns) * 1e-9
    assert not other.on_clock and other.lag_s is None and c.on_clock and c.lag_s == 3.0


def test_a_recorder_that_fell_behind_its_streams_refuses_stale_not_off_centre_or_worse():
    """Queued samples keep their times: the spot monitor and the stillness detector call them stale."""
    ns = 1_000_000_000
    t0 = 1_800_000_000 * ns
    clock_j, clock_1, clock_2 = SampleClock(), SampleClock(), SampleClock()
    det = StillnessDetector(0.2, 4e-5, joint_names=NAMES, max_age_s=1.0)
    mon = SpotMonitor(5e-6, 1.0, window_s=0.2)
    # 1 s of live streams, the spots centred; then the receiver stalls for 3 s and takes the queue: 0.5 s of
    # samples from before the stall, stamped then, all arriving within 0.1 s after it.
    for k in range(250):
        t = t0 + k * ns // 250
        det.add(clock_j(t, t + ns // 1000), Q0)
        mon.add_one(1, clock_1(t, t + ns // 1000), (0.0, 0.0))
        mon.add_one(2, clock_2(t, t + ns // 1000), (0.0, 0.0))
    late = t0 + 4 * ns
    for k in range(125):
        t, arrival = t0 + ns + k * ns // 250, late + k * ns // 1250
        det.add(clock_j(t, arrival), Q0)
        mon.add_one(1, clock_1(t, arrival), (15e-6, 0.0))      # the arm before the aim's last correction
        mon.add_one(2, clock_2(t, arrival), (15e-6, 0.0))
    now = (late + ns // 10) * 1e-9
    assert mon.centred(now).code is Refusal.STALE and det.still(now).code is Refusal.STALE
    # Timed by their arrival, the same samples looked fresh: a still arm, 15 um off centre.
    naive = SpotMonitor(5e-6, 1.0, window_s=0.2)
    for k in range(125):
        naive.add_one(1, (late + k * ns // 1250) * 1e-9, (15e-6, 0.0))
        naive.add_one(2, (late + k * ns // 1250) * 1e-9, (15e-6, 0.0))
    assert naive.centred(now).code is Refusal.OFF_CENTRE


def test_placement_labels():
    p = PlacementLabels("placement")
    assert p.current == "placement_1"
    assert p.next() == "placement_2" and p.current == "placement_2"
    assert PlacementLabels("stand").next() == "stand_2"
    with pytest.raises(InputError):
        PlacementLabels("  ")


def test_refusal_codes_are_one_enumeration_and_parse_back():
    from dual_psd_calib.core.refusals import TRANSIENT, Refusal, code_of
    values = [r.value for r in Refusal]
    assert len(values) == len(set(values)) and all(v.isidentifier() and v == v.lower() for v in values)
    for r in Refusal:
        assert code_of(r.message("whatever the text says")) is r
    assert code_of("joint set 1 (placement_1) recorded") is None and code_of("[nonsense] x") is None
    assert code_of("") is None and Refusal.MOVING in TRANSIENT and Refusal.OFF_CENTRE not in TRANSIENT


def test_verdicts_carry_their_code():
    from dual_psd_calib.core.recording import SpotMonitor, StillnessDetector
    from dual_psd_calib.core.refusals import Refusal
    det = StillnessDetector(0.3, 2e-5, max_age_s=0.2)
    assert det.still(0.0).code is Refusal.NO_DATA
    mon = SpotMonitor(5e-6, 0.2, window_s=0.3)
    assert mon.centred(0.0).code is Refusal.NO_DATA


def test_joint_state_map_rules():
    """One set of rules for joint states and joint sets (every node and bag reading use it)."""
    import pytest

    from dual_psd_calib.core.joint_state import JointStateError, JointStateMap
    names = [f"joint_{i}" for i in range(1, 7)]
    m = JointStateMap(names)
    q = m.positions(["gripper", *reversed(names)], [9.0, 6, 5, 4, 3, 2, 1])       # extra joint, any order
    assert q.tolist() == [1, 2, 3, 4, 5, 6]
    assert m.positions([], [1, 2, 3, 4, 5, 6]).tolist() == [1, 2, 3, 4, 5, 6]   # unnamed, one per joint
    assert m.velocities(names, []) is None and m.velocities(names, [1.0] * 6).tolist() == [1.0] * 6
    for bad_names, pos, text in ((names, [0.0] * 5, "5 positions for 6 joint names"),
                                 (names[:5] + ["joint_1"], [0.0] * 6, "duplicate joint names"),
                                 (names[:5], [0.0] * 5, "expected"),
                                 ([], [0.0] * 5, "without joint names"),
                                 (names, [0.0] * 5 + [float("nan")], "non-finite")):
        with pytest.raises(JointStateError, match=text):
            m.positions(bad_names, pos)
    exact = JointStateMap(names, exact=True)
    with pytest.raises(JointStateError, match="expected"):
        exact.positions(["gripper", *names], [0.0] * 7)                          # a joint set names exactly six
    with pytest.raises(JointStateError):
        exact.positions([], [0.0] * 6)
    # A reader without a joint order of its own (a bag read without a model) takes the first message's.
    first = JointStateMap.of_message(list(reversed(names)), 6, 6)
    assert first.joint_names == tuple(reversed(names)) and first.exact
    for bad_names, n, text in ((names[:5], 5, "5 joint names .* expected 6"),
                               (names[:5] + ["joint_1"], 6, "duplicate joint names"),
                               (names, 5, "5 positions for 6 joint names"),
                               ([], 6, r"6 positions without joint names \(need 6 named joints\)")):
        with pytest.raises(JointStateError, match=text):
            JointStateMap.of_message(bad_names, n, 6)


def test_the_readme_lists_every_refusal_code_and_no_other():
    """The README's table of refusal codes is the contract scripts branch on: it must match the enumeration."""
    import re
    from pathlib import Path

    from dual_psd_calib.core.refusals import Refusal

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    listed = re.findall(r"^  \| `\[([a-z_]+)\]` \|", text, flags=re.M)
    assert len(listed) == len(set(listed)), listed
    assert set(listed) == {r.value for r in Refusal}
