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

from server.bench.common import HOST, BenchError, cpu_seconds, free_port, percentiles, run_coroutine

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


class _Http:
    """A minimal HTTP/1.1 keep-alive client (one connection, one request at a time)."""

    def __init__(self, port: int, headers: dict[str, str] | None = None):
        self.port = port
        self.extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())

    async def __aenter__(self):
        self.reader, self.writer = await asyncio.open_connection(HOST, self.port)
        return self

    async def __aexit__(self, *exc):
        self.writer.close()

    async def request(self, method: str, path: str, body=None) -> tuple[int, bytes]:
        data = b"" if body is None else json.dumps(body).encode()
        head = (
            f"{method} {path} HTTP/1.1\r\nHost: {HOST}:{self.port}\r\n{self.extra}"
            f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n\r\n"
        )
        self.writer.write(head.encode() + data)
        line = await self.reader.readline()
        if not line:
            raise ConnectionResetError(f"{method} {path}: the API closed the connection")
        status = int(line.split()[1])
        length = None
        while True:
            line = await self.reader.readline()
            if line in (b"\r\n", b""):
                break
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        if length is None:
            raise BenchError(f"{method} {path}: answer without Content-Length")
        return status, await self.reader.readexactly(length)


async def _json(port: int, method: str, path: str, body=None, token: str | None = None):
    async with _Http(port, {"Authorization": f"Bearer {token}"} if token else None) as http:
        status, data = await http.request(method, path, body)
    if status >= 300:
        raise BenchError(f"{method} {path}: {status} {data[:200].decode(errors='replace')}")
    return json.loads(data)


async def _rest_rpcs(port: int) -> float | None:
    """The API's count of REST gesture RPCs (``/metrics``), None if not there."""
    async with _Http(port) as http:
        status, data = await http.request("GET", "/metrics")
    m = _REST_RPCS.search(data) if status == 200 else None
    return float(m.group(1)) if m else None


async def _until(predicate, timeout: float, what: str, period: float = 0.2):
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if asyncio.iscoroutine(value):
            value = await value
        if value:
            return value
        if time.monotonic() > end:
            raise BenchError(f"timed out after {timeout:g} s waiting for {what}")
        await asyncio.sleep(period)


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


async def _websocket_phase(
    api_port: int, sid: str, token: str, commands: dict, n_watchers: int, rate_hz: float, duration_s: float
) -> dict:
    import websockets

    url = f"ws://{HOST}:{api_port}/api/sessions/{sid}/ws"
    stats = [{"connected": 0, "telemetry": 0, "dropped": 0} for _ in range(n_watchers)]
    watchers = [asyncio.create_task(_watch(url, s)) for s in stats]
    try:

        async def all_connected():
            for w in watchers:
                if w.done() and w.exception() is not None:
                    raise BenchError(f"a watcher failed: {w.exception()!r}")
            return all(s["connected"] for s in stats)

        await _until(all_connected, 60, f"{n_watchers} watchers to connect")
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
            await _until(
                lambda: answers["accepted"] + answers["dropped"] + answers["refused"] >= n,
                30,
                "the answers to every gesture",
                0.05,
            )
            await asyncio.sleep(0.2)  # the last commands
            reader.cancel()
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
    except BaseException:
        for w in watchers:
            w.cancel()
        raise


async def _rest_phase(api_port: int, sid: str, token: str, clients: int, count: int) -> dict:
    per = [count // clients + (1 if i < count % clients else 0) for i in range(clients)]
    latencies: list[float] = []
    statuses: dict[int, int] = {}
    path = f"/api/sessions/{sid}/gestures"

    reconnects = [0]

    async def client(n: int, base: int):
        i = 0
        while i < n:
            async with _Http(api_port, {"Authorization": f"Bearer {token}"}) as http:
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


async def _bench(
    api_port: int,
    zsession,
    robot_id: str,
    pids: dict[str, int],
    watchers: int,
    rate_hz: float,
    duration_s: float,
    rest_clients: int,
    rest_count: int,
) -> dict:
    from server.api.gateway import _callback
    from server.wire import keys

    created = await _json(api_port, "POST", "/api/sessions", {"robot_id": robot_id})
    sid, token = created["session"]["session_id"], created["coach_token"]

    async def commanding():
        return (await _json(api_port, "GET", f"/api/sessions/{sid}"))["commanding"]

    await _until(commanding, 60, "the session to command its robot")
    await _json(api_port, "POST", f"/api/sessions/{sid}/coaching/start", token=token)
    commands: dict[int, float] = {}
    lock = threading.Lock()

    def on_command(sample) -> None:  # zenoh thread: the first command of each gesture_seq
        t = time.perf_counter()
        m = _GESTURE_SEQ.search(sample.payload.to_bytes())
        if m is not None:
            k = int(m.group(1))
            if k not in commands:
                with lock:
                    commands.setdefault(k, t)

    sub = zsession.declare_subscriber(keys.robot_command(robot_id), _callback(on_command, None))
    rss = {"start": _rss_mb(pids["api"])}
    cpu = _CpuMeter(pids)
    try:
        cpu.start()
        ws, watcher_tasks = await _websocket_phase(api_port, sid, token, commands, watchers, rate_hz, duration_s)
        ws["cpu_cores"] = cpu.stop()
        rss["middle"] = _rss_mb(pids["api"])
        rpcs0 = await _rest_rpcs(api_port)
        cpu.start()
        rest = await _rest_phase(api_port, sid, token, rest_clients, rest_count)
        rest["cpu_cores"] = cpu.stop()
        rpcs1 = await _rest_rpcs(api_port)
        # concurrent requests of one session joined into one RPC by the API (GestureCoalescer)
        rest["rpcs"] = None if rpcs0 is None or rpcs1 is None else int(rpcs1 - rpcs0)
        rest["requests_per_rpc"] = round(rest_count / rest["rpcs"], 2) if rest["rpcs"] else None
        rest["watchers_connected"] = sum(1 for w in watcher_tasks if not w.done())
        rss["end"] = _rss_mb(pids["api"])
        for w in watcher_tasks:
            w.cancel()
        await asyncio.gather(*watcher_tasks, return_exceptions=True)
    finally:
        sub.undeclare()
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
    from server.stack.commands import build_plan
    from server.stack.supervisor import ChildDied, Supervisor
    from server.wire.credentials import ensure_credentials
    from server.wire.fabric import open_session

    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="dmp-coach-bench-api-") as tmp:
        data = Path(tmp) / "data"
        creds = ensure_credentials(data)  # as `up` does at its first start
        zport, aport = free_port(), free_port()
        plan = build_plan(
            data_dir=data, api_port=aport, zenoh_port=zport, robots=[robot], meshcat=False, meshcat_port=7000
        )
        log_path = Path(tmp) / "stack.log"
        with open(log_path, "w") as log:
            sup = Supervisor(out=log)
            zsession = None
            try:
                for spec in plan:
                    sup.start(spec)
                pids = {spec.name.split()[0]: proc.pid for spec, proc in sup.children}
                observer = creds.of("observer")
                zsession = open_session(f"tcp/{HOST}:{zport}", user=observer.user, password=observer.password)
                figures = run_coroutine(
                    asyncio.wait_for(
                        _bench(
                            aport,
                            zsession,
                            robot,
                            {k: pids[k] for k in ("api", "service", "sim", "router")},
                            watchers,
                            rate_hz,
                            duration_s,
                            rest_clients,
                            rest_count,
                        ),
                        timeout_s,
                    )
                )
            except (ChildDied, TimeoutError, asyncio.TimeoutError, OSError, BenchError, ValueError) as exc:
                log.flush()
                import shutil

                shutil.copy(log_path, FAILED_LOG)
                raise BenchError(f"{type(exc).__name__}: {exc} (the processes' log: {FAILED_LOG})") from None
            finally:
                if zsession is not None:
                    zsession.close()
                sup.stop_all()
    return {
        "benchmark": "api",
        "robot": robot,
        "watchers": watchers,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        **figures,
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_start": [round(v, 2) for v in load_start],
            "loadavg_end": [round(v, 2) for v in os.getloadavg()],
        },
    }
