"""``WS /api/sessions/{sid}/ws``: telemetry out (~50 Hz), gestures in.

Protocol (docs/protocol.md):

* first client message ``{"token": "<coach token>"}`` (or ``{"token": null}`` to only watch),
  within 10 s;
* server -> client: ``{"type": "state", "role": "coach"|"watcher", "session": {...}}`` at once
  and about once a second, ``{"type": "telemetry", ...TelemetryPayload}`` ~50 Hz,
  ``{"type": "error", "status": 4xx, "detail": "..."}`` for every refused message;
* client -> server: ``{"type": "gesture", "gesture": {...}}``, one RPC each through the same
  gesture path as REST and Zenoh.

Bad messages never close the socket (an oversize frame does: uvicorn's ``ws_max_size``).
"""

from __future__ import annotations

import asyncio
import json
import logging

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.wire import keys
from server.wire.fabric import payload_bytes
from server.wire.protocol import (
    ProtocolError,
    WsGestureMessage,
    WsHello,
    decode,
)

log = logging.getLogger(__name__)

router = APIRouter(tags=["websocket"])

HELLO_TIMEOUT_S = 10.0
STATE_PERIOD_S = 1.0
QUEUE_LIMIT = 256


def _error(status: int, detail: str) -> str:
    return json.dumps({"type": "error", "status": status, "detail": detail})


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


@router.websocket("/api/sessions/{sid}/ws")
async def session_socket(ws: WebSocket, sid: str):
    gw = ws.app.state.gateway
    await ws.accept()
    if not keys.valid_id(sid):
        await ws.send_text(_error(404, f"unknown session {sid!r}"))
        await ws.close(code=4404)
        return
    try:
        text = await asyncio.wait_for(_receive_text(ws), HELLO_TIMEOUT_S)
    except asyncio.TimeoutError:
        await ws.send_text(_error(400, 'expected {"token": ...} as the first message'))
        await ws.close(code=1008)
        return
    except WebSocketDisconnect:
        return
    except ProtocolError as exc:
        await ws.send_text(_error(exc.status, f'first message must be {{"token": "<coach token>" | null}}: {exc}'))
        await ws.close(code=1008)
        return
    if text is None:
        return
    try:
        hello = decode(WsHello, text)
    except ProtocolError as exc:
        await ws.send_text(_error(400, f'first message must be {{"token": "<coach token>" | null}}: {exc}'))
        await ws.close(code=1008)
        return
    reply = await gw.call("session.get", {"session_id": sid})
    if not reply.ok:
        await ws.send_text(_error(reply.status, reply.error or "error"))
        await ws.close(code=4000 + reply.status if 400 <= reply.status < 600 else 1011)
        return
    session = reply.result
    token = hello.token
    role = "watcher"
    if token:
        auth = await gw.call("auth", {"session_id": sid}, token)
        if auth.ok:
            role = "coach"
        else:
            # a wrong token: say so, keep the socket as a watcher
            await ws.send_text(_error(auth.status, auth.error or "wrong coach token"))
            token = None
    await ws.send_text(json.dumps({"type": "state", "role": role, "session": session}))

    loop = asyncio.get_running_loop()
    out: asyncio.Queue = asyncio.Queue(maxsize=QUEUE_LIMIT)
    dropped = [0]

    def put(item: str) -> None:  # event loop thread
        try:
            out.put_nowait(item)
        except asyncio.QueueFull:
            dropped[0] += 1

    def on_telemetry(sample) -> None:  # zenoh thread: no zenoh API, hand over to the loop
        try:
            raw = payload_bytes(sample).decode("utf-8")
        except Exception:
            return
        if raw.startswith("{") and len(raw) > 2:
            loop.call_soon_threadsafe(put, '{"type":"telemetry",' + raw[1:])

    sub = gw.zsession.declare_subscriber(keys.robot_telemetry(session["robot_id"]), on_telemetry)

    async def sender():
        while True:
            item = await out.get()
            await ws.send_text(item)

    async def state_poller():
        while True:
            await asyncio.sleep(STATE_PERIOD_S)
            r = await gw.call("session.get", {"session_id": sid}, timeout=2.0)
            if r.ok:
                put(json.dumps({"type": "state", "role": role, "session": r.result}))
            else:
                put(_error(r.status, r.error or "error"))
                if r.status == 404:
                    return

    async def receiver():
        while True:
            try:
                text = await _receive_text(ws)
                if text is None:
                    return
                msg = decode(WsGestureMessage, text)
            except WebSocketDisconnect:
                return
            except ProtocolError as exc:
                put(_error(exc.status, str(exc)))
                continue
            if token is None:
                put(_error(401, "watchers cannot send gestures: open the socket with the coach token"))
                continue
            r = await gw.call("gestures", {"session_id": sid, "source": "ws",
                                           "body": {"gestures": [msg.gesture.model_dump(mode="json")]}}, token)
            if not r.ok:
                put(_error(r.status, r.error or "error"))

    tasks = [asyncio.create_task(c()) for c in (sender, state_poller, receiver)]
    try:
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        # the receiver ends on disconnect; the poller when the session is deleted
        if tasks[1] in done and not tasks[2].done():
            await asyncio.sleep(0.2)  # let the sender flush the last error
    except Exception:
        pass
    finally:
        for t in tasks:
            t.cancel()
        try:
            sub.undeclare()
        except Exception:
            pass
        try:
            await ws.close()
        except Exception:
            pass
