"""The supervisor behind `dmp-coach up` (with stand-in children) and up's argument checks."""

from __future__ import annotations

import io
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from server.stack.commands import build_plan
from server.stack.supervisor import ChildDied, ChildSpec, Supervisor, port_free

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable

SLEEPER = "import time\nprint('hello', flush=True)\nwhile True: time.sleep(0.05)"
STUBBORN = ("import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('ready', flush=True)\n"
            "while True: time.sleep(0.05)")


def test_start_output_and_clean_stop():
    out = io.StringIO()
    sup = Supervisor(out=out, stop_timeout=4)
    a = sup.start(ChildSpec("alpha", [PY, "-c", SLEEPER]))
    b = sup.start(ChildSpec("beta", [PY, "-c", SLEEPER]))
    time.sleep(0.5)
    sup.check()
    codes = sup.stop_all()
    assert set(codes) == {"alpha", "beta"}
    assert a.poll() is not None and b.poll() is not None
    assert "[alpha" in out.getvalue() and "hello" in out.getvalue()


def test_a_dead_child_is_reported():
    sup = Supervisor(out=io.StringIO(), stop_timeout=2)
    sup.start(ChildSpec("ok", [PY, "-c", SLEEPER]))
    sup.start(ChildSpec("crasher", [PY, "-c", "import sys; sys.exit(3)"]))
    with pytest.raises(ChildDied) as info:
        sup.watch(period=0.05)
    assert info.value.name == "crasher" and info.value.code == 3
    sup.stop_all()


def test_a_stubborn_child_is_killed():
    out = io.StringIO()
    sup = Supervisor(out=out, stop_timeout=1)
    p = sup.start(ChildSpec("stubborn", [PY, "-c", STUBBORN], ready=lambda: "ready" in out.getvalue(),
                            ready_timeout=20))
    t0 = time.monotonic()
    sup.stop_all()
    assert p.poll() is not None and time.monotonic() - t0 < 10
    assert "killing" in out.getvalue()


def test_readiness_timeout_and_death_while_waiting():
    sup = Supervisor(out=io.StringIO(), stop_timeout=1)
    with pytest.raises(TimeoutError):
        sup.start(ChildSpec("slow", [PY, "-c", SLEEPER], ready=lambda: False, ready_timeout=0.5))
    with pytest.raises(ChildDied):
        sup.start(ChildSpec("dies", [PY, "-c", "pass"], ready=lambda: False, ready_timeout=20))
    sup.stop_all()


def test_plan_uses_explicit_loopback_endpoints(tmp_path):
    plan = build_plan(data_dir=tmp_path, api_port=8123, zenoh_port=7999, robots=["planar3", "talos_left_arm"],
                      meshcat=True, meshcat_port=7100)
    names = [s.name for s in plan]
    assert names == ["router", "service", "sim planar3", "sim talos_left_arm", "api"]
    text = [" ".join(s.argv) for s in plan]
    assert "router --listen tcp/127.0.0.1:7999" in text[0]
    assert all("--connect tcp/127.0.0.1:7999" in t for t in text[1:])
    assert "--meshcat-port 7100" in text[1] and "--meshcat-host 127.0.0.1" in text[1]
    assert "--host 127.0.0.1 --port 8123" in text[4]
    assert "--robot planar3 --id planar3" in text[2]
    off = build_plan(data_dir=tmp_path, api_port=8123, zenoh_port=7999, robots=["planar3"], meshcat=False,
                     meshcat_port=7100)
    assert "--no-meshcat" in off[1].argv


def run_up(*args, timeout=60):
    return subprocess.run([PY, "-m", "server.cli", "up", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_up_refuses_unknown_robots():
    proc = run_up("--robots", "planar3,nope", "--zenoh-port", "1", "--api-port", "1")
    assert proc.returncode == 2 and "nope" in proc.stderr and "Traceback" not in proc.stderr


def test_up_refuses_a_busy_port(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        assert not port_free("127.0.0.1", busy)
        proc = run_up("--zenoh-port", str(busy), "--data-dir", str(tmp_path))
    assert proc.returncode == 1 and "in use" in proc.stderr and "Traceback" not in proc.stderr
