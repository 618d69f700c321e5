"""Pose design: aimed configurations on a line, and their predicted precision.

From a first aimed pose, the design slides the beam origin along the line
(s) and rolls the flange about it (phi); every (s, phi) is a pose with the
beam on the same line, solved by analytic IK on a chosen branch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CalibError, InputError, KinematicsError
from .geometry import rotation, unit
from .identification import IdentificationConfig, predicted_covariance
from .jointsets import JointSets
from .kinematics import beam, fk, ik, pose_beam_jacobian
from .model import LaserMount, RobotModel


@dataclass(frozen=True)
class PoseDesign:
    """An (s, phi) grid relative to the first aimed pose; s > 0 moves towards the device."""

    s_m: tuple[float, ...] = (-0.1, 0.0, 0.1)
    phi_rad: tuple[float, ...] = (-np.pi / 2, 0.0, np.pi / 2)
    wrist_margin_rad: float = np.radians(5.0)      # keep |theta_5| away from the wrist singularity
    limit_margin_rad: float = np.radians(2.0)

    def __post_init__(self) -> None:
        if not self.s_m or not self.phi_rad:
            raise InputError("pose design: s_m and phi_rad must each have at least one value")
        if not all(np.isfinite(self.s_m)) or not all(np.isfinite(self.phi_rad)):
            raise InputError("pose design: s_m and phi_rad must be finite")

    def grid(self) -> list[tuple[float, float]]:
        """(s, phi) pairs, the first pose (0, 0) first, then in a serpentine order that keeps moves short."""
        pts = []
        for i, phi in enumerate(self.phi_rad):
            ss = list(self.s_m) if i % 2 == 0 else list(self.s_m)[::-1]
            pts.extend((float(s), float(phi)) for s in ss)
        pts.sort(key=lambda p: (p != (0.0, 0.0)))
        return pts


def aim_pose(point: np.ndarray, direction: np.ndarray, s: float, phi: float,
             R_ref: np.ndarray, mount: LaserMount) -> np.ndarray:
    """Flange pose with the beam origin at point + s*direction, rolled by phi from R_ref."""
    u = unit(direction)
    R = rotation(u, phi) @ R_ref
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = point + s * u - R @ mount.origin_m
    return T


def _align(R: np.ndarray, mount: LaserMount, u: np.ndarray) -> np.ndarray:
    """R turned by the smallest rotation that puts the beam exactly along u."""
    d = R @ mount.direction
    axis = np.cross(d, u)
    s = np.linalg.norm(axis)
    return R if s < 1e-15 else rotation(axis / s, np.arctan2(s, d @ u)) @ R


def _line_frame(model, line_point, line_direction, q_first, delta, mount):
    """Where a design starts on its line: (mount, unit direction, s = 0 point, roll reference R)."""
    mount = model.laser if mount is None else mount
    u = unit(line_direction)
    p = np.asarray(line_point, dtype=float)
    T0 = fk(model, q_first, delta)
    o0 = T0[:3, 3] + T0[:3, :3] @ mount.origin_m
    return mount, u, p + ((o0 - p) @ u) * u, _align(T0[:3, :3], mount, u)


# The aimer's default campaign: s +-120 mm x roll +-90 deg about the beam.
AIMER_DESIGN = PoseDesign(s_m=(-0.12, 0.0, 0.12), phi_rad=(-np.pi / 2, 0.0, np.pi / 2))


@dataclass
class DesignedPoses:
    q_rad: np.ndarray                    # (M, 6) readings
    s_phi: list[tuple[float, float]]     # the design point of each row
    skipped: list[tuple[float, float]]   # design points with no IK solution within limits


def aimed_configurations(model: RobotModel, line_point: np.ndarray, line_direction: np.ndarray,
                         q_first: np.ndarray, design: PoseDesign, *, delta: np.ndarray | None = None,
                         mount: LaserMount | None = None, branches: str = "nearest") -> DesignedPoses:
    """Readings of the design's aimed poses on a line.

    ``q_first`` fixes the roll reference and the start of the line
    parametrisation (s = 0 is its beam origin projected on the line).
    ``branches``: "nearest" (one solution per point, closest to the previous
    pose, so the robot moves little) or "all" (every IK branch within limits).
    ``delta``/``mount`` are the kinematics to solve with: the truth when
    simulating, the nominal model when planning on a real robot.
    """
    if branches not in ("nearest", "all"):
        raise InputError("branches must be 'nearest' or 'all'")
    mount, u, start, R_ref = _line_frame(model, line_point, line_direction, q_first, delta, mount)
    rows, used, skipped = [], [], []
    prev = np.asarray(q_first, dtype=float)
    for s, phi in design.grid():
        sols = ik(model, aim_pose(start, u, s, phi, R_ref, mount), delta, near=prev)
        sols = sols[model.within_limits(sols, design.limit_margin_rad)] if len(sols) else sols
        if len(sols):
            theta5 = sols[:, 4] + model.theta_home_rad[4] + (0.0 if delta is None else delta[4])
            sols = sols[np.abs(np.sin(theta5)) > np.sin(design.wrist_margin_rad)]
        if not len(sols):
            skipped.append((s, phi))
            continue
        if branches == "all":
            rows.extend(sols)
            used.extend([(s, phi)] * len(sols))
        else:
            best = sols[np.argmin(np.abs(sols - prev).max(axis=1))]
            rows.append(best)
            used.append((s, phi))
            prev = best
    if not rows:
        raise KinematicsError("no pose of the design is reachable within the joint limits")
    return DesignedPoses(np.array(rows), used, skipped)


def beam_twist_step(model: RobotModel, q: np.ndarray, ds_m: float, dphi_rad: float, *,
                    delta: np.ndarray | None = None, mount: LaserMount | None = None) -> np.ndarray:
    """Joint step that slides the beam origin ds along the beam and rolls the flange dphi about it.

    Linearised through the robot Jacobian of the given kinematics (the
    nominal model on a real cell: no device pose is needed).
    """
    return _twist_step(*pose_beam_jacobian(model, q, delta, model.laser if mount is None else mount), ds_m, dphi_rad)


def _twist_step(T, o, d, J, ds_m, dphi_rad) -> np.ndarray:
    """beam_twist_step from the flange pose T, the beam o, d and the Jacobian J of q."""
    w = dphi_rad * d
    v = ds_m * d + np.cross(w, T[:3, 3] - o)      # rolling about the axis through o moves the flange
    dq, *_ = np.linalg.lstsq(J, np.concatenate([v, w]), rcond=None)
    return dq


def beam_motion(model: RobotModel, q: np.ndarray, ds_m: float, dphi_rad: float, *,
                delta: np.ndarray | None = None, mount: LaserMount | None = None) -> np.ndarray:
    """Readings after sliding ds along and rolling dphi about the beam, exactly (by IK).

    The flange pose is moved rigidly (roll about the beam axis through the
    beam origin, then slide along it) and solved on the IK branch nearest to
    q, so the beam of these kinematics stays on its line to round-off even
    for large steps (a linearised step leaves it at second order).
    """
    T, o, d, J = pose_beam_jacobian(model, q, delta, model.laser if mount is None else mount)
    M = np.eye(4)
    M[:3, :3] = rotation(d, dphi_rad)
    M[:3, 3] = o + ds_m * d - M[:3, :3] @ o
    guess = q + _twist_step(T, o, d, J, ds_m, dphi_rad)
    # Branches compared in unwrapped readings: joint 6 may have to cross +-180 deg.
    sols = ik(model, M @ T, delta, near=guess)
    if not len(sols):
        raise KinematicsError("the move along the beam leaves the robot's workspace")
    return sols[np.argmin(np.abs(sols - guess).max(axis=1))]


def trace_design(model: RobotModel, line_point: np.ndarray, line_direction: np.ndarray, q_first: np.ndarray,
                 design: PoseDesign, *, delta: np.ndarray | None = None, mount: LaserMount | None = None,
                 step_rad: float = np.radians(2.0)) -> DesignedPoses:
    """The design as a robot can walk it: continuously along/about the beam from ``q_first``.

    Unlike :func:`aimed_configurations` (which may jump between IK branches),
    every pose here is reached from the previous one by capped steps that
    keep the beam on the line, as the aimer moves the real robot. A design
    point whose path would come within ``design.limit_margin_rad`` of a
    joint limit, or near the wrist singularity, is skipped and the walk
    continues from the last pose reached.
    """
    mount, u, start, R_ref = _line_frame(model, line_point, line_direction, q_first, delta, mount)
    home5 = model.theta_home_rad[4] + (0.0 if delta is None else delta[4])
    rows, used, skipped = [], [], []
    q_at, sp_at = np.asarray(q_first, dtype=float), (0.0, 0.0)
    for s, phi in design.grid():
        q, (s0, phi0), ok = q_at.copy(), sp_at, True
        while ok and (abs(s - s0) > 1e-12 or abs(phi - phi0) > 1e-12):
            full = beam_twist_step(model, q, s - s0, phi - phi0, delta=delta, mount=mount)
            frac = min(1.0, step_rad / max(np.max(np.abs(full)), 1e-15))
            s0, phi0 = s0 + frac * (s - s0), phi0 + frac * (phi - phi0)
            # Snap onto the exact pose of (s0, phi0) on the branch we are on.
            guess = q + full * frac
            sols = ik(model, aim_pose(start, u, s0, phi0, R_ref, mount), delta, near=guess)
            if not len(sols):
                ok = False
                break
            q = sols[np.argmin(np.abs(sols - guess).max(axis=1))]
            ok = (np.abs(q - guess).max() < np.radians(5.0)
                  and bool(model.within_limits(q, design.limit_margin_rad))
                  and abs(np.sin(q[4] + home5)) > np.sin(design.wrist_margin_rad))
        if not ok:
            skipped.append((s, phi))
            continue
        if (s, phi) != (0.0, 0.0) or not rows:
            rows.append(q)
            used.append((s, phi))
        q_at, sp_at = q, (s, phi)
    return DesignedPoses(np.array(rows), used, skipped)


def truth_vector(offsets_rad: np.ndarray, mount: LaserMount) -> np.ndarray:
    """All ten model parameters (delta_1..6, b1, b2, oy, oz) of a robot."""
    mp = mount.params
    return np.concatenate([np.asarray(offsets_rad, dtype=float), [mp["b1"], mp["b2"], mp["oy"], mp["oz"]]])


def predicted_std(model: RobotModel, data: JointSets, offsets_rad: np.ndarray, mount: LaserMount | None = None,
                  config: IdentificationConfig | None = None) -> dict[str, float]:
    """Cramer-Rao bound (1-sigma) of each identified parameter for exact aimed joint sets."""
    config = config or IdentificationConfig()
    mount = model.laser if mount is None else mount
    cov = predicted_covariance(model, data, truth_vector(offsets_rad, mount), config)
    return {n: float(np.sqrt(cov[i, i])) for i, n in enumerate(config.parameters)}



@dataclass
class DesignChoice:
    """The best grid design found for one placement, and what it was chosen over."""

    design: PoseDesign
    criterion: str                           # "A": sum of the variances; "D": log det of the covariance
    value: float
    predicted_std: dict[str, float]          # CRLB 1-sigma of each parameter with this design
    candidates: list[tuple[float, float, float | None]]   # (s extent, phi extent, criterion or None: unreachable)


def optimise_design(model: RobotModel, q_first: np.ndarray, *, levels: tuple[int, int] = (3, 3),
                    s_extents_m: tuple[float, ...] = (0.04, 0.08, 0.12, 0.16, 0.2, 0.24),
                    phi_extents_rad: tuple[float, ...] = tuple(np.radians([30, 60, 90, 120, 150])),
                    criterion: str = "A", config: IdentificationConfig | None = None,
                    progress=None) -> DesignChoice:
    """The (s, phi) grid, symmetric about the first aimed pose, that minimises the predicted uncertainty.

    Everything is predicted with the nominal model (the offsets are what the
    campaign will find out): the beam at ``q_first`` is the line; for each
    candidate extent pair the grid ``levels`` points per axis wide is walked
    as the aimer walks it (:func:`trace_design`, joint limits and the wrist
    singularity respected); a grid with any point out of reach is rejected.
    A-optimal: the smallest sum of the parameters' CRLB variances; D-optimal:
    the smallest log-determinant of their covariance.
    """
    if criterion not in ("A", "D"):
        raise InputError(f"design criterion must be A or D, got {criterion!r}")
    n_s, n_phi = (int(v) for v in levels)
    if n_s < 2 or n_phi < 2:
        raise InputError("a design needs at least 2 levels of s and of phi")
    config = config or IdentificationConfig()
    q_first = np.asarray(q_first, dtype=float)
    o, d = beam(model, q_first)
    best = None
    candidates = []
    total = len(s_extents_m) * len(phi_extents_rad)
    for i, a in enumerate(s_extents_m):
        for j, b in enumerate(phi_extents_rad):
            design = PoseDesign(s_m=tuple(np.linspace(-a, a, n_s)), phi_rad=tuple(np.linspace(-b, b, n_phi)))
            poses = trace_design(model, o, d, q_first, design)
            value = None
            if not poses.skipped and len(poses.q_rad) == n_s * n_phi:
                sets = JointSets(poses.q_rad, ("p",) * len(poses.q_rad))
                cov = predicted_covariance(model, sets, truth_vector(np.zeros(6), model.laser), config)
                if criterion == "A":
                    value = float(np.trace(cov))
                else:
                    sign, logdet = np.linalg.slogdet(cov)
                    value = float(logdet) if sign > 0 else None
                if value is not None and (best is None or value < best[0]):
                    std = {n: float(np.sqrt(cov[k, k])) for k, n in enumerate(config.parameters)}
                    best = (value, design, std)
            candidates.append((float(a), float(b), value))
            if progress is not None:
                progress(i * len(phi_extents_rad) + j + 1, total)
    if best is None:
        raise InputError("no candidate design is reachable from this first pose within the joint limits; "
                         "aim from a pose further from the limits, or allow smaller extents")
    return DesignChoice(best[1], criterion, best[0], best[2], candidates)


@dataclass
class DesignCheck:
    """A design walked on the nominal model from an aimed pose, before anything moves."""

    reachable: list[tuple[float, float]]
    unreachable: list[tuple[float, float]]
    q_rad: np.ndarray                              # (M, 6) the predicted readings of the reachable points
    predicted_std: dict[str, float] | None         # CRLB 1-sigma of each parameter; None when not identifiable
    note: str = ""                                 # why there is no prediction

    def summary(self) -> str:
        text = f"{len(self.reachable)} of {len(self.reachable) + len(self.unreachable)} design points reachable"
        if self.unreachable:
            text += " (unreachable: " + ", ".join(
                f"s = {s:+.3f} m, phi = {np.degrees(p):+.0f} deg" for s, p in self.unreachable) + ")"
        if self.predicted_std is None:
            return text + f"; no prediction: {self.note}"
        return text + "; predicted 1-sigma " + ", ".join(
            f"{k} {np.degrees(v):.4f}" for k, v in self.predicted_std.items()) + " deg"

    def to_dict(self) -> dict:
        return {"reachable": [{"s_m": s, "phi_rad": p} for s, p in self.reachable],
                "unreachable": [{"s_m": s, "phi_rad": p} for s, p in self.unreachable],
                "q_rad": self.q_rad.tolist(),
                "predicted_std_deg": None if self.predicted_std is None else
                {k: float(np.degrees(v)) for k, v in self.predicted_std.items()},
                "note": self.note}


def check_design(model: RobotModel, q_aimed: np.ndarray, design: PoseDesign,
                 config: IdentificationConfig | None = None) -> DesignCheck:
    """Which points of ``design`` the arm can walk from the aimed pose ``q_aimed``, and what they predict.

    The line is the nominal beam at ``q_aimed`` and the walk is
    :func:`trace_design`'s (as the aimer walks it: joint limits, the wrist
    singularity, multi-turn joints); the prediction is the Cramer-Rao bound of
    one placement with the reachable points.
    """
    q_aimed = np.asarray(q_aimed, dtype=float)
    if q_aimed.shape != (6,) or not np.isfinite(q_aimed).all():
        raise InputError("check design: the aimed pose needs six finite readings [rad]")
    if not model.within_limits(q_aimed):
        raise InputError("check design: the aimed pose is outside the model's joint limits")
    o, d = beam(model, q_aimed)
    poses = trace_design(model, o, d, q_aimed, design)
    std, note = None, ""
    if len(poses.q_rad) < 3:
        note = f"{len(poses.q_rad)} reachable points; an offsets fit needs at least 3"
    else:
        try:
            std = predicted_std(model, JointSets(poses.q_rad, ("p",) * len(poses.q_rad)), np.zeros(6), model.laser,
                                config)
        except CalibError as exc:
            note = str(exc)
        else:
            if not all(np.isfinite(v) for v in std.values()):
                std, note = None, "the reachable points do not identify every offset"
    return DesignCheck(list(poses.s_phi), list(poses.skipped), poses.q_rad, std, note)
