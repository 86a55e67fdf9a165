"""``/api/robots``: the live robots (liveliness), their models, joint units and coupling defaults."""

from __future__ import annotations

from fastapi import APIRouter

from server.api.routers.common import ERRORS, GatewayDep
from server.api.schemas import RobotOut

router = APIRouter(prefix="/api", tags=["robots"], responses=ERRORS)


@router.get("/robots", response_model=list[RobotOut])
async def list_robots(gw: GatewayDep):
    """Robots whose liveliness token is up, with model info (joint kinds and units: rad or m, the
    joints that take part if the robot names them, reach) and the coupling defaults for the
    robot (``coupling_defaults``; also as ``paper_coupling``, the paper's values for its robots)."""
    return await gw.result("robots.list")
