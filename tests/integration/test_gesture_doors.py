"""Gestures over REST, the WebSocket and Zenoh take one path and give the same result.

1. The same skeleton gesture (through the session's calibration) sent over each door is
   interpreted identically: the same origin, direction and active hand, to the last bit.
2. The same point-gesture sequence (push-in, 20 Hz, two periods of coaching started at the
   same phase) sent over each door changes the weights the same way (within a tolerance: the
   doors differ only in transport timing, which shifts gesture arrival by a tick or two;
   measured 1-3 % of the weight change, asserted below 10 %).
"""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect as ws_connect

from server.wire import keys
from tests.support.stack import Stack, StateRecorder, commanding_session, wait_until

pytestmark = pytest.mark.integration

O = [1.8, -0.6]
D = [0.0, 1.0]
PERIOD_S = 2.0


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    with Stack(tmp_path_factory.mktemp("doors")) as st:
        st.start_sim("planar3", "r1")
        sid, token, c = commanding_session(st, "r1")
        yield st, sid, token, c


class Doors:
    """Send gesture payloads over one of the three doors."""

    def __init__(self, st: Stack, sid: str, token: str, client: httpx.Client):
        self.st, self.sid, self.token, self.c = st, sid, token, client
        self._ws_cm = ws_connect(f"ws://127.0.0.1:{st.api_port}/api/sessions/{sid}/ws", max_size=None)
        self.ws = self._ws_cm.__enter__()
        self.ws.send(json.dumps({"token": token}))
        hello = json.loads(self.ws.recv(timeout=10))
        assert hello["type"] == "state" and hello["role"] == "coach", hello
        self.ws_errors: list = []
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.pub = st.zenoh().declare_publisher(keys.robot_gesture("r1"))

    def _read(self):
        while not self._stop.is_set():
            try:
                msg = json.loads(self.ws.recv(timeout=0.5))
            except TimeoutError:
                continue
            except Exception:
                return
            if msg.get("type") == "error":
                self.ws_errors.append(msg)

    def send(self, door: str, gesture: dict) -> None:
        if door == "rest":
            r = self.c.post(f"/api/sessions/{self.sid}/gestures", json={"gestures": [gesture]})
            assert r.status_code == 200, r.text
        elif door == "ws":
            self.ws.send(json.dumps({"type": "gesture", "gesture": gesture}))
        else:
            self.pub.put(json.dumps({"v": 1, **gesture}))

    def close(self):
        self._stop.set()
        self._ws_cm.__exit__(None, None, None)
        self.pub.undeclare()


@pytest.fixture(scope="module")
def doors(setup):
    st, sid, token, c = setup
    d = Doors(st, sid, token, c)
    yield d
    d.close()


def _wait_seq(c, sid, seq):
    return wait_until(lambda: (s := c.get(f"/api/sessions/{sid}").json())["gesture_seq"] == seq and s,
                      10, message=f"gesture {seq} applied")


def test_skeleton_gesture_interpreted_identically_over_each_door(setup, doors):
    st, sid, token, c = setup
    # a sensor frame rotated 90 degrees about z and shifted: p_robot = R p_sensor + t
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([1.0, 0.5, 0.2])
    sensor = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    robot = sensor @ R.T + t
    r = c.post(f"/api/sessions/{sid}/calibration", json={"sensor_points": sensor.tolist(), "robot_points": robot.tolist()})
    assert r.status_code == 200, r.text
    assert r.json()["rms_residual"] < 1e-9
    np.testing.assert_allclose(r.json()["rotation"], R, atol=1e-9)

    # right wrist in robot frame (1.8, -0.8, 0), forearm pointing +y: pushes in
    wrist_r = np.linalg.solve(R, np.array([1.8, -0.8, 0.0]) - t)
    elbow_r = np.linalg.solve(R, np.array([1.8, -1.1, 0.0]) - t)
    skeleton = {"kind": "skeleton",
                "right": {"wrist": wrist_r.tolist(), "elbow": elbow_r.tolist()},
                "left": {"wrist": [9.0, 9.0, 0.0], "elbow": [9.0, 9.5, 0.0]}}
    seen = {}
    for seq, door in enumerate(("rest", "ws", "zenoh"), start=100):
        doors.send(door, {**skeleton, "seq": seq})
        s = _wait_seq(c, sid, seq)
        seen[door] = (s["gesture_o"], s["gesture_d"], s["active_hand"] if s["gesture_active"] else "right")
    assert seen["rest"] == seen["ws"] == seen["zenoh"], seen
    o, d, hand = seen["rest"]
    np.testing.assert_allclose(d, [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(o, [1.8, -0.8 + 0.1], atol=1e-9)  # xi_push = 0.1 in front of the wrist
    assert not doors.ws_errors


def _wait_phase(rec: StateRecorder, low=0.0, high=0.15, timeout=10.0):
    def ok():
        recent = rec.window(0.1)
        return recent and low <= recent[-1][3]["phase"] < high
    wait_until(ok, timeout, 0.002, message="phase near 0")


def test_same_gesture_sequence_same_weights_over_each_door(setup, doors):
    st, sid, token, c = setup
    tel = StateRecorder(st, "r1", key=keys.robot_telemetry("r1"))
    deltas = {}
    try:
        for door in ("rest", "ws", "zenoh"):
            time.sleep(1.0)  # after an undo the DMP state settles back on the pattern
            w0 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
            _wait_phase(tel)
            assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
            end = time.monotonic() + 2 * PERIOD_S
            k = 0
            while time.monotonic() < end:
                doors.send(door, {"kind": "point", "o": O, "d": D, "seq": 1000 + k})
                k += 1
                time.sleep(0.05)
            r = c.post(f"/api/sessions/{sid}/coaching/stop")
            assert r.status_code == 200, r.text
            summary = r.json()["step"]["summary"]
            assert summary["gestures"].get(f"{door}:point", 0) > 50, summary
            w1 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
            deltas[door] = w1 - w0
            assert c.post(f"/api/sessions/{sid}/undo").status_code == 200
            np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w0)
    finally:
        tel.close()
    ref = deltas["rest"]
    scale = float(np.linalg.norm(ref))
    assert scale > 0.5, f"coaching barely changed the weights ({scale})"
    for door in ("ws", "zenoh"):
        rel = float(np.linalg.norm(deltas[door] - ref)) / scale
        print(f"{door}: relative difference of the weight change vs rest {rel:.2%}")
        assert rel < 0.10, f"{door} differs from rest by {rel:.1%} of the weight change"
    assert not doors.ws_errors
