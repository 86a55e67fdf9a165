"""``/api/robots``: the live robots (liveliness), their models and the paper's coupling defaults."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.routers.common import ERRORS, GatewayDep
from server.api.schemas import RobotOut

router = APIRouter(prefix="/api", tags=["robots"], responses=ERRORS)


@router.get("/robots", response_model=list[RobotOut])
async def list_robots(gw: GatewayDep):
    """Robots whose liveliness token is up, with model info and ``paper_coupling(model)``."""
    return await gw.result("robots.list")
