"""``bench latency --ros2``: gesture -> command on the ROS 2 topic, through ``dmp-coach ros2``.

The deployment is ``up --ros2``'s with one robot (``server.bench.scale``: the ROS 2 router,
``sim --ros2 --robot planar3`` and its driver). While ``gesture_latencies`` runs, a
``RosCommandTap`` in the bench process sees three things on its own clock: the bench's gestures
(its own puts, delivered locally), the service's commands on the coach fabric
(``gesture_seq`` and ``q``) and the driver's ``Float64MultiArray`` on the ROS 2 router. A ROS 2
command is matched to the coach command with the same ``q`` (bit for bit: the driver forwards
the decoded floats; clamping changes nothing inside the limits). Reported:

- ``gesture_to_ros_command``: per gesture, from its put to the first ROS 2 command whose coach
  command reflects it;
- ``driver_hop``: per command, coach command seen -> ROS 2 command seen (what the driver adds,
  with one zenoh hop through the ROS 2 router).
"""

from __future__ import annotations

import json
import threading
import time

from server.bench.common import percentiles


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
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass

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


def ros2_latency_benchmark(duration_s: float) -> dict:
    """The native deployment, then the ROS 2 one (``server.bench.scale.run_count``), each for
    ``duration_s`` of gestures; what the ROS 2 path adds, and the driver's CPU."""
    from server.bench.scale import run_count

    native = run_count(1, duration_s)
    ros = run_count(1, duration_s, ros2=True)
    g2c, g2r = native.get("gesture_to_command", {}), ros["ros2"]["gesture_to_ros_command"]

    def added(key: str) -> float | None:
        return None if g2c.get(key) is None or g2r.get(key) is None else g2r[key] - g2c[key]

    cores = ros.get("cpu_cores", {})
    return {
        "benchmark": "latency",
        "ros2": True,
        "duration_s": duration_s,
        "native_gesture_to_command": g2c,
        "gesture_to_ros_command": g2r,
        "ros2_added_p50_ms": added("p50_ms"),
        "ros2_added_p99_ms": added("p99_ms"),
        "driver_hop": ros["ros2"]["driver_hop"],
        # CPU seconds per wall second over the window, at the arm's 500 Hz
        "driver_cpu_cores": cores.get("ros2 planar3"),
        "ros2_sim_cpu_cores": cores.get("sim planar3"),
        "runs": [native, ros],
    }
