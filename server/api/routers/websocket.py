"""``WS /api/sessions/{sid}/ws``: telemetry out (~50 Hz), gestures in.

Protocol (docs/protocol.md, section WebSocket):

* first client message ``{"token": "<coach token>"}`` (or ``{"token": null}`` to only watch),
  within 10 s;
* server -> client: ``{"type": "state", "role": "coach"|"watcher", "telemetry_dropped": n,
  "telemetry_dropped_total": N, "session": {...}}`` at once and about once a second,
  ``{"type": "telemetry", ...TelemetryPayload}`` ~50 Hz, ``{"type": "gestures", "accepted": n,
  "dropped": m, "seq": s}`` after each forwarded batch of gestures, and
  ``{"type": "error", "status": 4xx|5xx, "detail": "..."}`` for every refused message;
* client -> server: ``{"type": "gesture", "gesture": {...}}``, batched per socket into gesture
  RPCs, one in flight at a time (``server.api.hub``).

Bad messages never close the socket (an oversize frame does: uvicorn's ``ws_max_size``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.api.gateway import Gateway, http_status
from server.api.hub import ApiCounters, GestureForwarder, Outbox, error_frame
from server.wire import keys
from server.wire.protocol import ProtocolError, WsGestureMessage, WsHello, decode

log = logging.getLogger(__name__)

router = APIRouter(tags=["websocket"])

HELLO_TIMEOUT_S = 10.0
#: How long a closing socket may take to forward the gestures it still holds, seconds.
FLUSH_TIMEOUT_S = 15.0
HELLO_HELP = 'first message must be {"token": "<coach token>" | null}'


async def _receive_text(ws: WebSocket) -> str | None:
    """Next text (or UTF-8 binary) message; None when the client has gone.

    A binary message that is not UTF-8 raises ``ProtocolError`` (status 400).
    """
    msg = await ws.receive()
    if msg["type"] == "websocket.disconnect":
        return None
    if msg.get("text") is not None:
        return msg["text"]
    data = msg.get("bytes") or b""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"payload is not UTF-8: {exc}", 400) from None


async def _refuse(ws: WebSocket, status: int, detail: str, code: int) -> None:
    with contextlib.suppress(Exception):
        await ws.send_text(error_frame(status, detail))
        await ws.close(code=code)


async def _hello(ws: WebSocket) -> WsHello | None:
    """The first message, or None (refused and closed, or the client has gone)."""
    try:
        text = await asyncio.wait_for(_receive_text(ws), HELLO_TIMEOUT_S)
    except asyncio.TimeoutError:
        await _refuse(ws, 400, 'expected {"token": ...} as the first message', 1008)
        return None
    except WebSocketDisconnect:
        return None
    except ProtocolError as exc:
        await _refuse(ws, exc.status, f"{HELLO_HELP}: {exc}", 1008)
        return None
    if text is None:
        return None
    try:
        return decode(WsHello, text)
    except ProtocolError as exc:
        await _refuse(ws, 400, f"{HELLO_HELP}: {exc}", 1008)
        return None


async def _admit(ws: WebSocket, sid: str, gw: Gateway) -> tuple[dict, str | None, str | None] | None:
    """Accept the socket and authorise its client.

    Returns
    -------
    tuple or None
        ``(session, token, first_error)``: the session's state, the coach token (None for a
        watcher) and the error frame of a wrong token (the socket is then kept as a watcher's),
        or None when the socket was refused (and closed) or the client has gone.
    """
    await ws.accept()
    if not keys.valid_id(sid):
        await _refuse(ws, 404, f"unknown session {sid!r}", 4404)
        return None
    hello = await _hello(ws)
    if hello is None:
        return None
    reply = await gw.call("session.get", {"session_id": sid})
    if not reply.ok:
        status = http_status(reply.status)
        await _refuse(ws, status, reply.error or "error", 4000 + status)
        return None
    token = hello.token
    first_error = None
    if token:
        auth = await gw.call("auth", {"session_id": sid}, token)
        if not auth.ok:  # a wrong token: say so, keep the socket as a watcher
            first_error = error_frame(http_status(auth.status), auth.error or "wrong coach token")
            token = None
    return reply.result, token, first_error


async def _send_frames(ws: WebSocket, box: Outbox) -> None:
    """The send loop: every frame of ``box`` until it is closed."""
    while True:
        frame = await box.next()
        if frame is None:
            return
        await ws.send_text(frame)


async def _receive_gestures(
    ws: WebSocket, box: Outbox, forwarder: GestureForwarder | None, counters: ApiCounters
) -> None:
    """The receive loop: every gesture message to ``forwarder`` (None: a watcher's, refused),
    every refused message answered on ``box``, until the client has gone."""
    while True:
        try:
            text = await _receive_text(ws)
            if text is None:
                return
            msg = decode(WsGestureMessage, text)
        except WebSocketDisconnect:
            return
        except ProtocolError as exc:
            counters.gestures["ws", "refused"] += 1
            await box.answer(error_frame(exc.status, str(exc), refused=1))
            continue
        if forwarder is None:
            counters.gestures["ws", "refused"] += 1
            await box.answer(
                error_frame(
                    401,
                    "watchers cannot send gestures: open the socket with the coach token",
                    refused=1,
                    seq=msg.gesture.seq,
                )
            )
            continue
        forwarder.offer(msg.gesture.model_dump(mode="json"), msg.gesture.seq)


def _cancel_loops(tasks: list[asyncio.Task]) -> None:
    """Cancel the send and receive loops; the exception of one that ended is retrieved."""
    for t in tasks:
        if t.done() and not t.cancelled():
            t.exception()  # retrieved: a send to a client that has gone is expected
        t.cancel()


async def _flush_gestures(forwarder: GestureForwarder | None, forwarding: asyncio.Task | None) -> None:
    """Let the gestures received before the close still go to the service (within ``FLUSH_TIMEOUT_S``)."""
    if forwarding is None:
        return
    forwarder.close()
    try:
        await asyncio.wait_for(forwarding, FLUSH_TIMEOUT_S)
    except (asyncio.TimeoutError, asyncio.CancelledError, Exception):
        forwarding.cancel()


@router.websocket("/api/sessions/{sid}/ws")
async def session_socket(ws: WebSocket, sid: str):
    """One client's socket on session ``sid``: admitted, then telemetry out and gestures in
    until either side ends; closed with the gestures it still holds forwarded."""
    app = ws.app
    gw, hub, counters = app.state.gateway, app.state.hub, app.state.counters
    admitted = await _admit(ws, sid, gw)
    if admitted is None:
        return
    session, token, first_error = admitted
    role = "coach" if token else "watcher"

    box = Outbox(role, counters)
    if first_error is not None:
        box.control.append(first_error)
    box.session_state(json.dumps(session, allow_nan=False, separators=(",", ":")))
    forwarder = GestureForwarder(gw, sid, token, box, counters) if token else None
    try:
        hub.join(sid, session["robot_id"], box)
    except Exception as exc:  # the fabric refused the subscription: say so, close
        log.warning("session %s: no telemetry subscription: %s", sid, exc)
        await _refuse(ws, 503, f"cannot watch the telemetry of session {sid}: {exc}", 1011)
        return
    counters.sockets_open[role] += 1
    counters.sockets_opened[role] += 1

    tasks = [
        asyncio.create_task(_send_frames(ws, box)),
        asyncio.create_task(_receive_gestures(ws, box, forwarder, counters)),
    ]
    forwarding = asyncio.create_task(forwarder.run()) if forwarder else None
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    except Exception:
        pass
    finally:
        _cancel_loops(tasks)
        hub.leave(sid, box)
        box.close()
        counters.sockets_open[role] -= 1
        await _flush_gestures(forwarder, forwarding)
        with contextlib.suppress(Exception):
            await ws.close()
