"""Gestures over REST, the WebSocket and Zenoh take one path and give the same result.

1. The same skeleton gesture (through the session's calibration) sent over each door is
   interpreted identically: the same origin, direction and active hand, to the last bit,
   read from the control loop's telemetry while that gesture is the active one.
2. The same point-gesture stream (push-in, two periods of coaching from phase 0, counted in
   control ticks) sent over each door is counted for that door alone and coaches the same
   way: the path moves along d at o, and less far from it. How much depends on when the
   gestures arrive (transport timing, machine load), so the doors are not compared by size.
"""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest
import zenoh
from websockets.sync.client import connect as ws_connect

from server.wire import keys
from tests.support.stack import Stack, StateRecorder, wait_until

pytestmark = pytest.mark.integration

O = [1.8, -0.6]
D = [0.0, 1.0]
PERIOD_S = 2.0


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
        # BLOCK: zenoh's default for put drops under congestion, and each gesture must arrive
        self.pub = st.zenoh().declare_publisher(
            keys.robot_gesture("r1"), congestion_control=zenoh.CongestionControl.BLOCK
        )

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
def doors(planar3_session):
    st, sid, token, c = planar3_session
    d = Doors(st, sid, token, c)
    yield d
    d.close()


def _applied(tel: StateRecorder, doors: Doors, door: str, gesture: dict, first_seq: int) -> dict:
    """Send ``gesture`` over ``door`` with a new seq until a telemetry message shows it applied
    and active (a gesture older than the 200 ms watchdog shows applied but off: sent again)."""
    for seq in range(first_seq, first_seq + 20):
        doors.send(door, {**gesture, "seq": seq})
        try:
            message = wait_until(
                lambda: next((m for *_, m in list(tel.samples) if m.get("gesture_seq") == seq), None),
                10,
                0.002,
                message=f"gesture {seq} in the telemetry",
            )
        except TimeoutError:
            state = doors.c.get(f"/api/sessions/{doors.sid}").json()
            pytest.fail(
                f"{door} gesture {seq} never reached the telemetry; session counters {state['counters']}, "
                f"drops {state['drops']}, last telemetry {tel.samples[-1][3] if tel.samples else None}"
            )
        if message["gesture_active"]:
            return message
    pytest.fail(f"no {door} gesture was ever active in the telemetry")


def test_skeleton_gesture_interpreted_identically_over_each_door(planar3_session, doors):
    st, sid, token, c = planar3_session
    # a sensor frame rotated 90 degrees about z and shifted: p_robot = R p_sensor + t
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([1.0, 0.5, 0.2])
    sensor = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    robot = sensor @ R.T + t
    r = c.post(
        f"/api/sessions/{sid}/calibration", json={"sensor_points": sensor.tolist(), "robot_points": robot.tolist()}
    )
    assert r.status_code == 200, r.text
    assert r.json()["rms_residual"] < 1e-9
    np.testing.assert_allclose(r.json()["rotation"], R, atol=1e-9)

    # right wrist in robot frame (1.8, -0.8, 0), forearm pointing +y: pushes in
    wrist_r = np.linalg.solve(R, np.array([1.8, -0.8, 0.0]) - t)
    elbow_r = np.linalg.solve(R, np.array([1.8, -1.1, 0.0]) - t)
    skeleton = {
        "kind": "skeleton",
        "right": {"wrist": wrist_r.tolist(), "elbow": elbow_r.tolist()},
        "left": {"wrist": [9.0, 9.0, 0.0], "elbow": [9.0, 9.5, 0.0]},
    }
    seen = {}
    tel = StateRecorder(st, "r1", key=keys.robot_telemetry("r1"))
    try:
        for base, door in ((100, "rest"), (200, "ws"), (300, "zenoh")):
            m = _applied(tel, doors, door, skeleton, base)
            seen[door] = (m["gesture_o"], m["gesture_d"], m["active_hand"])
            # the next door starts from no gesture: its release applied first (the doors' paths
            # differ in speed, so a zenoh gesture could overtake a WebSocket release)
            doors.send(door, {"kind": "release", "seq": base + 50})
            wait_until(
                lambda: any(m.get("gesture_seq") == base + 50 for *_, m in list(tel.samples)),
                10,
                0.002,
                message=f"the {door} release in the telemetry",
            )
    finally:
        tel.close()
    assert seen["rest"] == seen["ws"] == seen["zenoh"], seen
    o, d, hand = seen["rest"]
    assert hand == "right"  # the right hand pushes; the left one rests far away
    np.testing.assert_allclose(d, [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(o, [1.8, -0.8 + 0.1], atol=1e-9)  # xi_push = 0.1 in front of the wrist
    assert not doors.ws_errors


def _latest(tel: StateRecorder) -> dict:
    return wait_until(lambda: tel.samples and tel.samples[-1][3], 10, 0.002, message="telemetry")


def test_same_gesture_sequence_same_weights_over_each_door(planar3_session, doors):
    st, sid, token, c = planar3_session
    tel = StateRecorder(st, "r1", key=keys.robot_telemetry("r1"))
    ticks_per_period = round(PERIOD_S / 0.002)
    deltas, paths = {}, {}
    try:
        for base, door in ((1000, "rest"), (5000, "ws"), (9000, "zenoh")):
            w0 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
            # from phase 0: the first telemetry of a new period (phase wrapped since the last one)
            wait_until(
                lambda: len(tel.samples) > 1 and tel.samples[-1][3]["phase"] < tel.samples[-2][3]["phase"],
                10,
                0.002,
                message="phase 0",
            )
            assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
            start_tick = _latest(tel)["tick"]
            k = 0
            while _latest(tel)["tick"] < start_tick + 2 * ticks_per_period:  # two periods of control ticks
                doors.send(door, {"kind": "point", "o": O, "d": D, "seq": base + k})
                k += 1
                time.sleep(0.05)  # the coach's pace (20 Hz); nothing is asserted on it
            r = c.post(f"/api/sessions/{sid}/coaching/stop")
            assert r.status_code == 200, r.text
            summary = r.json()["step"]["summary"]
            assert set(summary["gestures"]) == {f"{door}:point"}, summary  # this door's, and only its
            assert 0 < summary["gesture_count"] <= k, summary
            w1 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
            deltas[door] = w1 - w0
            paths[door] = c.get(f"/api/sessions/{sid}/path").json()
            assert c.post(f"/api/sessions/{sid}/undo").status_code == 200
            np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w0)
    finally:
        tel.close()
    for door, path in paths.items():
        original, current = np.array(path["original"])[:, :2], np.array(path["current"])[:, :2]
        near = int(np.argmin(np.linalg.norm(original - O, axis=1)))
        moved = float((current[near] - original[near]) @ np.array(D))
        far = np.linalg.norm(original - O, axis=1) > 2 * 0.35
        far_change = float(np.linalg.norm(current[far] - original[far], axis=1).max())
        print(f"{door}: the path moved {moved:.3f} m along d at o, {far_change:.3f} m at most far from it")
        assert float(np.linalg.norm(deltas[door])) > 0.5, f"{door}: coaching barely changed the weights"
        assert moved > 0.02, f"{door}: the path moved {moved:.3f} m along d at o"
        assert far_change < moved, f"{door}: far side moved {far_change:.3f} m, at o {moved:.3f} m"
    assert not doors.ws_errors
