"""When the arm has arrived and the spots where it stopped have settled: the aimer's decisions, plain.

:class:`ArrivalDetector` says when the arm is still at its goal, from the joint_states messages.
:class:`SpotPairer` matches the two PSDs' spot messages of one sample by their stamp.
:class:`SpotSettler` is the measurement: spot pairs come in one by one (only those of the arm
at rest: the caller filters by stamp). They are averaged in blocks of ``block``; two consecutive
blocks that agree within ``tolerance_m`` (or 2 % of the spot's size, far from the centre) are the
measurement. Near the centre (within ``fine_below_m``) the aimed/not-aimed decision is against the
sensor noise, so three blocks are averaged. A sensor has lost the beam when the newest blocks,
two or more and NaN alike, are NaN on it and their samples span ``nan_confirm_s`` by their stamps.
By the stamps, not by when they arrived: a stalled driver or device (a loaded machine) delivers a
burst of NaN samples at once, or goes quiet after one; neither is a beam off a sensor for that long.
"""

from __future__ import annotations

import numpy as np


class ArrivalDetector:
    """The arm has arrived at ``goal``: ``needed`` consecutive joint_states messages with every
    reading within ``tolerance_rad`` of it and every velocity below ``still_velocity_rad_s``.

    One reading still is not enough: the arm passes through the goal at a reversal, or rings on past
    it. Each message is judged once, by its stamp: a waiting side wakes up more often than messages
    come, and the same message seen twice must not count as two.
    """

    def __init__(self, goal, tolerance_rad: float, still_velocity_rad_s: float, needed: int = 2):
        if needed < 1:
            raise ValueError("needed must be >= 1")
        self.goal = np.asarray(goal, dtype=float)
        self.tol, self.vtol, self.needed = float(tolerance_rad), float(still_velocity_rad_s), int(needed)
        self._last: int | None = None               # stamp [ns] of the message judged last
        self._still = 0                             # consecutive still messages at the goal

    def judge(self, stamp_ns: int, q, qd) -> bool:
        """The newest joint_states message (positions ``q``, None before any; velocities ``qd``):
        whether the arm has now arrived."""
        if stamp_ns != self._last:
            self._last = stamp_ns
            there = q is not None and np.max(np.abs(np.asarray(q, dtype=float) - self.goal)) < self.tol \
                and np.max(np.abs(qd)) < self.vtol
            self._still = self._still + 1 if there else 0
        return self._still >= self.needed


class SpotPairer:
    """The PSD1 and PSD2 halves (``k`` 0 and 1) of one sample, matched by their stamp [ns].

    A driver publishes both spots of a sample with one stamp, on two topics: they may arrive in
    either order, interleaved with other samples. A half waits for its other half; past
    ``max_pending`` waiting halves the oldest is given up (its other half lost: ``dropped``).
    A second half of the same PSD and stamp while the first still waits is a duplicate: ignored
    (``duplicates``), never paired with the first.
    """

    def __init__(self, max_pending: int = 100):
        if max_pending < 1:
            raise ValueError("max_pending must be >= 1")
        self.max_pending = int(max_pending)
        self._pending: dict[int, tuple[int, np.ndarray]] = {}     # stamp -> (k, xy), oldest first
        self.dropped = self.duplicates = 0

    def add(self, k: int, stamp_ns: int, x: float, y: float) -> np.ndarray | None:
        """One half; the pair (x1, y1, x2, y2) [m] once both halves of its stamp are in, else None."""
        if k not in (0, 1):
            raise ValueError("k is 0 (PSD1) or 1 (PSD2)")
        xy = np.array([x, y], dtype=float)
        other = self._pending.get(stamp_ns)
        if other is None:
            self._pending[stamp_ns] = (k, xy)
            if len(self._pending) > self.max_pending:
                del self._pending[next(iter(self._pending))]
                self.dropped += 1
            return None
        if other[0] == k:
            self.duplicates += 1
            return None
        del self._pending[stamp_ns]
        return np.concatenate([xy, other[1]] if k == 0 else [other[1], xy])


class SpotSettler:
    def __init__(self, block: int, tolerance_m: float, fine_below_m: float, nan_confirm_s: float = 0.3):
        if block < 1:
            raise ValueError("block must be >= 1")
        self.block, self.tol = int(block), float(tolerance_m)
        self.fine, self.nan_confirm_s = fine_below_m, nan_confirm_s
        self._fresh: list[np.ndarray] = []
        self._stamps: list[int] = []
        self._blocks: list[np.ndarray] = []

    def add(self, pairs, stamps_ns) -> None:
        """More spot pairs (4 values each: x1, y1, x2, y2 [m]; NaN where a PSD sees nothing) and the
        stamps of their samples [ns] (the messages' header stamps), in order."""
        pairs, stamps_ns = list(pairs), list(stamps_ns)
        if len(pairs) != len(stamps_ns):
            raise ValueError("one stamp per spot pair")
        self._fresh.extend(np.asarray(p, dtype=float) for p in pairs)
        self._stamps.extend(int(t) for t in stamps_ns)
        n = self.block
        while len(self._fresh) >= (len(self._blocks) + 1) * n:
            k = len(self._blocks)
            self._blocks.append(np.mean(self._fresh[k * n:(k + 1) * n], axis=0))

    @property
    def seen(self) -> tuple[int, int]:
        """(spot pairs taken, blocks made): what a timeout message reports."""
        return len(self._fresh), len(self._blocks)

    def result(self) -> np.ndarray | None:
        """The settled spots (NaN where lost), or None while they are still settling.

        Lost is judged on the newest blocks only: samples of the arm before it stopped can lead the
        fresh ones (stamped at reception, computed or read earlier) and be NaN where the move swept
        the beam off a sensor; a block NaN elsewhere after them (finite, or the other PSD lost)
        ends that run.
        """
        blocks = self._blocks
        for k in range(1, len(blocks)):
            a, b = blocks[k - 1], blocks[k]
            if np.isfinite(a).all() and np.isfinite(b).all() and \
                    np.max(np.abs(b - a)) <= max(self.tol, 0.02 * np.max(np.abs(b))):
                if np.max(np.abs(b)) > self.fine:
                    return b
                if len(blocks) >= k + 3:
                    return np.mean(blocks[k:k + 3], axis=0)
                return None                              # settled near the centre: wait for more samples
        if not blocks or np.isfinite(blocks[-1]).all():
            return None
        # The newest run of blocks NaN where the newest is (one PSD lost, or both): blocks[first:].
        lost = np.isnan(blocks[-1])
        first = len(blocks) - 1
        while first > 0 and np.array_equal(np.isnan(blocks[first - 1]), lost):
            first -= 1
        if len(blocks) - first >= 2:
            n = self.block
            span_ns = self._stamps[len(blocks) * n - 1] - self._stamps[first * n]
            if span_ns >= self.nan_confirm_s * 1e9:
                return blocks[-1]
        return None
