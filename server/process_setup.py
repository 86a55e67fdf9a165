"""What every dmp-coach process command shares: logging, the port option, fabric login.

Below both the service's commands and the simulator's (docs/architecture.md, "Layers"), so a
process command of any layer takes its set-up from here.
"""

from __future__ import annotations

import logging
import sys

import typer

#: The values of ``--log-level`` (uvicorn knows these too).
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def setup_logging(level: str) -> None:
    """Log to stderr at ``level`` (every dmp-coach process command shares this format); another
    level is a one-line error, exit code 2."""
    if level.upper() not in LOG_LEVELS:
        typer.echo(f"error: --log-level must be one of {', '.join(LOG_LEVELS)}, got {level!r}", err=True)
        raise typer.Exit(2)
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


PORT = dict(min=1, max=65535)


def zenoh_options(identity: str):
    """Help texts of the credential flags every fabric command shares."""
    return {
        "user": f"zenoh usrpwd user [DMP_COACH_ZENOH_USER; default: the {identity!r} user of --data-dir, if it has credentials]",
        "password": "zenoh usrpwd password [DMP_COACH_ZENOH_PASSWORD]",
        "password_file": "file whose first line is the zenoh password [DMP_COACH_ZENOH_PASSWORD_FILE]",
    }


def fabric_login(settings, identity: str):
    """``(Credential | None, Tls | None)`` for a command, or one error line and exit 2."""
    from server.wire.credentials import CredentialsError, login

    try:
        return login(settings, identity)
    except CredentialsError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)


def join_fabric(settings, cred, tls, stop) -> bool:
    """Wait for the router at ``settings.zenoh_connect`` and check the credentials: True when
    the fabric takes them, False when ``stop`` was set first; one error line and exit 1 when
    the router refuses them."""
    from server.wire.fabric import FabricAuthError, wait_for_router

    try:
        return wait_for_router(settings.zenoh_connect, user=cred.user if cred else None,
                               password=cred.password if cred else None, tls=tls, stop=stop,
                               source=cred.source if cred else "")
    except FabricAuthError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)
    except Exception as exc:
        typer.echo(f"error: cannot reach the zenoh router at {settings.zenoh_connect}: {str(exc).splitlines()[0]}",
                   err=True)
        raise typer.Exit(1)
