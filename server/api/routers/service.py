"""``/api/health``, ``/api/config``: the API's and the service's health, what a client needs to know."""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import APIRouter, Request

from server.api.schemas import Config, Health
from server.wire.protocol import MAX_CALIBRATION_POINTS, MAX_GESTURES, MAX_JOINTS, MAX_PAYLOAD_BYTES

router = APIRouter(prefix="/api", tags=["service"])


def supervisor_status(path: Path | None) -> dict | None:
    """What ``dmp-coach up`` reports of its children (restarts per process, last exit), or None
    when the API does not run under ``up`` (or the file cannot be read)."""
    if path is None:
        return None
    try:
        body = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return body if isinstance(body, dict) else None


@router.get("/health", response_model=Health)
async def health(request: Request):
    """The API is up; ``service`` is the coaching service's health (null if unreachable)."""
    reply = await request.app.state.gateway.call("health", timeout=2.0)
    return {
        "status": "ok",
        "service": reply.result if reply.ok else None,
        "service_error": None if reply.ok else reply.error,
        "supervisor": supervisor_status(request.app.state.settings.supervisor_status),
    }


@router.get("/config", response_model=Config)
async def config(request: Request):
    """What a client needs to know: service id, Meshcat, input limits."""
    settings = request.app.state.settings
    reply = await request.app.state.gateway.call("health", timeout=2.0)
    meshcat = reply.result.get("meshcat") if reply.ok else None
    return {
        "service_id": settings.service_id,
        "service_reachable": reply.ok,
        "meshcat": meshcat,
        "limits": {
            "max_body_bytes": MAX_PAYLOAD_BYTES,
            "max_gestures": MAX_GESTURES,
            "max_joints": MAX_JOINTS,
            "max_calibration_points": MAX_CALIBRATION_POINTS,
        },
        "gesture_timeout_s": settings.gesture_timeout_s,
    }
