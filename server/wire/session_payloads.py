"""Session payloads, published and answered by the service: ~50 Hz telemetry of a session's
loop and the session's state (the result of the session RPCs)."""

from __future__ import annotations

from enum import StrEnum
from typing import Any, Literal

from pydantic import Field

from server.wire.schema import Finite, JointVector, OutputModel, Point3, SeqNo, Timestamp, version_field

CoachingStatus = Literal["off", "on", "paused"]
PatternName = Literal["original", "coached"]


class RobotStatus(StrEnum):
    """A session's robot, as the session sees it: ``WAITING`` for a state (at the start, and
    after its liveliness token came back), ``ALIVE`` (a state came: the session may command it),
    ``GONE`` (its token went: no commands until it is back)."""

    WAITING = "waiting"
    ALIVE = "alive"
    GONE = "gone"


class TelemetryPayload(OutputModel):
    """``coach/robot/<rid>/telemetry``: ~50 Hz summary of one session's loop."""

    v: Literal[1] = version_field()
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


class SessionState(OutputModel):
    """``coach/robot/<rid>/session`` (queryable) and the result of the session RPCs."""

    v: Literal[1] = version_field()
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


__all__ = ["CoachingStatus", "PatternName", "RobotStatus", "TelemetryPayload", "SessionState"]
