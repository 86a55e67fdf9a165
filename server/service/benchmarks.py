"""Benchmarks of the service on the real fabric (figures printed, never asserted).

``latency_benchmark``: an in-process router, sessions host and simulated robot on free loopback
ports; point gestures with a sequence number are published on ``coach/robot/<rid>/gesture`` and
the time to the first ``coach/robot/<rid>/command`` whose ``gesture_seq`` reflects each one is
measured, beside the raw zenoh-python round trip (pub -> sub echo -> sub) in the same run,
and the service's internal share (receipt of the gesture -> publication of the first command
reflecting it, measured inside the service: waiting for the next tick boundary plus the tick).

``late_ticks_benchmark``: ``n_robots`` sessions stepped for ``duration_s``, the share of ticks
that completed after the next deadline.
"""

from __future__ import annotations

import json
import socket
import tempfile
import threading
import time

import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _percentiles(samples_s) -> dict:
    a = np.asarray(samples_s, dtype=float) * 1000.0
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "p50_ms": float(np.percentile(a, 50)),
        "p90_ms": float(np.percentile(a, 90)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "mean_ms": float(a.mean()),
    }


class _Fabric:
    """Router + host + sims in this process (closed by ``close``)."""

    def __init__(self, robots: list[tuple[str, str]], data_dir: str):
        from robot_sim.robots import load_robot
        from robot_sim.sim import RobotSimulator
        from server.wire.fabric import open_router, open_session
        from server.service.host import SessionsHost

        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.router = open_router(self.endpoint)
        self.sims = []
        self.sim_threads = []
        self.sim_sessions = []
        for model, rid in robots:
            zs = open_session(self.endpoint)
            sim = RobotSimulator(load_robot(model), rid, zs)
            t = threading.Thread(target=sim.run, name=f"sim-{rid}", daemon=True)
            t.start()
            self.sims.append(sim)
            self.sim_threads.append(t)
            self.sim_sessions.append(zs)
        self.host = SessionsHost(self.endpoint, data_dir, service_id="bench", meshcat=False)
        self.host.start()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not all(rid in self.host.alive for _, rid in robots):
            time.sleep(0.05)
        self.sessions = {}
        for model, rid in robots:
            reply = json.loads(self.host.call("session.create", {"body": {"robot_id": rid}}))
            if not reply["ok"]:
                raise RuntimeError(f"cannot create a session for {rid}: {reply['error']}")
            self.sessions[rid] = reply["result"]
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if all(self.host.by_robot[rid].commanding for _, rid in robots):
                break
            time.sleep(0.05)

    def close(self) -> None:
        self.host.close()
        for sim in self.sims:
            sim.stop()
        for t in self.sim_threads:
            t.join(timeout=2)
        for zs in self.sim_sessions:
            zs.close()
        self.router.close()


def gesture_latencies(client, rid: str, o, d, n_gestures: int, period_s: float, *, first_seq: int = 0) -> list[float]:
    """Publish ``n_gestures`` point gestures (``o``, ``d``) to robot ``rid`` every ``period_s``
    and return, in seconds, the time from each to the first ``coach/robot/<rid>/command``
    whose ``gesture_seq`` reflects it (gestures never reflected are missing from the list)."""
    from server.wire import keys
    from server.wire.fabric import payload_bytes

    sent: dict[int, float] = {}
    got: dict[int, float] = {}
    lock = threading.Lock()
    last_seen = [first_seq - 1]

    def on_command(sample) -> None:
        now = time.perf_counter()
        try:
            seq = json.loads(payload_bytes(sample)).get("gesture_seq")
        except Exception:
            return
        if seq is None or seq <= last_seen[0]:
            return
        with lock:
            for k in range(last_seen[0] + 1, seq + 1):
                if k in sent and k not in got:
                    got[k] = now
            last_seen[0] = seq

    sub = client.declare_subscriber(keys.robot_command(rid), on_command)
    pub = client.declare_publisher(keys.robot_gesture(rid), express=True)
    try:
        time.sleep(0.5)
        o, d = [float(v) for v in o], [float(v) for v in d]
        for k in range(first_seq, first_seq + n_gestures):
            payload = json.dumps({"v": 1, "kind": "point", "o": o, "d": d, "seq": k})
            with lock:
                sent[k] = time.perf_counter()
            pub.put(payload)
            time.sleep(period_s)
        time.sleep(0.2)
    finally:
        sub.undeclare()
        pub.undeclare()
    with lock:
        return [got[k] - sent[k] for k in sorted(got)]


def zenoh_round_trips(client, echo, n: int, period_s: float) -> list[float]:
    """The raw zenoh-python round trip, seconds: ``client`` pub -> ``echo`` sub -> ``echo`` pub
    -> ``client`` sub, ``n`` pings every ``period_s`` (the baseline of ``gesture_latencies``)."""
    from server.wire.fabric import payload_bytes

    echo_pub = echo.declare_publisher("coach/bench/echo/out", express=True)
    echo_q: list = []
    cond = threading.Condition()

    def on_ping(sample) -> None:  # hand over to a thread: no zenoh API in the callback
        with cond:
            echo_q.append(payload_bytes(sample))
            cond.notify()

    stop = threading.Event()

    def echo_run() -> None:
        while not stop.is_set():
            with cond:
                while not echo_q and not stop.is_set():
                    cond.wait(0.1)
                items = echo_q[:]
                echo_q.clear()
            for item in items:
                echo_pub.put(item)

    et = threading.Thread(target=echo_run, daemon=True)
    et.start()
    echo_sub = echo.declare_subscriber("coach/bench/echo/in", on_ping)
    rtt_got: dict[int, float] = {}

    def on_pong(sample) -> None:
        rtt_got[int(payload_bytes(sample))] = time.perf_counter()

    pong_sub = client.declare_subscriber("coach/bench/echo/out", on_pong)
    ping_pub = client.declare_publisher("coach/bench/echo/in", express=True)
    rtt_sent = {}
    try:
        time.sleep(0.5)
        for k in range(n):
            rtt_sent[k] = time.perf_counter()
            ping_pub.put(str(k))
            time.sleep(period_s)
        time.sleep(0.2)
    finally:
        stop.set()
        et.join(timeout=1)
        for e in (echo_sub, pong_sub, ping_pub, echo_pub):
            e.undeclare()
    return [rtt_got[k] - rtt_sent[k] for k in sorted(rtt_got) if k in rtt_sent]


def latency_figures(service: list[float], raw: list[float], n_gestures: int) -> dict:
    """Percentiles of gesture-to-command and raw round trip, and what the service adds."""
    svc = _percentiles(service)
    rt = _percentiles(raw)
    return {
        "gesture_to_command": svc,
        "zenoh_round_trip": rt,
        "service_added_p50_ms": svc.get("p50_ms", float("nan")) - rt.get("p50_ms", float("nan")),
        "service_added_p99_ms": svc.get("p99_ms", float("nan")) - rt.get("p99_ms", float("nan")),
        "lost": n_gestures - svc.get("n", 0),
    }


def latency_benchmark(n_gestures: int = 2000, *, period_s: float = 0.01, robot: str = "planar3") -> dict:
    """Gesture on zenoh -> first joint command reflecting it, and the raw zenoh round trip."""
    from server.wire.fabric import open_session

    rid = "bench1"
    with tempfile.TemporaryDirectory(prefix="dmp-coach-bench-") as data_dir:
        fab = _Fabric([(robot, rid)], data_dir)
        client = open_session(fab.endpoint)
        echo = open_session(fab.endpoint)
        try:
            s = fab.host.by_robot[rid]
            x = s.robot.ee_position(s.loop.dmp.y)
            o = [float(x[0]), float(x[1] - 0.2)] + ([float(x[2])] if s.task_dim == 3 else [])
            dvec = [0.0, 1.0] + ([0.0] if s.task_dim == 3 else [])
            service = gesture_latencies(client, rid, o, dvec, n_gestures, period_s)
            raw = zenoh_round_trips(client, echo, n_gestures, period_s)
            internal = list(s.gesture_latencies)
            state = s.state()
        finally:
            client.close()
            echo.close()
            fab.close()
    figures = latency_figures(service, raw, n_gestures)
    return {
        "benchmark": "latency",
        "robot": robot,
        "n_gestures": n_gestures,
        "gesture_period_s": period_s,
        "control_period_ms": 1000.0 * s.dt,
        "gesture_to_command": figures["gesture_to_command"],
        "zenoh_round_trip": figures["zenoh_round_trip"],
        "service_internal": _percentiles(internal),
        "service_added_p50_ms": figures["service_added_p50_ms"],
        "service_added_p99_ms": figures["service_added_p99_ms"],
        "lost": figures["lost"],
        "late_ticks": state["late_ticks"],
        "ticks": state["ticks"],
    }


def late_ticks_benchmark(duration_s: float = 60.0, n_robots: int = 2, *, robots: list[str] | None = None) -> dict:
    """Share of late ticks with ``n_robots`` sessions running for ``duration_s``."""
    models = robots or [("planar3", "talos_left_arm")[i % 2] for i in range(n_robots)]
    pairs = [(m, f"bench{i + 1}") for i, m in enumerate(models)]
    with tempfile.TemporaryDirectory(prefix="dmp-coach-bench-") as data_dir:
        fab = _Fabric(pairs, data_dir)
        try:
            start = {rid: (fab.host.by_robot[rid].ticks, fab.host.by_robot[rid].late_ticks) for _, rid in pairs}
            time.sleep(duration_s)
            per = {}
            for model, rid in pairs:
                s = fab.host.by_robot[rid]
                ticks = s.ticks - start[rid][0]
                late = s.late_ticks - start[rid][1]
                per[rid] = {
                    "model": model,
                    "ticks": ticks,
                    "late_ticks": late,
                    "late_share": late / max(ticks, 1),
                    "max_lateness_ms": 1000.0 * s.max_lateness,
                    "expected_ticks": int(round(duration_s / s.dt)),
                }
        finally:
            fab.close()
    total = sum(p["ticks"] for p in per.values())
    late = sum(p["late_ticks"] for p in per.values())
    return {
        "benchmark": "late_ticks",
        "duration_s": duration_s,
        "n_robots": len(pairs),
        "ticks": total,
        "late_ticks": late,
        "late_share": late / max(total, 1),
        "sessions": per,
    }


if __name__ == "__main__":  # pragma: no cover
    import sys

    which = sys.argv[1] if len(sys.argv) > 1 else "latency"
    if which == "latency":
        print(json.dumps(latency_benchmark(int(sys.argv[2]) if len(sys.argv) > 2 else 2000), indent=2))
    else:
        print(json.dumps(late_ticks_benchmark(float(sys.argv[2]) if len(sys.argv) > 2 else 60.0), indent=2))
