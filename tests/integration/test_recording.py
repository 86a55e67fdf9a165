"""Recording and replay on a real stack (router, service, API, simulated robots on loopback).

1. Recording: a short coached planar3 session (gestures over REST, the WebSocket and Zenoh;
   coaching start / stop, undo, pattern switch) is downloaded from
   ``GET /api/sessions/{sid}/recording.mcap`` twice while it goes on; the ``mcap`` reader
   opens each file and finds every channel (messages valid against their JSON schemas),
   every door's gestures and every event; the
   second download holds later states than the first.
2. Replay: a plain skeleton recording (``/coach/skeleton``, the coach's right hand pushing,
   wrist and elbow placed so that eq. 18-21 give o just off the Talos circle and d = -x,
   through a calibration the test posts first) is replayed by ``dmp-coach gestures replay``
   into a talos_left_arm session with coaching on; the learned path (``GET /path``) moves
   along d near o, and much less on the far side of the circle.
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from pathlib import Path

import httpx
import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from websockets.sync.client import connect as ws_connect

from server.wire import keys
from tests.support.stack import Stack, commanding_session, wait_until

pytestmark = pytest.mark.integration

DMP_COACH = str(Path(sys.executable).with_name("dmp-coach"))
CHANNELS = {"/robot/state", "/robot/command", "/telemetry", "/coach/gesture", "/events"}  # with messages here


def _download(c: httpx.Client, sid: str) -> tuple[httpx.Response, dict]:
    r = c.get(f"/api/sessions/{sid}/recording.mcap")
    assert r.status_code == 200, r.text[:500]
    reader = make_reader(io.BytesIO(r.content))
    summary = reader.get_summary()
    topics = {ch.id: ch.topic for ch in summary.channels.values()}
    messages: dict[str, list] = {t: [] for t in topics.values()}
    for schema, channel, message in reader.iter_messages():
        body = json.loads(message.data)
        if len(messages[channel.topic]) < 20 or channel.topic in ("/coach/gesture", "/events"):
            jsonschema.validate(body, json.loads(schema.data))  # the service's payloads fit their schemas
        messages[channel.topic].append((message.log_time, body))
    return r, messages


def _check_states_accounted_for(content: bytes, recording: dict) -> None:
    """Every state between the first and the last recorded one is in the file or listed as missed
    (by the robot's seq, which is also each state's MCAP sequence)."""
    reader = make_reader(io.BytesIO(content))
    seqs, gaps = [], {}
    for _, channel, message in reader.iter_messages(topics=["/robot/state", "/robot/state_missed"]):
        body = json.loads(message.data)
        if channel.topic == "/robot/state":
            assert message.sequence == body["seq"] & 0xFFFFFFFF
            seqs.append(body["seq"])
        else:
            gaps[body["first_seq"]] = body["last_seq"]
    for before, after in zip(seqs, seqs[1:]):
        assert after == before + 1 or gaps.get(before + 1) == after - 1, (before, after)
    missed = sum(last - first + 1 for first, last in gaps.items())
    counters = {m.name: m.metadata for m in reader.iter_metadata()}["recording"]
    assert int(counters["missed_states"]) == missed <= recording["missed_states"]


def test_a_coached_session_downloads_as_mcap_with_every_channel(tmp_path):
    with Stack(tmp_path) as stack:
        stack.start_sim("planar3", "r1")
        sid, token, c = commanding_session(stack, "r1")
        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
        point = {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}
        for k in range(10):
            r = c.post(f"/api/sessions/{sid}/gestures", json={"gestures": [{**point, "seq": k + 1}]})
            assert r.status_code == 200, r.text
        # sensor frame; the forearm has a component on every axis, so it points in the robot's x-y plane
        skeleton = {"kind": "skeleton", "seq": 11, "right": {"wrist": [0.7, 0.1, 0.3], "elbow": [0.95, 0.0, 0.45]}}
        r = c.post(f"/api/sessions/{sid}/gestures", json={"gestures": [skeleton]})
        assert r.status_code == 200, r.text
        with ws_connect(f"ws://127.0.0.1:{stack.api_port}/api/sessions/{sid}/ws") as ws:
            ws.send(json.dumps({"token": token}))
            assert json.loads(ws.recv(timeout=10))["role"] == "coach"
            ws.send(json.dumps({"type": "gesture", "gesture": {**point, "seq": 12}}))
            # the WebSocket gesture has reached the loop when the session's gesture_seq says so
            wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["gesture_seq"] == 12, 20, message="ws gesture")
        # closed holding gesture 12: the API releases it; wait for that before the next door
        wait_until(
            lambda: c.get(f"/api/sessions/{sid}").json()["counters"].get("gestures_ws") == 2,
            20,
            message="the release for the closed socket",
        )
        pub = stack.zenoh().declare_publisher(keys.robot_gesture("r1"))
        pub.put(json.dumps({"v": 1, **point, "seq": 13}))
        wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["gesture_seq"] == 13, 20, message="zenoh gesture")
        assert (
            c.post(f"/api/sessions/{sid}/gestures", json={"gestures": [{"kind": "release", "seq": 14}]}).status_code
            == 200
        )
        assert c.post(f"/api/sessions/{sid}/coaching/stop").status_code == 200

        r, first = _download(c, sid)
        assert r.headers["content-type"] == "application/octet-stream"
        assert f'filename="{sid}.mcap"' in r.headers["content-disposition"]
        assert int(r.headers["content-length"]) == len(r.content)
        assert set(first) >= CHANNELS
        _check_states_accounted_for(r.content, c.get(f"/api/sessions/{sid}").json()["recording"])
        for topic in CHANNELS:
            assert first[topic], f"no message on {topic}"
        gestures = [body for _, body in first["/coach/gesture"]]
        assert {g["source"] for g in gestures} == {"rest", "ws", "zenoh"}
        # the socket closed holding gesture 12: the API's release for it follows (no seq)
        assert [g.get("seq") for g in gestures] == [*range(1, 13), None, 13, 14]
        assert gestures[12]["kind"] == "release" and gestures[12]["source"] == "ws"
        assert [g["kind"] for g in gestures].count("skeleton") == 1 and gestures[-1]["kind"] == "release"
        kinds = [body["kind"] for _, body in first["/events"]]
        assert "coaching_start" in kinds and "coaching_stop" in kinds
        # the configuration at start and after the step: parameters, learner and the weights in force
        configurations = [body for _, body in first["/session/configuration"]]
        assert [c["reason"] for c in configurations] == ["start", "coaching_stop"]
        state = c.get(f"/api/sessions/{sid}").json()
        assert configurations[-1]["weights"] != configurations[0]["weights"]
        assert configurations[-1]["learner"] == state["parameters"]["learner"]
        assert configurations[-1]["coupling"] == state["parameters"]["coupling"]
        telemetry = first["/telemetry"][-1][1]
        assert {"c_y", "c_y_norm", "s", "omega", "phase"} <= set(telemetry)
        assert telemetry["c_y_norm"] == pytest.approx(math.hypot(*telemetry["c_y"]))
        assert len(first["/robot/state"][0][1]["q"]) == 3 and len(first["/robot/command"][0][1]["q"]) == 3

        # more happens; a second download while recording goes on holds it, and later states
        assert c.post(f"/api/sessions/{sid}/undo").status_code == 200
        assert c.post(f"/api/sessions/{sid}/pattern", json={"pattern": "original"}).status_code == 200
        r2, second = _download(c, sid)
        span = (second["/robot/state"][-1][0] - second["/robot/state"][0][0]) / 1e9
        print(
            f"recording: {len(r2.content)} bytes for {span:.1f} s of session "
            f"({len(r2.content) / span * 30 / 1e6:.2f} MB per 30 s)"
        )
        kinds = [body["kind"] for _, body in second["/events"]]
        assert "undo" in kinds and "pattern" in kinds
        undone = [body for _, body in second["/session/configuration"]][-1]
        assert undone["reason"] == "undo" and undone["weights"] == configurations[0]["weights"]
        assert second["/robot/state"][-1][0] > first["/robot/state"][-1][0]
        assert len(second["/robot/command"]) > len(first["/robot/command"])

        assert httpx.get(f"{stack.api_url}/api/sessions/s-unknown/recording.mcap").status_code == 404


# ------------------------------------------------------------------------------------ replay

YAW = math.pi  # the sensor looks back at the robot: x_robot = -x_sensor + 2 m
ROTATION = np.array([[math.cos(YAW), -math.sin(YAW), 0.0], [math.sin(YAW), math.cos(YAW), 0.0], [0.0, 0.0, 1.0]])
TRANSLATION = np.array([2.0, 0.0, 0.0])


def to_sensor(p) -> list[float]:
    """Robot frame -> sensor frame: R^T (p - t)."""
    return ((np.asarray(p, dtype=float) - TRANSLATION) @ ROTATION).tolist()


def write_push_recording(path: Path, o: np.ndarray, d: np.ndarray, xi: float, seconds: float, hz: float = 30.0) -> int:
    """A plain skeleton recording of the right hand pushing so that eq. 18 and 20 give (o, d):
    d = unit(wrist - elbow), o = wrist + xi d. The left hand hangs far from the robot."""
    wrist = o - xi * d
    elbow = wrist - 0.25 * d
    left_wrist = o + np.array([1.2, -0.6, -0.8])
    joints = {
        "right_shoulder": to_sensor(elbow + [0.0, 0.0, 0.3]),
        "right_elbow": to_sensor(elbow),
        "right_wrist": to_sensor(wrist),
        "left_shoulder": to_sensor(left_wrist + [0.0, 0.0, 0.6]),
        "left_elbow": to_sensor(left_wrist + [0.0, 0.0, 0.3]),
        "left_wrist": to_sensor(left_wrist),
    }
    n = int(seconds * hz)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/coach/skeleton", "json", 0)
        for k in range(n):
            t = int((1_765_620_000.0 + k / hz) * 1e9)
            w.add_message(cid, t, json.dumps({"joints": joints}).encode(), t)
        w.finish()
    return n


def test_a_replayed_skeleton_recording_changes_the_talos_path_as_eq_18_21_say(tmp_path):
    with Stack(tmp_path) as stack:
        stack.start_sim("talos_left_arm", "t1")
        sid, token, c = commanding_session(stack, "t1")
        state = c.get(f"/api/sessions/{sid}").json()
        xi = state["parameters"]["gesture"]["xi_push"]
        before = np.array(c.get(f"/api/sessions/{sid}/path").json()["current"])
        center = before.mean(axis=0)

        # the stated calibration: robot points around the path, sensor points through R, t
        robot_points = [
            center + off for off in ([0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.3], [-0.2, -0.2, -0.2], [0.1, 0.2, -0.3])
        ]
        r = c.post(
            f"/api/sessions/{sid}/calibration",
            json={
                "sensor_points": [to_sensor(p) for p in robot_points],
                "robot_points": [p.tolist() for p in robot_points],
            },
        )
        assert r.status_code == 200, r.text
        assert r.json()["rms_residual"] < 1e-6

        # o 4 cm off the side of the circle (largest y), pushing along -x (paper Fig. 9, x-y push)
        k_near = int(np.argmax(before[:, 1]))
        d = np.array([-1.0, 0.0, 0.0])
        o = before[k_near] - 0.04 * d
        n = write_push_recording(tmp_path / "push.mcap", o, d, xi, seconds=12.0)

        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
        result = subprocess.run(
            [
                DMP_COACH,
                "gestures",
                "replay",
                str(tmp_path / "push.mcap"),
                "--session",
                sid,
                "--token",
                token,
                "--api",
                stack.api_url,
                "--speed",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert result.returncode == 0, result.stderr + stack.logs()
        # every replayed gesture and the final release reached the loop
        wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["gesture_seq"] == n + 1, 20, message="the release")
        stop = c.post(f"/api/sessions/{sid}/coaching/stop")
        assert stop.status_code == 200, stop.text
        summary = stop.json()["step"]["summary"]
        # every skeleton was read with the right hand active (nearer the end-effector: eq. 18, 20)
        assert summary["gestures"].get("rest:right") == n, summary

        after = np.array(c.get(f"/api/sessions/{sid}/path").json()["current"])
        change = after - before  # at equal phase
        near = change[k_near]
        k_far = int(np.argmin(before[:, 1]))  # the opposite side of the circle, 0.2 m from o's side
        far = float(np.linalg.norm(change[k_far]))
        shift = float(near @ d)
        print(
            f"replay: path moved {shift * 1000:.1f} mm along d near o ({near.round(4).tolist()}), "
            f"{far * 1000:.1f} mm on the far side; {summary['learning_ticks']} learning ticks"
        )
        assert shift > 0.01, f"the path near o moved only {shift:.4f} m along d\n{stack.logs()}"
        assert shift > 0.8 * np.linalg.norm(near), f"the change near o is not along d: {near}"
        assert far < 0.3 * shift, f"far side moved {far:.4f} m vs {shift:.4f} m near o"
