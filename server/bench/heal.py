"""``dmp-coach bench heal``: ``up`` healing itself over repeated SIGKILLs of each child.

One real ``dmp-coach up`` (router, service, one simulated planar3, API; no Meshcat) on free
loopback ports, a session coached to a first step. Then, ``kills`` rounds: each child in turn
(service, sim, API, router) is sent SIGKILL; the benchmark waits (on the supervisor's status
file and the API, no fixed sleeps) until that child runs again with one more restart, health
names the exit, the session commands again, and coaches one more step. Every acknowledged step
must still be there (``steps_lost``), the session must be the same one.

Printed: per child the time from the kill to running again (``restart``) and to the session
commanding again (``recovered``), p50/p99/max in ms; restarts counted by the supervisor and by
health; steps acknowledged and kept. The supervisor's backoff doubles per crash in a row (a
child killed again within ``stable_s`` of its restart), so later rounds wait longer: that is
the policy at work, not a slowdown.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from server.bench.common import HOST, BenchError, free_port, percentiles

ROBOT = "planar3"
CHILDREN = ("service", f"sim {ROBOT}", "api", "router")
START_TIMEOUT_S = 240.0
RECOVER_TIMEOUT_S = 180.0
POINT = {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}


def _wait(condition, timeout_s: float, what: str, up: "UpProcess", poll_s: float = 0.1):
    import httpx

    end = time.monotonic() + timeout_s
    while True:
        up.check()
        try:
            value = condition()
        except (OSError, ValueError, KeyError, httpx.TransportError) as exc:  # a child restarting: ask again
            value, last = None, exc
        else:
            last = None
        if value:
            return value
        if time.monotonic() > end:
            raise BenchError(
                f"timed out after {timeout_s:.0f} s waiting for {what}{f' ({last})' if last else ''}\n{up.tail()}"
            )
        time.sleep(poll_s)  # polling the status file and the API, not a wait for a result


class UpProcess:
    """``dmp-coach up`` as a child process on free ports, its output kept for an error message.

    Also what ``tests/integration/test_up_heals.py`` runs (one round of :func:`kill_rounds`).
    """

    def __init__(self, base: Path):
        import httpx

        self.zport, self.aport = free_port(), free_port()
        self.data = base / "data"
        self.url = f"http://{HOST}:{self.aport}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("DMP_COACH_")}
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server.cli",
                "up",
                "--zenoh-port",
                str(self.zport),
                "--api-port",
                str(self.aport),
                "--data-dir",
                str(self.data),
                "--no-meshcat",
                "--robots",
                ROBOT,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**env, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(
            target=lambda: self.lines.extend(iter(self.proc.stdout.readline, "")), daemon=True
        )
        self._reader.start()
        self.http = httpx.Client(base_url=self.url, timeout=30)

    def tail(self, n: int = 40) -> str:
        return "".join(self.lines[-n:])

    def check(self) -> None:
        if self.proc.poll() is not None:
            raise BenchError(f"dmp-coach up exited with {self.proc.returncode}:\n{self.tail()}")

    def status(self) -> dict:
        return json.loads((self.data / "stack-status.json").read_text())["children"]

    def commanding(self, sid: str) -> bool:
        service = self.http.get("/api/health").json().get("service") or {}
        if ROBOT not in service.get("robots_alive", []):
            return False
        r = self.http.get(f"/api/sessions/{sid}")
        return r.status_code == 200 and bool(r.json()["commanding"])

    def coach_one_step(self, sid: str, token: str) -> int:
        """Coaching on, gestures until the service took 20, coaching off: the session's steps."""
        auth = {"Authorization": f"Bearer {token}"}
        r = self.http.post(f"/api/sessions/{sid}/coaching/start", headers=auth)
        if r.status_code != 200:
            raise BenchError(f"coaching/start: HTTP {r.status_code} {r.text}")
        before = self.http.get(f"/api/sessions/{sid}").json()["gestures_received"]

        def pushed() -> bool:
            r = self.http.post(f"/api/sessions/{sid}/gestures", headers=auth, json={"gestures": [POINT]})
            if r.status_code != 200:
                raise BenchError(f"gesture: HTTP {r.status_code} {r.text}")
            return self.http.get(f"/api/sessions/{sid}").json()["gestures_received"] >= before + 20

        _wait(pushed, 60, "the service to take the gestures", self, poll_s=0.02)
        r = self.http.post(f"/api/sessions/{sid}/coaching/stop", headers=auth)
        if r.status_code != 200:
            raise BenchError(f"coaching/stop: HTTP {r.status_code} {r.text}")
        return int(self.http.get(f"/api/sessions/{sid}").json()["steps"])

    def close(self) -> None:
        self.http.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=5)


def heal_benchmark(kills: int = 20) -> dict:
    """Kill each child of ``up`` ``kills`` times (rounds over the children); figures as JSON."""
    if not 1 <= kills <= 1000:
        raise ValueError(f"kills must be 1-1000, got {kills}")
    with tempfile.TemporaryDirectory(prefix="dmp-coach-heal-") as tmp:
        up = UpProcess(Path(tmp))
        try:
            return kill_rounds(up, kills)
        finally:
            up.close()


def kill_rounds(up: UpProcess, kills: int) -> dict:
    """A session coached to one step, then ``kills`` rounds of SIGKILL over ``CHILDREN``, a step
    coached after each; :class:`BenchError` when a child does not come back or health does not
    show it. The figures of :func:`heal_benchmark`."""
    _wait(lambda: any("dmp-coach is up" in ln for ln in up.lines), START_TIMEOUT_S, "dmp-coach up", up, 0.2)
    r = up.http.post("/api/sessions", json={"robot_id": ROBOT})
    if r.status_code != 201:
        raise BenchError(f"POST /api/sessions: HTTP {r.status_code} {r.text}")
    sid, token = r.json()["session"]["session_id"], r.json()["coach_token"]
    _wait(lambda: up.commanding(sid), 60, "the session commanding", up, 0.2)
    acknowledged = up.coach_one_step(sid, token)  # each coaching/stop answered 200 acknowledged a step
    restart_s: dict[str, list[float]] = {name: [] for name in CHILDREN}
    recovered_s: dict[str, list[float]] = {name: [] for name in CHILDREN}
    health_restarts: dict[str, int] = {}
    steps_lost = 0  # the most acknowledged steps ever missing after a round
    for round_ in range(kills):
        for name in CHILDREN:
            child = up.status()[name]
            pid, restarts = child["pid"], child["restarts"]
            t0 = time.monotonic()
            os.kill(pid, signal.SIGKILL)

            def restarted(name=name, pid=pid, restarts=restarts) -> bool:
                c = up.status()[name]
                return c["restarts"] == restarts + 1 and c["state"] == "running" and c["pid"] not in (None, pid)

            _wait(restarted, RECOVER_TIMEOUT_S, f"{name} restarted", up)
            restart_s[name].append(time.monotonic() - t0)
            _wait(lambda: up.commanding(sid), RECOVER_TIMEOUT_S, f"the session commanding after {name}", up, 0.05)
            recovered_s[name].append(time.monotonic() - t0)
            seen = up.http.get("/api/health").json()["supervisor"]["children"][name]
            if seen["restarts"] != restarts + 1 or seen["last_exit"]["what"] != "signal SIGKILL":
                raise BenchError(f"health does not show {name}'s restart: {seen}")
            health_restarts[name] = seen["restarts"]
            acknowledged += 1
            kept = up.coach_one_step(sid, token)
            steps_lost = max(steps_lost, acknowledged - kept)
            print(
                f"round {round_ + 1}/{kills} {name}: running again after {restart_s[name][-1]:.1f} s, commanding "
                f"after {recovered_s[name][-1]:.1f} s, steps {kept} of {acknowledged}",
                file=sys.stderr,
                flush=True,
            )
    kept = int(up.http.get(f"/api/sessions/{sid}").json()["steps"])
    return {
        "benchmark": "heal",
        "kills_per_child": kills,
        "children": {
            name: {
                "restart": percentiles(restart_s[name]),
                "recovered": percentiles(recovered_s[name]),
                "restarts_in_health": health_restarts.get(name, 0),
            }
            for name in CHILDREN
        },
        "steps_acknowledged": acknowledged,
        "steps_kept": kept,
        "steps_lost": steps_lost + max(0, acknowledged - kept),
        "same_session": up.http.get(f"/api/sessions/{sid}").status_code == 200,
    }
