"""``GET /api/sessions/{sid}/recording.mcap``: download a session's recording while it records.

The API holds no session state: the first RPC ``recording.get`` opens a snapshot of what the
service's recorder keeps (a complete MCAP file) and returns its size and first byte range;
the response streams the rest range by range (``MAX_RANGE_BYTES``, base64 in the JSON reply)
with the snapshot id, so the file is consistent even though recording goes on.
"""

from __future__ import annotations

import base64
import logging

from fastapi import APIRouter, HTTPException
from fastapi.responses import StreamingResponse

from server.api.gateway import Gateway, http_status
from server.api.routers.common import ERRORS, GatewayDep, SessionId

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/sessions", tags=["recordings"], responses=ERRORS)

#: Bytes per RPC (the recorder's ``MAX_RANGE_BYTES``: base64 of it fits a 1 MiB RPC reply).
RANGE_BYTES = 512 * 1024


def _decode(reply) -> tuple[dict, bytes]:
    result = reply.result if isinstance(reply.result, dict) else {}
    try:
        data = base64.b64decode(result["data"], validate=True)
        int(result["size"]), str(result["snapshot"])
    except (KeyError, TypeError, ValueError) as exc:
        raise HTTPException(502, f"invalid recording reply from the service: {exc}") from None
    return result, data


async def _fetch(gw: Gateway, sid: str, snapshot: str | None, offset: int) -> tuple[dict, bytes]:
    args = {"session_id": sid, "offset": offset, "length": RANGE_BYTES}
    if snapshot is not None:
        args["snapshot"] = snapshot
    reply = await gw.call("recording.get", args)
    if not reply.ok:
        raise HTTPException(http_status(reply.status), reply.error or "error")
    return _decode(reply)


@router.get(
    "/{sid}/recording.mcap",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/octet-stream": {}},
                     "description": "the session's recording so far, one MCAP file"}},
)
async def download_recording(sid: SessionId, gw: GatewayDep):
    """The session's recording (MCAP: states, commands, telemetry, gestures, events), as kept now."""
    first, data = await _fetch(gw, sid, None, 0)
    size, snapshot = int(first["size"]), str(first["snapshot"])

    async def body():
        offset = len(data)
        yield data
        while offset < size:
            try:
                _, piece = await _fetch(gw, sid, snapshot, offset)
            except HTTPException as exc:  # the status is sent already: cut the body short
                log.warning("recording download of %s stopped at %d of %d bytes: %s", sid, offset, size, exc.detail)
                raise
            if not piece:
                log.warning("recording download of %s: empty range at %d of %d bytes", sid, offset, size)
                raise RuntimeError("empty range from the service")
            offset += len(piece)
            yield piece

    return StreamingResponse(
        body(), media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{sid}.mcap"', "Content-Length": str(size)},
    )
