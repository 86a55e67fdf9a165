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


def _dmp_coach(*args: str) -> list[str]:
    """argv running a dmp-coach subcommand with this interpreter (no PATH lookup)."""
    return [sys.executable, "-m", "server.cli", *args]


def build_plan(*, data_dir: Path, api_port: int, zenoh_port: int, robots: list[str], meshcat: bool,
               meshcat_port: int, service_id: str = "main", open_fabric: bool = False):
    """The children of ``up``, in start order (a list of ``ChildSpec``).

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
    clean = {"DMP_COACH_ZENOH_USER": "", "DMP_COACH_ZENOH_PASSWORD": "", "DMP_COACH_ZENOH_PASSWORD_FILE": "",
             "DMP_COACH_DATA_DIR": str(data_dir)}
    plan = [
        ChildSpec("router", _dmp_coach("router", "--listen", endpoint, "--data-dir", str(data_dir),
                                       *(["--open"] if open_fabric else [])), env=clean,
                  ready=lambda: port_open(HOST, zenoh_port), ready_timeout=30),
        ChildSpec("service", _dmp_coach(*service), env=clean),
    ]
    for name in robots:
        plan.append(ChildSpec(f"sim {name}", _dmp_coach("sim", "--robot", name, "--id", name,
                                                         "--connect", endpoint, "--data-dir", str(data_dir)), env=clean))
    plan.append(ChildSpec("api", _dmp_coach("api", "--connect", endpoint, "--host", HOST,
                                            "--port", str(api_port), "--service-id", service_id,
                                            "--data-dir", str(data_dir)), env=clean,
                          ready=everything_up, ready_timeout=180))
    return plan


def up(
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help="behaviours database and zenoh credentials (created at the first start) [DMP_COACH_DATA_DIR]"),
    api_port: Optional[int] = typer.Option(None, "--api-port", help="API and dashboard port [8000]", min=1, max=65535),
    zenoh_port: Optional[int] = typer.Option(None, "--zenoh-port", help="zenoh router port [7447]", min=1, max=65535),
    robots: Optional[str] = typer.Option(None, "--robots", help="robot models to simulate, comma-separated [planar3,talos_left_arm]"),
    no_meshcat: bool = typer.Option(False, "--no-meshcat", help="do not start Meshcat viewers"),
    meshcat_port: Optional[int] = typer.Option(None, "--meshcat-port", help="first Meshcat port (one per session) [7000]", min=1, max=65535),
) -> None:
    """Start the embedded default (router, service, simulated robots, API) until Ctrl-C."""
    from server.models.robots import ROBOT_NAMES
    from server.settings import get_settings
    from server.stack.supervisor import ChildDied, Supervisor, port_free

    settings = get_settings(data_dir=data_dir, api_port=api_port, meshcat_port=meshcat_port,
                            default_robots=robots)
    zport = zenoh_port if zenoh_port is not None else int(settings.zenoh_listen.rsplit(":", 1)[-1])
    names = [r.strip() for r in settings.default_robots.split(",") if r.strip()]
    bad = [r for r in names if r not in ROBOT_NAMES]  # a built-in name is also a valid robot id
    if bad or not names:
        typer.echo(f"error: unknown robot(s) {', '.join(bad) or '(none given)'}; known: {', '.join(ROBOT_NAMES)}",
                   err=True)
        raise typer.Exit(2)
    if len(set(names)) != len(names):
        typer.echo("error: --robots lists a robot twice", err=True)
        raise typer.Exit(2)
    for what, port in (("zenoh", zport), ("API", settings.api_port)):
        if not port_free(HOST, port):
            typer.echo(f"error: {HOST}:{port} ({what}) is in use - is dmp-coach already running? "
                       f"(choose another with --{what.lower()}-port)", err=True)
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

    sup = Supervisor(name_width=max(len(f"sim {n}") for n in names + ["service"]))
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: sup.request_stop())
    plan = build_plan(data_dir=data, api_port=settings.api_port, zenoh_port=zport, robots=names,
                      meshcat=meshcat, meshcat_port=settings.meshcat_port, service_id=settings.service_id)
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
                f"  robots     {', '.join(names)}",
                f"  data       {data}",
            ]
            if meshcat:
                lines.append(f"  Meshcat    one viewer per session on ports from {settings.meshcat_port} "
                             f"(http://{HOST}:<port>/static/; the session's URL is in GET /api/sessions/<id>)")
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
