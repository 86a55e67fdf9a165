"""Starting in any order and again at once: a sim, service or API started before the router
waits for it; ``dmp-coach up`` stopped and started again at once gets the same ports."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from tests.support.stack import ROOT, Stack, free_port, get_json, wait_until

pytestmark = pytest.mark.integration


def test_processes_started_before_the_router_wait_for_it(tmp_path):
    with Stack(tmp_path, router=False, service=False, api=False) as stack:
        sim = stack._spawn(
            "sim-early",
            [
                "sim",
                "--robot",
                "planar3",
                "--id",
                "early",
                "--connect",
                stack.zenoh_endpoint,
                "--data-dir",
                str(stack.data_dir),
            ],
        )
        service = stack._spawn(
            "service", ["service", "--connect", stack.zenoh_endpoint, "--data-dir", str(stack.data_dir), "--no-meshcat"]
        )
        line = f"waiting for the zenoh router at {stack.zenoh_endpoint}"
        for proc in (sim, service):
            wait_until(
                lambda p=proc: stack._check_alive(p) and line in p.log_path.read_text(),
                120,
                message=f"{proc.name} to say it waits for the router",
            )
        stack.start_router()
        wait_until(lambda: stack.robot_alive("early"), 120, message="the early robot to become live")
        wait_until(
            lambda: "early" in (stack.rpc("health", timeout=1.0).get("result") or {}).get("robots_alive", []),
            120,
            message="the early service to see the early robot",
        )


def _up(data, api_port, zenoh_port):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "up",
            "--data-dir",
            str(data),
            "--api-port",
            str(api_port),
            "--zenoh-port",
            str(zenoh_port),
            "--no-meshcat",
            "--robots",
            "planar3",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _wait_up(proc, api_port) -> None:
    def up():
        if proc.poll() is not None:
            raise AssertionError(f"up exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
        service = get_json(f"http://127.0.0.1:{api_port}/api/health", timeout=2).get("service") or {}
        return "planar3" in service.get("robots_alive", [])

    wait_until(up, 240, 0.5, message="dmp-coach up")


def test_up_restarts_at_once_on_the_same_ports(tmp_path):
    api_port, zenoh_port = free_port(), free_port()
    first = _up(tmp_path / "data", api_port, zenoh_port)
    try:
        _wait_up(first, api_port)
    finally:
        first.send_signal(signal.SIGINT)
        first.wait(120)
    assert first.returncode == 0, first.stderr.read()[-2000:]
    # connections of the first run linger in TIME_WAIT now: the free-port check ignores them
    second = _up(tmp_path / "data", api_port, zenoh_port)
    try:
        _wait_up(second, api_port)
        creds = (tmp_path / "data" / "fabric-client.json5").read_text()
        assert '"user": "observer"' in creds
    finally:
        second.send_signal(signal.SIGINT)
        second.wait(120)
    assert second.returncode == 0, second.stderr.read()[-2000:]
