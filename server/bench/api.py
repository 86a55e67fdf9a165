"""``dmp-coach bench api``: the REST and WebSocket doors under load, on the real deployment.

The processes of ``dmp-coach up`` (router, service, one simulated robot, API; its plan and
credentials, ``server.stack.commands.build_plan``) run as separate processes in a temporary
data dir, under a ``Supervisor`` that always stops them. Then, in this process:

1. ``watchers`` WebSocket watchers of one session read everything they are sent, while one
   coach socket streams point gestures with ``seq`` at ``rate_hz`` for ``duration_s``: the
   gesture-to-command latency is the time from sending gesture ``k`` to the first command on
   ``coach/robot/<rid>/command`` (a zenoh subscriber here, observer identity) whose
   ``gesture_seq`` is ``k``.
2. ``rest_clients`` concurrent HTTP/1.1 keep-alive clients post ``rest_count`` single
   gestures in all (watchers still connected): requests/s and latency percentiles, and how
   many RPCs the API sent for them (``requests_per_rpc``: requests of one event-loop turn
   are joined, ``server.api.gateway.GestureCoalescer``).
3. The API's resident memory at the start, between the phases and at the end; CPU cores
   used per process per phase; the machine's load average.

Figures are reported, never asserted. One JSON object.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import statistics
import tempfile
import threading
import time
from pathlib import Path

from server.bench.common import HOST, BenchError, cpu_seconds, percentiles, run_coroutine
from server.bench.up import Http, api_call, machine_figures, poll_until, up_processes

_GESTURE_SEQ = re.compile(rb'"gesture_seq":\s*(\d+)')
_REST_RPCS = re.compile(rb'^dmp_coach_api_gesture_rpcs_total\{door="rest"\} (\S+)$', re.M)


#: Where the processes' log of a failed run is kept.
FAILED_LOG = Path(tempfile.gettempdir()) / "dmp-coach-bench-api.log"


def _rss_mb(pid: int) -> float | None:
    """Resident set size of ``pid`` in MiB, None if unknown."""
    import psutil

    try:
        return psutil.Process(pid).memory_info().rss / 2**20
    except psutil.Error:
        return None


class _CpuMeter:
    """CPU cores used by each process between ``start`` and ``stop``."""

    def __init__(self, pids: dict[str, int]):
        self.pids = pids

    def start(self):
        self.t0, self.c0 = time.monotonic(), cpu_seconds(self.pids)

    def stop(self) -> dict[str, float | None]:
        wall = max(time.monotonic() - self.t0, 1e-9)
        c1 = cpu_seconds(self.pids)
        return {
            n: None if c1[n] is None or self.c0[n] is None else round((c1[n] - self.c0[n]) / wall, 3) for n in self.pids
        }


async def _rest_rpcs(port: int) -> float | None:
    """The API's count of REST gesture RPCs (``/metrics``), None if not there."""
    async with Http(port) as http:
        status, data = await http.request("GET", "/metrics")
    m = _REST_RPCS.search(data) if status == 200 else None
    return float(m.group(1)) if m else None


def _gesture(seq: int) -> dict:
    return {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0], "seq": seq}


async def _watch(url: str, stats: dict):
    """A watcher: reads everything, counts telemetry and the drops it is told of."""
    import websockets

    async with websockets.connect(url, compression=None, max_size=None, open_timeout=30) as ws:
        await ws.send(json.dumps({"token": None}))
        stats["connected"] += 1
        async for text in ws:
            if text.startswith('{"type":"telemetry"'):
                stats["telemetry"] += 1
            elif text.startswith('{"type":"state"'):
                stats["dropped"] = json.loads(text)["telemetry_dropped_total"]


async def _connected_watchers(url: str, n_watchers: int) -> tuple[list, list[dict]]:
    """``n_watchers`` watchers of the session at ``url``, once all are connected: their tasks
    and their counts (cancelled if they do not all connect)."""
    stats = [{"connected": 0, "telemetry": 0, "dropped": 0} for _ in range(n_watchers)]
    watchers = [asyncio.create_task(_watch(url, s)) for s in stats]

    async def all_connected():
        for w in watchers:
            if w.done() and w.exception() is not None:
                raise BenchError(f"a watcher failed: {w.exception()!r}")
        return all(s["connected"] for s in stats)

    try:
        await poll_until(all_connected, 60, f"{n_watchers} watchers to connect")
    except BaseException:
        for w in watchers:
            w.cancel()
        raise
    return watchers, stats


async def _stream_gestures(url: str, token: str, rate_hz: float, duration_s: float) -> tuple[dict, dict[int, float]]:
    """A coach socket streams gestures with ``seq`` at ``rate_hz`` for ``duration_s``: the
    answers it got, and when each gesture was sent (``time.perf_counter``)."""
    import websockets

    answers = {"accepted": 0, "dropped": 0, "refused": 0, "acks": 0}
    sent: dict[int, float] = {}
    async with websockets.connect(url, compression=None, max_size=None, open_timeout=30) as coach:
        await coach.send(json.dumps({"token": token}))
        hello = json.loads(await coach.recv())
        if hello.get("role") != "coach":
            raise BenchError(f"the coach socket was not accepted as coach: {hello}")

        async def read_answers():
            async for text in coach:
                if text.startswith('{"type":"gestures"'):
                    msg = json.loads(text)
                    answers["accepted"] += msg["accepted"]
                    answers["dropped"] += msg["dropped"]
                    answers["acks"] += 1
                elif text.startswith('{"type":"error"'):
                    answers["refused"] += json.loads(text).get("refused", 0)

        reader = asyncio.create_task(read_answers())
        period = 1.0 / rate_hz
        n = max(int(duration_s * rate_hz), 1)
        t0 = time.perf_counter()
        for k in range(n):
            delay = t0 + k * period - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            sent[k] = time.perf_counter()
            await coach.send(json.dumps({"type": "gesture", "gesture": _gesture(k)}))
        await poll_until(
            lambda: answers["accepted"] + answers["dropped"] + answers["refused"] >= n,
            30,
            "the answers to every gesture",
            0.05,
        )
        await asyncio.sleep(0.2)  # the last commands
        reader.cancel()
    return answers, sent


async def _websocket_phase(
    api_port: int, sid: str, token: str, commands: dict, n_watchers: int, rate_hz: float, duration_s: float
) -> dict:
    url = f"ws://{HOST}:{api_port}/api/sessions/{sid}/ws"
    watchers, stats = await _connected_watchers(url, n_watchers)
    try:
        answers, sent = await _stream_gestures(url, token, rate_hz, duration_s)
    except BaseException:
        for w in watchers:
            w.cancel()
        raise
    latencies = [commands[k] - t for k, t in sent.items() if k in commands and commands[k] >= t]
    frames = [s["telemetry"] for s in stats]
    return {
        "gestures_sent": len(sent),
        "answers": answers,
        "commands_matched": len(latencies),
        "gesture_to_command": percentiles(latencies),
        "watcher_telemetry_frames": {"min": min(frames), "median": statistics.median(frames), "max": max(frames)},
        "watcher_frames_dropped_reported": sum(s["dropped"] for s in stats),
    }, watchers


async def _rest_phase(api_port: int, sid: str, token: str, clients: int, count: int) -> dict:
    per = [count // clients + (1 if i < count % clients else 0) for i in range(clients)]
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    path = f"/api/sessions/{sid}/gestures"

    reconnects = [0]

    async def client(n: int, base: int):
        i = 0
        while i < n:
            async with Http(api_port, {"Authorization": f"Bearer {token}"}) as http:
                try:
                    while i < n:
                        t = time.perf_counter()
                        status, _ = await http.request("POST", path, {"gestures": [_gesture(10_000_000 + base + i)]})
                        latencies.append(time.perf_counter() - t)
                        statuses[status] = statuses.get(status, 0) + 1
                        i += 1
                except ConnectionResetError:  # closed by the server: counted, a new connection
                    reconnects[0] += 1
                    if reconnects[0] > 10 * clients:
                        raise BenchError("the API keeps closing the REST connections") from None

    t0 = time.perf_counter()
    await asyncio.gather(*(client(n, sum(per[:i])) for i, n in enumerate(per)))
    wall = time.perf_counter() - t0
    return {
        "clients": clients,
        "requests": count,
        "statuses": {str(k): v for k, v in sorted(statuses.items())},
        "wall_s": round(wall, 3),
        "requests_per_s": round(count / wall, 1),
        "reconnects": reconnects[0],
        "latency": percentiles(latencies),
    }


class _FirstCommands:
    """When the first command of each ``gesture_seq`` reached this process (``time.perf_counter``),
    from a zenoh subscriber to the robot's commands until ``close``."""

    def __init__(self, zsession, robot_id: str):
        from server.api.gateway import _callback
        from server.wire import keys

        self.at: dict[int, float] = {}
        self._lock = threading.Lock()
        self._sub = zsession.declare_subscriber(keys.robot_command(robot_id), _callback(self._command, None))

    def _command(self, sample) -> None:  # zenoh thread
        t = time.perf_counter()
        m = _GESTURE_SEQ.search(sample.payload.to_bytes())
        if m is not None:
            k = int(m.group(1))
            if k not in self.at:
                with self._lock:
                    self.at.setdefault(k, t)

    def close(self) -> None:
        self._sub.undeclare()


async def _coached_session(api_port: int, robot_id: str) -> tuple[str, str]:
    """A session of ``robot_id``, commanding it and coached: its id and coach token."""
    created = await api_call(api_port, "POST", "/api/sessions", {"robot_id": robot_id})
    sid, token = created["session"]["session_id"], created["coach_token"]

    async def commanding():
        return (await api_call(api_port, "GET", f"/api/sessions/{sid}"))["commanding"]

    await poll_until(commanding, 60, "the session to command its robot")
    await api_call(api_port, "POST", f"/api/sessions/{sid}/coaching/start", token=token)
    return sid, token


async def _phases(
    api_port: int, sid: str, token: str, commands: dict, pids: dict[str, int], rss: dict, load: dict
) -> tuple[dict, dict]:
    """The WebSocket phase, then the REST phase with the watchers still connected; ``rss``
    takes the API's memory between them and at the end."""
    cpu = _CpuMeter(pids)
    cpu.start()
    ws, watcher_tasks = await _websocket_phase(
        api_port, sid, token, commands, load["watchers"], load["rate_hz"], load["duration_s"]
    )
    ws["cpu_cores"] = cpu.stop()
    rss["middle"] = _rss_mb(pids["api"])
    rpcs0 = await _rest_rpcs(api_port)
    cpu.start()
    rest = await _rest_phase(api_port, sid, token, load["rest_clients"], load["rest_count"])
    rest["cpu_cores"] = cpu.stop()
    rpcs1 = await _rest_rpcs(api_port)
    # concurrent requests of one session joined into one RPC by the API (GestureCoalescer)
    rest["rpcs"] = None if rpcs0 is None or rpcs1 is None else int(rpcs1 - rpcs0)
    rest["requests_per_rpc"] = round(load["rest_count"] / rest["rpcs"], 2) if rest["rpcs"] else None
    rest["watchers_connected"] = sum(1 for w in watcher_tasks if not w.done())
    rss["end"] = _rss_mb(pids["api"])
    for w in watcher_tasks:
        w.cancel()
    await asyncio.gather(*watcher_tasks, return_exceptions=True)
    return ws, rest


async def _bench(api_port: int, zsession, robot_id: str, pids: dict[str, int], load: dict) -> dict:
    """Both phases on a coached session of ``robot_id``; ``load``: ``api_benchmark``'s
    ``watchers``, ``rate_hz``, ``duration_s``, ``rest_clients`` and ``rest_count``."""
    sid, token = await _coached_session(api_port, robot_id)
    commands = _FirstCommands(zsession, robot_id)
    rss = {"start": _rss_mb(pids["api"])}
    try:
        ws, rest = await _phases(api_port, sid, token, commands.at, pids, rss, load)
    finally:
        commands.close()
    p99 = ws["gesture_to_command"].get("p99_ms")
    return {
        "websocket": ws,
        "rest": rest,
        "api_rss_mib": {k: None if v is None else round(v, 1) for k, v in rss.items()},
        "targets": {
            "ws_gesture_to_command_p99_below_20ms": p99 is not None and p99 < 20.0,
            "rest_at_least_500_per_s": rest["requests_per_s"] >= 500.0,
            "rest_p99_below_50ms": rest["latency"].get("p99_ms", float("inf")) < 50.0,
        },
    }


def api_benchmark(
    watchers: int = 50,
    rate_hz: float = 50.0,
    duration_s: float = 10.0,
    rest_clients: int = 8,
    rest_count: int = 4000,
    robot: str = "planar3",
    timeout_s: float = 600.0,
) -> dict:
    """Run the benchmark (see the module docstring); ``BenchError`` when it cannot run."""
    load_start = os.getloadavg()
    load = dict(
        watchers=watchers, rate_hz=rate_hz, duration_s=duration_s, rest_clients=rest_clients, rest_count=rest_count
    )
    with up_processes([robot], "dmp-coach-bench-api-", FAILED_LOG) as up:
        by_kind = {name.split()[0]: pid for name, pid in up.pids.items()}
        pids = {k: by_kind[k] for k in ("api", "service", "sim", "router")}
        figures = run_coroutine(asyncio.wait_for(_bench(up.api_port, up.observer, robot, pids, load), timeout_s))
    return {
        "benchmark": "api",
        "robot": robot,
        "watchers": watchers,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        **figures,
        "machine": machine_figures(load_start),
    }
