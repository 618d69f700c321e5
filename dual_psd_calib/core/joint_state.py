"""A JointState's names and values in the model's joint order: one set of rules and messages.

Used by every node that reads joint states or joint sets and by bag reading. Drivers publish joint
states in their own order, sometimes with extra joints (a gripper) and sometimes with fewer
velocities than names; a joint set (the calibration contract) names exactly the six joints. A
message that does not say where every joint is gets refused with a reason, never half used and
never an exception other than :class:`JointStateError`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import InputError


class JointStateError(InputError):
    """A joint-state message that cannot be used (its text says why)."""


class JointStateMap:
    """Maps (name, position, velocity) of a JointState onto ``joint_names``.

    ``exact``: the message must name exactly these joints (a joint set); otherwise extra joints
    are allowed, and a message without names but with exactly one position per joint is taken in
    this order (some drivers send no names).
    """

    def __init__(self, joint_names: Sequence[str], *, exact: bool = False):
        self.joint_names = tuple(joint_names)
        self.exact = exact
        self._cache: tuple[tuple[str, ...], list[int]] | None = None

    @classmethod
    def of_message(cls, names: Sequence[str], n_positions: int, n_joints: int) -> "JointStateMap":
        """The exact map of the joints a message names, in its order: for a reader that has no joint
        order of its own and takes the first message's (a bag read without a model). JointStateError
        unless the message names ``n_joints`` distinct joints, one position each."""
        names = tuple(str(n) for n in names)
        # Without names, index() refuses the message in its own words (it needs n_joints named joints).
        joints = cls(names or ("",) * n_joints, exact=True)
        joints.index(names, n_positions)
        if len(names) != n_joints:
            raise JointStateError(f"{len(names)} joint names {list(names)}, expected {n_joints}")
        return joints

    def index(self, names: Sequence[str], n_positions: int) -> list[int]:
        """Where each of our joints is in a message with ``names`` and ``n_positions`` positions."""
        names = tuple(str(n) for n in names)
        n = len(self.joint_names)
        if not names:
            if self.exact or n_positions != n:
                raise JointStateError(f"{n_positions} positions without joint names (need {n} named joints)")
            return list(range(n))
        if n_positions != len(names):
            raise JointStateError(f"{n_positions} positions for {len(names)} joint names")
        if self._cache is not None and self._cache[0] == names:
            return self._cache[1]
        if len(set(names)) != len(names):
            raise JointStateError(f"duplicate joint names {list(names)}")
        where = {name: i for i, name in enumerate(names)}
        missing = [j for j in self.joint_names if j not in where]
        if missing or (self.exact and len(names) != n):
            raise JointStateError(f"joint names {list(names)}, expected {list(self.joint_names)}")
        idx = [where[j] for j in self.joint_names]
        self._cache = (names, idx)
        return idx

    def positions(self, names: Sequence[str], position: Sequence[float]) -> np.ndarray:
        """Our joints' positions [rad]; JointStateError when they are not all there and finite."""
        q = np.asarray(position, dtype=float)
        q = q[self.index(names, q.size)]
        if not np.isfinite(q).all():
            raise JointStateError("a non-finite joint position")
        return q

    def velocities(self, names: Sequence[str], velocity: Sequence[float]) -> np.ndarray | None:
        """Our joints' velocities, or None when the message carries none (or not one per name, or NaN)."""
        v = np.asarray(velocity, dtype=float)
        try:
            v = v[self.index(names, v.size)]
        except JointStateError:
            return None
        return v if np.isfinite(v).all() else None
