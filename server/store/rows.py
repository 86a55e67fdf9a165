"""The rows the store keeps, whichever backend keeps them (SQLite or PostgreSQL).

Weights are JSON arrays (``n_joints x n_kernels`` floats, small); every other structured
field is JSON text as well, in both backends (so a row that cannot be decoded is found and
reported the same way by both: ``Store.readable_sessions``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any


@dataclass
class SessionRow:
    """A stored session. ``owner`` is the service that owns it (None: not claimed yet) and
    ``fence`` its fencing number, raised at every change of owner (``SqlStore.claim_session``)."""

    id: str
    robot_id: str
    model: str
    params: dict
    token_hash: str
    created_at: float
    updated_at: float
    coached_weights: list
    pattern: str
    behaviour_id: str | None
    calibration: dict | None
    owner: str | None = None
    fence: int = 0


@dataclass
class StepRow:
    id: int
    session_id: str
    kind: str
    weights_before: list
    weights_after: list
    started_at: float
    finished_at: float
    summary: dict
    undone: bool

    def public(self) -> dict[str, Any]:
        """The step without its weight matrices (for listings)."""
        return {
            "id": self.id,
            "session_id": self.session_id,
            "kind": self.kind,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "summary": self.summary,
            "undone": self.undone,
        }


@dataclass
class BehaviourRow:
    id: str
    name: str
    robot_model: str
    n_joints: int
    n_kernels: int
    weights: list
    parameters: dict
    provenance: dict
    created_at: float

    def summary(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "robot_model": self.robot_model,
            "n_joints": self.n_joints,
            "n_kernels": self.n_kernels,
            "created_at": self.created_at,
            "session_id": self.provenance.get("session_id"),
            "steps": len(self.provenance.get("steps", [])),
        }


def to_json(obj) -> str:
    """The JSON text a structured field is stored as (compact, no NaN)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)
