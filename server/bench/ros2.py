"""``bench latency --ros2``: gesture -> command on the ROS 2 topic, through ``dmp-coach ros2``.

The deployment is ``up --ros2``'s with one robot (``server.bench.scale``: the ROS 2 router,
``sim --ros2 --robot planar3`` and its driver). While ``gesture_latencies`` runs, a
``RosCommandTap`` (``server.bench.ros2_tap``) in the bench process sees three things on its
own clock: the bench's gestures (its own puts, delivered locally), the service's commands on
the coach fabric (``gesture_seq`` and ``q``) and the driver's ``Float64MultiArray`` on the
ROS 2 router. A ROS 2
command is matched to the coach command with the same ``q`` (bit for bit: the driver forwards
the decoded floats; clamping changes nothing inside the limits). Reported:

- ``gesture_to_ros_command``: per gesture, from its put to the first ROS 2 command whose coach
  command reflects it;
- ``driver_hop``: per command, coach command seen -> ROS 2 command seen (what the driver adds,
  with one zenoh hop through the ROS 2 router).
"""

from __future__ import annotations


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
