"""A virtual dual-PSD device in a simulated cell: joint readings in, spot readings out.

Plain numpy, no ROS. The true beam comes from the cell's hidden truth (joint
zero offsets and laser mount, :func:`kinematics.beam`), the true spots from
the device as placed in the world (:func:`optics.spots`), and the readings
from the lateral-effect sensor model of each PSD (:class:`lateral_psd.LateralPSD`:
noise, NaN off the active area, optional saturation). No math is duplicated
here: this module only composes the core functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.kinematics import beam
from ..core.optics import DualPSD, spots
from ..errors import InputError
from .lateral_psd import LateralPSD
from .simcell import Placement, SimCell

__all__ = ["VirtualPSD"]


@dataclass(frozen=True)
class _Placed:
    """Everything measure() needs for one placement, swapped as one object."""

    placement: Placement
    device: DualPSD
    sensor1: LateralPSD
    sensor2: LateralPSD
    same_sensors: bool


class VirtualPSD:
    """The cell's dual-PSD device at one placement, seen by the cell's true robot.

    ``placement_label``: a label of ``cell.placements`` (``None`` or ``''``:
    the first one). ``noise_m``: per-axis reading noise of both PSDs [m]
    (``None``: the cell's ``psd_noise_m``). ``rng``: the numpy Generator the
    noise is drawn from (``None``: one seeded with the cell's seed, so runs
    are reproducible). ``saturation_m``: clip readings to +-saturation_m
    (``None``: no clipping).
    """

    def __init__(self, cell: SimCell, placement_label: str | None = None, noise_m: float | None = None,
                 rng: np.random.Generator | None = None, saturation_m: float | None = None):
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise InputError(f"rng must be a numpy.random.Generator or None, got {type(rng).__name__}")
        self._cell = cell
        self._noise = float(cell.psd_noise_m if noise_m is None else noise_m)
        self._saturation = saturation_m
        self._rng = rng if rng is not None else np.random.default_rng(cell.seed)
        # Validate the noise and saturation once, with the sensor model's own checks.
        LateralPSD(noise_std_m=self._noise, saturation_m=saturation_m)
        self._placed: _Placed
        # The true spots of the last single configuration: a driver sampling faster than the joint
        # states change asks for the same q many times. (placed, q bytes, spot1, spot2), swapped as one.
        self._last: tuple | None = None
        self.set_placement(placement_label)

    # -- configuration ---------------------------------------------------

    @property
    def cell(self) -> SimCell:
        return self._cell

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(p.label for p in self._cell.placements)

    @property
    def placement(self) -> Placement:
        return self._placed.placement

    @property
    def label(self) -> str:
        return self._placed.placement.label

    @property
    def device(self) -> DualPSD:
        """The device as placed in the world."""
        return self._placed.device

    @property
    def noise_m(self) -> float:
        return self._noise

    def set_placement(self, label: str | None) -> Placement:
        """Move the device to another placement of the cell (InputError for an unknown label)."""
        pl = self._cell.placements[0] if not label else self._cell.placement(str(label))
        dev = self._cell.placed_device(pl)
        sensors = [LateralPSD(half_width_m=p.half_width_m, noise_std_m=self._noise, saturation_m=self._saturation)
                   for p in (dev.psd1, dev.psd2)]
        # One assignment: a concurrent measure() sees the old or the new placement, never a mix.
        self._placed = _Placed(pl, dev, *sensors, sensors[0] == sensors[1])
        return pl

    # -- measurement -----------------------------------------------------

    def true_spots(self, q_readings) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free spots (..., 2) [m] for joint readings (6,) or (N, 6); NaN where invalid."""
        q = self._readings(q_readings)
        return self._true(self._placed, q)

    def measure(self, q_readings) -> tuple[np.ndarray, np.ndarray]:
        """PSD readings (spot1, spot2), each (2,) for q (6,) or (N, 2) for q (N, 6) [m].

        The true DH angles are ``q + theta_home + delta_true``; a beam that
        misses a sensor, or a spot off its active area, reads NaN (both axes).
        """
        q = self._readings(q_readings)
        placed = self._placed
        if q.ndim == 1:
            key, last = q.tobytes(), self._last
            if last is not None and last[0] is placed and last[1] == key:
                s1, s2 = last[2], last[3]
            else:
                s1, s2 = self._true(placed, q)
                self._last = (placed, key, s1, s2)
        else:
            s1, s2 = self._true(placed, q)
        if placed.same_sensors:
            # One sensor-model call for both PSDs (same model): half the overhead at high rates.
            both = placed.sensor1.measure(np.stack([s1, s2], axis=-2), self._rng)
            return both[..., 0, :], both[..., 1, :]
        return placed.sensor1.measure(s1, self._rng), placed.sensor2.measure(s2, self._rng)

    def _true(self, placed: _Placed, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o, d = beam(self._cell.truth_model, q, self._cell.offsets_rad, self._cell.mount)
        sp = spots(placed.device, o, d)
        if q.ndim == 1:
            return sp.psd1[0], sp.psd2[0]
        return sp.psd1, sp.psd2

    @staticmethod
    def _readings(q_readings) -> np.ndarray:
        try:
            q = np.asarray(q_readings, dtype=float)
        except (TypeError, ValueError):
            raise InputError("joint readings must be numeric, shape (6,) or (N, 6)") from None
        if q.ndim not in (1, 2) or q.shape[-1] != 6:
            raise InputError(f"joint readings must have shape (6,) or (N, 6), got {q.shape}")
        return q
