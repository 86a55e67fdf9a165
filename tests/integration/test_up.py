"""`dmp-coach up`: the whole embedded default on free loopback ports, then Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from tests.support.stack import free_port, get_json

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]


def test_up_starts_everything_and_stops_cleanly_on_ctrl_c(tmp_path):
    zport, aport, mport = free_port(), free_port(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "up",
            "--zenoh-port",
            str(zport),
            "--api-port",
            str(aport),
            "--meshcat-port",
            str(mport),
            "--data-dir",
            str(tmp_path / "data"),
            "--no-meshcat",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not any("dmp-coach is up" in ln for ln in lines):
            assert proc.poll() is None, "".join(lines[-40:])
            time.sleep(0.2)
        out = "".join(lines)
        assert "dmp-coach is up" in out, out[-4000:]
        assert f"http://127.0.0.1:{aport}/" in out and f"http://127.0.0.1:{aport}/docs" in out
        assert get_json(f"http://127.0.0.1:{aport}/api/health") is not None
        # Both simulated robots show up (liveliness) through the API.
        robots = None
        end = time.monotonic() + 60
        while time.monotonic() < end:
            body = get_json(f"http://127.0.0.1:{aport}/api/robots")
            robots = json.dumps(body)
            if "planar3" in robots and "talos_left_arm" in robots:
                break
            time.sleep(0.5)
        assert "planar3" in robots and "talos_left_arm" in robots, robots
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 5
        # Nothing of ours listens beyond loopback.
        for child in children:
            try:
                conns = child.net_connections(kind="inet")
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            for c in conns:
                if c.status == psutil.CONN_LISTEN:
                    assert c.laddr.ip == "127.0.0.1", (child.cmdline(), c)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail("up did not stop on Ctrl-C")
        reader.join(timeout=5)
    assert rc == 0, "".join(lines[-40:])
    assert "stopped" in "".join(lines[-5:])
    for child in children:
        assert not child.is_running() or child.status() == psutil.STATUS_ZOMBIE, child
