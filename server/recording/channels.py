"""The channels of a session recording (MCAP): topics, JSON schemas, metadata names.

Every message is JSON (message encoding ``json``) with a JSON schema (schema encoding
``jsonschema``), so Foxglove, PlotJuggler and the ``mcap`` tools open a recording without
any plugin. The schemas are generated from the wire contract's pydantic models
(``server/wire/protocol.py``), the single definition of each payload, with every ``$ref``
inlined (some viewers do not follow references). ``docs/protocol.md`` ("Recordings (MCAP)")
documents them.

Session recording channels

=================  ====================================================================
``/robot/state``    ``StatePayload`` as the service received it (500 Hz)
``/robot/command``  ``CommandPayload`` as the service published it (500 Hz)
``/telemetry``      ``TelemetryPayload`` plus ``c_y_norm`` = |C_y| (~50 Hz)
``/coach/gesture``  every gesture (point, skeleton, release) as received, plus ``source``
``/events``         ``{"kind": ..., "detail": {...}}``: coaching, steps, undo, pattern, ...
``/robot/state_missed``  states missing between two recorded ones, by the robot's ``seq``
``/session/configuration``  coaching parameters, learner, weights: at start, at each step
=================  ====================================================================

Log time: every channel's log time is the service's wall clock (ns since the Unix epoch) when
it received (states, gestures) or published (commands, telemetry) the message, or when the
event happened; a payload's own ``t`` is its publisher's clock and is kept as it is (a
state's ``t``: seconds since its sim started; a command's and telemetry's: the session's
clock). The message ``sequence`` of a state or command is its publisher's ``seq`` (mod 2^32),
so a viewer sees the gaps that ``/robot/state_missed`` lists.

Plain skeleton recordings (made by the dashboard's "record my gestures" or any tool) have one
channel ``/coach/skeleton`` with ``{"joints": {"left_shoulder": [x, y, z], ...}}`` in the
sensor frame; :mod:`server.recording.replay` reads both kinds.
"""

from __future__ import annotations

import copy
import json
from typing import Any

from server.wire.protocol import CommandPayload, GestureAdapter, StatePayload, TelemetryPayload

STATE = "/robot/state"
COMMAND = "/robot/command"
TELEMETRY = "/telemetry"
GESTURE = "/coach/gesture"
EVENTS = "/events"
#: The channel of a plain skeleton recording (read by the replay; the recorder does not write it).
SKELETON = "/coach/skeleton"

STATE_MISSED = "/robot/state_missed"
CONFIGURATION = "/session/configuration"

#: Channels of a session recording, in the order they are registered.
SESSION_CHANNELS = (STATE, COMMAND, TELEMETRY, GESTURE, EVENTS, STATE_MISSED, CONFIGURATION)
#: Channel id of each topic in a session recording (MCAP ids start at 1).
CHANNEL_IDS = {topic: i for i, topic in enumerate(SESSION_CHANNELS, start=1)}
#: Channels the replay takes gestures from.
GESTURE_CHANNELS = (GESTURE, SKELETON)

#: Doors a gesture can come through (``source`` of a ``/coach/gesture`` message).
SOURCES = ("rest", "ws", "zenoh")
#: Event kinds the service records on ``/events`` (others are accepted too).
EVENT_KINDS = ("coaching_start", "coaching_pause", "coaching_stop", "step", "undo", "pattern", "load", "calibration")

#: The six joints of a plain skeleton message, metres in the sensor frame.
SKELETON_JOINTS = ("left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist")

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
#: Metadata records of a session recording.
METADATA_ROBOT = "robot"
METADATA_SESSION = "session"
#: The session's configuration when recording began (also the first ``/session/configuration``).
METADATA_CONFIGURATION = "configuration"
#: Written into each snapshot: the recorder's counters when it was taken (dropped chunks ...).
METADATA_RECORDING = "recording"
#: The MCAP header's profile (empty: no ROS profile) and library name.
PROFILE = ""
LIBRARY = "dmp-coach recorder v1"


def _inline_refs(schema: dict) -> dict:
    """``schema`` with every ``{"$ref": "#/$defs/X"}`` replaced by a copy of ``X`` (no ``$defs``)."""
    defs = schema.get("$defs", {})

    def walk(node):
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return walk(copy.deepcopy(defs[ref[len("#/$defs/") :]]))
            return {k: walk(v) for k, v in node.items() if k not in ("$defs", "discriminator")}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


def _schema(model_schema: dict, title: str, description: str, extra: dict | None = None) -> dict:
    schema = _inline_refs(model_schema)
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        **schema,
        "title": title,
        "description": description,
    }
    if extra:
        schema.setdefault("properties", {}).update(extra)
    return schema


def _gesture_schema() -> dict:
    union = _inline_refs(GestureAdapter.json_schema())
    source = {"type": "string", "enum": list(SOURCES), "description": "the door it came through"}
    variants = []
    for variant in union["oneOf"]:
        variant = dict(variant)
        variant["properties"] = {**variant["properties"], "source": source}
        variant["required"] = sorted(set(variant.get("required", [])) | {"kind", "source"})
        variants.append(variant)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "dmp_coach.Gesture",
        "description": "A coaching gesture as the service received it (point, skeleton or release), "
        "with the door it came through.",
        "type": "object",
        "oneOf": variants,
    }


def channel_schemas() -> dict[str, tuple[str, dict]]:
    """``topic -> (schema name, JSON schema)`` of every session recording channel."""
    return {
        STATE: (
            "dmp_coach.State",
            _schema(
                StatePayload.model_json_schema(),
                "dmp_coach.State",
                "The robot's measured joint state (q, qd in rad, rad/s; x the end-effector in the base frame, m).",
            ),
        ),
        COMMAND: (
            "dmp_coach.Command",
            _schema(
                CommandPayload.model_json_schema(),
                "dmp_coach.Command",
                "The commanded joint state of one control tick; gesture_seq is the latest gesture it reflects.",
            ),
        ),
        TELEMETRY: (
            "dmp_coach.Telemetry",
            _schema(
                TelemetryPayload.model_json_schema(),
                "dmp_coach.Telemetry",
                "Summary of the control loop: phase, Omega, coupling term C_y (eq. 14) and its norm, gate s (eq. 16).",
                {"c_y_norm": {"type": "number", "minimum": 0, "description": "|C_y|, added by the recorder"}},
            ),
        ),
        GESTURE: ("dmp_coach.Gesture", _gesture_schema()),
        EVENTS: (
            "dmp_coach.Event",
            {
                "$schema": "https://json-schema.org/draft/2020-12/schema",
                "title": "dmp_coach.Event",
                "description": "A session event: coaching start/pause/stop, a finished step, undo, pattern "
                "switch, behaviour load, calibration.",
                "type": "object",
                "required": ["kind", "detail"],
                "properties": {"kind": {"type": "string", "examples": list(EVENT_KINDS)}, "detail": {"type": "object"}},
            },
        ),
        STATE_MISSED: ("dmp_coach.StatesMissed", _STATES_MISSED),
        CONFIGURATION: ("dmp_coach.Configuration", _CONFIGURATION),
    }


_STATES_MISSED = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "dmp_coach.StatesMissed",
    "description": "Robot states that are not in the recording, between two that are (by the robot's seq): "
    "lost on the way (the service keeps a bounded backlog) or dropped by a full recorder queue.",
    "type": "object",
    "required": ["first_seq", "last_seq", "missed"],
    "properties": {
        "first_seq": {"type": "integer", "minimum": 0, "description": "first missing seq"},
        "last_seq": {"type": "integer", "minimum": 0, "description": "last missing seq"},
        "missed": {"type": "integer", "minimum": 1},
        "missed_total": {"type": "integer", "minimum": 1, "description": "in the recording so far"},
    },
}

_CONFIGURATION = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "dmp_coach.Configuration",
    "description": "What a session needs to be reproduced from its recording: the coaching parameters, the "
    "learner and the weights (rows: joints, columns: kernels), when recording began and after "
    "every change of the weights.",
    "type": "object",
    "required": ["reason"],
    "properties": {
        "reason": {"type": "string", "examples": ["start", "step", "undo", "redo", "load"]},
        "learner": {"type": "string"},
        "coupling": {"type": "object"},
        "gesture": {"type": "object"},
        "weights": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "behaviour_version": {"type": "integer"},
        "step": {"type": ["object", "null"]},
    },
}


def skeleton_schema() -> dict:
    """JSON schema of a plain skeleton recording's ``/coach/skeleton`` message."""
    point = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "dmp_coach.Skeleton",
        "description": "Shoulders, elbows and wrists of the coach in the sensor frame, metres.",
        "type": "object",
        "required": ["joints"],
        "properties": {"joints": {"type": "object", "properties": {name: point for name in SKELETON_JOINTS}}},
    }


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """The bytes of a schema record's data (compact JSON)."""
    return json.dumps(schema, separators=(",", ":")).encode("utf-8")
