"""A gesture's lease (``lease_ms``): it holds the field without renewal for as long as it asked,
whichever door brought it, and a coach WebSocket that closes while its gesture holds releases it
(the field goes off by a release, not by waiting for the lease to run out)."""

from __future__ import annotations

import json

import pytest
from websockets.sync.client import connect as ws_connect

from server.wire import keys
from tests.support.stack import StateRecorder, wait_until

pytestmark = pytest.mark.integration

POINT = {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}
#: control ticks (2 ms) the gesture must hold without a renewal: 300 ms, beyond the default 200 ms
HOLD_TICKS = 150


@pytest.fixture(scope="module")
def telemetry(planar3_stack):
    """``r1``'s telemetry, recorded from before the module's session starts."""
    recorder = StateRecorder(planar3_stack, "r1", key=keys.robot_telemetry("r1"))
    yield recorder
    recorder.close()


def _telemetry_with(telemetry, seq: int) -> list[dict]:
    return [m for *_, m in telemetry.samples if m.get("gesture_seq") == seq]


def test_a_rest_gesture_holds_for_its_lease_without_renewal(telemetry, planar3_session):
    st, sid, token, client = planar3_session
    seq = 7001
    r = client.post(f"/api/sessions/{sid}/gestures", json={"gestures": [{**POINT, "seq": seq, "lease_ms": 1000}]})
    assert r.status_code == 200, r.text
    first = wait_until(
        lambda: [m for m in _telemetry_with(telemetry, seq) if m["gesture_active"]],
        10,
        message="the gesture in the telemetry",
    )[0]
    # the telemetry HOLD_TICKS control ticks later, with no renewal sent: the field is still on
    later = wait_until(
        lambda: [m for m in _telemetry_with(telemetry, seq) if m["tick"] >= first["tick"] + HOLD_TICKS],
        10,
        message=f"telemetry {HOLD_TICKS} ticks after the gesture",
    )[0]
    assert later["gesture_active"], "a gesture with a 1000 ms lease went off after 300 ms"
    r = client.post(f"/api/sessions/{sid}/gestures", json={"gestures": [{"kind": "release"}]})
    assert r.status_code == 200, r.text


def test_a_closing_coach_socket_releases_its_held_gesture(telemetry, planar3_session):
    st, sid, token, client = planar3_session
    before = client.get(f"/api/sessions/{sid}").json()
    seq = 7002
    with ws_connect(f"ws://127.0.0.1:{st.api_port}/api/sessions/{sid}/ws", max_size=None) as ws:
        ws.send(json.dumps({"token": token}))
        while json.loads(ws.recv(timeout=10)).get("type") != "state":
            pass
        ws.send(json.dumps({"type": "gesture", "gesture": {**POINT, "seq": seq, "lease_ms": 1000}}))
        wait_until(
            lambda: [m for m in _telemetry_with(telemetry, seq) if m["gesture_active"]],
            10,
            message="the socket's gesture in the telemetry",
        )
    # applied, not only received: the next tick applies what the service queued (up to 2 ms later)
    after = wait_until(
        lambda: (
            (s := client.get(f"/api/sessions/{sid}").json())
            and s["counters"].get("gestures_ws", 0) >= before["counters"].get("gestures_ws", 0) + 2
            and s["counters"].get("gestures_applied", 0) >= before["counters"].get("gestures_applied", 0) + 2
            and s
        ),
        10,
        message="the release sent for the closed socket, applied",
    )
    assert not after["gesture_active"]
    assert after["counters"].get("gestures_stale", 0) == before["counters"].get("gestures_stale", 0), (
        "the field went off by running out its lease, not by a release"
    )
