"""``bench ros2-driver``: the ROS 2 driver's CPU at a robot's rate, beside a bare relay's.

Most of what the driver costs is zenoh-python's: per message a zenoh thread, a callback thread
and the GIL. To tell the driver's own work from that floor, the same peers are served in turn by
two child processes:

- ``driver``: :class:`server.ros2.driver.Ros2Driver`, as ``dmp-coach ros2`` runs it;
- ``relay``: a bare zenoh-python relay on the same keys, putting one constant payload for each
  sample it gets (no decoding, no checks, no kinematics, no attachment of its own): the floor any
  driver written in Python on zenoh-python pays for the same messages.

The peers live in this process, on two zenoh routers of their own on loopback (no fabric
credentials: the cost of access control is ``bench latency --compare-open``'s): a ros2_control
arm publishing ``JointState`` at ``rate_hz`` (``server.rmw_zenoh.node``'s publisher, with
rmw_zenoh's attachment) and a coaching service answering each coach state with one command, as
the service does. Rounds alternate driver and relay; a child's CPU is its process time (all its
threads) over the measuring window. Besides, ``work_us_per_tick`` is the driver's Python work for
one state and one command (``on_state`` + ``on_command``) timed in this process without zenoh.
Medians throughout (the machine may be shared).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

from server.bench.common import free_port

WARM_UP_S = 1.0
NAMESPACE = "/arm"
ROBOT_ID = "arm"


def _keys() -> tuple[str, str, str, str]:
    """The data keys of the arm's joint states and commands, the coach keys of its state and command."""
    from server.rmw_zenoh.graph import data_key
    from server.rmw_zenoh.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE
    from server.wire import keys

    return (
        data_key(0, f"{NAMESPACE}/joint_states", JOINT_STATE),
        data_key(0, f"{NAMESPACE}/forward_position_controller/commands", FLOAT64_MULTI_ARRAY),
        keys.robot_state(ROBOT_ID),
        keys.robot_command(ROBOT_ID),
    )


def _command_payload(seq: int, n_joints: int) -> bytes:
    return json.dumps({"v": 1, "seq": seq, "t": seq * 0.002, "q": [0.1] * n_joints, "qd": [0.0] * n_joints}).encode()


# -- the child: one driver or one relay ------------------------------------------------------------
class DriverChild:
    """The ROS 2 driver on the child's two sessions, as ``dmp-coach ros2`` runs it."""

    def __init__(self, robot, coach_session, ros_session):
        from server.rmw_zenoh.node import Ros2Node
        from server.ros2.driver import Ros2Driver

        node = Ros2Node(ros_session, "dmp_coach", namespace=NAMESPACE)
        self.driver = Ros2Driver(robot, ROBOT_ID, coach_session, node, namespace=NAMESPACE)
        self._thread = threading.Thread(target=self.driver.run, daemon=True)
        self._thread.start()

    def counts(self) -> tuple[int, int]:
        """States taken and commands sent so far."""
        return self.driver.stats.states, self.driver.stats.commands_sent

    def close(self) -> dict:
        """Stop; what the driver held back or refused."""
        self.driver.stop()
        self._thread.join(5.0)
        link = self.driver.link_stats()
        return {"held": link["held"], "superseded": link["superseded"], "dropped": link["dropped"]}


class RelayChild:
    """The floor: a constant payload put for each sample, on the driver's keys and QoS."""

    def __init__(self, robot, coach_session, ros_session):
        import zenoh

        js_key, cmd_key, state_key, command_key = _keys()
        drop = zenoh.CongestionControl.DROP
        state_pub = coach_session.declare_publisher(state_key, express=False, congestion_control=drop)
        ros_pub = ros_session.declare_publisher(cmd_key, congestion_control=drop)
        state = json.dumps({"v": 1, "seq": 1, "t": 0.0, "q": [0.0] * robot.n_joints}).encode()
        command = bytes(24 + 8 * robot.n_joints)
        self._counts = [0, 0]

        def on_state(_sample) -> None:
            self._counts[0] += 1
            state_pub.put(state)

        def on_command(_sample) -> None:
            self._counts[1] += 1
            ros_pub.put(command)

        self._entities = [
            ros_session.declare_subscriber(js_key, on_state),
            coach_session.declare_subscriber(command_key, on_command),
            state_pub,
            ros_pub,
        ]

    def counts(self) -> tuple[int, int]:
        return self._counts[0], self._counts[1]

    def close(self) -> dict:
        for entity in self._entities:
            entity.undeclare()
        return {}


CHILDREN = {"driver": DriverChild, "relay": RelayChild}


def serve(mode: str, robot_name: str, coach: str, ros: str, seconds: float) -> dict:
    """Serve the peers as ``mode`` (a key of ``CHILDREN``) for ``seconds`` after the warm-up;
    the process CPU of the window and the message rates."""
    from server.models.robots import load_robot
    from server.wire.fabric import open_session

    sessions = open_session(coach), open_session(ros)  # held here: a dropped session closes
    child = CHILDREN[mode](load_robot(robot_name), *sessions)
    time.sleep(WARM_UP_S)  # the peers see the child's subscribers, the driver is armed
    (s0, c0), cpu0, t0 = child.counts(), time.process_time(), time.monotonic()
    time.sleep(seconds)
    (s1, c1), cpu1, t1 = child.counts(), time.process_time(), time.monotonic()
    window = t1 - t0
    return {
        "cpu_cores": round((cpu1 - cpu0) / window, 4),
        "states_per_s": round((s1 - s0) / window, 1),
        "commands_per_s": round((c1 - c0) / window, 1),
        "cpu_us_per_state": round(1e6 * (cpu1 - cpu0) / max(1, s1 - s0), 1),
        **child.close(),
    }


# -- the peers: a ros2_control arm and a coaching service -----------------------------------------
class Peers:
    """The arm (JointState at ``rate_hz``) and the service (a command per coach state)."""

    def __init__(self, robot, rate_hz: float):
        from server.wire.fabric import open_router, open_session, source_info_of
        from server.wire import keys

        self.coach, self.ros = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
        self._routers = [open_router(self.coach), open_router(self.ros)]
        self._service, self._arm = open_session(self.coach), open_session(self.ros)
        self._robot, self._period = robot, 1.0 / rate_hz
        self._token = self._service.liveliness().declare_token(
            keys.alive_service_instance("bench", str(self._service.zid()))
        )
        _, _, state_key, command_key = _keys()
        self._command_pub = self._service.declare_publisher(command_key)
        self._source = source_info_of(self._command_pub)
        self._seq = 0
        self._state_sub = self._service.declare_subscriber(state_key, self._on_state)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish_joint_states, daemon=True)
        self._thread.start()

    def _on_state(self, _sample) -> None:  # the service's answer: one command per state
        self._seq += 1
        self._command_pub.put(_command_payload(self._seq, self._robot.n_joints), source_info=self._source)

    def _publish_joint_states(self) -> None:
        from server.rmw_zenoh.graph import SENSOR_QOS
        from server.rmw_zenoh.messages import JOINT_STATE, JointState, encode_joint_state
        from server.rmw_zenoh.node import Ros2Node
        from server.wire import keys

        node = Ros2Node(self._arm, "joint_state_broadcaster", namespace=NAMESPACE)
        publisher = node.publisher("joint_states", JOINT_STATE, SENSOR_QOS)
        names, n = list(self._robot.joint_names), self._robot.n_joints
        deadline, tick, asked = time.perf_counter(), 0, 0.0
        while not self._stop.is_set():
            tick += 1
            q = 0.1 * np.sin(tick * self._period) * np.ones(n)
            publisher.put(encode_joint_state(JointState(time.time_ns(), "", names, q, np.zeros(n), np.zeros(0))))
            if time.monotonic() - asked > 0.5:  # a service asks for the info: arms the driver
                asked = time.monotonic()
                self._service.get(keys.robot_info(ROBOT_ID), lambda _reply: None, timeout=0.2)
            deadline += self._period
            if (pause := deadline - time.perf_counter()) > 0:
                time.sleep(pause)
        node.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for entity in (self._state_sub, self._command_pub, self._token):
            entity.undeclare()
        for session in (self._service, self._arm, *self._routers):
            session.close()


def _work_us_per_tick(robot, iterations: int = 5000) -> float:
    """The driver's Python work for one state and one command, without zenoh (median of 5)."""
    from server.rmw_zenoh.attachment import Attachment
    from server.rmw_zenoh.messages import JointState, encode_joint_state
    from server.ros2.driver import Ros2Driver

    driver = Ros2Driver(robot, ROBOT_ID, None, None, namespace=NAMESPACE)
    driver.live = driver.armed = True
    n = robot.n_joints
    state = encode_joint_state(JointState(1, "", list(robot.joint_names), np.zeros(n), np.zeros(n), np.zeros(0)))
    attachment, command = Attachment(1, 1, bytes(16)), _command_payload(1, n)
    batches = []
    for _ in range(5):
        start = time.perf_counter_ns()
        for _ in range(iterations):
            driver.on_state(state, attachment, None, 0.0)
            driver.on_command(command, None)
        batches.append((time.perf_counter_ns() - start) / iterations / 1000.0)
    return round(statistics.median(batches), 1)


def ros2_driver_benchmark(
    robot_name: str = "talos_left_arm", rate_hz: float = 500.0, seconds: float = 8.0, rounds: int = 3
) -> dict:
    """Alternate ``rounds`` driver and relay children on the same peers; their CPU, medians."""
    from server.models.robots import load_robot

    robot = load_robot(robot_name)
    peers = Peers(robot, rate_hz)
    runs: dict[str, list[dict]] = {mode: [] for mode in CHILDREN}
    try:
        for _ in range(rounds):
            for mode in runs:
                args = [sys.executable, "-m", "server.bench.ros2_driver", mode, robot_name, peers.coach, peers.ros]
                done = subprocess.run([*args, str(seconds)], capture_output=True, text=True, timeout=seconds + 60)
                lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
                if done.returncode != 0 or not lines:
                    raise RuntimeError(f"the {mode} child failed: {done.stderr.strip()[-400:]}")
                runs[mode].append(json.loads(lines[-1]))
    finally:
        peers.close()

    def median(mode: str, field: str) -> float:
        return round(statistics.median(run[field] for run in runs[mode]), 4)

    fields = ("cpu_cores", "states_per_s", "commands_per_s", "cpu_us_per_state")
    figures = {mode: {field: median(mode, field) for field in fields} | {"runs": runs[mode]} for mode in runs}
    return {
        "benchmark": "ros2-driver",
        "robot": robot_name,
        "n_joints": robot.n_joints,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "rounds": rounds,
        **figures,
        "driver_over_relay_cores": round(figures["driver"]["cpu_cores"] - figures["relay"]["cpu_cores"], 4),
        "work_us_per_tick": _work_us_per_tick(robot),
    }


if __name__ == "__main__":  # a child: python -m server.bench.ros2_driver MODE ROBOT COACH ROS SECONDS
    mode, robot_name, coach, ros, seconds = sys.argv[1:6]
    print(json.dumps(serve(mode, robot_name, coach, ros, float(seconds))), flush=True)
    # zenoh's threads may still run a callback: exiting the interpreter under them can abort
    # ("exception not rethrown"); the figures are out, nothing is left to write
    import os

    os._exit(0)
