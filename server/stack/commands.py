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
from typing import Annotated, Optional

import typer

from server.process_setup import data_dir_option, fail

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
    endpoint = f"tcp/{HOST}:{zenoh_port}"
    env = _child_env(data_dir)
    plan = [
        _router_child(endpoint, zenoh_port, data_dir, open_fabric, env),
        _service_child(endpoint, data_dir, service_id, meshcat, meshcat_port, store, env),
    ]
    if ros2_port is not None:
        plan += _ros2_children(robots, models or {}, endpoint, data_dir, ros2_port, env)
    else:  # robot ids; their model is ``models[name]`` (default: the id, a built-in name)
        plan += [_sim_child(name, (models or {}).get(name, name), endpoint, data_dir, env) for name in robots]
    plan.append(_api_child(endpoint, api_port, service_id, data_dir, robots, env))
    return plan


def _child_env(data_dir: Path) -> dict[str, str]:
    """The environment ``up`` sets for its children: their settings come from their flags and
    the data dir, not from this environment."""
    return {
        "DMP_COACH_ZENOH_USER": "",
        "DMP_COACH_ZENOH_PASSWORD": "",
        "DMP_COACH_ZENOH_PASSWORD_FILE": "",
        "DMP_COACH_DATA_DIR": str(data_dir),
    }


def _router_child(endpoint: str, port: int, data_dir: Path, open_fabric: bool, env: dict):
    """The coach fabric's router (with the credentials of ``data_dir``, or ``--open``)."""
    from server.stack.supervisor import ChildSpec, port_open

    return ChildSpec(
        "router",
        dmp_coach_argv(
            "router", "--listen", endpoint, "--data-dir", str(data_dir), *(["--open"] if open_fabric else [])
        ),
        env=env,
        ready=lambda: port_open(HOST, port),
        ready_timeout=30,
        ready_line="zenoh router listening",
    )


def _service_child(
    endpoint: str, data_dir: Path, service_id: str, meshcat: bool, meshcat_port: int, store: str | None, env: dict
):
    """The coaching service; its store in its environment (a URL's password not in ``ps``)."""
    from server.stack.supervisor import ChildSpec

    argv = ["service", "--connect", endpoint, "--data-dir", str(data_dir), "--service-id", service_id]
    if meshcat:
        argv += ["--meshcat", "--meshcat-host", HOST, "--meshcat-port", str(meshcat_port)]
    else:
        argv.append("--no-meshcat")
    return ChildSpec(
        "service",
        dmp_coach_argv(*argv),
        env={**env, "DMP_COACH_STORE": store or ""},
        ready_line=f"service {service_id} ready",
    )


def _sim_child(name: str, model: str, endpoint: str, data_dir: Path, env: dict):
    """The simulated robot ``name`` (a robot of model ``model`` on the coach fabric)."""
    from server.stack.supervisor import ChildSpec

    return ChildSpec(
        f"sim {name}",
        dmp_coach_argv("sim", "--robot", model, "--id", name, "--connect", endpoint, "--data-dir", str(data_dir)),
        env=env,
        ready_line=f"robot {name} (",
    )


def _api_child(endpoint: str, api_port: int, service_id: str, data_dir: Path, robots: list[str], env: dict):
    """The API: ready when it answers, the service behind it answers, and every robot is alive."""
    from server.stack.supervisor import ChildSpec, http_json

    def everything_up() -> bool:
        health = http_json(f"http://{HOST}:{api_port}/api/health", timeout=2.0) or {}
        alive = set((health.get("service") or {}).get("robots_alive") or [])
        return health.get("service") is not None and set(robots) <= alive

    argv = ["api", "--connect", endpoint, "--host", HOST, "--port", str(api_port), "--service-id", service_id]
    return ChildSpec(
        "api",
        dmp_coach_argv(*argv, "--data-dir", str(data_dir)),
        env={**env, "DMP_COACH_SUPERVISOR_STATUS": str(data_dir / STATUS_FILE)},
        ready=everything_up,
        ready_timeout=180,
        ready_line="Application startup complete",
    )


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


DataDirOption = data_dir_option(
    "behaviours database and zenoh credentials (created at the first start) [DMP_COACH_DATA_DIR]"
)
ApiPortOption = Annotated[
    Optional[int], typer.Option("--api-port", help="API and dashboard port [8000]", min=1, max=65535)
]
ZenohPortOption = Annotated[
    Optional[int], typer.Option("--zenoh-port", help="zenoh router port [7447]", min=1, max=65535)
]
RobotsOption = Annotated[
    Optional[str],
    typer.Option(
        "--robots",
        help="robots to simulate, comma-separated: built-in names, urdf:PATH#FRAME (id: the file's stem) or ID=MODEL \\[planar3,talos_left_arm]",
    ),
]
NoMeshcatOption = Annotated[bool, typer.Option("--no-meshcat", help="do not start Meshcat viewers")]
MeshcatPortOption = Annotated[
    Optional[int], typer.Option("--meshcat-port", help="first Meshcat port (one per session) [7000]", min=1, max=65535)
]
Ros2Option = Annotated[
    bool,
    typer.Option(
        "--ros2",
        help="the robots ROS 2-style: a ROS 2 zenoh router, each robot a simulated ros2_control arm on it and a `dmp-coach ros2` driver (docs/ros2.md)",
    ),
]
Ros2PortOption = Annotated[
    int,
    typer.Option(
        "--ros2-port",
        help="with --ros2: the ROS 2 router's port (rmw_zenohd's default 7447 is the coach router's)",
        min=1,
        max=65535,
    ),
]
StoreOption = Annotated[
    Optional[str],
    typer.Option(
        "--store",
        help="the service's store: 'sqlite' (DATA_DIR/dmp-coach.sqlite3) or a postgresql://[user@]host[:port]/dbname URL (docs/store.md) [DMP_COACH_STORE, sqlite]",
    ),
]


def up(
    data_dir: DataDirOption = None,
    api_port: ApiPortOption = None,
    zenoh_port: ZenohPortOption = None,
    robots: RobotsOption = None,
    no_meshcat: NoMeshcatOption = False,
    meshcat_port: MeshcatPortOption = None,
    ros2: Ros2Option = False,
    ros2_port: Ros2PortOption = 7448,
    store: StoreOption = None,
) -> None:
    """Start the embedded default (router, service, simulated robots, API) until Ctrl-C."""
    from server.settings import get_settings

    settings = get_settings(
        data_dir=data_dir, api_port=api_port, meshcat_port=meshcat_port, default_robots=robots, store=store
    )
    zport = zenoh_port if zenoh_port is not None else int(settings.zenoh_listen.rsplit(":", 1)[-1])
    try:
        models = parse_robots(settings.default_robots)
    except ValueError as exc:
        fail(str(exc), 2)
    names, ros2_router = list(models), ros2_port if ros2 else None
    _check_ports_free((("zenoh", zport), ("API", settings.api_port), *((("ros2", ros2_port),) if ros2 else ())))
    data = Path(settings.data_dir).expanduser()
    client_config = _client_config(data, zport)
    meshcat = settings.meshcat_enabled and not no_meshcat
    location = _check_store(settings.store, data)
    plan = build_plan(
        data_dir=data,
        api_port=settings.api_port,
        zenoh_port=zport,
        robots=names,
        meshcat=meshcat,
        meshcat_port=settings.meshcat_port,
        service_id=settings.service_id,
        models=models,
        ros2_port=ros2_router,
        store=None if location.is_sqlite else location.url,
    )
    banner = _banner(settings, zport, client_config, names, ros2_router, data, location, meshcat)
    raise typer.Exit(_supervise(plan, banner, names, data))


def _check_ports_free(ports) -> None:
    """``(what, port)`` pairs each free on ``HOST``, else one line and exit 1 for the first one taken."""
    from server.stack.supervisor import port_free

    for what, port in ports:
        if not port_free(HOST, port):
            fail(
                f"{HOST}:{port} ({what}) is in use - is dmp-coach already running? "
                f"(choose another with --{what.lower()}-port)",
                1,
            )


def _client_config(data: Path, zport: int):
    """The stack's zenoh credentials in ``data`` (created at the first start, read afterwards)
    and the observer's client config for the router on ``zport``: its path; exit 1 if it fails."""
    from server.wire.credentials import CredentialsError, ensure_credentials, write_client_config

    try:
        return write_client_config(ensure_credentials(data), [f"tcp/{HOST}:{zport}"])
    except (CredentialsError, OSError) as exc:
        fail(f"cannot set up the zenoh credentials in {data}: {exc}", 1)


def _check_store(store: str | None, data: Path):
    """The location of the service's store; one line and exit 2 when ``--store`` is not one,
    exit 1 when the service would refuse it (said before starting anything)."""
    from server.store.integrity import StoreDamaged
    from server.store.location import StoreUnavailable, parse as parse_store
    from server.store.opening import check_at_start
    from server.store.migrations import SchemaTooNew

    try:
        location = parse_store(store, data)
    except ValueError as exc:
        fail(str(exc), 2)
    try:
        check_at_start(location)
    except (StoreDamaged, SchemaTooNew, StoreUnavailable) as exc:
        fail(str(exc), 1)
    return location


def _banner(
    settings, zport: int, client_config, names: list[str], ros2_port: int | None, data: Path, location, meshcat: bool
) -> str:
    """What ``up`` says when everything is up: where the dashboard, the fabric and the data are."""
    base = f"http://{HOST}:{settings.api_port}"
    arms = f" (ROS 2 arms on tcp/{HOST}:{ros2_port}, namespaces {', '.join(ros2_namespace(n) for n in names)})"
    lines = [
        "",
        "dmp-coach is up:",
        f"  dashboard  {base}/",
        f"  API docs   {base}/docs",
        f"  zenoh      tcp/{HOST}:{zport} (authenticated, access control on)",
        f"  observer   {client_config} (read-only zenoh client config)",
        f"  robots     {', '.join(names)}" + (arms if ros2_port is not None else ""),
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
    return "\n".join(lines)


def _supervise(plan: list, banner: str, names: list[str], data: Path) -> int:
    """Start ``plan``'s children in order, say ``banner`` and watch them until Ctrl-C (SIGINT,
    SIGTERM) or a child dies; then stop them all. The exit code of ``up``: 0, or 1 on a failure."""
    from server.stack.supervisor import ChildDied, Supervisor

    sup = Supervisor(name_width=max(len(f"ros2 {n}") for n in names + ["service"]), status_file=data / STATUS_FILE)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: sup.request_stop())
    code = 0
    try:
        for spec in plan:
            if sup.stopping:
                break
            sup.start(spec)
        if not sup.stopping:
            sup.say(banner)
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
    return code


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("up")(up)
