"""The simulator as a ros2_control arm on rmw_zenoh (``dmp-coach sim --ros2``).

One simulated robot (``robot_sim.sim.RobotSimulator``: the same tracking model, limits, hold
and braking) seen from ROS 2 as a ros2_control arm with

- joint_state_broadcaster: ``sensor_msgs/msg/JointState`` on ``<ns>/joint_states`` at the
  simulation rate (names, positions, velocities of the model's joints);
- forward_command_controller: ``std_msgs/msg/Float64MultiArray`` on
  ``<ns>/<controller>/commands``, one position per joint in the model's order (the newest of a
  tick is followed, as a forward controller does; a wrong length or a non-finite value is
  dropped and counted);
- robot_state_publisher: ``std_msgs/msg/String`` on ``<ns>/robot_description``, transient
  local: the URDF file of a ``urdf:`` robot, or a URDF written from the model (``urdf_text``),
  so a driver builds the same kinematics.

It is a ROS 2 node (``server.rmw_zenoh.node.Ros2Node``) on a ROS 2 zenoh router; it does not
join the coach fabric (``dmp-coach ros2`` does that for it, as for a real arm).
"""

from __future__ import annotations

import logging
import threading
import time
from xml.sax.saxutils import quoteattr

import numpy as np
import orjson
import pinocchio as pin

from robot_sim.sim import RobotSimulator
from server.rmw_zenoh.node import undeclare

log = logging.getLogger(__name__)

DEFAULT_CONTROLLER = "forward_position_controller"
#: Why the arm dropped a command (``Ros2Arm.dropped``).
ARM_DROP_CAUSES = ("cdr", "length", "non_finite", "attachment")

_AXES = {"X": "1 0 0", "Y": "0 1 0", "Z": "0 0 1"}


def _vec(v) -> str:
    return " ".join(repr(float(c)) for c in v)


def _joint_type_axis(joint) -> tuple[str, str]:
    """``("revolute" | "prismatic", "x y z")`` of a 1-DOF Pinocchio joint."""
    short = joint.shortname()  # JointModelRZ, JointModelPX, JointModelRevoluteUnaligned, ...
    kind = "prismatic" if short.startswith("JointModelP") else "revolute"
    if short.endswith("Unaligned"):
        return kind, _vec(joint.extract().axis)
    letter = short[-1]
    if short in (f"JointModelR{letter}", f"JointModelP{letter}") and letter in _AXES:
        return kind, _AXES[letter]
    raise ValueError(f"joint type {short} cannot be written as a URDF joint")


def _origin(placement) -> str:
    return f'<origin xyz="{_vec(placement.translation)}" rpy="{_vec(pin.rpy.matrixToRpy(placement.rotation))}"/>'


def urdf_text(robot) -> str:
    """The robot as a URDF document: its file for a ``urdf:`` robot, otherwise written from the
    Pinocchio model (each joint with its placement, axis and limits, then the end-effector frame
    as a fixed link, the last body), so the model parsed back has the same joints, limits and
    forward kinematics."""
    if robot.name.startswith("urdf:"):
        path = robot.name[len("urdf:") :].rsplit("#", 1)[0]
        with open(path, encoding="utf-8") as fh:
            return fh.read()
    model = robot.model
    links = {0: "base_link"}
    lines = [f"<robot name={quoteattr(robot.name.partition('#')[0])}>", '  <link name="base_link"/>']
    for j in range(1, model.njoints):
        name = str(model.names[j])
        links[j] = f"{name}_link"
        kind, axis = _joint_type_axis(model.joints[j])
        iq = model.joints[j].idx_q
        lines += [
            f'  <link name="{links[j]}"/>',
            f'  <joint name={quoteattr(name)} type="{kind}">',
            f'    <parent link="{links[model.parents[j]]}"/><child link="{links[j]}"/>',
            f"    {_origin(model.jointPlacements[j])}",
            f'    <axis xyz="{axis}"/>',
            f'    <limit lower="{float(model.lowerPositionLimit[iq])!r}" upper="{float(model.upperPositionLimit[iq])!r}" '
            f'velocity="{float(model.velocityLimit[iq])!r}" effort="{float(model.effortLimit[iq])!r}"/>',
            "  </joint>",
        ]
    frame = model.frames[robot.ee_frame_id]
    lines += [
        f"  <link name={quoteattr(robot.ee_frame)}/>",
        f'  <joint name={quoteattr(robot.ee_frame + "_fixed")} type="fixed">',
        f'    <parent link="{links[frame.parentJoint]}"/><child link={quoteattr(robot.ee_frame)}/>',
        f"    {_origin(frame.placement)}",
        "  </joint>",
        "</robot>",
    ]
    return "\n".join(lines) + "\n"


class Ros2Arm:
    """One simulated robot as a ros2_control arm (see the module docstring).

    Parameters
    ----------
    simulator : robot_sim.sim.RobotSimulator
        One robot, no coach session (``session=None``); its loop is run here.
    node : server.rmw_zenoh.node.Ros2Node
        The node on the ROS 2 router (None: no ROS 2, for tests of the arm alone).
    namespace, controller : str
        Topics ``<namespace>/joint_states``, ``<namespace>/<controller>/commands``,
        ``<namespace>/robot_description``.
    """

    def __init__(self, simulator: RobotSimulator, node, *, namespace: str = "", controller: str = DEFAULT_CONTROLLER):
        if simulator.count != 1:
            raise ValueError("a ROS 2 arm is one robot (--count 1)")
        self.sim, self.node = simulator, node
        ns = namespace.strip("/")
        self.prefix = f"/{ns}" if ns else ""
        self.joint_states_topic = f"{self.prefix}/joint_states"
        self.commands_topic = f"{self.prefix}/{controller.strip('/')}/commands"
        self.description_topic = f"{self.prefix}/robot_description"
        self.names = list(simulator.robot.joint_names)
        self.dropped = dict.fromkeys(ARM_DROP_CAUSES, 0)
        self.accepted = 0
        self._latest = None  # the newest command's payload (set by zenoh's thread, read by the loop)
        self._pub = self._sub = self._description = None
        self._stop = threading.Event()

    def _on_command(self, payload, attachment, error) -> None:  # zenoh's thread: keep the newest
        if error is not None:
            self.dropped["attachment"] += 1
            return
        self._latest = payload

    def take_command(self, now: float) -> bool:
        """Follow the newest command received since the last tick (if valid)."""
        from server.rmw_zenoh.messages import CdrError, decode_float64_multi_array

        payload, self._latest = self._latest, None
        if payload is None:
            return False
        try:
            q = decode_float64_multi_array(payload)
        except CdrError:
            self.dropped["cdr"] += 1
            return False
        if q.shape != (len(self.names),):
            self.dropped["length"] += 1
            return False
        if not np.all(np.isfinite(q)):
            self.dropped["non_finite"] += 1
            return False
        self.accepted += 1
        # the simulator's own command check and hold logic, with zero feed-forward velocity
        command = orjson.dumps(
            {"v": 1, "seq": self.accepted, "t": max(0.0, now - self.sim.t0), "q": q.tolist(), "qd": [0.0] * len(q)}
        )
        return self.sim.on_command(command, 0, now)

    def tick(self, k: int, deadline: float) -> None:
        from server.rmw_zenoh.messages import JointState, encode_joint_state

        now = self.sim._clock()
        self.take_command(now)
        self.sim.step(now)
        if self._pub is not None:
            msg = JointState(time.time_ns(), "", self.names, self.sim.q[0].copy(), self.sim.qd[0].copy())
            try:
                self._pub.put(encode_joint_state(msg))
            except Exception as exc:  # a closed session during shutdown
                log.debug("publishing joint states failed: %s", exc)

    def declare(self) -> None:
        from server.rmw_zenoh.graph import COMMAND_QOS, LATCHED_QOS, SENSOR_QOS
        from server.rmw_zenoh.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE, STRING, encode_string

        if self.node is None:
            return
        self._description = self.node.publisher(self.description_topic, STRING, LATCHED_QOS)
        self._description.put(encode_string(urdf_text(self.sim.robot)))
        self._pub = self.node.publisher(self.joint_states_topic, JOINT_STATE, SENSOR_QOS)
        self._sub = self.node.subscription(self.commands_topic, FLOAT64_MULTI_ARRAY, COMMAND_QOS, self._on_command)
        log.info(
            "ROS 2 arm %s (%s, %d joints): %s, %s, %s at %.0f Hz",
            self.sim.robot_ids[0],
            self.sim.robot.name,
            len(self.names),
            self.joint_states_topic,
            self.commands_topic,
            self.description_topic,
            self.sim.rate,
        )

    def stop(self) -> None:
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Simulate and publish until ``stop()`` (or ``duration`` seconds)."""
        from server.realtime import DeadlineLoop

        self.declare()
        loop = DeadlineLoop(self.sim.period, self.tick, name=f"ros2 arm {self.sim.robot_ids[0]}")
        try:
            loop.run(self._stop, duration)
        finally:
            self.close()

    def close(self) -> None:
        undeclare(self._sub, self._pub, self._description)
        self._sub = self._pub = self._description = None
        log.info(
            "ROS 2 arm stopped: %d commands followed, dropped %s",
            self.accepted,
            {k: v for k, v in self.dropped.items() if v},
        )


def run_ros2_arm(
    simulator: RobotSimulator, ros_connect: str, *, namespace: str, domain: int, controller: str = DEFAULT_CONTROLLER
) -> int:
    """``sim --ros2``: run ``simulator`` as a ROS 2 arm on the router at ``ros_connect`` until
    SIGINT / SIGTERM; returns the exit code (1: the router refused or is unreachable)."""
    import re
    import signal

    from server.rmw_zenoh.node import Ros2Node
    from server.wire.fabric import stop_on_signal

    stop = stop_on_signal()
    try:
        session = open_ros_session(ros_connect, stop)
    except Exception as exc:
        print(
            f"error: cannot open a zenoh session to the ROS 2 router at {ros_connect}: "
            f"{str(exc).splitlines()[0] if str(exc) else exc}",
            flush=True,
        )
        return 1
    if session is None:
        return 0
    node = None
    try:
        name = "dmp_coach_sim_" + re.sub(r"[^A-Za-z0-9_]", "_", simulator.robot_ids[0])
        node = Ros2Node(session, name, namespace=namespace, domain=domain)
        arm = Ros2Arm(simulator, node, namespace=namespace, controller=controller)
        threading.Thread(target=lambda: (stop.wait(), arm.stop()), daemon=True).start()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: (stop.set(), arm.stop()))
        arm.run()
    finally:
        for closing in (node, session):
            if closing is not None:
                try:
                    closing.close()
                except Exception:
                    pass
    return 0


def open_ros_session(ros_connect: str, stop: threading.Event, retry_s: float = 0.5):
    """A client session to the ROS 2 router, with zenoh timestamping on (the transient-local
    ``robot_description`` needs it, as in rmw_zenoh's own session config); a router that is not
    there yet is waited for (None if ``stop`` is set first)."""
    import zenoh

    from server.rmw_zenoh.node import enable_timestamping
    from server.wire.fabric import client_config

    announced = False
    while True:
        try:
            return zenoh.open(enable_timestamping(client_config(ros_connect)))
        except zenoh.ZError as exc:
            if not announced:
                print(f"waiting for the ROS 2 router at {ros_connect} ({str(exc).splitlines()[0][:120]})", flush=True)
                announced = True
        if stop.wait(retry_s):
            return None
