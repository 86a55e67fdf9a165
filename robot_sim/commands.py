"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach sim``."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Optional

import typer


def _parse_q0(text: str | None, n: int) -> list[float] | None:
    """The numbers of ``--q0`` (their count and finiteness are checked by ``RobotSimulator``)."""
    if text is None:
        return None
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"--q0 must be {n} numbers separated by commas, got {text!r}") from None


def _fail(message: str, code: int) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def sim(
    robot: str = typer.Option(
        "planar3", "--robot", help="robot model: planar3, talos_left_arm, or urdf:<path>#<frame>"
    ),
    robot_id: Optional[str] = typer.Option(
        None,
        "--id",
        help="robot id on the fabric ([A-Za-z0-9_-], default: the model name); with --count N the robots are <id>-1 ... <id>-N",
    ),
    count: int = typer.Option(1, "--count", help="robots of this model in this process, 1-100 (stepped together)"),
    connect: Optional[str] = typer.Option(
        None,
        "--connect",
        help="zenoh endpoint(s), comma-separated [DMP_COACH_ZENOH_CONNECT; else those of DATA_DIR/fabric-client.json5 if it exists; else tcp/127.0.0.1:7447]",
    ),
    urdf: Optional[str] = typer.Option(
        None, "--urdf", help="URDF file (any fixed-base robot; --robot is then a label)"
    ),
    ee_frame: Optional[str] = typer.Option(None, "--ee-frame", help="end-effector frame (default: the model's)"),
    rate: float = typer.Option(500.0, "--rate", help="state rate and simulation frequency, 1-2000 Hz"),
    q0: Optional[str] = typer.Option(
        None,
        "--q0",
        help="initial joint positions, comma-separated (default: first sample of the default demonstration)",
    ),
    data_dir: Optional[Path] = typer.Option(
        None,
        "--data-dir",
        help="the stack's data dir (of dmp-coach up): the robots take its 'robot' credentials [DMP_COACH_DATA_DIR]",
    ),
    zenoh_user: Optional[str] = typer.Option(
        None,
        "--zenoh-user",
        help="zenoh usrpwd user [DMP_COACH_ZENOH_USER; default: the 'robot' user of --data-dir, if it has credentials]",
    ),
    zenoh_password: Optional[str] = typer.Option(
        None, "--zenoh-password", help="zenoh usrpwd password [DMP_COACH_ZENOH_PASSWORD]"
    ),
    zenoh_password_file: Optional[Path] = typer.Option(
        None,
        "--zenoh-password-file",
        help="file whose first line is the zenoh password [DMP_COACH_ZENOH_PASSWORD_FILE]",
    ),
    realtime_priority: int = typer.Option(
        0,
        "--realtime-priority",
        min=0,
        max=99,
        help="SCHED_FIFO priority of the simulation loop if allowed (root / CAP_SYS_NICE); 0 = normal, the default: a simulated robot must not take the CPU from the service that commands it (docs/architecture.md)",
    ),
    joints: Optional[str] = typer.Option(
        None,
        "--joints",
        help="the joints coaching moves, comma-separated names (announced in the robot's info; a session holds the others where they are, e.g. a gripper's fingers); default: all",
    ),
    ros2: bool = typer.Option(
        False,
        "--ros2",
        help="be a ros2_control arm on a ROS 2 zenoh router instead of a robot of the coach fabric (joint_states, <controller>/commands, robot_description; docs/ros2.md); connect it with `dmp-coach ros2`",
    ),
    ros_connect: str = typer.Option(
        "tcp/127.0.0.1:7447", "--ros-connect", help="with --ros2: the ROS 2 zenoh router (rmw_zenohd)"
    ),
    namespace: str = typer.Option("", "--namespace", help="with --ros2: the arm's ROS 2 namespace"),
    domain: int = typer.Option(0, "--domain", min=0, max=232, help="with --ros2: ROS 2 domain id"),
    controller: str = typer.Option(
        "forward_position_controller", "--controller", help="with --ros2: the forward_command_controller's name"
    ),
    replay: Optional[str] = typer.Option(
        None,
        "--replay",
        help="while no service commands it, follow this joint trajectory in a loop, as a hand moving the arm would: a CSV / NPZ demonstration file, or 'default' (the robot's default movement); for recording demonstrations",
    ),
    log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING, ERROR"),
) -> None:
    """Run simulated robots (one, or --count of one model): each follows its joint commands within its limits and publishes its joint states."""
    from server.process_setup import setup_logging

    setup_logging(log_level)
    from server.models.robots import RobotError, load_robot
    from server.settings import get_settings

    if connect is None and not os.environ.get("DMP_COACH_ZENOH_CONNECT"):
        from server.process_setup import endpoints_of_data_dir

        # a stack's data dir knows its router's port (up writes it in fabric-client.json5)
        connect = endpoints_of_data_dir(data_dir or os.environ.get("DMP_COACH_DATA_DIR") or None)
    settings = get_settings(
        zenoh_connect=connect,
        data_dir=data_dir,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
    )
    try:
        model = load_robot(robot, urdf=urdf, ee_frame=ee_frame)
    except RobotError as exc:
        _fail(str(exc), 2)
    base = robot_id if robot_id is not None else re.sub(r"[^A-Za-z0-9_-]", "_", robot)[:64]
    from robot_sim.sim import RobotSimulator
    from server.wire.robot_io import parse_joint_names
    from server.wire.keys import robot_ids
    from server.wire.credentials import CredentialsError, login
    from server.wire.fabric import FabricAuthError, open_session, stop_on_signal

    # The simulator checks --count, --q0 and --rate itself; build it before connecting so a
    # bad argument is reported at once, whether or not the router is reachable.
    try:
        rids = robot_ids(base, count)
        active = parse_joint_names(joints)
        from robot_sim.replay import Replay

        played = Replay.load(replay, model) if replay else None
        start = _parse_q0(q0, model.n_joints)
        if start is None and played is not None:  # where the replay starts (and no second default movement)
            start = played.positions[0]
        simulator = RobotSimulator(model, rids, None, rate=rate, q0=start, active_joints=active, replay=played)
    except ValueError as exc:
        _fail(str(exc), 2)
    if ros2:  # a ROS 2 arm: no coach fabric (its driver joins it)
        if count != 1:
            _fail("--ros2 runs one robot (--count 1); start one per namespace", 2)
        from robot_sim.ros2_arm import run_ros2_arm

        typer.echo(
            f"ROS 2 arm {rids[0]} ({model.name}, {model.n_joints} joints) on {ros_connect}, "
            f"namespace {namespace or '/'}, domain {domain}, at {rate:g} Hz",
            err=True,
        )
        raise typer.Exit(
            run_ros2_arm(simulator, ros_connect, namespace=namespace, domain=domain, controller=controller)
        )

    try:
        cred, tls = login(settings, "robot")
    except CredentialsError as exc:
        _fail(str(exc), 2)
    # One stop event from here to the end: SIGINT / SIGTERM set the simulator's own, so a signal
    # between joining the fabric and the loop's start is not lost (docs/simulator.md, "Stopping").
    stop = stop_on_signal(simulator._stop)
    try:
        # a router that is not there yet is waited for; one that refuses us is an error
        session = open_session(
            settings.zenoh_connect,
            user=cred.user if cred else None,
            password=cred.password if cred else None,
            tls=tls,
            wait=True,
            stop=stop,
            source=cred.source if cred else "",
        )
    except FabricAuthError as exc:
        _fail(str(exc), 1)
    except Exception as exc:
        _fail(
            f"cannot open a zenoh session to {settings.zenoh_connect}: {str(exc).splitlines()[0] if str(exc) else exc}",
            1,
        )
    if session is None:  # stopped while waiting for the router
        return
    try:
        taken = sorted(set(rids) & alive_robot_ids(session))
        if taken:
            more = f" (and {len(taken) - 1} more)" if len(taken) > 1 else ""
            _fail(f"robot id {taken[0]!r}{more} is already on the fabric (another sim runs it); choose another --id", 2)
        simulator.session = session
        names = rids[0] if count == 1 else f"{rids[0]} ... {rids[-1]}"
        typer.echo(
            f"robot {names} ({model.name}, {model.n_joints} joints) on {settings.zenoh_connect} at {rate:g} Hz",
            err=True,
        )
        if realtime_priority:  # the loop runs in this thread
            from server.realtime import set_realtime_priority

            set_realtime_priority(realtime_priority)
        simulator.run()
    finally:
        from server.process_setup import close_session_bounded

        close_session_bounded(session)  # never blocks a stop for zenoh's 10 s (docs/simulator.md)


def alive_robot_ids(session, timeout: float = 2.0) -> set[str]:
    """Ids of the robots whose liveliness token is on the fabric now."""
    from server.wire import keys

    ids = set()
    for reply in session.liveliness().get(keys.ALIVE_ROBOTS, timeout=timeout):
        if reply.ok is not None:
            rid = keys.robot_id_of(str(reply.ok.key_expr))
            if rid is not None:
                ids.add(rid)
    return ids


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("sim")(sim)


if __name__ == "__main__":  # pragma: no cover - `python -m robot_sim.commands sim ...`
    _app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

    @_app.callback()
    def _group() -> None:
        """The robot simulator alone (same command as ``dmp-coach sim``)."""

    register(_app)
    _app()
