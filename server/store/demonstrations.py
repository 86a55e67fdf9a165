"""Stored demonstrations: the recorded or uploaded joint trajectories a session can learn from.

One row per demonstration in the ``demonstrations`` table of the service's store (SQLite
or PostgreSQL: the functions take either, :class:`~server.store.sql.SqlStore`): the robot it was made for (id and model), a JSON ``meta`` (name,
joint names and units, the joints that take part, the extracted frequency and whole periods,
its source) and the samples as little-endian float64 blobs (``time`` (T,), ``positions``
(T, n_joints)): a two-minute recording at 500 Hz is 60 000 rows, which JSON would make ten
times larger and slower.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

_DTYPE = np.dtype("<f8")


@dataclass
class DemonstrationRow:
    """One stored demonstration (``meta`` keys: see :meth:`summary`)."""

    id: str
    robot_id: str
    model: str
    time: np.ndarray
    positions: np.ndarray
    created_at: float
    meta: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The demonstration without its samples (``DemonstrationOut`` of the API)."""
        m = self.meta
        return {
            "demonstration_id": self.id,
            "robot_id": self.robot_id,
            "model": self.model,
            "name": m.get("name"),
            "joint_names": list(m.get("joint_names", [])),
            "joint_units": list(m.get("joint_units", [])),
            "active_joints": m.get("active_joints"),
            "n_samples": int(self.time.shape[0]),
            "duration_s": float(self.time[-1] - self.time[0]) if self.time.size else 0.0,
            "frequency_hz": m.get("frequency_hz"),
            "frequency_given": bool(m.get("frequency_given", False)),
            "periods": m.get("periods"),
            "source": m.get("source", "upload"),
            "decimated": int(m.get("decimated", 1)),
            "created": self.created_at,
        }


def add_demonstration(store, row: DemonstrationRow) -> None:
    """Store ``row`` (one transaction)."""
    t = np.ascontiguousarray(row.time, dtype=_DTYPE)
    q = np.ascontiguousarray(row.positions, dtype=_DTYPE)
    meta = {**row.meta, "n_joints": int(q.shape[1])}
    store._tx(
        [
            (
                "INSERT INTO demonstrations(id, robot_id, model, meta, time, positions, created_at) VALUES (?,?,?,?,?,?,?)",
                (
                    row.id,
                    row.robot_id,
                    row.model,
                    json.dumps(meta, allow_nan=False),
                    t.tobytes(),
                    q.tobytes(),
                    row.created_at,
                ),
            )
        ]
    )


def demonstration(store, demonstration_id: str) -> DemonstrationRow | None:
    """The stored demonstration ``demonstration_id``, None when there is none."""
    r = store._fetchone("SELECT * FROM demonstrations WHERE id = ?", (demonstration_id,))
    return None if r is None else _row(r)


def demonstrations(store, *, model: str | None = None, robot_id: str | None = None) -> list[DemonstrationRow]:
    """The demonstrations of robot ``model`` or made on ``robot_id`` (either matches), oldest first."""
    rows = store._fetchall(
        "SELECT * FROM demonstrations WHERE model = ? OR robot_id = ? ORDER BY created_at", (model, robot_id)
    )
    return [_row(r) for r in rows]


def delete_demonstration(store, demonstration_id: str) -> bool:
    """Delete one demonstration; False when there was none."""
    return store._execute("DELETE FROM demonstrations WHERE id = ?", (demonstration_id,)) > 0


def _row(r) -> DemonstrationRow:
    meta = json.loads(r["meta"])
    t = np.frombuffer(r["time"], dtype=_DTYPE).copy()
    q = np.frombuffer(r["positions"], dtype=_DTYPE).copy().reshape(t.shape[0], int(meta["n_joints"]))
    return DemonstrationRow(
        id=r["id"], robot_id=r["robot_id"], model=r["model"], time=t, positions=q, created_at=r["created_at"], meta=meta
    )
