"""The driver's robot model: a URDF file (``--urdf``) or the ``robot_description`` topic.

A description that only exists on the ROS 2 side is written to
``<data dir>/ros2/<robot id>.urdf`` and loaded from there, so the robot's info announces
``urdf:<that path>#<frame>`` and the coaching service, on the same host and data dir, loads the
same model (docs/ros2.md, "The robot model"). Meshes are not needed: the kinematics come from
the URDF's joints; geometry that cannot be found is left out of the 3-D view
(``server.models.robots``).
"""

from __future__ import annotations

import logging
import queue
import time
from pathlib import Path

from server.models.robots import Robot, RobotError, load_robot
from server.wire.credentials import write_atomically

log = logging.getLogger(__name__)

#: The largest robot_description accepted (a Franka or UR description is 20-60 kB).
MAX_DESCRIPTION_BYTES = 4 << 20


def description_path(data_dir: Path, robot_id: str) -> Path:
    return Path(data_dir).expanduser() / "ros2" / f"{robot_id}.urdf"


def check_urdf_text(text: str) -> None:
    """``RobotError`` unless ``text`` looks like a URDF (a ``<robot>`` XML document)."""
    if not isinstance(text, str) or not text.strip():
        raise RobotError("robot_description is empty")
    if len(text.encode("utf-8", "replace")) > MAX_DESCRIPTION_BYTES:
        raise RobotError(f"robot_description is larger than {MAX_DESCRIPTION_BYTES} bytes")
    head = text.lstrip()
    if not head.startswith("<") or "<robot" not in head:
        raise RobotError("robot_description is not a URDF (no <robot> element; xacro must be expanded)")


def robot_from_text(text: str, data_dir: Path, robot_id: str, ee_frame: str | None = None) -> Robot:
    """Write ``text`` to the robot's description file (atomically) and load it; ``RobotError``
    when it is not a URDF Pinocchio can build a fixed-base model from."""
    check_urdf_text(text)
    path = description_path(data_dir, robot_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, text, 0o644)
    return load_robot(f"urdf:{path}", ee_frame=ee_frame)


def wait_for_description(
    node, topic: str, stats, data_dir: Path, robot_id: str, ee_frame: str | None, timeout: float, stop=None
) -> Robot | None:
    """The model from the transient-local ``topic`` (``std_msgs/msg/String``), waited for up to
    ``timeout`` s (None if it did not come, or ``stop`` was set). A description that is not a
    usable URDF is counted (``description``) and the next one is waited for."""
    from server.rmw_zenoh.graph import LATCHED_QOS
    from server.rmw_zenoh.messages import STRING, CdrError, decode_string

    inbox: queue.SimpleQueue = queue.SimpleQueue()
    sub = node.subscription(topic, STRING, LATCHED_QOS, lambda payload, att, error: inbox.put((payload, error)))
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end and not (stop is not None and stop.is_set()):
            try:
                payload, error = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if error is not None:
                stats.drop("description", error)
                continue
            try:
                return robot_from_text(decode_string(payload), data_dir, robot_id, ee_frame)
            except (CdrError, RobotError, UnicodeDecodeError) as exc:
                stats.drop("description", exc)
        return None
    finally:
        try:
            sub.undeclare() if hasattr(sub, "undeclare") else sub.close()
        except Exception as exc:
            log.debug("undeclaring the description subscription failed: %s", exc)
