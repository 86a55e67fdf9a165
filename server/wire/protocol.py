"""Every payload on the Zenoh fabric, the RPC envelope and the RPC / REST request models.

One module, versioned pydantic v2 schemas (field ``v`` = schema version, currently 1), so the
robot sim, the service, the API and any other client share a single definition of each thing
(documented with examples in ``docs/protocol.md``).

Validation lives here, not in the callers:

* every float is finite (``allow_inf_nan=False``; JSON ``NaN`` / ``Infinity`` literals, which
  Python's ``json`` module accepts, are refused as well) and bounded in magnitude;
* every list has bounded length (and the right one where the schema knows it: points are 2-D or
  3-D, ``RobotInfo`` arrays are ``n_joints`` long, ``q`` and ``qd`` have equal length);
* raw payloads larger than ``MAX_PAYLOAD_BYTES`` are refused before parsing.

Dimension checks that need a robot model (``len(q) == n_joints`` of a given robot, the task
dimension of a point gesture) are done by the receiver (``check_task_vector`` for points).
"""

from __future__ import annotations

import json
import math
from enum import StrEnum
from typing import Annotated, Any, Literal, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    TypeAdapter,
    ValidationError,
    model_validator,
)

from server.coaching.parameters import COUPLING_RANGES, GESTURE_RANGES
from server.wire.keys import ID_PATTERN
from server.wire.operations import OPERATION_NAMES

VERSION = 1

#: Largest raw payload accepted on any door (Zenoh sample, RPC query, REST body, WS message).
MAX_PAYLOAD_BYTES = 1 << 20  # 1 MiB
#: Largest number of joints of any robot.
MAX_JOINTS = 64
#: Largest number of gestures in one batch (REST / RPC).
MAX_GESTURES = 1000
#: Largest number of calibration point pairs.
MAX_CALIBRATION_POINTS = 1000
#: Largest magnitude of a coordinate or joint value accepted (time stamps are not capped).
MAX_ABS = 1.0e6

Finite = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_ABS, le=MAX_ABS)]
#: A clock reading in seconds: finite and non-negative, but not capped (a service runs for
#: months: 1e6 s is only 11.6 days).
Timestamp = Annotated[float, Field(allow_inf_nan=False, ge=0.0)]
Positive = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=MAX_ABS)]
Identifier = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
Name = Annotated[str, StringConstraints(min_length=1, max_length=200, strip_whitespace=True)]
Token = Annotated[str, StringConstraints(max_length=512)]
JointVector = Annotated[list[Finite], Field(min_length=1, max_length=MAX_JOINTS)]
Point = Annotated[list[Finite], Field(min_length=2, max_length=3)]  # x-y or x-y-z, metres
Point3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
SeqNo = Annotated[int, Field(ge=0, le=2**63 - 1)]
#: A gesture's lease: how long it holds without being renewed, milliseconds (default: the
#: service's stale-gesture timeout, 200 ms). A client whose sends may stall (a starved browser
#: page) asks for more, up to ``MAX_LEASE_MS``; a release ends it at once.
MIN_LEASE_MS, MAX_LEASE_MS = 10, 1000
LeaseMs = Annotated[
    int,
    Field(
        ge=MIN_LEASE_MS,
        le=MAX_LEASE_MS,
        description=(
            f"how long this gesture holds without a renewal, ms ({MIN_LEASE_MS}-{MAX_LEASE_MS}; default: the "
            "service's stale-gesture timeout, 200 ms); a release ends it at once"
        ),
    ),
]


class ProtocolError(ValueError):
    """A refusal, with the HTTP-like ``status`` every door answers it with: the one error type
    of a payload or request that cannot be accepted (too large, not JSON, NaN, invalid schema,
    ...) and of an operation the service refuses (unknown session, wrong token, "stop coaching
    first", ...). The RPC replies with ``status``, the API's HTTP and WebSocket doors pass it on.

    400 for a payload that is not (UTF-8, size-capped) JSON at all, 422 (the default) for
    JSON that is not valid input; 401 / 403 / 404 / 409 / 503 for refused operations.
    """

    def __init__(self, message: str, status: int = 422):
        super().__init__(message)
        self.status = int(status)


class _Model(BaseModel):
    """Base of the schemas the service produces (telemetry, session state, RPC replies): finite
    floats; unknown fields are ignored, so a newer service does not break an older client."""

    model_config = ConfigDict(allow_inf_nan=False, extra="ignore", strict=False, frozen=False)


class _Input(_Model):
    """Base of every schema received from a client or a robot (every door: REST, WebSocket,
    Zenoh): an unknown field is an error (422 / dropped and counted), and nothing is coerced:
    no string or boolean is taken for a number, no number for a string (pydantic strict mode;
    an integer is still a valid float: JSON ``1`` for ``1.0``)."""

    model_config = ConfigDict(allow_inf_nan=False, extra="forbid", strict=True)


class _Request(_Input):
    """Base of request models (REST bodies == RPC args)."""


def _version_field():
    return Field(VERSION, description="schema version")


# =============================================================================================
# Robot <-> service (robot sim publishes state and answers info; the service commands)
# =============================================================================================


class StatePayload(_Input):
    """``coach/robot/<rid>/state``: the robot's measured joint state, 500 Hz."""

    v: Literal[1] = _version_field()
    seq: SeqNo
    t: Timestamp = Field(description="robot clock, seconds")
    q: JointVector = Field(description="joint positions, rad")
    qd: JointVector = Field(description="joint velocities, rad/s")
    x: Point3 = Field(description="end-effector position in the base frame, m")

    @model_validator(mode="after")
    def _same_length(self):
        if len(self.q) != len(self.qd):
            raise ValueError(f"q has {len(self.q)} entries but qd has {len(self.qd)}")
        return self


class CommandPayload(_Input):
    """``coach/robot/<rid>/command``: the commanded joint state, 500 Hz.

    ``gesture_seq`` is the sequence number of the latest gesture the command reflects (the
    ``seq`` of the last gesture applied to the loop before this tick), or None; it lets a
    client measure gesture-to-command latency.
    """

    v: Literal[1] = _version_field()
    seq: SeqNo
    t: Timestamp = Field(description="service clock (monotonic), seconds")
    q: JointVector
    qd: JointVector
    gesture_seq: SeqNo | None = None
    fence: SeqNo = Field(
        0,
        description="the sending service's fencing number for this session (docs/fleet.md): a robot drops "
        "commands of a number below the highest it has taken",
    )

    @model_validator(mode="after")
    def _same_length(self):
        if len(self.q) != len(self.qd):
            raise ValueError(f"q has {len(self.q)} entries but qd has {len(self.qd)}")
        return self


#: Why a ROS 2 robot's driver dropped a message (``RobotLink.dropped``; docs/ros2.md, "Faults").
LINK_DROP_CAUSES = (
    "cdr",
    "type_hash",
    "non_finite",
    "length",
    "missing_joint",
    "other_publisher",
    "attachment",
    "description",
    "command",
)


class RobotLink(_Input):
    """How a robot that is not simulated reaches the fabric: a ROS 2 robot's driver (``dmp-coach
    ros2``, docs/ros2.md) reports its ROS 2 side and the link's figures at the time of the query."""

    kind: Literal["ros2"] = "ros2"
    domain: int = Field(0, ge=0, le=232)
    namespace: Annotated[str, StringConstraints(max_length=200)] = ""
    node: Annotated[str, StringConstraints(max_length=200)] = ""
    joint_states: Annotated[str, StringConstraints(max_length=400)] = Field(description="JointState topic")
    commands: Annotated[str, StringConstraints(max_length=400)] = Field(description="Float64MultiArray topic")
    description: Annotated[str, StringConstraints(max_length=400)] = Field(
        "", description="where the model came from: the robot_description topic or a URDF file"
    )
    state_rate_hz: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=MAX_ABS)] | None = None
    state_age_s: Annotated[float, Field(allow_inf_nan=False, ge=0.0)] | None = Field(
        None, description="seconds since the last valid joint state (None: none yet)"
    )
    states: SeqNo = 0
    commands_sent: SeqNo = 0
    dropped: dict[Annotated[str, StringConstraints(max_length=40)], SeqNo] = Field(
        default_factory=dict, max_length=32, description="dropped messages by cause (LINK_DROP_CAUSES)"
    )


class RobotInfo(_Input):
    """``coach/robot/<rid>/info`` (queryable of the robot): its model and limits; ``link`` only
    for a robot reached through a driver (ROS 2), None for a simulated one."""

    v: Literal[1] = _version_field()
    robot_id: Identifier
    model: Name = Field(description='robot model name, e.g. "planar3"')
    n_joints: int = Field(ge=1, le=MAX_JOINTS)
    joint_names: list[Name] = Field(max_length=MAX_JOINTS)
    lower: JointVector
    upper: JointVector
    velocity_limit: JointVector
    active_joints: list[Name] | None = Field(
        None,
        max_length=MAX_JOINTS,
        description=("the joints coaching moves (`sim --joints`); the others are held; null: every joint"),
    )
    link: RobotLink | None = None

    @model_validator(mode="after")
    def _dimensions(self):
        for name in ("joint_names", "lower", "upper", "velocity_limit"):
            if len(getattr(self, name)) != self.n_joints:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries, expected n_joints={self.n_joints}")
        unknown = sorted(set(self.active_joints or ()) - set(self.joint_names))
        if unknown:
            raise ValueError(f"active_joints names joints the robot does not have: {', '.join(unknown)}")
        return self


# =============================================================================================
# Gestures (Zenoh ``coach/robot/<rid>/gesture``, REST batches, WebSocket)
# =============================================================================================


class PointGesture(_Input):
    """A gesture already given as a field origin ``o`` and direction ``d`` in the robot base frame.

    ``o`` and ``d`` have 2 (x-y, planar robots) or 3 entries; ``d`` must not be zero and is
    normalised by the service (the field strength is gamma).
    """

    v: Literal[1] = _version_field()
    kind: Literal["point"] = "point"
    o: Point
    d: Point
    seq: SeqNo | None = Field(None, description="client sequence number, echoed in commands / telemetry")
    lease_ms: LeaseMs | None = None

    @model_validator(mode="after")
    def _check(self):
        if len(self.o) != len(self.d):
            raise ValueError(f"o has {len(self.o)} entries but d has {len(self.d)}")
        if math.sqrt(sum(c * c for c in self.d)) < 1e-9:
            raise ValueError("d must not be the zero vector")
        return self


class Hand(_Input):
    """Wrist and elbow of one hand in the sensor frame, metres."""

    wrist: Point3
    elbow: Point3


class SkeletonGesture(_Input):
    """Wrist and elbow of the left and/or right hand, in the sensor frame (mapped through the
    session's calibration; the hand whose wrist is nearer the end-effector is active:
    right pushes, left pulls)."""

    v: Literal[1] = _version_field()
    kind: Literal["skeleton"] = "skeleton"
    left: Hand | None = None
    right: Hand | None = None
    seq: SeqNo | None = None
    lease_ms: LeaseMs | None = None

    @model_validator(mode="after")
    def _one_hand(self):
        if self.left is None and self.right is None:
            raise ValueError("a skeleton gesture needs at least one hand (left or right)")
        return self


class ReleaseGesture(_Input):
    """The coach lets go: the field is switched off at once."""

    v: Literal[1] = _version_field()
    kind: Literal["release"] = "release"
    seq: SeqNo | None = None


Gesture = Annotated[Union[PointGesture, SkeletonGesture, ReleaseGesture], Field(discriminator="kind")]
GestureAdapter: TypeAdapter = TypeAdapter(Gesture)


# =============================================================================================
# Telemetry and session state (published / answered by the service)
# =============================================================================================

CoachingStatus = Literal["off", "on", "paused"]
PatternName = Literal["original", "coached"]


class RobotStatus(StrEnum):
    """A session's robot, as the session sees it: ``WAITING`` for a state (at the start, and
    after its liveliness token came back), ``ALIVE`` (a state came: the session may command it),
    ``GONE`` (its token went: no commands until it is back)."""

    WAITING = "waiting"
    ALIVE = "alive"
    GONE = "gone"


class TelemetryPayload(_Model):
    """``coach/robot/<rid>/telemetry``: ~50 Hz summary of one session's loop."""

    v: Literal[1] = _version_field()
    session_id: str
    t: Timestamp = Field(description="session time, seconds since the session started")
    tick: int
    phase: Finite
    omega: Finite = Field(description="Omega, rad/s")
    c_y: list[Finite] = Field(max_length=3, description="coupling term C_y in the task frame")
    s: Finite = Field(description="gate s(|o - x|) of the field, 0 when no gesture")
    active_hand: Literal["left", "right", "point"] | None = None
    gesture_active: bool = False
    gesture_o: list[Finite] | None = None
    gesture_d: list[Finite] | None = None
    gesture_seq: SeqNo | None = None
    behaviour_version: int = Field(
        description="increments on every weight change not made by the RLS (undo, pattern, load)"
    )
    q: JointVector
    x: Point3
    coaching: CoachingStatus
    pattern: PatternName
    robot: RobotStatus
    late_ticks: int


class SessionState(_Model):
    """``coach/robot/<rid>/session`` (queryable) and the result of the session RPCs."""

    v: Literal[1] = _version_field()
    session_id: str
    robot_id: str
    model: str
    n_joints: int
    joint_names: list[str]
    task_dim: int
    created_at: float
    active_joints: list[str] | None = Field(
        None,
        description="the joints coaching moves (weights, limits and "
        "limiter hits are of these, in this order); null: every joint",
    )
    joint_units: list[str] = Field(default_factory=list, description='"rad" or "m" per joint of joint_names')
    demonstration_id: str | None = Field(
        None, description="the stored demonstration learned (null: built-in or default movement)"
    )
    robot: RobotStatus
    commanding: bool
    coaching: CoachingStatus
    pattern: PatternName
    behaviour_version: int
    behaviour_id: str | None
    steps: int = Field(description="finished coaching steps kept (undo stack depth)")
    can_undo: bool
    can_redo: bool = Field(False, description="an undone step can be redone")
    ticks: int
    late_ticks: int
    late_tick_share: float
    max_lateness_ms: float
    lateness_p99_ms: float = Field(0.0, description="99th percentile of the scheduler's tick lateness")
    omega: float
    phase: float
    gesture_active: bool
    active_hand: str | None
    gesture_seq: int | None
    gesture_o: list[float] | None
    gesture_d: list[float] | None
    gestures_received: int
    gesture_rate_hz: float = Field(0.0, description="gestures received per second over the last second")
    gesture_latency_ms: dict[str, float] = Field(
        default_factory=dict,
        description="the service's share of the "
        "gesture-to-command latency (receipt to the publication of the "
        "first command reflecting it, latest 10000): p50, p99, max",
    )
    drops: dict[str, int] = Field(description="dropped inputs per door/reason (zenoh gestures, states, rpc)")
    counters: dict[str, int] = Field(
        default_factory=dict,
        description="every counter of the session's runtime "
        "(gestures per door, applied, stale; tick and publish errors, skipped ticks, "
        "non-finite commands)",
    )
    limiter_hits: dict[str, list[int]] = Field(
        default_factory=dict,
        description="command limiter hits per kind "
        "(position, velocity, acceleration, jerk, nonfinite, weight), per joint",
    )
    calibration: dict[str, Any] | None
    parameters: dict[str, Any]
    meshcat_url: str | None
    recording: dict[str, Any] | None = Field(
        None,
        description="the session's MCAP recording: bytes on disk, "
        "messages, dropped messages and chunks, cap (null when not recorded)",
    )


# =============================================================================================
# RPC (queryable ``coach/service/<sid>/rpc``)
# =============================================================================================

#: The operations of the table in ``server.wire.operations`` (one row per op).
RpcOp = Literal[OPERATION_NAMES]  # type: ignore[valid-type]


class RpcRequest(_Request):
    """One RPC: ``op`` with ``args``; ``token`` is the session's coach token for changing ops."""

    v: Literal[1] = _version_field()
    op: RpcOp
    token: Token | None = None
    args: dict[str, Any] = Field(default_factory=dict)


class RpcReply(_Model):
    """The answer to one RPC; ``status`` is an HTTP status the API passes on."""

    v: Literal[1] = _version_field()
    ok: bool
    status: int
    result: Any = None
    error: str | None = None


# =============================================================================================
# Request models (REST bodies == RPC args)
# =============================================================================================


def _ranged(name: str, ranges: dict, *, positive: bool = False):
    """A finite float in ``ranges[name]`` (inclusive; above 0 when ``positive``), or None."""
    lo, hi = ranges[name]
    low = {"gt": lo} if positive else {"ge": lo}
    return Annotated[float, Field(allow_inf_nan=False, le=hi, **low)] | None


class CouplingSettings(_Request):
    """Gesture field parameters (eq. 14-16); omitted fields take the paper's value for the robot.

    Accepted ranges: ``server.coaching.parameters.COUPLING_RANGES`` (a value outside is a 422
    naming the parameter). Inside them, the weight bound and the command limiter keep every
    command inside the robot's limits (docs/limits.md).
    """

    gamma: _ranged("gamma", COUPLING_RANGES) = None
    eta: _ranged("eta", COUPLING_RANGES, positive=True) = None
    r_m: _ranged("r_m", COUPLING_RANGES, positive=True) = None
    beta: _ranged("beta", COUPLING_RANGES) = None


class GestureSettings(_Request):
    """Hand-to-origin distances xi (eq. 20-21), metres (ranges: ``GESTURE_RANGES``)."""

    xi_push: _ranged("xi_push", GESTURE_RANGES) = None
    xi_pull: _ranged("xi_pull", GESTURE_RANGES) = None


class SessionCreate(_Request):
    """Create the session of a live robot (one session per robot)."""

    robot_id: Identifier
    learner: Literal["per_kernel", "global"] | None = None
    behaviour_id: Identifier | None = Field(None, description="start from a saved behaviour's weights")
    demonstration_id: Identifier | None = Field(
        None,
        description=(
            "learn from this stored demonstration (default: the robot's built-in one, or a small circle "
            "around its measured pose)"
        ),
    )
    joints: list[Name] | None = Field(
        None,
        min_length=1,
        max_length=MAX_JOINTS,
        description=(
            "the joints the coaching moves; the others are held where the robot is (default: the robot's "
            "active joints, else all)"
        ),
    )
    coupling: CouplingSettings | None = None
    gesture: GestureSettings | None = None


class GestureBatch(_Request):
    """Gestures applied in order (the last one stays active until it goes stale or is released)."""

    gestures: list[Gesture] = Field(min_length=1, max_length=MAX_GESTURES)


class PatternSwitch(_Request):
    pattern: PatternName


class CalibrationRequest(_Request):
    """Point pairs: the same physical points in the sensor frame and in the robot base frame."""

    sensor_points: list[Point3] = Field(min_length=4, max_length=MAX_CALIBRATION_POINTS)
    robot_points: list[Point3] = Field(min_length=4, max_length=MAX_CALIBRATION_POINTS)

    @model_validator(mode="after")
    def _pairs(self):
        if len(self.sensor_points) != len(self.robot_points):
            raise ValueError(
                f"sensor_points has {len(self.sensor_points)} points but robot_points has {len(self.robot_points)}"
            )
        return self


class BehaviourSave(_Request):
    name: Name


#: Largest number of samples of a demonstration sent through the fabric (an upload's arrays
#: must fit one RPC: ``server.api.routers.demonstrations`` averages longer ones down to it).
MAX_DEMO_SAMPLES = 20_000
#: ... and at most this many numbers (time and positions; about 800 kB of JSON at 6 decimals).
MAX_DEMO_VALUES = 80_000
#: Shortest and longest recording of a live robot, seconds.
MIN_RECORD_S, MAX_RECORD_S = 2.0, 120.0


class DemonstrationUpload(_Request):
    """A demonstration given as samples: ``time`` (s) and ``positions`` (one row per sample, one
    column per joint of the robot, rad or m); ``joints`` names the joints that take part (the
    others may stay still); ``frequency_hz`` null: extracted."""

    time: list[Finite] = Field(min_length=2, max_length=MAX_DEMO_SAMPLES)
    positions: list[JointVector] = Field(min_length=2, max_length=MAX_DEMO_SAMPLES)
    frequency_hz: Positive | None = None
    joints: list[Name] | None = Field(None, min_length=1, max_length=MAX_JOINTS)
    name: Name | None = None


class DemonstrationRecord(_Request):
    """Record the live robot's joint states for ``duration_s`` and learn from them."""

    duration_s: Annotated[float, Field(allow_inf_nan=False, ge=MIN_RECORD_S, le=MAX_RECORD_S)]
    frequency_hz: Positive | None = None
    joints: list[Name] | None = Field(None, min_length=1, max_length=MAX_JOINTS)
    name: Name | None = None


#: Largest number of kernels per joint in a behaviour document.
MAX_KERNELS = 1000


class BehaviourRobot(_Input):
    model: Name = Field(description='robot model name, e.g. "planar3"')
    n_joints: int = Field(ge=1, le=MAX_JOINTS)


class BehaviourDocument(_Request):
    """An exported behaviour (``GET /api/behaviours/{bid}/export``), the body of an import.

    ``weights`` is ``n_joints`` rows of ``n_kernels`` finite numbers; ``id`` and ``created_at``
    of the export are accepted and ignored (an import is a new behaviour). A request like any
    other: an unknown field, a string or boolean for a number, a float for an integer are refused.
    """

    format: Literal["dmp-coach.behaviour"]
    v: Literal[1]
    id: str | None = None
    created_at: float | None = None
    name: Name
    robot: BehaviourRobot
    n_kernels: int = Field(ge=1, le=MAX_KERNELS)
    weights: list[Annotated[list[Finite], Field(min_length=1, max_length=MAX_KERNELS)]] = Field(
        min_length=1, max_length=MAX_JOINTS
    )
    parameters: dict[str, Any] | None = None
    provenance: dict[str, Any] | None = None

    @model_validator(mode="after")
    def _shape(self):
        if len(self.weights) != self.robot.n_joints:
            raise ValueError(f"weights has {len(self.weights)} rows, robot.n_joints is {self.robot.n_joints}")
        for j, row in enumerate(self.weights):
            if len(row) != self.n_kernels:
                raise ValueError(f"weights row {j} has {len(row)} entries, n_kernels is {self.n_kernels}")
        return self


# WebSocket messages (client -> API)


class WsHello(_Request):
    """First WebSocket message: the coach token, or null to only watch."""

    token: Token | None = None


class WsGestureMessage(_Request):
    type: Literal["gesture"]
    gesture: Gesture


# =============================================================================================
# Encoding helpers
# =============================================================================================


def _reject_constant(name: str):
    raise ProtocolError(f"{name} is not a valid JSON number")


def parse_json(data: bytes | bytearray | memoryview | str) -> Any:
    """Strict JSON: size-capped, UTF-8, no ``NaN`` / ``Infinity`` literals."""
    if isinstance(data, str):
        if len(data) > MAX_PAYLOAD_BYTES:  # a str has at least as many bytes as characters
            raise ProtocolError(
                f"payload of {len(data)} characters exceeds the limit of {MAX_PAYLOAD_BYTES} bytes", 400
            )
        text = data
        size = len(data.encode("utf-8", errors="surrogatepass"))
    else:
        size = len(data)
        if size > MAX_PAYLOAD_BYTES:
            raise ProtocolError(f"payload of {size} bytes exceeds the limit of {MAX_PAYLOAD_BYTES} bytes", 400)
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"payload is not UTF-8: {exc}", 400) from None
    if size > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"payload of {size} bytes exceeds the limit of {MAX_PAYLOAD_BYTES} bytes", 400)
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        raise ProtocolError(f"malformed JSON: {exc}", 400) from None


def validation_message(exc: ValidationError) -> str:
    """A short human-readable summary of a pydantic validation error."""
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "(body)"
        parts.append(f"{loc}: {err.get('msg')}")
    more = len(exc.errors()) - 5
    if more > 0:
        parts.append(f"... and {more} more")
    return "; ".join(parts)


def decode(model: type[BaseModel] | TypeAdapter, data: bytes | bytearray | memoryview | str | dict):
    """Parse ``data`` (raw JSON or an already-parsed object) into ``model``; raise ``ProtocolError``."""
    obj = data if isinstance(data, (dict, list)) else parse_json(data)
    try:
        if isinstance(model, TypeAdapter):
            return model.validate_python(obj)
        return model.model_validate(obj)
    except ValidationError as exc:
        raise ProtocolError(validation_message(exc)) from None


def decode_gesture(data) -> PointGesture | SkeletonGesture | ReleaseGesture:
    """Parse one gesture (any kind)."""
    return decode(GestureAdapter, data)


def encode(payload: BaseModel) -> bytes:
    """Compact JSON bytes of a schema instance."""
    return payload.model_dump_json().encode("utf-8")


def dumps(obj: Any) -> bytes:
    """Compact strict JSON bytes of a plain object (raises on NaN)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")


# =============================================================================================
# Receiver-side dimension checks
# =============================================================================================


def check_task_vector(name: str, values, task_dim: int) -> None:
    """Accept a task-frame point of the robot's task dimension (or 3-D for a 2-D robot, z ignored)."""
    if len(values) == task_dim or (task_dim == 2 and len(values) == 3):
        return
    raise ProtocolError(f"{name}: {len(values)} entries, this robot's task space has {task_dim}")


__all__ = [
    "VERSION",
    "MAX_PAYLOAD_BYTES",
    "MAX_JOINTS",
    "MAX_GESTURES",
    "ProtocolError",
    "StatePayload",
    "CommandPayload",
    "RobotInfo",
    "PointGesture",
    "SkeletonGesture",
    "ReleaseGesture",
    "Hand",
    "Gesture",
    "GestureAdapter",
    "TelemetryPayload",
    "SessionState",
    "RpcRequest",
    "RpcReply",
    "RpcOp",
    "CouplingSettings",
    "GestureSettings",
    "SessionCreate",
    "GestureBatch",
    "PatternSwitch",
    "CalibrationRequest",
    "BehaviourSave",
    "BehaviourDocument",
    "BehaviourRobot",
    "MAX_KERNELS",
    "WsHello",
    "WsGestureMessage",
    "parse_json",
    "decode",
    "decode_gesture",
    "encode",
    "dumps",
    "validation_message",
    "check_task_vector",
]
