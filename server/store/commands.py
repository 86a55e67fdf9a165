"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach store ...``.

``check`` (is the database sound?), ``backup FILE`` (SQLite's online backup, safe while the
stack runs) and ``restore FILE`` (the stack stopped): docs/store.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

store_app = typer.Typer(name="store", help="Check, back up and restore the database (docs/store.md).",
                        no_args_is_help=True, add_completion=False)

_DATA = "the stack's data dir [DMP_COACH_DATA_DIR]"


def _database(data_dir: Path | None) -> Path:
    from server.settings import get_settings
    from server.store.db import DB_NAME

    return Path(get_settings(data_dir=data_dir).data_dir).expanduser() / DB_NAME


def _fail(message: str, code: int = 1) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _counts(s: dict) -> str:
    return f"{s['sessions']} session(s), {s['steps']} step(s), {s['behaviours']} behaviour(s)"


@store_app.command("check")
def check(
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=_DATA),
    file: Optional[Path] = typer.Option(None, "--file", help="check this database file (a backup) instead"),
) -> None:
    """Check the database (SQLite integrity check, schema): exit 0 when sound, 1 when damaged."""
    from server.store.integrity import problems_of, summary

    path = file if file is not None else _database(data_dir)
    problems = problems_of(path)
    if problems:
        for p in problems:
            typer.echo(f"damaged: {path}: {p}", err=True)
        _fail(f"{path} is damaged: restore a backup (dmp-coach store restore BACKUP) or move it away (docs/store.md)")
    s = summary(path)
    typer.echo(f"ok: {path} (schema {s['schema_version']}; {_counts(s)})")


@store_app.command("backup")
def backup(
    file: Path = typer.Argument(..., help="the backup file to write (refused if it exists, unless --overwrite)"),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=_DATA),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace FILE if it exists"),
) -> None:
    """Copy the database to FILE with SQLite's online backup (safe while the stack runs), checked."""
    from server.store.integrity import StoreDamaged, backup as run_backup

    path = _database(data_dir)
    if not path.exists():
        _fail(f"no database at {path} (is --data-dir right?)")
    try:
        s = run_backup(path, file, overwrite=overwrite)
    except (StoreDamaged, FileExistsError, ValueError, OSError) as exc:
        _fail(str(exc))
    typer.echo(f"backed up {path} to {file} ({_counts(s)})")


@store_app.command("restore")
def restore(
    file: Path = typer.Argument(..., help="a backup written by dmp-coach store backup"),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help=_DATA),
) -> None:
    """Put a checked backup in place of the database (stop the stack first); the old file is kept aside."""
    from server.store.integrity import StoreDamaged, restore as run_restore, summary

    path = _database(data_dir)
    if not file.exists():
        _fail(f"no backup at {file}")
    try:
        aside = run_restore(file, path)
    except (StoreDamaged, RuntimeError, OSError) as exc:
        _fail(str(exc))
    kept = f"; the previous file is kept as {aside}" if aside is not None else ""
    typer.echo(f"restored {path} from {file} ({_counts(summary(path))}){kept}")


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.add_typer(store_app, name="store")
