"""Meshcat viewer of a session: loopback only, cheap updates that never raise."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import psutil
import pytest

from server.models.robots import load_robot
from server.viz import SessionViewer, start_meshcat_server
from server.viz.viewer import _as_vector, read_startup_lines


def listening(pid: int) -> list:
    proc = psutil.Process(pid)
    conns = proc.net_connections(kind="inet") if hasattr(proc, "net_connections") else proc.connections(kind="inet")
    return [c for c in conns if c.status == psutil.CONN_LISTEN]


def circle(n=100, r=0.6, c=(1.8, 0.1)):
    t = np.linspace(0, 2 * np.pi, n)
    return np.c_[c[0] + r * np.cos(t), c[1] + r * np.sin(t), np.zeros(n)]


@pytest.fixture(scope="module")
def planar():
    return load_robot("planar3")


def test_viewer_binds_loopback_only_and_serves(planar):
    with SessionViewer(planar) as viewer:
        assert viewer.url.startswith("http://127.0.0.1:") and viewer.url.endswith("/static/")
        socks = listening(viewer._proc.pid)
        assert len(socks) >= 2  # web server and ZMQ
        assert all(c.laddr.ip == "127.0.0.1" for c in socks), socks
        assert viewer.port in {c.laddr.port for c in socks}
        with urllib.request.urlopen(viewer.url, timeout=5) as resp:
            assert resp.status == 200 and b"<" in resp.read(200)
        pid = viewer._proc.pid
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


def test_given_port_and_one_viewer_each(planar):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with SessionViewer(planar, port=port) as a, SessionViewer(planar) as b:
        assert a.port == port and b.port != a.port
        assert a.url != b.url


def test_updates_with_paths_and_marker_do_not_raise(planar):
    with SessionViewer(planar) as viewer:
        path = circle()
        q = np.zeros(3)
        for k in range(40):
            q = q + 0.01
            assert viewer.update(
                q,
                original_path=path,
                current_path=path + [0.0, 0.01 * k, 0.0],
                origin=[1.8, -0.6, 0.0],
                direction=[0.0, 1.0, 0.0],
                r_m=0.35,
            )
        # Gesture gone -> hidden; 2-D inputs, None paths keep the last ones.
        assert viewer.update(q, origin=None, direction=None, r_m=None)
        assert viewer.update(q, original_path=path[:, :2], origin=[1.8, -0.6], direction=[0, 1], r_m=0.35)
        # Garbage never raises.
        assert (
            viewer.update(
                [float("nan")] * 3,
                original_path=[[1, 2]],
                current_path="x",
                origin=[np.inf, 0, 0],
                direction=[0, 0, 0],
                r_m=-1,
            )
            is not None
        )
        assert viewer.update(np.zeros(5)) is not None
        assert viewer.update("junk", origin="o", direction={}, r_m="r") is not None
        scene = viewer._vis.static_html()
        assert "MeshCat" in scene or "meshcat" in scene
        assert viewer.errors == 0


def test_update_after_the_server_died_does_not_raise_or_hang(planar):
    viewer = SessionViewer(planar)
    try:
        viewer._proc.kill()
        viewer._proc.wait()
        t0 = time.monotonic()
        assert viewer.update(np.ones(3), original_path=circle()) is False
        assert viewer.update(np.zeros(3)) is False
        assert time.monotonic() - t0 < 15  # each request gives up after 0.5 s: it does not hang
        assert not viewer.alive
    finally:
        viewer.close()
    assert viewer.update(np.zeros(3)) is False  # closed: a no-op


def test_talos_meshes_load():
    robot = load_robot("talos_left_arm")
    with SessionViewer(robot) as viewer:
        assert viewer.update(
            np.zeros(7),
            original_path=circle(r=0.1, c=(0.3, 0.4)),
            origin=[0.3, 0.4, 0.9],
            direction=[0, 0, 1],
            r_m=0.15,
        )
        assert all(c.laddr.ip == "127.0.0.1" for c in listening(viewer._proc.pid))


# -- start-up of the server process (fake commands: no Meshcat needed) ---------------------------

PY = sys.executable


def test_a_server_that_hangs_before_printing_times_out():
    # Before: readline() blocked, so the deadline was never checked while the child lived.
    with pytest.raises(RuntimeError, match="in time"):
        start_meshcat_server(command=[PY, "-c", "import time; time.sleep(600)"], timeout=0.5)
    # Half an answer, then silence, is the same.
    with pytest.raises(RuntimeError, match="in time"):
        start_meshcat_server(
            command=[PY, "-c", "import time; print('zmq_url=tcp://x:1', flush=True); time.sleep(600)"], timeout=0.5
        )


def test_read_startup_lines_reports_errors_and_early_exits():
    proc = subprocess.Popen([PY, "-c", "print('error=port in use', flush=True)"], stdout=subprocess.PIPE)
    with pytest.raises(RuntimeError, match="port in use"):
        read_startup_lines(proc, ("zmq_url", "web_url"), time.monotonic() + 60)
    assert proc.returncode is not None
    proc = subprocess.Popen([PY, "-c", "import sys; print('zmq_url=a'); sys.exit(4)"], stdout=subprocess.PIPE)
    with pytest.raises(RuntimeError, match="code 4"):
        read_startup_lines(proc, ("zmq_url", "web_url"), time.monotonic() + 60)


def test_read_startup_lines_returns_the_urls_and_leaves_the_child_running():
    script = (
        "import sys, time\nsys.stdout.write('noise\\nzmq_url=tcp://127.0.0.1:1\\n'); sys.stdout.flush()\n"
        "time.sleep(0.2)\nprint('web_url=http://127.0.0.1:2/static/', flush=True)\ntime.sleep(600)"
    )
    proc = subprocess.Popen([PY, "-c", script], stdout=subprocess.PIPE)
    try:
        urls = read_startup_lines(proc, ("zmq_url", "web_url"), time.monotonic() + 60)
        assert urls == {"zmq_url": "tcp://127.0.0.1:1", "web_url": "http://127.0.0.1:2/static/"}
        assert proc.poll() is None
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


def test_as_vector():
    assert _as_vector(None, 3) is None
    assert _as_vector("x", 3) is None and _as_vector({}, 3) is None
    np.testing.assert_array_equal(_as_vector([1, 2, 3], 3), [1.0, 2.0, 3.0])
    assert _as_vector([1, 2], 3) is None  # a 2-vector is not 3 joint positions
    np.testing.assert_array_equal(_as_vector([1, 2], 3, planar_ok=True), [1.0, 2.0, 0.0])
    assert _as_vector([1, np.nan, 3], 3) is None and _as_vector([1, 2, 3, 4], 3, planar_ok=True) is None
    np.testing.assert_array_equal(_as_vector(np.zeros((7, 1)), 7), np.zeros(7))


def test_an_error_does_not_re_aim_the_camera(planar, monkeypatch):
    with SessionViewer(planar) as viewer:
        aimed = []
        real_aim = viewer._aim_camera
        monkeypatch.setattr(viewer, "_aim_camera", lambda path: (aimed.append(1), real_aim(path)))
        path = circle()
        assert viewer.update(np.zeros(3), original_path=path)
        assert len(aimed) == 1
        real_marker = viewer._send_marker

        def broken(*args):
            raise RuntimeError("simulated ZMQ timeout")

        monkeypatch.setattr(viewer, "_send_marker", broken)
        assert viewer.update(np.zeros(3), original_path=path) is False
        assert viewer._last_paths["original"] is None  # everything is resent next time...
        monkeypatch.setattr(viewer, "_send_marker", real_marker)
        assert viewer.update(np.zeros(3), original_path=path)
        assert viewer._last_paths["original"] is not None
        assert len(aimed) == 1  # ...but the camera (maybe orbited by the user) is left alone
