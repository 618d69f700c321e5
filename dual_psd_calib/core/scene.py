"""The cell as plain arrays, in the robot's base frame: what /calibration/markers draws.

Beams come from :func:`kinematics.beam`, the fitted lines from the
identification result; nothing here is new math, only where things are:

* the beam now (nominal model; calibrated too once there is a result),
* every recorded joint set's beam (calibrated geometry once there is one),
* each placement's fitted line,
* residual arrows: at each station (PSD1 and the mirror image of PSD2, as
  the identification measures them), from the line to where the beam
  crosses the plane normal to it, scaled up (micrometres are invisible),
* the device estimate: PSD1's square at the line's first station and PSD2's
  square unfolded onto the line at the second (the reflection folds it away
  in the real device; its roll about the line is not identified, so the
  squares' in-plane axes are the line's own basis), with the latest spots.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import perpendicular_basis, unit
from .jointsets import JointSets
from .kinematics import beam
from .model import LaserMount, RobotModel

__all__ = ["Scene", "build_scene", "calibrated_geometry", "plane_crossing", "DEFAULT_BEAM_LENGTH_M",
           "RESIDUAL_SCALE", "PSD_HALF_WIDTH_M"]

# A beam with nothing to end on is drawn this long [m].
DEFAULT_BEAM_LENGTH_M = 0.6
# Residual arrows: 1 um of residual drawn as 1 mm.
RESIDUAL_SCALE = 1000.0
# Half the side of a PSD's active area [m]: the reference fixture's (optics.DualPSD.standard).
PSD_HALF_WIDTH_M = 5e-3
# The fitted line is drawn from this far before the nearest laser position to this far past PSD2 [m].
_LINE_MARGIN_M = 0.05


def calibrated_geometry(model: RobotModel, result=None) -> tuple[RobotModel, np.ndarray | None, LaserMount]:
    """(calibrated model, joint offsets delta, laser mount) of an identification result; the nominal without one.

    A result that carries its calibrated model (the full model scope) gives
    that model, whose zero offsets already hold the deltas.
    """
    if result is None:
        return model, None, model.laser
    calibrated = getattr(result, "calibrated_model", None)
    if callable(calibrated):
        m = calibrated()
        return m, None, m.laser
    return model, np.asarray(result.offsets_rad, dtype=float), result.mount


def plane_crossing(o: np.ndarray, d: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Where rays (o, d) (..., 3) cross the plane through ``point`` normal to ``normal``."""
    t = np.einsum("...i,...i->...", point - o, normal) / np.einsum("...i,...i->...", d, normal)
    return o + t[..., None] * d


@dataclass
class Scene:
    """Segments are (start, end) pairs: arrays (..., 2, 3) [m], base frame."""

    beam_now: np.ndarray | None = None                  # (2, 3) nominal model
    beam_now_calibrated: np.ndarray | None = None       # (2, 3) calibrated geometry
    joint_set_beams: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))
    joint_set_placements: tuple[str, ...] = ()
    lines: dict[str, np.ndarray] = field(default_factory=dict)            # label -> (2, 3)
    # (N, 2 stations, 2, 3): arrow start on the line, end at start + scale * (crossing - start).
    residual_arrows: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2, 3)))
    residual_scale: float = RESIDUAL_SCALE
    # label -> (2 sensors, 5, 3): each square's corners, closed (the first repeated).
    squares: dict[str, np.ndarray] = field(default_factory=dict)
    spots: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))    # valid spots, world points
    current_placement: str | None = None


def _stations(line: tuple[np.ndarray, np.ndarray], separation_m: float):
    a, u = (np.asarray(v, dtype=float) for v in line)
    u = unit(u)
    return a, a + separation_m * u, u


def build_scene(model: RobotModel, *, q_now: np.ndarray | None = None, data: JointSets | None = None,
                result=None, result_data: JointSets | None = None, separation_m: float = 0.06,
                spots_m: np.ndarray | None = None, current_placement: str | None = None,
                residual_scale: float = RESIDUAL_SCALE, half_width_m: float = PSD_HALF_WIDTH_M) -> Scene:
    """The scene of a cell: readings ``q_now``, recorded joint sets ``data``, an identification ``result``
    (of the joint sets ``result_data``, whose residuals are drawn), and the latest spots ``spots_m``
    ((2, 2): PSD1 x y, PSD2 x y in each sensor's frame, NaN when invalid) on ``current_placement``'s squares.

    ``separation_m``: PSD1 to PSD2 along the line (the identification's second station).
    """
    cal_model, delta, mount = calibrated_geometry(model, result)
    lines = dict(result.lines) if result is not None else {}
    scene = Scene(residual_scale=float(residual_scale), current_placement=current_placement)
    if q_now is not None:
        q_now = np.asarray(q_now, dtype=float)
        end = lines.get(current_placement) if current_placement else None
        for attr, geometry in (("beam_now", (model, None, None)), ("beam_now_calibrated", (cal_model, delta, mount))):
            if attr == "beam_now_calibrated" and result is None:
                continue
            o, d = beam(geometry[0], q_now, geometry[1], geometry[2])
            stop = o + DEFAULT_BEAM_LENGTH_M * d
            if end is not None:
                _, b, u = _stations(end, separation_m)
                if d @ u > 0.1:          # aimed roughly along the line: end the beam at PSD2's station
                    stop = plane_crossing(o, d, b, u)
            setattr(scene, attr, np.stack([o, stop]))
    if data is not None and len(data):
        o, d = beam(cal_model, data.q_rad, delta, mount)
        stop = o + DEFAULT_BEAM_LENGTH_M * d
        for j, label in enumerate(data.placements):
            if label in lines:
                _, b, u = _stations(lines[label], separation_m)
                stop[j] = plane_crossing(o[j], d[j], b, u)
        scene.joint_set_beams = np.stack([o, stop], axis=1)
        scene.joint_set_placements = tuple(data.placements)
    for label, line in lines.items():
        a, b, u = _stations(line, separation_m)
        if result_data is not None and label in result_data.placements:
            o, _ = beam(cal_model, result_data.q_rad[np.asarray(result_data.placements) == label], delta, mount)
            back = float(np.min((o - a) @ u))
        else:
            back = -DEFAULT_BEAM_LENGTH_M
        scene.lines[label] = np.stack([a + (back - _LINE_MARGIN_M) * u, b + _LINE_MARGIN_M * u])
        E = perpendicular_basis(u)
        corners = half_width_m * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=float)
        scene.squares[label] = np.stack([c + corners @ E.T for c in (a, b)])
    if result is not None and result_data is not None and len(result_data):
        o, d = beam(cal_model, result_data.q_rad, delta, mount)
        arrows = np.full((len(result_data), 2, 2, 3), np.nan)
        for j, label in enumerate(result_data.placements):
            if label not in lines:
                continue
            a, b, u = _stations(lines[label], separation_m)
            for k, s in enumerate((a, b)):
                x = plane_crossing(o[j], d[j], s, u)
                arrows[j, k] = (s, s + residual_scale * (x - s))
        scene.residual_arrows = arrows[np.isfinite(arrows).all(axis=(1, 2, 3))]
    if spots_m is not None and current_placement in lines:
        a, b, u = _stations(lines[current_placement], separation_m)
        E = perpendicular_basis(u)
        pts = [c + E @ xy for c, xy in zip((a, b), np.asarray(spots_m, dtype=float)) if np.isfinite(xy).all()]
        scene.spots = np.array(pts).reshape(-1, 3)
    return scene
