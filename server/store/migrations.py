"""The store's schema, as numbered migrations for both backends (docs/store.md, "Migrations").

The schema version lives in the ``meta`` table (``key = 'schema_version'``, the number as
text) in SQLite and in PostgreSQL alike: the SQLite files that dmp-coach wrote before there
were migrations already have it (version 1): they are migrated from there like any other.

Migration *n* takes a database from version *n - 1* to *n* (1: from nothing). At open, the
store applies every migration above the stored version in order, each one together with the
new version number in one transaction (both SQLite and PostgreSQL have transactional DDL), so
a database is always at exactly one version: a migration that fails leaves the version it
had. A database whose version is above the last one here was written by a newer dmp-coach and
is refused (``SchemaTooNew``), never written to.

Adding a migration: append ``Migration(n + 1, ...)`` with the statements of both backends;
never change a released one (databases in the field were made by it). Version 1 is written
with ``IF NOT EXISTS`` and is re-run on every SQLite database still at version 1, as the code
before migrations did (it added the ``demonstrations`` table that way).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Migration:
    """One step of the schema: its number, what it does, and its statements per backend."""

    version: int
    name: str
    sqlite: tuple[str, ...]
    postgresql: tuple[str, ...]

    def statements(self, backend: str) -> tuple[str, ...]:
        return {"sqlite": self.sqlite, "postgresql": self.postgresql}[backend]


class SchemaTooNew(RuntimeError):
    """The database's schema version is newer than any migration this dmp-coach has."""

    def __init__(self, where: str, version: int, known: int):
        self.where, self.version, self.known = where, int(version), int(known)
        super().__init__(
            f"the store {where} has schema version {version}, newer than this dmp-coach knows ({known}): it was "
            f"written by a newer dmp-coach; run that version, or restore a backup made for this one (docs/store.md)"
        )


#: The meta row holding the schema version.
VERSION_KEY = "schema_version"

_SQLITE_1 = (
    "CREATE TABLE IF NOT EXISTS meta (\n    key TEXT PRIMARY KEY,\n    value TEXT NOT NULL\n)",
    """CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    robot_id TEXT NOT NULL,
    model TEXT NOT NULL,
    params TEXT NOT NULL,
    token_hash TEXT NOT NULL,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    coached_weights TEXT NOT NULL,
    pattern TEXT NOT NULL DEFAULT 'coached',
    behaviour_id TEXT,
    calibration TEXT
)""",
    """CREATE TABLE IF NOT EXISTS steps (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    session_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    weights_before TEXT NOT NULL,
    weights_after TEXT NOT NULL,
    started_at REAL NOT NULL,
    finished_at REAL NOT NULL,
    summary TEXT NOT NULL,
    undone INTEGER NOT NULL DEFAULT 0,
    undone_at REAL
)""",
    "CREATE INDEX IF NOT EXISTS steps_session ON steps(session_id, id)",
    """CREATE TABLE IF NOT EXISTS behaviours (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    robot_model TEXT NOT NULL,
    n_joints INTEGER NOT NULL,
    n_kernels INTEGER NOT NULL,
    weights TEXT NOT NULL,
    parameters TEXT NOT NULL,
    provenance TEXT NOT NULL,
    created_at REAL NOT NULL
)""",
    """CREATE TABLE IF NOT EXISTS demonstrations (
    id TEXT PRIMARY KEY,
    robot_id TEXT NOT NULL,
    model TEXT NOT NULL,
    meta TEXT NOT NULL,
    time BLOB NOT NULL,
    positions BLOB NOT NULL,
    created_at REAL NOT NULL
)""",
)

# The same tables: REAL is SQLite's 8-byte float (PostgreSQL's REAL has 4), hence DOUBLE
# PRECISION; AUTOINCREMENT ids an identity column; BLOB bytea; JSON stays TEXT (as in SQLite).
_POSTGRESQL_1 = tuple(
    s.replace("REAL", "DOUBLE PRECISION")
    .replace("BLOB", "BYTEA")
    .replace("INTEGER PRIMARY KEY AUTOINCREMENT", "BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY")
    for s in _SQLITE_1
)

# Session ownership for a fleet sharing one store (docs/store.md, "Ownership and fencing"): the
# service that owns a session, NULL until one claims it (every session of a version-1 database),
# and its fencing number, raised by one at every claim.
_SQLITE_2 = (
    "ALTER TABLE sessions ADD COLUMN owner TEXT",
    "ALTER TABLE sessions ADD COLUMN fence INTEGER NOT NULL DEFAULT 0",
)
_POSTGRESQL_2 = (
    "ALTER TABLE sessions ADD COLUMN owner TEXT",
    "ALTER TABLE sessions ADD COLUMN fence BIGINT NOT NULL DEFAULT 0",
)

MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "sessions, steps, behaviours, demonstrations", sqlite=_SQLITE_1, postgresql=_POSTGRESQL_1),
    Migration(2, "session ownership", sqlite=_SQLITE_2, postgresql=_POSTGRESQL_2),
)

#: The tables that version 1 made and every later version keeps.
TABLES = ("meta", "sessions", "steps", "behaviours", "demonstrations")


def latest(migrations: tuple[Migration, ...] = MIGRATIONS) -> int:
    """The version the migrations end at; checks that they are numbered 1, 2, ... in order."""
    numbers = [m.version for m in migrations]
    if numbers != list(range(1, len(numbers) + 1)):
        raise ValueError(f"migrations must be numbered 1, 2, ... in order, not {numbers}")
    return numbers[-1]


def pending(current: int, migrations: tuple[Migration, ...] = MIGRATIONS) -> list[Migration]:
    """The migrations that take a database from ``current`` to the latest version, in order."""
    latest(migrations)
    return [m for m in migrations if m.version > current]


#: The version this code writes and reads.
SCHEMA_VERSION = latest()
