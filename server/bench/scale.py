"""``dmp-coach bench scale``: the real deployment under load, one robot count after another.

For each count N the stack runs as ``dmp-coach up`` runs it (``server.stack.commands.
build_plan``: the same router, service and simulator commands, credentials and environment),
each a separate process on free 127.0.0.1 ports, the simulated robots in two sim hosts::

    dmp-coach sim --robot planar3        --count ceil(N/2)  --id p     # p-1 ... (p alone if 1)
    dmp-coach sim --robot talos_left_arm --count floor(N/2) --id t

One session per robot is created over the service's RPC (``session.create``, as the API does),
and the first planar3 session is coached (``coaching.start``). Over the measured window
(``duration`` seconds) point gestures are published to the coached robot every 10 ms and the
time to the first joint command reflecting each one (``gesture_seq``) is taken
(``benchmarks.gesture_latencies``); the raw zenoh round trip follows in the same run
(``benchmarks.zenoh_round_trips``), under the same load. Reported per count:

- ``late_share``: late ticks / ticks due (run or skipped) of every session over the window,
  and the mean rate of the session ticks run (below the control rate when ticks were skipped);
- ``lateness_p99_ms`` and ``max_lateness_ms``: over the window, from the service loop's
  lateness histogram (read before and after it): the upper edge of the bin holding the 99th
  percentile, and of the highest bin reached (never above the largest lateness seen);
- ``cpu_cores``: CPU seconds per wall second over the window of each process (router,
  service, each sim host) and their total;
- ``service_us_per_session_tick``: the service scheduler's time per session-tick over the
  window (``health`` before and after it), its CPU share (``service_cpu_us_per_session_tick``)
  and its stages (``service_stage_us_per_session_tick``), the loop's counts of late starts and
  overruns (``service_loop``) and the collector's runs in the service (``service_gc``);
- the gesture-to-command latency, the raw round trip and their difference;
- ``sim_commands_per_tick``: the robots' ticks with 0, 1, 2, 3+ new commands since their sims
  started (their ``sim stats`` log lines), the share with at least one, superseded commands.

Every process is stopped when a count is done, also on Ctrl-C or an error.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from server.bench.common import HOST, BenchError, cpu_seconds, free_port
from server.bench.latency import gesture_latencies, latency_figures, zenoh_round_trips
from server.bench.reports import command_summary, scheduler_window, session_window, sim_command_figures

#: Most robots of one count: two sim hosts of at most 100 robots each.
MAX_ROBOTS = 200
MIN_DURATION_S, MAX_DURATION_S = 2.0, 3600.0
#: The two models, their id prefixes; planar3 takes the larger half.
HOSTS = (("planar3", "p"), ("talos_left_arm", "t"))
GESTURE_PERIOD_S = 0.01
WARM_UP_S = 2.0
SERVICE_ID = "bench"


def parse_robot_counts(text: str) -> list[int]:
    """``"1,10,25"`` -> ``[1, 10, 25]``; each count within [1, ``MAX_ROBOTS``] (``ValueError``)."""
    parts = [p.strip() for p in str(text).split(",")]
    if not parts or any(not p for p in parts):
        raise ValueError(f"--robots must be comma-separated robot counts like 1,10,25, got {text!r}")
    counts = []
    for p in parts:
        try:
            n = int(p)
        except ValueError:
            raise ValueError(f"--robots must be comma-separated robot counts like 1,10,25, got {text!r}") from None
        if not 1 <= n <= MAX_ROBOTS:
            raise ValueError(f"--robots: each count must be within [1, {MAX_ROBOTS}], got {n}")
        counts.append(n)
    return counts


def check_duration(duration: float) -> float:
    """The measured seconds per count, within [``MIN_DURATION_S``, ``MAX_DURATION_S``]."""
    if not (
        isinstance(duration, (int, float)) and math.isfinite(duration) and MIN_DURATION_S <= duration <= MAX_DURATION_S
    ):
        raise ValueError(f"--duration must be within [{MIN_DURATION_S:g}, {MAX_DURATION_S:g}] s, got {duration!r}")
    return float(duration)


def split_robots(n: int) -> list[tuple[str, str, int]]:
    """``(model, id prefix, count)`` of each sim host for ``n`` robots (about half each)."""
    counts = (n - n // 2, n // 2)
    return [(model, prefix, c) for (model, prefix), c in zip(HOSTS, counts) if c > 0]


def host_robot_ids(prefix: str, count: int) -> list[str]:
    from server.wire.keys import robot_ids

    return robot_ids(prefix, count)


def _set_option(argv: list[str], option: str, value: str) -> list[str]:
    """``argv`` with the value after ``option`` replaced."""
    i = argv.index(option)
    return [*argv[: i + 1], value, *argv[i + 2 :]]


def _say(text: str) -> None:
    print(f"bench scale: {text}", file=sys.stderr, flush=True)


class Deployment:
    """Router, service and sim hosts for ``n`` robots, as separate processes (``close`` stops them)."""

    def __init__(self, n: int, work_dir: Path, open_fabric: bool = False, ros2: bool = False):
        from server.stack.supervisor import Supervisor

        self.n = n
        self.open_fabric = bool(open_fabric)
        # ``up --ros2``'s robots (one): the ROS 2 router, sim --ros2 and its driver (server/bench/ros2.py)
        self.ros2, self.ros2_port, self.ros = bool(ros2), free_port(), None
        self.work_dir = Path(work_dir)
        self.data_dir = self.work_dir / "data"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = self.work_dir / "processes.log"
        self._log = open(self.log_path, "w")
        self.sup = Supervisor(out=self._log, stop_timeout=10.0)
        self.zenoh_port = free_port()
        self.endpoint = f"tcp/{HOST}:{self.zenoh_port}"
        self.hosts = split_robots(n)
        self.robot_ids = [rid for _, prefix, c in self.hosts for rid in host_robot_ids(prefix, c)]
        if self.ros2:
            self.hosts, self.robot_ids = [], ["planar3"]
        self.client = self.echo = None
        self.credentials = None
        self.sessions: dict[str, dict] = {}  # robot id -> {"session_id", "coach_token"}

    # -- processes -----------------------------------------------------------------------------
    def _plan(self):
        """The router, service and a sim ``ChildSpec`` of ``dmp-coach up`` for this stack."""
        from server.stack.commands import build_plan
        from server.wire.credentials import ensure_credentials

        if not self.open_fabric:
            self.credentials = ensure_credentials(self.data_dir)  # as `up` does at its first start
        plan = build_plan(
            data_dir=self.data_dir,
            api_port=free_port(),
            zenoh_port=self.zenoh_port,
            robots=["planar3"],
            meshcat=False,
            meshcat_port=7000,
            service_id=SERVICE_ID,
            open_fabric=self.open_fabric,
            ros2_port=self.ros2_port if self.ros2 else None,
        )
        specs = {spec.name.split(" ")[0]: spec for spec in plan}
        self.ros2_children = [spec for spec in plan if self.ros2 and spec.name.split(" ")[0] in ("ros2", "sim")]
        return specs["router"], specs["service"], specs["sim"]

    def start(self) -> None:
        """Start router, service and sim hosts, each once it answers (``BenchError`` if not)."""
        from server.stack.supervisor import ChildDied

        try:
            self._start()
        except (ChildDied, TimeoutError) as exc:
            raise BenchError(f"{exc} (last output: {self.log_tail(3)})") from None

    def _start(self) -> None:
        from server.stack.supervisor import ChildSpec

        router, service, sim = self._plan()
        self.sup.start(router)
        self._open_clients()
        service.ready = lambda: self.rpc("health", timeout=1.0).get("ok")
        service.ready_timeout = 90.0
        self.sup.start(service)
        for spec in self.ros2_children:  # the ROS 2 router, the arm, its driver (ready: the robot is alive)
            if spec.name.startswith("ros2 planar3"):
                spec.ready = lambda: "planar3" in set(self.health().get("robots_alive") or [])
            spec.ready_timeout = 90.0
            self.sup.start(spec)
        if self.ros2:
            from server.wire.fabric import open_session

            self.ros = open_session(f"tcp/{HOST}:{self.ros2_port}")
        for model, prefix, count in self.hosts:
            ids = set(host_robot_ids(prefix, count))
            # up's sim command with this host's model, id prefix and count
            argv = _set_option(_set_option(sim.argv, "--robot", model), "--id", prefix) + ["--count", str(count)]
            self.sup.start(
                ChildSpec(
                    f"sim {prefix}",
                    argv,
                    env=dict(sim.env),
                    ready_timeout=90.0,
                    ready=lambda ids=ids: ids <= set(self.health().get("robots_alive") or []),
                )
            )

    def _open_clients(self) -> None:
        from server.wire.credentials import COMMAND_IDENTITY
        from server.wire.fabric import open_session

        cred = None if self.open_fabric else self.credentials.of(COMMAND_IDENTITY["bench"])
        give_up = threading.Event()
        timer = threading.Timer(30.0, give_up.set)  # the router is up: this is only a bound
        timer.start()
        try:
            self.client, self.echo = (
                open_session(
                    self.endpoint,
                    user=cred.user if cred else None,
                    password=cred.password if cred else None,
                    wait=True,
                    stop=give_up,
                )
                for _ in range(2)
            )
        except Exception as exc:
            raise BenchError(f"cannot open a zenoh session to {self.endpoint}: {str(exc).splitlines()[0]}") from None
        finally:
            timer.cancel()
        if self.client is None or self.echo is None:
            raise BenchError(f"no zenoh session to the router at {self.endpoint} within 30 s")

    def pids(self) -> dict[str, int]:
        return {spec.name: proc.pid for spec, proc in self.sup.children}

    def check(self) -> None:
        from server.stack.supervisor import ChildDied

        try:
            self.sup.check()
        except ChildDied as exc:
            raise BenchError(f"{exc} (last output: {self.log_tail(3)})") from None

    def log_tail(self, n: int = 3) -> str:
        """The last ``n`` lines the processes printed, on one line."""
        try:
            self._log.flush()
            return " | ".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except (OSError, ValueError):
            return ""

    def close(self) -> None:
        for s in (self.client, self.echo, self.ros):
            if s is not None:
                try:
                    s.close()
                except Exception:
                    pass
        self.client = self.echo = self.ros = None
        self.sup.stop_all()
        self._log.close()

    # -- the service's RPC -------------------------------------------------------------------
    def rpc(self, op: str, args: dict | None = None, token: str | None = None, timeout: float = 10.0) -> dict:
        """One RPC to the service: its reply as a dict ({"ok": False, ...} when none came)."""
        from server.wire import keys

        payload = json.dumps({"v": 1, "op": op, "token": token, "args": args or {}})
        for reply in self.client.get(keys.service_rpc(SERVICE_ID), payload=payload, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return {"ok": False, "status": 503, "error": "no reply"}

    def result(self, op: str, args: dict | None = None, token: str | None = None, timeout: float = 10.0):
        reply = self.rpc(op, args, token, timeout)
        if not reply.get("ok"):
            raise BenchError(f"{op} failed: {reply.get('status')} {reply.get('error')}")
        return reply.get("result")

    def health(self) -> dict:
        reply = self.rpc("health", timeout=2.0)
        return (reply.get("result") or {}) if reply.get("ok") else {}

    def create_sessions(self, timeout: float = 120.0) -> None:
        for rid in self.robot_ids:
            res = self.result("session.create", {"body": {"robot_id": rid}}, timeout=60.0)
            self.sessions[rid] = {"session_id": res["session"]["session_id"], "coach_token": res["coach_token"]}
        deadline = time.monotonic() + timeout
        while not all(s.get("commanding") for s in self.states().values()):
            self.check()
            if time.monotonic() > deadline:
                raise BenchError(f"the sessions did not all command their robots within {timeout:g} s")
            time.sleep(0.2)

    def states(self) -> dict[str, dict]:
        """Every session's state by robot id (``session.list``)."""
        return {s["robot_id"]: s for s in self.result("session.list", timeout=10.0)}

    def coach(self, rid: str) -> None:
        s = self.sessions[rid]
        self.result("coaching.start", {"session_id": s["session_id"]}, token=s["coach_token"])

    def ee_position(self, rid: str, timeout: float = 10.0) -> list[float]:
        """The robot's end-effector position from its next published state."""
        import zenoh

        from server.wire import keys

        sub = self.client.declare_subscriber(keys.robot_state(rid), zenoh.handlers.RingChannel(1))
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is not None:
                    return [float(v) for v in json.loads(sample.payload.to_bytes())["x"]]
                time.sleep(0.01)
        finally:
            sub.undeclare()
        raise BenchError(f"no state from robot {rid} within {timeout:g} s")


def _measure(dep: Deployment, n: int, duration_s: float, ros2: bool) -> dict:
    """The first robot coached, then the measured window on ``dep``'s started sessions: what
    was read before and after it, the gesture latencies in it and the raw round trips after it."""
    coached = dep.robot_ids[0]
    dep.coach(coached)
    x = dep.ee_position(coached)
    o, d = [x[0], x[1] - 0.2, x[2]], [0.0, 1.0, 0.0]
    time.sleep(WARM_UP_S)
    dep.check()
    _say(f"{n} robot(s): measuring for {duration_s:g} s")
    pids = dep.pids()
    health0 = dep.health()
    before, cpu0, t0 = dep.states(), cpu_seconds(pids), time.monotonic()
    n_gestures = max(1, int(duration_s / GESTURE_PERIOD_S))
    tap = None
    if ros2:
        from server.bench.ros2_tap import RosCommandTap, ros_command_key

        tap = RosCommandTap(dep.client, dep.ros, coached, ros_command_key(coached))
    service = gesture_latencies(dep.client, coached, o, d, n_gestures, GESTURE_PERIOD_S)
    if tap is not None:
        tap.close()
    cpu1, t1 = cpu_seconds(pids), time.monotonic()
    after, health = dep.states(), dep.health()
    dep.check()
    raw = zenoh_round_trips(dep.client, dep.echo, max(200, n_gestures // 4), GESTURE_PERIOD_S)
    dep.check()
    wall = t1 - t0
    cores = {
        name: (None if cpu0[name] is None or cpu1[name] is None else round((cpu1[name] - cpu0[name]) / wall, 3))
        for name in pids
    }
    cores["total"] = round(sum(v for v in cores.values() if v is not None), 3)
    return {
        "coached": coached,
        "wall": wall,
        "cores": cores,
        "states": (before, after),
        "health": (health0, health),
        "latency": latency_figures(service, raw, n_gestures),
        "tap": tap,
    }


def _count_figures(n: int, open_fabric: bool, ros2: bool, window: dict, sim_log: str) -> dict:
    """One count's figures (see the module docstring) from its ``_measure`` and the sims' log."""
    wall, (health0, health), tap = window["wall"], window["health"], window["tap"]
    scheduler = scheduler_window(health0.get("scheduler"), health.get("scheduler"))
    figures = session_window(*window["states"])
    if scheduler.get("lateness_p99_ms") is not None:  # the window's, from the loop's histogram
        figures["lateness_p99_ms"] = scheduler.pop("lateness_p99_ms")
        figures["max_lateness_ms"] = scheduler.pop("max_lateness_ms")
    return {
        "robots": n,
        "fabric": "open" if open_fabric else "closed",
        "sim_hosts": (
            {"planar3 (sim --ros2 + dmp-coach ros2)": 1}
            if ros2
            else {f"{model} --id {prefix}": count for model, prefix, count in split_robots(n)}
        ),
        "window_s": round(wall, 3),
        **figures,
        # below the control rate when ticks were skipped
        "session_tick_rate_hz": round(figures["session_ticks"] / wall / n, 1),
        "cpu_cores": window["cores"],
        **scheduler,
        # the collector's runs in the service since its start-up, per generation
        # (server/realtime/collector.py)
        "service_gc": health.get("gc"),
        "coached_robot": window["coached"],
        **window["latency"],
        # each robot's ticks with 0, 1, 2, 3+ new commands since its sim started (its ``sim stats``
        # line when it stopped; docs/simulator.md, "Commands per robot tick")
        "sim_commands_per_tick": command_summary(sim_command_figures(sim_log)),
        **({"ros2": tap.figures()} if tap is not None else {}),
    }


def run_count(n: int, duration_s: float, open_fabric: bool = False, ros2: bool = False) -> dict:
    """Measure one robot count (see the module docstring); ``open_fabric``: on a router without
    authentication and access control (the comparison of ``bench latency --compare-open``);
    ``ros2``: one robot, ROS 2-style (``bench latency --ros2``, ``server.bench.ros2``)."""
    with tempfile.TemporaryDirectory(prefix="dmp-coach-scale-") as tmp:
        dep = Deployment(n, Path(tmp), open_fabric=open_fabric, ros2=ros2)
        try:
            _say(f"{n} robot(s): starting router, service and {len(dep.hosts)} sim host(s)")
            dep.start()
            _say(f"{n} robot(s): creating {n} session(s)")
            dep.create_sessions()
            window = _measure(dep, n, duration_s, ros2)
        except KeyboardInterrupt:
            _say("interrupted: stopping every process")
            raise
        finally:
            dep.close()
            sim_log = dep.log_path.read_text(errors="replace") if dep.log_path.exists() else ""
    return _count_figures(n, open_fabric, ros2, window, sim_log)


def scale_benchmark(counts: list[int], duration_s: float, runs=None) -> dict:
    """``run_count`` for every count, one after the other, each on a fresh stack (or the
    ``runs`` given: ``(count, open_fabric)`` pairs)."""
    previous = signal.getsignal(signal.SIGTERM)

    def terminate(*_):  # a SIGTERM tears the processes down like Ctrl-C
        raise KeyboardInterrupt

    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.signal(signal.SIGTERM, terminate)
    try:
        plan = runs if runs is not None else [(n, False) for n in counts]
        runs = [run_count(n, duration_s, open_fabric) for n, open_fabric in plan]
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)
    return {
        "benchmark": "scale",
        "duration_s": duration_s,
        "gesture_period_s": GESTURE_PERIOD_S,
        "cpu_count": os.cpu_count(),
        "runs": runs,
    }


def compare_fabrics(runs: list[dict]) -> dict:
    """Medians over paired runs of the closed and the open fabric: gesture-to-command p50 and
    p99 and what the closed one adds (the cost of authentication and access control)."""
    import statistics

    def median(fabric: str, key: str) -> float | None:
        values = [
            r["gesture_to_command"][key]
            for r in runs
            if r.get("fabric") == fabric and r.get("gesture_to_command", {}).get(key) is not None
        ]
        return statistics.median(values) if values else None

    out = {"pairs": sum(1 for r in runs if r.get("fabric") == "open")}
    for key in ("p50_ms", "p99_ms"):
        closed, opened = median("closed", key), median("open", key)
        out[f"closed_{key}"], out[f"open_{key}"] = closed, opened
        out[f"closed_minus_open_{key}"] = None if closed is None or opened is None else closed - opened
    return out
