"""Joint names of a ``JointState`` matched to the model's joints (any order, extras ignored)."""

from __future__ import annotations

import numpy as np


class JointMatchError(ValueError):
    """A model joint the message does not name."""


class JointMatcher:
    """Index of each model joint in a message's ``name`` array, cached for the last name list
    (a broadcaster sends the same list every time: a list comparison, no dictionary).

    Parameters
    ----------
    model_joints : sequence of str
        The model's joints, in the model's order (the order of the robot's states and commands).
    """

    def __init__(self, model_joints):
        self.model_joints = list(model_joints)
        self._names: list[str] | None = None
        self._index: np.ndarray | None = None

    def index(self, names: list[str]) -> np.ndarray:
        """``idx`` with ``names[idx[i]] == model_joints[i]``; ``JointMatchError`` if one is missing."""
        if names == self._names:
            return self._index
        where = {}
        for i, n in enumerate(names):
            where.setdefault(n, i)  # a name given twice: the first one counts
        missing = [j for j in self.model_joints if j not in where]
        if missing:
            raise JointMatchError(
                f"no position for joint(s) {', '.join(missing[:5])} (the message names {', '.join(list(names)[:8])})"
            )
        self._names, self._index = list(names), np.array([where[j] for j in self.model_joints], dtype=np.intp)
        return self._index
