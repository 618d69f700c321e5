"""The aimer's decisions without ROS: when the arm has arrived (core.settling.ArrivalDetector) and
which spot halves make a pair (core.settling.SpotPairer)."""

import numpy as np
import pytest

from dual_psd_calib.core.settling import ArrivalDetector, SpotPairer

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
