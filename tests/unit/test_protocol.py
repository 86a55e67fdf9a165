"""Payload schemas: time stamps are finite and non-negative but not capped; error statuses."""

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

TELEMETRY = {"session_id": "s-1", "tick": 1, "phase": 0.0, "omega": 3.0, "c_y": [0.0, 0.0], "s": 0.0,
             "behaviour_version": 0, "q": [0.0, 0.0, 0.0], "x": [1.0, 0.0, 0.0], "coaching": "off",
             "pattern": "coached", "robot": "alive", "late_ticks": 0}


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
