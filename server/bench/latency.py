"""Latency measurements on the real fabric, shared by ``bench latency``, ``bench scale`` and
``bench api`` (figures printed, never asserted).

``gesture_latencies``: point gestures with a sequence number are published on
``coach/robot/<rid>/gesture``; the time to the first ``coach/robot/<rid>/command`` whose
``gesture_seq`` reflects each one is measured. ``zenoh_round_trips``: the raw zenoh-python
round trip (pub -> sub echo -> sub) in the same run, as the baseline.
"""

from __future__ import annotations

import json
import threading
import time

from server.bench.common import percentiles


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
    svc = percentiles(service)
    rt = percentiles(raw)
    return {
        "gesture_to_command": svc,
        "zenoh_round_trip": rt,
        "service_added_p50_ms": svc.get("p50_ms", float("nan")) - rt.get("p50_ms", float("nan")),
        "service_added_p99_ms": svc.get("p99_ms", float("nan")) - rt.get("p99_ms", float("nan")),
        "lost": n_gestures - svc.get("n", 0),
    }
