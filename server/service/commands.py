"""Command-line commands of this subsystem (registered by ``server.cli``):
``dmp-coach router`` and ``dmp-coach service``."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from server.process_setup import (
    PORT,
    connect_option,
    data_dir_option,
    fabric_login,
    fail,
    join_fabric,
    setup_logging,
    zenoh_credential_options,
)


#: SCHED_FIFO priority of the service's other threads when its control thread runs at a real-time one
HELPER_PRIORITY = 1


#: ``--log-level`` of the fabric's processes (``setup_logging`` checks it).
_LogLevel = Annotated[str, typer.Option("--log-level")]

ListenOption = Annotated[
    Optional[str],
    typer.Option(
        "--listen", help="endpoint(s) to listen on, comma-separated [DMP_COACH_ZENOH_LISTEN, tcp/127.0.0.1:7447]"
    ),
]
LinkOption = connect_option(
    "other routers to link with (router to router: a fleet's hosts, docs/fleet.md), comma-separated"
)
LeaseMsOption = Annotated[
    Optional[int],
    typer.Option(
        "--lease-ms",
        min=100,
        max=600_000,
        help="the lease this router announces, ms (zenoh's default 10000): shorter, a host that is gone is noticed sooner",
    ),
]
RouterDataDirOption = data_dir_option(
    "the stack's data dir: its credentials (created if missing) and access control list [DMP_COACH_DATA_DIR]"
)
RouterUserOption = Annotated[
    Optional[str],
    typer.Option(
        "--zenoh-user", help="instead of the stack's credentials: one user, allowed everything [DMP_COACH_ZENOH_USER]"
    ),
]
_, RouterPasswordOption, RouterPasswordFileOption = zenoh_credential_options("router")
OpenOption = Annotated[
    bool,
    typer.Option(
        "--open", help="no authentication, no access control: anyone who reaches the endpoint may do anything"
    ),
]


def router(
    listen: ListenOption = None,
    link: LinkOption = None,
    lease_ms: LeaseMsOption = None,
    data_dir: RouterDataDirOption = None,
    zenoh_user: RouterUserOption = None,
    zenoh_password: RouterPasswordOption = None,
    zenoh_password_file: RouterPasswordFileOption = None,
    open_fabric: OpenOption = False,
    log_level: _LogLevel = "INFO",
) -> None:
    """Run an in-process zenoh router (multicast scouting off; by default with the stack's
    credentials and access control list, see docs/security.md)."""
    setup_logging(log_level)
    from server.wire.credentials import CredentialsError
    from server.wire.fabric import Tls, run_router
    from server.settings import get_settings

    settings = get_settings(
        zenoh_listen=listen,
        data_dir=data_dir,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
    )
    try:
        tls = Tls.from_settings(settings)
        authentication = _router_authentication(settings, open_fabric)
    except (CredentialsError, ValueError, OSError) as exc:
        fail(f"{exc}", 2)
    try:
        run_router(settings.zenoh_listen, tls=tls, connect=link, lease_ms=lease_ms, **authentication)
    except Exception as exc:
        fail(f"cannot start the zenoh router on {settings.zenoh_listen}: {str(exc).splitlines()[0]}", 1)


def _router_authentication(settings, open_fabric: bool) -> dict:
    """``run_router``'s keyword arguments of authentication: one ``--zenoh-user``, nothing with
    ``--open``, else the stack's credentials (created if missing) and access control list."""
    from server.wire.acl import access_control
    from server.wire.credentials import CredentialsError, credential_for, ensure_credentials

    single = credential_for(
        "router",
        user=settings.zenoh_user,
        password=settings.zenoh_password,
        password_file=settings.zenoh_password_file,
    )
    if single is not None and open_fabric:
        raise CredentialsError("--open and --zenoh-user exclude each other")
    if single is not None:
        return {"user": single.user, "password": single.password}
    if open_fabric:
        return {}
    try:
        creds = ensure_credentials(settings.data_dir)
    except OSError as exc:
        raise CredentialsError(f"cannot set up the zenoh credentials in {settings.data_dir}: {exc}") from None
    return {"dictionary_file": creds.dictionary_file, "access_control": access_control(creds.usernames())}


ConnectOption = connect_option("zenoh endpoint(s), comma-separated [DMP_COACH_ZENOH_CONNECT]")
DataDirOption = data_dir_option("directory of the SQLite database and of the stack's credentials [DMP_COACH_DATA_DIR]")
StoreOption = Annotated[
    Optional[str],
    typer.Option(
        "--store",
        help="the store: 'sqlite' (DATA_DIR/dmp-coach.sqlite3) or a postgresql://[user@]host[:port]/dbname URL, a fleet's shared database (docs/store.md) [DMP_COACH_STORE, sqlite]",
    ),
]
ServiceIdOption = Annotated[
    Optional[str], typer.Option("--service-id", help="service id on the fabric [DMP_COACH_SERVICE_ID, main]")
]
MeshcatOption = Annotated[
    Optional[bool],
    typer.Option("--meshcat/--no-meshcat", help="draw each session in Meshcat [DMP_COACH_MESHCAT_ENABLED]"),
]
MeshcatHostOption = Annotated[Optional[str], typer.Option("--meshcat-host", help="Meshcat bind address [127.0.0.1]")]
MeshcatPortOption = Annotated[
    Optional[int],
    typer.Option(
        "--meshcat-port", help="Meshcat port of the first session, the next ones count up from it [7000]", **PORT
    ),
]
ZenohUserOption, ZenohPasswordOption, ZenohPasswordFileOption = zenoh_credential_options("service")
RealtimePriorityOption = Annotated[
    Optional[int],
    typer.Option(
        "--realtime-priority",
        min=0,
        max=99,
        help="SCHED_FIFO priority of the control thread if allowed (root / CAP_SYS_NICE; the service's other threads then run at SCHED_FIFO 1), 0 = normal [DMP_COACH_REALTIME_PRIORITY, 50]",
    ),
]
RecordOption = Annotated[
    Optional[bool],
    typer.Option(
        "--record/--no-record",
        help="record every session to MCAP in DATA_DIR/recordings [DMP_COACH_RECORD_SESSIONS, on]",
    ),
]


def service(
    connect: ConnectOption = None,
    data_dir: DataDirOption = None,
    store: StoreOption = None,
    service_id: ServiceIdOption = None,
    meshcat: MeshcatOption = None,
    meshcat_host: MeshcatHostOption = None,
    meshcat_port: MeshcatPortOption = None,
    zenoh_user: ZenohUserOption = None,
    zenoh_password: ZenohPasswordOption = None,
    zenoh_password_file: ZenohPasswordFileOption = None,
    realtime_priority: RealtimePriorityOption = None,
    record: RecordOption = None,
    log_level: _LogLevel = "INFO",
) -> None:
    """Run the coaching service: one 500 Hz coaching session per robot, RPC for the API."""
    setup_logging(log_level)
    from server.wire import keys
    from server.wire.fabric import stop_on_signal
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
        fail(f"invalid service id {settings.service_id!r}", 2)
    cred, tls = fabric_login(settings, "service")
    stop = stop_on_signal()
    if not join_fabric(settings, cred, tls, stop):
        return
    zsession, host = _start_host(settings, cred, tls)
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


def _start_host(settings, cred, tls):
    """The service's zenoh session and its ``SessionsHost`` (not started yet); one error line and
    exit 1 when either cannot be made."""
    from server.service.host import SessionsHost
    from server.wire.fabric import open_session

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
        fail(f"cannot start the service: {str(exc).splitlines()[0] if str(exc) else exc!r}", 1)
    return zsession, host


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("router")(router)
    app.command("service")(service)
