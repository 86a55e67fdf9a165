"""Command-line commands of this subsystem (registered by ``server.cli``):
``dmp-coach router`` and ``dmp-coach service``."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Optional

import typer


def setup_logging(level: str) -> None:
    """Log to stderr at ``level`` (every dmp-coach process command shares this format)."""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def router(
    listen: Optional[str] = typer.Option(None, "--listen", help="endpoint(s) to listen on, comma-separated [DMP_COACH_ZENOH_LISTEN, tcp/127.0.0.1:7447]"),
    zenoh_user: Optional[str] = typer.Option(None, "--zenoh-user", help="require usrpwd authentication: user [DMP_COACH_ZENOH_USER]"),
    zenoh_password: Optional[str] = typer.Option(None, "--zenoh-password", help="usrpwd password [DMP_COACH_ZENOH_PASSWORD]"),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run an in-process zenoh router (multicast scouting off)."""
    setup_logging(log_level)
    from server.wire.fabric import run_router
    from server.settings import get_settings

    settings = get_settings(zenoh_listen=listen, zenoh_user=zenoh_user, zenoh_password=zenoh_password)
    try:
        run_router(settings.zenoh_listen, user=settings.zenoh_user, password=settings.zenoh_password)
    except Exception as exc:
        typer.echo(f"error: cannot start the zenoh router on {settings.zenoh_listen}: {str(exc).splitlines()[0]}", err=True)
        raise typer.Exit(1)


def service(
    connect: Optional[str] = typer.Option(None, "--connect", help="zenoh endpoint(s), comma-separated [DMP_COACH_ZENOH_CONNECT]"),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help="directory of the SQLite database [DMP_COACH_DATA_DIR]"),
    service_id: Optional[str] = typer.Option(None, "--service-id", help="service id on the fabric [DMP_COACH_SERVICE_ID, main]"),
    meshcat: Optional[bool] = typer.Option(None, "--meshcat/--no-meshcat", help="draw each session in Meshcat [DMP_COACH_MESHCAT_ENABLED]"),
    meshcat_host: Optional[str] = typer.Option(None, "--meshcat-host", help="Meshcat bind address [127.0.0.1]"),
    meshcat_port: Optional[int] = typer.Option(None, "--meshcat-port", help="Meshcat port of the first session, the next ones count up from it [7000]"),
    zenoh_user: Optional[str] = typer.Option(None, "--zenoh-user", help="zenoh usrpwd user [DMP_COACH_ZENOH_USER]"),
    zenoh_password: Optional[str] = typer.Option(None, "--zenoh-password", help="zenoh usrpwd password [DMP_COACH_ZENOH_PASSWORD]"),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run the coaching service: one 500 Hz coaching session per robot, RPC for the API."""
    setup_logging(log_level)
    from server.wire import keys
    from server.settings import get_settings

    settings = get_settings(
        zenoh_connect=connect,
        data_dir=data_dir,
        service_id=service_id,
        meshcat_enabled=meshcat,
        meshcat_host=meshcat_host,
        meshcat_port=meshcat_port,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
    )
    if not keys.valid_id(settings.service_id):
        typer.echo(f"error: invalid service id {settings.service_id!r}", err=True)
        raise typer.Exit(2)
    from server.wire.fabric import stop_on_signal

    stop = stop_on_signal()
    from server.service.host import SessionsHost

    try:
        host = SessionsHost(
            settings.zenoh_connect,
            settings.data_dir,
            service_id=settings.service_id,
            meshcat=settings.meshcat_enabled,
            meshcat_host=settings.meshcat_host,
            meshcat_port=settings.meshcat_port,
            user=settings.zenoh_user,
            password=settings.zenoh_password,
            control_period=settings.control_period_s,
            gesture_timeout=settings.gesture_timeout_s,
        )
    except Exception as exc:
        typer.echo(f"error: cannot start the service: {str(exc).splitlines()[0] if str(exc) else exc!r}", err=True)
        raise typer.Exit(1)
    try:
        host.start()
        print(f"service {settings.service_id} ready (data in {settings.data_dir})", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        host.close()


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("router")(router)
    app.command("service")(service)
