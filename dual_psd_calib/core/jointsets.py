"""The measurement of this method: joint readings at aimed configurations."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError


@dataclass(frozen=True)
class JointSets:
    """N aimed configurations, each labelled with its device placement.

    ``q_rad[j]`` are the six controller readings of configuration j, ordered
    as ``joint_names``; ``placements[j]`` is the label of the device
    placement (configurations sharing a label lie on the same unknown line).
    """

    q_rad: np.ndarray
    placements: tuple[str, ...]
    joint_names: tuple[str, ...] = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
    stamps_ns: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        q = np.asarray(self.q_rad, dtype=float)
        if q.ndim != 2 or q.shape[1] != len(self.joint_names):
            raise DataError(
                f"joint sets must be N x {len(self.joint_names)} readings, got shape {q.shape}")
        if len(self.placements) != q.shape[0]:
            raise DataError(
                f"{q.shape[0]} joint sets but {len(self.placements)} placement labels")
        bad = ~np.isfinite(q).all(axis=1)
        if bad.any():
            raise DataError(
                f"joint set {int(np.flatnonzero(bad)[0]) + 1} of {q.shape[0]} has a non-finite reading")
        if any(not isinstance(p, str) or not p for p in self.placements):
            raise DataError("every joint set needs a non-empty placement label")
        if self.stamps_ns and len(self.stamps_ns) != q.shape[0]:
            raise DataError(f"{q.shape[0]} joint sets but {len(self.stamps_ns)} stamps")
        q.setflags(write=False)
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "placements", tuple(self.placements))
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "stamps_ns", tuple(int(s) for s in self.stamps_ns))
        # Asked at every identification (and the data are frozen): worked out once.
        labels = tuple(dict.fromkeys(self.placements))
        lookup = {p: i for i, p in enumerate(labels)}
        index = np.array([lookup[p] for p in self.placements], dtype=int)
        index.setflags(write=False)
        object.__setattr__(self, "_labels", labels)
        object.__setattr__(self, "_index", index)

    def __len__(self) -> int:
        return self.q_rad.shape[0]

    @property
    def placement_labels(self) -> tuple[str, ...]:
        """Distinct labels in order of first appearance."""
        return self._labels

    def placement_index(self) -> np.ndarray:
        """Index into ``placement_labels`` for every joint set (read-only)."""
        return self._index

    def subset(self, mask: np.ndarray) -> "JointSets":
        idx = np.flatnonzero(np.asarray(mask)) if np.asarray(mask).dtype == bool else np.asarray(mask)
        return JointSets(
            q_rad=self.q_rad[idx],
            placements=tuple(self.placements[i] for i in idx),
            joint_names=self.joint_names,
            stamps_ns=tuple(self.stamps_ns[i] for i in idx) if self.stamps_ns else (),
        )


# How far past a joint limit a reading may lie and still be a reading of the arm (encoder noise, a
# controller that stops just beyond its soft limit). Beyond it the number is not a joint position.
LIMIT_TOLERANCE_RAD = 0.01


def reading_problem(q, joint_names, lower_rad=None, upper_rad=None) -> str:
    """Why the readings ``q`` are not a joint set of this arm ('' if they are one).

    The one rule for the recorder (before it acknowledges a set) and for reading a bag (which skips
    such a set with a warning): every reading finite and, given the model's limits, within them
    (plus LIMIT_TOLERANCE_RAD).
    """
    q = np.asarray(q, dtype=float)
    names = tuple(joint_names)
    for i, v in enumerate(q):
        if not np.isfinite(v):
            return f"{names[i]} reading {v} is not finite"
    if lower_rad is not None and upper_rad is not None:
        for i, v in enumerate(q):
            lo, hi = float(lower_rad[i]), float(upper_rad[i])
            if not lo - LIMIT_TOLERANCE_RAD <= v <= hi + LIMIT_TOLERANCE_RAD:
                return (f"{names[i]} reading {v:.6g} rad is outside the joint limits "
                        f"[{lo:.4g}, {hi:.4g}] rad")
    return ""


class JointSetFilter:
    """The one rule, live (calibration_service) and offline (bag reading), for which sets are used.

    :meth:`check` answers '' for a set to use, else why it is not used: a repeat of a set already
    seen (the same stamp, label and readings: a latched history sent again, a bag written twice)
    is ``DUPLICATE``; readings that are no joint set of the arm (:func:`reading_problem`) are the
    other answers. Every set seen is remembered, so a repeat stays a repeat after a clear.
    """

    DUPLICATE = "a duplicate of an earlier joint set (same stamp, label and readings)"

    def __init__(self, joint_names, lower_rad=None, upper_rad=None):
        self.joint_names = tuple(joint_names)
        self.lower_rad, self.upper_rad = lower_rad, upper_rad
        self._seen: set[tuple] = set()

    def check(self, stamp_ns: int, label: str, q) -> str:
        problem = reading_problem(q, self.joint_names, self.lower_rad, self.upper_rad)
        if problem:
            return problem
        key = (int(stamp_ns), str(label), tuple(float(v) for v in q))
        if key in self._seen:
            return self.DUPLICATE
        self._seen.add(key)
        return ""
