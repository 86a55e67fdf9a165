"""Command-line commands of this subsystem (registered by ``server.cli``): ``dmp-coach ros2``."""

from __future__ import annotations

import os
import re
import signal
import threading
from pathlib import Path
from typing import Optional

import typer

from server.process_setup import fabric_login, setup_logging, zenoh_options
from server.wire.robot_io import parse_joint_names

_Z = zenoh_options("robot")
#: rmw_zenoh's router (``ros2 run rmw_zenoh_cpp rmw_zenohd``) listens here by default.
ROS_ROUTER = "tcp/127.0.0.1:7447"
#: ROS 2 domain ids (``ROS_DOMAIN_ID``).
MAX_DOMAIN = 232


def _fail(message: str, code: int) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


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
        _fail(str(exc), 1)
    except Exception as exc:
        _fail(f"cannot open a zenoh session to {what} at {connect}: {str(exc).splitlines()[0] if str(exc) else exc}", 1)


def _robot_taken(session, robot_id: str) -> bool:
    from server.wire import keys

    return any(r.ok is not None for r in session.liveliness().get(keys.alive_robot(robot_id), timeout=2.0))


def ros2(
    robot_id: str = typer.Option(..., "--robot-id", help="robot id on the coach fabric ([A-Za-z0-9_-])"),
    ros_connect: str = typer.Option(ROS_ROUTER, "--ros-connect", help="the ROS 2 zenoh router (rmw_zenohd)"),
    data_dir: Optional[Path] = typer.Option(
        None,
        "--data-dir",
        help="the stack's data dir: the 'robot' credentials, and where a robot_description is written [DMP_COACH_DATA_DIR]",
    ),
    connect: Optional[str] = typer.Option(
        None, "--connect", help="the coach fabric's router [DMP_COACH_ZENOH_CONNECT, tcp/127.0.0.1:7447]"
    ),
    domain: Optional[int] = typer.Option(None, "--domain", help="ROS 2 domain id [ROS_DOMAIN_ID, 0]"),
    namespace: str = typer.Option("", "--namespace", help="the robot's ROS 2 namespace, e.g. /arm"),
    joint_states: str = typer.Option(
        "joint_states", "--joint-states", help="JointState topic, relative to the namespace (or absolute)"
    ),
    controller: str = typer.Option(
        "forward_position_controller",
        "--controller",
        help="forward_command_controller whose ~/commands take the positions",
    ),
    urdf: Optional[Path] = typer.Option(
        None, "--urdf", help="URDF file of the robot (default: the <namespace>/robot_description topic)"
    ),
    ee_frame: Optional[str] = typer.Option(
        None, "--ee-frame", help="end-effector frame (default: the URDF's last link)"
    ),
    joints: Optional[str] = typer.Option(
        None,
        "--joints",
        help="the joints coaching moves, comma-separated names (announced in the robot's info; a session holds the others where they are, e.g. a gripper's fingers); default: all",
    ),
    state_timeout: float = typer.Option(
        0.25,
        "--state-timeout",
        help="seconds without a valid joint state after which the robot leaves the fabric and its session waits (0.005-60; commands stop at once)",
    ),
    description_timeout: float = typer.Option(
        60.0, "--description-timeout", help="seconds to wait for robot_description"
    ),
    zenoh_user: Optional[str] = typer.Option(None, "--zenoh-user", help=_Z["user"]),
    zenoh_password: Optional[str] = typer.Option(None, "--zenoh-password", help=_Z["password"]),
    zenoh_password_file: Optional[Path] = typer.Option(None, "--zenoh-password-file", help=_Z["password_file"]),
    log_level: str = typer.Option("INFO", "--log-level", help="DEBUG, INFO, WARNING, ERROR"),
) -> None:
    """Drive a ROS 2 (ros2_control) arm over rmw_zenoh: it joins the coach fabric as a robot."""
    setup_logging(log_level)
    from server.models.robots import RobotError, load_robot
    from server.ros2.driver import Ros2Driver, topic_name
    from server.ros2.link import LinkStats
    from server.ros2.model import wait_for_description
    from server.settings import get_settings
    from server.wire import keys
    from server.wire.fabric import stop_on_signal

    settings = get_settings(
        zenoh_connect=connect,
        data_dir=data_dir,
        zenoh_user=zenoh_user,
        zenoh_password=zenoh_password,
        zenoh_password_file=zenoh_password_file,
    )
    try:
        keys.check_id(robot_id)
        ros_domain = resolve_domain(domain)
        for topic in ("robot_description", joint_states, f"{controller.strip('/')}/commands"):
            topic_name(namespace, topic)  # a name that is not a valid ROS name: one line, exit 2
    except ValueError as exc:
        _fail(str(exc), 2)
    if not 0.005 <= state_timeout <= 60.0:
        _fail(f"--state-timeout must be within [0.005, 60] s, got {state_timeout}", 2)
    model = None
    if urdf is not None:
        try:
            model = load_robot(f"urdf:{urdf}", ee_frame=ee_frame)
        except RobotError as exc:
            _fail(str(exc), 2)
    cred, tls = fabric_login(settings, "robot")
    stop = stop_on_signal()
    from server.rmw_zenoh.node import Ros2Node

    ros_session = _open(ros_connect, "the ROS 2 router", stop)
    if ros_session is None:
        return
    coach = node = None
    try:
        node = Ros2Node(ros_session, node_name(robot_id), namespace=namespace, domain=ros_domain)
        description = str(Path(urdf).resolve()) if urdf is not None else topic_name(namespace, "robot_description")
        stats = LinkStats(robot_id)
        if model is None:
            typer.echo(f"waiting for {description} on {ros_connect} (domain {ros_domain})", err=True)
            model = wait_for_description(
                node, description, stats, settings.data_dir, robot_id, ee_frame, description_timeout, stop
            )
            if model is None:
                if stop.is_set():
                    return
                _fail(
                    f"no usable robot_description on {description} within {description_timeout:g} s "
                    f"(dropped: {sum(stats.dropped.values())}); give --urdf FILE",
                    1,
                )
        login = dict(
            user=cred.user if cred else None,
            password=cred.password if cred else None,
            tls=tls,
            source=cred.source if cred else "",
        )
        coach = _open(settings.zenoh_connect, "the coach fabric", stop, **login)
        if coach is None:
            return
        if _robot_taken(coach, robot_id):
            _fail(f"robot id {robot_id!r} is already on the fabric; choose another --robot-id", 2)
        try:
            driver = Ros2Driver(
                model,
                robot_id,
                coach,
                node,
                namespace=namespace,
                joint_states=joint_states,
                controller=controller,
                description=description,
                domain=ros_domain,
                state_timeout=state_timeout,
                active_joints=parse_joint_names(joints),
            )
        except ValueError as exc:
            _fail(str(exc), 2)
        driver.stats.dropped.update({k: v for k, v in stats.dropped.items() if v})
        threading.Thread(target=lambda: (stop.wait(), driver.stop()), daemon=True).start()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: (stop.set(), driver.stop()))
        typer.echo(
            f"robot {robot_id} ({model.name}, {model.n_joints} joints): {driver.joint_states_topic} -> "
            f"{driver.commands_topic} on {ros_connect}, coach fabric {settings.zenoh_connect}",
            err=True,
        )
        driver.run()
    finally:
        for closing in (node, coach, ros_session):  # the node's tokens go before its session
            if closing is None:
                continue
            try:
                closing.close()
            except Exception:
                pass


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.command("ros2")(ros2)
