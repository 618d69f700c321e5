"""A simulated position-controlled arm and its joint encoders (plain numpy, no ROS).

Everything is in *reading* space q (what the controller reads, rad); the DH
angle is q + theta_home + delta, which does not concern the drive.

* :class:`JointFollower` -- the drive: each joint tracks its target with a
  bang-bang profile under its own velocity and acceleration limits (braking
  curve of the discrete integrator, so a target at rest is reached without
  overshoot), inside the joint limits (targets beyond them are clamped and
  reported).  A target is either a set point (:meth:`~JointFollower.set_target`)
  or a timed trajectory, interpolated linearly in time and then held
  (:meth:`~JointFollower.set_trajectory`). With ``settle_s`` > 0 the arm
  rings down after each stop, like a real servo: a damped oscillation from
  the move's tracking lag, zero after ``settle_s`` (:meth:`~JointFollower.residual`).
* :class:`EncoderModel` -- what the controller reads: true + bias + white
  noise, quantised.  The bias is redrawn each time the arm comes to rest
  after a motion: the reading at a pose repeats only to within ``bias_rad``.

All arrays are vectorised over the joints.  Bad *configuration or commands*
raise :class:`~dual_psd_calib.errors.InputError` with a one-line message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.checks import non_negative, vector
from ..errors import InputError

__all__ = ["JointFollower", "EncoderModel", "bang_bang_time"]

# The ring-down after a stop (JointFollower.settle_s): it starts from the move's tracking lag, this
# long at its peak speed (0.2 ms: 9e-5 rad, tens of um at the tool, from 0.44 rad/s), and
# oscillates at a structural mode of this frequency.
SETTLE_LAG_S = 2e-4
SETTLE_HZ = 10.0


def bang_bang_time(distance_rad, max_velocity_rad_s, max_acceleration_rad_s2) -> np.ndarray:
    """Minimum time [s] to move ``distance`` from rest to rest (continuous time)."""
    D = np.abs(np.asarray(distance_rad, dtype=float))
    v = np.asarray(max_velocity_rad_s, dtype=float)
    a = np.asarray(max_acceleration_rad_s2, dtype=float)
    cruise = D >= v * v / a
    return np.where(cruise, D / v + v / a, 2.0 * np.sqrt(D / a))


@dataclass
class JointFollower:
    """A position-controlled arm: per-joint bang-bang tracking within velocity, acceleration and joint limits.

    ``max_velocity_rad_s`` and ``max_acceleration_rad_s2`` are scalars or one
    value per joint.  ``q0`` (default: 0 clamped into the limits) is where the
    arm starts, at rest; outside the limits it is an InputError.
    """

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_velocity_rad_s: np.ndarray
    max_acceleration_rad_s2: np.ndarray | float = 30.0
    q0: np.ndarray | None = None
    tolerance_rad: float = 1e-9           # snap to the target within this, when slow
    velocity_eps_rad_s: float = 1e-9      # |qd| above this counts as moving
    # After each stop the arm rings down for this long, like a real servo (0 = stops dead): see residual_rad.
    settle_s: float = 0.0

    q: np.ndarray = field(init=False)
    qd: np.ndarray = field(init=False)
    target: np.ndarray = field(init=False)            # the current (possibly moving) set point
    time_s: float = field(init=False, default=0.0)    # follower clock, advanced by step()
    settled_for_s: float = field(init=False, default=0.0)
    last_clamped: np.ndarray = field(init=False)      # joints clamped by the last command
    n_clamped: int = field(init=False, default=0)     # commands that had to be clamped

    def __post_init__(self) -> None:
        self.lower_rad = vector("lower_rad", self.lower_rad)
        n = self.lower_rad.size
        if n == 0:
            raise InputError("joint follower: needs at least one joint")
        self.upper_rad = vector("upper_rad", self.upper_rad, n)
        if not (self.lower_rad < self.upper_rad).all():
            raise InputError("joint follower: every lower joint limit must be below its upper limit")
        self.max_velocity_rad_s = self._positive_per_joint("max_velocity_rad_s", self.max_velocity_rad_s)
        self.max_acceleration_rad_s2 = self._positive_per_joint("max_acceleration_rad_s2",
                                                                self.max_acceleration_rad_s2)
        self.tolerance_rad = non_negative("tolerance_rad", self.tolerance_rad)
        self.settle_s = non_negative("settle_s", self.settle_s)
        self.velocity_eps_rad_s = non_negative("velocity_eps_rad_s", self.velocity_eps_rad_s)
        if self.q0 is None:
            q0 = np.clip(np.zeros(n), self.lower_rad, self.upper_rad)
        else:
            q0 = vector("initial joint positions", self.q0, n)
            bad = np.flatnonzero((q0 < self.lower_rad) | (q0 > self.upper_rad))
            if bad.size:
                raise InputError(f"initial joint positions: joint {bad[0] + 1} at {q0[bad[0]]:.6g} rad is outside "
                                 f"its limits [{self.lower_rad[bad[0]]:.6g}, {self.upper_rad[bad[0]]:.6g}]")
        self.q0 = q0.copy()
        self.q = q0.copy()
        self.qd = np.zeros(n)
        self.target = q0.copy()
        self.last_clamped = np.zeros(n, dtype=bool)
        self.target_velocity = np.zeros(n)              # feed-forward of a streamed set point
        self._ff_until = 0.0                            # follower time up to which it applies
        self._traj_t: np.ndarray | None = None       # absolute follower times (K,)
        self._traj_q: np.ndarray | None = None       # points (K, n)
        self._was_still = True
        self._peak_speed = np.zeros(n)                  # per joint, during the current move
        self._ring_t: float | None = None               # time since the last stop, while ringing down
        self._ring_amp = np.zeros(n)

    def _positive_per_joint(self, name: str, value) -> np.ndarray:
        v = np.broadcast_to(np.asarray(value, dtype=float), self.lower_rad.shape).copy() \
            if np.ndim(value) == 0 else vector(name, value, self.lower_rad.size)
        if not (np.isfinite(v).all() and (v > 0).all()):
            raise InputError(f"joint follower: {name} must be finite and > 0 for every joint")
        return v

    @classmethod
    def from_model(cls, model, q0=None, *, velocity_scale: float = 1.0,
                   max_acceleration_rad_s2: float = 30.0, settle_s: float = 0.0) -> "JointFollower":
        """A follower with a RobotModel's joint limits and rated speeds (times ``velocity_scale``)."""
        if not (0.0 < velocity_scale <= 1.0):
            raise InputError(f"velocity_scale must be in (0, 1], got {velocity_scale!r}")
        return cls(lower_rad=model.lower_rad, upper_rad=model.upper_rad,
                   max_velocity_rad_s=np.asarray(model.max_velocity_rad_s) * velocity_scale,
                   max_acceleration_rad_s2=max_acceleration_rad_s2, q0=q0, settle_s=settle_s)

    # ------------------------------------------------------------------ state
    @property
    def n_joints(self) -> int:
        return self.lower_rad.size

    @property
    def final_target(self) -> np.ndarray:
        """Where the arm will come to rest: the set point, or the last trajectory point."""
        return self._traj_q[-1].copy() if self._traj_q is not None else self.target.copy()

    @property
    def trajectory_active(self) -> bool:
        return self._traj_t is not None

    @property
    def at_target(self) -> bool:
        return bool((np.abs(self.final_target - self.q) <= self.tolerance_rad).all())

    @property
    def moving(self) -> bool:
        return bool(self.trajectory_active or (np.abs(self.qd) > self.velocity_eps_rad_s).any() or not self.at_target)

    # --------------------------------------------------------------- commands
    def _clamp(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = np.clip(q, self.lower_rad, self.upper_rad)
        return c, (c != q).reshape(-1, self.n_joints).any(axis=0)

    def _report(self, mask: np.ndarray) -> bool:
        self.last_clamped = mask
        clamped = bool(mask.any())
        self.n_clamped += clamped
        return clamped

    def set_target(self, q, velocity=None, hold_s: float = 0.0) -> bool:
        """Track the set point ``q`` (cancels a trajectory); True if it had to be clamped into the limits.

        ``velocity``: how fast the set point itself moves (a streamed trajectory), fed forward for the
        next ``hold_s`` seconds, so the arm follows the stream instead of stopping at every set point.
        """
        q = vector("joint target", q, self.n_joints)
        q, mask = self._clamp(q)
        self._traj_t = self._traj_q = None
        self.target = q
        if velocity is None or hold_s <= 0:
            self.target_velocity = np.zeros(self.n_joints)
        else:
            v = vector("set point velocity", velocity, self.n_joints)
            self.target_velocity = np.clip(v, -self.max_velocity_rad_s, self.max_velocity_rad_s)
            self._ff_until = self.time_s + float(hold_s)
        return self._report(mask)

    def set_trajectory(self, times_s, points) -> bool:
        """Follow ``points`` (K, n) reached at ``times_s`` (K,) after now, linearly interpolated; then hold the last.

        A first time > 0 starts from the current position.  Times must be
        finite, >= 0 and strictly increasing.  Returns True if any point had to
        be clamped into the limits.
        """
        t = vector("trajectory times", times_s)
        try:
            P = np.array(points, dtype=float).reshape(t.size, self.n_joints) if t.size else None
        except (TypeError, ValueError):
            raise InputError(f"trajectory points must be {t.size} x {self.n_joints} numbers") from None
        if P is None:
            raise InputError("trajectory: needs at least one point")
        if not np.isfinite(P).all():
            raise InputError("trajectory points have a non-finite value")
        if (t < 0).any() or (np.diff(t) <= 0).any():
            raise InputError("trajectory times must be >= 0 and strictly increasing")
        P, mask = self._clamp(P)
        if t[0] > 0:
            t = np.concatenate([[0.0], t])
            P = np.vstack([self.q, P])
        self._traj_t = self.time_s + t
        self._traj_q = P
        self.target = self._sample(self.time_s)
        return self._report(mask)

    def stop(self) -> None:
        """Cancel any command and brake to rest as fast as the limits allow."""
        brake = np.sign(self.qd) * self.qd ** 2 / (2.0 * self.max_acceleration_rad_s2)
        self._traj_t = self._traj_q = None
        self.target_velocity = np.zeros(self.n_joints)
        self.target, _ = self._clamp(self.q + brake)

    def _sample(self, t: float) -> np.ndarray:
        T, P = self._traj_t, self._traj_q
        if t >= T[-1]:
            return P[-1].copy()
        k = int(np.searchsorted(T, t, side="right"))
        if k == 0:
            return P[0].copy()
        w = (t - T[k - 1]) / (T[k] - T[k - 1])
        return P[k - 1] + w * (P[k] - P[k - 1])

    # -------------------------------------------------------------- dynamics
    def step(self, dt: float) -> None:
        """Advance the arm by ``dt`` seconds (semi-implicit Euler, one acceleration step)."""
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"step: dt must be finite and > 0, got {dt!r}")
        self.time_s += dt
        if self._traj_t is not None:
            self.target = self._sample(self.time_s)
            if self.time_s >= self._traj_t[-1]:
                self._traj_t = self._traj_q = None
        a, vmax = self.max_acceleration_rad_s2, self.max_velocity_rad_s
        vt = self.target_velocity if self.time_s <= self._ff_until else 0.0
        e = self.target - self.q
        ae = np.abs(e)
        adt = a * dt
        # The fastest speed v for this step from which braking at a, in steps of dt,
        # stops within |e|: the distance dt * sum_{j=0..m} (v - j*a*dt), m = floor(v / (a*dt)),
        # is piecewise linear in v; invert it (m = 0: land on the target in this step).
        m = np.floor(np.sqrt(0.25 + 2.0 * ae / (adt * dt)) - 0.5)
        v_brake = np.minimum(ae / (dt * (m + 1.0)) + 0.5 * adt * m, vmax)
        qd = np.clip(np.clip(vt + np.sign(e) * v_brake, -vmax, vmax), self.qd - adt, self.qd + adt)
        q = self.q + qd * dt
        # Snap when on the target and slow enough to stop within this step's acceleration.
        snap = (np.abs(self.target - q) <= self.tolerance_rad) & (np.abs(self.qd) <= adt) & (np.abs(qd) <= adt)
        self.q = np.where(snap, self.target, q)
        self.qd = np.where(snap, 0.0, qd)
        # Time at rest since the step in which the arm came to rest.
        still = not self.moving
        self.settled_for_s = self.settled_for_s + dt if (still and self._was_still) else 0.0
        if self.settle_s > 0:
            if not still:
                self._peak_speed = np.maximum(self._peak_speed, np.abs(self.qd))
                self._ring_t = None
            elif not self._was_still:               # just stopped: ring down from the move's tracking lag
                self._ring_t, self._ring_amp = 0.0, SETTLE_LAG_S * self._peak_speed
                self._peak_speed = np.zeros(self.n_joints)
            elif self._ring_t is not None:
                self._ring_t += dt
                if self._ring_t >= self.settle_s:
                    self._ring_t = None
        self._was_still = still

    @property
    def settling(self) -> bool:
        """At rest on the drive's side but still ringing down (settle_s after the stop)."""
        return self._ring_t is not None

    def residual(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) of the ring-down added to q and qd after a stop [rad, rad/s].

        A damped oscillation at SETTLE_HZ from the move's tracking lag (SETTLE_LAG_S times its peak speed,
        per joint), its envelope (1 - t/T) exp(-4 t/T) reaching exactly zero at T = settle_s.
        """
        if self._ring_t is None:
            z = np.zeros(self.n_joints)
            return z, z
        t, T, w = self._ring_t, self.settle_s, 2.0 * np.pi * SETTLE_HZ
        env = (1.0 - t / T) * np.exp(-4.0 * t / T)
        denv = (-1.0 / T - 4.0 / T * (1.0 - t / T)) * np.exp(-4.0 * t / T)
        pos = self._ring_amp * env * np.cos(w * t)
        vel = self._ring_amp * (denv * np.cos(w * t) - env * w * np.sin(w * t))
        return pos, vel


@dataclass
class EncoderModel:
    """Joint readings: true + bias + white noise, quantised to ``resolution_rad`` (0 = none).

    The bias (std ``bias_rad`` per joint) is drawn at start and redrawn each
    time the arm comes to rest after moving; the white noise (std
    ``noise_rad``) is drawn per sample.  ``seed`` seeds a numpy Generator
    (or pass ``rng``).
    """

    n_joints: int = 6
    noise_rad: float = 0.0
    bias_rad: float = 0.0
    resolution_rad: float = 0.0
    seed: int | None = None
    rng: np.random.Generator | None = None

    bias: np.ndarray = field(init=False)                # the bias now [rad]
    n_bias_draws: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if isinstance(self.n_joints, bool) or not isinstance(self.n_joints, (int, np.integer)) or self.n_joints < 1:
            raise InputError(f"encoder: n_joints must be a positive integer, got {self.n_joints!r}")
        self.noise_rad = non_negative("encoder noise_rad", self.noise_rad)
        self.bias_rad = non_negative("encoder bias_rad", self.bias_rad)
        self.resolution_rad = non_negative("encoder resolution_rad", self.resolution_rad)
        if self.rng is None:
            self.rng = np.random.default_rng(self.seed)
        self._was_moving = False
        self.redraw_bias()

    def redraw_bias(self) -> None:
        self.bias = self.rng.normal(0.0, self.bias_rad, self.n_joints) if self.bias_rad > 0 else np.zeros(self.n_joints)
        self.n_bias_draws += 1

    def quantise(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if self.resolution_rad > 0:
            return np.round(q / self.resolution_rad) * self.resolution_rad
        return q.copy()

    def read(self, q_true, moving: bool = False) -> np.ndarray:
        """One sample of the readings at true reading-space position ``q_true``."""
        if self._was_moving and not moving:
            self.redraw_bias()
        self._was_moving = bool(moving)
        q = np.asarray(q_true, dtype=float)
        if q.shape != (self.n_joints,):
            raise InputError(f"encoder: expected {self.n_joints} joint positions, got shape {q.shape}")
        r = q + self.bias
        if self.noise_rad > 0:
            r = r + self.rng.normal(0.0, self.noise_rad, self.n_joints)
        return self.quantise(r)
