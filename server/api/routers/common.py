"""Shared dependencies of the routers."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from server.api.auth import bearer_token
from server.api.gateway import Gateway

# no pattern here: the service checks ids, so a malformed id is an unknown one (404), as on
# the WebSocket, not a 422
SessionId = Annotated[str, Path(description="session id")]
BehaviourId = Annotated[str, Path(description="behaviour id")]


async def gateway(request: Request) -> Gateway:  # async: no thread-pool hop per request
    return request.app.state.gateway


GatewayDep = Annotated[Gateway, Depends(gateway)]
TokenDep = Annotated[str | None, Depends(bearer_token)]

ERRORS = {
    400: {"description": "bad request"},
    401: {"description": "coach token missing"},
    403: {"description": "wrong coach token"},
    404: {"description": "unknown session, robot or behaviour"},
    409: {"description": "not possible in the session's current state"},
    413: {"description": "request body too large"},
    422: {"description": "invalid input (schema, dimensions, non-finite numbers)"},
    503: {"description": "coaching service not reachable"},
}
