"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach store ...``.

``check`` (is the database sound? SQLite or PostgreSQL), ``backup FILE`` (SQLite's online
backup, safe while the stack runs) and ``restore FILE`` (the stack stopped): docs/store.md. A
PostgreSQL store (``--store postgresql://...``) is backed up with ``pg_dump``, not here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from server.process_setup import fail

store_app = typer.Typer(
    name="store",
    help="Check, back up and restore the database (docs/store.md).",
    no_args_is_help=True,
    add_completion=False,
)

_DATA = "the stack's data dir [DMP_COACH_DATA_DIR]"
STORE_HELP = (
    "the store: 'sqlite' (DATA_DIR/dmp-coach.sqlite3) or a postgresql://[user@]host[:port]/dbname URL "
    "[DMP_COACH_STORE, sqlite]"
)
_PG_BACKUP = (
    "backup and restore here are the SQLite store's; back up a PostgreSQL store with pg_dump and "
    "restore it with pg_restore (docs/store.md)"
)


def _location(data_dir: Path | None, store: str | None):
    from server.settings import get_settings
    from server.store.location import parse

    settings = get_settings(data_dir=data_dir, store=store)
    try:
        return parse(settings.store, settings.data_dir)
    except ValueError as exc:
        fail(str(exc), 2)


def _database(data_dir: Path | None, store: str | None = None) -> Path:
    location = _location(data_dir, store)
    if not location.is_sqlite:
        fail(_PG_BACKUP, 2)
    return location.path


def _counts(s: dict) -> str:
    return f"{s['sessions']} session(s), {s['steps']} step(s), {s['behaviours']} behaviour(s)"


def _check_postgresql(url: str) -> None:
    from server.store.postgres import inspect

    report = inspect(url)
    if not report.reachable:
        fail(report.problems[0], 1)
    for note in report.notes:
        typer.echo(f"note: {note}")
    if report.problems:
        for p in report.problems:
            typer.echo(f"damaged: {report.where}: {p}", err=True)
        fail(f"{report.where} is not usable: restore a pg_dump of it or repair it by hand (docs/store.md)", 1)
    s = report.summary
    typer.echo(
        f"ok: {report.where} ({s['server']}; schema {s['schema_version']}; {_counts(s)}, "
        f"{s['demonstrations']} demonstration(s))"
    )


@store_app.command("check")
def check(
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=_DATA),
    store: Optional[str] = typer.Option(None, "--store", help=STORE_HELP),
    file: Optional[Path] = typer.Option(None, "--file", help="check this SQLite database file (a backup) instead"),
) -> None:
    """Check the store: SQLite's integrity check and schema, or PostgreSQL's connectivity, schema
    version and consistency queries. Exit 0 when sound, 1 when damaged or unreachable."""
    from server.store.integrity import problems_of, summary
    from server.store.migrations import SCHEMA_VERSION

    if file is None:
        location = _location(data_dir, store)
        if not location.is_sqlite:
            return _check_postgresql(location.url)
        path = location.path
    else:
        path = file
    problems = problems_of(path)
    if problems:
        for p in problems:
            typer.echo(f"damaged: {path}: {p}", err=True)
        fail(f"{path} is damaged: restore a backup (dmp-coach store restore BACKUP) or move it away (docs/store.md)", 1)
    s = summary(path)
    version = int(s["schema_version"])
    if version > SCHEMA_VERSION:
        fail(
            f"{path} has schema version {version}, newer than this dmp-coach knows ({SCHEMA_VERSION}): it was "
            f"written by a newer dmp-coach",
            1,
        )
    if version < SCHEMA_VERSION:
        typer.echo(f"note: schema version {version}: the next start migrates it to {SCHEMA_VERSION}")
    typer.echo(f"ok: {path} (schema {s['schema_version']}; {_counts(s)})")


@store_app.command("backup")
def backup(
    file: Path = typer.Argument(..., help="the backup file to write (refused if it exists, unless --overwrite)"),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=_DATA),
    store: Optional[str] = typer.Option(None, "--store", help=STORE_HELP + "; PostgreSQL: use pg_dump"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace FILE if it exists"),
) -> None:
    """Copy the SQLite database to FILE with SQLite's online backup (safe while the stack runs), checked."""
    from server.store.integrity import StoreDamaged, backup as run_backup

    path = _database(data_dir, store)
    if not path.exists():
        fail(f"no database at {path} (is --data-dir right?)", 1)
    try:
        s = run_backup(path, file, overwrite=overwrite)
    except (StoreDamaged, FileExistsError, ValueError, OSError) as exc:
        fail(str(exc), 1)
    typer.echo(f"backed up {path} to {file} ({_counts(s)})")


@store_app.command("restore")
def restore(
    file: Path = typer.Argument(..., help="a backup written by dmp-coach store backup"),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=_DATA),
    store: Optional[str] = typer.Option(None, "--store", help=STORE_HELP + "; PostgreSQL: use pg_restore"),
) -> None:
    """Put a checked backup in place of the SQLite database (stop the stack first); the old file is kept aside."""
    from server.store.integrity import StoreDamaged, restore as run_restore, summary

    path = _database(data_dir, store)
    if not file.exists():
        fail(f"no backup at {file}", 1)
    try:
        aside = run_restore(file, path)
    except (StoreDamaged, RuntimeError, OSError) as exc:
        fail(str(exc), 1)
    kept = f"; the previous file is kept as {aside}" if aside is not None else ""
    typer.echo(f"restored {path} from {file} ({_counts(summary(path))}){kept}")


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.add_typer(store_app, name="store")
