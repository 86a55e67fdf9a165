"""``/api/sessions``: one coaching session per robot; every change needs the coach token."""

from __future__ import annotations

from typing import Literal

from typing import Any

from fastapi import APIRouter, HTTPException, Path, Request

from server.api.gateway import http_status
from server.api.routers.common import ERRORS, BehaviourId, GatewayDep, SessionId, TokenDep
from server.api.schemas import (
    Accepted,
    Behaviour,
    CalibrationOut,
    Deleted,
    PathOut,
    Role,
    SessionCreated,
    StepResult,
    UndoResult,
    WeightsOut,
)
from server.wire.protocol import (
    BehaviourSave,
    CalibrationRequest,
    GestureBatch,
    PatternSwitch,
    SessionCreate,
    SessionState,
)

router = APIRouter(prefix="/api/sessions", tags=["sessions"], responses=ERRORS)


@router.post("", status_code=201, response_model=SessionCreated)
async def create_session(body: SessionCreate, gw: GatewayDep):
    """Create the session of a live robot; the answer holds the coach token (keep it)."""
    return await gw.result("session.create", {"body": body.model_dump(exclude_none=True)})


@router.get("", response_model=list[SessionState])
async def list_sessions(gw: GatewayDep):
    return await gw.result("session.list")


@router.get("/{sid}", response_model=SessionState)
async def get_session(sid: SessionId, gw: GatewayDep):
    return await gw.result("session.get", {"session_id": sid})


@router.delete("/{sid}", response_model=Deleted)
async def delete_session(sid: SessionId, gw: GatewayDep, token: TokenDep):
    return await gw.result("session.delete", {"session_id": sid}, token)


@router.post("/{sid}/coaching/{action}")
async def coaching(
    sid: SessionId,
    gw: GatewayDep,
    token: TokenDep,
    action: Literal["start", "pause", "stop"] = Path(description="start, pause or stop"),
):
    """Start, pause (learning suspended, the step goes on) or stop (the step is recorded)."""
    return await gw.result(f"coaching.{action}", {"session_id": sid}, token)


@router.post("/{sid}/gestures", response_model=Accepted)
async def post_gestures(request: Request, sid: SessionId, body: GestureBatch, token: TokenDep):
    """Gestures applied in order at the next control tick. The last one stays active for 200 ms
    (stale-gesture watchdog), or for its ``lease_ms`` (10-1000): a client holding a gesture
    re-sends it faster than that; ``{"kind": "release"}`` ends it at once."""
    counters = request.app.state.counters
    reply = await request.app.state.rest_gestures.submit(sid, token, body.model_dump(mode="json")["gestures"])
    if not reply.ok:
        counters.gestures["rest", "refused"] += len(body.gestures)
        raise HTTPException(http_status(reply.status), reply.error or "error")
    counters.gestures["rest", "forwarded"] += len(body.gestures)
    return reply.result


@router.post("/{sid}/pattern", response_model=SessionState)
async def switch_pattern(sid: SessionId, body: PatternSwitch, gw: GatewayDep, token: TokenDep):
    """Play the original (imitated) pattern, or the coached one again."""
    return await gw.result("pattern", {"session_id": sid, "body": body.model_dump()}, token)


@router.post("/{sid}/undo", response_model=UndoResult)
async def undo(sid: SessionId, gw: GatewayDep, token: TokenDep):
    """Undo the last finished coaching step: the weights before it come back."""
    return await gw.result("undo", {"session_id": sid}, token)


@router.post("/{sid}/redo", response_model=dict[str, Any])
async def redo(sid: SessionId, gw: GatewayDep, token: TokenDep):
    """Bring back the last undone coaching step (the service's answer, as for undo)."""
    return await gw.result("redo", {"session_id": sid}, token)


@router.get("/{sid}/role", response_model=Role)
async def role(sid: SessionId, gw: GatewayDep, token: TokenDep):
    """The role the bearer token gives on this session: check a pasted token before claiming
    Coach. No token: watcher; the session's coach token: coach; another token: 403."""
    if token is None:
        await gw.result("session.get", {"session_id": sid})  # 404 for an unknown session
        return {"role": "watcher", "reason": "no coach token given (Authorization: Bearer <coach token>)"}
    await gw.result("auth", {"session_id": sid}, token)
    return {"role": "coach", "reason": "the token is this session's coach token"}


@router.get("/{sid}/path", response_model=PathOut)
async def path(sid: SessionId, gw: GatewayDep):
    """One period of the end-effector path for the original and the current weights."""
    return await gw.result("path", {"session_id": sid})


@router.get("/{sid}/weights", response_model=WeightsOut)
async def weights(sid: SessionId, gw: GatewayDep):
    """The DMP weights now playing, the original (imitation) and the coached ones."""
    return await gw.result("weights", {"session_id": sid})


@router.post("/{sid}/calibration", response_model=CalibrationOut)
async def calibration(sid: SessionId, body: CalibrationRequest, gw: GatewayDep, token: TokenDep):
    """Fit the sensor-to-robot transform from point pairs; skeleton gestures are mapped through it."""
    return await gw.result("calibration", {"session_id": sid, "body": body.model_dump()}, token)


@router.post("/{sid}/behaviours", status_code=201, response_model=Behaviour)
async def save_behaviour(sid: SessionId, body: BehaviourSave, gw: GatewayDep, token: TokenDep):
    return await gw.result("behaviour.save", {"session_id": sid, "body": body.model_dump()}, token)


@router.post("/{sid}/behaviours/{bid}/load", response_model=StepResult)
async def load_behaviour(sid: SessionId, bid: BehaviourId, gw: GatewayDep, token: TokenDep):
    """Play a saved behaviour's weights (an undoable step)."""
    return await gw.result("behaviour.load", {"session_id": sid, "behaviour_id": bid}, token)
