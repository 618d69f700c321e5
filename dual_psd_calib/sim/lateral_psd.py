"""The virtual PSD's sensor: an ideal lateral-effect (continuous) PSD, plain numpy.

Its output is the spot centroid itself, linear over the whole active area, plus Gaussian
noise; in the PSD's own in-plane frame (x, y), origin at the centre of the active area,
metres. Only the simulator reads it: the real device is a quadrant cell
(:class:`dual_psd_calib.core.sensors.QuadrantPSD`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..core.checks import non_negative, positive
from ..core.sensors import spot_array, spot_noise

__all__ = ["LateralPSD"]


@dataclass(frozen=True)
class LateralPSD:
    """Lateral-effect PSD with a square active area of half side ``half_width_m``.

    The reading is the spot position itself (ideal linear response) plus
    independent Gaussian noise of ``noise_std_m`` per axis.  A spot outside
    the active area (|x| or |y| > half_width_m, the edge itself counts as
    inside) or with a non-finite coordinate reads NaN on both axes.  When
    ``saturation_m`` is set the noisy reading is clipped to +-saturation_m.
    Invalid configuration raises :class:`~dual_psd_calib.errors.InputError`.
    """

    half_width_m: float = 5.0e-3
    noise_std_m: float = 2.0e-6
    saturation_m: Optional[float] = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "half_width_m",
                           positive("PSD half_width_m", self.half_width_m))
        object.__setattr__(self, "noise_std_m",
                           non_negative("PSD noise_std_m", self.noise_std_m))
        if self.saturation_m is not None:
            object.__setattr__(self, "saturation_m",
                               positive("PSD saturation_m", self.saturation_m))

    def inside(self, spot_xy_m) -> np.ndarray:
        """Boolean (...,) mask: finite spot on the active area."""
        s = spot_array(spot_xy_m)
        with np.errstate(invalid="ignore"):
            return np.all(np.isfinite(s) & (np.abs(s) <= self.half_width_m), axis=-1)

    def measure(self, spot_xy_m, rng: Optional[np.random.Generator] = None) -> np.ndarray:
        """Reading (..., 2) in metres for true spot positions (..., 2).

        Noise is added only when ``rng`` is given (a numpy Generator); the
        noise is drawn for every spot, valid or not, so the stream consumed
        from ``rng`` does not depend on which spots are valid.
        """
        s = spot_array(spot_xy_m)
        ok = self.inside(s)
        out = s + spot_noise(rng, s.shape, self.noise_std_m)     # (it checks rng)
        if self.saturation_m is not None:
            out = np.clip(out, -self.saturation_m, self.saturation_m)
        out[~ok] = np.nan
        return out
