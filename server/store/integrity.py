"""Checking, backing up and restoring the SQLite database (``dmp-coach store ...``, docs/store.md).

(The PostgreSQL store's check is :func:`server.store.postgres.inspect`; its backups are
``pg_dump``'s.)

A damaged database must never start "healthy": the store refuses a file that SQLite's
``PRAGMA integrity_check`` finds damaged (b-tree pages, indexes that disagree with their table)
or that holds no dmp-coach schema (an emptied file: ``truncate -s 0`` leaves a valid, empty
SQLite database). A *missing* file is a first start and is created.

The backup is SQLite's online backup API (``sqlite3.Connection.backup``): a consistent copy
of the last committed state, safe while the service writes (WAL mode), written to a temporary
file, checked, then renamed into place, so a backup file is either complete and checked or
absent.
"""

from __future__ import annotations

import os
import sqlite3
import time
from pathlib import Path

#: Problems listed at most by one check (``PRAGMA integrity_check(N)``).
MAX_PROBLEMS = 20
#: What each counted table holds, for the summary lines.
COUNTED_TABLES = ("sessions", "steps", "behaviours")


class StoreDamaged(RuntimeError):
    """The database at ``path`` cannot be used: ``problems`` lists what SQLite found.

    ``str()`` is one line naming the file, the first problem and what to do. A PostgreSQL
    store passes its (password-free) URL as ``path`` and its own ``remedy``.
    """

    def __init__(self, path: Path | str, problems: list[str], *, remedy: str | None = None):
        self.path = Path(path) if remedy is None else path
        self.problems = list(problems)
        more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
        first = (problems[0] if problems else "unknown problem").replace("\n", " ")[:200]
        if remedy is None:
            remedy = (
                f"Restore a backup (dmp-coach store restore BACKUP --data-dir {self.path.parent}) or move the "
                f"file away to start with an empty store (docs/store.md)"
            )
        super().__init__(f"the database {self.path} is damaged: {first}{more}; refusing to start on it. {remedy}")


def _connect_ro(path: Path) -> sqlite3.Connection:
    # read-only, and never create the file; WAL readers still need the -shm (created if absent)
    return sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True, isolation_level=None, timeout=30.0)


def problems_of(path: str | Path) -> list[str]:
    """What is wrong with the database file at ``path``; ``[]`` when it is sound.

    A missing file is a problem here (``check``); the store creates one only where none exists.
    """
    path = Path(path)
    if not path.exists():
        return [f"{path} does not exist"]
    if path.stat().st_size == 0:
        return ["the file is empty (0 bytes): it was truncated, or is not a dmp-coach database"]
    try:
        db = _connect_ro(path)
    except sqlite3.Error as exc:
        return [f"cannot open it: {exc}"]
    try:
        rows = [str(r[0]) for r in db.execute(f"PRAGMA integrity_check({MAX_PROBLEMS})").fetchall()]
        if rows != ["ok"]:
            return rows
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "meta" not in tables:
            return ["no dmp-coach schema (no meta table): it was emptied, or is not a dmp-coach database"]
        version = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        if version is None:
            return ["no schema version in its meta table: it was emptied, or is not a dmp-coach database"]
        if not str(version[0]).isdigit():
            return [f"its schema version {version[0]!r} is not a number"]
        missing = [t for t in COUNTED_TABLES if t not in tables]
        if missing:
            return [f"tables missing: {', '.join(missing)}"]
        for table in COUNTED_TABLES:  # every row readable (integrity_check does not parse the JSON)
            db.execute(f"SELECT count(*) FROM {table}").fetchone()
        return []
    except sqlite3.Error as exc:
        return [f"{type(exc).__name__}: {exc}"]
    finally:
        db.close()


def check_or_raise(path: str | Path) -> None:
    """Raise ``StoreDamaged`` when the existing database at ``path`` is damaged or emptied."""
    problems = problems_of(path)
    if problems:
        raise StoreDamaged(Path(path), problems)


def summary(path: str | Path) -> dict:
    """Rows per table and the schema version of a sound database (``check`` prints it)."""
    db = _connect_ro(Path(path))
    try:
        counts = {t: int(db.execute(f"SELECT count(*) FROM {t}").fetchone()[0]) for t in COUNTED_TABLES}
        version = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
    finally:
        db.close()
    return {"path": str(path), "schema_version": None if version is None else str(version[0]), **counts}


def backup(path: str | Path, dest: str | Path, *, overwrite: bool = False) -> dict:
    """Copy the database at ``path`` to ``dest`` with SQLite's online backup; the copy's summary.

    Safe while the service runs. The source is checked first (a damaged database is not
    backed up over a good backup) and the copy after; ``dest`` appears only when both pass.
    """
    path, dest = Path(path), Path(dest)
    check_or_raise(path)
    if dest.exists() and not overwrite:
        raise FileExistsError(f"{dest} exists (choose another file, or --overwrite)")
    if dest.resolve() == path.resolve():
        raise ValueError("the backup file must not be the database itself")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        src = _connect_ro(path)
        try:
            out = sqlite3.connect(tmp, isolation_level=None)
            try:
                src.backup(out)
                out.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
            finally:
                out.close()
        finally:
            src.close()
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        problems = problems_of(tmp)
        if problems:
            raise StoreDamaged(dest, problems)
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return summary(dest)


def database_in_use(path: str | Path) -> bool:
    """True while another connection (a running service) has the database open.

    A change of the journal mode out of WAL needs the only connection to the file; SQLite
    answers "database is locked" otherwise. Only called on a file about to be replaced.
    """
    try:
        db = sqlite3.connect(path, isolation_level=None, timeout=0.0)
    except sqlite3.Error:
        return False
    try:
        mode = db.execute("PRAGMA journal_mode=DELETE").fetchone()[0]
        return str(mode).lower() != "delete"
    except sqlite3.OperationalError as exc:
        return "locked" in str(exc) or "busy" in str(exc)
    except sqlite3.Error:
        return False  # a damaged file: nobody can be using it well
    finally:
        db.close()


def restore(backup_file: str | Path, path: str | Path) -> Path | None:
    """Put the checked ``backup_file`` in place of the database at ``path`` (the service stopped).

    The current file, if any, and its ``-wal`` / ``-shm`` are moved aside to
    ``<name>.replaced-<UTC time>`` (never deleted); returns that path (None if there was none).
    """
    backup_file, path = Path(backup_file), Path(path)
    check_or_raise(backup_file)
    if path.exists() and database_in_use(path):
        raise RuntimeError(f"{path} is in use: stop the service (or dmp-coach up) before restoring")
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = path.with_name(f"{path.name}.replaced-{stamp}") if path.exists() else None
    tmp = path.with_name(f".{path.name}.{os.getpid()}.restore")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        src = _connect_ro(backup_file)
        try:
            out = sqlite3.connect(tmp, isolation_level=None)
            try:
                src.backup(out)
            finally:
                out.close()
        finally:
            src.close()
        if aside is not None:
            os.replace(path, aside)
        for suffix in ("-wal", "-shm"):  # the old file's journal must not be applied to the backup
            side = path.with_name(path.name + suffix)
            if side.exists():
                os.replace(side, aside.with_name(aside.name + suffix) if aside else side.with_name(side.name + ".old"))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return aside
