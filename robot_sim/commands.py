"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach sim``."""

from __future__ import annotations

import os
import re
from typing import Annotated, Optional

import typer

from server.process_setup import (
    JointsOption,
    LogLevelOption,
    close_session_bounded,
    connect_option,
    data_dir_option,
    endpoints_of_data_dir,
    fail,
    setup_logging,
    zenoh_credential_options,
)


def _parse_q0(text: str | None, n: int) -> list[float] | None:
    """The numbers of ``--q0`` (their count and finiteness are checked by ``RobotSimulator``)."""
    if text is None:
        return None
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"--q0 must be {n} numbers separated by commas, got {text!r}") from None


RobotOption = Annotated[
    str, typer.Option("--robot", help="robot model: planar3, talos_left_arm, or urdf:<path>#<frame>")
]
RobotIdOption = Annotated[
    Optional[str],
    typer.Option(
        "--id",
        help="robot id on the fabric ([A-Za-z0-9_-], default: the model name); with --count N the robots are <id>-1 ... <id>-N",
    ),
]
CountOption = Annotated[
    int, typer.Option("--count", help="robots of this model in this process, 1-100 (stepped together)")
]
ConnectOption = connect_option(
    "zenoh endpoint(s), comma-separated [DMP_COACH_ZENOH_CONNECT; else those of DATA_DIR/fabric-client.json5 if it exists; else tcp/127.0.0.1:7447]"
)
UrdfOption = Annotated[
    Optional[str], typer.Option("--urdf", help="URDF file (any fixed-base robot; --robot is then a label)")
]
EeFrameOption = Annotated[Optional[str], typer.Option("--ee-frame", help="end-effector frame (default: the model's)")]
RateOption = Annotated[float, typer.Option("--rate", help="state rate and simulation frequency, 1-2000 Hz")]
Q0Option = Annotated[
    Optional[str],
    typer.Option(
        "--q0", help="initial joint positions, comma-separated (default: first sample of the default demonstration)"
    ),
]
DataDirOption = data_dir_option(
    "the stack's data dir (of dmp-coach up): the robots take its 'robot' credentials [DMP_COACH_DATA_DIR]"
)
ZenohUserOption, ZenohPasswordOption, ZenohPasswordFileOption = zenoh_credential_options("robot")
RealtimePriorityOption = Annotated[
    int,
    typer.Option(
        "--realtime-priority",
        min=0,
        max=99,
        help="SCHED_FIFO priority of the simulation loop if allowed (root / CAP_SYS_NICE); 0 = normal, the default: a simulated robot must not take the CPU from the service that commands it (docs/architecture.md)",
    ),
]
Ros2Option = Annotated[
    bool,
    typer.Option(
        "--ros2",
        help="be a ros2_control arm on a ROS 2 zenoh router instead of a robot of the coach fabric (joint_states, <controller>/commands, robot_description; docs/ros2.md); connect it with `dmp-coach ros2`",
    ),
]
RosConnectOption = Annotated[
    str, typer.Option("--ros-connect", help="with --ros2: the ROS 2 zenoh router (rmw_zenohd)")
]
NamespaceOption = Annotated[str, typer.Option("--namespace", help="with --ros2: the arm's ROS 2 namespace")]
DomainOption = Annotated[int, typer.Option("--domain", min=0, max=232, help="with --ros2: ROS 2 domain id")]
ControllerOption = Annotated[
    str, typer.Option("--controller", help="with --ros2: the forward_command_controller's name")
]
ReplayOption = Annotated[
    Optional[str],
    typer.Option(
        "--replay",
        help="while no service commands it, follow this joint trajectory in a loop, as a hand moving the arm would: a CSV / NPZ demonstration file, or 'default' (the robot's default movement); for recording demonstrations",
    ),
]


def sim(
    robot: RobotOption = "planar3",
    robot_id: RobotIdOption = None,
    count: CountOption = 1,
    connect: ConnectOption = None,
    urdf: UrdfOption = None,
    ee_frame: EeFrameOption = None,
    rate: RateOption = 500.0,
    q0: Q0Option = None,
    data_dir: DataDirOption = None,
    zenoh_user: ZenohUserOption = None,
    zenoh_password: ZenohPasswordOption = None,
    zenoh_password_file: ZenohPasswordFileOption = None,
    realtime_priority: RealtimePriorityOption = 0,
    joints: JointsOption = None,
    ros2: Ros2Option = False,
    ros_connect: RosConnectOption = "tcp/127.0.0.1:7447",
    namespace: NamespaceOption = "",
    domain: DomainOption = 0,
    controller: ControllerOption = "forward_position_controller",
    replay: ReplayOption = None,
    log_level: LogLevelOption = "INFO",
) -> None:
    """Run simulated robots (one, or --count of one model): each follows its joint commands within its limits and publishes its joint states."""
    setup_logging(log_level)
    settings = _settings(connect, data_dir, zenoh_user, zenoh_password, zenoh_password_file)
    simulator = _build(robot, robot_id, count, urdf, ee_frame, rate, q0, joints, replay)
    if ros2:  # a ROS 2 arm: no coach fabric (its driver joins it)
        if count != 1:
            fail("--ros2 runs one robot (--count 1); start one per namespace", 2)
        raise typer.Exit(_run_ros2_arm(simulator, ros_connect, namespace, domain, controller))
    session = _join(settings, simulator)
    if session is None:  # stopped while waiting for the router
        return
    try:
        _run_on_fabric(simulator, session, settings.zenoh_connect, realtime_priority)
    finally:
        close_session_bounded(session)  # never blocks a stop for zenoh's 10 s (docs/simulator.md)


def _settings(connect, data_dir, zenoh_user, zenoh_password, zenoh_password_file):
    """The settings of ``sim``: ``--connect``, else the router of the stack's data dir."""
    from server.settings import get_settings

    if connect is None and not os.environ.get("DMP_COACH_ZENOH_CONNECT"):
        # a stack's data dir knows its router's port (up writes it in fabric-client.json5)
        connect = endpoints_of_data_dir(data_dir or os.environ.get("DMP_COACH_DATA_DIR") or None)
    return get_settings(
        zenoh_connect=connect,
        data_dir=data_dir,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
    )


def _build(robot, robot_id, count, urdf, ee_frame, rate, q0, joints, replay):
    """The ``RobotSimulator`` of the arguments, not connected yet; a bad one is one line, exit 2.

    The simulator checks --count, --q0 and --rate itself; it is built before connecting so a
    bad argument is reported at once, whether or not the router is reachable.
    """
    from robot_sim.replay import Replay
    from robot_sim.sim import RobotSimulator
    from server.models.robots import RobotError, load_robot
    from server.wire.keys import robot_ids
    from server.wire.robot_io import parse_joint_names

    try:
        model = load_robot(robot, urdf=urdf, ee_frame=ee_frame)
    except RobotError as exc:
        fail(str(exc), 2)
    base = robot_id if robot_id is not None else re.sub(r"[^A-Za-z0-9_-]", "_", robot)[:64]
    try:
        rids = robot_ids(base, count)
        active = parse_joint_names(joints)
        played = Replay.load(replay, model) if replay else None
        start = _parse_q0(q0, model.n_joints)
        if start is None and played is not None:  # where the replay starts (and no second default movement)
            start = played.positions[0]
        return RobotSimulator(model, rids, None, rate=rate, q0=start, active_joints=active, replay=played)
    except ValueError as exc:
        fail(str(exc), 2)


def _run_ros2_arm(simulator, ros_connect: str, namespace: str, domain: int, controller: str) -> int:
    """``sim --ros2``: the simulator as a ros2_control arm on ``ros_connect``; its exit code."""
    from robot_sim.ros2_arm import run_ros2_arm

    model = simulator.robot
    typer.echo(
        f"ROS 2 arm {simulator.robot_ids[0]} ({model.name}, {model.n_joints} joints) on {ros_connect}, "
        f"namespace {namespace or '/'}, domain {domain}, at {simulator.rate:g} Hz",
        err=True,
    )
    return run_ros2_arm(simulator, ros_connect, namespace=namespace, domain=domain, controller=controller)


def _join(settings, simulator):
    """A zenoh session on the coach fabric as the 'robot' user, or None when stopped first.

    One stop event from here to the end: SIGINT / SIGTERM set the simulator's own, so a signal
    between joining the fabric and the loop's start is not lost (docs/simulator.md, "Stopping").
    A router that is not there yet is waited for; one that refuses us is an error (exit 1).
    """
    from server.wire.credentials import CredentialsError, login
    from server.wire.fabric import FabricAuthError, open_session, stop_on_signal

    try:
        cred, tls = login(settings, "robot")
    except CredentialsError as exc:
        fail(str(exc), 2)
    stop = stop_on_signal(simulator._stop)
    try:
        return open_session(
            settings.zenoh_connect,
            user=cred.user if cred else None,
            password=cred.password if cred else None,
            tls=tls,
            wait=True,
            stop=stop,
            source=cred.source if cred else "",
        )
    except FabricAuthError as exc:
        fail(str(exc), 1)
    except Exception as exc:
        fail(
            f"cannot open a zenoh session to {settings.zenoh_connect}: {str(exc).splitlines()[0] if str(exc) else exc}",
            1,
        )


def _run_on_fabric(simulator, session, connect: str, realtime_priority: int) -> None:
    """Run the simulator's loop on ``session`` until stopped, unless one of its ids is taken."""
    rids, model = simulator.robot_ids, simulator.robot
    taken = sorted(set(rids) & alive_robot_ids(session))
    if taken:
        more = f" (and {len(taken) - 1} more)" if len(taken) > 1 else ""
        fail(f"robot id {taken[0]!r}{more} is already on the fabric (another sim runs it); choose another --id", 2)
    simulator.session = session
    names = rids[0] if len(rids) == 1 else f"{rids[0]} ... {rids[-1]}"
    typer.echo(f"robot {names} ({model.name}, {model.n_joints} joints) on {connect} at {simulator.rate:g} Hz", err=True)
    if realtime_priority:  # the loop runs in this thread
        from server.realtime import set_realtime_priority

        set_realtime_priority(realtime_priority)
    simulator.run()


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
