"""REST-only response schemas (requests reuse ``server.wire.protocol`` models).

Responses are what the service's RPC returns; these schemas document them in OpenAPI and are
permissive about extra fields so that a newer service never breaks an older API.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict

from server.wire.protocol import SessionState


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
    n_joints: int | None = None
    joint_names: list[str] | None = None
    paper_coupling: dict[str, float] | None = None
    session_id: str | None = None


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


class Error(BaseModel):
    detail: str
