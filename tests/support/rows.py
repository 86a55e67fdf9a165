"""Stored rows for the store tests."""

from __future__ import annotations

import time

from server.store import SessionRow


def session_row(sid: str = "s-1", **fields) -> SessionRow:
    """A session row of robot ``r1`` (planar3) made now; ``fields`` replace any of its fields."""
    now = time.time()
    row = dict(
        id=sid,
        robot_id="r1",
        model="planar3",
        params={},
        token_hash="h",
        created_at=now,
        updated_at=now,
        coached_weights=[[0.0]],
        pattern="coached",
        behaviour_id=None,
        calibration=None,
    )
    row.update(fields)
    return SessionRow(**row)
