"""A ROS 2 arm on rmw_zenoh for the tests, written INDEPENDENTLY of dmp-coach's code.

Only zenoh-python and rosbags (``serialize_cdr`` / ``deserialize_cdr``, ``hash_rihs01``) are
used, with rmw_zenoh's keys and attachments written out here by hand, so a test of the driver
against it checks our wire against a second implementation, not against itself. It plays a
ros2_control arm:

- joint_state_broadcaster: ``sensor_msgs/msg/JointState`` on ``<ns>/joint_states`` at ``rate``
  Hz (every put with the 33-byte attachment: sequence number, source time, GID);
- forward_position_controller: ``std_msgs/msg/Float64MultiArray`` on
  ``<ns>/forward_position_controller/commands``, decoded with rosbags; a command moves the
  joints there at once (an ideal position controller), and is recorded;
- robot_state_publisher: ``std_msgs/msg/String`` on ``<ns>/robot_description``, transient local
  (a zenoh advanced publisher with a cache of one sample and publisher detection, as rmw_zenoh
  declares it).

``pause()`` silences the joint states (the arm's driver is gone), ``resume()`` brings them back;
``put_raw`` puts any bytes (bad input) on any topic. Waiting helpers wait on counters, never on a
fixed sleep.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time

import numpy as np
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
STRING = "std_msgs/msg/String"

#: A three-joint arm with a mesh that cannot be found (the kinematics must not need it).
ARM3_URDF = """<?xml version="1.0"?>
<robot name="arm3">
  <link name="base_link"/><link name="link1"/><link name="link2"/><link name="link3"/>
  <link name="tool"><visual><geometry><mesh filename="package://arm3_description/meshes/tool.stl"/></geometry></visual></link>
  <joint name="shoulder" type="revolute">
    <parent link="base_link"/><child link="link1"/><origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" velocity="3.0" effort="10"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="link1"/><child link="link2"/><origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" velocity="3.0" effort="10"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="link2"/><child link="link3"/><origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" velocity="3.0" effort="10"/>
  </joint>
  <joint name="tool_fixed" type="fixed">
    <parent link="link3"/><child link="tool"/><origin xyz="0 0 0.3" rpy="0 0 0"/>
  </joint>
</robot>
"""
ARM3_JOINTS = ["shoulder", "elbow", "wrist"]
#: The broadcaster's order (not the model's) and an extra joint the model does not have.
ARM3_PUBLISHED = ["wrist", "finger", "shoulder", "elbow"]
ARM3_Q0 = [-0.4, 0.01, 0.1, 0.5]


def type_key(msg_type: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_/RIHS01_<hash>``."""
    pkg, _, name = msg_type.split("/")
    return f"{pkg}::msg::dds_::{name}_/{TYPESTORE.hash_rihs01(msg_type)}"


def data_key(domain: int, topic: str, msg_type: str) -> str:
    """rmw_zenoh's data key of a topic (no leading slash on the topic)."""
    return f"{domain}/{topic.strip('/')}/{type_key(msg_type)}"


def attachment(seq: int, gid: bytes, t_ns: int | None = None) -> bytes:
    """rmw_zenoh's 33-byte attachment: int64 seq, int64 source time (ns), 16, the 16-byte GID."""
    return struct.pack("<qqB", seq, time.time_ns() if t_ns is None else t_ns, 16) + gid


def joint_state_bytes(names, positions, velocities=(), stamp_ns: int | None = None) -> bytes:
    """A ``JointState`` in CDR, by rosbags."""
    t = time.time_ns() if stamp_ns is None else stamp_ns
    msg = TYPESTORE.types[JOINT_STATE](
        header=TYPESTORE.types["std_msgs/msg/Header"](
            stamp=TYPESTORE.types["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id=""
        ),
        name=list(names),
        position=np.asarray(positions, dtype=np.float64),
        velocity=np.asarray(velocities, dtype=np.float64),
        effort=np.zeros(0),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE))


def string_bytes(text: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[STRING](data=text), STRING))


def router(endpoint: str) -> zenoh.Session:
    """An open zenoh router listening on ``endpoint`` (rmw_zenohd's role), multicast off."""
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def client(endpoint: str) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("timestamping/enabled", "true")  # as rmw_zenoh's session config (transient local)
    return zenoh.open(config)


class Ros2Arm:
    """The arm (see the module docstring); ``close()`` ends it."""

    def __init__(
        self,
        endpoint: str,
        joint_names,
        q0,
        *,
        namespace: str = "",
        domain: int = 0,
        rate: float = 500.0,
        urdf: str | None = None,
        controller_joints=None,
        controller: str = "forward_position_controller",
    ):
        self.names = list(joint_names)  # as the broadcaster publishes them
        self.q = np.asarray(q0, dtype=float).copy()  # in that order
        # the forward controller's joints (its ``joints`` parameter), in the order of its commands
        self.controller_joints = list(controller_joints or joint_names)
        self._command_index = [self.names.index(j) for j in self.controller_joints]
        self.domain, self.rate = domain, rate
        ns = namespace.strip("/")
        self.prefix = f"{ns}/" if ns else ""
        self.gid = os.urandom(16)
        self.session = client(endpoint)
        self._lock = threading.Lock()
        self.commands: list[tuple[float, list[float], bytes | None]] = []  # (monotonic, data, attachment)
        self.command_errors = 0
        self.published = 0
        self._paused = threading.Event()
        self._stop = threading.Event()
        self._state_pub = self.session.declare_publisher(self.key("joint_states", JOINT_STATE))
        self._command_sub = self.session.declare_subscriber(
            self.key(f"{controller}/commands", FLOAT64_MULTI_ARRAY), self._on_command
        )
        self._description = None
        self._description_seq = 0
        if urdf is not None:
            self.publish_description(urdf)
        self._thread = threading.Thread(target=self._run, name="ros2 arm", daemon=True)
        self._thread.start()

    def publish_description(self, text: str) -> None:
        """robot_state_publisher's transient-local ``robot_description`` (the newest is kept for
        late subscribers)."""
        if self._description is None:
            self._description_gid = os.urandom(16)
            self._description = zenoh.ext.declare_advanced_publisher(
                self.session,
                self.key("robot_description", STRING),
                cache=zenoh.ext.CacheConfig(max_samples=1),
                publisher_detection=True,
            )
        self._description_seq += 1
        self._description.put(string_bytes(text), attachment=attachment(self._description_seq, self._description_gid))

    def measured(self) -> dict[str, float]:
        """The joint positions now, by name."""
        with self._lock:
            return dict(zip(self.names, self.q.tolist()))

    def key(self, topic: str, msg_type: str) -> str:
        return data_key(self.domain, self.prefix + topic, msg_type)

    # -- the controller --------------------------------------------------------------------------
    def _on_command(self, sample) -> None:  # zenoh's thread: decode and keep, no zenoh call
        try:
            msg = TYPESTORE.deserialize_cdr(sample.payload.to_bytes(), FLOAT64_MULTI_ARRAY)
            data = [float(v) for v in msg.data]
        except Exception:
            with self._lock:
                self.command_errors += 1
            return
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        with self._lock:
            self.commands.append((time.monotonic(), data, att))
            if len(data) == len(self._command_index) and np.all(np.isfinite(data)):
                self.q[self._command_index] = data

    # -- the broadcaster -------------------------------------------------------------------------
    def _run(self) -> None:
        period, seq = 1.0 / self.rate, 0
        deadline = time.monotonic()
        while not self._stop.is_set():
            deadline += period
            if not self._paused.is_set():
                seq += 1
                with self._lock:
                    q = self.q.copy()
                try:
                    self._state_pub.put(
                        joint_state_bytes(self.names, q, np.zeros(len(q))), attachment=attachment(seq, self.gid)
                    )
                    self.published += 1
                except Exception:  # closing
                    return
            delay = deadline - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                deadline = time.monotonic()  # late: do not catch up in a burst

    def pause(self) -> None:
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    def put_raw(
        self, topic: str, msg_type: str, payload: bytes, att: bytes | None = b"default", type_hash: str | None = None
    ) -> None:
        """Put raw bytes on a topic of this arm (``att`` default: a valid attachment of this arm's
        joint-state publisher; None: no attachment; ``type_hash``: another hash in the key)."""
        key = self.key(topic, msg_type)
        if type_hash is not None:
            key = key.rsplit("/", 1)[0] + "/" + type_hash
        if att == b"default":
            att = attachment(1, self.gid)
        if att is None:
            self.session.put(key, payload)
        else:
            self.session.put(key, payload, attachment=att)

    def commands_since(self, t: float) -> list[tuple[float, list[float], bytes | None]]:
        with self._lock:
            return [c for c in self.commands if c[0] >= t]

    def last_command(self):
        with self._lock:
            return self.commands[-1] if self.commands else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for e in (self._command_sub, self._state_pub, self._description):
            if e is not None:
                try:
                    e.undeclare()
                except Exception:
                    pass
        self.session.close()
