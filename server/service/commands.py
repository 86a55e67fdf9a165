"""Command-line commands of this subsystem (registered by ``server.cli``):
``dmp-coach router`` and ``dmp-coach service``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from server.process_setup import PORT, fabric_login, join_fabric, setup_logging, zenoh_options


#: SCHED_FIFO priority of the service's other threads when its control thread runs at a real-time one
HELPER_PRIORITY = 1


_R = zenoh_options("router")
_S = zenoh_options("service")


def router(
    listen: Optional[str] = typer.Option(
        None, "--listen", help="endpoint(s) to listen on, comma-separated [DMP_COACH_ZENOH_LISTEN, tcp/127.0.0.1:7447]"
    ),
    link: Optional[str] = typer.Option(
        None,
        "--connect",
        help="other routers to link with (router to router: a fleet's hosts, docs/fleet.md), comma-separated",
    ),
    lease_ms: Optional[int] = typer.Option(
        None,
        "--lease-ms",
        min=100,
        max=600_000,
        help="the lease this router announces, ms (zenoh's default 10000): shorter, a host that is gone is noticed sooner",
    ),
    data_dir: Optional[Path] = typer.Option(
        None,
        "--data-dir",
        help="the stack's data dir: its credentials (created if missing) and access control list [DMP_COACH_DATA_DIR]",
    ),
    zenoh_user: Optional[str] = typer.Option(
        None,
        "--zenoh-user",
        help="instead of the stack's credentials: one user, allowed everything [DMP_COACH_ZENOH_USER]",
    ),
    zenoh_password: Optional[str] = typer.Option(None, "--zenoh-password", help=_R["password"]),
    zenoh_password_file: Optional[Path] = typer.Option(None, "--zenoh-password-file", help=_R["password_file"]),
    open_fabric: bool = typer.Option(
        False, "--open", help="no authentication, no access control: anyone who reaches the endpoint may do anything"
    ),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run an in-process zenoh router (multicast scouting off; by default with the stack's
    credentials and access control list, see docs/security.md)."""
    setup_logging(log_level)
    from server.wire.acl import access_control
    from server.wire.credentials import CredentialsError, credential_for, ensure_credentials
    from server.wire.fabric import Tls, run_router
    from server.settings import get_settings

    settings = get_settings(
        zenoh_listen=listen,
        data_dir=data_dir,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
    )
    kwargs: dict = {}
    try:
        tls = Tls.from_settings(settings)
        single = credential_for(
            "router",
            user=settings.zenoh_user,
            password=settings.zenoh_password,
            password_file=settings.zenoh_password_file,
        )
        if single is not None and open_fabric:
            raise CredentialsError("--open and --zenoh-user exclude each other")
        if single is not None:
            kwargs = {"user": single.user, "password": single.password}
        elif not open_fabric:
            try:
                creds = ensure_credentials(settings.data_dir)
            except OSError as exc:
                raise CredentialsError(f"cannot set up the zenoh credentials in {settings.data_dir}: {exc}") from None
            kwargs = {"dictionary_file": creds.dictionary_file, "access_control": access_control(creds.usernames())}
    except (CredentialsError, ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    try:
        run_router(settings.zenoh_listen, tls=tls, connect=link, lease_ms=lease_ms, **kwargs)
    except Exception as exc:
        typer.echo(
            f"error: cannot start the zenoh router on {settings.zenoh_listen}: {str(exc).splitlines()[0]}", err=True
        )
        raise typer.Exit(1)


def service(
    connect: Optional[str] = typer.Option(
        None, "--connect", help="zenoh endpoint(s), comma-separated [DMP_COACH_ZENOH_CONNECT]"
    ),
    data_dir: Optional[Path] = typer.Option(
        None, "--data-dir", help="directory of the SQLite database and of the stack's credentials [DMP_COACH_DATA_DIR]"
    ),
    store: Optional[str] = typer.Option(
        None,
        "--store",
        help="the store: 'sqlite' (DATA_DIR/dmp-coach.sqlite3) or a postgresql://[user@]host[:port]/dbname URL, a fleet's shared database (docs/store.md) [DMP_COACH_STORE, sqlite]",
    ),
    service_id: Optional[str] = typer.Option(
        None, "--service-id", help="service id on the fabric [DMP_COACH_SERVICE_ID, main]"
    ),
    meshcat: Optional[bool] = typer.Option(
        None, "--meshcat/--no-meshcat", help="draw each session in Meshcat [DMP_COACH_MESHCAT_ENABLED]"
    ),
    meshcat_host: Optional[str] = typer.Option(None, "--meshcat-host", help="Meshcat bind address [127.0.0.1]"),
    meshcat_port: Optional[int] = typer.Option(
        None, "--meshcat-port", help="Meshcat port of the first session, the next ones count up from it [7000]", **PORT
    ),
    zenoh_user: Optional[str] = typer.Option(None, "--zenoh-user", help=_S["user"]),
    zenoh_password: Optional[str] = typer.Option(None, "--zenoh-password", help=_S["password"]),
    zenoh_password_file: Optional[Path] = typer.Option(None, "--zenoh-password-file", help=_S["password_file"]),
    realtime_priority: Optional[int] = typer.Option(
        None,
        "--realtime-priority",
        min=0,
        max=99,
        help="SCHED_FIFO priority of the control thread if allowed (root / CAP_SYS_NICE; the service's other threads then run at SCHED_FIFO 1), 0 = normal [DMP_COACH_REALTIME_PRIORITY, 50]",
    ),
    record: Optional[bool] = typer.Option(
        None,
        "--record/--no-record",
        help="record every session to MCAP in DATA_DIR/recordings [DMP_COACH_RECORD_SESSIONS, on]",
    ),
    log_level: str = typer.Option("INFO", "--log-level"),
) -> None:
    """Run the coaching service: one 500 Hz coaching session per robot, RPC for the API."""
    setup_logging(log_level)
    from server.wire import keys
    from server.settings import get_settings

    settings = get_settings(
        zenoh_connect=connect,
        data_dir=data_dir,
        store=store,
        service_id=service_id,
        meshcat_enabled=meshcat,
        meshcat_host=meshcat_host,
        meshcat_port=meshcat_port,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
        realtime_priority=realtime_priority,
        record_sessions=record,
    )
    if not keys.valid_id(settings.service_id):
        typer.echo(f"error: invalid service id {settings.service_id!r}", err=True)
        raise typer.Exit(2)
    cred, tls = fabric_login(settings, "service")
    from server.wire.fabric import open_session, stop_on_signal

    stop = stop_on_signal()
    if not join_fabric(settings, cred, tls, stop):
        return
    from server.service.host import SessionsHost

    zsession = None
    try:
        zsession = open_session(
            settings.zenoh_connect, user=cred.user if cred else None, password=cred.password if cred else None, tls=tls
        )
        host = SessionsHost(
            settings.zenoh_connect,
            settings.data_dir,
            service_id=settings.service_id,
            meshcat=settings.meshcat_enabled,
            meshcat_host=settings.meshcat_host,
            meshcat_port=settings.meshcat_port,
            control_period=settings.control_period_s,
            gesture_timeout=settings.gesture_timeout_s,
            zsession=zsession,
            record=settings.record_sessions,
            realtime_priority=settings.realtime_priority,
            store=settings.store,
        )
    except Exception as exc:
        if zsession is not None:
            zsession.close()
        typer.echo(f"error: cannot start the service: {str(exc).splitlines()[0] if str(exc) else exc!r}", err=True)
        raise typer.Exit(1)
    try:
        host.start()
        if settings.realtime_priority > 0:
            from server.realtime.priority import raise_process_threads

            # the threads the control thread waits on (interpreter lock, zenoh queues) below it
            raise_process_threads(HELPER_PRIORITY)
        print(f"service {settings.service_id} ready (data in {settings.data_dir})", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        host.close()
        zsession.close()


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("router")(router)
    app.command("service")(service)
