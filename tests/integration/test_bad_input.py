"""Bad input over each door (REST, WebSocket, Zenoh) is refused clearly; nothing breaks.

REST and WebSocket answer every bad request with a 4xx and a message; on Zenoh a bad payload
is a logged and counted drop (visible in the session state's ``drops``). Coaching is ON
throughout, so a bad gesture that got through would change the weights: they must not move,
and the service keeps running.
"""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
import zenoh
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect as ws_connect

from server.wire import keys
from tests.support.stack import StateRecorder, auth, wait_until

pytestmark = pytest.mark.integration

GOOD = {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}


@pytest.fixture(scope="module")
def coaching(planar3_session):
    """The module's session, coaching."""
    _, sid, _, c = planar3_session
    assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
    return planar3_session


def _weights(c, sid):
    return np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])


def _assert_untouched(st, c, sid, w0):
    # A gesture that slipped through was queued before its refusal came back, so the control
    # tick after it applies it: wait on the loop's tick numbers, 25 ticks past the first
    # telemetry seen from now, and look at that tick's field.
    tel = StateRecorder(st, "r1", key=keys.robot_telemetry("r1"))
    try:
        first = wait_until(lambda: tel.samples and tel.samples[0][3]["tick"], 10, 0.002, message="telemetry")
        later = wait_until(
            lambda: next((m for *_, m in list(tel.samples) if m["tick"] >= first + 25), None),
            10,
            0.002,
            message="25 more control ticks",
        )
    finally:
        tel.close()
    assert not later["gesture_active"], "a bad gesture switched the field on"
    s = c.get(f"/api/sessions/{sid}").json()
    np.testing.assert_array_equal(_weights(c, sid), w0)
    assert st.procs["service"].alive() and st.procs["api"].alive()
    assert s["robot"] == "alive" and s["commanding"]


def _gestures_body(g) -> bytes:
    return json.dumps({"gestures": [g]}, allow_nan=True).encode()


REST_CASES = [
    # (name, raw body, expected status, message fragment)
    ("malformed JSON", b'{"gestures": [', 400, "malformed JSON"),
    ("not JSON at all", b"\x00\xff\xfe", 400, "UTF-8"),
    ("NaN", b'{"gestures": [{"kind": "point", "o": [NaN, -0.6], "d": [0, 1]}]}', 422, "NaN"),
    ("Infinity", b'{"gestures": [{"kind": "point", "o": [1.8, -0.6], "d": [Infinity, 1]}]}', 422, "Infinity"),
    ("-Infinity", b'{"gestures": [{"kind": "point", "o": [-Infinity, -0.6], "d": [0, 1]}]}', 422, "Infinity"),
    ("overflow to inf", b'{"gestures": [{"kind": "point", "o": [1e999, -0.6], "d": [0, 1]}]}', 422, "finite"),
    ("huge coordinate", _gestures_body({**GOOD, "o": [1e12, 0.0]}), 422, "less than or equal"),
    ("wrong dimension (4)", _gestures_body({**GOOD, "o": [1, 2, 3, 4], "d": [0, 1, 0, 0]}), 422, "at most 3"),
    ("wrong dimension (1)", _gestures_body({**GOOD, "o": [1.0], "d": [1.0]}), 422, "at least 2"),
    ("o and d differ", _gestures_body({**GOOD, "o": [1.8, -0.6, 0.0]}), 422, "o has 3 entries but d has 2"),
    ("zero direction", _gestures_body({**GOOD, "d": [0.0, 0.0]}), 422, "zero"),
    ("vertical d on a planar robot", _gestures_body({**GOOD, "o": [1.8, -0.6, 0.0], "d": [0, 0, 1]}), 422, "x-y"),
    ("string numbers", _gestures_body({**GOOD, "o": ["a", "b"]}), 422, "valid number"),
    ("unknown kind", _gestures_body({"kind": "wave"}), 422, "kind"),
    ("skeleton without hands", _gestures_body({"kind": "skeleton"}), 422, "at least one hand"),
    (
        "zero-length forearm",
        _gestures_body({"kind": "skeleton", "right": {"wrist": [1, 0, 0], "elbow": [1, 0, 0]}}),
        422,
        "zero length",
    ),
    ("unknown field", json.dumps({"gestures": [GOOD], "extra": 1}).encode(), 422, "extra"),
    ("empty batch", b'{"gestures": []}', 422, "at least 1"),
    ("too many gestures", json.dumps({"gestures": [GOOD] * 1001}).encode(), 422, "at most 1000"),
    ("huge payload", b'{"gestures": [' + b"1," * 600_000 + b"1]}", 413, "too large"),
    ("wrong version", _gestures_body({**GOOD, "v": 7}), 422, "v"),
]


@pytest.mark.parametrize("name,body,status,fragment", REST_CASES, ids=[c[0] for c in REST_CASES])
def test_rest_gestures_refused(coaching, name, body, status, fragment):
    st, sid, token, c = coaching
    w0 = _weights(c, sid)  # this test's own start: tests run in any order
    r = c.post(f"/api/sessions/{sid}/gestures", content=body, headers={"content-type": "application/json"})
    assert r.status_code == status, (r.status_code, r.text)
    detail = r.json()["detail"]
    assert isinstance(detail, str) and fragment.lower() in detail.lower(), detail
    _assert_untouched(st, c, sid, w0)


def test_rest_other_refusals(coaching):
    st, sid, token, c = coaching
    w0 = _weights(c, sid)  # this test's own start: tests run in any order
    api = st.api_url
    body = {"gestures": [GOOD]}
    cases = [
        (httpx.post(f"{api}/api/sessions/{sid}/gestures", json=body), 401, "token"),
        (httpx.post(f"{api}/api/sessions/{sid}/gestures", json=body, headers=auth("wrong")), 403, "wrong"),
        (
            httpx.post(f"{api}/api/sessions/{sid}/gestures", json=body, headers={"Authorization": "Basic x"}),
            401,
            "Bearer",
        ),
        (c.post("/api/sessions/s-0000000000/gestures", json=body), 404, "unknown session"),
        (c.post("/api/sessions/bad*id/gestures", json=body), 404, "unknown session"),
        (c.get("/api/sessions/a.b"), 404, "unknown session"),
        (c.get("/api/behaviours/a.b"), 404, "unknown behaviour"),
        (c.get("/api/sessions/s-0000000000"), 404, "unknown session"),
        (c.get("/api/behaviours/b-0000000000"), 404, "unknown behaviour"),
        (c.post("/api/sessions", json={"robot_id": "nobody"}), 404, "not on the fabric"),
        (c.post("/api/sessions", json={"robot_id": "a/b"}), 422, "pattern"),
        (c.post("/api/sessions", content=b'{"robot_id": "r1", "coupling": {"gamma": Infinity}}'), 422, "Infinity"),
        (c.post("/api/sessions", json={"robot_id": "r1", "coupling": {"gamma": -1}}), 422, "greater than or equal"),
        (c.post("/api/sessions", json={"robot_id": "r1"}), 409, "already has a session"),
        (c.post(f"/api/sessions/{sid}/pattern", json={"pattern": "sideways"}), 422, "pattern"),
        (c.post(f"/api/sessions/{sid}/pattern", json={"pattern": "original"}), 409, "stop coaching"),
        (c.post(f"/api/sessions/{sid}/undo"), 409, "stop coaching"),
        (
            c.post(
                f"/api/sessions/{sid}/calibration",
                json={"sensor_points": [[0, 0, 0]] * 3, "robot_points": [[0, 0, 0]] * 3},
            ),
            422,
            "at least 4",
        ),
        (
            c.post(
                f"/api/sessions/{sid}/calibration",
                json={"sensor_points": [[0, 0, 0]] * 4, "robot_points": [[0, 0, 0]] * 5},
            ),
            422,
            "robot_points has 5",
        ),
        (
            c.post(
                f"/api/sessions/{sid}/calibration", json={"sensor_points": [[0, 0]] * 4, "robot_points": [[0, 0]] * 4}
            ),
            422,
            "at least 3",
        ),
        (
            c.post(
                f"/api/sessions/{sid}/calibration",
                json={"sensor_points": [[0, 0, 0]] * 4, "robot_points": [[1, 1, 1]] * 4},
            ),
            422,
            "",
        ),
        (c.post(f"/api/sessions/{sid}/behaviours", json={"name": ""}), 422, "at least 1"),
        (c.post(f"/api/sessions/{sid}/behaviours/b-0000000000/load"), 404, "unknown behaviour"),
        (c.post(f"/api/sessions/{sid}/coaching/jump"), 422, "start"),
    ]
    for r, status, fragment in cases:
        assert r.status_code == status, (r.request.url, r.status_code, r.text)
        detail = r.json()["detail"]
        assert isinstance(detail, str) and fragment.lower() in detail.lower(), (r.request.url, detail)
    _assert_untouched(st, c, sid, w0)


def _ws(st, sid):
    return ws_connect(f"ws://127.0.0.1:{st.api_port}/api/sessions/{sid}/ws", max_size=None, open_timeout=10)


def _next(ws, kind="error", timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = json.loads(ws.recv(timeout=end - time.monotonic()))
        if msg["type"] == kind:
            return msg
    raise AssertionError(f"no {kind} message")


def test_websocket_refusals(coaching):
    st, sid, token, c = coaching
    w0 = _weights(c, sid)  # this test's own start: tests run in any order
    # unknown session
    with _ws(st, "s-0000000000") as ws:
        ws.send(json.dumps({"token": None}))
        err = _next(ws)
        assert err["status"] == 404 and "unknown session" in err["detail"]
    # a first message that is not a hello
    with _ws(st, sid) as ws:
        ws.send("{not json")
        err = _next(ws)
        assert err["status"] == 400 and "first message" in err["detail"]
    # a wrong token: told so, then only a watcher; its gestures are refused
    with _ws(st, sid) as ws:
        ws.send(json.dumps({"token": "wrong"}))
        err = _next(ws)
        assert err["status"] == 403
        assert _next(ws, "state")["role"] == "watcher"
        ws.send(json.dumps({"type": "gesture", "gesture": GOOD}))
        assert _next(ws)["status"] == 401
    # the coach: every bad message refused with a message, the socket stays open
    with _ws(st, sid) as ws:
        ws.send(json.dumps({"token": token}))
        assert _next(ws, "state")["role"] == "coach"
        bad = [
            ("{oops", 400, "malformed"),
            ('{"type": "gesture", "gesture": {"kind": "point", "o": [NaN, 0], "d": [0, 1]}}', 422, "NaN"),
            ('{"type": "gesture", "gesture": {"kind": "point", "o": [1, 0], "d": [Infinity, 1]}}', 422, "Infinity"),
            (json.dumps({"type": "gesture", "gesture": {**GOOD, "o": [1, 2, 3, 4]}}), 422, "at most 3"),
            (json.dumps({"type": "gesture", "gesture": {**GOOD, "d": [0, 0]}}), 422, "zero"),
            (json.dumps({"type": "gesture", "gesture": {**GOOD, "o": [1.8, -0.6, 0], "d": [0, 0, 1]}}), 422, "x-y"),
            (json.dumps({"type": "dance"}), 422, "type"),
            (json.dumps([1, 2, 3]), 422, ""),
        ]
        for text, status, fragment in bad:
            ws.send(text)
            err = _next(ws)
            assert err["status"] == status and fragment.lower() in err["detail"].lower(), (text, err)
        # a binary frame that is not UTF-8: refused with the decoder's message
        ws.send(b"\xff\xfe{")
        err = _next(ws)
        assert err["status"] == 400 and "utf-8" in err["detail"].lower(), err
        # still open and usable
        ws.send(json.dumps({"type": "telemetry?"}))
        assert _next(ws)["status"] == 422
        assert _next(ws, "telemetry")["session_id"] == sid
    _assert_untouched(st, c, sid, w0)
    # an oversize frame closes that socket (1009), nothing else
    with _ws(st, sid) as ws:
        ws.send(json.dumps({"token": token}))
        _next(ws, "state")
        # the API may close while the frame is still being sent: the send or a later recv raises
        with pytest.raises(ConnectionClosed) as info:
            ws.send("x" * (2 * 1024 * 1024))
            for _ in range(200):
                ws.recv(timeout=5)
        assert info.value.rcvd is None or info.value.rcvd.code == 1009
    _assert_untouched(st, c, sid, w0)


def test_zenoh_refusals_are_counted_drops(coaching):
    st, sid, token, c = coaching
    w0 = _weights(c, sid)  # this test's own start: tests run in any order
    z = st.zenoh()
    before = c.get(f"/api/sessions/{sid}").json()["drops"]
    bad_gestures = [
        b"{oops",
        b"\xff\xfe",
        b'{"v": 1, "kind": "point", "o": [NaN, 0], "d": [0, 1]}',
        b'{"v": 1, "kind": "point", "o": [1, 0], "d": [Infinity, 1]}',
        json.dumps({"v": 1, **GOOD, "o": [1, 2, 3, 4]}).encode(),
        json.dumps({"v": 1, **GOOD, "d": [0, 0]}).encode(),
        json.dumps({"v": 2, **GOOD}).encode(),
        b"[" * 100_000,
        b'{"v": 1, "kind": "point", "o": [' + b"1," * 700_000 + b'1], "d": [0, 1]}',  # > 1 MiB
    ]
    # BLOCK: zenoh's default for put is to drop under congestion, and each of these must arrive
    for payload in bad_gestures:
        z.put(keys.robot_gesture("r1"), payload, congestion_control=zenoh.CongestionControl.BLOCK)
    bad_states = [
        b"{oops",
        b'{"v":1,"seq":1,"t":0,"q":[NaN,0,0],"qd":[0,0,0],"x":[0,0,0]}',
        b'{"v":1,"seq":1,"t":0,"q":[0,0],"qd":[0,0],"x":[0,0,0]}',
    ]

    def state_drops():
        drops = c.get(f"/api/sessions/{sid}").json()["drops"]
        return drops.get("state_invalid", 0) + drops.get("state_dimension", 0)

    # the service keeps the newest STATE_RING states of the robot's 500 Hz stream: a bad one
    # may be pushed out before a stalled tick reads it (by design), so each is sent until counted
    for payload in bad_states:
        counted_before = state_drops()
        for _ in range(10):
            z.put(keys.robot_state("r1"), payload, congestion_control=zenoh.CongestionControl.BLOCK)
            try:
                wait_until(lambda: state_drops() > counted_before, 2, message=f"{payload[:20]!r} counted")
                break
            except TimeoutError:
                continue
        else:
            pytest.fail(f"the bad state {payload[:30]!r} was never counted as a drop")

    def counted():
        drops = c.get(f"/api/sessions/{sid}").json()["drops"]
        g = drops.get("zenoh_gesture_invalid", 0) - before.get("zenoh_gesture_invalid", 0)
        return g == len(bad_gestures) and drops

    try:
        drops = wait_until(counted, 30, message="the bad gestures to be counted")
    except TimeoutError:
        drops = c.get(f"/api/sessions/{sid}").json()["drops"]
        pytest.fail(f"{len(bad_gestures)} bad gestures sent, drops now {drops}, before {before}")
    assert drops
    # a gesture for a robot without a session, and malformed RPCs: refused, not fatal
    z.put(keys.robot_gesture("ghost"), json.dumps({"v": 1, **GOOD}))
    for payload in (
        b"{oops",
        b'{"v": 1, "op": "explode"}',
        b'{"v": 1, "op": "session.get", "args": []}',
        b"[" * 50_000,
    ):
        replies = [r for r in z.get(keys.service_rpc("main"), payload=payload, timeout=5) if r.ok is not None]
        assert replies, payload[:30]
        reply = json.loads(replies[0].ok.payload.to_bytes())
        assert not reply["ok"] and 400 <= reply["status"] < 500 and reply["error"], reply
    health = st.rpc("health")
    assert health["ok"] and health["result"]["drops"].get("rpc_invalid", 0) >= 4
    assert health["result"]["drops"].get("gesture_no_session", 0) >= 1
    _assert_untouched(st, c, sid, w0)
    # and a valid gesture still works afterwards (the field comes on)
    z.put(keys.robot_gesture("r1"), json.dumps({"v": 1, **GOOD, "seq": 7}))
    wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["gesture_seq"] == 7, 5, message="valid gesture applied")
    # released again, so the module's other tests start with the field off
    z.put(keys.robot_gesture("r1"), json.dumps({"v": 1, "kind": "release", "seq": 8}))
    wait_until(
        lambda: (s := c.get(f"/api/sessions/{sid}").json())["gesture_seq"] == 8 and not s["gesture_active"],
        5,
        message="the gesture released",
    )
