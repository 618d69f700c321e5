"""From a parsed frame to the two spots [m], with the device's configuration.

``$PSD2`` frames carry positions; ``$PSQ`` frames carry photocurrents, which
the quadrant model of each PSD (spot radius, gap, gain balance) turns into
positions. A spot whose intensity (the sum signal, or the sum of the four
currents) is below ``min_intensity`` is NaN: there is no light on it, and a
stale position must never stand in for it. Nor is a position outside the
PSD's active area (|x| or |y| beyond its half side, e.g. 1e302 m from a line
with a valid checksum) a spot: NaN too, and counted as ``off_area``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..core.checks import non_negative
from ..core.sensors import QuadrantPSD
from ..errors import InputError
from .protocol import FrameError, PositionFrame, QuadrantFrame

__all__ = ["DeviceConfig", "FORMATS", "frame_spots"]

FORMATS = ("psd2", "quadrant")
NAN2 = (math.nan, math.nan)


@dataclass(frozen=True)
class DeviceConfig:
    """What the driver must know of the device to turn frames into spots."""

    frame_format: str = "psd2"
    min_intensity: float = 1.0
    quadrant1: QuadrantPSD = field(default_factory=QuadrantPSD)
    quadrant2: QuadrantPSD = field(default_factory=QuadrantPSD)

    def __post_init__(self):
        if self.frame_format not in FORMATS:
            raise InputError(f"frame_format {self.frame_format!r}: one of {', '.join(FORMATS)}")
        object.__setattr__(self, "min_intensity", non_negative("min_intensity", self.min_intensity))


def _quadrant(model: QuadrantPSD, currents, min_intensity: float) -> tuple[float, float]:
    if sum(currents) < min_intensity:
        return NAN2
    x, y = model.position(*currents)
    x, y = float(x), float(y)
    return (x, y) if math.isfinite(x) and math.isfinite(y) else NAN2


def _on_area(spot: tuple[float, float], model: QuadrantPSD, drops: dict | None) -> tuple[float, float]:
    hw = model.half_width_m
    if math.isnan(spot[0]) or (abs(spot[0]) <= hw and abs(spot[1]) <= hw):
        return spot
    if drops is not None:
        drops["off_area"] = drops.get("off_area", 0) + 1
    return NAN2


def frame_spots(frame: PositionFrame | QuadrantFrame, config: DeviceConfig,
                drops: dict | None = None) -> tuple[tuple[float, float], tuple[float, float]]:
    """``(spot1, spot2)``, each (x, y) [m] or NaN; FrameError('wrong_format') for the other frame type.

    A spot outside its PSD's active area is NaN, and counted in ``drops['off_area']`` if given.
    """
    if isinstance(frame, PositionFrame):
        if config.frame_format != "psd2":
            raise FrameError("wrong_format", "a $PSD2 frame, but frame_format is quadrant")
        s1 = (frame.x1_m, frame.y1_m) if frame.sum1 >= config.min_intensity else NAN2
        s2 = (frame.x2_m, frame.y2_m) if frame.sum2 >= config.min_intensity else NAN2
    else:
        if config.frame_format != "quadrant":
            raise FrameError("wrong_format", "a $PSQ frame, but frame_format is psd2")
        s1 = _quadrant(config.quadrant1, frame.currents1, config.min_intensity)
        s2 = _quadrant(config.quadrant2, frame.currents2, config.min_intensity)
    return _on_area(s1, config.quadrant1, drops), _on_area(s2, config.quadrant2, drops)
