"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach api``."""

from __future__ import annotations

from typing import Optional

import typer

from server.service.commands import setup_logging


def api(
    connect: Optional[str] = typer.Option(None, "--connect", help="zenoh endpoint(s), comma-separated [DMP_COACH_ZENOH_CONNECT]"),
    host: Optional[str] = typer.Option(None, "--host", help="bind address [DMP_COACH_API_HOST, 127.0.0.1]"),
    port: Optional[int] = typer.Option(None, "--port", help="port [DMP_COACH_API_PORT, 8000]"),
    service_id: Optional[str] = typer.Option(None, "--service-id", help="coaching service to talk to [main]"),
    zenoh_user: Optional[str] = typer.Option(None, "--zenoh-user", help="zenoh usrpwd user [DMP_COACH_ZENOH_USER]"),
    zenoh_password: Optional[str] = typer.Option(None, "--zenoh-password", help="zenoh usrpwd password [DMP_COACH_ZENOH_PASSWORD]"),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run the REST / WebSocket API and the dashboard (a stateless gateway to the service)."""
    setup_logging(log_level)
    import uvicorn

    from server.api.main import create_app
    from server.wire import keys
    from server.wire.protocol import MAX_PAYLOAD_BYTES
    from server.settings import get_settings

    settings = get_settings(zenoh_connect=connect, api_host=host, api_port=port, service_id=service_id,
                            zenoh_user=zenoh_user, zenoh_password=zenoh_password)
    if not keys.valid_id(settings.service_id):
        typer.echo(f"error: invalid service id {settings.service_id!r}", err=True)
        raise typer.Exit(2)
    app = create_app(settings)
    print(f"API on http://{settings.api_host}:{settings.api_port} (service {settings.service_id})", flush=True)
    uvicorn.run(app, host=settings.api_host, port=settings.api_port, log_level=log_level.lower(),
                ws_max_size=MAX_PAYLOAD_BYTES, ws="websockets-sansio", timeout_graceful_shutdown=3)


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("api")(api)
