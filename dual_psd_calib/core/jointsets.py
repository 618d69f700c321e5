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

    def __len__(self) -> int:
        return self.q_rad.shape[0]

    @property
    def placement_labels(self) -> tuple[str, ...]:
        """Distinct labels in order of first appearance."""
        return tuple(dict.fromkeys(self.placements))

    def placement_index(self) -> np.ndarray:
        """Index into ``placement_labels`` for every joint set."""
        lookup = {p: i for i, p in enumerate(self.placement_labels)}
        return np.array([lookup[p] for p in self.placements], dtype=int)

    def subset(self, mask: np.ndarray) -> "JointSets":
        idx = np.flatnonzero(np.asarray(mask)) if np.asarray(mask).dtype == bool else np.asarray(mask)
        return JointSets(
            q_rad=self.q_rad[idx],
            placements=tuple(self.placements[i] for i in idx),
            joint_names=self.joint_names,
            stamps_ns=tuple(self.stamps_ns[i] for i in idx) if self.stamps_ns else (),
        )
