"""Identification of joint zero offsets (and optionally the laser mount).

Two residual formulations share one Gauss-Newton / Levenberg-Marquardt
solver:

* ``symmetric`` (default): per device placement an unknown line; per joint
  set the beam's deviation from that line at two stations along it (4
  numbers, metres), weighted by its covariance C_j = s_psd^2 I +
  s_q^2 J_q J_q^T. The line parameters enter linearly, so they are
  eliminated exactly (variable projection) and the solver iterates over the
  kinematic parameters only.
* ``paper``: the ratio residuals of the paper's eqs. (9)-(12), configuration
  1 of each placement as the reference; kept to reproduce the paper.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Callable, Mapping, NamedTuple

import numpy as np

from ..errors import CalibError, DataError, IdentificationError
from . import kinematics
from .geometry import line_deviation_cm, perpendicular_basis, unit
from .jointsets import JointSets
from .kinematics import beam, corrected_model
from .model import LaserMount, RobotModel

# The geometry (full model scope): additive corrections to the model's a, alpha, d and Hayati beta of
# each link, after the ten offset/mount parameters.
GEOMETRY_PARAMETERS = tuple(f"{k}_{i}" for k in ("a", "alpha", "d", "beta") for i in range(1, 7))
ALL_PARAMETERS = ("delta_1", "delta_2", "delta_3", "delta_4", "delta_5", "delta_6", "b1", "b2", "oy", "oz") \
    + GEOMETRY_PARAMETERS
_N_CORE = 10
OFFSET_PARAMETERS = ALL_PARAMETERS[1:6]
# delta_6 and b1 are exactly confounded (joint 6 turns about the flange Z),
# so the mount adds b2, oy, oz only.
MOUNT_PARAMETERS = OFFSET_PARAMETERS + ("b2", "oy", "oz")
METHODS = ("symmetric", "paper")
LOSSES = ("linear", "huber", "cauchy")
# A joint set whose whitened residual (4 numbers, unit variance each under the noise model) has a
# norm above this does not fit: sqrt of the 99.9 % quantile of chi-square with 4 degrees of freedom.
OUTLIER_THRESHOLD = float(np.sqrt(18.4668))
_INDEX = {n: i for i, n in enumerate(ALL_PARAMETERS)}
# Above this condition number of the whitened Jacobian we warn: a good
# design (several placements, s and roll spread) stays below 10.
COND_WARNING = 30.0
COND_WARNING_FULL = 1000.0
# Zero offsets beyond this are implausible (wrong model or joint order, or a
# far-off minimum such as delta_6 + 180 deg, which reverses the beam on its line).
_MAX_PLAUSIBLE_OFFSET = np.radians(20.0)
# Steps below this (rad or m) are taken without a line search.
_TRUST_STEP = 1e-8
# A first step from afar is taken without its line search (the switch, for the tests that compare with the
# fit without it), judged by the cost at the next linearisation where that is at most this fraction of the one
# before (see identify).
_DEFER_FIRST_LINE_SEARCH = True
_DECISIVE_DECREASE = 0.5
# The noise weights are recomputed when the parameters moved more than this since (rad or m).
_WEIGHT_REFRESH = 1e-7


@dataclass(frozen=True)
class IdentificationConfig:
    parameters: tuple[str, ...] = OFFSET_PARAMETERS
    method: str = "symmetric"
    sigma_q_rad: float | None = None          # None: the model's encoder_noise_rad
    sigma_psd_m: float = 2e-6
    weighted: bool = True
    max_iterations: int = 100
    # Converged when the largest Gauss-Newton step component is below this
    # (rad or m); GN converges quadratically here, so the error left after
    # that step is orders of magnitude smaller still. The step after the last
    # one taken is mostly predicted without linearising again (see _next_step).
    step_tolerance: float = 1e-10
    # Where the residual is measured, along each line, from the most forward
    # laser position: PSD1 (the clearance left at the closest pose) and the
    # mirror image of PSD2 (PSD1 + the device's separation). Matching the
    # device makes the PSD-noise weighting right (Monte Carlo = CRLB).
    station_offsets_m: tuple[float, float] = (0.18, 0.24)
    rank_tolerance: float = 1e-7              # relative singular value of the scaled Jacobian
    initial: Mapping[str, float] = field(default_factory=dict)
    # Robust fitting (symmetric method): the loss of each joint set's whitened residual norm z,
    # applied by iteratively reweighted least squares. linear: z^2; huber: quadratic up to
    # loss_scale, linear beyond; cauchy: log(1 + (z / loss_scale)^2), which all but ignores gross outliers.
    loss: str = "linear"
    loss_scale: float = 3.0
    outlier_threshold: float = OUTLIER_THRESHOLD

    def __post_init__(self) -> None:
        unknown = [p for p in self.parameters if p not in _INDEX]
        if unknown:
            raise DataError(f"unknown parameter(s) {', '.join(unknown)}; choose from {', '.join(ALL_PARAMETERS)}")
        if len(set(self.parameters)) != len(self.parameters) or not self.parameters:
            raise DataError("parameters must be a non-empty list without repeats")
        if self.method not in METHODS:
            raise DataError(f"unknown method '{self.method}'; choose from {', '.join(METHODS)}")
        if not (self.sigma_psd_m > 0 and (self.sigma_q_rad is None or self.sigma_q_rad >= 0)):
            raise DataError("noise levels must be positive (sigma_psd_m > 0, sigma_q_rad >= 0)")
        a, b = self.station_offsets_m
        if not b > a:
            raise DataError("station_offsets_m must be increasing")
        bad = [k for k in self.initial if k not in _INDEX]
        if bad:
            raise DataError(f"unknown initial value(s) for {', '.join(bad)}")
        if self.loss not in LOSSES:
            raise DataError(f"unknown loss '{self.loss}'; choose from {', '.join(LOSSES)}")
        if self.loss != "linear" and self.method != "symmetric":
            raise DataError(f"the {self.loss} loss needs the symmetric method (the paper's ratios are not whitened)")
        if not (np.isfinite(self.loss_scale) and self.loss_scale > 0 and np.isfinite(self.outlier_threshold)
                and self.outlier_threshold > 0):
            raise DataError("loss_scale and outlier_threshold must be positive")

    def sigma_q_for(self, model: RobotModel) -> float:
        """The joint reading sigma [rad] a fit uses: ``sigma_q_rad``, or the model's encoder noise."""
        return model.encoder_noise_rad if self.sigma_q_rad is None else self.sigma_q_rad

    @classmethod
    def from_options(cls, **options) -> "IdentificationConfig":
        """The configuration of the user-facing options (:data:`OPTION_DEFAULTS` where not given): the
        CLI's identify/validate/report and the calibration_service's parameters build it here (one set
        of defaults and checks).

        ``sigma_q_rad`` None: the model's encoder noise. The residual's stations are PSD1
        (``psd1_clearance_m`` beyond the most forward laser position) and PSD2's mirror image
        ``separation_m`` further on.
        """
        unknown = sorted(set(options) - set(OPTION_DEFAULTS))
        if unknown:
            raise TypeError(f"from_options: unknown option(s) {', '.join(unknown)}")
        o = {**OPTION_DEFAULTS, **options}
        for name in ("sigma_psd_m", "psd1_clearance_m", "separation_m", "loss_scale"):
            v = o[name]
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise DataError(f"{name} must be a positive number, got {v}")
        sigma_q_rad = o["sigma_q_rad"]
        if sigma_q_rad is not None and not (np.isfinite(sigma_q_rad) and sigma_q_rad >= 0):
            raise DataError(f"sigma_q_rad must be a non-negative number, got {sigma_q_rad}")
        clearance = float(o["psd1_clearance_m"])
        return cls(parameters=MOUNT_PARAMETERS if o["estimate_mount"] else OFFSET_PARAMETERS, method=o["method"],
                   sigma_q_rad=None if sigma_q_rad is None else float(sigma_q_rad), sigma_psd_m=float(o["sigma_psd_m"]),
                   station_offsets_m=(clearance, clearance + float(o["separation_m"])),
                   loss=o["loss"], loss_scale=float(o["loss_scale"]))


_FIELDS = {f.name: f.default for f in dataclasses.fields(IdentificationConfig)}
# The user-facing options at the dataclass's defaults, so that these are the one place: from_options
# fills in what is not given, the CLI's options and the calibration_service's parameters take theirs
# (and their help texts) from here.
OPTION_DEFAULTS: Mapping[str, object] = MappingProxyType({
    "estimate_mount": set(MOUNT_PARAMETERS) <= set(_FIELDS["parameters"]),
    "method": _FIELDS["method"],
    "sigma_q_rad": _FIELDS["sigma_q_rad"],
    "sigma_psd_m": _FIELDS["sigma_psd_m"],
    "psd1_clearance_m": _FIELDS["station_offsets_m"][0],
    "separation_m": round(_FIELDS["station_offsets_m"][1] - _FIELDS["station_offsets_m"][0], 12),
    "loss": _FIELDS["loss"],
    "loss_scale": _FIELDS["loss_scale"],
})


@dataclass
class IdentificationResult:
    method: str
    parameters: tuple[str, ...]
    values: np.ndarray                 # estimated parameters, SI (rad, m, dimensionless b)
    offsets_rad: np.ndarray            # all six delta (non-estimated ones at their fixed value)
    mount: LaserMount
    mount_estimated: bool
    converged: bool
    iterations: int
    covariance: np.ndarray
    std: np.ndarray
    correlation: np.ndarray
    singular_values: np.ndarray
    condition_number: float
    observability: dict[str, float]
    rank: int
    unobservable: list[str]
    residuals_m: np.ndarray            # (N, 4) per joint set, line parameters eliminated
    residual_rms_m: float
    variance_factor: float
    cost_history: list[float]
    lm_steps: int                      # Levenberg-Marquardt fallbacks taken (0: pure Gauss-Newton)
    lines: dict[str, tuple[np.ndarray, np.ndarray]]
    n_joint_sets: int
    n_placements: int
    joint_names: tuple[str, ...]
    warnings: list[str]
    loss: str = "linear"
    whitened_norms: np.ndarray | None = None   # (N,) per joint set, with the noise model's weights
    robust_weights: np.ndarray | None = None   # (N,) the loss's final weights (1: full weight)
    outliers: list[int] = field(default_factory=list)   # indices of the joint sets that do not fit
    # The chi-square test of the fit: {passed, statistic, dof, threshold}; None where it does not apply
    # (the paper's unweighted ratios, an unweighted fit).
    adequacy: dict | None = None
    model_scope: str = "offsets"
    fixed_parameters: list[dict] = field(default_factory=list)   # {name, reason}
    geometry: np.ndarray = field(default_factory=lambda: np.zeros(len(GEOMETRY_PARAMETERS)))  # corrections, SI
    model: RobotModel | None = None        # the model identified against (its a_2 the length gauge)

    @property
    def adequate(self) -> bool:
        return self.adequacy is None or bool(self.adequacy["passed"])

    @property
    def std_scaled(self) -> np.ndarray:
        """The 1-sigma scaled by the square root of the variance factor (what the residual says)."""
        return self.std * np.sqrt(max(self.variance_factor, 0.0))

    def calibrated_model(self) -> RobotModel:
        """The robot model with what was identified: DH corrections, zero offsets, the laser mount."""
        if self.model is None:
            raise IdentificationError("this result carries no model to calibrate")
        m = corrected_model(self.model, np.r_[self.offsets_rad, self.geometry])
        mount = self.mount if self.mount_estimated else self.model.laser
        return dataclasses.replace(m, laser=mount, name=f"{self.model.name} (calibrated)")

    def outlier_report(self, data: JointSets | None = None) -> list[dict]:
        """The joint sets that do not fit: number (1-based), placement and stamp (with ``data``),
        whitened residual norm, and the weight the loss gave them."""
        return [{"joint_set": j + 1, "placement": data.placements[j] if data is not None else None,
                 "stamp_ns": int(data.stamps_ns[j]) if data is not None and data.stamps_ns else None,
                 "whitened_residual": float(self.whitened_norms[j]),
                 "weight": float(self.robust_weights[j])} for j in self.outliers]

    @property
    def identifiable(self) -> bool:
        return self.rank == len(self.parameters)

    @property
    def ok(self) -> bool:
        return self.converged and self.identifiable and self.adequate

    @property
    def solved(self) -> bool:
        """Converged and identifiable, whatever the adequacy test says (what ``--force`` writes)."""
        return self.converged and self.identifiable

    def value(self, name: str) -> float:
        return float(self.values[self.parameters.index(name)])

    def std_of(self, name: str) -> float:
        return float(self.std[self.parameters.index(name)])


# ---------------------------------------------------------------- residuals


class _Frames:
    """The stations of each placement, (15, K): line direction u (3), in-plane basis E (3 x 2, row-major),
    station points Pa, Pb (3 each); ``per_set`` has (u, E (3, 2, N), the station points (2, 3, N)) gathered
    to each joint set, component-major (what the residual uses)."""

    __slots__ = ("placements", "per_set")

    def __init__(self, placements: np.ndarray, gathered: np.ndarray):
        self.placements = placements
        self.per_set = (gathered[:3], gathered[3:9].reshape(3, 2, -1), gathered[9:].reshape(2, 3, -1))


class _Problem:
    """Residual r(x) and Jacobian of one formulation, over the estimated parameters.

    Beams and their Jacobians are component-major (the joint sets last, see kinematics): o, d (3, N),
    Jacobians (3, k, N).
    """

    def __init__(self, model: RobotModel, data: JointSets, config: IdentificationConfig):
        self.model = model
        self.data = data
        self.q = data.q_rad
        self.config = config
        est = [_INDEX[p] for p in config.parameters]         # (Python ints: the set-up below is per fit)
        self.est = np.array(est)
        base = np.zeros(len(ALL_PARAMETERS))
        mp = model.laser.params
        for k in ("b1", "b2", "oy", "oz"):
            base[_INDEX[k]] = mp[k]
        for k, v in config.initial.items():
            base[_INDEX[k]] = float(v)
        self.base = base
        self.gi = data.placement_index()
        self.labels = data.placement_labels
        self.counts = np.bincount(self.gi, minlength=len(self.labels))
        self.sigma_q = config.sigma_q_for(model)
        # Geometry estimated: the beams come from the corrected model (and the DH-parameter Jacobian);
        # offsets/mount only keep the fast path.
        self.geometric = max(est) >= _N_CORE
        self._fk = None            # (x, all parameters, frames of the chain, o, d, model) of the last x
        self._extra_jac = None     # the Jacobians of the parameters other than joint offsets there
        # The estimated parameters that are no joint offset, and each estimated parameter's column in
        # [6 joints | those].
        self._extra = [e for e in est if e >= 6]
        self._colmap = np.array([e if e < 6 else 6 + self._extra.index(e) for e in est])
        # The geometry parameters among those: where they are, and their columns of the 30 DH parameters'.
        self._geometry_at = [j for j, e in enumerate(self._extra) if e >= _N_CORE]
        self._geometry_columns = [e - _N_CORE + 6 for e in self._extra if e >= _N_CORE]
        # The estimated mount parameters (b1, b2, oy, oz; est order) and where they are among the others.
        self._mount_params = [e for e in self._extra if e < _N_CORE]
        self._mount_at = [j for j, e in enumerate(self._extra) if e < _N_CORE]
        if self.geometric:
            # The residual's Jacobian of a geometric fit from the parameters' motions (the joints are
            # theta's turns): columns [turns | slides | mount]; each estimated parameter's column there.
            self._motion_columns = tuple(range(6)) + tuple(self._geometry_columns)
            lay = kinematics._motion_layout(self._motion_columns)
            at = np.empty(len(self._motion_columns), dtype=int)
            at[lay.turns] = np.arange(len(lay.turns))
            at[lay.slides] = len(lay.turns) + np.arange(len(lay.slides))
            mount_col = {e: len(self._motion_columns) + j for j, e in enumerate(self._mount_params)}
            self._motion_colmap = np.array([e if e < 6 else mount_col[e] if e < _N_CORE
                                            else at[6 + self._geometry_columns.index(e - _N_CORE + 6)] for e in est])
        self._mount_cache = None

    def full(self, x: np.ndarray) -> np.ndarray:
        p = self.base.copy()
        p[self.est] = x
        return p

    def _mount(self, p: np.ndarray) -> LaserMount:
        """The mount of all parameters p."""
        return LaserMount.from_params(*p[6:_N_CORE].tolist())

    def _mount_vectors(self, p: np.ndarray) -> np.ndarray:
        """The mount's origin and unit direction (2, 3) of all parameters p; the last ones are kept (with
        offsets only they never change)."""
        key = tuple(p[6:_N_CORE].tolist())
        if self._mount_cache is None or self._mount_cache[0] != key:
            self._mount_cache = (key, LaserMount.vectors_of_params(*key))
        return self._mount_cache[1]

    def _model_at(self, p: np.ndarray) -> RobotModel:
        return corrected_model(self.model, np.r_[np.zeros(6), p[_N_CORE:]]) if self.geometric else self.model

    def beams(self, x: np.ndarray, jac: bool = True):
        """Beam o, d (3, N) and (if jac) their Jacobians w.r.t. the joints, J_q = (J_o, J_d) (3, 6, N),
        and w.r.t. x, J_x = (J_o, J_d) (3, n_x, N).

        The forward kinematics of the last x is kept (a line search's trial point is the next
        iteration's linearisation point), and its Jacobians are derived from it when asked for.
        """
        key = x.tobytes()
        if self._fk is None or self._fk[0] != key:
            p = self.full(x)
            model = self._model_at(p)      # kept: the full scope's Jacobians need it
            F = kinematics._chain(model, self.q, p[:6])
            o, d = kinematics._beam_of_vectors(F, self._mount_vectors(p))
            self._fk, self._extra_jac = (key, p, F, o, d, model), None
        _, _, F, o, d, _ = self._fk
        if not jac:
            return o, d, None, None
        Jq = kinematics._beam_joint_jacobians(F, o, d)
        Jx = self._extra_jacobians()
        return o, d, Jq, tuple(np.concatenate([a, b], axis=1)[:, self._colmap] for a, b in zip(Jq, Jx))

    def _joint_axes(self):
        """The joint axes z_0..z_5 and points p_0..p_5 on them (3, 6, N) of the last beams: joint i turns
        everything beyond it about z_(i-1) through p_(i-1)."""
        F = self._fk[2]
        return F[:6, 2].transpose(1, 0, 2), F[:6, 3].transpose(1, 0, 2)

    def _extra_jacobians(self):
        """d o / d x and d d / d x (3, n, N) of the last beams for the estimated parameters that are not
        joint offsets (a joint offset's column is its joint's); kept with the beams."""
        if self._extra_jac is None:
            self._extra_jac = self._jacobians(*self._fk[1:])
        return self._extra_jac

    def _jacobians(self, p, F, o, d, model):
        Xo = np.zeros((3, len(self._extra), F.shape[-1]))
        Xd = np.zeros_like(Xo)
        # b and o act through the mount (the flange axes R), the geometry through the DH parameters.
        Xo[:, self._mount_at], Xd[:, self._mount_at] = self._mount_jacobians(p, F)
        if self.geometric:
            Xo[:, self._geometry_at], Xd[:, self._geometry_at] = kinematics._beam_parameter_jacobians(
                model, F, o, d, self._geometry_columns)
        return Xo, Xd

    def _mount_jacobians(self, p, F):
        """d o / d x and d d / d x (3, n, N) of the estimated mount parameters (b1, b2, oy, oz, in est order)."""
        Xo = np.zeros((3, len(self._mount_params), F.shape[-1]))
        Xd = np.zeros_like(Xo)
        v = (1.0, float(p[6]), float(p[7]))          # the direction (1, b1, b2) in the flange frame
        n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        for j, e in enumerate(self._mount_params):
            if e in (6, 7):
                # Column c of d(v/|v|)/dv = (I - v v^T / |v|^2) / |v|, in floats (a fit asks twice per linearisation).
                c = e - 5
                df = tuple(((k == c) - v[k] * v[c] / n2) / math.sqrt(n2) for k in range(3))
                Xd[:, j] = kinematics._combine(df, F[6, :3])
            else:
                Xo[:, j] = F[6, e - 7]
        return Xo, Xd

    def beams_batch_first(self, x: np.ndarray, jac: bool = True):
        """:meth:`beams` with the joint sets first: o, d (N, 3), J_x (N, 3, n_x) each."""
        o, d, _, Jx = self.beams(x, jac)
        return o.T, d.T, None if Jx is None else tuple(np.moveaxis(a, -1, 0) for a in Jx)


# Below this many joint sets numpy's batched cholesky and inv (a few calls, each costing per call) are
# faster than the whitening written out over all N (some 40 operations, each costing per element).
_LAPACK_WHITENING_MAX_N = 48


def _whitening(C: np.ndarray) -> np.ndarray:
    """A W with W C W^T = I (so W^T W = C^-1) of symmetric positive definite C (4, 4, N), component-major
    and C-ordered.

    Below _LAPACK_WHITENING_MAX_N joint sets numpy's batched LAPACK, two calls: W = L^T of the Cholesky
    factor L of inv(C) (upper-triangular; L^T C L = I). Above, the inverse of C's own Cholesky factor,
    written out over all N at once (lower-triangular; numpy's batched calls take ten times longer at
    10 000 joint sets). Both are a square root of C^-1: the whitened residual of a joint set differs
    between them by a rotation, its norm and everything the fit computes from it do not.
    """
    if C.shape[-1] < _LAPACK_WHITENING_MAX_N:
        try:
            # C order: the einsums over W run twice as fast as over the transposed view.
            return np.ascontiguousarray(np.linalg.cholesky(np.linalg.inv(C.transpose(2, 0, 1))).transpose(2, 1, 0))
        except np.linalg.LinAlgError:
            pass        # a non-finite C (a beam along a station plane): the NaN of the written-out way
    # Cholesky factor L, column by column.
    l00 = np.sqrt(C[0, 0])
    l10, l20, l30 = C[1, 0] / l00, C[2, 0] / l00, C[3, 0] / l00
    l11 = np.sqrt(C[1, 1] - l10 * l10)
    l21 = (C[2, 1] - l20 * l10) / l11
    l31 = (C[3, 1] - l30 * l10) / l11
    l22 = np.sqrt(C[2, 2] - l20 * l20 - l21 * l21)
    l32 = (C[3, 2] - l30 * l20 - l31 * l21) / l22
    l33 = np.sqrt(C[3, 3] - l30 * l30 - l31 * l31 - l32 * l32)
    # Its inverse by forward substitution.
    W = np.zeros_like(C)
    W[0, 0] = w00 = 1.0 / l00
    W[1, 1] = w11 = 1.0 / l11
    W[2, 2] = w22 = 1.0 / l22
    W[3, 3] = w33 = 1.0 / l33
    W[1, 0] = w10 = -l10 * w00 * w11
    W[2, 1] = w21 = -l21 * w11 * w22
    W[2, 0] = w20 = -(l20 * w00 + l21 * w10) * w22
    W[3, 2] = -l32 * w22 * w33
    W[3, 1] = -(l31 * w11 + l32 * w21) * w33
    W[3, 0] = -(l30 * w00 + l31 * w10 + l32 * w20) * w33
    return W


class _Symmetric(_Problem):
    """Vectorised over all joint sets; per-placement quantities are gathered by index."""

    def __init__(self, model, data, config):
        super().__init__(model, data, config)
        # Sums over each placement: np.add.reduceat over the joint sets ordered by placement.
        self._order = None if (self.gi[1:] >= self.gi[:-1]).all() else np.argsort(self.gi, kind="stable")
        self._starts = np.concatenate(([0], np.cumsum(self.counts[:-1])))
        self._dev = None
        self._S = None             # (Lam, the inverse of its sum over each placement)
        self._derivatives = None   # d e / d x (4, n_x, N) and d lines / d x (K, 4, n_x) at the last linearisation
        self._station_offsets = np.array(config.station_offsets_m)[:, None]       # (2, 1): a, b

    def _group_sum(self, A: np.ndarray) -> np.ndarray:
        """Sums over each placement of a component-major array (..., N) -> (..., K)."""
        A2 = A.reshape(-1, A.shape[-1])
        if self._order is not None:
            A2 = A2[:, self._order]
        return np.add.reduceat(A2, self._starts, axis=1).reshape(A.shape[:-1] + (len(self.counts),))

    def frame(self, x: np.ndarray):
        """Per placement: line direction u, in-plane basis E and the two station points."""
        o, d, *_ = self.beams(x, jac=False)
        sums = self._group_sum(np.concatenate((d, o)))                 # (6, K)
        u = sums[:3] / np.sqrt((sums[:3] * sums[:3]).sum(axis=0))
        c0 = sums[3:] / self.counts
        s = ((o - c0[:, self.gi]) * u[:, self.gi]).sum(axis=0)
        s_max = np.maximum.reduceat(s if self._order is None else s[self._order], self._starts)
        # u, E (3 x 2), Pa, Pb of each placement in one array, gathered to the joint sets in one go.
        per = np.empty((15, len(self.counts)))
        per[:3] = u
        per[3:9] = perpendicular_basis(u.T).transpose(1, 2, 0).reshape(6, -1)
        per[9:] = (c0 + (s_max + self._station_offsets)[:, None] * u).reshape(6, -1)      # Pa, Pb
        # take, not per[:, gi]: that comes out with the joint sets outermost in memory, and every operation of
        # the residual over the stations then strides through it.
        return _Frames(per, per.take(self.gi, axis=1))

    def _deviations(self, x, fr, want_jac):
        """Beam deviations f (4, N) from the stations of each row's placement and, with want_jac, their
        Jacobians w.r.t. the joints (4, 6, N) and [f | the Jacobian w.r.t. x] (4, 1 + n_x, N); the last
        ones are kept."""
        key = x.tobytes()
        if self._dev is not None and self._dev[0] == key and self._dev[1] is fr \
                and (self._dev[3] is not None or not want_jac):
            return self._dev[2:]
        o, d, *_ = self.beams(x, jac=False)
        if not want_jac:
            f, _ = line_deviation_cm(o, d, *fr.per_set)
            self._dev = (key, fr, f, None, None)
            return self._dev[2:]
        # One pass for both: the joint columns (the noise weights, and the offsets) and the others.
        if self.geometric:
            # The DH parameters as the turns and slides they are (the joints first): the turns share the
            # joints' triple product, a slide moves both crossings alike; only the mount's columns go
            # through the beam's Jacobians.
            _, p, F, _, _, model = self._fk
            z, at, slides, _ = kinematics._parameter_motions(model, F, self._motion_columns)
            Jm = self._mount_jacobians(p, F) if self._mount_at else (None, None)
            f, Jf = line_deviation_cm(o, d, *fr.per_set, *Jm, axes=(z, at), slides=slides)
            colmap = self._motion_colmap
        else:
            Jx = self._extra_jacobians() if self._extra else (None, None)
            f, Jf = line_deviation_cm(o, d, *fr.per_set, *Jx, axes=self._joint_axes())
            colmap = self._colmap
        X = np.empty((4, 1 + len(colmap)) + f.shape[1:])
        X[:, 0] = f
        np.take(Jf, colmap, axis=1, out=X[:, 1:])
        self._dev = (key, fr, f, Jf[:, :6], X)
        return self._dev[2:]

    def weights(self, x: np.ndarray, frames):
        """Per joint-set information matrices C_j^-1 and whitening W_j, component-major (4, 4, N)."""
        n = len(self.q)
        C = np.empty((4, 4, n))
        if self.config.weighted and self.sigma_q > 0:
            _, Jq, _ = self._deviations(x, frames, True)
            np.einsum("ikn,jkn->ijn", Jq, Jq, out=C)
            C *= self.sigma_q ** 2
        else:
            C[...] = 0.0
        C.reshape(16, n)[::5] += self.config.sigma_psd_m ** 2              # the diagonal
        W = _whitening(C)
        # Lam from W itself, not inv(C): the lines' elimination and the whitened residual then agree to
        # rounding (with inv(C), scipy's minimum of the same residual came out 5e-13 rad away, not 3e-16).
        return np.einsum("kin,kjn->ijn", W, W), W

    def evaluate(self, x, frames, weights, want_jac=True):
        """Whitened residual r (4 N,), its Jacobian (4 N, n_x), the deviations e (N, 4) from the
        eliminated lines and those lines (K, 4); rows ordered joint set by joint set."""
        Lam, W = weights
        f, _, X = self._deviations(x, frames, want_jac)
        # The lines' normal matrices depend on the weights alone: kept for the line search's points.
        if self._S is None or self._S[0] is not Lam:
            self._S = (Lam, np.linalg.inv(self._group_sum(Lam).transpose(2, 0, 1)))             # (K, 4, 4)
        # f and its Jacobian together (X), the lines eliminated from both in one pass: column 0 of L holds
        # each placement's line parameters, the others their derivatives.
        X = f[:, None] if X is None else X
        L = self._S[1] @ self._group_sum(np.einsum("ijn,jpn->ipn", Lam, X)).transpose(2, 0, 1)   # (K, 4, 1 + n_x)
        D = L.transpose(1, 2, 0).take(self.gi, axis=2)
        np.subtract(X, D, out=D)
        # The residual and J whitened apart: J then comes out in its rows' order, not as a copy.
        r = np.einsum("ijn,jn->ni", W, D[:, 0]).reshape(-1)
        J = None
        if want_jac:
            J = np.einsum("ijn,jpn->nip", W, D[:, 1:]).reshape(-1, len(x))
            self._derivatives = (D[:, 1:], L[:, :, 1:])
        return r, J, D[:, 0].T, L[:, :, 0]

    def moved(self, at, J, dx):
        """The residual, deviations and lines of ``at`` (an evaluation with the last linearisation's frames
        and weights) moved by dx, to first order along that linearisation."""
        De, Dl = self._derivatives
        return at[0] + J @ dx, at[2] + np.einsum("ipn,p->ni", De, dx), at[3] + Dl @ dx

    def lines_of(self, fr, ell):
        """Each placement's line, from its parameters ell (K, 4): points (K, 3) and unit directions (K, 3)."""
        E = fr.placements[3:9].reshape(3, 2, -1)
        ab = fr.placements[9:].reshape(2, 3, -1) + (E * ell.T.reshape(2, 1, 2, -1)).sum(axis=2)    # (2, 3, K)
        return ab[0].T, unit((ab[1] - ab[0]).T)


class _Paper(_Problem):
    """Paper eqs. (9)-(12): psi_j = [dx_j - dx_1, dy_j - dy_1,
    dx_1/dy_1 - (ox_j-ox_1)/(oy_j-oy_1), dy_1/dz_1 - (oy_j-oy_1)/(oz_j-oz_1)]."""

    def __init__(self, model, data, config):
        super().__init__(model, data, config)
        self.groups = [np.flatnonzero(self.gi == k) for k in range(len(self.labels))]
        for label, g in zip(self.labels, self.groups):
            if len(g) < 2:
                raise DataError(f"placement '{label}': the paper method needs at least 2 joint sets per placement")

    def frame(self, x):
        return None

    def weights(self, x, frames):
        return None

    def evaluate(self, x, frames, weights, want_jac=True):
        o, d, Jx = self.beams_batch_first(x, jac=want_jac)
        rs, Js = [], []
        for label, g in zip(self.labels, self.groups):
            i1, js = g[0], g[1:]
            dd = d[js] - d[i1]
            do = o[js] - o[i1]
            if (np.abs(do[:, 1]) < 1e-12).any() or (np.abs(do[:, 2]) < 1e-12).any() \
                    or abs(d[i1, 1]) < 1e-12 or abs(d[i1, 2]) < 1e-12:
                raise IdentificationError(
                    f"placement '{label}': the paper's ratio residuals are 0/0 here (two joint sets share a beam "
                    "origin coordinate, or the beam has no y/z component); use method 'symmetric'")
            r = np.column_stack([
                dd[:, 0], dd[:, 1],
                d[i1, 0] / d[i1, 1] - do[:, 0] / do[:, 1],
                d[i1, 1] / d[i1, 2] - do[:, 1] / do[:, 2],
            ])
            rs.append(r)
            if want_jac:
                Jo, Jd = Jx
                dJd = Jd[js] - Jd[i1][None]
                dJo = Jo[js] - Jo[i1][None]
                J = np.empty((len(js), 4, len(x)))
                J[:, 0] = dJd[:, 0]
                J[:, 1] = dJd[:, 1]
                J[:, 2] = ((Jd[i1][0] * d[i1, 1] - d[i1, 0] * Jd[i1][1]) / d[i1, 1] ** 2)[None] \
                    - (dJo[:, 0] * do[:, 1, None] - do[:, 0, None] * dJo[:, 1]) / do[:, 1, None] ** 2
                J[:, 3] = ((Jd[i1][1] * d[i1, 2] - d[i1, 1] * Jd[i1][2]) / d[i1, 2] ** 2)[None] \
                    - (dJo[:, 1] * do[:, 2, None] - do[:, 1, None] * dJo[:, 2]) / do[:, 2, None] ** 2
                Js.append(J)
        r = np.concatenate(rs).reshape(-1)
        J = np.concatenate(Js).reshape(-1, len(x)) if want_jac else None
        return r, J, None, None

    def moved(self, at, J, dx):
        """The residual of ``at`` moved by dx, to first order along the last linearisation (J)."""
        return at[0] + J @ dx, None, None


# ------------------------------------------------------------------- solver


# OpenBLAS runs a product on several threads above m n k = 262 144 (and a matrix-vector product above
# m n = 9 216), and its threads then spin-wait: on a loaded 2-core machine that made the whole fit 3-6x
# slower at 10 000 joint sets. The products over all joint sets stay below that: in row blocks, or einsum.
_BLAS_SINGLE_THREAD = 262_144


def _gram(J: np.ndarray) -> np.ndarray:
    """J^T J of a tall J, summed over row blocks that each run on one BLAS thread."""
    m, p = J.shape
    rows = max(_BLAS_SINGLE_THREAD // max(p * p, 1) - 1, 1)
    if m <= rows:
        return J.T @ J
    H = np.zeros((p, p))
    for a in range(0, m, rows):
        B = J[a:a + rows]
        H += B.T @ B
    return H


# Where BLAS would thread a dot product (above 10 000 elements) or a matrix-vector product (see above),
# einsum instead; below, BLAS, which costs less per call.
_BLAS_SINGLE_THREAD_DOT = 10_000
_BLAS_SINGLE_THREAD_GEMV = 9_216


def _sumsq(r: np.ndarray) -> float:
    """r . r, on one thread (see _gram)."""
    return float(r @ r if r.size <= _BLAS_SINGLE_THREAD_DOT else np.einsum("i,i->", r, r))


def _tdot(J: np.ndarray, r: np.ndarray) -> np.ndarray:
    """J^T r, on one thread (see _gram)."""
    return r @ J if J.size <= _BLAS_SINGLE_THREAD_GEMV else np.einsum("ij,i->j", J, r)


# Below this ratio of the smallest to the largest singular value of the column-scaled Jacobian the SVD of J
# itself is taken; above it, the eigen-decomposition of J^T J gives the same to ~1e-8 relative (its error is
# eps times the condition number squared) at a fraction of the cost for thousands of joint sets.
_NORMAL_EQUATIONS_MIN_SV = 1e-4


def _eigh(A: np.ndarray, vectors: bool = True):
    """np.linalg.eigh (or eigvalsh) of a small symmetric matrix, through LAPACK's dsyevd itself: numpy's
    wrapper costs more than the decomposition of a 5 x 5 (three of them in a fit of 27 joint sets)."""
    # Imported here: importing scipy.linalg costs a node 0.25 s at its start.
    from scipy.linalg.lapack import dsyevd
    w, V, info = dsyevd(A, compute_v=int(vectors))
    if info != 0:                               # numpy's own path, and its error
        return np.linalg.eigh(A) if vectors else np.linalg.eigvalsh(A)
    return (w, V) if vectors else w


def _decomposition(J: np.ndarray, r: np.ndarray):
    """The column-scaled J / scale = U diag(s) Vt: returns s, Vt, scale, U^T r and J^T J."""
    # Jacobi column scaling (parameters have different units), floored so that
    # a column that is ~0 (an unobservable parameter) is not blown up to 1.
    H = _gram(J)
    scale = np.sqrt(H.diagonal())
    top = scale.max()
    scale = np.maximum(scale, 1e-6 * top if top > 0 else 1.0)
    w, V = _eigh(H / (scale[:, None] * scale))
    w, Vt = w[::-1], V.T[::-1]
    if w[0] > 0 and w[-1] > _NORMAL_EQUATIONS_MIN_SV ** 2 * w[0]:
        s = np.sqrt(w)
        return s, Vt, scale, (Vt @ (_tdot(J, r) / scale)) / s, H      # U = (J / scale) V / s
    U, s, Vt = np.linalg.svd(J / scale, full_matrices=False)
    return s, Vt, scale, U.T @ r, H


def _singular_values(J: np.ndarray, H: np.ndarray | None = None) -> np.ndarray:
    """Singular values of J, descending (from J^T J where that is accurate, see above)."""
    w = _eigh(_gram(J) if H is None else H, vectors=False)[::-1]
    if w[0] > 0 and w[-1] > _NORMAL_EQUATIONS_MIN_SV ** 2 * w[0]:
        return np.sqrt(w)
    return np.linalg.svd(J, compute_uv=False)


def _rank(s, rank_tol) -> int:
    """How many of the (descending) singular values s are kept: those above rank_tol times the largest."""
    if not (s.size and s[0] > 0):
        return 0
    return len(s) if s[-1] > rank_tol * s[0] else int(np.count_nonzero(s > rank_tol * s[0]))


def _gn_step(J, r, rank_tol, dec=None):
    s, Vt, scale, Utr = (dec or _decomposition(J, r))[:4]
    k = _rank(s, rank_tol)
    return -(Vt[:k].T @ (Utr[:k] / s[:k])) / scale


def _std_of(dec, rank_tol) -> np.ndarray:
    """The parameters' 1-sigma of a whitened J from its decomposition (the identifiable part)."""
    s, Vt, scale = dec[:3]
    k = _rank(s, rank_tol)
    return np.sqrt(((Vt[:k] / s[:k, None]) ** 2).sum(axis=0)) / scale


def _lm_step(J, r, mu):
    H = _gram(J)
    D = np.diag(np.diag(H)) + 1e-300
    return -np.linalg.solve(H + mu * D, _tdot(J, r))


def _describe(v: np.ndarray, names: tuple[str, ...]) -> str:
    v = v / v[np.argmax(np.abs(v))]
    terms = [f"{c:+.3g}*{n}" for c, n in zip(v, names) if abs(c) > 1e-3]
    return " ".join(terms).lstrip("+")


def check_data(data: JointSets, config: IdentificationConfig) -> None:
    """Refuse joint sets that cannot identify anything, with the reason."""
    n = len(data)
    if n < 3:
        raise DataError(f"{n} joint set{'s' if n != 1 else ''}: at least 3 aimed configurations are needed "
                        "(2 are always rank-deficient)")
    for label, count in zip(data.placement_labels, np.bincount(data.placement_index())):
        if count < 2:
            raise DataError(f"placement '{label}' has {count} joint set; each placement needs at least 2 "
                            "(3 for it to constrain the offsets on its own)")
    n_unknown = len(config.parameters) + 4 * len(data.placement_labels)
    if 4 * n < n_unknown:
        raise DataError(f"{n} joint sets give {4 * n} equations for {n_unknown} unknowns "
                        f"({len(config.parameters)} parameters + 4 per placement line); record more joint sets")


def _no_higher(c_try: float, cost: float) -> bool:
    """The line search's test of a point: its cost finite and not above ``cost`` (to rounding)."""
    return math.isfinite(c_try) and c_try <= cost * (1 + 1e-12) + 1e-300


class _Linearised(NamedTuple):
    """A point and its linearisation, kept where a first step was taken without its line search."""
    x: np.ndarray
    frames: object
    noise_weights: tuple
    w_at: np.ndarray
    weights: tuple
    r: np.ndarray
    J: np.ndarray
    e: np.ndarray
    ells: np.ndarray
    cost: float


def identify(model: RobotModel, data: JointSets, config: IdentificationConfig | None = None,
             *, progress: Callable[[int, float], None] | None = None) -> IdentificationResult:
    """Identify the configured parameters from aimed joint sets.

    Raises DataError for data that cannot be used; a result that did not
    converge or is not identifiable comes back with ``ok`` False and the
    reasons in ``warnings`` (the caller decides: the CLI exits 3).
    """
    config = config or IdentificationConfig()
    if data.joint_names != model.joint_names:
        raise DataError(f"joint names {list(data.joint_names)} do not match the model's {list(model.joint_names)}")
    check_data(data, config)
    problem = (_Symmetric if config.method == "symmetric" else _Paper)(model, data, config)
    x = problem.base[problem.est].copy()         # the nominal model, or config.initial
    converged = False
    history: list[float] = []
    mu = 0.0
    it = 0
    lm_steps = 0
    w_at = noise_weights = None
    dec = None
    last = None                  # (|what the linear model missed|, the step) of the last Gauss-Newton step
    pending = None               # the point and linearisation a first step was taken from without its line search
    while True:
        # Linearise at x. The last linearisation is also the one the covariance and the report are
        # computed from.
        frames = problem.frame(x)
        # The noise weights depend on x only through the joint Jacobians: re-use them once the
        # steps are below _WEIGHT_REFRESH (they then change by ~1e-7 relative; the estimate by far less).
        if w_at is None or abs(x - w_at).max() > _WEIGHT_REFRESH:
            noise_weights, w_at = problem.weights(x, frames), x.copy()
        weights = noise_weights
        if config.loss != "linear":
            weights = _reweighted(problem, x, frames, weights, config)
        r, J, e, ells = problem.evaluate(x, frames, weights)
        cost = _sumsq(r)
        # A first step taken without its line search (below) is judged here: by the cost at its end where that
        # is at most half the cost where it started (frames and weights differ between the two linearisations,
        # by far less than that factor for a step that is not a gross one), else by the line search's own test
        # of the point. If that fails too: back to where the step was taken, for the line search it skipped,
        # damped from the start (what the fit did without this shortcut, one linearisation later).
        overshot = False
        if pending is not None and not (math.isfinite(cost) and cost <= _DECISIVE_DECREASE * pending.cost):
            c_try = _sumsq(problem.evaluate(x, pending.frames, pending.weights, want_jac=False)[0])
            overshot = not _no_higher(c_try, pending.cost)
        if overshot:
            # Damped from where the step was taken; the line search below goes on from there as it would
            # have after a failed trial of that step (which the point's test above was), so one try fewer.
            x, frames, noise_weights, w_at, weights, r, J, e, ells, cost = pending
            mu, lm_steps = 1e-3, lm_steps + 1
            step = _lm_step(J, r, mu)
            dec, within = None, False
        pending = None
        if not overshot:
            history.append(cost)
            dec = None
            if not math.isfinite(cost):
                raise IdentificationError("the residual is not finite at the current estimate; check the joint sets")
            if converged or it >= config.max_iterations:
                break
            it += 1
            if mu == 0:
                dec = _decomposition(J, r)
                step = _gn_step(J, r, config.rank_tolerance, dec)
            else:
                step = _lm_step(J, r, mu)
            # Within one sigma of a well-posed J, the fit may end without linearising again (see _next_step);
            # not with a robust loss, whose weights the next point re-derives from its residuals.
            within = dec is not None and config.loss == "linear" and _well_posed(dec) \
                and bool((abs(step) <= _std_of(dec, config.rank_tolerance)).all())
            if within and _settled(dec, step, last, config):
                # Converged: the step that would follow is estimated below step_tolerance from the curvature
                # the last step showed (_settled). The residual at x + step is this one moved along J: what
                # that leaves out is below 1e-6 of the noise. Saves the beams and residual of one more point.
                if progress is not None:
                    progress(it, cost)
                x = x + step
                r, e, ells = problem.moved((r, J, e, ells), J, step)
                history.append(_sumsq(r))
                converged = True
                break
        tried = None
        if mu == 0 and abs(step).max() < _TRUST_STEP:
            pass        # a Gauss-Newton step this small is safe to take without a line search
        elif _DEFER_FIRST_LINE_SEARCH and it == 1 and dec is not None and not within and config.loss == "linear":
            # The first Gauss-Newton step from a start further than one sigma (the nominal model): taken
            # without its line search, whose point would be linearised next anyway; the next cost judges it.
            # Saves a residual evaluation a fit (about 4 % of a fit of 27 joint sets).
            pending = _Linearised(x, frames, noise_weights, w_at, weights, r, J, e, ells, cost)
        else:
            for _ in range(29 if overshot else 30):
                tried = problem.evaluate(x + step, frames, weights, want_jac=False)
                c_try = _sumsq(tried[0])
                if _no_higher(c_try, cost):
                    mu = 0.0 if mu < 1e-6 else mu / 10
                    break
                # Gauss-Newton overshot: fall back to Levenberg-Marquardt damping.
                mu = 1e-3 if mu == 0 else mu * 10
                lm_steps += 1
                step = _lm_step(J, r, mu)
                dec, within = None, False
            else:
                break           # no step lowers the cost: stuck, reported as not converged
        if progress is not None and not overshot:      # (an overshot first step was reported when taken)
            progress(it, cost)
        # The curvature this step showed, for judging the next one (a Gauss-Newton step only).
        last = (math.sqrt(_sumsq(tried[0] - r - J @ step)), step) if dec is not None and tried is not None else None
        nxt, tried = _next_step(problem, x, step, tried, r, J, dec, frames, weights, config) if within \
            else (None, tried)
        if nxt is not None and abs(nxt).max() < config.step_tolerance:
            # Converged without the linearisation that would confirm it; J and the covariance are this
            # linearisation's. The residual at the solution from the one at x + step, moved by nxt along J:
            # what that leaves out, ~|step| |nxt| times the curvature, is below 1e-9 of the noise (|step| is
            # at most one sigma here, |nxt| below step_tolerance), and saves the beams of one more point.
            x = x + step + nxt
            r, e, ells = problem.moved(tried, J, nxt)
            history.append(_sumsq(r))
            converged = True
            break
        x = x + step
        converged = bool(abs(step).max() < config.step_tolerance)
    return _result(problem, x, it, converged, history, (frames, weights, r, J, e, ells, noise_weights), lm_steps,
                   dec)


# How much more the next step may be than the curvature of the last step predicts (the second derivative
# along this step's direction is not the one along the last's).
_CURVATURE_MARGIN = 100.0
# What the residual moved along J to the end of the fit may leave out, in units of the noise.
_MOVED_RESIDUAL_MAX = 1e-6


def _well_posed(dec) -> bool:
    """A J neither near rank deficiency nor with a nearly dead column (see _next_step)."""
    s, _, scale = dec[:3]
    return bool(s[-1] > _NORMAL_EQUATIONS_MIN_SV * s[0] and scale.min() > _DEAD_COLUMN * scale.max())


def _settled(dec, step, last, config) -> bool:
    """Whether the step that would follow ``step`` is estimated below step_tolerance from the curvature
    the last Gauss-Newton step showed: the early stop that saves the line search's point.

    What the linear model misses along a step grows as its square: the last step s' left
    |rho| = |r(x' + s') - r' - J' s'|, so this one leaves about |rho| (|step| / |s'|)^2 (the sizes with
    the columns scaled, so that rad and m compare by their effect), and the step that would correct it
    is at most that over J's smallest singular value (s_min min(scale) bounds it from below); with a
    margin for the curvature along this step's direction not being the last's. An estimate, like
    _next_step's prediction: both leave out that J itself changes along the step (J'^T r != 0 where the
    residual is not zero) and the weights and frames re-derived at the next point. A fresh linearisation
    at the result finds 5e-12 to 1.2e-10 rad left in the weighted fits of the default cell, up to 4e-10
    unweighted (below 3e-5 of the 1-sigma; a test). Asked only where _next_step would judge: |step|
    within one sigma, J well posed, the linear loss.
    """
    if last is None:
        return False
    rho, last_step = last
    s, _, scale = dec[:3]
    size = math.sqrt(_sumsq(last_step * scale))
    if not size > 0:
        return False
    missed = rho * (math.sqrt(_sumsq(step * scale)) / size) ** 2   # whitened: the noise is 1
    bound = missed / (float(s[-1]) * float(scale.min()))
    # The residual the fit then reports is this one moved along J: it leaves ``missed`` out.
    return _CURVATURE_MARGIN * bound < config.step_tolerance and missed < _MOVED_RESIDUAL_MAX


def _next_step(problem, x, step, tried, r, J, dec, frames, weights, config):
    """The Gauss-Newton step that would follow ``step``, without linearising again (from the residual at
    x + step, ``tried`` or evaluated here), or None when it cannot be predicted so; and ``tried``.

    From x + step the next step is -J'^+ r(x + step); with the Jacobian J of x instead of J' it is
    -J^+ (r(x + step) - r - J step) (J^+ (r + J step) = 0 for a Gauss-Newton step): the pseudo-inverse of
    what the linear model missed, known from the line search's residual at x + step. Its error is
    of order |J' - J| |next step|, plus J'^+ (J' - J)^T of the residual the step leaves, which it does not
    see (small where the fit explains the data; see _settled), so when the next step is below
    step_tolerance the fit ends at x + step + next step (a simplified-Newton step) without the
    linearisation that would confirm it.
    Not judged so: steps over one sigma (the noise weights and frames, re-derived at the next
    linearisation, change by a fraction ~ the step of what they are, and can move the minimum by more),
    and a J near rank deficiency or with a nearly dead column (what is identifiable is then decided at
    the solution itself: the residual left at x makes a column such as delta_1's look observable).
    Asked only for a step within one sigma of a well-posed J (``within`` in identify).
    """
    s, Vt, scale = dec[:3]
    if tried is None:
        tried = problem.evaluate(x + step, frames, weights, want_jac=False)
    k = _rank(s, config.rank_tolerance)
    g = _tdot(J, tried[0] - r - J @ step) / scale
    return -(Vt[:k].T @ ((Vt[:k] @ g) / s[:k] ** 2)) / scale, tried


def robust_weights(z: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """IRLS weights w(z) = rho'(z) / z of the per-joint-set residual norms ``z`` (1 for the linear loss)."""
    z = np.asarray(z, dtype=float)
    if loss == "huber":
        return np.where(z <= scale, 1.0, scale / np.maximum(z, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (z / scale) ** 2)
    return np.ones(z.shape)


def _reweighted(problem: _Problem, x, frames, weights, config):
    """The noise model's weights times the loss's IRLS weights at x (symmetric method)."""
    Lam, W = weights
    w = np.ones(Lam.shape[-1])
    # A few fixed-point passes: the eliminated lines move with the weights.
    for _ in range(3):
        r = problem.evaluate(x, frames, (Lam * w, W * np.sqrt(w)), want_jac=False)[0].reshape(-1, 4)
        z = np.linalg.norm(r, axis=1) / np.sqrt(np.maximum(w, 1e-300))   # whitened by the noise model alone
        w = robust_weights(z, config.loss, config.loss_scale)
    return Lam * w, W * np.sqrt(w)


def _result(problem: _Problem, x, iterations, converged, history, lin, lm_steps, dec=None) -> IdentificationResult:
    config = problem.config
    # A joint offset is an angle: one a full turn away is the same offset.
    x = x.copy()
    is_delta = problem.est < 6
    x[is_delta] = (x[is_delta] + np.pi) % (2 * np.pi) - np.pi
    frames, weights, r, J, e, ells, noise_weights = lin
    names = config.parameters
    # The decomposition of J the last step was computed from, if there is one (J is the same).
    s, Vt, scale, _, H = dec if dec is not None else _decomposition(J, r)
    rank = _rank(s, config.rank_tolerance)
    unobservable = [_describe(Vt[i] / scale, names) for i in range(rank, len(s))]
    sv = _singular_values(J, H)
    if rank == len(names) and sv[-1] ** 2 > config.rank_tolerance ** 2 * sv[0] ** 2:
        # What pinv(H) gives here (no singular value of H under its cut), from the decomposition at hand.
        cov = (Vt.T / s ** 2) @ Vt / np.outer(scale, scale)
    else:
        cov = np.linalg.pinv(H, rcond=config.rank_tolerance ** 2)
    if problem.config.method == "paper":
        # Unweighted ratio residuals: scale by the a-posteriori variance.
        dof = max(len(r) - len(x), 1)
        cov = cov * _sumsq(r) / dof
    std = np.sqrt(np.maximum(cov.diagonal(), 0.0))
    if rank < len(names):
        for i in range(rank, len(s)):
            std[np.abs(Vt[i] / scale) > 1e-3 * np.abs(Vt[i] / scale).max()] = np.inf
    den = std[:, None] * std
    if np.isfinite(den).all() and den.all():
        corr = cov / den
    else:               # unidentifiable (inf) or degenerate (0) parameters: their correlations are NaN
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / den
    s_max, s_min = float(sv[0]), float(sv[-1])
    cond = s_max / s_min if s_min > 0 else float("inf")
    observability = {
        "O1": math.exp(math.fsum(math.log(max(v, 1e-300)) for v in sv.tolist()) / len(sv)) / math.sqrt(J.shape[0]),
        "O3": s_min,
        "O4": s_min ** 2 / s_max,
    }
    p = problem.full(x)
    mount_est = any(n in names for n in ("b1", "b2", "oy", "oz"))
    n_lines = 4 * len(problem.labels) if config.method == "symmetric" else 0
    dof = max(len(r) - len(x) - n_lines, 1)
    warnings: list[str] = []
    if not converged:
        warnings.append(f"not converged after {iterations} iterations")
    for u in unobservable:
        warnings.append(f"not identifiable: the combination {u} is unobservable with these joint sets")
    # Ratio residuals mix units, so their condition number is not comparable.
    # The full scope mixes metres and radians in its columns and is ~100 on a good design.
    if rank == len(names) and config.method == "symmetric" and cond > (COND_WARNING_FULL if problem.geometric
                                                                        else COND_WARNING):
        warnings.append(f"poorly conditioned design (condition number {cond:.0f}): the offsets amplify "
                        "reading noise; add poses spread further along and about the beam")
    big = [f"delta_{i + 1}" for i, v in enumerate(p[:6].tolist()) if abs(v) > _MAX_PLAUSIBLE_OFFSET]
    if big:
        warnings.append(f"{', '.join(big)} came out beyond +-{np.degrees(_MAX_PLAUSIBLE_OFFSET):.0f} deg: far outside "
                        "what a zero offset can be; check the joint order and the robot model")
    if e is not None:
        rms = math.sqrt(_sumsq(e.reshape(-1)) / e.size)
        lines = dict(zip(problem.labels, zip(*problem.lines_of(frames, ells))))
    else:
        rms = math.sqrt(_sumsq(r) / r.size)
        lines = {}
    vf = _sumsq(r) / dof
    norms = rweights = None
    outliers: list[int] = []
    if config.method == "symmetric" and e is not None:
        # Whitened by the noise model alone (not the loss's weights): comparable across losses.
        W = noise_weights[1]
        z = np.einsum("ijn,nj->ni", W, e)
        norms = np.sqrt(np.einsum("ni,ni->n", z, z))
        rweights = robust_weights(norms, config.loss, config.loss_scale)
        outliers = (norms > config.outlier_threshold).nonzero()[0].tolist()
        if outliers and config.weighted:
            data = problem.data
            shown = ", ".join(f"{j + 1} ({data.placements[j]}, {norms[j]:.1f})" for j in outliers[:8])
            more = f" and {len(outliers) - 8} more" if len(outliers) > 8 else ""
            warnings.append(f"joint set{'s' if len(outliers) > 1 else ''} {shown}{more} "
                            f"{'do' if len(outliers) > 1 else 'does'} not fit (whitened residual above "
                            f"{config.outlier_threshold:.1f}): a bad aim or a bad reading?"
                            + ("" if config.loss != "linear" else " try --loss huber or cauchy"))
    if config.method == "symmetric" and config.weighted and vf > 25:
        warnings.append(f"fit residual {rms * 1e6:.1f} um is {np.sqrt(vf):.0f}x the expected noise: "
                        "an unmodelled error (laser mount? wrong robot model?) or a bad joint set")
    adequacy = None
    if config.method == "symmetric" and config.weighted and norms is not None:
        adequacy = adequacy_test(norms, len(x), len(problem.labels),
                                 exclude=outliers if config.loss != "linear" else ())
        if not adequacy["passed"]:
            warnings.append(
                f"model inadequate: chi-square {adequacy['statistic']:.1f} > {adequacy['threshold']:.1f} (99.9 % for "
                f"{adequacy['dof']} degrees of freedom, variance factor "
                f"{adequacy['statistic'] / adequacy['dof']:.2f}): "
                "the model does not explain the data (unmodelled geometry such as DH errors, joint compliance, "
                "or a wrong noise level); the 1-sigma understates the error. Try the full model scope "
                "(--model-scope full), --estimate-mount, or check --sigma-q-deg / --sigma-psd-um")
    return IdentificationResult(
        method=config.method, parameters=names, values=x.copy(), offsets_rad=p[:6].copy(),
        mount=problem._mount(p), mount_estimated=mount_est,
        converged=converged, iterations=iterations, covariance=cov, std=std, correlation=corr,
        singular_values=sv, condition_number=cond, observability=observability, rank=rank,
        unobservable=unobservable, residuals_m=(e if e is not None else r.reshape(-1, 4)), residual_rms_m=rms,
        variance_factor=vf, cost_history=history, lm_steps=lm_steps, lines=lines, n_joint_sets=len(problem.q),
        n_placements=len(problem.labels), joint_names=problem.model.joint_names, warnings=warnings,
        loss=config.loss, whitened_norms=norms, robust_weights=rweights, outliers=outliers,
        adequacy=adequacy, geometry=p[_N_CORE:].copy(), model=problem.model)


# The chi-square test's level: a fit that the noise alone explains fails it once in a thousand.
ADEQUACY_LEVEL = 0.999


def adequacy_test(whitened_norms: np.ndarray, n_parameters: int, n_placements: int, exclude=()) -> dict:
    """Chi-square test of the fit: the sum of squared whitened residuals against its degrees of freedom.

    dof = 4 N - n_parameters - 4 per placement (the lines). With a robust loss the joint sets it
    flagged as outliers (``exclude``) are left out, with their 4 equations each: they are already named.
    """
    from scipy.special import chdtri  # the chi-square quantile; scipy.stats' ppf costs 40x more
    z = np.asarray(whitened_norms, dtype=float)
    if len(exclude):
        keep = np.ones(len(z), dtype=bool)
        keep[list(exclude)] = False
        z = z[keep]
    dof = 4 * len(z) - n_parameters - 4 * n_placements
    stat = _sumsq(z)
    if dof < 1:
        return {"passed": True, "statistic": stat, "dof": max(dof, 0), "threshold": float("inf")}
    threshold = float(chdtri(dof, 1.0 - ADEQUACY_LEVEL))
    return {"passed": bool(stat <= threshold), "statistic": stat, "dof": dof, "threshold": threshold}


def predicted_covariance(model: RobotModel, data: JointSets, truth: np.ndarray,
                         config: IdentificationConfig | None = None) -> np.ndarray:
    """Cramer-Rao bound of a design: the parameter covariance at the true values.

    ``truth`` holds the ten parameters (delta_1..6, b1, b2, oy, oz), optionally followed by the
    geometry corrections (GEOMETRY_PARAMETERS; absent: zeros); the joint sets must be the exact
    aimed configurations of the design.
    """
    config = config or IdentificationConfig()
    problem = _Symmetric(model, data, config)
    base = np.zeros(len(ALL_PARAMETERS))
    truth = np.asarray(truth, dtype=float)
    base[:len(truth)] = truth
    problem.base = base
    x = problem.base[problem.est]
    frames = problem.frame(x)
    _, J, *_ = problem.evaluate(x, frames, problem.weights(x, frames))
    return np.linalg.pinv(J.T @ J)


def residual_functions(model: RobotModel, data: JointSets, config: IdentificationConfig | None = None,
                       at: np.ndarray | None = None):
    """The symmetric residual as plain functions, for an independent solver to compare with ours.

    Frames and weights are frozen at ``at`` (estimated parameters; default
    nominal). Returns ``(reduced, full, n_lines)``: ``reduced(x)`` is the
    whitened residual with the lines eliminated (what ``identify``
    minimises); ``full(z)`` takes z = [x, line parameters (4 per placement)]
    and is the same residual with the lines as explicit unknowns.
    """
    config = config or IdentificationConfig()
    problem = _Symmetric(model, data, config)
    x_at = problem.full(np.zeros(len(config.parameters)))[problem.est] if at is None else np.asarray(at, dtype=float)
    frames = problem.frame(x_at)
    Lam, W = problem.weights(x_at, frames)
    n = len(config.parameters)

    def reduced(x):
        return problem.evaluate(np.asarray(x, dtype=float), frames, (Lam, W), want_jac=False)[0]

    def full(z):
        z = np.asarray(z, dtype=float)
        f = problem._deviations(z[:n], frames, False)[0]
        ell = z[n:].reshape(-1, 4)
        return np.einsum("ijn,jn->ni", W, f - ell.T[:, problem.gi]).reshape(-1)

    return reduced, full, 4 * len(problem.labels)


# ------------------------------------------------------------ full model scope

MODEL_SCOPES = ("offsets", "full")
# The candidates of the full scope: every DH parameter (theta as the zero offset), the Hayati angle of
# the parallel axes 2-3 (a change of d_2 / d_3 is ill-defined there), and the laser mount.
FULL_CANDIDATES = ("delta_1",) + OFFSET_PARAMETERS \
    + tuple(f"{k}_{i}" for k in ("a", "alpha", "d") for i in range(1, 7)) + ("beta_2", "b1", "b2", "oy", "oz")
# Line constraints carry no length scale: one length is held as the gauge.
LENGTH_GAUGE = "a_2"
# Relative size of |R_kk| (normalised columns) below which a candidate adds nothing new.
_QR_TOLERANCE = 1e-6
# A column this much smaller than the largest (before normalising) is the effect of the residual left
# at the linearisation point, not of the parameter: delta_1 and d_1 (a base yaw and height, absorbed by
# the lines) come out at ~1e-5 on noisy data, identifiable parameters above 1e-2 (rad and m columns
# compare at the IRB120's ~0.3 m lever arms).
_DEAD_COLUMN = 1e-3


@dataclass(frozen=True)
class BaseParameters:
    names: tuple[str, ...]          # identifiable, in the order chosen
    fixed: tuple[dict, ...]         # {name, reason}
    rank: int


def _whitened_jacobian(model: RobotModel, data: JointSets, config: IdentificationConfig, names) -> np.ndarray:
    """The whitened, line-projected Jacobian of ``names`` at the model's nominal values."""
    problem = _Symmetric(model, data, dataclasses.replace(config, parameters=tuple(names), loss="linear"))
    x = problem.base[problem.est].copy()
    frames = problem.frame(x)
    return problem.evaluate(x, frames, problem.weights(x, frames))[1]


def select_base_parameters(model: RobotModel, data: JointSets, config: IdentificationConfig | None = None,
                           candidates: tuple[str, ...] = FULL_CANDIDATES,
                           unobservable: tuple[str, ...] = ()) -> BaseParameters:
    """The identifiable base parameters of these joint sets, by QR with column pivoting.

    The columns of the whitened, line-projected Jacobian are normalised; the joint offsets
    delta_2..delta_6 are taken first (they are what the calibration is for; where a candidate is
    confounded with one, such as b1 with delta_6, the offset keeps the name), then pivoted QR picks
    the most independent of the rest until what is left is below _QR_TOLERANCE. Every candidate
    not chosen is named with its reason: the gauge, unobservable (no effect on the residual), or
    merged into the chosen ones it is a combination of.
    """
    config = config or IdentificationConfig()
    from scipy.linalg import qr
    cand = [c for c in candidates if c != LENGTH_GAUGE]
    J = _whitened_jacobian(model, data, config, cand)
    norms = np.linalg.norm(J, axis=0)
    top = norms.max()
    fixed = [{"name": LENGTH_GAUGE, "reason": f"gauge: line constraints carry no length scale; held at "
                                              f"{model.a_m[1]:.6f} m (--reference-length-m)"}]
    # ``unobservable``: what no design can see on this model (from exact data, see
    # structural_base_parameters), whatever residual the linearisation point leaves.
    dead = (norms <= _DEAD_COLUMN * top) | np.array([c in unobservable for c in cand])
    Jn = J / np.where(dead, 1.0, norms)
    forced = [i for i, c in enumerate(cand) if c in OFFSET_PARAMETERS and not dead[i]]
    chosen: list[int] = []
    if forced:
        Qf, Rf, pf = qr(Jn[:, forced], mode="economic", pivoting=True)
        ok = np.abs(np.diag(Rf)) > _QR_TOLERANCE
        chosen = [forced[k] for k in pf[ok]]
        chosen = [i for i in forced if i in chosen]
        Qf = np.linalg.qr(Jn[:, chosen])[0]
    rest = [i for i in range(len(cand)) if i not in chosen and not dead[i]]
    if rest:
        # Columns the same to within the tolerance (d_6 and oz both slide the beam along the flange z) are a
        # tie that the pivoting breaks by rounding: the first candidate of each is offered, the others merge.
        cos = np.abs(_gram(Jn[:, rest]))
        sin = np.sqrt(np.maximum(1.0 - cos * cos, 0.0))
        rest = [i for k, i in enumerate(rest) if not (sin[k, :k] < _QR_TOLERANCE).any()]
        A = Jn[:, rest]
        if chosen:
            A = A - Qf @ (Qf.T @ A)
        _, R, piv = qr(A, mode="economic", pivoting=True)
        d = np.abs(np.diag(R))
        chosen += [rest[k] for k, keep in zip(piv, d > _QR_TOLERANCE) if keep]
    chosen_set = set(chosen)
    Jc = Jn[:, chosen]
    for i, c in enumerate(cand):
        if i in chosen_set:
            continue
        if dead[i]:
            fixed.append({"name": c, "reason": "unobservable: it does not change any beam's line"})
            continue
        coef = np.linalg.lstsq(Jc, Jn[:, i], rcond=None)[0]
        big = np.argsort(-np.abs(coef))[:3]
        big = [k for k in big if abs(coef[k]) > 0.05 * np.abs(coef).max()]
        fixed.append({"name": c, "reason": "merged into " + ", ".join(cand[chosen[k]] for k in big)
                      + ": not separable with line constraints"})
    names = tuple(cand[i] for i in sorted(chosen, key=lambda i: ALL_PARAMETERS.index(cand[i])))
    return BaseParameters(names=names, fixed=tuple(fixed), rank=len(chosen))


_STRUCTURAL: dict = {}


def structural_base_parameters(model: RobotModel, config: IdentificationConfig | None = None) -> BaseParameters | None:
    """The base parameters a rich design identifies on this model (two placements, 3 x 3 (s, roll) grids
    on two IK arms), to tell a design that loses some of them; None if no such design can be made."""
    key = (model.name, model.a_m.tobytes(), model.alpha_rad.tobytes(), model.d_m.tobytes(),
           model.beta_rad.tobytes(), model.laser.direction.tobytes(), model.laser.origin_m.tobytes())
    if key in _STRUCTURAL:
        return _STRUCTURAL[key]
    from .design import PoseDesign, aimed_configurations
    design = PoseDesign(s_m=(-0.08, 0.0, 0.08), phi_rad=(-np.pi / 2, 0.0, np.pi / 2))
    qs, labels = [], []
    for k, q0 in enumerate((np.array([0.2, 0.3, 0.1, 0.4, 0.9, 0.3]), np.array([-0.4, 0.1, 0.3, -0.6, -1.1, 0.2]))):
        o, d = beam(model, q0)
        try:
            poses = aimed_configurations(model, o + 0.35 * d, d, q0, design)
        except CalibError:
            continue
        qs.append(poses.q_rad)
        labels += [f"p{k}"] * len(poses.q_rad)
    out = None
    if len(labels) >= 12:
        data = JointSets(np.vstack(qs), tuple(labels), model.joint_names)
        # Exact data of the nominal model: linearised where the beams are on their lines.
        out = select_base_parameters(model, data, dataclasses.replace(config or IdentificationConfig(), initial={}))
    _STRUCTURAL[key] = out
    return out


def full_scope_parameters(model: RobotModel, data: JointSets, config: IdentificationConfig) -> BaseParameters:
    """The base parameters of ``data`` for the full scope, or a DataError when the design cannot
    identify all that the device can (fixed roll, too few poses), with what is missing."""
    if config.method != "symmetric":
        raise DataError("--model-scope full needs the symmetric method")
    check_data(data, config)
    ref = structural_base_parameters(model, config)
    never = tuple(f["name"] for f in ref.fixed if f["reason"].startswith("unobservable")) if ref is not None else ()
    base = select_base_parameters(model, data, config, unobservable=never)
    if ref is not None and base.rank < ref.rank:
        missing = [n for n in ref.names if n not in base.names]
        raise DataError(f"--model-scope full: these joint sets identify {base.rank} of the {ref.rank} base "
                        f"parameters (not separable: {', '.join(missing) or 'a combination'}); the design needs "
                        "poses spread along and rolled about the beam (e.g. a 3 x 3 (s, roll) grid per placement)")
    n_unknown = base.rank + 4 * len(data.placement_labels)
    if 4 * len(data) <= n_unknown:
        raise DataError(f"--model-scope full: {len(data)} joint sets give {4 * len(data)} equations for {n_unknown} "
                        f"unknowns ({base.rank} base parameters + 4 per placement line); record more joint sets")
    return base


def identify_scope(model: RobotModel, data: JointSets, config: IdentificationConfig | None = None,
                   scope: str = "offsets", *, progress=None) -> IdentificationResult:
    """``identify`` in a model scope: ``offsets`` (config.parameters) or ``full`` (the base parameters)."""
    config = config or IdentificationConfig()
    if scope not in MODEL_SCOPES:
        raise DataError(f"unknown model scope '{scope}'; choose from {', '.join(MODEL_SCOPES)}")
    if scope == "offsets":
        res = identify(model, data, config, progress=progress)
        res.fixed_parameters = [{"name": "delta_1", "reason": "unobservable: a base yaw is absorbed by the unknown "
                                                              "device pose"},
                                {"name": "geometry", "reason": "held at the model's DH values (model scope offsets)"}]
        return res
    if data.joint_names != model.joint_names:
        raise DataError(f"joint names {list(data.joint_names)} do not match the model's {list(model.joint_names)}")
    # Linearise where the beams are on their lines (the offsets fit), not at the nominal model, where
    # they are millimetres off and the absorbed base parameters look observable.
    start = identify(model, data, dataclasses.replace(config, loss="linear"))
    init = {**{p: start.value(p) for p in start.parameters}, **dict(config.initial)}
    config = dataclasses.replace(config, initial=init)
    base = full_scope_parameters(model, data, config)
    res = identify(model, data, dataclasses.replace(config, parameters=base.names), progress=progress)
    res.model_scope = "full"
    res.fixed_parameters = list(base.fixed)
    return res


# The tolerances a bias budget is quoted per: 0.1 mm of a length, 0.01 deg of an angle (or mount tilt).
BUDGET_LENGTH_M = 1e-4
BUDGET_ANGLE_RAD = np.radians(0.01)


def _is_length(name: str) -> bool:
    return name.startswith(("a_", "d_")) or name in ("oy", "oz")


def bias_budget(model: RobotModel, data: JointSets, result: IdentificationResult,
                config: IdentificationConfig | None = None) -> dict[str, np.ndarray]:
    """The alias matrix of a fit: the bias of each estimated parameter per BUDGET_LENGTH_M / BUDGET_ANGLE_RAD
    of each candidate (FULL_CANDIDATES) it does not estimate, linearised at the result.

    bias = J_e^+ J_u du, with J the whitened, line-projected Jacobian: what the least-squares fit puts
    into its parameters when the robot is off the model by du (the fit makes J_e dx = J_u du, what the
    data of the true robot shows). Returns {unestimated name: (n_estimated,)}.
    """
    config = config or IdentificationConfig()
    est = list(result.parameters)
    others = [c for c in FULL_CANDIDATES if c not in est]
    init = {**dict(config.initial), **{p: float(v) for p, v in zip(result.parameters, result.values)}}
    cfg = dataclasses.replace(config, initial=init)
    J = _whitened_jacobian(model, data, cfg, tuple(est) + tuple(others))
    alias = np.linalg.pinv(J[:, :len(est)]) @ J[:, len(est):]
    return {c: alias[:, k] * (BUDGET_LENGTH_M if _is_length(c) else BUDGET_ANGLE_RAD) for k, c in enumerate(others)}


def identify_screened(model: RobotModel, data: JointSets, skipped: list[str],
                      config: IdentificationConfig | None = None, scope: str = "offsets") -> IdentificationResult:
    """:func:`identify` on joint sets read from a bag after ``skipped`` unusable ones were left out.

    The skipped sets are warnings of the result; if what is left is too little to fit, that is a
    fit that cannot be made (IdentificationError, exit 3), not a bad input file.
    """
    try:
        res = identify_scope(model, data, config, scope)
    except DataError as exc:
        if not skipped:
            raise
        raise IdentificationError(f"{exc} (after {len(skipped)} unusable joint set(s) were skipped; "
                                  f"the first: {skipped[0]})") from None
    res.warnings.extend(skipped)
    return res
