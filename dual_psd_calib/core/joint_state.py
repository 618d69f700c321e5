"""A JointState's names and values in the model's joint order, with one set of rules and messages.

Drivers publish joint states in their own order, sometimes with extra joints
(a gripper), sometimes with fewer velocities than names. A message that does
not say where every model joint is gets refused with a reason, never half
used and never an exception other than :class:`JointStateError`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import InputError


class JointStateError(InputError):
    """A joint-state message that cannot be used (its reason says why)."""


class JointStateMap:
    """Maps (name, position, velocity) of a JointState onto a model's joints."""

    def __init__(self, joint_names: Sequence[str]):
        self.joint_names = tuple(joint_names)
        self._cache: tuple[tuple[str, ...], list[int]] | None = None

    def _index(self, names: Sequence[str]) -> list[int]:
        names = tuple(names)
        if self._cache is not None and self._cache[0] == names:
            return self._cache[1]
        if len(set(names)) != len(names):
            raise JointStateError("joint_states names a joint twice")
        where = {n: i for i, n in enumerate(names)}
        missing = [n for n in self.joint_names if n not in where]
        if missing:
            raise JointStateError(f"joint_states without {', '.join(missing)} (has {', '.join(names) or 'no names'})")
        idx = [where[n] for n in self.joint_names]
        self._cache = (names, idx)
        return idx

    def positions(self, names: Sequence[str], position: Sequence[float]) -> np.ndarray:
        """The model joints' positions [rad]; JointStateError when they are not all there and finite."""
        if len(position) != len(names):
            raise JointStateError(f"joint_states with {len(names)} names and {len(position)} positions")
        idx = self._index(names)
        q = np.asarray(position, dtype=float)[idx]
        if not np.isfinite(q).all():
            raise JointStateError("joint_states with a non-finite position")
        return q

    def velocities(self, names: Sequence[str], velocity: Sequence[float]) -> np.ndarray | None:
        """The model joints' velocities, or None when the message carries none (or not one per name)."""
        if len(velocity) != len(names):
            return None
        v = np.asarray(velocity, dtype=float)[self._index(names)]
        return v if np.isfinite(v).all() else None
