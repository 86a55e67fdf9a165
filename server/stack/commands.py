"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach up``.

The embedded default: a zenoh router, the coaching service, one simulated robot per model
(robot id = model name) and the API, each a child process with explicit endpoints on
127.0.0.1, supervised by ``server.stack.supervisor.Supervisor``.
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path
from typing import Optional

import typer

HOST = "127.0.0.1"
#: The supervisor's view of its children (restarts, last exits), in the data dir; /api/health shows it.
STATUS_FILE = "stack-status.json"


def dmp_coach_argv(*args: str) -> list[str]:
    """argv running a dmp-coach subcommand with this interpreter (no PATH lookup)."""
    return [sys.executable, "-m", "server.cli", *args]


def parse_robots(text: str) -> dict[str, str]:
    """Robot id -> model of ``up --robots``: a built-in name (its own id), ``urdf:PATH#FRAME``
    (id: the URDF file's stem) or ``ID=MODEL``. Raises ``ValueError`` with a one-line message."""
    import re

    from server.models.robots import ROBOT_NAMES, RobotError, load_robot
    from server.wire import keys

    robots: dict[str, str] = {}
    for item in (r.strip() for r in text.split(",")):
        if not item:
            continue
        rid, _, model = item.partition("=") if "=" in item.partition("urdf:")[0] else ("", "", item)
        if not rid:
            stem = model[len("urdf:") :].partition("#")[0] if model.startswith("urdf:") else model
            rid = re.sub(r"[^A-Za-z0-9_-]", "_", Path(stem).stem if model.startswith("urdf:") else stem)[:64]
        if model.partition("#")[0] not in ROBOT_NAMES and not model.startswith("urdf:"):
            raise ValueError(f"unknown robot {model!r}; known: {', '.join(ROBOT_NAMES)}, or urdf:PATH#FRAME")
        if not keys.valid_id(rid):
            raise ValueError(f"robot id {rid!r} is not valid ([A-Za-z0-9_-]); give one as ID=MODEL")
        if rid in robots:
            raise ValueError(f"--robots lists robot {rid} twice (give another id as ID=MODEL)")
        try:
            load_robot(model)  # a missing file or frame is said now, not by a sim that dies
        except RobotError as exc:
            raise ValueError(str(exc)) from None
        robots[rid] = model
    if not robots:
        raise ValueError("--robots names no robot")
    return robots


def build_plan(
    *,
    data_dir: Path,
    api_port: int,
    zenoh_port: int,
    robots: list[str],
    meshcat: bool,
    meshcat_port: int,
    service_id: str = "main",
    open_fabric: bool = False,
    models: dict[str, str] | None = None,
    ros2_port: int | None = None,
    store: str | None = None,
):
    """The children of ``up``, in start order (a list of ``ChildSpec``).

    ``store`` (``up --store``): the service's store, None for the SQLite file in ``data_dir``;
    handed to the service in its environment (``DMP_COACH_STORE``), not on its command line,
    where a password in the URL would show in ``ps``.

    ``ros2_port`` (``up --ros2``): an open zenoh router on that port plays rmw_zenohd, each
    robot is a simulated ROS 2 arm there (``sim --ros2``, namespace ``/<id>``) and a driver
    (``dmp-coach ros2``) brings it onto the coach fabric (docs/ros2.md).

    Every child takes its zenoh identity from the credentials in ``data_dir`` (the router its
    dictionary and access control list). ``open_fabric``: the router runs ``--open`` (no
    authentication, no access control; the benchmarks' comparison only, ``data_dir`` must
    then hold no credentials).
    """
    from server.stack.supervisor import ChildSpec, http_json, port_open

    def everything_up() -> bool:
        """The API answers, the service behind it answers, and every simulated robot is alive."""
        health = http_json(f"http://{HOST}:{api_port}/api/health", timeout=2.0) or {}
        alive = set((health.get("service") or {}).get("robots_alive") or [])
        return health.get("service") is not None and set(robots) <= alive

    endpoint = f"tcp/{HOST}:{zenoh_port}"
    service = ["service", "--connect", endpoint, "--data-dir", str(data_dir), "--service-id", service_id]
    if meshcat:
        service += ["--meshcat", "--meshcat-host", HOST, "--meshcat-port", str(meshcat_port)]
    else:
        service.append("--no-meshcat")
    # the children's settings come from their flags and the data dir, not from this environment
    clean = {
        "DMP_COACH_ZENOH_USER": "",
        "DMP_COACH_ZENOH_PASSWORD": "",
        "DMP_COACH_ZENOH_PASSWORD_FILE": "",
        "DMP_COACH_DATA_DIR": str(data_dir),
    }
    plan = [
        ChildSpec(
            "router",
            dmp_coach_argv(
                "router", "--listen", endpoint, "--data-dir", str(data_dir), *(["--open"] if open_fabric else [])
            ),
            env=clean,
            ready=lambda: port_open(HOST, zenoh_port),
            ready_timeout=30,
            ready_line="zenoh router listening",
        ),
        ChildSpec(
            "service",
            dmp_coach_argv(*service),
            env={**clean, "DMP_COACH_STORE": store or ""},
            ready_line=f"service {service_id} ready",
        ),
    ]
    if ros2_port is not None:
        plan += _ros2_children(robots, models or {}, endpoint, data_dir, ros2_port, clean)
        robots_simulated: list[str] = []
    else:
        robots_simulated = robots
    for name in robots_simulated:  # robot ids; their model is ``models[name]`` (default: the id, a built-in name)
        plan.append(
            ChildSpec(
                f"sim {name}",
                dmp_coach_argv(
                    "sim",
                    "--robot",
                    (models or {}).get(name, name),
                    "--id",
                    name,
                    "--connect",
                    endpoint,
                    "--data-dir",
                    str(data_dir),
                ),
                env=clean,
                ready_line=f"robot {name} (",
            )
        )
    plan.append(
        ChildSpec(
            "api",
            dmp_coach_argv(
                "api",
                "--connect",
                endpoint,
                "--host",
                HOST,
                "--port",
                str(api_port),
                "--service-id",
                service_id,
                "--data-dir",
                str(data_dir),
            ),
            env={**clean, "DMP_COACH_SUPERVISOR_STATUS": str(data_dir / STATUS_FILE)},
            ready=everything_up,
            ready_timeout=180,
            ready_line="Application startup complete",
        )
    )
    return plan


def ros2_namespace(robot_id: str) -> str:
    """The ROS 2 namespace of a robot of ``up --ros2``: ``/<id>`` with ``-`` as ``_``."""
    import re

    ns = re.sub(r"[^A-Za-z0-9_]", "_", robot_id)
    return "/" + (ns if not ns[0].isdigit() else f"r_{ns}")


def _ros2_children(
    robots: list[str], models: dict[str, str], endpoint: str, data_dir: Path, port: int, env: dict
) -> list:
    """``up --ros2``: the ROS 2 router, then per robot its simulated arm and its driver."""
    from server.stack.supervisor import ChildSpec, port_open

    ros_ep = f"tcp/{HOST}:{port}"
    children = [
        ChildSpec(
            "ros2 router",
            dmp_coach_argv("router", "--open", "--listen", ros_ep),
            env=env,
            ready=lambda: port_open(HOST, port),
            ready_timeout=30,
            ready_line="zenoh router listening",
        )
    ]
    for name in robots:
        ns = ros2_namespace(name)
        children.append(
            ChildSpec(
                f"sim {name}",
                dmp_coach_argv(
                    "sim",
                    "--ros2",
                    "--robot",
                    models.get(name, name),
                    "--id",
                    name,
                    "--ros-connect",
                    ros_ep,
                    "--namespace",
                    ns,
                ),
                env=env,
                ready_line=f"ROS 2 arm {name} (",
            )
        )
        children.append(
            ChildSpec(
                f"ros2 {name}",
                dmp_coach_argv(
                    "ros2",
                    "--robot-id",
                    name,
                    "--ros-connect",
                    ros_ep,
                    "--namespace",
                    ns,
                    "--connect",
                    endpoint,
                    "--data-dir",
                    str(data_dir),
                ),
                env=env,
                ready_line=f"robot {name} (",
            )
        )
    return children


def up(
    data_dir: Optional[Path] = typer.Option(
        None,
        "--data-dir",
        help="behaviours database and zenoh credentials (created at the first start) [DMP_COACH_DATA_DIR]",
    ),
    api_port: Optional[int] = typer.Option(None, "--api-port", help="API and dashboard port [8000]", min=1, max=65535),
    zenoh_port: Optional[int] = typer.Option(None, "--zenoh-port", help="zenoh router port [7447]", min=1, max=65535),
    robots: Optional[str] = typer.Option(
        None,
        "--robots",
        help="robots to simulate, comma-separated: built-in names, urdf:PATH#FRAME (id: the file's stem) or ID=MODEL \\[planar3,talos_left_arm]",
    ),
    no_meshcat: bool = typer.Option(False, "--no-meshcat", help="do not start Meshcat viewers"),
    meshcat_port: Optional[int] = typer.Option(
        None, "--meshcat-port", help="first Meshcat port (one per session) [7000]", min=1, max=65535
    ),
    ros2: bool = typer.Option(
        False,
        "--ros2",
        help="the robots ROS 2-style: a ROS 2 zenoh router, each robot a simulated ros2_control arm on it and a `dmp-coach ros2` driver (docs/ros2.md)",
    ),
    ros2_port: int = typer.Option(
        7448,
        "--ros2-port",
        help="with --ros2: the ROS 2 router's port (rmw_zenohd's default 7447 is the coach router's)",
        min=1,
        max=65535,
    ),
    store: Optional[str] = typer.Option(
        None,
        "--store",
        help="the service's store: 'sqlite' (DATA_DIR/dmp-coach.sqlite3) or a postgresql://[user@]host[:port]/dbname URL (docs/store.md) [DMP_COACH_STORE, sqlite]",
    ),
) -> None:
    """Start the embedded default (router, service, simulated robots, API) until Ctrl-C."""
    from server.settings import get_settings
    from server.stack.supervisor import ChildDied, Supervisor, port_free

    settings = get_settings(
        data_dir=data_dir, api_port=api_port, meshcat_port=meshcat_port, default_robots=robots, store=store
    )
    zport = zenoh_port if zenoh_port is not None else int(settings.zenoh_listen.rsplit(":", 1)[-1])
    try:
        models = parse_robots(settings.default_robots)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    names = list(models)
    for what, port in (("zenoh", zport), ("API", settings.api_port), *((("ros2", ros2_port),) if ros2 else ())):
        if not port_free(HOST, port):
            typer.echo(
                f"error: {HOST}:{port} ({what}) is in use - is dmp-coach already running? "
                f"(choose another with --{what.lower()}-port)",
                err=True,
            )
            raise typer.Exit(1)
    data = Path(settings.data_dir).expanduser()
    from server.wire.credentials import CredentialsError, ensure_credentials, write_client_config

    try:
        creds = ensure_credentials(data)  # created at the first start, read afterwards
        client_config = write_client_config(creds, [f"tcp/{HOST}:{zport}"])
    except (CredentialsError, OSError) as exc:
        typer.echo(f"error: cannot set up the zenoh credentials in {data}: {exc}", err=True)
        raise typer.Exit(1)
    meshcat = settings.meshcat_enabled and not no_meshcat
    from server.store.integrity import StoreDamaged
    from server.store.location import StoreUnavailable, check_at_start, parse as parse_store
    from server.store.migrations import SchemaTooNew

    try:
        location = parse_store(settings.store, data)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    try:  # the service would refuse it: say so before starting anything
        check_at_start(location)
    except (StoreDamaged, SchemaTooNew, StoreUnavailable) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)

    sup = Supervisor(name_width=max(len(f"ros2 {n}") for n in names + ["service"]), status_file=data / STATUS_FILE)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: sup.request_stop())
    plan = build_plan(
        data_dir=data,
        api_port=settings.api_port,
        zenoh_port=zport,
        robots=names,
        meshcat=meshcat,
        meshcat_port=settings.meshcat_port,
        service_id=settings.service_id,
        models=models,
        ros2_port=ros2_port if ros2 else None,
        store=None if location.is_sqlite else location.url,
    )
    code = 0
    try:
        for spec in plan:
            if sup.stopping:
                break
            sup.start(spec)
        if not sup.stopping:
            base = f"http://{HOST}:{settings.api_port}"
            lines = [
                "",
                "dmp-coach is up:",
                f"  dashboard  {base}/",
                f"  API docs   {base}/docs",
                f"  zenoh      tcp/{HOST}:{zport} (authenticated, access control on)",
                f"  observer   {client_config} (read-only zenoh client config)",
                f"  robots     {', '.join(names)}"
                + (
                    f" (ROS 2 arms on tcp/{HOST}:{ros2_port}, namespaces {', '.join(ros2_namespace(n) for n in names)})"
                    if ros2
                    else ""
                ),
                f"  data       {data}",
            ]
            if not location.is_sqlite:
                lines.append(f"  store      {location.where}")
            if meshcat:
                lines.append(
                    f"  Meshcat    one viewer per session on ports from {settings.meshcat_port} "
                    f"(http://{HOST}:<port>/static/; the session's URL is in GET /api/sessions/<id>)"
                )
            lines += ["Press Ctrl-C to stop.", ""]
            sup.say("\n".join(lines))
            sup.watch()
    except ChildDied as exc:
        sup.say(f"error: {exc}; stopping the others")
        code = 1
    except TimeoutError as exc:
        sup.say(f"error: {exc}; stopping")
        code = 1
    except Exception as exc:  # e.g. a command that cannot be started
        sup.say(f"error: {type(exc).__name__}: {exc}; stopping")
        code = 1
    finally:
        codes = sup.stop_all()
        bad_exit = {n: c for n, c in codes.items() if c not in (0, None, -signal.SIGINT, -signal.SIGTERM)}
        if code == 0 and bad_exit:
            sup.say("stopped; exit codes: " + ", ".join(f"{n}={c}" for n, c in bad_exit.items()))
        else:
            sup.say("stopped.")
    raise typer.Exit(code)


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("up")(up)
