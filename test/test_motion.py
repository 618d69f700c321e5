"""Velocity- and acceleration-limited moves, streamed set points, and a follower that takes them."""

import numpy as np
import pytest

from dual_psd_calib.core.motion import LEAD_PERIODS, CommandStreamer, JointMove, MotionLimits
from dual_psd_calib.errors import InputError
from dual_psd_calib.sim.robot_sim import JointFollower, bang_bang_time


def test_single_joint_move_is_the_minimum_time_profile(model):
    lim = MotionLimits.from_model(model, velocity_scale=0.1, acceleration_scale=0.5)
    for dist in (1e-4, 0.01, 0.3, 2.0):                      # triangular and trapezoidal profiles
        q1 = np.zeros(6)
        q1[5] = dist
        mv = JointMove.plan(np.zeros(6), q1, lim)
        assert mv.duration_s == pytest.approx(
            float(bang_bang_time(dist, lim.velocity_rad_s[5], lim.acceleration_rad_s2[5])), rel=1e-12)


@pytest.mark.parametrize("scale", [0.1, 1.0])
def test_move_respects_every_joint_limit_and_stays_on_the_line(model, rng, scale):
    lim = MotionLimits.from_model(model, velocity_scale=scale, acceleration_scale=0.5)
    for _ in range(20):
        q0, q1 = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)
        mv = JointMove.plan(q0, q1, lim)
        dt = 1e-3
        t = np.arange(0.0, mv.duration_s + dt, dt)
        q = np.array([mv.sample(v) for v in t])
        v = np.diff(q, axis=0) / dt
        acc = np.diff(v, axis=0) / dt
        assert np.all(np.abs(v) <= lim.velocity_rad_s * (1 + 1e-9))
        assert np.all(np.abs(acc) <= lim.acceleration_rad_s2 * 1.01 + 1e-6)
        assert np.allclose(q[0], q0) and np.allclose(q[-1], q1)
        u = (q - q0) @ (q1 - q0) / ((q1 - q0) @ (q1 - q0))
        assert np.allclose(q, q0 + np.outer(u, q1 - q0), atol=1e-12)     # a straight line in joint space
        # Some joint is at its speed or acceleration limit: the move is as fast as the limits allow.
        assert (np.abs(v) / lim.velocity_rad_s).max() > 0.98 or (np.abs(acc) / lim.acceleration_rad_s2).max() > 0.9


def test_limits_refuse_bad_scales(model):
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(InputError):
            MotionLimits.from_model(model, velocity_scale=bad)
        with pytest.raises(InputError):
            MotionLimits.from_model(model, acceleration_scale=bad)


def _stream(model, q0, q1, scale, rate_hz=250.0, follower_acc=30.0, lag_periods=0):
    """Stream a move into a simulated arm; returns the commands and the arm's positions at each period."""
    lim = MotionLimits.from_model(model, velocity_scale=scale, acceleration_scale=0.5)
    dt = 1.0 / rate_hz
    arm = JointFollower.from_model(model, q0, max_acceleration_rad_s2=follower_acc)
    st = CommandStreamer(JointMove.plan(q0, q1, lim), lim, dt)
    cmds, arms, prev = [], [], None
    readings = [arm.q.copy()] * (lag_periods + 1)               # the reading arrives lag_periods late
    for _ in range(20000):
        q = st.next(readings[0])
        v = None if prev is None else (q - prev) / dt
        arm.set_target(q, v, 1.5 * dt)
        prev = q
        cmds.append(q)
        arm.step(dt)
        arms.append(arm.q.copy())
        readings = readings[1:] + [arm.q.copy()]
        if st.done and not arm.moving:
            break
    return lim, st, np.array(cmds), np.array(arms)


@pytest.mark.parametrize("scale", [0.1, 1.0])
def test_streamed_move_never_steps_more_than_one_period_and_never_runs_ahead(model, scale):
    q0 = np.radians([0, 0, 0, 0, 30, -170])
    q1 = np.radians([10, -5, 8, 20, 45, -200])
    lim, st, cmds, arms = _stream(model, q0, q1, scale)
    dt = 1 / 250.0
    steps = np.abs(np.diff(np.vstack([q0, cmds]), axis=0))
    assert np.all(steps <= lim.velocity_rad_s * dt * (1 + 1e-9))
    # The set point is never more than the allowed lead ahead of where the arm was when it was sent.
    ahead = np.abs(cmds[1:] - arms[:-1])
    assert np.all(ahead <= st.lead_rad + lim.velocity_rad_s * dt)
    assert np.allclose(arms[-1], q1, atol=1e-9)


def test_streamer_waits_for_an_arm_that_lags(model):
    """A slow arm (acceleration 1/10 of the stream's) and a late reading: the stream holds instead of running off."""
    q0 = np.zeros(6)
    q1 = np.radians([0, 0, 0, 0, 0, 40])
    lim, st, cmds, arms = _stream(model, q0, q1, 1.0, follower_acc=1.5, lag_periods=3)
    assert st.held > 10
    ahead = np.abs(cmds[1:] - arms[:-1])
    assert ahead.max() <= st.lead_rad.max() + LEAD_PERIODS * lim.velocity_rad_s.max() / 250.0
    assert np.allclose(arms[-1], q1, atol=1e-9)
