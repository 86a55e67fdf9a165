"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach api``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from server.process_setup import PORT, fabric_login, fail, join_fabric, setup_logging, zenoh_options

_Z = zenoh_options("api")


def api(
    connect: Optional[str] = typer.Option(
        None, "--connect", help="zenoh endpoint(s), comma-separated [DMP_COACH_ZENOH_CONNECT]"
    ),
    host: Optional[str] = typer.Option(None, "--host", help="bind address [DMP_COACH_API_HOST, 127.0.0.1]"),
    port: Optional[int] = typer.Option(None, "--port", help="port [DMP_COACH_API_PORT, 8000]", **PORT),
    service_id: Optional[str] = typer.Option(None, "--service-id", help="coaching service to talk to [main]"),
    data_dir: Optional[Path] = typer.Option(
        None, "--data-dir", help="the stack's data dir, for its credentials [DMP_COACH_DATA_DIR]"
    ),
    zenoh_user: Optional[str] = typer.Option(None, "--zenoh-user", help=_Z["user"]),
    zenoh_password: Optional[str] = typer.Option(None, "--zenoh-password", help=_Z["password"]),
    zenoh_password_file: Optional[Path] = typer.Option(None, "--zenoh-password-file", help=_Z["password_file"]),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run the REST / WebSocket API and the dashboard (a stateless gateway to the service)."""
    setup_logging(log_level)
    from server.api.main import create_app, serve
    from server.wire import keys
    from server.settings import get_settings

    settings = get_settings(
        zenoh_connect=connect,
        api_host=host,
        api_port=port,
        service_id=service_id,
        data_dir=data_dir,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
    )
    if not keys.valid_id(settings.service_id):
        fail(f"invalid service id {settings.service_id!r}", 2)
    cred, tls = fabric_login(settings, "api")
    from server.wire.fabric import stop_on_signal

    # wait for the router before uvicorn takes the signals over (its lifespan opens the session)
    if not join_fabric(settings, cred, tls, stop_on_signal()):
        return
    settings = settings.model_copy(
        update={"zenoh_user": cred.user if cred else None, "zenoh_password": cred.password if cred else None}
    )
    app = create_app(settings)
    print(f"API on http://{settings.api_host}:{settings.api_port} (service {settings.service_id})", flush=True)
    try:
        serve(app, settings.api_host, settings.api_port, log_level)
    except OSError as exc:  # the port is taken, or the address is not this host's
        fail(f"cannot listen on {settings.api_host}:{settings.api_port}: {exc.strerror or exc}", 1)


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("api")(api)
