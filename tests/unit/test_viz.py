"""Meshcat viewer of a session: loopback only, cheap updates that never raise."""

from __future__ import annotations

import socket
import time
import urllib.request

import numpy as np
import psutil
import pytest

from robot_sim.robots import load_robot
from server.viz import SessionViewer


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
        t0 = time.monotonic()
        for k in range(40):
            q = q + 0.01
            assert viewer.update(q, original_path=path, current_path=path + [0.0, 0.01 * k, 0.0],
                                 origin=[1.8, -0.6, 0.0], direction=[0.0, 1.0, 0.0], r_m=0.35)
        assert time.monotonic() - t0 < 20  # loose: it is cheap, not timed
        # Gesture gone -> hidden; 2-D inputs, None paths keep the last ones.
        assert viewer.update(q, origin=None, direction=None, r_m=None)
        assert viewer.update(q, original_path=path[:, :2], origin=[1.8, -0.6], direction=[0, 1], r_m=0.35)
        # Garbage never raises.
        assert viewer.update([float("nan")] * 3, original_path=[[1, 2]], current_path="x",
                             origin=[np.inf, 0, 0], direction=[0, 0, 0], r_m=-1) is not None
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
        assert time.monotonic() - t0 < 5
        assert not viewer.alive
    finally:
        viewer.close()
    assert viewer.update(np.zeros(3)) is False  # closed: a no-op


def test_talos_meshes_load():
    robot = load_robot("talos_left_arm")
    with SessionViewer(robot) as viewer:
        assert viewer.update(np.zeros(7), original_path=circle(r=0.1, c=(0.3, 0.4)),
                             origin=[0.3, 0.4, 0.9], direction=[0, 0, 1], r_m=0.15)
        assert all(c.laddr.ip == "127.0.0.1" for c in listening(viewer._proc.pid))
