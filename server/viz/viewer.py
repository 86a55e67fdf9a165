"""One Meshcat viewer per coaching session.

``SessionViewer`` starts its own Meshcat server (a child process bound to 127.0.0.1, see
``server.viz.meshcat_server``), draws the robot with Pinocchio's ``MeshcatVisualizer`` and the
session's overlays:

- ``/coach/original``: the original end-effector path, a red line strip;
- ``/coach/current``: the current (coached) path, a green line strip;
- ``/coach/point``: the coaching point o, a semi-transparent sphere of radius r_m;
- ``/coach/direction``: the direction d, an arrow (cylinder + cone) starting at o.

``update`` is called by its owner at about 20 Hz from the owner's thread. It sends only what
changed (paths by value, the robot only when q moved), never raises (errors are logged at a
limited rate) and never blocks for long: every ZMQ request has a timeout, after which the
socket is reset and the update skipped.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

ORIGINAL_COLOR = 0xDD2222
CURRENT_COLOR = 0x22AA22
POINT_COLOR = 0x3366FF
ARROW_COLOR = 0xFF8800
ZMQ_TIMEOUT_MS = 500
START_TIMEOUT_S = 20.0


def _rate_limited_logger(period_s: float = 5.0):
    last = [0.0]
    suppressed = [0]

    def emit(msg: str, *args) -> None:
        now = time.monotonic()
        if now - last[0] >= period_s:
            extra = f" ({suppressed[0]} similar messages suppressed)" if suppressed[0] else ""
            log.warning(msg + extra, *args)
            last[0] = now
            suppressed[0] = 0
        else:
            suppressed[0] += 1

    return emit


def _as_path(points) -> np.ndarray | None:
    """(n, 2|3) finite points -> (n, 3) float32, or None."""
    if points is None:
        return None
    try:
        a = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.ndim != 2 or a.shape[0] < 2 or a.shape[1] not in (2, 3):
        return None
    if a.shape[1] == 2:
        a = np.hstack([a, np.zeros((a.shape[0], 1))])
    a = a[np.all(np.isfinite(a), axis=1)]
    if a.shape[0] < 2:
        return None
    return np.ascontiguousarray(a, dtype=np.float32)


def _as_vector(v, size: int, *, planar_ok: bool = False) -> np.ndarray | None:
    """``size`` finite numbers as a flat float array, or None (anything else).

    ``planar_ok``: a 2-vector is also accepted for ``size == 3`` and gets z = 0.
    """
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    if planar_ok and size == 3 and a.size == 2:
        a = np.append(a, 0.0)
    if a.size != size or not np.all(np.isfinite(a)):
        return None
    return a


def _rotation_y_to(d: np.ndarray) -> np.ndarray:
    """Rotation taking the y axis (three.js cylinders and cones) to the unit vector d."""
    y = np.array([0.0, 1.0, 0.0])
    c = float(np.dot(y, d))
    v = np.cross(y, d)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def read_startup_lines(proc: subprocess.Popen, keys: tuple[str, ...], deadline: float) -> dict[str, str]:
    """Read ``key=value`` lines from ``proc.stdout`` until every key of ``keys`` was seen.

    Never blocks past ``deadline`` (a ``time.monotonic()`` value): the pipe is polled with
    ``select`` and read unbuffered, so a child that hangs before printing is detected too.
    On any failure (a timeout, an ``error=...`` line, the child exiting) the child is killed
    and reaped and ``RuntimeError`` is raised.
    """
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    buf = b""
    found: dict[str, str] = {}

    def fail(why: str):
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()
        raise RuntimeError(f"the Meshcat server did not start: {why}")

    while True:
        while b"\n" in buf:
            raw, buf = buf.split(b"\n", 1)
            key, _, value = raw.decode("utf-8", "replace").strip().partition("=")
            if key == "error":
                fail(value)
            if key in keys:
                found[key] = value
                if len(found) == len(keys):
                    return found
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            fail("no answer in time")
        ready, _, _ = select.select([fd], [], [], min(remaining, 0.5))
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:
                try:  # EOF comes just before the exit, usually: wait a little for the code
                    code = proc.wait(timeout=max(0.0, min(1.0, deadline - time.monotonic())))
                except subprocess.TimeoutExpired:
                    code = None
                fail("its output ended" if code is None else f"it exited with code {code}")
            buf += chunk


def start_meshcat_server(
    host: str = "127.0.0.1",
    port: int | None = None,
    *,
    timeout: float = START_TIMEOUT_S,
    command: list[str] | None = None,
) -> tuple[subprocess.Popen, str, str]:
    """Start ``server.viz.meshcat_server`` as a child; return (process, zmq_url, web_url).

    Raises ``RuntimeError`` if it has not printed its URLs within ``timeout`` seconds.
    ``command`` replaces the server's command line (tests).
    """
    cmd = [sys.executable, "-u", "-m", "server.viz.meshcat_server", "--host", host]
    if port is not None:
        cmd += ["--port", str(int(port))]
    if command is not None:
        cmd = list(command)
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
        env=env,
        start_new_session=True,  # a Ctrl-C in the terminal is handled by our owner, not the server
    )
    urls = read_startup_lines(proc, ("zmq_url", "web_url"), time.monotonic() + timeout)
    proc.stdout.close()
    return proc, urls["zmq_url"], urls["web_url"]


class SessionViewer:
    """A Meshcat viewer of one robot and one coaching session."""

    def __init__(
        self,
        robot,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
        public_host: str | None = None,
        root: str = "robot",
    ):
        import meshcat
        import meshcat.geometry as mg
        from pinocchio.visualize import MeshcatVisualizer

        self.robot = robot
        self._mg = mg
        self._lock = threading.Lock()
        self._warn = _rate_limited_logger()
        self._closed = False
        self.errors = 0
        self._proc, self.zmq_url, web_url = start_meshcat_server(host, port)
        try:
            self.port = int(web_url.rsplit(":", 1)[1].split("/", 1)[0])
            shown = public_host or ("127.0.0.1" if host in ("0.0.0.0", "::", "") else host)
            self.url = f"http://{shown}:{self.port}/static/"
            with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints the URL
                self._vis = meshcat.Visualizer(zmq_url=self.zmq_url)
            self._set_timeouts()
            # Visuals only: the collision meshes would be sent too (hidden), for nothing.
            self._viz = MeshcatVisualizer(robot.model.copy(), None, robot.visual_model.copy())
            self._viz.initViewer(viewer=self._vis)
            self._viz.loadViewerModel(rootNodeName=root)
            self._make_overlays()
        except Exception:
            self._stop_server()
            raise
        self._last_q: np.ndarray | None = None
        self._placed: bool | None = None
        self._last_paths: dict[str, np.ndarray | None] = {"original": None, "current": None}
        self._last_marker: tuple | None = None
        # Aimed once per viewer: resending after an error must not reset the user's orbit.
        self._camera_aimed = False
        try:
            q0 = getattr(robot, "q0", None)
            self._display(np.asarray(q0 if q0 is not None else robot.neutral()))
        except Exception as exc:
            self._warn("meshcat: initial display failed: %s", exc)

    def _display(self, q: np.ndarray) -> None:
        """Place the robot's visuals at q; after the first call only the moving ones.

        Geometries fixed to the universe (e.g. Talos' torso and legs in the reduced arm
        model) never move, so resending their transforms at 20 Hz would only cost time.
        """
        import pinocchio as pin

        viz = self._viz
        pin.forwardKinematics(viz.model, viz.data, q)
        pin.updateGeometryPlacements(viz.model, viz.data, viz.visual_model, viz.visual_data)
        first = self._placed is None
        for gid, g in enumerate(viz.visual_model.geometryObjects):
            if not first and g.parentJoint == 0:
                continue
            T = viz.visual_data.oMg[gid].homogeneous
            T = T @ np.diag(np.append(np.asarray(g.meshScale, dtype=float).ravel(), 1.0))
            self._vis[viz.getViewerNodeName(g, pin.GeometryType.VISUAL)].set_transform(T)
        self._placed = True

    # -- ZMQ robustness -------------------------------------------------------------------
    def _set_timeouts(self) -> None:
        import zmq

        sock = self._vis.window.zmq_socket
        sock.setsockopt(zmq.RCVTIMEO, ZMQ_TIMEOUT_MS)
        sock.setsockopt(zmq.SNDTIMEO, ZMQ_TIMEOUT_MS)
        sock.setsockopt(zmq.LINGER, 0)

    def _reset_socket(self) -> None:
        try:
            self._vis.window.zmq_socket.close(linger=0)
        except Exception:
            pass
        try:
            self._vis.window.connect_zmq()
            self._set_timeouts()
        except Exception as exc:
            self._warn("meshcat: reconnect failed: %s", exc)

    # -- scene -----------------------------------------------------------------------------
    def _make_overlays(self) -> None:
        mg = self._mg
        v = self._vis["coach"]
        v["point"].set_object(mg.Sphere(1.0), mg.MeshLambertMaterial(color=POINT_COLOR, opacity=0.35, transparent=True))
        arrow = v["direction"]
        # A unit arrow along +y from the origin: shaft 0..0.75, head 0.75..1.
        arrow["shaft"].set_object(mg.Cylinder(0.75, 0.03), mg.MeshLambertMaterial(color=ARROW_COLOR))
        arrow["shaft"].set_transform(_translation([0.0, 0.375, 0.0]))
        arrow["head"].set_object(_Cone(0.25, 0.08), mg.MeshLambertMaterial(color=ARROW_COLOR))
        arrow["head"].set_transform(_translation([0.0, 0.875, 0.0]))
        v["point"].set_property("visible", False)
        arrow.set_property("visible", False)

    def _send_path(self, name: str, points, color: int) -> None:
        path = _as_path(points)
        if path is None:
            return
        last = self._last_paths.get(name)
        if last is not None and last.shape == path.shape and np.array_equal(last, path):
            return
        mg = self._mg
        self._vis["coach"][name].set_object(
            mg.Line(mg.PointsGeometry(path.T), mg.LineBasicMaterial(color=color, linewidth=3))
        )
        if name == "original" and not self._camera_aimed:
            self._aim_camera(path)
            self._camera_aimed = True
        self._last_paths[name] = path

    def _aim_camera(self, path: np.ndarray) -> None:
        """Orbit around the path's centre, from the front (3-D tasks) or from above (planar)."""
        center = path.mean(axis=0)
        span = float(np.ptp(path, axis=0).max())
        distance = max(4.0 * span, 0.8)
        if self.robot.task_dim == 2:
            offset = np.array([0.0, -0.35 * distance, distance])  # above, slightly from the side
        else:
            offset = np.array([distance, 0.4 * distance, 0.3 * distance])  # in front of the robot (+x)
        translation = np.eye(4)
        translation[:3, 3] = center
        self._vis["/Cameras/default"].set_transform(translation)
        # the camera's own frame is y-up: world (x, y, z) is (x, z, -y) there
        self._vis["/Cameras/default/rotated/<object>"].set_property("position", [offset[0], offset[2], -offset[1]])

    def _send_marker(self, origin, direction, r_m) -> None:
        o = _as_vector(origin, 3, planar_ok=True)
        d = _as_vector(direction, 3, planar_ok=True)
        try:
            r = None if r_m is None else float(r_m)
        except (TypeError, ValueError):
            r = None
        visible = o is not None and r is not None and np.isfinite(r) and r > 0
        if visible:
            n = float(np.linalg.norm(d)) if d is not None else 0.0
            d = d / n if n > 1e-12 else None
            key = (True, tuple(np.round(o, 5)), None if d is None else tuple(np.round(d, 5)), round(r, 5))
        else:
            key = (False,)
        if key == self._last_marker:
            return
        v = self._vis["coach"]
        if not visible:
            v["point"].set_property("visible", False)
            v["direction"].set_property("visible", False)
        else:
            T = np.eye(4)
            T[:3, :3] *= r
            T[:3, 3] = o
            v["point"].set_transform(T)
            v["point"].set_property("visible", True)
            if d is None:
                v["direction"].set_property("visible", False)
            else:
                A = np.eye(4)
                A[:3, :3] = _rotation_y_to(d) * (2.0 * r)  # arrow as long as the sphere's diameter
                A[:3, 3] = o
                v["direction"].set_transform(A)
                v["direction"].set_property("visible", True)
        self._last_marker = key

    # -- public API ------------------------------------------------------------------------
    def update(self, q=None, original_path=None, current_path=None, origin=None, direction=None, r_m=None) -> bool:
        """Draw the robot at q and the session's overlays; returns False if something failed.

        Paths are (n, 3) (or (n, 2)) points and are sent only when they differ from the last
        ones sent (None keeps the last one). origin/direction/r_m None hides the coaching point.
        """
        if self._closed:
            return False
        if not self._lock.acquire(timeout=0.05):
            return False  # another update is in flight: skip this one, stay cheap
        try:
            qa = _as_vector(q, self.robot.model.nq)
            if qa is not None and (self._last_q is None or not np.array_equal(qa, self._last_q)):
                self._display(qa)
                self._last_q = qa.copy()
            self._send_path("original", original_path, ORIGINAL_COLOR)
            self._send_path("current", current_path, CURRENT_COLOR)
            self._send_marker(origin, direction, r_m)
            return True
        except Exception as exc:
            self.errors += 1
            self._warn("meshcat update failed: %s: %s", type(exc).__name__, exc)
            # A timed-out REQ socket is stuck in its send/recv state machine: start afresh,
            # and resend everything next time (except the camera: the user may have moved it).
            self._reset_socket()
            self._last_q = None
            self._placed = None
            self._last_paths = {"original": None, "current": None}
            self._last_marker = None
            return False
        finally:
            self._lock.release()

    @property
    def alive(self) -> bool:
        return not self._closed and self._proc.poll() is None

    def close(self) -> None:
        """Stop the Meshcat server; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._vis.window.zmq_socket.close(linger=0)
            except Exception:
                pass
            self._stop_server()

    def _stop_server(self) -> None:
        proc = self._proc
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):  # pragma: no cover - best effort
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass


def _translation(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _cone_class():
    import meshcat.geometry as mg

    class Cone(mg.Geometry):
        """three.js ConeGeometry (axis along y, centred on the origin)."""

        def __init__(self, height: float, radius: float, radial_segments: int = 24):
            super().__init__()
            self.height = height
            self.radius = radius
            self.radial_segments = radial_segments

        def lower(self, object_data):
            return {
                "uuid": self.uuid,
                "type": "ConeGeometry",
                "radius": self.radius,
                "height": self.height,
                "radialSegments": self.radial_segments,
                "openEnded": False,
            }

    return Cone


def _Cone(height: float, radius: float):
    return _cone_class()(height, radius)
