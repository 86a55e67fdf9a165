"""`dmp-coach up` heals: each child SIGKILLed in turn is restarted, health shows it, coaching goes on.

One real `up` (router, service, one simulated robot, API) on free loopback ports. A coached
step is kept first; then the service, the robot, the API and the router are each killed with
SIGKILL. After each kill the test waits (on the supervisor's status and the API's health, no
fixed sleeps) until that child runs again with one more restart and its last exit named, and
then coaches one more step: every step is kept, the session is the same one. Ctrl-C then
stops everything with exit code 0.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import httpx
import pytest

from tests.support.stack import free_port, wait_until

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
ROBOT = "planar3"


class Up:
    def __init__(self, tmp_path: Path):
        self.zport, self.aport = free_port(), free_port()
        self.data = tmp_path / "data"
        self.url = f"http://127.0.0.1:{self.aport}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "up", "--zenoh-port", str(self.zport), "--api-port",
             str(self.aport), "--data-dir", str(self.data), "--no-meshcat", "--robots", ROBOT],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**{k: v for k, v in os.environ.items() if not k.startswith("DMP_COACH_")}, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(iter(self.proc.stdout.readline, "")),
                                       daemon=True)
        self.reader.start()

    def out(self, n: int = 60) -> str:
        return "".join(self.lines[-n:])

    def status(self) -> dict:
        return json.loads((self.data / "stack-status.json").read_text())

    def health(self) -> dict:
        return httpx.get(f"{self.url}/api/health", timeout=5).json()


def _ready(up: Up, sid: str) -> bool:
    assert up.proc.poll() is None, up.out()
    h = up.health()
    service = h.get("service") or {}
    if ROBOT not in service.get("robots_alive", []):
        return False
    s = httpx.get(f"{up.url}/api/sessions/{sid}", timeout=5)
    return s.status_code == 200 and s.json()["commanding"]


def _coach_one_step(up: Up, sid: str, token: str) -> int:
    """Start, push for a little while (until the service has taken gestures), stop; the step count."""
    c = httpx.Client(base_url=up.url, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    with c:
        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
        before = c.get(f"/api/sessions/{sid}").json()["gestures_received"]

        def pushed() -> bool:
            r = c.post(f"/api/sessions/{sid}/gestures",
                       json={"gestures": [{"kind": "point", "o": [1.8, -0.6], "d": [0, 1]}]})
            assert r.status_code == 200, r.text
            return c.get(f"/api/sessions/{sid}").json()["gestures_received"] >= before + 20

        wait_until(pushed, 60, 0.02, message="gestures taken")
        r = c.post(f"/api/sessions/{sid}/coaching/stop")
        assert r.status_code == 200, r.text
        return c.get(f"/api/sessions/{sid}").json()["steps"]


@pytest.fixture
def up(tmp_path):
    u = Up(tmp_path)
    try:
        wait_until(lambda: any("dmp-coach is up" in ln for ln in u.lines) or u.proc.poll() is not None, 240, 0.2,
                   message="dmp-coach up")
        assert u.proc.poll() is None, u.out()
        yield u
    finally:
        if u.proc.poll() is None:
            u.proc.send_signal(signal.SIGINT)
            try:
                u.proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                u.proc.kill()
                u.proc.wait()
        u.reader.join(timeout=5)


def test_every_child_killed_is_restarted_and_coaching_goes_on(up):
    r = httpx.post(f"{up.url}/api/sessions", json={"robot_id": ROBOT}, timeout=30)
    assert r.status_code == 201, r.text
    sid, token = r.json()["session"]["session_id"], r.json()["coach_token"]
    wait_until(lambda: _ready(up, sid), 60, 0.2, message="the session commanding")
    steps = _coach_one_step(up, sid, token)
    assert steps == 1
    for name in ("service", f"sim {ROBOT}", "api", "router"):
        child = up.status()["children"][name]
        pid, restarts = child["pid"], child["restarts"]
        os.kill(pid, signal.SIGKILL)

        def restarted() -> bool:
            c = up.status()["children"][name]
            return c["restarts"] == restarts + 1 and c["state"] == "running" and c["pid"] not in (None, pid)

        wait_until(restarted, 120, 0.1, message=f"{name} restarted\n{up.out()}")
        wait_until(lambda: _ready(up, sid), 120, 0.2, message=f"the session commanding again after {name}\n{up.out()}")
        seen = up.health()["supervisor"]["children"][name]
        assert seen["restarts"] == restarts + 1 and seen["last_exit"]["what"] == "signal SIGKILL", seen
        steps_now = _coach_one_step(up, sid, token)
        assert steps_now == steps + 1, f"after killing {name}: {steps_now} steps, {steps} before"
        steps = steps_now
        assert f"{name} exited (signal SIGKILL)" in up.out(400)
    up.proc.send_signal(signal.SIGINT)
    assert up.proc.wait(timeout=90) == 0, up.out()
