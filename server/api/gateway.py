"""The API's only link to the service: one RPC query per REST call (stateless gateway).

An RPC never blocks the event loop and takes no thread: ``Session.get`` is given a zenoh
callback handler whose reply callback and drop callback (called once the query is finished:
every reply in, the timeout passed, or no queryable matched) only hand the raw reply over to
the event loop with ``loop.call_soon_threadsafe``. Zenoh callbacks must not call the zenoh
API, and these do not. So any number of requests wait concurrently, each only for its own
round trip.

An answer counts only if it comes from a running instance of the service (its zenoh id holds
a ``coach/alive/service/<sid>/<zid>`` token, which only the service identity may declare);
any other answer is dropped and counted (``foreign_replies``), docs/security.md.

REST gesture batches go through ``GestureCoalescer``: the batches of one session and token
that reach the API in the same event-loop turn become one ``gestures`` RPC (docs/protocol.md,
"REST gestures").
"""

from __future__ import annotations

import asyncio
import json
import logging

import zenoh
from fastapi import HTTPException

from server.wire import keys
from server.wire.fabric import ServiceInstances, replier_zid
from server.wire.operations import timeout_of
from server.wire.protocol import MAX_PAYLOAD_BYTES, ProtocolError, RpcReply, decode

log = logging.getLogger(__name__)

#: Extra wait beyond the zenoh timeout before the API gives up on a query's drop callback.
GRACE_S = 2.0


def _callback(on_item, on_drop) -> zenoh.handlers.Callback:
    """A zenoh callback run on the zenoh thread itself (no extra Python thread per query)."""
    try:
        return zenoh.handlers.Callback(on_item, on_drop, indirect=False)
    except TypeError:  # a zenoh without the ``indirect`` switch
        return zenoh.handlers.Callback(on_item, on_drop)


class Gateway:
    """Turns calls into RPC queries on ``coach/service/<sid>/rpc``."""

    def __init__(self, zsession, service_id: str):
        self.zsession = zsession
        self.service_id = keys.check_id(service_id)
        self.key = keys.service_rpc(service_id)
        self.instances = ServiceInstances(zsession, service_id)
        self.foreign_replies = 0

    def _unreachable(self, why: str) -> RpcReply:
        return RpcReply(ok=False, status=503, error=f"coaching service {self.service_id} {why}")

    async def call(
        self, op: str, args: dict | None = None, token: str | None = None, timeout: float | None = None
    ) -> RpcReply:
        """One RPC; the reply, or a 503 (unreachable, timeout) / 502 (invalid reply) ``RpcReply``."""
        timeout = timeout or timeout_of(op)
        try:
            payload = json.dumps(
                {"v": 1, "op": op, "token": token, "args": args or {}}, allow_nan=False, separators=(",", ":")
            )
        except ValueError as exc:  # a non-finite number in args: never sent
            return RpcReply(ok=False, status=422, error=f"request not encodable: {exc}")
        if len(payload) > MAX_PAYLOAD_BYTES:  # the service would refuse it with the size of its own message
            return RpcReply(
                ok=False,
                status=413,
                error=(
                    f"request too large: {len(payload)} bytes as sent to the service, with its numbers written out in "
                    f"full (1e5 as 100000.0); the limit is {MAX_PAYLOAD_BYTES} bytes"
                ),
            )
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()

        def settle(value) -> None:  # event loop
            if not fut.done():
                fut.set_result(value)

        foreign: list[str | None] = []

        def on_reply(reply) -> None:  # zenoh thread: copy the bytes, nothing else
            try:
                ok = reply.ok
                data = None if ok is None or ok.payload is None else ok.payload.to_bytes()
                zid = replier_zid(reply)
            except Exception:
                return
            if data is None:
                return
            if zid not in self.instances:
                foreign.append(zid)  # checked again on the event loop: the token may be new
                loop.call_soon_threadsafe(settle, (zid, data))
                return
            loop.call_soon_threadsafe(settle, data)

        def on_done() -> None:  # zenoh thread: the query is finished
            try:
                loop.call_soon_threadsafe(settle, None)
            except RuntimeError:  # the loop is closed: nobody waits any more
                pass

        try:
            self.zsession.get(
                self.key, _callback(on_reply, on_done), payload=payload, timeout=timeout, express=True
            )  # sent at once, not batched with other traffic
        except Exception as exc:
            log.warning("RPC %s failed: %s", op, exc)
            return self._unreachable(f"not reachable: {exc}")
        try:
            data = await asyncio.wait_for(fut, timeout + GRACE_S)
        except asyncio.TimeoutError:
            data = None
        if isinstance(data, tuple):  # answered by a zenoh id without a service instance token
            zid, data = data
            if zid is None or zid not in await asyncio.to_thread(self.instances.refresh):
                self.foreign_replies += 1
                log.warning(
                    "dropped an RPC answer from zenoh id %s: not a running instance of service %s", zid, self.service_id
                )
                return RpcReply(
                    ok=False,
                    status=502,
                    error=f"the answer did not come from coaching service {self.service_id} (zenoh id {zid})",
                )
        if data is None:
            return self._unreachable("did not answer (not running, or timeout)")
        try:
            return decode(RpcReply, data)
        except ProtocolError as exc:
            log.warning("invalid RPC reply from the service: %s", exc)
            return RpcReply(ok=False, status=502, error=f"invalid reply from the service: {exc}")

    async def gestures(self, sid: str, token: str | None, gestures: list[dict], source: str) -> RpcReply:
        """One ``gestures`` RPC: the batch applied in order at the session's next tick."""
        return await self.call("gestures", {"session_id": sid, "source": source, "body": {"gestures": gestures}}, token)

    async def result(self, op: str, args: dict | None = None, token: str | None = None, timeout: float | None = None):
        """The RPC's result, or an HTTPException with the reply's status and message."""
        reply = await self.call(op, args, token, timeout)
        if not reply.ok:
            raise HTTPException(http_status(reply.status), reply.error or "error")
        return reply.result


class GestureCoalescer:
    """REST gesture batches of one (session, token) that arrive in the same event-loop turn:
    one ``gestures`` RPC, each request answered with its own count.

    No request waits for another's round trip: the first batch of a turn schedules the RPC
    for the end of that turn (``call_soon``) and the batches that arrive before it ride along.
    The service applies a batch in order and only its last gesture acts, so the joined batch
    does at the next tick what the batches one after the other would do. A joined batch that
    the service refuses as invalid (422: one of its gestures does not fit the robot; nothing
    applied, a batch is all or nothing) is sent again batch by batch, so every request gets its
    own refusal and the others still go through. Any other refusal (token, session, state) or
    failure (unreachable, timeout: never re-sent, it may have been applied) concerns the key
    that every joined batch shares and is every request's answer.
    """

    def __init__(self, gateway: Gateway, counters, max_gestures: int):
        self.gateway = gateway
        self.counters = counters  # ``ApiCounters``: the RPCs sent are counted per door
        self.max_gestures = max_gestures
        self._open: dict[tuple[str, str | None], list] = {}  # (sid, token) -> [(gestures, future)]
        self._sending: set[asyncio.Task] = set()  # the loop keeps only weak references to tasks

    async def submit(self, sid: str, token: str | None, gestures: list[dict]) -> RpcReply:
        """The service's answer to this batch (``result.accepted``: this batch's count)."""
        key = (sid, token)
        joined = self._open.get(key)
        if joined is not None and sum(len(g) for g, _ in joined) + len(gestures) > self.max_gestures:
            self._flush(key, joined)  # full: it leaves now, this batch starts the next one
            joined = None
        loop = asyncio.get_running_loop()
        if joined is None:
            joined = self._open[key] = []
            loop.call_soon(self._flush, key, joined)
        fut = loop.create_future()
        joined.append((gestures, fut))
        return await fut

    def _flush(self, key, joined: list) -> None:
        if self._open.get(key) is joined:  # not yet sent (a full one leaves before its turn ends)
            del self._open[key]
            task = asyncio.ensure_future(self._send(key, joined))
            self._sending.add(task)
            task.add_done_callback(self._sending.discard)

    async def _call(self, key, gestures: list[dict]) -> RpcReply:
        self.counters.gesture_rpcs["rest"] += 1
        sid, token = key
        return await self.gateway.gestures(sid, token, gestures, "rest")

    async def _send(self, key, joined: list) -> None:
        try:
            if len(joined) == 1:
                replies = [await self._call(key, joined[0][0])]
            else:
                reply = await self._call(key, [g for gestures, _ in joined for g in gestures])
                if reply.ok:
                    replies = [
                        RpcReply(ok=True, status=reply.status, result={"accepted": len(gestures)})
                        for gestures, _ in joined
                    ]
                elif reply.status == 422:  # one batch does not fit, nothing applied: each on its own
                    replies = await asyncio.gather(*(self._call(key, gestures) for gestures, _ in joined))
                else:
                    replies = [reply] * len(joined)
        except Exception as exc:  # never leave a request waiting
            log.exception("REST gestures of session %s failed", key[0])
            replies = [RpcReply(ok=False, status=503, error=f"gestures not forwarded: {exc}")] * len(joined)
        for (_, fut), reply in zip(joined, replies):
            if not fut.done():  # a request whose client went away is cancelled: nobody to answer
                fut.set_result(reply)


def http_status(status: int) -> int:
    """The HTTP status of a refused RPC (a service status outside 4xx / 5xx is a 502)."""
    return status if 400 <= status <= 599 else 502
