"""When the spots where the arm stopped have settled: the aimer's measurement, as a plain estimator.

Spot pairs come in one by one (only those of the arm at rest: the caller filters by stamp). They
are averaged in blocks of ``block``; two consecutive blocks that agree within ``tolerance_m`` (or
2 % of the spot's size, far from the centre) are the measurement. Near the centre (within
``fine_below_m``) the aimed/not-aimed decision is against the sensor noise, so three blocks are
averaged. NaN blocks twice running mean the beam is off a sensor, once that has lasted
``nan_confirm_s`` (a loaded machine can stall the joint states long enough for a driver to blank a
few samples).
"""

from __future__ import annotations

import numpy as np


class SpotSettler:
    def __init__(self, block: int, tolerance_m: float, fine_below_m: float, nan_confirm_s: float = 0.3):
        if block < 1:
            raise ValueError("block must be >= 1")
        self.block, self.tol = int(block), float(tolerance_m)
        self.fine, self.nan_confirm_s = fine_below_m, nan_confirm_s
        self._fresh: list[np.ndarray] = []
        self._blocks: list[np.ndarray] = []
        self._nan_since: float | None = None

    def add(self, pairs) -> None:
        """More spot pairs (4 values each: x1, y1, x2, y2 [m]; NaN where a PSD sees nothing)."""
        self._fresh.extend(np.asarray(p, dtype=float) for p in pairs)
        n = self.block
        while len(self._fresh) >= (len(self._blocks) + 1) * n:
            k = len(self._blocks)
            self._blocks.append(np.mean(self._fresh[k * n:(k + 1) * n], axis=0))

    @property
    def seen(self) -> tuple[int, int]:
        """(spot pairs taken, blocks made): what a timeout message reports."""
        return len(self._fresh), len(self._blocks)

    def result(self, now_s: float) -> np.ndarray | None:
        """The settled spots (NaN where lost), or None while they are still settling."""
        blocks = self._blocks
        for k in range(1, len(blocks)):
            a, b = blocks[k - 1], blocks[k]
            if not (np.isfinite(a).all() or np.isfinite(b).all()):
                self._nan_since = self._nan_since if self._nan_since is not None else now_s
                if now_s - self._nan_since >= self.nan_confirm_s:
                    return b
                continue
            if np.isfinite(a).all() and np.isfinite(b).all() and \
                    np.max(np.abs(b - a)) <= max(self.tol, 0.02 * np.max(np.abs(b))):
                if np.max(np.abs(b)) > self.fine:
                    return b
                if len(blocks) >= k + 3:
                    return np.mean(blocks[k:k + 3], axis=0)
                return None                              # settled near the centre: wait for more samples
        return None
