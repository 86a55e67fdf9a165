"""``dmp-coach bench soak``: the stack of ``up`` coached for minutes, figures per minute.

The processes of ``dmp-coach up`` (router, service, one sim per default robot, API; its plan
and credentials, ``server.stack.commands.build_plan``) run as separate processes in a
temporary data dir under a ``Supervisor`` that always stops them. In this process, for
``minutes``:

- every session (one per robot) is coached over REST: a point gesture every ``1/rate_hz`` s
  (a push in fitted to its own path and task space, :func:`push_in_gesture`) on absolute times (a late request skips the slots it missed, it does not burst), each
  request timed;
- ``watchers`` WebSocket watchers (spread over the sessions) read everything they are sent;
- every ``step_s`` seconds each session's step ends (``coaching/stop``) and the next begins;
- an observer zenoh session timestamps every joint command of every robot.

Per minute: REST latency (p50, p99, max) and non-2xx answers, the largest gap between two
telemetry frames of a watcher and between two commands, per session late ticks (the
session's counters), recording size and what the cap dropped, resident memory and open
descriptors per process, the service's collector runs, the machine's dirty and writeback page
cache. Every gap or request over
``STALL_S`` (100 ms) is listed as a stall with its time, source and session, beside what
changed in that minute (recording segments and dropped chunks, collections). At the end: the
sims' commands per robot tick (their ``sim stats`` log lines) and the recording bytes per
30 s per robot before the cap. Figures are reported, never asserted. One JSON object.
"""

from __future__ import annotations

import asyncio
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from server.bench.common import HOST, BenchError, percentiles, run_coroutine
from server.bench.reports import command_summary, sim_command_figures
from server.bench.up import Http, api_call, machine_figures, poll_until, up_processes

#: A request or a gap longer than this is a stall, s.
STALL_S = 0.1
MINUTE_S = 60.0
MIN_MINUTES, MAX_MINUTES = 0.05, 600.0
ROBOTS = ("planar3", "talos_left_arm")
FAILED_LOG = Path(tempfile.gettempdir()) / "dmp-coach-bench-soak.log"


def check_minutes(minutes: float) -> float:
    """``minutes`` within [``MIN_MINUTES``, ``MAX_MINUTES``] (``ValueError`` otherwise)."""
    if not (isinstance(minutes, (int, float)) and MIN_MINUTES <= minutes <= MAX_MINUTES):
        raise ValueError(f"--minutes must be within [{MIN_MINUTES:g}, {MAX_MINUTES:g}], got {minutes!r}")
    return float(minutes)


class Minutes:
    """What happened in each minute since ``t0`` (thread-safe: zenoh callbacks write too)."""

    def __init__(self, t0: float, minute_s: float = MINUTE_S):
        self.t0, self.minute_s = t0, minute_s
        self.lock = threading.Lock()
        self.bins: dict[int, dict] = {}
        self.stalls: list[dict] = []

    def bin(self, t: float) -> dict:
        k = int((t - self.t0) // self.minute_s)
        b = self.bins.get(k)
        if b is None:
            b = self.bins[k] = {
                "rest_s": [],
                "rest_errors": 0,
                "rest_status": {},
                "telemetry_gap_s": 0.0,
                "command_gap_s": 0.0,
                "telemetry": 0,
                "commands": 0,
            }
        return b

    def request(self, t: float, seconds: float, status: int, session: str) -> None:
        with self.lock:
            b = self.bin(t)
            b["rest_s"].append(seconds)
            if not 200 <= status < 300:
                b["rest_errors"] += 1
                b["rest_status"][str(status)] = b["rest_status"].get(str(status), 0) + 1
            if seconds > STALL_S:
                self._stall(t - seconds, seconds, "rest", session)

    def gap(self, kind: str, t: float, seconds: float, session: str) -> None:
        """A gap of ``seconds`` before a telemetry frame or a command arriving at ``t``."""
        with self.lock:
            b = self.bin(t)
            key = f"{kind}_gap_s"
            b[key] = max(b[key], seconds)
            b["telemetry" if kind == "telemetry" else "commands"] += 1
            if seconds > STALL_S:
                self._stall(t - seconds, seconds, kind, session)

    def _stall(self, start: float, seconds: float, source: str, session: str) -> None:
        self.stalls.append(
            {
                "t_s": round(start - self.t0, 3),
                "minute": int((start - self.t0) // self.minute_s),
                "duration_ms": round(1000 * seconds, 1),
                "source": source,
                "session": session,
            }
        )


class _Gaps:
    """The largest gap between consecutive events of one stream, into ``Minutes``."""

    def __init__(self, minutes: Minutes, kind: str, session: str):
        self.minutes, self.kind, self.session = minutes, kind, session
        self.last: float | None = None

    def __call__(self) -> None:
        t = time.monotonic()
        if self.last is not None:
            self.minutes.gap(self.kind, t, t - self.last, self.session)
        self.last = t


def process_figures(pids: dict[str, int]) -> dict[str, dict]:
    """Resident memory (MiB) and open descriptors of each process (None where unknown)."""
    import psutil

    out = {}
    for name, pid in pids.items():
        try:
            p = psutil.Process(pid)
            out[name] = {"rss_mib": round(p.memory_info().rss / 2**20, 1), "fds": p.num_fds()}
        except psutil.Error:
            out[name] = {"rss_mib": None, "fds": None}
    return out


def dirty_pages_mb() -> dict[str, float | None]:
    """The machine's page cache waiting for the disk (``Dirty``, ``Writeback`` of /proc/meminfo), MB:
    a stall that comes with a writeback wave points at the disk, not the code."""
    out: dict[str, float | None] = {"dirty": None, "writeback": None}
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                name, _, rest = line.partition(":")
                if name in ("Dirty", "Writeback"):
                    out[name.lower()] = round(int(rest.split()[0]) / 1024, 1)
    except (OSError, ValueError, IndexError):
        pass
    return out


def push_in_gesture(path: list[list[float]]) -> dict:
    """A point gesture for a session whose movement is ``path`` (task-space points, of the
    robot's own dimension): from half the path's radius outside its first point, towards its
    centre (a push in, as the paper's scenarios coach)."""
    points = np.asarray(path, dtype=float)
    centre = points.mean(axis=0)
    outward = points[0] - centre
    o = points[0] + 0.5 * outward
    d = -outward / (np.linalg.norm(outward) or 1.0)
    return {"kind": "point", "o": [round(float(v), 6) for v in o], "d": [round(float(v), 6) for v in d]}


async def _coach(port: int, session: dict, rate_hz: float, until: float, minutes: Minutes) -> None:
    """``session``'s gesture at ``rate_hz`` on absolute times, each request timed."""
    sid, token, body = session["session_id"], session["coach_token"], {"gestures": [session["gesture"]]}
    period, k, t_start = 1.0 / rate_hz, 0, time.monotonic()
    http = None
    try:
        while time.monotonic() < until:
            t0 = time.monotonic()
            try:
                if http is None:  # (again) after the API closed the connection: counted as 599
                    http = await Http(port, {"Authorization": f"Bearer {token}"}).__aenter__()
                status, _ = await http.request("POST", f"/api/sessions/{sid}/gestures", body)
            except (OSError, BenchError, ValueError, IndexError):
                status, http = 599, None
            t1 = time.monotonic()
            minutes.request(t1, t1 - t0, status, sid)
            k = max(k + 1, int((t1 - t_start) / period))  # skip the slots a slow request missed
            await asyncio.sleep(max(0.0, t_start + k * period - time.monotonic()))
    finally:
        if http is not None:
            await http.__aexit__(None, None, None)


async def _watch(url: str, gaps: _Gaps) -> None:
    import websockets

    while True:
        try:
            async with websockets.connect(url, compression=None, max_size=None, open_timeout=30) as ws:
                await ws.send(json.dumps({"token": None}))
                async for text in ws:
                    if text.startswith('{"type":"telemetry"'):
                        gaps()
        except (OSError, websockets.WebSocketException):
            await asyncio.sleep(0.5)


async def _steps(port: int, sessions: dict[str, dict], step_s: float, until: float, errors: list) -> int:
    """End each session's step and begin the next every ``step_s`` seconds; how many ended
    (a refused call is listed in ``errors`` and the soak goes on)."""
    ended = 0
    while time.monotonic() + step_s < until:
        await asyncio.sleep(step_s)
        for s in sessions.values():
            for action in ("stop", "start"):
                try:
                    await api_call(
                        port, "POST", f"/api/sessions/{s['session_id']}/coaching/{action}", token=s["coach_token"]
                    )
                except (OSError, BenchError, ValueError) as exc:
                    errors.append(f"coaching/{action} of {s['session_id']}: {str(exc)[:200]}")
                    continue
                ended += action == "stop"
    return ended


async def _sample(port: int, sessions: dict[str, dict], pids: dict[str, int]) -> dict:
    """What the service and the processes report now."""
    states = {rid: await api_call(port, "GET", f"/api/sessions/{s['session_id']}") for rid, s in sessions.items()}
    health = await api_call(port, "GET", "/api/health")
    return {
        "t": time.monotonic(),
        "processes": process_figures(pids),
        "page_cache_mb": dirty_pages_mb(),
        "gc": (health.get("service") or {}).get("gc"),
        "sessions": {
            rid: {
                "ticks": st.get("ticks"),
                "late_ticks": st.get("late_ticks"),
                "drops": st.get("drops"),
                "recording": st.get("recording"),
            }
            for rid, st in states.items()
        },
    }


async def _sampler(
    port: int, sessions: dict[str, dict], pids: dict[str, int], minutes: Minutes, until: float, samples: list
) -> None:
    """A sample at the start and at the end of every minute (and at the end); a refused one is
    taken again (that minute is then a little longer), at most 5 times."""
    k = 0
    while True:
        wake = min(minutes.t0 + k * minutes.minute_s, until)
        await asyncio.sleep(max(0.0, wake - time.monotonic()))
        for attempt in range(5):
            try:
                samples.append(await _sample(port, sessions, pids))
                break
            except (OSError, BenchError, ValueError):
                await asyncio.sleep(1.0)
        if wake >= until:
            return
        k += 1


async def _recording_events(port: int, sessions: dict[str, dict], until: float, minutes: Minutes) -> list[dict]:
    """Every second: when a session's recording opened a segment or the cap dropped chunks."""
    events, last = [], {}
    while time.monotonic() < until:
        await asyncio.sleep(1.0)
        for rid, s in sessions.items():
            try:
                rec = (await api_call(port, "GET", f"/api/sessions/{s['session_id']}")).get("recording") or {}
            except (OSError, BenchError, ValueError):
                continue
            now = (rec.get("segments_opened", rec.get("segments")), rec.get("dropped_chunks"))
            if rid in last and now != last[rid]:
                events.append(
                    {
                        "t_s": round(time.monotonic() - minutes.t0, 1),
                        "session": rid,
                        "segments": now[0],
                        "dropped_chunks": now[1],
                        "page_cache_mb": dirty_pages_mb(),
                    }
                )
            last[rid] = now
    return events


def _annotate(stalls: list[dict], events: list[dict], within_s: float = 2.0) -> list[dict]:
    """Each stall with the recording events within ``within_s`` of it (a suspect)."""
    return [
        {**st, "recording_events_near": [e for e in events if abs(e["t_s"] - st["t_s"]) <= within_s]}
        for st in sorted(stalls, key=lambda st: st["t_s"])
    ]


def _minute_figures(minutes: Minutes, samples: list) -> list[dict]:
    """One entry per minute: the requests and gaps in it, the counters' change over it."""
    out = []
    for k, (a, b) in enumerate(zip(samples, samples[1:])):
        m = minutes.bins.get(
            k, {"rest_s": [], "rest_errors": 0, "rest_status": {}, "telemetry_gap_s": 0.0, "command_gap_s": 0.0}
        )
        rest = percentiles(m["rest_s"])
        sessions = {}
        for rid, sb in b["sessions"].items():
            sa = a["sessions"].get(rid, {})
            ticks = (sb.get("ticks") or 0) - (sa.get("ticks") or 0)
            late = (sb.get("late_ticks") or 0) - (sa.get("late_ticks") or 0)
            ra, rb = sa.get("recording") or {}, sb.get("recording") or {}
            sessions[rid] = {
                "ticks": ticks,
                "late_ticks": late,
                "late_share": round(late / ticks, 6) if ticks else None,
                "recording_mb": round((rb.get("bytes_on_disk") or 0) / 1e6, 2),
                "recording_segments": rb.get("segments"),
                "recording_dropped_chunks": (rb.get("dropped_chunks") or 0) - (ra.get("dropped_chunks") or 0),
                "missed_states": (rb.get("missed_states") or 0) - (ra.get("missed_states") or 0),
            }
        gc_a, gc_b = a.get("gc") or {}, b.get("gc") or {}
        collections = [
            y - x for x, y in zip(gc_a.get("collections") or [0, 0, 0], gc_b.get("collections") or [0, 0, 0])
        ]
        out.append(
            {
                "minute": k,
                "seconds": round(b["t"] - a["t"], 1),
                "rest": {
                    "n": rest["n"],
                    "p50_ms": rest.get("p50_ms"),
                    "p99_ms": rest.get("p99_ms"),
                    "max_ms": rest.get("max_ms"),
                    "non_2xx": m["rest_errors"],
                    "non_2xx_status": m["rest_status"],
                },
                "telemetry_max_gap_ms": round(1000 * m["telemetry_gap_s"], 1),
                "command_max_gap_ms": round(1000 * m["command_gap_s"], 1),
                "sessions": sessions,
                "processes": b["processes"],
                "page_cache_mb": b.get("page_cache_mb"),
                "service_gc": {"collections": collections, "pause_ms_max": gc_b.get("pause_ms_max")},
            }
        )
    return out


def _recording_rate(samples: list) -> dict[str, float | None]:
    """MB of recording per 30 s per robot, from the first minute (before any cap)."""
    if len(samples) < 2:
        return {}
    a, b = samples[0], samples[1]
    dt = b["t"] - a["t"]
    out = {}
    for rid, sb in b["sessions"].items():
        ra, rb = a["sessions"][rid].get("recording") or {}, sb.get("recording") or {}
        grown = (rb.get("bytes_on_disk") or 0) - (ra.get("bytes_on_disk") or 0)
        out[rid] = round(grown / dt * 30 / 1e6, 2) if dt > 0 and not rb.get("dropped_chunks") else None
    return out


async def _coached_sessions(port: int, robots: list[str]) -> dict[str, dict]:
    """A session per robot, each commanding its robot and coached: ``{"session_id",
    "coach_token", "gesture"}`` by robot id (the gesture fits the robot's task space)."""
    sessions = {}
    for rid in robots:
        created = await api_call(port, "POST", "/api/sessions", {"robot_id": rid})
        sessions[rid] = {"session_id": created["session"]["session_id"], "coach_token": created["coach_token"]}
    for rid, s in sessions.items():

        async def commanding(sid=s["session_id"]):
            return (await api_call(port, "GET", f"/api/sessions/{sid}"))["commanding"]

        await poll_until(commanding, 90, f"the session of {rid} to command its robot")
        await api_call(port, "POST", f"/api/sessions/{s['session_id']}/coaching/start", token=s["coach_token"])
        s["gesture"] = push_in_gesture(
            (await api_call(port, "GET", f"/api/sessions/{s['session_id']}/path"))["current"]
        )
    return sessions


def _command_gaps(zsession, robots: list[str], minutes: Minutes) -> list:
    """Subscribers that time every joint command of every robot into ``minutes`` (to undeclare)."""
    from server.api.gateway import _callback
    from server.wire import keys

    gaps = {rid: _Gaps(minutes, "command", rid) for rid in robots}
    return [
        zsession.declare_subscriber(keys.robot_command(rid), _callback(lambda _s, g=gaps[rid]: g(), None))
        for rid in robots
    ]


def _watchers(port: int, sessions: dict[str, dict], robots: list[str], watchers: int, minutes: Minutes) -> list:
    """``watchers`` WebSocket watchers spread over the sessions, as tasks (to cancel)."""
    return [
        asyncio.create_task(
            _watch(
                f"ws://{HOST}:{port}/api/sessions/{sessions[rid]['session_id']}/ws", _Gaps(minutes, "telemetry", rid)
            )
        )
        for i, rid in zip(range(watchers), robots * watchers)
    ]


async def _soak(
    port: int,
    zsession,
    robots: list[str],
    pids: dict[str, int],
    minutes_n: float,
    watchers: int,
    rate_hz: float,
    step_s: float,
    minute_s: float,
) -> dict:
    sessions = await _coached_sessions(port, robots)
    minutes = Minutes(time.monotonic(), minute_s)
    until = minutes.t0 + minutes_n * 60.0 * (minute_s / MINUTE_S)
    subs = _command_gaps(zsession, robots, minutes)
    tasks = _watchers(port, sessions, robots, watchers, minutes)
    samples: list = []
    errors: list = []
    try:
        coaches = [_coach(port, s, rate_hz, until, minutes) for s in sessions.values()]
        results = await asyncio.gather(
            _sampler(port, sessions, pids, minutes, until, samples),
            _steps(port, sessions, step_s, until, errors),
            _recording_events(port, sessions, until, minutes),
            *coaches,
        )
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for sub in subs:
            sub.undeclare()
    return {
        "sessions": sessions,
        "steps_ended": results[1],
        "errors": errors,
        "minutes": _minute_figures(minutes, samples),
        "stalls": _annotate(minutes.stalls, results[2]),
        "recording_events": results[2],
        "recording_mb_per_30s": _recording_rate(samples),
    }


def soak_benchmark(
    minutes: float = 10.0,
    watchers: int = 20,
    rate_hz: float = 50.0,
    step_s: float = 60.0,
    robots=ROBOTS,
    cap_mb: float | None = None,
    minute_s: float = MINUTE_S,
) -> dict:
    """Run the soak (see the module docstring); ``BenchError`` when it cannot run.

    ``cap_mb`` sets each session's recording cap (``DMP_COACH_RECORDING_CAP_MB``) to reach it
    sooner; ``minute_s`` shortens the "minute" of the figures (tests).
    """
    check_minutes(minutes)
    load_start = os.getloadavg()
    service_env = {} if cap_mb is None else {"DMP_COACH_RECORDING_CAP_MB": f"{cap_mb:g}"}
    with up_processes(robots, "dmp-coach-bench-soak-", FAILED_LOG, service_env) as up:
        figures = run_coroutine(
            _soak(up.api_port, up.observer, list(robots), up.pids, minutes, watchers, rate_hz, step_s, minute_s)
        )
        up.check()
    robots_figures = sim_command_figures(up.log_text)
    figures["commands_per_robot_tick"] = {"robots": robots_figures, **command_summary(robots_figures)}
    return {
        "benchmark": "soak",
        "minutes": minutes,
        "robots": list(robots),
        "watchers": watchers,
        "rate_hz": rate_hz,
        "step_s": step_s,
        "recording_cap_mb": cap_mb,
        "stall_threshold_ms": 1000 * STALL_S,
        **figures,
        "machine": machine_figures(load_start),
    }
