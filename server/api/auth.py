"""Coach-token handling of the API: the bearer token is passed on to the service, which checks it.

The API holds no secrets: every changing RPC carries the caller's token and the service
compares its hash with the session's (``401`` without a token, ``403`` with a wrong one).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.wire.protocol import Token  # noqa: F401  (documented type of a token)

MAX_TOKEN_LENGTH = 512

#: The OpenAPI security scheme of every route that takes the coach token: ``/docs`` then has
#: "Authorize" and sends the token with "Try it out". It does not check anything itself
#: (``auto_error=False``); ``bearer_token`` parses the header and the service checks the token.
COACH_TOKEN = HTTPBearer(
    scheme_name="coachToken",
    auto_error=False,
    bearerFormat="opaque",
    description="The session's coach token, from the answer of POST /api/sessions (`coach_token`). "
    "Routes that change a session need it; without it they answer 401, with another "
    "session's token 403.",
)


async def bearer_token(
    request: Request, _: Annotated[HTTPAuthorizationCredentials | None, Depends(COACH_TOKEN)] = None
) -> str | None:
    """The token of ``Authorization: Bearer <token>``; None without the header.

    A header in another scheme, or an oversize token, is refused with 401.
    """
    header = request.headers.get("authorization")
    if header is None:
        return None
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise HTTPException(401, "Authorization header must be 'Bearer <coach token>'")
    if len(token) > MAX_TOKEN_LENGTH:
        raise HTTPException(401, "coach token too long")
    return token
