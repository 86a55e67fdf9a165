"""The ROS 2 robot driver: a ros2_control arm on rmw_zenoh as a robot of the coach fabric.

On the coach fabric the driver is a robot like the simulator (``robot_sim.sim``): it publishes
``coach/robot/<rid>/state`` (``StatePayload``, encoded by ``server.wire.robot_io``), takes
``coach/robot/<rid>/command`` from a running coaching service only (checked by
``parse_command``, as the simulator checks it), answers ``coach/robot/<rid>/info``
(``RobotInfo`` with its ``link``) and holds ``coach/alive/robot/<rid>`` while its ROS 2 side
is alive. On the ROS 2 side it is a node (``server.rmw_zenoh.node.Ros2Node``) that

- subscribes ``sensor_msgs/msg/JointState`` on ``<ns>/joint_states``: joints matched by name
  (any order, extra joints ignored), each accepted state becomes one coach state (``q`` in the
  model's order, ``qd`` from the message's velocities when it has them, else 0, ``x`` from
  Pinocchio);
- publishes ``std_msgs/msg/Float64MultiArray`` on ``<ns>/<controller>/commands``: the
  service's command ``q`` in the model's joint order, clamped to the URDF's limits, at the
  state rate of the robot (``server.ros2.gate.CommandGate``: credits, the reset first, the fence).

Faults (docs/ros2.md, "Faults"): every refused message is counted by cause
(``LinkStats``) and never becomes a command. When no valid joint state came for
``state_timeout`` the ROS 2 side is *silent*: the liveliness token is withdrawn (the service
stops commanding and its session waits, as for a simulated robot that is gone) and nothing is
sent. When states come back the token is declared again; commands are forwarded only after a
service has asked for the robot's info since then, so the first one is the service's reset
command, which equals the measured state.

One thread (``run``) does all of it; the zenoh callbacks only put on its queue (docs/ros2.md,
"Threads": handling each message in its callback cost less CPU but doubled the tail latency).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time

import numpy as np

from server.rmw_zenoh.messages import CdrError, decode_joint_state, encode_float64_multi_array
from server.rmw_zenoh.node import undeclare
from server.ros2.gate import CommandGate
from server.ros2.joints import JointMatcher, JointMatchError
from server.ros2.link import LinkStats
from server.wire import keys
from server.wire.fabric import ServiceInstances, source_info_of, source_zid
from server.wire.protocol import MAX_ABS, RobotInfo, RobotLink, encode
from server.wire.robot_io import CommandRejected, effective_velocity_limits, parse_command, state_format
from server.wire.robot_io import active_joints as announced_joints

log = logging.getLogger(__name__)

DEFAULT_CONTROLLER = "forward_position_controller"
#: No valid joint state for this long: the ROS 2 side is silent (s). Commands stop at once
#: anyway (they need the states' credits); this is when the session is told to wait and reset.
DEFAULT_STATE_TIMEOUT_S = 0.25
#: How long ``run`` waits for a message before it checks for silence and info queries, s.
POLL_S = 0.01
_STATE, _COMMAND = 0, 1


def topic_name(namespace: str, topic: str) -> str:
    """``/<ns>/<topic>`` as rcl expands it (an absolute ``/x`` is kept); ``ValueError`` for a
    name that is not a valid ROS name."""
    from server.rmw_zenoh.graph import resolve_topic

    return resolve_topic(topic, namespace, "dmp_coach")


def robot_info(robot, robot_id: str, link: RobotLink | None = None, active_joints=None) -> RobotInfo:
    """The robot's ``RobotInfo`` (limits as the simulator announces them; ``active_joints``: the
    joints a session moves, None for all)."""
    return RobotInfo(
        robot_id=robot_id,
        model=robot.name,
        n_joints=robot.n_joints,
        active_joints=active_joints,
        joint_names=list(robot.joint_names),
        lower=[float(v) for v in np.clip(robot.lower_limits, -MAX_ABS, MAX_ABS)],
        upper=[float(v) for v in np.clip(robot.upper_limits, -MAX_ABS, MAX_ABS)],
        velocity_limit=[float(v) for v in effective_velocity_limits(robot)],
        link=link,
    )


def _gid(attachment) -> bytes | None:
    gid = getattr(attachment, "gid", None)
    return None if gid is None else bytes(gid)


class DriverEndpoints:
    """The driver's zenoh entities on its two sessions (declared by ``Ros2Driver.declare``)."""

    def __init__(self, session, node):
        self.session, self.node = session, node  # the coach fabric's session, the ROS 2 node
        self.token = self.state_pub = self.source = self.command_sub = self.info = None
        self.services = self.ros_sub = self.ros_pub = None

    def close(self) -> None:
        """Undeclare everything (the sessions belong to the caller)."""
        undeclare(self.token, self.info, self.command_sub, self.state_pub, self.ros_sub, self.ros_pub)
        self.token = self.info = self.command_sub = self.state_pub = self.ros_sub = self.ros_pub = None
        if self.services is not None:
            self.services.close()
            self.services = None


class Ros2Driver:
    """One ROS 2 robot on the coach fabric (see the module docstring).

    Parameters
    ----------
    robot : server.models.robots.Robot
        The model (its joints, limits and end-effector).
    robot_id : str
        Its id on the coach fabric.
    session : zenoh.Session
        The coach fabric's session (the ``robot`` identity).
    node : server.rmw_zenoh.node.Ros2Node
        The ROS 2 node (on the ROS 2 router's session).
    namespace, joint_states, controller : str
        Where the topics are: ``<namespace>/<joint_states>``, ``<namespace>/<controller>/commands``.
    description : str
        Where the model came from (reported in the link).
    state_timeout : float
        Seconds without a valid joint state after which the ROS 2 side is silent.
    active_joints : sequence of str, optional
        The joints a session moves (``--joints``, announced in the info); the others it holds.
    """

    def __init__(
        self,
        robot,
        robot_id: str,
        session,
        node,
        *,
        namespace: str = "",
        joint_states: str = "joint_states",
        controller: str = DEFAULT_CONTROLLER,
        description: str = "",
        domain: int = 0,
        state_timeout: float = DEFAULT_STATE_TIMEOUT_S,
        clock=time.monotonic,
        active_joints=None,
    ):
        keys.check_id(robot_id)
        self.active_joints = announced_joints(robot, active_joints)
        if not (math.isfinite(state_timeout) and 0.005 <= state_timeout <= 60.0):
            raise ValueError(f"state timeout must be within [0.005, 60] s, got {state_timeout}")
        self.robot, self.robot_id = robot, robot_id
        self.endpoints = DriverEndpoints(session, node)
        self.joint_states_topic = topic_name(namespace, joint_states)
        self.commands_topic = topic_name(namespace, f"{controller.strip('/')}/commands")
        self.state_timeout = float(state_timeout)
        self._clock = clock
        self.stats = LinkStats(robot_id, clock)
        self._link = dict(
            domain=int(domain),
            namespace=namespace,
            node=getattr(node, "name", ""),
            joint_states=self.joint_states_topic,
            commands=self.commands_topic,
            description=description,
        )
        self.gate = CommandGate(robot.lower_limits, robot.upper_limits)
        self._matcher = JointMatcher(robot.joint_names)
        self._fmt = state_format(robot.n_joints)
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._t0 = clock()
        self.seq = 0
        self.live = False  # the ROS 2 side sends valid states (the liveliness token is up)
        self.armed = False  # a service asked for the info since the token came up
        self._gid: bytes | None = None  # the joint-state publisher bound to

    # -- the link's figures ----------------------------------------------------------------------
    @property
    def held(self) -> int:
        """Commands not forwarded: the ROS 2 side silent, or before the service's reset."""
        return self.gate.held

    def info(self) -> RobotInfo:
        return robot_info(
            self.robot, self.robot_id, RobotLink(**self._link, **self.stats.snapshot()), self.active_joints
        )

    def link_stats(self) -> dict:
        return {
            **self._link,
            **self.stats.snapshot(),
            "live": self.live,
            "armed": self.armed,
            "held": self.gate.held,
            "silences": self.stats.silences,
            "superseded": self.gate.superseded,
        }

    # -- inputs (zenoh threads: queue only) ------------------------------------------------------------------
    def _on_state(self, payload, attachment, error) -> None:
        self._inbox.put((_STATE, payload, attachment, error, self._clock()))

    def _on_command(self, sample) -> None:
        try:
            data = sample.payload.to_bytes()
        except Exception:  # pragma: no cover - a payload zenoh cannot hand over
            data = b""
        self._inbox.put((_COMMAND, data, source_zid(sample), None, self._clock()))

    # -- joint states ----------------------------------------------------------------------------
    def on_state(self, payload, attachment, error, now: float) -> bool:
        """Check one JointState; publish it as the robot's state if valid. Never raises."""
        stats = self.stats
        if error is not None:
            stats.drop("type_hash" if "hash" in str(error).lower() else "attachment", error)
            return False
        if attachment is None:
            stats.drop("attachment", "a joint state without rmw_zenoh's attachment")
            return False
        gid = _gid(attachment)
        if self._gid is not None and gid != self._gid:
            stats.drop(
                "other_publisher", f"a second publisher on {self.joint_states_topic} (GID {gid.hex() if gid else None})"
            )
            return False
        try:
            msg = decode_joint_state(payload)
        except CdrError as exc:
            # the codec checks the message's own contract: one value per name, or none
            stats.drop("length" if "per name" in str(exc) else "cdr", exc)
            return False
        names, position, velocity = msg.name, msg.position, msg.velocity
        if len(names) != len(position):  # no positions at all (the codec lets an empty array pass)
            stats.drop("length", f"{len(names)} names, {len(position)} positions")
            return False
        try:
            idx = self._matcher.index(names)
        except JointMatchError as exc:
            stats.drop("missing_joint", exc)
            return False
        q = np.asarray(position, dtype=float)[idx]
        if not (np.abs(q) <= MAX_ABS).all():  # NaN fails the comparison too
            stats.drop("non_finite", f"positions {q.tolist()[:8]}")
            return False
        qd = np.asarray(velocity, dtype=float)[idx] if len(velocity) else np.zeros(len(idx))
        if not (np.abs(qd) <= MAX_ABS).all():
            qd = np.zeros(len(idx))  # unknown velocities: 0 (the service starts from q)
        self._gid = gid
        self._accept(q, qd, now)
        return True

    def _accept(self, q: np.ndarray, qd: np.ndarray, now: float) -> None:
        self.stats.state(now)
        if not self.live:
            self._come_back()
        x = self.robot.ee_position_unchecked(np.ascontiguousarray(q))
        self.seq += 1
        payload = (self._fmt % (self.seq, now - self._t0, *q.tolist(), *qd.tolist(), *x.tolist())).encode()
        endpoints = self.endpoints
        if endpoints.state_pub is not None:
            try:
                endpoints.state_pub.put(payload, source_info=endpoints.source)
            except Exception as exc:  # a closed session during shutdown
                log.debug("publishing a state failed: %s", exc)
        if (q := self.gate.credit()) is not None:
            self._send(q)

    # -- commands --------------------------------------------------------------------------------
    def on_command(self, data: bytes, source: str | None, newest: bool = True) -> bool:
        """Check one service command; forward it, or keep it for the next credit, unless a newer
        one came with it (``newest=False``: checked and counted only). Never raises."""
        services = self.endpoints.services
        if services is not None and source not in services:
            self.stats.drop("command", f"not from a running coaching service (source {source})")
            return False
        try:
            q, _, _, fence = parse_command(data, self.robot.n_joints)
        except CommandRejected as exc:
            self.stats.drop("command", f"{exc.reason}: {exc}")
            return False
        gate = self.gate
        if not gate.fence.admit(fence):  # from a service whose ownership has ended (docs/fleet.md)
            self.stats.drop("command", f"fence: {fence} is older than {gate.fence.highest}")
            return False
        if not (self.live and self.armed):
            gate.held += 1
            return False
        if (q := gate.offer(q, newest)) is not None:
            self._send(q)
        return True

    def _send(self, q: list) -> None:
        ros_pub = self.endpoints.ros_pub
        if ros_pub is None:
            return
        try:
            ros_pub.put(encode_float64_multi_array(q))
            self.stats.commands_sent += 1
        except Exception as exc:  # a closed session during shutdown
            log.debug("publishing a command failed: %s", exc)

    # -- silence and return ----------------------------------------------------------------------
    def _come_back(self) -> None:
        self.live, self.armed = True, False
        endpoints = self.endpoints
        if endpoints.session is not None and endpoints.token is None:
            endpoints.token = endpoints.session.liveliness().declare_token(keys.alive_robot(self.robot_id))
        log.info("robot %s: joint states on %s: on the coach fabric", self.robot_id, self.joint_states_topic)

    def _go_silent(self, now: float) -> None:
        self.live = self.armed = False
        self._gid = None
        self.gate.clear()
        endpoints = self.endpoints
        if endpoints.token is not None:
            try:
                endpoints.token.undeclare()
            except Exception as exc:
                log.debug("undeclaring the liveliness token failed: %s", exc)
            endpoints.token = None
        self.stats.silent(now, self.joint_states_topic)

    def _answer_queries(self) -> None:
        info = self.endpoints.info
        if info is None:
            return
        while True:
            try:
                query = info.try_recv()
            except Exception:
                return
            if query is None:
                return
            try:
                with query:
                    query.reply(keys.robot_info(self.robot_id), encode(self.info()))
                if self.live and not self.armed:
                    self.armed = True
                    self.gate.arm()  # the service's next command is its reset to our state
            except Exception as exc:
                log.debug("info reply failed: %s", exc)

    # -- running ---------------------------------------------------------------------------------
    def declare(self) -> None:
        """The coach fabric's entities (the token waits for the first valid state) and the ROS 2
        node's subscription and publisher."""
        import zenoh

        from server.rmw_zenoh.graph import COMMAND_QOS, SENSOR_QOS
        from server.rmw_zenoh.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE

        e, s, rid = self.endpoints, self.endpoints.session, self.robot_id
        if s is not None:
            e.services = ServiceInstances(s)
            drop = zenoh.CongestionControl.DROP
            e.state_pub = s.declare_publisher(keys.robot_state(rid), express=False, congestion_control=drop)
            e.source = source_info_of(e.state_pub)
            e.command_sub = s.declare_subscriber(keys.robot_command(rid), self._on_command)
            e.info = s.declare_queryable(keys.robot_info(rid), zenoh.handlers.FifoChannel(64))
        if e.node is not None:
            e.ros_pub = e.node.publisher(self.commands_topic, FLOAT64_MULTI_ARRAY, COMMAND_QOS)
            e.ros_sub = e.node.subscription(
                self.joint_states_topic, JOINT_STATE, SENSOR_QOS, self._on_state, other_type_hashes=True
            )

    def stop(self) -> None:
        """Ask ``run`` to return (thread- and signal-safe)."""
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Serve until ``stop()`` (or ``duration`` seconds)."""
        self.declare()
        end = None if duration is None else self._clock() + duration
        try:
            while not self._stop.is_set() and (end is None or self._clock() < end):
                self.step(POLL_S)
        finally:
            self.close()

    def step(self, timeout: float) -> None:
        """Handle the messages that came (waiting up to ``timeout`` for the first), then the
        silence check and the info queries."""
        inbox, batch = self._inbox, []
        try:
            batch.append(inbox.get(timeout=timeout))
            while True:
                batch.append(inbox.get_nowait())
        except queue.Empty:
            pass
        # after a stall only the newest command is worth sending: the older ones are checked only
        last_command = max((i for i, item in enumerate(batch) if item[0] == _COMMAND), default=-1)
        for i, (kind, data, extra, error, at) in enumerate(batch):
            try:
                if kind == _STATE:
                    self.on_state(data, extra, error, at)
                else:
                    self.on_command(data, extra, newest=i == last_command)
            except Exception as exc:  # never stop the driver on one message
                self.stats.drop("cdr" if kind == _STATE else "command", f"unexpected: {exc!r}")
        now = self._clock()
        if self.live and now - (self.stats.last_state_at or now) > self.state_timeout:
            self._go_silent(now)
        self._answer_queries()

    def close(self) -> None:
        """Undeclare everything (the sessions belong to the caller)."""
        self.endpoints.close()
        st = self.stats.snapshot()
        log.info(
            "robot %s stopped: %d states, %d commands sent, %d held, %d silences, dropped %s",
            self.robot_id,
            st["states"],
            st["commands_sent"],
            self.gate.held,
            self.stats.silences,
            {k: v for k, v in st["dropped"].items() if v},
        )
