"""The aimer's decisions without ROS: when the arm has arrived (core.settling.ArrivalDetector),
which spot halves make a pair (core.settling.SpotPairer) and when the spots have settled or are lost
(core.settling.SpotSettler)."""

import numpy as np
import pytest

from dual_psd_calib.core.settling import ArrivalDetector, SpotPairer, SpotSettler

GOAL = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.6])
STILL = np.zeros(6)


def detector():
    return ArrivalDetector(GOAL, tolerance_rad=1e-4, still_velocity_rad_s=2e-3)


def test_two_consecutive_still_messages_at_the_goal_are_an_arrival():
    a = detector()
    assert not a.judge(1, GOAL + 5e-5, STILL)
    assert a.judge(2, GOAL - 5e-5, STILL)


def test_the_same_message_is_judged_once():
    a = detector()
    for _ in range(5):                          # woken five times, one message
        assert not a.judge(7, GOAL, STILL)
    assert a.judge(8, GOAL, STILL)


def test_motion_or_distance_resets_the_still_count():
    a = detector()
    moving = np.full(6, 3e-3)
    assert not a.judge(1, GOAL, STILL)
    assert not a.judge(2, GOAL, moving)         # passing through the goal: not still
    assert not a.judge(3, GOAL, STILL)          # counting again from one
    assert not a.judge(4, GOAL + 2e-4, STILL)   # still, but not there
    assert not a.judge(5, GOAL, STILL)
    assert a.judge(6, GOAL, STILL)


def test_no_reading_yet_is_not_there():
    a = detector()
    assert not a.judge(0, None, STILL)
    assert not a.judge(1, GOAL, STILL)
    assert a.judge(2, GOAL, STILL)


def test_pairs_by_stamp_in_either_order_and_interleaved():
    p = SpotPairer()
    assert p.add(0, 100, 1.0, 2.0) is None
    assert p.add(1, 200, 7.0, 8.0) is None              # PSD2 of the next sample first
    np.testing.assert_array_equal(p.add(0, 200, 5.0, 6.0), [5.0, 6.0, 7.0, 8.0])
    np.testing.assert_array_equal(p.add(1, 100, 3.0, 4.0), [1.0, 2.0, 3.0, 4.0])
    assert p.dropped == p.duplicates == 0


def test_a_lost_half_is_given_up_after_max_pending_and_the_rest_still_pair():
    p = SpotPairer(max_pending=3)
    p.add(0, 1, 0.1, 0.1)                               # its PSD2 half never comes
    for t in (2, 3, 4):
        assert p.add(0, t, float(t), 0.0) is None
    assert p.dropped == 1                               # the oldest, stamp 1, gone
    for t in (2, 3, 4):
        np.testing.assert_array_equal(p.add(1, t, 0.0, float(t)), [float(t), 0.0, 0.0, float(t)])
    assert p.add(1, 1, 9.0, 9.0) is None                # too late: it waits alone now


def test_a_duplicate_half_is_not_paired_with_itself():
    p = SpotPairer()
    assert p.add(0, 5, 1.0, 2.0) is None
    assert p.add(0, 5, 1.0, 2.0) is None                # the same PSD1 half again
    assert p.duplicates == 1
    np.testing.assert_array_equal(p.add(1, 5, 3.0, 4.0), [1.0, 2.0, 3.0, 4.0])


def test_nan_halves_pair_like_any_other():
    p = SpotPairer()
    p.add(1, 9, np.nan, np.nan)
    pair = p.add(0, 9, 1e-3, 2e-3)
    assert pair[:2].tolist() == [1e-3, 2e-3] and np.isnan(pair[2:]).all()


@pytest.mark.parametrize("make", [lambda: SpotPairer(max_pending=0), lambda: SpotPairer().add(2, 1, 0.0, 0.0),
                                  lambda: ArrivalDetector(GOAL, 1e-4, 2e-3, needed=0)])
def test_bad_arguments(make):
    with pytest.raises(ValueError):
        make()


def ns(t_s):
    """Header stamps [ns] of sample times t_s [s] after a wall-clock epoch (as a driver stamps them)."""
    return 1_798_000_000_000_000_000 + np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def test_spot_settler_waits_for_agreeing_blocks_and_averages_near_the_centre():
    """core.settling (the aimer's measurement): drifting blocks are not a result; settled ones are;
    near the centre three blocks are averaged."""
    t = iter(ns(np.arange(1000) * 0.004))                              # 250 Hz sample stamps

    def stamps(n):
        return [next(t) for _ in range(n)]
    far = SpotSettler(block=5, tolerance_m=4e-6, fine_below_m=2e-5)
    far.add([np.full(4, 1e-3 + k * 1e-5) for k in range(10)], stamps(10))   # drifting 50 um per block
    assert far.result() is None
    far.add([np.full(4, 1.2e-3)] * 10, stamps(10))
    assert np.allclose(far.result(), 1.2e-3)
    rng = np.random.default_rng(3)
    near = SpotSettler(block=5, tolerance_m=4e-6, fine_below_m=2e-5)
    samples = [np.full(4, 1e-6) + rng.normal(0, 1e-6, 4) for _ in range(10)]
    near.add(samples, stamps(10))
    assert near.result() is None                                       # two blocks: wait for a third
    more = [np.full(4, 1e-6) + rng.normal(0, 1e-6, 4) for _ in range(10)]
    near.add(more, stamps(10))
    out = near.result()
    assert np.allclose(out, np.mean(samples[5:] + more, axis=0))        # blocks 2..4: 15 samples
    with pytest.raises(ValueError, match="one stamp per spot pair"):
        near.add([np.zeros(4)] * 2, [0.0])


def test_spot_settler_calls_the_beam_lost_by_the_stamps_of_the_newest_blocks():
    """Lost: the newest blocks NaN over nan_confirm_s of sample stamps. A burst of NaN samples (a stalled
    device or driver catching up) or NaN samples of the arm before it stopped, leading finite ones, are
    not; nor is a device gone quiet after a NaN burst (that ends in the caller's timeout)."""
    nan, lit = np.full(4, np.nan), np.full(4, 1e-3)

    def settler():
        return SpotSettler(block=2, tolerance_m=4e-6, fine_below_m=2e-5, nan_confirm_s=0.3)
    lost = settler()
    lost.add([nan] * 60, ns(np.arange(60) * 0.004))                    # 0.236 s of NaN samples
    assert lost.result() is None
    lost.add([nan] * 20, ns(0.24 + np.arange(20) * 0.004))             # 0.316 s
    assert np.isnan(lost.result()).all()
    burst = settler()
    burst.add([nan] * 200, ns(5.0 + np.arange(200) * 1e-6))            # read at once: 0.2 ms of stamps
    assert burst.result() is None                                      # whenever it is asked
    lead = settler()
    lead.add([nan] * 80, ns(np.arange(80) * 0.004))                    # stamps over 0.32 s ...
    lead.add([np.full(4, 1e-3 + k * 1e-4) for k in range(4)], ns(0.32 + np.arange(4) * 0.004))
    assert lead.result() is None                                       # ... but finite ones follow
    lead.add([lit] * 4, ns(0.34 + np.arange(4) * 0.004))
    assert np.allclose(lead.result(), 1e-3)
    again = settler()                                                  # NaN, finite, then NaN again:
    again.add([nan] * 80 + [lit] * 2 + [nan] * 62, ns(np.arange(144) * 0.004))
    assert again.result() is None                                      # 0.244 s of the newest run
    again.add([nan] * 20, ns(0.576 + np.arange(20) * 0.004))
    assert np.isnan(again.result()).all()                              # 0.324 s of it
    one = settler()                       # PSD1 lit, PSD2 not (an acquire's first find), then a NaN burst
    psd1 = np.array([1e-3, 2e-3, np.nan, np.nan])
    one.add([psd1] * 80 + [nan] * 6, ns(np.r_[np.arange(80) * 0.004, 1.5 + np.arange(6) * 1e-4]))
    assert one.result() is None                                        # not both lost: 0.5 ms of that
    one.add([psd1] * 80, ns(1.51 + np.arange(80) * 0.004))
    out = one.result()
    assert np.allclose(out[:2], psd1[:2]) and np.isnan(out[2:]).all()
