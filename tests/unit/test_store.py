"""The store: steps go with their session, a load step is one transaction (on both backends,
SQLite and PostgreSQL: the ``backend`` fixture of tests/unit/conftest.py); SQLite's damage,
check, backup and restore."""

from __future__ import annotations

import sqlite3

import pytest

from server.store import SessionRow, Store
from tests.support.rows import session_row


def _row(sid: str = "s-1") -> SessionRow:
    return session_row(sid)


def test_add_step_returns_the_id_and_updates_the_session_atomically(backend):
    store = backend.open()
    try:
        store.save_session(_row())
        a = store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {"n": 1}, coached_weights=[[1.0]])
        b = store.add_step(
            "s-1",
            "load",
            [[1.0]],
            [[2.0]],
            3.0,
            3.0,
            {"behaviour_id": "b-1"},
            coached_weights=[[2.0]],
            pattern="coached",
            behaviour_id="b-1",
        )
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


def test_deleting_a_session_deletes_its_steps(backend):
    store = backend.open()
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


def test_orphan_steps_of_an_older_database_are_removed(backend):
    store = backend.open()
    store.save_session(_row("s-1"))
    store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 1.0, 2.0, {})
    store.close()
    backend.sql("DELETE FROM sessions WHERE id = 's-1'")  # what an older version's delete left behind
    store = backend.open()
    try:
        assert store.steps("s-1", include_undone=True) == []
    finally:
        store.close()


# --- damage, check, backup, restore (docs/store.md) ----------------------------------------------


def _filled(tmp_path, steps: int = 60, behaviours: int = 30):
    """A closed database with one session, ``steps`` steps and ``behaviours`` behaviours."""
    from server.store import BehaviourRow

    store = Store(tmp_path)
    w = [[0.01 * i for i in range(25)] for _ in range(3)]
    store.save_session(_row("s-1"))
    for i in range(steps):
        store.add_step("s-1", "coaching", w, w, 1.0, 2.0, {"n": i})
    for i in range(behaviours):
        store.add_behaviour(
            BehaviourRow(
                id=f"b-{i}",
                name=f"b{i}",
                robot_model="planar3",
                n_joints=3,
                n_kernels=25,
                weights=w,
                parameters={},
                provenance={},
                created_at=float(i),
            )
        )
    path = store.path
    store.close()
    return path


def _root_page(path, name: str) -> int:
    db = sqlite3.connect(path)
    try:
        return int(db.execute("SELECT rootpage FROM sqlite_master WHERE name = ?", (name,)).fetchone()[0])
    finally:
        db.close()


def _overwrite_page(path, page: int, seed: int = 7) -> None:
    """What ``dd if=/dev/urandom of=FILE bs=4096 seek=page-1 count=1 conv=notrunc`` does."""
    import random

    with open(path, "r+b") as f:
        f.seek((page - 1) * 4096)
        f.write(random.Random(seed).randbytes(4096))


@pytest.mark.parametrize("what", ["truncated", "index page", "table page", "behaviours page", "not sqlite"])
def test_a_damaged_or_emptied_database_is_refused_with_one_line_naming_the_file(tmp_path, what):
    from server.store.integrity import StoreDamaged, problems_of

    path = _filled(tmp_path)
    if what == "truncated":
        path.write_bytes(b"")
    elif what == "not sqlite":
        path.write_bytes(b"hello " * 1000)
    else:
        name = {"index page": "steps_session", "table page": "steps", "behaviours page": "behaviours"}[what]
        _overwrite_page(path, _root_page(path, name))
    assert problems_of(path)
    with pytest.raises(StoreDamaged) as err:
        Store(tmp_path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "dmp-coach store restore" in message


def test_a_database_without_the_schema_is_refused_and_a_missing_one_is_created(tmp_path):
    from server.store.integrity import StoreDamaged, problems_of

    sqlite3.connect(tmp_path / "dmp-coach.sqlite3").execute("CREATE TABLE other (x)").connection.close()
    with pytest.raises(StoreDamaged, match="no dmp-coach schema"):
        Store(tmp_path)
    fresh = tmp_path / "fresh"
    Store(fresh).close()  # a first start
    assert problems_of(fresh / "dmp-coach.sqlite3") == []
    assert not [p for p in fresh.iterdir() if p.name.endswith(".new")]


def test_backup_while_open_is_a_checked_copy_and_restore_keeps_the_old_file_aside(tmp_path):
    from server.store.integrity import StoreDamaged, backup, database_in_use, problems_of, restore, summary

    path = _filled(tmp_path, steps=5, behaviours=2)
    store = Store(tmp_path)  # the running service
    try:
        store.add_step("s-1", "coaching", [[0.0]], [[1.0]], 3.0, 4.0, {"last": True})
        copy = tmp_path / "backups" / "b1.sqlite3"
        s = backup(path, copy)
        assert (s["sessions"], s["steps"], s["behaviours"]) == (1, 6, 2)
        with pytest.raises(FileExistsError):
            backup(path, copy)
        assert database_in_use(path)
        with pytest.raises(RuntimeError, match="in use"):
            restore(copy, path)
    finally:
        store.close()
    _overwrite_page(path, _root_page(path, "steps_session"))
    with pytest.raises(StoreDamaged):  # never a damaged database over a good backup
        backup(path, tmp_path / "b2.sqlite3")
    assert not (tmp_path / "b2.sqlite3").exists()
    aside = restore(copy, path)
    assert aside is not None and aside.exists() and problems_of(aside)
    assert problems_of(path) == [] and summary(path)["steps"] == 6
    store = Store(tmp_path)
    try:
        assert store.steps("s-1")[-1].summary == {"last": True}
    finally:
        store.close()


def test_an_unreadable_session_row_is_reported_not_dropped(backend):
    store = backend.open()
    store.save_session(_row("s-1"))
    store.save_session(_row("s-2"))
    store.close()
    backend.sql("UPDATE sessions SET params = '{not json' WHERE id = 's-2'")
    store = backend.open()
    try:
        good, bad = store.readable_sessions()
        assert [r.id for r in good] == ["s-1"]
        assert [(b["session_id"], b["robot_id"]) for b in bad] == [("s-2", "r1")] and "unreadable" in bad[0]["error"]
    finally:
        store.close()
