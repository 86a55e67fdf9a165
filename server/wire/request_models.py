"""Request models: REST bodies == RPC args, and the WebSocket messages a client sends.

The accepted ranges of the coaching parameters are the engine's (``server.coaching.parameters``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from server.coaching.parameters import COUPLING_RANGES, GESTURE_RANGES
from server.wire.gestures import Gesture
from server.wire.schema import (
    MAX_CALIBRATION_POINTS,
    MAX_GESTURES,
    MAX_JOINTS,
    Finite,
    Identifier,
    InputModel,
    JointVector,
    Name,
    Point3,
    Positive,
    RequestModel,
    Token,
)
from server.wire.session_payloads import PatternName


def _ranged(name: str, ranges: dict, *, positive: bool = False):
    """A finite float in ``ranges[name]`` (inclusive; above 0 when ``positive``), or None."""
    lo, hi = ranges[name]
    low = {"gt": lo} if positive else {"ge": lo}
    return Annotated[float, Field(allow_inf_nan=False, le=hi, **low)] | None


class CouplingSettings(RequestModel):
    """Gesture field parameters (eq. 14-16); omitted fields take the paper's value for the robot.

    Accepted ranges: ``server.coaching.parameters.COUPLING_RANGES`` (a value outside is a 422
    naming the parameter). Inside them, the weight bound and the command limiter keep every
    command inside the robot's limits (docs/limits.md).
    """

    gamma: _ranged("gamma", COUPLING_RANGES) = None
    eta: _ranged("eta", COUPLING_RANGES, positive=True) = None
    r_m: _ranged("r_m", COUPLING_RANGES, positive=True) = None
    beta: _ranged("beta", COUPLING_RANGES) = None


class GestureSettings(RequestModel):
    """Hand-to-origin distances xi (eq. 20-21), metres (ranges: ``GESTURE_RANGES``)."""

    xi_push: _ranged("xi_push", GESTURE_RANGES) = None
    xi_pull: _ranged("xi_pull", GESTURE_RANGES) = None


class SessionCreate(RequestModel):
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


class GestureBatch(RequestModel):
    """Gestures applied in order (the last one stays active until it goes stale or is released)."""

    gestures: list[Gesture] = Field(min_length=1, max_length=MAX_GESTURES)


class PatternSwitch(RequestModel):
    pattern: PatternName


class CalibrationRequest(RequestModel):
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


class BehaviourSave(RequestModel):
    name: Name


#: Largest number of samples of a demonstration sent through the fabric (an upload's arrays
#: must fit one RPC: ``server.api.routers.demonstrations`` averages longer ones down to it).
MAX_DEMO_SAMPLES = 20_000
#: ... and at most this many numbers (time and positions; about 800 kB of JSON at 6 decimals).
MAX_DEMO_VALUES = 80_000
#: Shortest and longest recording of a live robot, seconds.
MIN_RECORD_S, MAX_RECORD_S = 2.0, 120.0


class DemonstrationUpload(RequestModel):
    """A demonstration given as samples: ``time`` (s) and ``positions`` (one row per sample, one
    column per joint of the robot, rad or m); ``joints`` names the joints that take part (the
    others may stay still); ``frequency_hz`` null: extracted."""

    time: list[Finite] = Field(min_length=2, max_length=MAX_DEMO_SAMPLES)
    positions: list[JointVector] = Field(min_length=2, max_length=MAX_DEMO_SAMPLES)
    frequency_hz: Positive | None = None
    joints: list[Name] | None = Field(None, min_length=1, max_length=MAX_JOINTS)
    name: Name | None = None


class DemonstrationRecord(RequestModel):
    """Record the live robot's joint states for ``duration_s`` and learn from them."""

    duration_s: Annotated[float, Field(allow_inf_nan=False, ge=MIN_RECORD_S, le=MAX_RECORD_S)]
    frequency_hz: Positive | None = None
    joints: list[Name] | None = Field(None, min_length=1, max_length=MAX_JOINTS)
    name: Name | None = None


#: Largest number of kernels per joint in a behaviour document.
MAX_KERNELS = 1000


class BehaviourRobot(InputModel):
    model: Name = Field(description='robot model name, e.g. "planar3"')
    n_joints: int = Field(ge=1, le=MAX_JOINTS)


class BehaviourDocument(RequestModel):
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


class WsHello(RequestModel):
    """First WebSocket message: the coach token, or null to only watch."""

    token: Token | None = None


class WsGestureMessage(RequestModel):
    type: Literal["gesture"]
    gesture: Gesture


__all__ = [
    "CouplingSettings",
    "GestureSettings",
    "SessionCreate",
    "GestureBatch",
    "PatternSwitch",
    "CalibrationRequest",
    "BehaviourSave",
    "MAX_DEMO_SAMPLES",
    "MAX_DEMO_VALUES",
    "MIN_RECORD_S",
    "MAX_RECORD_S",
    "DemonstrationUpload",
    "DemonstrationRecord",
    "MAX_KERNELS",
    "BehaviourRobot",
    "BehaviourDocument",
    "WsHello",
    "WsGestureMessage",
]
