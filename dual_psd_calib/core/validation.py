"""Validation of an identification: the projected beam spread before and after, k-fold cross-validation.

The paper's Section IV.b: with a set of parameters, compute the beam of
every aimed configuration of a placement, fit the common closest line,
project the beam origins onto the plane normal to it and look at the spread
(the std of their radius from the line). With the nominal model the beams of
one placement miss each other by millimetres; with good offsets they all lie
on the device's line to within the reading noise. Held-out configurations
(not used in the fit) make this an honest check: :func:`cross_validate`
deals each placement's joint sets into k folds, fits on k-1 and measures the
spread of the held-out fold, before and after.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from .geometry import closest_line_to_rays, perpendicular_basis
from .identification import IdentificationConfig, IdentificationResult, identify
from .jointsets import JointSets
from .kinematics import beam, fk
from .model import LaserMount, RobotModel

__all__ = ["CrossValidation", "Spread", "ValidationReport", "cross_validate", "cross_validation_problem",
           "per_configuration",
           "projected_spread", "spreads", "validate"]


@dataclass(frozen=True)
class Spread:
    """The beams of one placement's configurations around their common closest line."""

    placement: str
    n: int
    std_radius_m: float              # std of the radius of the projected beam origins
    rms_radius_m: float
    max_radius_m: float
    projected_m: np.ndarray          # (n, 2) the origins in the plane normal to the line (its in-plane axes)
    line_point_m: np.ndarray
    line_direction: np.ndarray


def projected_spread(model: RobotModel, q: np.ndarray, offsets_rad: np.ndarray, mount: LaserMount,
                     placement: str = "") -> Spread:
    """The spread of the beams of configurations ``q`` (n, 6) under these parameters (n >= 2)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if len(q) < 2:
        raise DataError(f"placement {placement!r}: the spread needs at least 2 configurations, got {len(q)}")
    o, d = beam(model, q, offsets_rad, mount)
    c, u = closest_line_to_rays(o, d)
    rel = o - c
    rel = rel - np.outer(rel @ u, u)                                 # onto the plane normal to the line
    xy = rel @ perpendicular_basis(u)
    r = np.linalg.norm(xy, axis=1)
    return Spread(placement, len(q), float(np.std(r)), float(np.sqrt(np.mean(r ** 2))), float(r.max()), xy, c, u)


def spreads(model: RobotModel, data: JointSets, offsets_rad: np.ndarray, mount: LaserMount) -> dict[str, Spread]:
    """:func:`projected_spread` of each placement with at least 2 joint sets."""
    out = {}
    idx = data.placement_index()
    for k, label in enumerate(data.placement_labels):
        rows = np.flatnonzero(idx == k)
        if len(rows) >= 2:
            out[label] = projected_spread(model, data.q_rad[rows], offsets_rad, mount, label)
    return out


@dataclass
class ValidationReport:
    """Spread per placement with the nominal model (before) and the identified parameters (after)."""

    before: dict[str, Spread]
    after: dict[str, Spread]

    def mean_std_radius_m(self, which: str) -> float:
        s = getattr(self, which)
        return float(np.mean([v.std_radius_m for v in s.values()])) if s else float("nan")


def validate(model: RobotModel, data: JointSets, result: IdentificationResult) -> ValidationReport:
    """The spread of ``data``'s beams before (nominal model) and after (``result``) calibration."""
    if result.model_scope == "full":     # the geometry was identified too: the calibrated model's beams
        cal = result.calibrated_model()
        return ValidationReport(before=spreads(model, data, np.zeros(6), model.laser),
                                after=spreads(cal, data, np.zeros(6), cal.laser))
    return ValidationReport(before=spreads(model, data, np.zeros(6), model.laser),
                            after=spreads(model, data, result.offsets_rad, result.mount))


def per_configuration(result: IdentificationResult, data: JointSets) -> list[dict]:
    """Per joint set: placement, the residual (norm of its 4 line deviations) [m], whitened norm, weight."""
    rows = []
    for j in range(len(data)):
        rows.append({
            "joint_set": j + 1, "placement": data.placements[j],
            "residual_m": float(np.linalg.norm(result.residuals_m[j])),
            "whitened_residual": None if result.whitened_norms is None else float(result.whitened_norms[j]),
            "weight": None if result.robust_weights is None else float(result.robust_weights[j]),
            "outlier": j in result.outliers,
        })
    return rows


@dataclass
class CrossValidation:
    """k-fold cross-validation: each fold's parameters, and the spread of its held-out joint sets."""

    k: int
    parameters: tuple[str, ...]
    fold_values: np.ndarray                       # (k, p) parameters fitted without the fold
    fold_std: np.ndarray                          # (k, p) their reported 1-sigma
    held_out_before_m: np.ndarray                 # (k,) mean std radius of the held-out beams, nominal model
    held_out_after_m: np.ndarray                  # (k,) the same with the fold's parameters
    folds: list[np.ndarray] = field(default_factory=list)   # the held-out joint-set indices of each fold

    @property
    def spread_of_values(self) -> np.ndarray:
        """Std of each parameter across the folds (compare with the reported 1-sigma)."""
        return self.fold_values.std(axis=0, ddof=1) if self.k > 1 else np.zeros(len(self.parameters))


def cross_validation_problem_of_k(k: int) -> str:
    """Why ``k`` folds cannot cross-validate any data ('' if they could)."""
    return f"cross-validation needs at least 2 folds, got {k}" if k < 2 else ""


def cross_validation_problem(data: JointSets, k: int) -> str:
    """Why ``data`` cannot be cross-validated with ``k`` folds ('' if it can).

    Each fold must hold out 2 joint sets of every placement (a spread needs 2
    beams) and leave 3 of it to fit.
    """
    if problem := cross_validation_problem_of_k(k):
        return problem
    idx = data.placement_index()
    for p, label in enumerate(data.placement_labels):
        n = int((idx == p).sum())
        if n < 2 * k or n - int(np.ceil(n / k)) < 3:
            if n < 5:
                return f"placement {label!r} has {n} joint sets: too few for cross-validation (it needs 5)"
            most = max(2, min(n // 2, n - 3))
            return (f"placement {label!r} has {n} joint sets: too few for {k} folds (each fold holds out 2 of "
                    f"every placement and leaves 3 to fit; use at most {most} folds)")
    return ""


def folds_of(data: JointSets, k: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Each placement's joint sets shuffled and dealt into k folds (so every fold holds out every placement)."""
    problem = cross_validation_problem(data, k)
    if problem:
        raise DataError(problem)
    idx = data.placement_index()
    folds: list[list[int]] = [[] for _ in range(k)]
    offset = 0
    for p in range(len(data.placement_labels)):
        rows = rng.permutation(np.flatnonzero(idx == p))
        for i, row in enumerate(rows):
            folds[(i + offset) % k].append(int(row))
        offset += len(rows)
    return [np.array(sorted(f)) for f in folds]


def cross_validate(model: RobotModel, data: JointSets, config: IdentificationConfig | None = None, k: int = 3,
                   *, rng: np.random.Generator | None = None,
                   progress: Callable[[int, int], None] | None = None) -> CrossValidation:
    """Fit on k-1 folds, measure the held-out fold's spread; ``progress(done, k)`` after each fold."""
    config = config or IdentificationConfig()
    folds = folds_of(data, k, rng if rng is not None else np.random.default_rng(0))
    values, stds, before, after = [], [], [], []
    for i, held in enumerate(folds):
        train = np.setdiff1d(np.arange(len(data)), held)
        res = identify(model, data.subset(train), config)
        values.append(res.values)
        stds.append(res.std)
        test = data.subset(held)
        rep = validate(model, test, res)
        before.append(rep.mean_std_radius_m("before"))
        after.append(rep.mean_std_radius_m("after"))
        if progress is not None:
            progress(i + 1, k)
    return CrossValidation(k, config.parameters, np.array(values), np.array(stds), np.array(before),
                           np.array(after), folds)


def design_coverage(model: RobotModel, data: JointSets, result: IdentificationResult) -> dict[str, np.ndarray]:
    """Where each joint set sits in its placement's (s, phi) design, with the identified parameters.

    s: the beam origin's position along the placement's line [m], phi: the
    flange's roll about the beam [rad], both relative to the placement's
    first joint set. Returns {"s_m", "phi_rad", "placement_index"} (N,).
    """
    s_out = np.zeros(len(data))
    phi_out = np.zeros(len(data))
    idx = data.placement_index()
    for k in range(len(data.placement_labels)):
        rows = np.flatnonzero(idx == k)
        o, d = beam(model, data.q_rad[rows], result.offsets_rad, result.mount)
        u = d.mean(axis=0)
        u /= np.linalg.norm(u)
        s = (o - o[0]) @ u
        # Roll: the flange's axis most normal to the beam, in the plane normal to the line.
        R = fk(model, data.q_rad[rows], result.offsets_rad)[:, :3, :3]
        E = perpendicular_basis(u)
        axis = R[:, :, 2] if abs(R[0, :, 2] @ u) < 0.9 else R[:, :, 1]
        ang = np.arctan2(axis @ E[:, 1], axis @ E[:, 0])
        phi = (ang - ang[0] + np.pi) % (2 * np.pi) - np.pi
        s_out[rows], phi_out[rows] = s, phi
    return {"s_m": s_out, "phi_rad": phi_out, "placement_index": idx}
