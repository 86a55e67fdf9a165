"""Recordings: ``GET /api/sessions/{sid}/recording.mcap`` downloads a session's recording while
it records; ``/api/recordings`` lists, downloads and deletes the recordings kept on disk (of
sessions that have ended, and earlier service runs of live ones).

The API holds no session state: the first RPC (``recording.get``, ``kept_recording.get``)
opens a snapshot of what the service keeps (a complete MCAP file) and returns its size and
first byte range; the response streams the rest range by range (``MAX_RANGE_BYTES``, base64
in the JSON reply) with the snapshot id, so the file is consistent even though recording goes
on (a live one) or the files change (a kept one: the download stops).
"""

from __future__ import annotations

import base64
import logging

from fastapi import APIRouter, HTTPException
from fastapi.responses import StreamingResponse

from server.api.gateway import Gateway, http_status
from server.api.routers.common import ERRORS, GatewayDep, SessionId, TokenDep
from server.api.schemas import Deleted, KeptRecording

log = logging.getLogger(__name__)

router = APIRouter(tags=["recordings"], responses=ERRORS)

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


async def _fetch(gw: Gateway, op: str, sid: str, snapshot: str | None, offset: int) -> tuple[dict, bytes]:
    args = {"session_id": sid, "offset": offset, "length": RANGE_BYTES}
    if snapshot is not None:
        args["snapshot"] = snapshot
    reply = await gw.call(op, args)
    if not reply.ok:
        raise HTTPException(http_status(reply.status), reply.error or "error")
    return _decode(reply)


async def _download(gw: Gateway, op: str, sid: str) -> StreamingResponse:
    """The MCAP file of RPC ``op`` (``recording.get`` or ``kept_recording.get``), range by range."""
    first, data = await _fetch(gw, op, sid, None, 0)
    size, snapshot = int(first["size"]), str(first["snapshot"])

    async def body():
        offset = len(data)
        yield data
        while offset < size:
            try:
                _, piece = await _fetch(gw, op, sid, snapshot, offset)
            except HTTPException as exc:  # the status is sent already: cut the body short
                log.warning("recording download of %s stopped at %d of %d bytes: %s", sid, offset, size, exc.detail)
                raise
            if not piece:
                log.warning("recording download of %s: empty range at %d of %d bytes", sid, offset, size)
                raise RuntimeError("empty range from the service")
            offset += len(piece)
            yield piece

    return StreamingResponse(
        body(),
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{sid}.mcap"', "Content-Length": str(size)},
    )


def _mcap(description: str) -> dict:
    return {200: {"content": {"application/octet-stream": {}}, "description": description}}


@router.get(
    "/api/sessions/{sid}/recording.mcap",
    response_class=StreamingResponse,
    responses=_mcap("the session's recording so far, one MCAP file"),
)
async def download_recording(sid: SessionId, gw: GatewayDep):
    """The session's recording (MCAP: states, commands, telemetry, gestures, events), as kept now."""
    return await _download(gw, "recording.get", sid)


@router.get("/api/recordings", response_model=list[KeptRecording])
async def list_kept_recordings(gw: GatewayDep):
    """The recordings kept on disk, one per session, newest (by end) first: a session's recording
    is kept when it ends (and when the service stops)."""
    return await gw.result("kept_recording.list")


@router.get(
    "/api/recordings/{sid}/recording.mcap",
    response_class=StreamingResponse,
    responses=_mcap("the session's kept recording, one MCAP file"),
)
async def download_kept_recording(sid: SessionId, gw: GatewayDep):
    """A session's kept recording, one MCAP file (several service runs joined); 404 when none is
    kept, 409 when its file is damaged."""
    return await _download(gw, "kept_recording.get", sid)


@router.delete("/api/recordings/{sid}", response_model=Deleted)
async def delete_kept_recording(sid: SessionId, gw: GatewayDep, token: TokenDep):
    """Delete a session's kept recording: the coach token of that session."""
    return await gw.result("kept_recording.delete", {"session_id": sid}, token)
