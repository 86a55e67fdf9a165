"""What ``bench latency --ros2`` sees on the wires of one robot (``server.bench.ros2``).

``RosCommandTap``: the bench's gestures, the service's commands on the coach fabric and the
driver's ``Float64MultiArray`` on the ROS 2 router, each with its arrival time on the bench's
clock; ``ros_command_key``: the data key of that command topic.
"""

from __future__ import annotations

import json
import threading
import time

from server.bench.common import percentiles
from server.rmw_zenoh.node import undeclare


def ros_command_key(rid: str) -> str:
    """The data key of ``up --ros2``'s command topic of robot ``rid`` (domain 0)."""
    from server.rmw_zenoh.graph import data_key
    from server.rmw_zenoh.messages import FLOAT64_MULTI_ARRAY
    from server.stack.commands import ros2_namespace

    return data_key(0, f"{ros2_namespace(rid)}/forward_position_controller/commands", FLOAT64_MULTI_ARRAY)


class RosCommandTap:
    """Gestures, coach commands and ROS 2 commands of robot ``rid``, with arrival times."""

    def __init__(self, client, ros, rid: str, ros_key: str):
        from server.wire import keys

        self._lock = threading.Lock()
        self.gestures: dict[int, float] = {}
        self.coach: list[tuple[float, int | None, tuple]] = []
        self.ros: dict[tuple, float] = {}
        self._subs = [
            client.declare_subscriber(keys.robot_gesture(rid), self._on_gesture),
            client.declare_subscriber(keys.robot_command(rid), self._on_coach),
            ros.declare_subscriber(ros_key, self._on_ros),
        ]

    def _on_gesture(self, sample) -> None:
        now = time.perf_counter()
        try:
            seq = json.loads(sample.payload.to_bytes()).get("seq")
        except Exception:
            return
        if isinstance(seq, int):
            with self._lock:
                self.gestures.setdefault(seq, now)

    def _on_coach(self, sample) -> None:
        now = time.perf_counter()
        try:
            msg = json.loads(sample.payload.to_bytes())
            entry = (now, msg.get("gesture_seq"), tuple(float(v) for v in msg["q"]))
        except Exception:
            return
        with self._lock:
            self.coach.append(entry)

    def _on_ros(self, sample) -> None:
        from server.rmw_zenoh.messages import CdrError, decode_float64_multi_array

        now = time.perf_counter()
        try:
            q = tuple(decode_float64_multi_array(sample.payload.to_bytes()).tolist())
        except CdrError:
            return
        with self._lock:
            self.ros.setdefault(q, now)

    def close(self) -> None:
        undeclare(*self._subs)

    def figures(self) -> dict:
        """Percentiles of gesture -> ROS 2 command and of the driver's hop (see the module docstring)."""
        with self._lock:
            gestures, coach, ros = dict(self.gestures), list(self.coach), dict(self.ros)
        hop = [ros[q] - t for t, _, q in coach if q in ros and ros[q] >= t]
        to_ros, last = [], None
        for t, g, q in coach:  # the first coach command reflecting each gesture, in arrival order
            if g is None or (last is not None and g <= last):
                continue
            for k in range((last + 1) if last is not None else g, g + 1):
                if k in gestures and q in ros:
                    to_ros.append(ros[q] - gestures[k])
            last = g
        return {
            "gesture_to_ros_command": percentiles(to_ros),
            "driver_hop": percentiles(hop),
            "ros_commands": len(ros),
            "coach_commands": len(coach),
            "unmatched_coach_commands": sum(1 for _, _, q in coach if q not in ros),
        }
