"""Predicting the next aimed pose of a campaign from the joint sets recorded so far.

The nominal model is off by the very offsets being calibrated, so a move
planned on it drifts the beam off the line: the aimer then walks in short
steps, measuring the drift as it goes (``Aimer.move_along_beam``). Once a
few joint sets are recorded, an offsets fit on them (the same
:func:`~dual_psd_calib.core.identification.identify` the calibration
uses, on whatever placements already have two sets or more) knows the arm
better than the nominal model: the move along the *fitted* beam from the
last aimed pose lands the beam on the line to within the fit's error, so
the arm goes there in one move and the servo needs one correction.

Where the fit is not determined yet (the first two poses of the first
placement) there is no prediction and the aimer walks as before. A fit
that is only partly determined (three poses of one placement) still
predicts well along the directions the design has used; its
undetermined part is the minimum-norm one (the solver's truncated
Gauss-Newton step), and a move that loses the spots anyway falls back to
walking (see ``Aimer.move_to``).
"""

from __future__ import annotations

import numpy as np

from ..errors import CalibError
from .design import beam_motion, beam_twist_step
from .geometry import line_deviation
from .identification import IdentificationConfig, identify
from .jointsets import JointSets
from .kinematics import beam
from .model import RobotModel

# A fitted offset beyond this is not trusted for prediction (a far-off minimum or a wrong model).
_PLAUSIBLE_RAD = np.radians(10.0)
# The predicted move is solved in pieces of about this much joint motion (computed only: one move).
_PIECE_RAD = np.radians(5.0)
# The drift fit: at least this many stops of the placement, finite differences of this step, and
# singular values below this fraction of the largest left out (not determined by the stops).
_MIN_STOPS = 3
_MIN_SPREAD_RAD = np.radians(1.0)               # and spread over more than this on some joint
_FD_RAD = 1e-6
_DRIFT_RCOND = 1e-3


class MovePredictor:
    """Recorded aimed poses per placement, and the offsets fit on them.

    One predictor lives across the placements of a campaign (the node keeps
    it across ``run_campaign`` calls): each placement adds its own unknown
    line, all of them the same offsets.
    """

    def __init__(self, model: RobotModel, config: IdentificationConfig | None = None):
        self.model = model
        self.config = config or IdentificationConfig(max_iterations=30)
        self._q: list[np.ndarray] = []
        self._labels: list[str] = []
        self._n_placements = 0
        self.label = ""
        self.offsets_rad: np.ndarray | None = None   # the last usable fit (None: no prediction yet)
        self.mount = model.laser
        self.fitted_on = 0                            # joint sets the last usable fit used
        self._stops: list[tuple[np.ndarray, np.ndarray]] = []

    def start_placement(self) -> str:
        """A new device placement (a new line): the sets from now on are on it."""
        self._n_placements += 1
        self.label = f"placement_{self._n_placements}"
        self._stops = []
        return self.label

    def observe(self, q: np.ndarray, spots_m: np.ndarray) -> None:
        """Spots measured with the arm at rest at ``q`` (any stop of this placement, aimed or not)."""
        e = np.asarray(spots_m, dtype=float)
        if e.shape == (4,) and np.isfinite(e).all():
            self._stops.append((np.array(q, dtype=float), e))

    def drift_offsets(self, sensitivity) -> np.ndarray | None:
        """Offsets from this placement's stops alone (before an identify fit is determined), or None.

        Every stop's spots, through the measured device sensitivity S (spots per beam deviation in the
        frame of the probed pose), are the true beam's deviation there: v = S^-1 e. Linearised in the
        offsets about the nominal model, v = dev_nominal(q) + A(q) delta + c, with c the (unknown) offset
        of the true line in that frame; least squares over the stops, the directions the stops do not
        determine left at zero (truncated SVD). A walk of a few steps along one design move determines
        what the next moves need.
        """
        if sensitivity is None or len(self._stops) < _MIN_STOPS:
            return None
        Q = np.array([q for q, _ in self._stops])
        if np.max(Q.max(axis=0) - Q.min(axis=0)) < _MIN_SPREAD_RAD:
            return None                              # stops around one pose: nothing learnt of the drift
        v = np.linalg.solve(sensitivity.S, np.array([e for _, e in self._stops]).T).T
        frame = tuple(np.broadcast_to(a, (len(Q),) + np.shape(a)) for a in sensitivity.frame)

        def dev(delta):
            o, d = beam(self.model, Q, delta, self.model.laser)
            return line_deviation(o, d, *frame)[0]

        dev0 = dev(np.zeros(6))
        cols = []
        for j in range(1, 6):                            # delta_2..delta_6, as identify (delta_1: a line's turn)
            h = np.zeros(6)
            h[j] = _FD_RAD
            cols.append(((dev(h) - dev0) / _FD_RAD).reshape(-1))
        A = np.column_stack(cols + [np.tile(np.eye(4), (len(Q), 1))])
        x, *_ = np.linalg.lstsq(A, (v - dev0).reshape(-1), rcond=_DRIFT_RCOND)
        delta = np.concatenate([[0.0], x[:5]])
        return delta if np.isfinite(delta).all() and np.abs(delta).max() < _PLAUSIBLE_RAD else None

    def offsets(self, sensitivity=None) -> tuple[np.ndarray | None, str]:
        """The offsets to predict with, and where from: ("identify", "drift" or "" for none)."""
        if self.offsets_rad is not None:
            return self.offsets_rad, "identify"
        delta = self.drift_offsets(sensitivity)
        return (delta, "drift") if delta is not None else (None, "")

    @property
    def n_sets(self) -> int:
        return len(self._q)

    def add(self, q: np.ndarray) -> None:
        """An aimed pose was recorded at the current placement: fit again on everything usable."""
        if not self.label:
            self.start_placement()
        self._q.append(np.array(q, dtype=float))
        self._labels.append(self.label)
        self._fit()

    def _fit(self) -> None:
        labels = np.array(self._labels)
        keep = np.array([np.sum(labels == lab) >= 2 for lab in labels])   # identify wants 2 per line
        if keep.sum() < 3:
            return
        data = JointSets(np.array(self._q)[keep], tuple(labels[keep]), self.model.joint_names)
        try:
            res = identify(self.model, data, self.config)        # DataError while not determined
        except CalibError:
            return                                   # not determined (yet): keep the previous fit
        if not (res.converged and np.isfinite(res.offsets_rad).all()
                and np.abs(res.offsets_rad).max() < _PLAUSIBLE_RAD):
            return
        self.offsets_rad, self.mount, self.fitted_on = res.offsets_rad.copy(), res.mount, len(data)

    def target(self, q_aimed: np.ndarray, ds_m: float, dphi_rad: float, sensitivity=None, *,
               nominal: bool = False) -> np.ndarray | None:
        """Readings of the aimed pose (ds, dphi) from the aimed pose ``q_aimed``; None without a fit.

        The move slides/rolls along the beam of the fitted kinematics at ``q_aimed`` (which is on the
        line: that pose is aimed), solved exactly by IK on the branch nearest ``q_aimed``. The fit is
        identify's where determined, else this placement's drift fit (:meth:`drift_offsets`); with
        ``nominal``, the nominal model where there is no fit yet.
        """
        delta, _source = self.offsets(sensitivity)
        if delta is None:
            if not nominal:
                return None
            delta = np.zeros(6)
        mount = self.mount if _source == "identify" else self.model.laser
        q = np.asarray(q_aimed, dtype=float)
        # In pieces, each on the IK branch nearest the last: one jump of 90 deg of roll could land on
        # another branch (a wrist flip). Rolls about and slides along one line commute, so the pieces
        # add up to the whole move.
        full = beam_twist_step(self.model, q, ds_m, dphi_rad, delta=delta, mount=mount)
        n = max(1, int(np.ceil(np.max(np.abs(full)) / _PIECE_RAD)))
        try:
            for _ in range(n):
                nxt = beam_motion(self.model, q, ds_m / n, dphi_rad / n, delta=delta, mount=mount)
                if np.max(np.abs(nxt - q)) > 3 * _PIECE_RAD:
                    return None                     # the branch jumped: no prediction, walk instead
                q = nxt
        except CalibError:
            return None
        return q
