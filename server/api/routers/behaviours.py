"""``/api/behaviours``: saved behaviours (list, get, export, import)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from server.api.routers.common import ERRORS, BehaviourId, GatewayDep
from server.api.schemas import Behaviour, BehaviourSummary
from server.wire.protocol import BehaviourDocument

router = APIRouter(prefix="/api/behaviours", tags=["behaviours"], responses=ERRORS)


@router.get("", response_model=list[BehaviourSummary])
async def list_behaviours(gw: GatewayDep):
    return await gw.result("behaviour.list")


@router.get("/{bid}", response_model=Behaviour)
async def get_behaviour(bid: BehaviourId, gw: GatewayDep):
    return await gw.result("behaviour.get", {"behaviour_id": bid})


@router.get("/{bid}/export")
async def export_behaviour(bid: BehaviourId, gw: GatewayDep):
    """The behaviour as a self-contained JSON document (weights, parameters, robot, provenance)."""
    doc = await gw.result("behaviour.export", {"behaviour_id": bid})
    return JSONResponse(doc, headers={"Content-Disposition": f'attachment; filename="behaviour-{bid}.json"'})


@router.post("", status_code=201, response_model=Behaviour)
async def import_behaviour(body: BehaviourDocument, gw: GatewayDep):
    """Import an exported behaviour document (the JSON of ``GET /api/behaviours/{bid}/export``)
    as a new behaviour. Behaviours are global: no session token is needed."""
    return await gw.result("behaviour.import", {"body": body.model_dump(mode="json")})
