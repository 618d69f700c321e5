"""The visual servo that aims the beam at both PSD centres, and the campaign that walks a design.

No device pose is known. The image Jacobian (4 spot coordinates per joint)
is estimated by small probing moves and refined by Broyden updates while
servoing; the law is damped least squares with optional null-space motion:

    dq = -gain * J^T (J J^T + mu^2 I)^-1 e + (I - J^+ J) z

Moves to the next pose of a design slide along and roll about the beam
with the *nominal* robot model (that needs no device pose), in capped joint
steps; the drift the model's errors cause is measured after each step and
compensated in the next, so the spots never run off the sensors.

The robot and the sensor are reached through two callables, so this runs
the same against ROS topics (the aimer node) and against a simulation:
``move(q)`` commands readings q and returns when the robot is still there;
``measure()`` returns the 4 averaged spot coordinates [m] (NaN if invalid).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import AimingError, KinematicsError
from .design import PoseDesign, beam_motion, beam_twist_step
from .geometry import line_deviation, perpendicular_basis
from .kinematics import beam, beam_jacobians
from .model import RobotModel
from .motion import JointMove, MotionLimits
from .predict import MovePredictor
from .refusals import SPOTS, Refusal


@dataclass(frozen=True)
class AimConfig:
    gain: float = 1.0
    damping_m_per_rad: float = 1e-3          # mu of the damped least squares
    tolerance_m: float = 2e-6                # aimed when every spot coordinate is within this
    max_iterations: int = 10                 # servo budget of one aim
    max_step_rad: float = np.radians(0.5)    # cap of one servo step, per joint
    probe_step_rad: float = np.radians(0.05)     # ~0.3 mm of spot motion: well above noise and readings' scatter
    move_step_rad: float = np.radians(15.0)  # largest step of a move along/about the beam, per joint
    drift_limit_m: float = 1e-3              # moves shorten their steps when the spots drift further
    limit_margin_rad: float = np.radians(1.0)
    limit_zone_rad: float = np.radians(10.0)     # null-space limit avoidance acts this close to a limit
    null_space_gain: float = 0.3                 # fraction of the zone depth corrected per servo step
    null_space_step_rad: float = np.radians(0.2)  # cap of the null-space motion per servo step
    broyden: bool = True

    def __post_init__(self) -> None:
        for k in ("gain", "damping_m_per_rad", "tolerance_m", "max_step_rad",
                  "probe_step_rad", "move_step_rad", "drift_limit_m"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise AimingError(f"aim config: {k} must be positive, got {v}")
        if self.max_iterations < 1:
            raise AimingError("aim config: max_iterations must be >= 1")


def dls_step(J: np.ndarray, e: np.ndarray, gain: float, mu: float, z: np.ndarray | None = None) -> np.ndarray:
    """Damped least-squares servo step for spot error e (4,) with image Jacobian J (4, 6)."""
    JJt = J @ J.T
    dq = -gain * J.T @ np.linalg.solve(JJt + mu ** 2 * np.eye(len(e)), e)
    if z is not None:
        Jp = np.linalg.pinv(J)
        dq = dq + (np.eye(J.shape[1]) - Jp @ J) @ z
    return dq


def cap(dq: np.ndarray, max_abs: float) -> np.ndarray:
    """Scale a joint step uniformly so no joint moves more than max_abs (direction kept)."""
    m = np.max(np.abs(dq))
    return dq if m <= max_abs else dq * (max_abs / m)


def broyden_update(J: np.ndarray, dq: np.ndarray, de: np.ndarray) -> np.ndarray:
    """Rank-one secant update: the new J maps dq exactly onto the observed de."""
    n = float(dq @ dq)
    if n < 1e-18:
        return J
    return J + np.outer(de - J @ dq, dq) / n


# A walk in predicted steps gives up (and walks the rest measuring the drift) after this many.
PREDICTED_WALK_STEPS = 8
# The deviation probe shifts the beam by this at the stations: ~0.3 mm of spot motion, as probe_step_rad.
PROBE_DEVIATION_M = 3e-4
# A probe or servo step that loses a spot is tried this many more times, each at half the step.
SHORTENED_TRIES = 2
# A deviation probe's move that loses a spot is tried again as these multiples of it (S's column k is
# the spot change over the deviation change, whichever way and however far the move went).
DEVIATION_PROBE_FALLBACKS = (1.0, -1.0, 0.5, -0.5)
# A placement's first aim tries the last placement's device sensitivity (instead of probing) when the
# nominal beam is within these of that placement's line: the device moved little.
CARRY_ANGLE_RAD = np.radians(3.0)
CARRY_DISTANCE_M = 0.02


class CampaignCancelled(AimingError):
    """A cancel request stopped the aim or campaign between two moves; the arm holds where it is."""


class RecordRefused(AimingError):
    """The recorder refused a pose, with its refusal ``code`` (None: not one of ours)."""

    def __init__(self, message: str, *, code: Refusal | None = None):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class SkippedPoint:
    s_m: float
    phi_rad: float
    reason: str

    def to_dict(self) -> dict:
        return {"s_m": self.s_m, "phi_rad": self.phi_rad, "reason": self.reason}


@dataclass
class CampaignReport:
    """What a campaign did: the design points recorded, those skipped and why, and how it ended."""

    total: int
    recorded: list[tuple[float, float]] = field(default_factory=list)
    skipped: list[SkippedPoint] = field(default_factory=list)
    cancelled: bool = False
    stopped: str = ""                     # why it ended before the last point (other than a cancel)
    moves: int = 0                        # every move of the campaign: probing, walking, predicted, servo
    probes: int = 0                       # sensitivity probes (13 moves by joints, 4 by deviations)
    iterations: int = 0                   # servo iterations
    predicted_moves: int = 0              # design points reached in one predicted move (not walked)
    motion_s: float = 0.0                 # planned motion time of all moves (0 without motion limits)

    @property
    def n_recorded(self) -> int:
        return len(self.recorded)

    def summary(self) -> str:
        text = f"{self.n_recorded} of {self.total} poses recorded"
        if self.skipped:
            text += f", {len(self.skipped)} skipped (" + "; ".join(
                f"s = {p.s_m:+.3f} m, phi = {np.degrees(p.phi_rad):+.0f} deg: {p.reason}" for p in self.skipped) + ")"
        if self.cancelled:
            text += ", cancelled"
        if self.stopped:
            text += f", stopped: {self.stopped}"
        return text

    def to_dict(self) -> dict:
        return {"total": self.total, "recorded": [{"s_m": s, "phi_rad": p} for s, p in self.recorded],
                "skipped": [p.to_dict() for p in self.skipped], "cancelled": self.cancelled,
                "stopped": self.stopped, "moves": self.moves, "probes": self.probes,
                "servo_iterations": self.iterations, "predicted_moves": self.predicted_moves,
                "motion_s": self.motion_s}


@dataclass
class AimReport:
    iterations: int
    spots_m: np.ndarray
    q: np.ndarray
    history_m: list[float] = field(default_factory=list)   # max |spot| before and after each iteration


class DeviceSensitivity:
    """Spots as a linear map S (4x4) of the beam's deviation from the aimed line.

    Every aimed pose of one placement has its beam on the same line, so how
    the spots respond to a deviation of the beam from that line is a property
    of the device alone: S is measured once (from one probed image Jacobian)
    and J(q) = S @ dDev/dq(q), with the deviation Jacobian from the nominal
    robot model, gives the image Jacobian at every other pose of the design.
    The deviation is measured at two planes ``stations_m`` ahead of the laser.
    """

    def __init__(self, model: RobotModel, q: np.ndarray, J_image: np.ndarray, stations_m=(0.3, 0.36)):
        self._set_frame(model, q, stations_m)
        self.S = J_image @ np.linalg.pinv(self.deviation_jacobian(q))

    def _set_frame(self, model: RobotModel, q: np.ndarray, stations_m) -> None:
        self.model = model
        self.stations_m = tuple(stations_m)
        o, d = beam(model, q)
        self.frame = (d, perpendicular_basis(d), o + self.stations_m[0] * d, o + self.stations_m[1] * d)

    @classmethod
    def with_S(cls, model: RobotModel, q: np.ndarray, S: np.ndarray | None,
               stations_m=(0.3, 0.36)) -> "DeviceSensitivity":
        """The frame at q with a given S (None: to be measured)."""
        new = cls.__new__(cls)
        new._set_frame(model, q, stations_m)
        new.S = S
        return new

    @classmethod
    def carried(cls, previous: "DeviceSensitivity", q: np.ndarray) -> "DeviceSensitivity":
        """The previous placement's S in a frame at q: right when the device has moved little since."""
        return cls.with_S(previous.model, q, previous.S.copy(), previous.stations_m)

    def line_distance(self, q: np.ndarray) -> tuple[float, float]:
        """(angle [rad], distance [m] at the first station) between the nominal beam at q and this frame's line."""
        o, d = beam(self.model, q)
        u, pa = self.frame[0], self.frame[2]
        angle = float(np.arccos(np.clip(d @ u, -1.0, 1.0)))
        w = o + ((pa - o) @ u) / (d @ u) * d - pa       # where the beam crosses the first station's plane
        return angle, float(np.linalg.norm(w))

    def deviation(self, q: np.ndarray) -> np.ndarray:
        """The nominal beam's deviation at q from this frame's line (4,) [m]."""
        o, d = beam(self.model, np.asarray(q)[None])
        return line_deviation(o, d, *(np.asarray(a)[None] for a in self.frame))[0][0]

    def deviation_jacobian(self, q: np.ndarray) -> np.ndarray:
        o, d, J_o, J_d, _ = beam_jacobians(self.model, np.asarray(q)[None])
        _, J = line_deviation(o, d, *(np.asarray(a)[None] for a in self.frame), J_o, J_d)
        return J[0]

    def image_jacobian(self, q: np.ndarray) -> np.ndarray:
        return self.S @ self.deviation_jacobian(q)

    def update(self, q: np.ndarray, dq: np.ndarray, de: np.ndarray) -> None:
        """Broyden update of S from an observed spot change de for the joint step dq."""
        dv = self.deviation_jacobian(q) @ dq
        self.S = broyden_update(self.S, dv, de)


class SpotsLost(AimingError):
    """A measurement found a PSD without the beam (a NaN spot) where the aimer needed both."""


def _spots_lost() -> AimingError:
    return SpotsLost("spots lost: the beam is not on both PSDs (a NaN spot); jog the robot back so the beam "
                     "hits both sensors, then aim again")


class Aimer:
    """Aiming and campaigns over a robot reached through ``move`` and ``measure``."""

    def __init__(self, model: RobotModel, config: AimConfig, move: Callable[[np.ndarray], None],
                 measure: Callable[[], np.ndarray], q0: np.ndarray,
                 log: Callable[[str], None] | None = None, cancelled: Callable[[], bool] | None = None, *,
                 predictor: MovePredictor | None = None, limits: MotionLimits | None = None,
                 prior_sensitivity: DeviceSensitivity | None = None, probe_mode: str = "joints"):
        self.model = model
        # Recorded poses -> the next move in one go (None: every move walks, measuring the drift).
        self.predictor = predictor
        self.limits = limits                     # to time the moves (the time model of a real arm)
        # The last placement's device sensitivity: tried instead of probing when the beam is near its line.
        self.prior_sensitivity = prior_sensitivity
        # Predicted moves land within tens of um, where a servo step's spot change is a few times the
        # noise: a secant update from it would corrupt S (measured on the DH-error cell: 156 servo
        # iterations for 50 poses with every update, 69 without). Only well-above-noise steps update S.
        self.broyden_min_m = 25 * config.tolerance_m if predictor is not None else 0.0
        if probe_mode not in ("joints", "deviations"):
            raise AimingError(f"probe mode must be joints or deviations, got {probe_mode!r}")
        self.probe_mode = probe_mode             # joints: 12 moves + 1 back; deviations: 4 moves
        self._cancelled = cancelled or (lambda: False)
        self.cfg = config
        self._move = move
        self._measure = measure
        self.q = np.array(q0, dtype=float)       # the last commanded readings
        self.sensitivity: DeviceSensitivity | None = None
        self.log = log or (lambda _m: None)
        self.probes = 0
        self.moves = 0
        self.iterations = 0                      # servo iterations, over every aim
        self.motion_s = 0.0                      # planned motion time of every move (with limits)
        self.predicted_moves = 0                 # moves to a design point in one go

    # -- primitives ---------------------------------------------------------------------

    def _spots(self) -> np.ndarray:
        e = self._spots_or_none()
        if e is None:
            raise _spots_lost()
        return e

    def _spots_or_none(self) -> np.ndarray | None:
        """The spots here, or None where they are lost (a NaN spot); the measurement's own errors (a
        timeout, a cancel) go through."""
        e = np.asarray(self._measure(), dtype=float)
        if e.shape != (4,) or not np.isfinite(e).all():
            return None
        if self.predictor is not None and self.sensitivity is not None:
            self.predictor.observe(self.q, e)        # every stop tells of the arm's drift
        return e

    def _check_cancel(self) -> None:
        if self._cancelled():
            raise CampaignCancelled("cancelled; the arm holds where it is")

    def _go(self, q: np.ndarray) -> None:
        self._check_cancel()
        lo = self.model.lower_rad + self.cfg.limit_margin_rad
        hi = self.model.upper_rad - self.cfg.limit_margin_rad
        if np.any(q < lo) or np.any(q > hi):
            j = int(np.flatnonzero((q < lo) | (q > hi))[0])
            raise AimingError(f"refusing to move: {self.model.joint_names[j]} would reach "
                              f"{np.degrees(q[j]):.2f} deg, within {np.degrees(self.cfg.limit_margin_rad):.1f} deg "
                              "of its limit")
        if self.limits is not None:
            self.motion_s += JointMove.plan(self.q, q, self.limits).duration_s
        self._move(q)
        self.moves += 1
        self.q = np.array(q, dtype=float)

    # -- image Jacobian -----------------------------------------------------------------

    def probe(self) -> np.ndarray:
        """Measure the image Jacobian by moving each joint +-probe_step (central differences).

        A probe that loses a spot (the beam near a sensor's edge, as an acquire may leave it) is
        tried again at half the step, twice at most.
        """
        q0 = self.q.copy()
        J = np.empty((4, 6))
        for i in range(6):
            h = self.cfg.probe_step_rad
            for _ in range(SHORTENED_TRIES + 1):
                dq = np.zeros(6)
                dq[i] = h
                self._go(q0 + dq)
                ep, em = self._spots_or_none(), None
                if ep is not None:
                    self._go(q0 - dq)
                    em = self._spots_or_none()
                if em is not None:
                    break
                h /= 2
            else:
                raise _spots_lost()
            J[:, i] = (ep - em) / (2 * h)
        self._go(q0)
        if np.linalg.matrix_rank(J, tol=1e-6 * max(np.abs(J).max(), 1e-300)) < 4:
            raise AimingError("probing found fewer than 4 independent spot motions: the beam is grazing a "
                              "sensor or the spots are saturated; move closer to the aimed pose")
        self.sensitivity = DeviceSensitivity(self.model, q0, J)
        self.probes += 1
        return J

    def probe_deviations(self) -> np.ndarray:
        """Measure the device sensitivity S by four one-sided moves that each shift the beam one way.

        J = S @ dDev/dq has only S (4x4) unknown, so four moves suffice where :meth:`probe` takes
        thirteen: move k displaces the beam by PROBE_DEVIATION_M along axis k of its deviation at the
        two stations (the minimum-norm joint step on the nominal model), and S's column k is the spot
        change over that. The arm stays at the last probe pose (the servo goes on from there).
        """
        q0 = self.q.copy()
        frame = DeviceSensitivity.with_S(self.model, q0, None)     # the frame only: S comes below
        Jd = frame.deviation_jacobian(q0)
        step = np.linalg.pinv(Jd) * PROBE_DEVIATION_M             # column k: the joint step of move k
        v0 = frame.deviation(q0)
        e0 = self._spots()
        dE, dV = np.empty((4, 4)), np.empty((4, 4))
        for k in range(4):
            # A move that loses a spot (the beam near a sensor's edge) is tried the other way, then at half.
            for f in DEVIATION_PROBE_FALLBACKS:
                q = q0 + f * step[:, k]
                self._go(q)
                if (e := self._spots_or_none()) is not None:
                    break
            else:
                raise _spots_lost()
            dE[:, k] = e - e0
            # The deviation the step really made on the nominal model: a shift at one station alone tilts
            # the beam, and the arm's second-order motion is a few % of the shift.
            dV[:, k] = frame.deviation(q) - v0
        if np.linalg.matrix_rank(dE, tol=1e-6 * max(np.abs(dE).max(), 1e-300)) < 4:
            raise AimingError("probing found fewer than 4 independent spot motions: the beam is grazing a "
                              "sensor or the spots are saturated; move closer to the aimed pose")
        frame.S = dE @ np.linalg.inv(dV)
        self.sensitivity = frame
        self.probes += 1
        return frame.S @ Jd

    def _carry_sensitivity(self) -> bool:
        """Use the previous placement's sensitivity if the device moved little; True when it is taken.

        Only when the nominal beam here is within CARRY_ANGLE_RAD and CARRY_DISTANCE_M of that placement's
        line, and one servo step with it at least halves the spots' error (the device may have turned
        about the beam, which the beam alone does not show). Otherwise the arm goes back if the spots
        were lost, and the caller probes.
        """
        prev, self.prior_sensitivity = self.prior_sensitivity, None      # one try per placement
        if prev is None:
            return False
        angle, dist = prev.line_distance(self.q)
        if angle > CARRY_ANGLE_RAD or dist > CARRY_DISTANCE_M:
            return False
        cand = DeviceSensitivity.carried(prev, self.q)
        e0 = self._spots()
        q0 = self.q.copy()
        dq = cap(dls_step(cand.image_jacobian(q0), e0, self.cfg.gain, self.cfg.damping_m_per_rad),
                 self.cfg.max_step_rad)
        self._go(q0 + dq)
        e1 = self._spots_or_none()           # (no sensitivity yet: the predictor is not told of this stop)
        if e1 is not None and np.max(np.abs(e1)) <= 0.5 * np.max(np.abs(e0)):
            if self.cfg.broyden:
                cand.update(q0, dq, e1 - e0)
            self.sensitivity = cand
            self.iterations += 1
            self.log(f"device sensitivity carried over from the last placement (beam {np.degrees(angle):.2f} deg, "
                     f"{dist * 1e3:.1f} mm from its line): no probe")
            return True
        self.log("the last placement's device sensitivity does not fit here: probing")
        if e1 is None:
            self._go(q0)
        return False

    def jacobian(self) -> np.ndarray:
        if self.sensitivity is None:
            self.probe()
        return self.sensitivity.image_jacobian(self.q)

    # -- aiming ---------------------------------------------------------------------------

    def limit_avoidance(self) -> np.ndarray:
        """Null-space motion z: push joints that are within ``limit_zone_rad`` of a limit back out.

        Sliding along or rolling about the beam leaves the spots alone, so the
        servo can use that freedom to keep the arm clear of its joint limits.
        """
        lo = self.model.lower_rad + self.cfg.limit_margin_rad
        hi = self.model.upper_rad - self.cfg.limit_margin_rad
        zone = self.cfg.limit_zone_rad
        depth_lo = np.clip(lo + zone - self.q, 0.0, None)
        depth_hi = np.clip(self.q - (hi - zone), 0.0, None)
        return self.cfg.null_space_gain * (depth_lo - depth_hi)

    def _servo(self, e: np.ndarray) -> np.ndarray:
        # Null-space motion only while still coarse: the nominal-model Jacobian is ~1 %
        # off, so sliding in the null space disturbs the spots a little.
        z = self.limit_avoidance() if np.max(np.abs(e)) > 20 * self.cfg.tolerance_m else np.zeros(6)
        z = cap(z, self.cfg.null_space_step_rad)
        dq = dls_step(self.jacobian(), e, self.cfg.gain, self.cfg.damping_m_per_rad, z if np.any(z) else None)
        return cap(dq, self.cfg.max_step_rad)

    def aim(self, tolerance_m: float | None = None, max_iterations: int | None = None, *,
            spots_m: np.ndarray | None = None) -> AimReport:
        """Servo until every spot coordinate is within tolerance; probe first if needed.

        ``spots_m``: the spots just measured where the arm is (saves a measurement).
        """
        tol = self.cfg.tolerance_m if tolerance_m is None else tolerance_m
        budget = self.cfg.max_iterations if max_iterations is None else max_iterations
        self._check_cancel()
        if self.sensitivity is None:
            if not self._carry_sensitivity():
                self.probe_deviations() if self.probe_mode == "deviations" else self.probe()
            spots_m = None
        e = self._spots() if spots_m is None or not np.isfinite(spots_m).all() else np.asarray(spots_m, float)
        history = [float(np.max(np.abs(e)))]
        it = 0
        while np.max(np.abs(e)) > tol:
            if it >= budget:
                raise AimingError(f"aiming did not converge in {budget} iterations: spots still "
                                  f"{np.max(np.abs(e)) * 1e6:.1f} um off (tolerance {tol * 1e6:.1f} um)")
            it += 1
            self.iterations += 1
            q_before = self.q.copy()
            dq = self._servo(e)
            # A step that loses a spot (from near a sensor's edge) is tried at half its length, twice at most.
            for _ in range(SHORTENED_TRIES + 1):
                self._go(q_before + dq)
                if (e_new := self._spots_or_none()) is not None:
                    break
                dq = dq / 2
            else:
                raise _spots_lost()
            if self.cfg.broyden and np.max(np.abs(e_new - e)) > self.broyden_min_m:
                self.sensitivity.update(q_before, dq, e_new - e)
            e = e_new
            history.append(float(np.max(np.abs(e))))
        return AimReport(it, e, self.q.copy(), history)

    def acquire(self, config=None):
        """From a rough pose: search until both PSDs see the beam, then aim (see :mod:`.acquire`)."""
        from .acquire import Acquirer
        rep = Acquirer(self, config, log=self.log).run()
        self.aim()
        rep.phase = "aimed"
        return rep

    def aim_or_acquire(self, config=None, on_acquired: Callable[[object], None] | None = None):
        """Aim from here; if that loses the spots, acquire from where the arm then is (the acquire
        report, also given to ``on_acquired``, or None when aiming sufficed).

        For the start of a campaign whose spots looked valid: a sample can be of a moment before (a serial
        device's samples are stamped at reception; a simulated device can see the arm late), so the arm
        may be off a sensor and the aim, or its probing, finds the spot missing. The aim's moves are a
        few mm at most, well inside the acquire's search radius.
        """
        try:
            self.aim()
            return None
        except SpotsLost:
            pass
        self.log("the first aim found a spot missing: acquiring from here")
        rep = self.acquire(config)
        if on_acquired is not None:
            on_acquired(rep)
        return rep

    def move_along_beam(self, ds_m: float, dphi_rad: float) -> int:
        """Slide/roll the beam by (ds, dphi) in capped steps, compensating the drift as it goes.

        The steps follow the nominal robot Jacobian (no device pose needed).
        Because the nominal model is off by the very offsets being calibrated,
        the true beam drifts off the line at a steady rate along the move; that
        rate (spot change per unit of the move) is measured after each step
        and fed forward, together with a servo correction of the drift so far,
        into the next step. The first step is short, to learn the rate safely.
        """
        lam, steps, retries = 0.0, 0, 0
        rate = np.zeros(4)                          # d(spots)/d(lambda) of the drift
        e = self._spots()
        cap_rad = self.cfg.move_step_rad / 4        # learning step
        while lam < 1.0 - 1e-12:
            full = beam_twist_step(self.model, self.q, (1 - lam) * ds_m, (1 - lam) * dphi_rad)
            dlam = (1 - lam) * min(1.0, cap_rad / max(np.max(np.abs(full)), 1e-15))
            try:
                step = beam_motion(self.model, self.q, dlam * ds_m, dlam * dphi_rad) - self.q
            except KinematicsError as exc:
                raise AimingError(f"cannot continue the move: {exc}") from None
            J = self.jacobian()
            target = e + rate * dlam                # where the spots would go with no correction
            corr = dls_step(J, target, self.cfg.gain, self.cfg.damping_m_per_rad)
            corr = cap(corr, self.cfg.max_step_rad)
            q_prev = self.q.copy()
            self._go(self.q + step + corr)
            try:
                e_new = self._spots()
            except AimingError:
                # The beam ran off a sensor: back to where it was seen, and shorter steps.
                if retries >= 4:
                    raise
                retries += 1
                self._go(q_prev)
                e = self._spots()
                rate = np.zeros(4)
                cap_rad = max(cap_rad / 3, np.radians(0.25))
                continue
            # Observed drift rate: what the correction did not explain.
            rate = (e_new - (e + J @ corr)) / dlam
            e = e_new
            lam += dlam
            steps += 1
            # Adapt the step to how well the drift was predicted: the spots
            # must stay well inside the sensors (a few mm).
            off = np.max(np.abs(e))
            if off > self.cfg.drift_limit_m:
                cap_rad = max(cap_rad / 2, np.radians(0.25))
            elif off < self.cfg.drift_limit_m / 4:
                cap_rad = min(cap_rad * 1.5, self.cfg.move_step_rad)
        return steps

    def move_to(self, ds_m: float, dphi_rad: float) -> np.ndarray | None:
        """From an aimed pose to the design point (ds, dphi) away: in one move where predicted, else walked.

        With a fit of the recorded poses (:class:`~dual_psd_calib.core.predict.MovePredictor`) the arm
        goes straight to the predicted aimed pose; should the spots be lost there anyway (a fit that was
        off), it comes back to where it was and walks (:meth:`move_along_beam`). Returns the spots
        measured at the end of a predicted move (None after a walk), for the servo to start from.
        """
        if self.predictor is None:
            self.move_along_beam(ds_m, dphi_rad)
            return None
        q_from = self.q.copy()
        e = self._jump(q_from, ds_m, dphi_rad)
        if e is not None:
            return e
        return self._predicted_walk(q_from, ds_m, dphi_rad)

    def _predicted_walk(self, q_from: np.ndarray, ds_m: float, dphi_rad: float) -> np.ndarray | None:
        """Towards (ds, dphi) in growing steps, each to the aimed pose the stops so far predict.

        Every stop feeds the predictor's fit (the nominal model before there is one), so each step
        lands better than the last and may be longer: x3 while the spots stay within half the drift
        limit. The first step is as short as a walk's learning step. A step that loses the spots is
        undone and shortened; after two such, 8 steps, or spots beyond twice the drift limit, the rest
        is walked (:meth:`move_along_beam`). Returns the spots at the end (None after walking the rest).
        """
        full = beam_twist_step(self.model, q_from, ds_m, dphi_rad)
        frac = min(1.0, self.cfg.move_step_rad / 4 / max(np.max(np.abs(full)), 1e-15))
        lam, lost, steps = 0.0, 0, 0
        e = None
        while lam < 1.0 - 1e-12 and steps < PREDICTED_WALK_STEPS:
            steps += 1
            nxt = min(1.0, lam + frac)
            target = self.predictor.target(q_from, nxt * ds_m, nxt * dphi_rad, self.sensitivity, nominal=True)
            if target is None:
                break
            q_back = self.q.copy()
            self._go(target)
            e_new = np.asarray(self._measure(), dtype=float)
            if not (e_new.shape == (4,) and np.isfinite(e_new).all()):
                self._go(q_back)
                lost += 1
                if lost >= 2:
                    break
                frac /= 3
                continue
            self.predictor.observe(self.q, e_new)
            lam, e = nxt, e_new
            off = np.max(np.abs(e))
            if off > 2 * self.cfg.drift_limit_m:
                break                         # the prediction is poor here: the walk measures the drift instead
            frac *= 3.0 if off < self.cfg.drift_limit_m / 2 else 1.0
        if lam < 1.0 - 1e-12:
            self.log("the predicted steps fell short (spots lost or far off): walking the rest")
            self.move_along_beam((1 - lam) * ds_m, (1 - lam) * dphi_rad)
            e = None
        return e

    def _jump(self, q_from: np.ndarray, ds_m: float, dphi_rad: float) -> np.ndarray | None:
        """One move to the predicted aimed pose (ds, dphi) from the aimed q_from; its spots, or None.

        None: no prediction, or the spots were lost there (then the arm is back where it was).
        """
        target = self.predictor.target(q_from, ds_m, dphi_rad, self.sensitivity)
        if target is None:
            return None
        q_back = self.q.copy()
        self._go(target)
        e = np.asarray(self._measure(), dtype=float)
        if e.shape == (4,) and np.isfinite(e).all():
            self.predicted_moves += 1
            self.predictor.observe(self.q, e)
            return e
        self.log("the predicted move lost the spots: back, and walking there instead")
        self._go(q_back)
        return None

    def _record_aimed(self, point: tuple[float, float], record: Callable[[tuple[float, float]], None]) -> None:
        """record(point); once more after aiming again when the recorder finds the spots off centre that the
        aim found centred: its settle window can end before the aim's last correction (a recorder whose
        streams lag on a loaded machine), or the arm crept after the aim. Seen under load: a pose skipped
        for a spot 7-12 um off (tolerance 5 um) that the aim had within 2 um."""
        try:
            record(point)
        except RecordRefused as exc:
            if exc.code not in SPOTS:
                raise
            self.log(f"{exc}: aiming again, and asking once more")
            self.aim()
            record(point)

    def run_campaign(self, design: PoseDesign, record: Callable[[tuple[float, float]], None],
                     progress: Callable[[int, int, tuple[float, float]], None] | None = None, *,
                     min_poses: int = 5, on_skip: Callable[[SkippedPoint], None] | None = None,
                     auto_acquire: bool = False, acquire_config=None,
                     on_acquired: Callable[[object], None] | None = None) -> CampaignReport:
        """Aim, record, and walk the (s, phi) design from the current pose.

        A point that cannot be done (a limit ahead, out of reach, aiming not
        converging, spots lost, the recorder refusing) is skipped: the arm goes
        back to the last recorded pose, re-aims there, and the walk goes on with
        the next point. It fails (AimingError) when the first pose cannot be
        aimed, or when fewer than ``min_poses`` were recorded; a cancel ends it
        between two moves with what was recorded.

        ``auto_acquire``: the first pose's aim is :meth:`aim_or_acquire` (with ``acquire_config``): spots
        that looked valid at the start can be of a moment ago, and a first aim that finds one missing then
        acquires from where the arm is instead of failing the campaign. ``on_acquired`` gets that
        acquire's report.
        """
        points = design.grid()
        rep = CampaignReport(total=len(points))
        start = (self.moves, self.probes, self.iterations, self.motion_s, self.predicted_moves)
        if self.predictor is not None:
            self.predictor.start_placement()      # a new line; the offsets fit so far carries over
        s0, phi0 = 0.0, 0.0                     # where the arm is, in design coordinates: the last good pose
        q_good = None
        for k, (s, phi) in enumerate(points):
            try:
                e = None
                if (s, phi) != (s0, phi0):
                    e = self.move_to(s - s0, phi - phi0)
                if k == 0 and auto_acquire:          # the first pose: the spots seen so far may be stale
                    self.aim_or_acquire(acquire_config, on_acquired)
                else:
                    self.aim(spots_m=e)
                self._record_aimed((s, phi), record)
                if self.predictor is not None:
                    self.predictor.add(self.q)
            except CampaignCancelled:
                rep.cancelled = True
                break
            except AimingError as exc:
                if q_good is None:
                    raise AimingError(f"pose {k + 1}/{len(points)} (s = {s:+.3f} m, phi = {np.degrees(phi):+.0f} deg),"
                                      f" the first of the campaign: {exc}") from None
                skip = SkippedPoint(s, phi, str(exc))
                rep.skipped.append(skip)
                self.log(f"skipped pose {k + 1}/{len(points)} (s = {s:+.3f} m, phi = {np.degrees(phi):+.0f} deg): "
                         f"{exc}")
                if on_skip is not None:
                    on_skip(skip)
                try:
                    self._go(q_good)             # back to the last good pose, and on the line again
                    self.aim()
                except CampaignCancelled:
                    rep.cancelled = True
                    break
                except AimingError as back:
                    rep.stopped = f"could not return to the last recorded pose: {back}"
                    break
                continue
            s0, phi0, q_good = s, phi, self.q.copy()
            rep.recorded.append((s, phi))
            if progress is not None:
                progress(k + 1, len(points), (s, phi))
        rep.moves, rep.probes, rep.iterations, rep.motion_s, rep.predicted_moves = (
            self.moves - start[0], self.probes - start[1], self.iterations - start[2],
            self.motion_s - start[3], self.predicted_moves - start[4])
        if not rep.cancelled and rep.n_recorded < min_poses:
            raise AimingError(f"campaign failed: {rep.summary()}; at least {min_poses} are needed "
                              "(min_poses_per_placement)")
        return rep
