"""Payload schemas: time stamps are finite and non-negative but not capped; error statuses; strict inputs
(unknown fields and coercions refused)."""

from __future__ import annotations

import json

import pytest

from server.wire.protocol import (
    CommandPayload,
    ProtocolError,
    StatePayload,
    TelemetryPayload,
    decode,
    parse_json,
)

TELEMETRY = {
    "session_id": "s-1",
    "tick": 1,
    "phase": 0.0,
    "omega": 3.0,
    "c_y": [0.0, 0.0],
    "s": 0.0,
    "behaviour_version": 0,
    "q": [0.0, 0.0, 0.0],
    "x": [1.0, 0.0, 0.0],
    "coaching": "off",
    "pattern": "coached",
    "robot": "alive",
    "late_ticks": 0,
}


def _payloads(t):
    return [
        (CommandPayload, {"v": 1, "seq": 1, "t": t, "q": [0.0], "qd": [0.0]}),
        (StatePayload, {"v": 1, "seq": 1, "t": t, "q": [0.0], "qd": [0.0], "x": [0.0, 0.0, 0.0]}),
        (TelemetryPayload, {**TELEMETRY, "t": t}),
    ]


@pytest.mark.parametrize("t", [0.0, 1.0e6 + 1.0, 1.0e7, 1.0e12])
def test_time_stamps_are_not_capped(t):
    """After 11.6 days (1e6 s) of uptime the service must still be able to command."""
    for model, obj in _payloads(t):
        assert decode(model, json.dumps(obj)).t == t


@pytest.mark.parametrize("raw", ["NaN", "Infinity", "-Infinity", "1e999", "-1.0"])
def test_time_stamps_must_be_finite_and_non_negative(raw):
    for model, obj in _payloads(0.0):
        text = json.dumps(obj).replace('"t": 0.0', f'"t": {raw}')
        with pytest.raises(ProtocolError) as info:
            decode(model, text)
        assert info.value.status == 422


def test_coordinates_stay_capped():
    with pytest.raises(ProtocolError):
        decode(CommandPayload, {"v": 1, "seq": 1, "t": 1.0e7, "q": [2.0e6], "qd": [0.0]})


def test_protocol_error_status():
    for raw in (b"{oops", b"\xff\xfe", b" " * ((1 << 20) + 1)):
        with pytest.raises(ProtocolError) as info:
            parse_json(raw)
        assert info.value.status == 400, raw[:10]
    with pytest.raises(ProtocolError) as info:
        parse_json('{"a": NaN}')
    assert info.value.status == 422
    with pytest.raises(ProtocolError) as info:
        decode(CommandPayload, {"v": 1})
    assert info.value.status == 422


# -- strict inputs: unknown fields and coercions are refused on every door ---------------------

from server.wire.protocol import (  # noqa: E402
    CalibrationRequest,
    GestureBatch,
    RobotInfo,
    RpcRequest,
    SessionCreate,
    WsGestureMessage,
    WsHello,
    decode_gesture,
)

POINT = {"v": 1, "kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0], "seq": 3}
STATE = {"v": 1, "seq": 1, "t": 0.5, "q": [0.1, 0.2], "qd": [0.0, 0.0], "x": [1.0, 0.0, 0.0]}
COMMAND = {"v": 1, "seq": 1, "t": 0.5, "q": [0.1, 0.2], "qd": [0.0, 0.0], "gesture_seq": None}
INFO = {
    "v": 1,
    "robot_id": "r1",
    "model": "planar3",
    "n_joints": 1,
    "joint_names": ["j"],
    "lower": [-1.0],
    "upper": [1.0],
    "velocity_limit": [2.0],
}
HAND = {"wrist": [1.0, 0.0, 1.0], "elbow": [0.7, 0.0, 0.6]}

INPUTS = [
    (lambda d: decode_gesture(d), POINT),
    (lambda d: decode_gesture(d), {"v": 1, "kind": "skeleton", "right": HAND}),
    (lambda d: decode_gesture(d), {"v": 1, "kind": "release"}),
    (lambda d: decode(StatePayload, d), STATE),
    (lambda d: decode(CommandPayload, d), COMMAND),
    (lambda d: decode(RobotInfo, d), INFO),
    (lambda d: decode(RpcRequest, d), {"v": 1, "op": "health", "token": None, "args": {}}),
    (lambda d: decode(SessionCreate, d), {"robot_id": "r1"}),
    (lambda d: decode(GestureBatch, d), {"gestures": [POINT]}),
    (lambda d: decode(WsHello, d), {"token": None}),
    (lambda d: decode(WsGestureMessage, d), {"type": "gesture", "gesture": POINT}),
    (
        lambda d: decode(CalibrationRequest, d),
        {
            "sensor_points": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
            "robot_points": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
        },
    ),
]


@pytest.mark.parametrize("parse,good", INPUTS)
def test_every_input_refuses_an_extra_field(parse, good):
    parse(json.loads(json.dumps(good)))  # the good one passes
    with pytest.raises(ProtocolError, match="force: Extra inputs are not permitted") as exc:
        parse({**good, "force": 99})
    assert exc.value.status == 422


def test_an_extra_field_inside_a_nested_input_is_refused():
    with pytest.raises(ProtocolError, match="Extra inputs"):
        decode(GestureBatch, {"gestures": [{**POINT, "force": 99}]})
    with pytest.raises(ProtocolError, match="Extra inputs"):
        decode_gesture({"v": 1, "kind": "skeleton", "right": {**HAND, "force": 99}})


@pytest.mark.parametrize(
    "bad",
    [
        {**POINT, "o": ["1.8", -0.6]},  # a string for a number
        {**POINT, "o": [True, -0.6]},  # a boolean for a number
        {**POINT, "seq": "3"},  # a string for an integer
        {**POINT, "seq": 3.0},  # a float for an integer
        {**POINT, "v": "1"},  # a string for the version
    ],
)
def test_no_coercion(bad):
    with pytest.raises(ProtocolError):
        decode_gesture(bad)


def test_json_integers_are_valid_floats():
    g = decode_gesture({**POINT, "o": [2, -1], "d": [0, 1]})
    assert g.o == [2.0, -1.0] and all(type(v) is float for v in g.o + g.d)
    state = decode(StatePayload, {**STATE, "t": 1, "q": [0, 1]})
    assert state.t == 1.0 and state.q == [0.0, 1.0]


def test_no_coercion_in_requests():
    with pytest.raises(ProtocolError):
        decode(SessionCreate, {"robot_id": 7})
    with pytest.raises(ProtocolError):
        decode(WsHello, {"token": 12345})
    with pytest.raises(ProtocolError):
        decode(RpcRequest, {"v": 1, "op": "health", "args": [], "token": None})


@pytest.mark.parametrize("lease_ms", [0, 9, 1001, 500.0, "500", True, -1])
def test_a_lease_outside_10_to_1000_ms_or_not_an_integer_is_refused(lease_ms):
    with pytest.raises(ProtocolError, match="lease_ms") as exc:
        decode_gesture({**POINT, "lease_ms": lease_ms})
    assert exc.value.status == 422


def test_a_lease_is_taken_on_point_and_skeleton_gestures_not_on_a_release():
    assert decode_gesture({**POINT, "lease_ms": 10}).lease_ms == 10
    assert decode_gesture({"v": 1, "kind": "skeleton", "right": HAND, "lease_ms": 1000}).lease_ms == 1000
    assert decode_gesture(POINT).lease_ms is None
    with pytest.raises(ProtocolError, match="lease_ms"):
        decode_gesture({"v": 1, "kind": "release", "lease_ms": 500})
