"""Fixtures of the store tests: ``backend`` runs a test once on SQLite and once on PostgreSQL.

PostgreSQL is a real server: Debian's ``postgresql`` package (``.ci/run`` installs it), one
throw-away cluster for the whole run (``postgres_server``, tests/support/postgres.py) on a
free port of 127.0.0.1, a new database per test. Without the server binaries the PostgreSQL
cases are skipped locally and FAIL under ``CI=true`` (the suite must not pass on one backend).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from tests.support.postgres import PostgresServer, postgres_server  # noqa: F401 (a fixture)


class Backend:
    """One backend's store for a test: ``open()`` a store there (again: a reopen), ``sql()``
    raw statements on it (with ``?`` placeholders, to damage or inspect it), ``store`` the
    ``--store`` value naming it."""

    name = ""
    store: str | None = None

    def __init__(self):
        self._opened: list = []

    def open(self, **kwargs):
        from server.store.location import parse
        from server.store.opening import open_store

        s = open_store(parse(self.store, self.data_dir), **kwargs)
        self._opened.append(s)
        return s

    def close_all(self) -> None:
        for s in self._opened:
            try:
                s.close()
            except Exception:
                pass


class SqliteBackend(Backend):
    name = "sqlite"

    def __init__(self, data_dir: Path):
        super().__init__()
        self.data_dir = data_dir
        self.path = data_dir / "dmp-coach.sqlite3"

    def sql(self, statement: str, args: tuple = ()) -> list:
        db = sqlite3.connect(self.path, isolation_level=None)
        try:
            return db.execute(statement, args).fetchall()
        finally:
            db.close()


class PostgresBackend(Backend):
    name = "postgresql"

    def __init__(self, server: PostgresServer, dbname: str, data_dir: Path):
        super().__init__()
        self.server, self.dbname, self.data_dir = server, dbname, data_dir
        self.store = server.url(dbname)

    def sql(self, statement: str, args: tuple = ()) -> list:
        import psycopg

        with psycopg.connect(self.store, autocommit=True) as conn:
            cur = conn.execute(statement.replace("?", "%s"), args or None)
            return cur.fetchall() if cur.description else []


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request, tmp_path):
    """The test once on each backend (ids ``[sqlite]``, ``[postgresql]``)."""
    if request.param == "sqlite":
        b = SqliteBackend(tmp_path)
        yield b
        b.close_all()
        return
    server = request.getfixturevalue("postgres_server")
    dbname = server.database()
    b = PostgresBackend(server, dbname, tmp_path)
    try:
        yield b
    finally:
        b.close_all()
        server.drop(dbname)
