"""Acquire: from a rough pose, find the device with the beam, then hand over to the servo.

The operator leaves the beam somewhere near PSD1 (within ``radius_m``) and
roughly along the line (within ``angle_rad``). Nothing is known of the
device pose, so the search is blind but bounded:

1. **PSD1.** The beam is shifted sideways (its direction kept) over a
   square-spiral grid of pitch ``pitch_m`` (below the sensor's width), nearest
   points first, until PSD1 reports a spot.
2. **PSD2.** Holding that, the beam is tilted over a spiral of directions (pitch
   ``angle_pitch_rad``) about a point ``standoff_m`` ahead of the laser (roughly
   where PSD1 is); after each tilt a sideways correction, from a 2x2 Jacobian
   measured by two small shifts, brings the PSD1 spot back to the centre.
   Once PSD2 reports a spot too, the servo takes over (:meth:`Aimer.aim`).

Every pose is a rigid motion of the flange from the start pose, solved by
IK on the nominal model (multi-turn joints nearest the current reading), and
reached through the aimer's ``move`` (velocity-limited, joint limits kept).
No pose puts the beam's point at the standoff farther than ``radius_m`` from
where it was at the start (the laser itself moves at most ``standoff_m *
angle_rad`` more, the tilt's lever arm). A search that finds nothing returns
to the start pose and says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import AimingError, KinematicsError
from .aiming import CampaignCancelled
from .geometry import perpendicular_basis, rotation
from .kinematics import beam, fk, ik


@dataclass(frozen=True)
class AcquireConfig:
    radius_m: float = 0.03               # the beam is within this of PSD1 at the start
    angle_rad: float = np.radians(3.0)   # and its direction within this of the line
    pitch_m: float = 0.006               # sideways search grid (PSD active areas are ~10 mm)
    angle_pitch_rad: float = np.radians(1.2)   # direction search grid (PSD2's spot moves ~2 x 60 mm per rad)
    standoff_m: float = 0.3              # tilts turn about this point ahead of the laser
    correction_shift_m: float = 0.001    # the two shifts that measure PSD1's response

    def __post_init__(self) -> None:
        for k in ("radius_m", "angle_rad", "pitch_m", "angle_pitch_rad", "standoff_m", "correction_shift_m"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise AimingError(f"acquire config: {k} must be positive, got {v}")


def spiral(radius: float, pitch: float) -> np.ndarray:
    """Points (K, 2) of a square grid of ``pitch`` covering the disc of ``radius``, nearest first (then by angle).

    Grid points just outside the disc are pulled onto its rim, so that no point of the disc is farther than
    pitch / sqrt(2) from a search point; (0, 0) comes first.
    """
    reach = radius + pitch / np.sqrt(2)
    n = int(np.floor(reach / pitch))
    g = np.arange(-n, n + 1) * pitch
    pts = np.array([(x, y) for x in g for y in g if np.hypot(x, y) <= reach + 1e-12])
    r = np.hypot(pts[:, 0], pts[:, 1])
    pts = np.where((r > radius)[:, None], pts * (radius / np.maximum(r, 1e-300))[:, None], pts)
    pts = np.unique(np.round(pts, 12), axis=0)
    order = np.lexsort((np.arctan2(pts[:, 1], pts[:, 0]), np.round(np.hypot(pts[:, 0], pts[:, 1]), 12)))
    return pts[order]


@dataclass
class AcquireReport:
    found: bool
    moves: int
    phase: str                                    # "psd1", "psd2" or "aimed"
    shift_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    tilt_rad: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def summary(self) -> str:
        return (f"acquired in {self.moves} moves: beam shifted {np.hypot(*self.shift_m) * 1e3:.1f} mm, tilted "
                f"{np.degrees(np.hypot(*self.tilt_rad)):.2f} deg from the start pose")


class Acquirer:
    """Runs the search on an :class:`~dual_psd_calib.core.aiming.Aimer` (its move, measure and limits)."""

    def __init__(self, aimer, config: AcquireConfig | None = None, log=None):
        self.aimer = aimer
        self.cfg = config or AcquireConfig()
        self.log = log or (lambda _m: None)
        model = aimer.model
        self.q0 = aimer.q.copy()
        self.T0 = fk(model, self.q0)
        self.o0, self.d0 = beam(model, self.q0)
        self.E = perpendicular_basis(self.d0)          # sideways directions (3, 2)
        self.moves = 0

    def pose(self, shift_m: np.ndarray, tilt_rad: np.ndarray) -> np.ndarray:
        """Readings that shift the beam sideways by E @ shift, then tilt it by tilt (about E) at the standoff."""
        w = self.E @ np.asarray(shift_m, dtype=float)
        M = np.eye(4)
        M[:3, 3] = w
        t = np.asarray(tilt_rad, dtype=float)
        angle = float(np.hypot(*t))
        if angle > 0:
            axis = self.E @ np.array([-t[1], t[0]]) / angle     # tilting towards E @ t
            R = rotation(axis, angle)
            pivot = self.o0 + w + self.cfg.standoff_m * self.d0
            Mt = np.eye(4)
            Mt[:3, :3] = R
            Mt[:3, 3] = pivot - R @ pivot
            M = Mt @ M
        sols = ik(self.aimer.model, M @ self.T0, near=self.aimer.q)
        if not len(sols):
            raise KinematicsError("the search pose leaves the robot's workspace")
        q = sols[np.argmin(np.abs(sols - self.aimer.q).max(axis=1))]
        # The beam's point at the standoff (roughly PSD1) stays within the radius; the laser itself moves
        # at most the tilt's lever arm more.
        o, d = beam(self.aimer.model, q)
        ahead = o + self.cfg.standoff_m * d
        if (np.linalg.norm(ahead - (self.o0 + self.cfg.standoff_m * self.d0)) > self.cfg.radius_m + 1e-9 or
                np.linalg.norm(o - self.o0) > self.cfg.radius_m + self.cfg.standoff_m * self.cfg.angle_rad + 1e-9):
            raise KinematicsError("the search pose is beyond the search radius")
        return q

    def _try(self, shift, tilt) -> np.ndarray | None:
        """Go to a search pose and measure; None when it cannot be reached (limit, workspace, radius)."""
        try:
            q = self.pose(shift, tilt)
            self.aimer._go(q)
        except CampaignCancelled:
            raise
        except (KinematicsError, AimingError) as exc:
            self.log(f"acquire: skipping a search pose: {exc}")
            return None
        self.moves += 1
        return np.asarray(self.aimer._measure(), dtype=float)

    def run(self) -> AcquireReport:
        e = np.asarray(self.aimer._measure(), dtype=float)
        if np.isfinite(e).all():             # both seen already: near their edges, centre them first
            shift, tilt = self._centre_both(np.zeros(2), np.zeros(2), e)
            return AcquireReport(True, self.moves, "psd2", shift, tilt)
        self.log(f"acquire: searching from [{', '.join(f'{v:.4f}' for v in self.q0)}] rad, "
                 f"{'PSD1 sees the beam' if np.isfinite(e[:2]).all() else 'no spot'}")
        try:
            return self._search(e)
        except CampaignCancelled:
            raise
        except AimingError as exc:
            self._back()
            raise AimingError(f"acquire: {exc}; back at the start pose") from None

    def _back(self) -> None:
        if np.abs(self.aimer.q - self.q0).max() > 0:
            self.aimer._go(self.q0)
            self.moves += 1

    def _search(self, e: np.ndarray) -> AcquireReport:
        cfg = self.cfg
        shift = None
        if np.isfinite(e[:2]).all():
            shift = np.zeros(2)
        else:
            for p in spiral(cfg.radius_m, cfg.pitch_m)[1:]:
                e = self._try(p, np.zeros(2))
                if e is not None and np.isfinite(e[:2]).all():
                    shift = p
                    break
        if shift is None:
            raise AimingError(f"no spot on PSD1 within {cfg.radius_m * 1e3:.0f} mm of the start beam "
                              f"({self.moves} search moves); is the device there, and the laser on?")
        self.log(f"acquire: PSD1 sees the beam after {self.moves} moves")
        if np.isfinite(e).all():
            shift, tilt = self._centre_both(shift, np.zeros(2), e)
            return AcquireReport(True, self.moves, "psd2", shift, tilt)
        J = self._psd1_response(shift)
        tilt = np.zeros(2)
        shift, e = self._centre_psd1(J, shift, tilt, e)
        for t in spiral(cfg.angle_rad, cfg.angle_pitch_rad)[1:]:
            e_new = self._try(shift, t)
            if e_new is None or not np.isfinite(e_new[:2]).all():
                continue                                  # PSD1 lost at this tilt: the next one
            shift, e_new = self._centre_psd1(J, shift, t, e_new)
            if e_new is not None and np.isfinite(e_new).all():
                self.log(f"acquire: PSD2 sees the beam after {self.moves} moves")
                shift, tilt = self._centre_both(shift, t, e_new)
                return AcquireReport(True, self.moves, "psd2", shift, tilt)
        raise AimingError(f"PSD1 sees the beam but no direction within {np.degrees(cfg.angle_rad):.1f} deg "
                          f"reaches PSD2 ({self.moves} search moves)")

    def _psd1_response(self, shift: np.ndarray) -> np.ndarray:
        """2x2: PSD1 spot per sideways shift, by two small shifts (central point = where PSD1 was found)."""
        h = self.cfg.correction_shift_m
        base = self._try(shift, np.zeros(2))
        if base is None or not np.isfinite(base[:2]).all():
            raise AimingError("PSD1's spot is lost where it was found")
        J = np.empty((2, 2))
        for k in range(2):
            for sign in (1.0, -1.0):              # at a sensor's edge one side may lose the spot
                dp = np.zeros(2)
                dp[k] = sign * h
                e = self._try(shift + dp, np.zeros(2))
                if e is not None and np.isfinite(e[:2]).all():
                    J[:, k] = (e[:2] - base[:2]) / (sign * h)
                    break
            else:
                raise AimingError("PSD1's spot is lost under a 1 mm shift either way")
        if abs(np.linalg.det(J)) < 1e-6:
            raise AimingError("PSD1's spot does not follow the beam's shifts")
        return J

    def _centre_both(self, shift, tilt, e, steps: int = 3):
        """Both spots seen, maybe at a sensor's edge: bring them near the centres before the servo probes.

        The 4x4 response of the spots to (shift, tilt) is measured by four one-sided moves (the other
        side where one loses a spot), then a few damped Newton steps; a step that loses a spot is halved.
        """
        h = np.array([0.3 * self.cfg.correction_shift_m] * 2 + [np.radians(0.03)] * 2)   # small: at an edge
        x = np.concatenate([shift, tilt])
        if np.max(np.abs(e)) < 1.5e-3:               # near enough: the servo's probing is safe from here
            return x[:2], x[2:]
        J = np.empty((4, 4))
        for k in range(4):
            for sign in (1.0, -1.0):
                dx = np.zeros(4)
                dx[k] = sign * h[k]
                ek = self._try((x + dx)[:2], (x + dx)[2:])
                if ek is not None and np.isfinite(ek).all():
                    J[:, k] = (ek - e) / (sign * h[k])
                    break
            else:
                return x[:2], x[2:]                  # at the edge of both: leave it to the servo
        for _ in range(steps):
            if np.max(np.abs(e)) < 5e-4:
                break
            try:
                step = -np.linalg.solve(J, e)
            except np.linalg.LinAlgError:
                break
            for _half in range(3):
                cand = x + step
                en = self._try(cand[:2], cand[2:])
                if en is not None and np.isfinite(en).all() and np.max(np.abs(en)) < np.max(np.abs(e)):
                    x, e = cand, en
                    break
                step = step / 2
            else:
                break
        last = self._try(x[:2], x[2:])
        if last is None or not np.isfinite(last).all():
            raise AimingError("the spots were lost while centring them")
        return x[:2], x[2:]

    def _centre_psd1(self, J, shift, tilt, e, steps: int = 2):
        """Shift the beam so PSD1's spot comes to the centre (holding the tilt); returns (shift, spots)."""
        for _ in range(steps):
            if e is None or not np.isfinite(e[:2]).all() or np.max(np.abs(e[:2])) < 5e-4:
                break
            new = shift - np.linalg.solve(J, e[:2])
            if np.hypot(*new) > self.cfg.radius_m:
                break
            e2 = self._try(new, tilt)
            if e2 is None or not np.isfinite(e2[:2]).all():
                break
            shift, e = new, e2
        return shift, e
