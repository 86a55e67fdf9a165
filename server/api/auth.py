"""Coach-token handling of the API: the bearer token is passed on to the service, which checks it.

The API holds no secrets: every changing RPC carries the caller's token and the service
compares its hash with the session's (``401`` without a token, ``403`` with a wrong one).
"""

from __future__ import annotations

from fastapi import HTTPException, Request

from server.wire.protocol import Token  # noqa: F401  (documented type of a token)

MAX_TOKEN_LENGTH = 512


async def bearer_token(request: Request) -> str | None:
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
