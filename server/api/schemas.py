"""REST-only response schemas (requests reuse ``server.wire.protocol`` models).

Responses are what the service's RPC returns; these schemas document them in OpenAPI and are
permissive about extra fields so that a newer service never breaks an older API.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from server.wire.protocol import RobotLink, SessionState


class _Out(BaseModel):
    model_config = ConfigDict(extra="allow")


class Health(_Out):
    status: str
    service: dict[str, Any] | None = None


class Config(_Out):
    service_id: str
    meshcat: dict[str, Any] | None = None
    limits: dict[str, int]


class RobotOut(_Out):
    robot_id: str
    alive: bool
    model: str | None = None
    kind: Literal["builtin", "urdf"] | None = None
    n_joints: int | None = None
    joint_names: list[str] | None = None
    joint_kinds: list[str] | None = Field(None, description='"revolute" or "prismatic" per joint')
    joint_units: list[str] | None = Field(None, description='"rad" or "m" per joint (positions; velocities per s)')
    active_joints: list[str] | None = Field(None, description="the joints coaching moves, if the robot names them")
    reach: float | None = Field(None, description="m: upper bound of the end effector's distance from the base")
    paper_coupling: dict[str, float] | None = Field(
        None, description="the coupling defaults for this robot (the paper's for planar3 and talos_left_arm)"
    )
    coupling_defaults: dict[str, float] | None = None
    session_id: str | None = None
    link: RobotLink | None = Field(
        None,
        description="a ROS 2 robot's driver link (namespace, topics, state rate, "
        "age of the last state, drops by cause; docs/ros2.md); null: a simulated robot",
    )


class DemonstrationOut(_Out):
    demonstration_id: str
    robot_id: str
    model: str
    name: str | None = None
    joint_names: list[str]
    joint_units: list[str]
    active_joints: list[str] | None = Field(None, description="the joints that take part (null: all)")
    n_samples: int
    duration_s: float
    frequency_hz: float = Field(description="given, or extracted from the samples")
    frequency_given: bool = False
    periods: float = Field(description="periods the samples span (at least 2)")
    source: Literal["upload", "recorded"]
    decimated: int = Field(1, description="samples averaged into one to fit the fabric (uploads)")
    created: float


class DemonstrationDetail(DemonstrationOut):
    plot_step: int = Field(description="every plot_step-th stored sample is in time and positions")
    time: list[float]
    positions: list[list[float]]


class SessionCreated(_Out):
    session: SessionState
    coach_token: str


class Accepted(_Out):
    accepted: int


class Step(_Out):
    id: int
    session_id: str
    kind: str
    started_at: float
    finished_at: float
    summary: dict[str, Any]
    undone: bool


class StepResult(_Out):
    step: Step
    session: SessionState


class UndoResult(_Out):
    undone: Step
    session: SessionState


class PathOut(_Out):
    session_id: str
    original: list[list[float]]
    current: list[list[float]]
    pattern: str
    samples: int


class WeightsOut(_Out):
    weights: list[list[float]]
    original: list[list[float]]
    coached: list[list[float]]
    pattern: str
    coaching: str


class CalibrationOut(_Out):
    rotation: list[list[float]]
    translation: list[float]
    rms_residual: float
    max_residual: float
    n_points: int


class BehaviourSummary(_Out):
    id: str
    name: str
    robot_model: str
    n_joints: int
    n_kernels: int
    created_at: float
    session_id: str | None = None
    steps: int


class Behaviour(BehaviourSummary):
    weights: list[list[float]] | None = None
    parameters: dict[str, Any] | None = None
    provenance: dict[str, Any]


class Role(_Out):
    role: str
    reason: str


class Deleted(_Out):
    deleted: str


class KeptRecording(_Out):
    """A session's recording kept on disk (``GET /api/recordings``)."""

    session_id: str
    robot_id: str | None = Field(None, description="from the recording's metadata (null: not readable)")
    model: str | None = None
    started_at: float | None = Field(None, description="s since the Unix epoch: when recording began")
    ended_at: float | None = Field(None, description="s since the Unix epoch: the last recorded message")
    size_bytes: int = Field(description="bytes on disk (the download, for a recording of one service run)")
    runs: int = Field(
        1, description="service runs it spans (a restarted service records a session anew; the download joins them)"
    )
    messages: int = 0
    session_live: bool = Field(description="the session has not ended (this is an earlier run's recording)")
    damaged: str | None = Field(None, description="why the file cannot be downloaded (null: it can)")


class Error(BaseModel):
    detail: str
