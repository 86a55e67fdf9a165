"""The supervisor behind `dmp-coach up` (with stand-in children) and up's argument checks."""

from __future__ import annotations

import io
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from server.stack.commands import build_plan
from server.stack.supervisor import ChildDied, ChildSpec, Supervisor, port_free
from tests.support.stack import wait_until

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable

SLEEPER = "import time\nprint('hello', flush=True)\nwhile True: time.sleep(0.05)"
STUBBORN = (
    "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
    "signal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('ready', flush=True)\n"
    "while True: time.sleep(0.05)"
)


def test_start_output_and_clean_stop():
    out = io.StringIO()
    sup = Supervisor(out=out, stop_timeout=4)
    a = sup.start(ChildSpec("alpha", [PY, "-c", SLEEPER]))
    b = sup.start(ChildSpec("beta", [PY, "-c", SLEEPER]))
    # each child's first line comes through with its name in front (waited for, not slept on)
    printed = lambda name: re.search(rf"^\[{name}\s*\] hello$", out.getvalue(), re.M)
    wait_until(lambda: printed("alpha") and printed("beta"), 60, message="both children's output")
    sup.check()  # both still running
    codes = sup.stop_all()
    assert set(codes) == {"alpha", "beta"}
    assert a.poll() is not None and b.poll() is not None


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
    p = sup.start(
        ChildSpec("stubborn", [PY, "-c", STUBBORN], ready=lambda: "ready" in out.getvalue(), ready_timeout=20)
    )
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
    plan = build_plan(
        data_dir=tmp_path,
        api_port=8123,
        zenoh_port=7999,
        robots=["planar3", "talos_left_arm"],
        meshcat=True,
        meshcat_port=7100,
    )
    names = [s.name for s in plan]
    assert names == ["router", "service", "sim planar3", "sim talos_left_arm", "api"]
    text = [" ".join(s.argv) for s in plan]
    assert "router --listen tcp/127.0.0.1:7999" in text[0]
    assert all("--connect tcp/127.0.0.1:7999" in t for t in text[1:])
    assert "--meshcat-port 7100" in text[1] and "--meshcat-host 127.0.0.1" in text[1]
    assert "--host 127.0.0.1 --port 8123" in text[4]
    assert "--robot planar3 --id planar3" in text[2]
    off = build_plan(
        data_dir=tmp_path, api_port=8123, zenoh_port=7999, robots=["planar3"], meshcat=False, meshcat_port=7100
    )
    assert "--no-meshcat" in off[1].argv
    # every child takes its zenoh identity from the data dir; the router its users and ACL
    assert all(f"--data-dir {tmp_path}" in t for t in text)
    assert "--open" not in text[0] and "--zenoh-user" not in " ".join(text)
    # the benchmarks' comparison only: an open router
    opened = build_plan(
        data_dir=tmp_path,
        api_port=8123,
        zenoh_port=7999,
        robots=["planar3"],
        meshcat=False,
        meshcat_port=7100,
        open_fabric=True,
    )
    assert opened[0].argv[-1] == "--open" and all("--open" not in s.argv for s in opened[1:])


def test_a_port_left_in_time_wait_is_free(tmp_path):
    """A server that closed its connections first leaves them in TIME_WAIT on its port: a
    restart can listen there again (SO_REUSEADDR), so the free-port check must agree."""
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen()
    port = server.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    conn, _ = server.accept()
    conn.close()  # the server side closes first: its end goes to TIME_WAIT
    client.recv(1)
    client.close()
    server.close()
    assert port_free("127.0.0.1", port)
    plain = socket.socket()
    try:  # what the old check did: without SO_REUSEADDR the port looks taken
        plain.bind(("127.0.0.1", port))
        pytest.skip("this kernel let a plain bind through: no TIME_WAIT to check against")
    except OSError:
        pass
    finally:
        plain.close()


def run_up(*args, timeout=60):
    return subprocess.run(
        [PY, "-m", "server.cli", "up", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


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


# -- children die with their parent (Linux PR_SET_PDEATHSIG) -------------------------------------

SUPERVISOR_PARENT = """
import sys, time
from server.stack.supervisor import ChildSpec, Supervisor
sup = Supervisor()
child = sup.start(ChildSpec("sleeper", [sys.executable, "-c", sys.argv[1]]))
print(child.pid, flush=True)
while True:
    time.sleep(1)
"""

STACK_PARENT = """
import os, sys, time
from pathlib import Path
from tests.support.stack import Proc
proc = Proc("sleeper", [sys.executable, "-c", sys.argv[1]], Path(sys.argv[2]), dict(os.environ))
print(proc.pid, flush=True)
while True:
    time.sleep(1)
"""


def _gone(pid: int) -> bool:
    import psutil

    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux only")
@pytest.mark.parametrize("script", [SUPERVISOR_PARENT, STACK_PARENT], ids=["supervisor", "test-stack"])
def test_children_die_when_their_parent_is_sigkilled(script, tmp_path):
    parent = subprocess.Popen(
        [PY, "-c", script, SLEEPER, str(tmp_path / "child.log")],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    child = None
    try:
        line = parent.stdout.readline()
        assert line.strip().isdigit(), f"the parent printed {line!r} (exit code {parent.poll()})"
        child = int(line)
        assert not _gone(child)
        parent.kill()  # SIGKILL: no chance to stop its children
        parent.wait()
        deadline = time.monotonic() + 30  # generous: a bound on the wait, not a timing assertion
        while not _gone(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(child), "the child outlived its SIGKILLed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if child is not None and not _gone(child):
            os.kill(child, signal.SIGKILL)


def test_die_with_parent_is_a_preexec_fn_or_none():
    from server.stack.supervisor import die_with_parent

    fn = die_with_parent()
    if sys.platform.startswith("linux"):
        assert callable(fn)
    # Usable as given (None or a function), and the child runs normally.
    out = subprocess.run([PY, "-c", "print('ok')"], preexec_fn=fn, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and out.stdout.strip() == "ok"


# -- the shared test helpers (tests/support/stack.py) without a stack ---------------------------


def test_wait_until_retries_errors_but_not_a_dead_child():
    from tests.support.stack import ChildExited, wait_until

    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise ValueError("not yet")
        return "done"

    assert wait_until(flaky, timeout=60, interval=0.01) == "done" and len(calls) == 3

    def dead():
        calls.append(1)
        raise ChildExited("router exited with 1")

    calls.clear()
    with pytest.raises(ChildExited):
        wait_until(dead, timeout=600, interval=0.01)  # at once, not after the timeout
    assert len(calls) == 1
    with pytest.raises(TimeoutError, match="not yet"):
        wait_until(lambda: (_ for _ in ()).throw(ValueError("not yet")), timeout=0.1, interval=0.01)


def test_a_dead_process_is_reported_at_once_and_its_log_closed(tmp_path):
    from tests.support.stack import ChildExited, Proc, Stack, wait_until

    stack = Stack(tmp_path)  # not entered: nothing started
    proc = Proc("quitter", [PY, "-c", "print('bye')"], stack.log_dir / "quitter.log", stack.env)
    stack.procs["quitter"] = proc
    proc.popen.wait(timeout=60)
    with pytest.raises(ChildExited, match="quitter exited with 0"):
        wait_until(lambda: stack._check_alive(proc), timeout=600)
    stack.close()
    assert proc._log.closed and not stack.procs
    assert "bye" in proc.tail()


def test_get_json(tmp_path):
    import http.server
    import threading
    import urllib.error

    from tests.support.stack import get_json

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = b'{"ok": true}' if self.path == "/ok" else b"{}"
            self.send_response(200 if self.path == "/ok" else 404)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    t = threading.Thread(target=server.serve_forever, daemon=True)
    t.start()
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}"
        assert get_json(f"{base}/ok") == {"ok": True}
        with pytest.raises(urllib.error.HTTPError):
            get_json(f"{base}/missing")
    finally:
        server.shutdown()
        server.server_close()


# -- healing: a crashed child is restarted, one failing at start stops the stack ----------------

CRASH_ONCE = (
    "import os, sys, time\nflag = sys.argv[1]\nprint('up', flush=True)\n"
    "if not os.path.exists(flag):\n    open(flag, 'w').close()\n    os._exit(9)\n"
    "while True: time.sleep(0.05)"
)


def test_a_crashed_child_is_restarted_and_the_status_file_says_so(tmp_path):
    import json

    out, status = io.StringIO(), tmp_path / "status.json"
    sup = Supervisor(out=out, stop_timeout=2, status_file=status, backoff_s=0.05, min_uptime=30)
    try:
        sup.start(ChildSpec("ok", [PY, "-c", SLEEPER]))
        sup.start(ChildSpec("flaky", [PY, "-c", CRASH_ONCE, str(tmp_path / "crashed")], ready_line="up"))

        def healed() -> bool:
            sup.heal()
            child = json.loads(status.read_text())["children"]["flaky"]
            return child["restarts"] == 1 and child["pid"] is not None and child["state"] == "running"

        wait_until(healed, 60, 0.05, message="the crashed child restarted")
        child = json.loads(status.read_text())["children"]["flaky"]
        assert child["last_exit"]["code"] == 9 and child["last_exit"]["started"] is True
        assert json.loads(status.read_text())["children"]["ok"]["restarts"] == 0
        assert "flaky exited (code 9)" in out.getvalue() and "flaky restarted" in out.getvalue()
    finally:
        sup.stop_all()
    assert json.loads(status.read_text())["children"]["flaky"]["state"] == "stopped"


def test_a_child_that_keeps_failing_at_start_stops_the_stack(tmp_path):
    sup = Supervisor(out=io.StringIO(), stop_timeout=2, backoff_s=0.01, max_start_failures=3)
    try:
        sup.start(ChildSpec("broken", [PY, "-c", "import sys; sys.exit(1)"], ready_line="never printed"))
        with pytest.raises(ChildDied, match="keeps failing at start") as info:
            sup.watch(period=0.02)
        assert info.value.name == "broken" and info.value.code == 1
        assert sup.members[0].restarts == 2  # started 3 times in all
    finally:
        sup.stop_all()


def test_a_data_dirs_client_config_gives_the_endpoint(tmp_path):
    from server.process_setup import endpoints_of_data_dir
    from server.wire.credentials import ensure_credentials, write_client_config

    assert endpoints_of_data_dir(tmp_path) is None  # no file: the default endpoint stays
    write_client_config(ensure_credentials(tmp_path), ["tcp/127.0.0.1:7999"])
    assert endpoints_of_data_dir(tmp_path) == "tcp/127.0.0.1:7999"
    (tmp_path / "fabric-client.json5").write_text("// broken\n{")
    assert endpoints_of_data_dir(tmp_path) is None


def test_up_help_shows_the_default_robots():
    from typer.testing import CliRunner

    from server.cli import app

    result = CliRunner().invoke(app, ["up", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert "[planar3,talos_left_arm]" in result.output
