"""PostgreSQL persistence for a fleet: the SQLite store's interface on a shared server (psycopg 3).

``PostgresStore(url)`` is a :class:`~server.store.sql.SqlStore`: the same tables, SQL and rows
as the SQLite ``Store`` (REAL as DOUBLE PRECISION, BLOB as bytea, step ids an identity column;
:mod:`server.store.migrations`). One connection per store, in autocommit mode, used under one
lock (as SQLite's): each operation that writes is one explicit transaction, committed when the
call returns, with ``synchronous_commit = on`` for the connection (the commit is on the
server's disk, whatever the server's default).

A lost connection (the server restarted, a fail-over, an idle connection cut) is replaced by a
new one at the next call. An operation whose connection was lost *before* its ``COMMIT`` was
sent wrote nothing and is run once more on the new connection; one lost *during* ``COMMIT``
raises (its outcome is unknown, so it is never run twice and never acknowledged).

Opening applies the pending migrations in one transaction under an advisory lock (services
starting at once migrate one after the other), then refuses a database whose tables are
missing or whose step id sequence is behind its steps (``StoreDamaged``). ``inspect`` is
``dmp-coach store check``'s: connectivity, schema version, tables and consistency queries.
Backups are PostgreSQL's own (``pg_dump``; docs/store.md).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import psycopg
from psycopg.conninfo import conninfo_to_dict
from psycopg.rows import dict_row

from server.store.integrity import StoreDamaged
from server.store.location import StoreUnavailable, redact
from server.store.migrations import MIGRATIONS, TABLES, VERSION_KEY, Migration, SchemaTooNew, latest, pending
from server.store.sql import SqlStore

#: seconds to wait for the server when connecting, unless the URL sets ``connect_timeout``
CONNECT_TIMEOUT_S = 10
#: the ``pg_advisory_xact_lock`` key that serializes migrations (any fixed 64-bit number)
MIGRATION_LOCK = 0x646D_705F_636F_6163  # "dmp_coac"
#: what a damaged PostgreSQL store's message says to do
REMEDY = 'restore a pg_dump of it, or repair it by hand (docs/store.md, "PostgreSQL")'
#: the tables whose rows ``check`` counts
COUNTED = ("sessions", "steps", "behaviours", "demonstrations")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(line.strip() for line in text.splitlines() if line.strip())[:300]


def connect(url: str, *, read_only: bool = False) -> psycopg.Connection:
    """A connection (autocommit, rows as dicts, ``synchronous_commit = on``); ``read_only``:
    every transaction read-only (``check``)."""
    try:
        params = conninfo_to_dict(url)
    except psycopg.Error as exc:
        raise ValueError(f"invalid PostgreSQL URL {redact(url)}: {_first_line(exc)}") from None
    extra = {}
    if "connect_timeout" not in params:
        extra["connect_timeout"] = CONNECT_TIMEOUT_S
    if "application_name" not in params:
        extra["application_name"] = "dmp-coach"
    try:
        conn = psycopg.connect(url, autocommit=True, row_factory=dict_row, **extra)
    except psycopg.Error as exc:
        raise StoreUnavailable(f"cannot reach the PostgreSQL store {redact(url)}: {_first_line(exc)}") from None
    try:
        conn.execute("SET synchronous_commit TO on")
        if read_only:
            conn.execute("SET default_transaction_read_only TO on")
    except BaseException:
        conn.close()
        raise
    return conn


# --- the schema: what is there, migrations ---------------------------------------------------


def _tables(conn) -> set[str]:
    """The store's tables present in the schema that unqualified names create in."""
    rows = conn.execute(
        "SELECT table_name FROM information_schema.tables WHERE table_schema = current_schema()"
        " AND table_name = ANY(%s)",
        (list(TABLES),),
    ).fetchall()
    return {r["table_name"] for r in rows}


def _version(conn, where: str, tables: set[str]) -> int:
    """The stored schema version; 0 for an empty database. ``StoreDamaged`` when tables are
    there without a version, or the version is not a number."""
    if "meta" not in tables:
        if tables:
            raise StoreDamaged(
                where,
                [
                    f"tables {', '.join(sorted(tables))} but no meta table (no schema version): "
                    f"not a dmp-coach database, or its meta table was dropped"
                ],
                remedy=REMEDY,
            )
        return 0
    r = conn.execute("SELECT value FROM meta WHERE key = %s", (VERSION_KEY,)).fetchone()
    if r is None:
        raise StoreDamaged(
            where,
            ["no schema version in its meta table: it was emptied, or is not a dmp-coach database"],
            remedy=REMEDY,
        )
    try:
        return int(r["value"])
    except ValueError:
        raise StoreDamaged(where, [f"its schema version {r['value']!r} is not a number"], remedy=REMEDY) from None


def _structure_problems(conn, tables: set[str]) -> list[str]:
    """What makes the store unusable: missing tables, a step id sequence behind the steps."""
    missing = [t for t in TABLES if t not in tables]
    if missing:
        return [f"tables missing: {', '.join(missing)}"]
    r = conn.execute(
        "SELECT pg_sequence_last_value(pg_get_serial_sequence('steps', 'id')::regclass) AS last,"
        " (SELECT max(id) FROM steps) AS top"
    ).fetchone()
    if r["top"] is not None and (r["last"] is None or r["last"] < r["top"]):
        return [
            f"the step id sequence ({r['last']}) is behind the largest step id ({r['top']}): the next step would "
            f"be refused; SELECT setval(pg_get_serial_sequence('steps', 'id'), {r['top']})"
        ]
    return []


def migrate(conn, where: str, migrations: tuple[Migration, ...] = MIGRATIONS) -> int:
    """Bring the database to the latest version in one transaction (under the migration lock);
    the version it had. Refuses a newer schema and a damaged one."""
    known = latest(migrations)
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
        tables = _tables(conn)
        current = _version(conn, where, tables)
        if current > known:
            raise SchemaTooNew(where, current, known)
        for step in pending(current, migrations):
            for statement in step.postgresql:
                conn.execute(statement)
            conn.execute(
                "INSERT INTO meta(key, value) VALUES (%s, %s) ON CONFLICT (key) DO UPDATE SET value = EXCLUDED.value",
                (VERSION_KEY, str(step.version)),
            )
        problems = _structure_problems(conn, _tables(conn))
        if problems:
            raise StoreDamaged(where, problems, remedy=REMEDY)
    return current


def check_at_start(url: str) -> None:
    """Raise what ``PostgresStore(url)`` would refuse (unreachable, damaged, newer), changing
    nothing: an empty database passes (it is a first start)."""
    where = redact(url)
    conn = connect(url, read_only=True)
    try:
        with conn.transaction():
            tables = _tables(conn)
            current = _version(conn, where, tables)
            if current > latest():
                raise SchemaTooNew(where, current, latest())
            problems = _structure_problems(conn, tables) if current else []
        if problems:
            raise StoreDamaged(where, problems, remedy=REMEDY)
    finally:
        conn.close()


# --- check -----------------------------------------------------------------------------------


@dataclass
class Report:
    """What ``inspect`` found: ``problems`` (the store is unusable or inconsistent: exit 1),
    ``notes`` (worth knowing, not wrong) and the ``summary`` (server, version, counts)."""

    where: str
    reachable: bool = False
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    summary: dict = field(default_factory=dict)


def inspect(url: str) -> Report:
    """``dmp-coach store check`` of a PostgreSQL store, read-only: can it be reached, which
    schema version, are its tables there, and do the consistency queries find nothing."""
    where = redact(url)
    report = Report(where)
    try:
        conn = connect(url, read_only=True)
    except (StoreUnavailable, ValueError) as exc:
        report.problems.append(str(exc))
        return report
    report.reachable = True
    try:
        with conn.transaction():
            _inspect(conn, where, report)
    except psycopg.Error as exc:
        report.problems.append(f"{type(exc).__name__}: {_first_line(exc)}")
    finally:
        conn.close()
    return report


def _inspect(conn, where: str, report: Report) -> None:
    s = report.summary
    s["server"] = "PostgreSQL " + str(conn.execute("SHOW server_version").fetchone()["server_version"]).split()[0]
    s["database"] = conn.info.dbname
    tables = _tables(conn)
    try:
        version = _version(conn, where, tables)
    except StoreDamaged as exc:
        report.problems += exc.problems
        return
    if version == 0:
        report.problems.append("no dmp-coach schema in this database (the service creates it at its first start)")
        return
    s["schema_version"] = version
    if version > latest():
        report.problems.append(
            f"schema version {version} is newer than this dmp-coach knows ({latest()}): written by a newer dmp-coach"
        )
        return
    if version < latest():
        report.notes.append(f"schema version {version}: the next start migrates it to {latest()}")
    problems = _structure_problems(conn, tables)
    if problems:
        report.problems += problems
        return
    for table in COUNTED:
        s[table] = int(conn.execute(f"SELECT count(*) AS n FROM {table}").fetchone()["n"])
    bad_flags = conn.execute(
        "SELECT count(*) AS n FROM steps WHERE undone NOT IN (0, 1) OR (undone = 1) <> (undone_at IS NOT NULL)"
    ).fetchone()["n"]
    if bad_flags:
        report.problems.append(f"{bad_flags} step(s) whose undone flag and undone_at disagree")
    bad_samples = conn.execute(
        "SELECT count(*) AS n FROM demonstrations WHERE octet_length(time) % 8 <> 0 OR octet_length(positions) % 8 <> 0"
        " OR (octet_length(time) > 0 AND octet_length(positions) % octet_length(time) <> 0)"
    ).fetchone()["n"]
    if bad_samples:
        report.problems.append(f"{bad_samples} demonstration(s) whose samples are not whole float64 rows")
    orphans = conn.execute(
        "SELECT count(*) AS n FROM steps st WHERE NOT EXISTS (SELECT 1 FROM sessions se WHERE se.id = st.session_id)"
    ).fetchone()["n"]
    if orphans:
        report.notes.append(f"{orphans} step(s) of no session (removed at the next start)")
    for name in ("fsync", "synchronous_commit"):
        value = conn.execute(f"SHOW {name}").fetchone()[name]
        if value == "off":
            report.notes.append(
                f"the server runs with {name} = off: an acknowledged step can be lost in a crash "
                f"(dmp-coach sets synchronous_commit = on for its own connections)"
            )


# --- the store -------------------------------------------------------------------------------


def _pg(sql: str) -> str:
    """The store's ``?`` placeholders as psycopg's ``%s`` (its SQL has no other ``?`` or ``%``)."""
    assert "%" not in sql, sql
    return sql.replace("?", "%s")


class PostgresStore(SqlStore):
    """The store in the PostgreSQL database at ``url`` (``close()`` when done).

    ``migrations`` (tests only): the schema's migrations, :data:`server.store.migrations.
    MIGRATIONS` by default.
    """

    backend = "postgresql"
    _UPSERT_SESSION = (
        "INSERT INTO sessions(id, robot_id, model, params, token_hash, created_at, updated_at, coached_weights,"
        " pattern, behaviour_id, calibration, owner, fence) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)"
        " ON CONFLICT (id) DO UPDATE SET"
        " robot_id = EXCLUDED.robot_id, model = EXCLUDED.model, params = EXCLUDED.params,"
        " token_hash = EXCLUDED.token_hash, created_at = EXCLUDED.created_at, updated_at = EXCLUDED.updated_at,"
        " coached_weights = EXCLUDED.coached_weights, pattern = EXCLUDED.pattern,"
        " behaviour_id = EXCLUDED.behaviour_id, calibration = EXCLUDED.calibration,"
        " owner = EXCLUDED.owner, fence = EXCLUDED.fence"
    )

    def __init__(self, url: str, *, migrations: tuple[Migration, ...] = MIGRATIONS):
        self.url = url
        self.where = redact(url)
        self._lock = threading.RLock()
        self._closed = False
        self._db = connect(url)
        try:
            migrate(self._db, self.where, migrations)
            # as the SQLite store does: steps whose session is gone are removed
            self._db.execute(
                "DELETE FROM steps st WHERE NOT EXISTS (SELECT 1 FROM sessions se WHERE se.id = st.session_id)"
            )
        except BaseException:
            self._db.close()
            raise

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._db.close()

    def backend_pid(self) -> int:
        """The server process of this store's connection (``pg_terminate_backend`` in tests)."""
        with self._lock:
            return int(self._connection().info.backend_pid)

    def _connection(self) -> psycopg.Connection:
        """The connection, a new one when the last was lost (under the lock)."""
        if self._closed:
            raise RuntimeError(f"the store {self.where} is closed")
        if self._db.closed or self._db.broken:
            self._db.close()
            self._db = connect(self.url)
        return self._db

    def _write(self, work):
        """``work(conn)`` in one transaction, committed when this returns; run once more on a new
        connection when the first was lost before ``COMMIT`` was sent (nothing was written)."""
        with self._lock:
            for attempt in (1, 2):
                conn = self._connection()
                committing = False
                try:
                    with conn.transaction():
                        result = work(conn)
                        committing = True  # leaving the block sends COMMIT
                    return result
                except psycopg.OperationalError:
                    if attempt == 2 or committing or not conn.broken:
                        raise
            raise AssertionError("unreachable")  # pragma: no cover

    def _read(self, sql: str, args: tuple):
        """One query's rows (its own snapshot); once more on a new connection if it was lost."""
        with self._lock:
            for attempt in (1, 2):
                conn = self._connection()
                try:
                    return conn.execute(_pg(sql), args).fetchall()
                except psycopg.OperationalError:
                    if attempt == 2 or not conn.broken:
                        raise
            raise AssertionError("unreachable")  # pragma: no cover

    def _in_transaction(self, work):
        """``work(run)`` in one transaction (``_write``: once more on a new connection when the
        first was lost before ``COMMIT``); an INSERT's id is its ``RETURNING id``."""

        def on(conn):
            def run(sql: str, args: tuple = (), *, returning_id: bool = False) -> tuple[int, int | None]:
                if returning_id:
                    return 1, conn.execute(_pg(sql) + " RETURNING id", args).fetchone()["id"]
                return conn.execute(_pg(sql), args).rowcount, None

            return work(run)

        return self._write(on)

    def _fetchall(self, sql: str, args: tuple = ()) -> list:
        return self._read(sql, args)

    def _execute(self, sql: str, args: tuple = ()) -> int:
        return self._write(lambda conn: conn.execute(_pg(sql), args).rowcount)
