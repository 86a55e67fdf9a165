"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach ros2``."""

from __future__ import annotations

import os
import re
import signal
import threading
from pathlib import Path
from typing import Annotated, Optional

import typer

from server.process_setup import (
    JointsOption,
    LogLevelOption,
    connect_option,
    data_dir_option,
    fabric_login,
    fail,
    setup_logging,
    zenoh_credential_options,
)
from server.wire.robot_io import parse_joint_names

#: rmw_zenoh's router (``ros2 run rmw_zenoh_cpp rmw_zenohd``) listens here by default.
ROS_ROUTER = "tcp/127.0.0.1:7447"
#: ROS 2 domain ids (``ROS_DOMAIN_ID``).
MAX_DOMAIN = 232


def resolve_domain(domain: int | None) -> int:
    """``--domain``, else ``ROS_DOMAIN_ID``, else 0 (``ValueError`` outside 0..232)."""
    if domain is None:
        text = os.environ.get("ROS_DOMAIN_ID", "").strip()
        try:
            domain = int(text) if text else 0
        except ValueError:
            raise ValueError(f"ROS_DOMAIN_ID must be an integer, got {text!r}") from None
    if not 0 <= domain <= MAX_DOMAIN:
        raise ValueError(f"the ROS 2 domain must be within [0, {MAX_DOMAIN}], got {domain}")
    return domain


def node_name(robot_id: str) -> str:
    """The driver's ROS 2 node name (letters, digits and underscores only)."""
    return "dmp_coach_" + re.sub(r"[^A-Za-z0-9_]", "_", robot_id)


def _open(connect: str, what: str, stop, **login):
    from server.wire.fabric import FabricAuthError, open_session

    try:
        return open_session(connect, wait=True, stop=stop, **login)
    except FabricAuthError as exc:
        fail(str(exc), 1)
    except Exception as exc:
        fail(f"cannot open a zenoh session to {what} at {connect}: {str(exc).splitlines()[0] if str(exc) else exc}", 1)


def _robot_taken(session, robot_id: str) -> bool:
    from server.wire import keys

    return any(r.ok is not None for r in session.liveliness().get(keys.alive_robot(robot_id), timeout=2.0))


RobotIdOption = Annotated[str, typer.Option("--robot-id", help="robot id on the coach fabric ([A-Za-z0-9_-])")]
RosConnectOption = Annotated[str, typer.Option("--ros-connect", help="the ROS 2 zenoh router (rmw_zenohd)")]
DataDirOption = data_dir_option(
    "the stack's data dir: the 'robot' credentials, and where a robot_description is written [DMP_COACH_DATA_DIR]"
)
ConnectOption = connect_option("the coach fabric's router [DMP_COACH_ZENOH_CONNECT, tcp/127.0.0.1:7447]")
DomainOption = Annotated[Optional[int], typer.Option("--domain", help="ROS 2 domain id [ROS_DOMAIN_ID, 0]")]
NamespaceOption = Annotated[str, typer.Option("--namespace", help="the robot's ROS 2 namespace, e.g. /arm")]
JointStatesOption = Annotated[
    str, typer.Option("--joint-states", help="JointState topic, relative to the namespace (or absolute)")
]
ControllerOption = Annotated[
    str, typer.Option("--controller", help="forward_command_controller whose ~/commands take the positions")
]
UrdfOption = Annotated[
    Optional[Path],
    typer.Option("--urdf", help="URDF file of the robot (default: the <namespace>/robot_description topic)"),
]
EeFrameOption = Annotated[
    Optional[str], typer.Option("--ee-frame", help="end-effector frame (default: the URDF's last link)")
]
StateTimeoutOption = Annotated[
    float,
    typer.Option(
        "--state-timeout",
        help="seconds without a valid joint state after which the robot leaves the fabric and its session waits (0.005-60; commands stop at once)",
    ),
]
DescriptionTimeoutOption = Annotated[
    float, typer.Option("--description-timeout", help="seconds to wait for robot_description")
]
ZenohUserOption, ZenohPasswordOption, ZenohPasswordFileOption = zenoh_credential_options("robot")


def ros2(
    robot_id: RobotIdOption,
    ros_connect: RosConnectOption = ROS_ROUTER,
    data_dir: DataDirOption = None,
    connect: ConnectOption = None,
    domain: DomainOption = None,
    namespace: NamespaceOption = "",
    joint_states: JointStatesOption = "joint_states",
    controller: ControllerOption = "forward_position_controller",
    urdf: UrdfOption = None,
    ee_frame: EeFrameOption = None,
    joints: JointsOption = None,
    state_timeout: StateTimeoutOption = 0.25,
    description_timeout: DescriptionTimeoutOption = 60.0,
    zenoh_user: ZenohUserOption = None,
    zenoh_password: ZenohPasswordOption = None,
    zenoh_password_file: ZenohPasswordFileOption = None,
    log_level: LogLevelOption = "INFO",
) -> None:
    """Drive a ROS 2 (ros2_control) arm over rmw_zenoh: it joins the coach fabric as a robot."""
    setup_logging(log_level)
    from server.ros2.link import LinkStats
    from server.rmw_zenoh.node import Ros2Node
    from server.settings import get_settings
    from server.wire.fabric import stop_on_signal

    settings = get_settings(
        zenoh_connect=connect,
        data_dir=data_dir,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
    )
    options = _driver_options(robot_id, domain, namespace, joint_states, controller, state_timeout, urdf, joints)
    model = _load_urdf(urdf, ee_frame)
    cred, tls = fabric_login(settings, "robot")
    stop = stop_on_signal()
    ros_session = _open(ros_connect, "the ROS 2 router", stop)
    if ros_session is None:
        return
    coach = node = None
    try:
        node = Ros2Node(ros_session, node_name(robot_id), namespace=namespace, domain=options["domain"])
        stats = LinkStats(robot_id)
        if model is None:
            model = _wait_for_model(
                node, options, ros_connect, stats, settings, robot_id, ee_frame, description_timeout, stop
            )
            if model is None:  # stopped while waiting
                return
        coach = _open(settings.zenoh_connect, "the coach fabric", stop, **_login(cred, tls))
        if coach is None:
            return
        if _robot_taken(coach, robot_id):
            fail(f"robot id {robot_id!r} is already on the fabric; choose another --robot-id", 2)
        driver = _new_driver(model, robot_id, coach, node, options)
        _run(driver, stats, stop, f"on {ros_connect}, coach fabric {settings.zenoh_connect}")
    finally:
        _close(node, coach, ros_session)  # the node's tokens go before its session


def _driver_options(robot_id, domain, namespace, joint_states, controller, state_timeout, urdf, joints) -> dict:
    """``Ros2Driver``'s keyword arguments of the command's; a bad one is one line and exit 2,
    before anything connects."""
    from server.ros2.driver import topic_name
    from server.wire import keys

    try:
        keys.check_id(robot_id)
        ros_domain = resolve_domain(domain)
        for topic in ("robot_description", joint_states, f"{controller.strip('/')}/commands"):
            topic_name(namespace, topic)  # a name that is not a valid ROS name: one line, exit 2
    except ValueError as exc:
        fail(str(exc), 2)
    if not 0.005 <= state_timeout <= 60.0:
        fail(f"--state-timeout must be within [0.005, 60] s, got {state_timeout}", 2)
    return dict(
        namespace=namespace,
        joint_states=joint_states,
        controller=controller,
        description=str(Path(urdf).resolve()) if urdf is not None else topic_name(namespace, "robot_description"),
        domain=ros_domain,
        state_timeout=state_timeout,
        active_joints=parse_joint_names(joints),
    )


def _load_urdf(urdf: Path | None, ee_frame: str | None):
    """The model of ``--urdf`` (one line and exit 2 if it is not usable), None without it."""
    from server.models.robots import RobotError, load_robot

    if urdf is None:
        return None
    try:
        return load_robot(f"urdf:{urdf}", ee_frame=ee_frame)
    except RobotError as exc:
        fail(str(exc), 2)


def _wait_for_model(node, options: dict, ros_connect: str, stats, settings, robot_id, ee_frame, timeout: float, stop):
    """The model of the robot_description topic (``options["description"]``); None when ``stop``
    was set first, one line and exit 1 when none came within ``timeout`` seconds."""
    from server.ros2.model import wait_for_description

    description = options["description"]
    typer.echo(f"waiting for {description} on {ros_connect} (domain {options['domain']})", err=True)
    model = wait_for_description(node, description, stats, settings.data_dir, robot_id, ee_frame, timeout, stop)
    if model is None and not stop.is_set():
        fail(
            f"no usable robot_description on {description} within {timeout:g} s "
            f"(dropped: {sum(stats.dropped.values())}); give --urdf FILE",
            1,
        )
    return model


def _login(cred, tls) -> dict:
    """``open_session``'s keyword arguments of a fabric login (``fabric_login``'s result)."""
    return dict(
        user=cred.user if cred else None,
        password=cred.password if cred else None,
        tls=tls,
        source=cred.source if cred else "",
    )


def _new_driver(model, robot_id: str, coach, node, options: dict):
    """The ``Ros2Driver`` of the robot; one line and exit 2 when the model refuses an option
    (e.g. ``--joints`` that it has not)."""
    from server.ros2.driver import Ros2Driver

    try:
        return Ros2Driver(model, robot_id, coach, node, **options)
    except ValueError as exc:
        fail(str(exc), 2)


def _run(driver, stats, stop, where: str) -> None:
    """Run ``driver`` until ``stop`` (or SIGINT / SIGTERM) is set; ``stats``: the drops of the
    wait for the description, counted on by the driver's."""
    driver.stats.dropped.update({k: v for k, v in stats.dropped.items() if v})
    threading.Thread(target=lambda: (stop.wait(), driver.stop()), daemon=True).start()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: (stop.set(), driver.stop()))
    model = driver.robot
    typer.echo(
        f"robot {driver.robot_id} ({model.name}, {model.n_joints} joints): {driver.joint_states_topic} -> "
        f"{driver.commands_topic} {where}",
        err=True,
    )
    driver.run()


def _close(*closing) -> None:
    """Close each of ``closing`` that was opened (not None), in this order, whatever fails."""
    for each in closing:
        if each is None:
            continue
        try:
            each.close()
        except Exception:
            pass


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("ros2")(ros2)
