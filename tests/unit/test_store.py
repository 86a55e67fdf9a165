"""The SQLite store: steps go with their session, a load step is one transaction."""

from __future__ import annotations

import sqlite3
import time

import pytest

from server.store import SessionRow, Store


def _row(sid: str = "s-1") -> SessionRow:
    now = time.time()
    return SessionRow(id=sid, robot_id="r1", model="planar3", params={}, token_hash="h", created_at=now,
                      updated_at=now, coached_weights=[[0.0]], pattern="coached", behaviour_id=None,
                      calibration=None)


def test_add_step_returns_the_id_and_updates_the_session_atomically(tmp_path):
    store = Store(tmp_path)
    try:
        store.save_session(_row())
        a = store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {"n": 1}, coached_weights=[[1.0]])
        b = store.add_step("s-1", "load", [[1.0]], [[2.0]], 3.0, 3.0, {"behaviour_id": "b-1"},
                           coached_weights=[[2.0]], pattern="coached", behaviour_id="b-1")
        assert b > a
        assert [s.id for s in store.steps("s-1")] == [a, b]
        row = store.sessions()[0]
        assert row.coached_weights == [[2.0]] and row.behaviour_id == "b-1"
        # a failing session update rolls the step back
        with pytest.raises(KeyError):
            store.add_step("s-1", "load", [[2.0]], [[3.0]], 4.0, 4.0, {}, no_such_field=1)
        assert [s.id for s in store.steps("s-1")] == [a, b]
    finally:
        store.close()


def test_deleting_a_session_deletes_its_steps(tmp_path):
    store = Store(tmp_path)
    try:
        store.save_session(_row("s-1"))
        store.save_session(_row("s-2"))
        store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {})
        store.add_step("s-2", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {})
        store.delete_session("s-1")
        assert store.steps("s-1", include_undone=True) == []
        assert len(store.steps("s-2")) == 1
    finally:
        store.close()


def test_orphan_steps_of_an_older_database_are_removed(tmp_path):
    store = Store(tmp_path)
    store.save_session(_row("s-1"))
    store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {})
    path = store.path
    store.close()
    db = sqlite3.connect(path)  # what an older version's delete left behind
    db.execute("DELETE FROM sessions WHERE id = 's-1'")
    db.commit()
    db.close()
    store = Store(tmp_path)
    try:
        assert store.steps("s-1", include_undone=True) == []
    finally:
        store.close()
