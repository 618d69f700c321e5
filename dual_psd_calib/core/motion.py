"""Motion a real driver can take: velocity- and acceleration-limited joint moves, streamed as set points.

A real forward command controller in front of ABB EGM passes every set point
straight to the arm, so a move must arrive as a dense stream of set points
that the arm can follow: :class:`JointMove` is a straight line in joint
space with a trapezoidal (or triangular) speed profile under per-joint
limits, :class:`CommandStreamer` turns it into one set point per control
period and holds back whenever the arm lags, so that no set point is more
than a few periods' motion ahead of the reading. The same limits time the
points of a ``JointTrajectory``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .checks import vector

# A set point may lead the reading by this many periods of motion at the scaled speed.
LEAD_PERIODS = 4


@dataclass(frozen=True)
class MotionLimits:
    """Per-joint speed and acceleration limits of the motion the aimer commands."""

    velocity_rad_s: np.ndarray
    acceleration_rad_s2: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.velocity_rad_s, dtype=float).reshape(-1)
        a = np.asarray(self.acceleration_rad_s2, dtype=float).reshape(-1)
        if v.shape != a.shape or not (np.isfinite(v).all() and np.isfinite(a).all() and (v > 0).all()
                                      and (a > 0).all()):
            raise InputError("motion limits: velocities and accelerations must be finite, > 0, one per joint")
        object.__setattr__(self, "velocity_rad_s", v)
        object.__setattr__(self, "acceleration_rad_s2", a)

    @classmethod
    def from_model(cls, model, velocity_scale: float = 0.1, acceleration_scale: float = 0.5) -> "MotionLimits":
        """The model's rated speeds and acceleration limits, scaled (0 < scale <= 1)."""
        for name, s in (("velocity_scale", velocity_scale), ("acceleration_scale", acceleration_scale)):
            if not (isinstance(s, (int, float)) and math.isfinite(s) and 0.0 < s <= 1.0):
                raise InputError(f"{name} must be in (0, 1], got {s!r}")
        return cls(np.asarray(model.max_velocity_rad_s) * velocity_scale,
                   np.asarray(model.max_acceleration_rad_s2) * acceleration_scale)


@dataclass(frozen=True)
class JointMove:
    """Rest-to-rest straight line q0 -> q1 in joint space; the joint nearest its limits sets the pace."""

    q0: np.ndarray
    q1: np.ndarray
    duration_s: float
    _accel_s: float          # duration of the acceleration (and of the braking) phase
    _speed: float            # peak rate of the path parameter [1/s]

    @classmethod
    def plan(cls, q0, q1, limits: MotionLimits) -> "JointMove":
        q0 = vector("move start", q0)
        q1 = vector("move goal", q1, q0.size)
        dist = np.abs(q1 - q0)
        moving = dist > 0
        if not moving.any():
            return cls(q0, q1, 0.0, 0.0, 0.0)
        # Path parameter u in [0, 1]: joint i moves dist_i * u, so u's limits are the tightest ratio.
        vu = float(np.min(limits.velocity_rad_s[moving] / dist[moving]))
        au = float(np.min(limits.acceleration_rad_s2[moving] / dist[moving]))
        if vu * vu / au >= 1.0:                      # never reaches full speed: triangle
            ta = math.sqrt(1.0 / au)
            return cls(q0, q1, 2 * ta, ta, au * ta)
        ta = vu / au
        return cls(q0, q1, 1.0 / vu + ta, ta, vu)

    def progress(self, t: float) -> float:
        """Path parameter u(t) in [0, 1]."""
        T, ta, v = self.duration_s, self._accel_s, self._speed
        if T == 0.0 or t >= T:
            return 1.0
        if t <= 0.0:
            return 0.0
        a = v / ta
        if t < ta:
            return 0.5 * a * t * t
        if t > T - ta:
            return 1.0 - 0.5 * a * (T - t) ** 2
        return 0.5 * a * ta * ta + v * (t - ta)

    def sample(self, t: float) -> np.ndarray:
        return self.q0 + self.progress(t) * (self.q1 - self.q0)

    def timed_points(self, period_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(times (K,), points (K, n)) every ``period_s`` after the start, the goal last at ``duration_s``."""
        if not (period_s > 0):
            raise InputError("move: the sampling period must be > 0")
        k = max(1, math.ceil(self.duration_s / period_s - 1e-9))
        t = np.minimum(np.arange(1, k + 1) * period_s, self.duration_s)
        t[-1] = self.duration_s
        return t, np.array([self.sample(v) for v in t])


class CommandStreamer:
    """One set point per control period along a move, never running ahead of the arm.

    ``next(reading)`` returns the set point to publish now: the move advanced
    by one period, unless that point would be more than ``lead_rad`` (per
    joint: LEAD_PERIODS periods at the limit speed, plus ``slack_rad`` for
    the readings' noise) from the reading, in which case the last set point is
    repeated until the arm catches up. ``done`` once the goal has been sent.
    """

    def __init__(self, move: JointMove, limits: MotionLimits, period_s: float, slack_rad: float = 1e-3):
        if not (period_s > 0):
            raise InputError("command streamer: the period must be > 0")
        self.move = move
        self.period_s = float(period_s)
        self.lead_rad = LEAD_PERIODS * limits.velocity_rad_s * self.period_s + slack_rad
        self.t = 0.0
        self.last = move.q0.copy()
        self.held = 0                              # periods the stream waited for the arm

    @property
    def done(self) -> bool:
        return self.t >= self.move.duration_s

    def next(self, reading: np.ndarray | None) -> np.ndarray:
        if self.done:
            return self.move.q1.copy()
        t = min(self.t + self.period_s, self.move.duration_s)
        q = self.move.sample(t)
        if reading is not None and np.any(np.abs(q - np.asarray(reading)) > self.lead_rad):
            self.held += 1
            return self.last.copy()
        self.t, self.last = t, q
        return q.copy()
