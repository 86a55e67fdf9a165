"""SQLite persistence, the embedded default: sessions, finished coaching steps, saved behaviours.

One database file ``dmp-coach.sqlite3`` in the data directory, ``journal_mode=WAL`` and
``synchronous=FULL``: every write has reached the disk when the call returns, so a SIGKILL
of the service right after an acknowledged operation loses nothing.

The operations and their SQL are :class:`~server.store.sql.SqlStore`'s (shared with the
PostgreSQL backend, :mod:`server.store.postgres`); the schema is :mod:`server.store.migrations`'
(the version in the ``meta`` table). The store is thread-safe (one connection, one lock).
"""

from __future__ import annotations

import os
import sqlite3
import threading
from pathlib import Path

from server.store.integrity import check_or_raise
from server.store.migrations import MIGRATIONS, VERSION_KEY, Migration, SchemaTooNew, latest, pending
from server.store.rows import BehaviourRow, SessionRow, StepRow
from server.store.sql import SqlStore

__all__ = ["DB_NAME", "SCHEMA_VERSION", "BehaviourRow", "SessionRow", "StepRow", "Store"]

SCHEMA_VERSION = latest(MIGRATIONS)
DB_NAME = "dmp-coach.sqlite3"


def _baseline(migrations: tuple[Migration, ...]) -> str:
    """Migration 1 as one script (``IF NOT EXISTS`` throughout: re-run on version-1 files)."""
    return ";\n".join(migrations[0].sqlite) + ";\n"


def _migrate(db: sqlite3.Connection, path: Path, migrations: tuple[Migration, ...]) -> None:
    """Apply the migrations above the file's version, each with its version in one transaction."""
    known = latest(migrations)
    while True:
        db.execute("BEGIN IMMEDIATE")  # the write lock: another process migrating waits
        try:
            r = db.execute("SELECT value FROM meta WHERE key = ?", (VERSION_KEY,)).fetchone()
            current = int(r[0]) if r is not None else 0
            if current > known:
                raise SchemaTooNew(str(path), current, known)
            todo = pending(current, migrations)
            if not todo:
                db.execute("COMMIT")
                return
            step = todo[0]
            for statement in step.sqlite:
                db.execute(statement)
            db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (VERSION_KEY, str(step.version)))
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise


def _create(path: Path, migrations: tuple[Migration, ...] = MIGRATIONS) -> None:
    """A new database with the schema, made under another name and renamed into place: a file
    named ``path`` always holds the schema, so one without it was emptied (refused at start)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.new")
    tmp.unlink(missing_ok=True)
    db = sqlite3.connect(tmp, isolation_level=None)
    try:
        db.executescript(_baseline(migrations))
        db.execute("INSERT OR IGNORE INTO meta(key, value) VALUES (?, ?)", (VERSION_KEY, "1"))
        _migrate(db, tmp, migrations)
    except BaseException:
        db.close()
        tmp.unlink(missing_ok=True)
        raise
    db.close()
    os.replace(tmp, path)


class Store(SqlStore):
    """The service's SQLite database (``Store(data_dir)``; ``close()`` when done).

    ``migrations`` (tests only): the schema's migrations, :data:`server.store.migrations.
    MIGRATIONS` by default.
    """

    backend = "sqlite"
    _UPSERT_SESSION = (
        "INSERT OR REPLACE INTO sessions(id, robot_id, model, params, token_hash, created_at, updated_at,"
        " coached_weights, pattern, behaviour_id, calibration, owner, fence) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)"
    )

    def __init__(self, data_dir: str | Path, *, migrations: tuple[Migration, ...] = MIGRATIONS):
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / DB_NAME
        self.where = str(self.path)
        self._lock = threading.RLock()
        if self.path.exists():  # never start on a damaged or emptied database (docs/store.md)
            check_or_raise(self.path)
        else:
            _create(self.path, migrations)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30.0)
        try:
            self._db.row_factory = sqlite3.Row
            mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":  # pragma: no cover - e.g. a network file system
                raise RuntimeError(f"SQLite refused WAL mode on {self.path} (got {mode})")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            with self._lock:
                r = self._db.execute("SELECT value FROM meta WHERE key = ?", (VERSION_KEY,)).fetchone()
                if r is None or int(r[0]) <= 1:  # version 1 as the code before migrations opened it
                    self._db.executescript(_baseline(migrations))
                    self._db.execute("INSERT OR IGNORE INTO meta(key, value) VALUES (?, ?)", (VERSION_KEY, "1"))
                _migrate(self._db, self.path, migrations)
                # databases written before a session's deletion took its steps along
                self._db.execute("DELETE FROM steps WHERE session_id NOT IN (SELECT id FROM sessions)")
        except BaseException:
            self._db.close()
            raise

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def pragma(self, name: str):
        with self._lock:
            return self._db.execute(f"PRAGMA {name}").fetchone()[0]

    def _in_transaction(self, work):
        """``work(run)`` between ``BEGIN IMMEDIATE`` (the write lock, taken before anything is
        read: another process's write waits) and ``COMMIT``; ``ROLLBACK`` when it raises."""

        def run(sql: str, args: tuple = (), *, returning_id: bool = False) -> tuple[int, int | None]:
            cur = self._db.execute(sql, args)
            return cur.rowcount, cur.lastrowid if returning_id else None

        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                result = work(run)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            return result

    def _fetchall(self, sql: str, args: tuple = ()) -> list:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def _execute(self, sql: str, args: tuple = ()) -> int:
        with self._lock:
            return self._db.execute(sql, args).rowcount
