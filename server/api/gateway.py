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
from server.wire.protocol import ProtocolError, RpcReply, decode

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

    async def call(self, op: str, args: dict | None = None, token: str | None = None,
                   timeout: float | None = None) -> RpcReply:
        """One RPC; the reply, or a 503 (unreachable, timeout) / 502 (invalid reply) ``RpcReply``."""
        timeout = timeout or timeout_of(op)
        try:
            payload = json.dumps({"v": 1, "op": op, "token": token, "args": args or {}},
                                 allow_nan=False, separators=(",", ":"))
        except ValueError as exc:  # a non-finite number in args: never sent
            return RpcReply(ok=False, status=422, error=f"request not encodable: {exc}")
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
            self.zsession.get(self.key, _callback(on_reply, on_done), payload=payload, timeout=timeout,
                              express=True)  # sent at once, not batched with other traffic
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
                log.warning("dropped an RPC answer from zenoh id %s: not a running instance of service %s",
                            zid, self.service_id)
                return RpcReply(ok=False, status=502, error=f"the answer did not come from coaching service "
                                                            f"{self.service_id} (zenoh id {zid})")
        if data is None:
            return self._unreachable("did not answer (not running, or timeout)")
        try:
            return decode(RpcReply, data)
        except ProtocolError as exc:
            log.warning("invalid RPC reply from the service: %s", exc)
            return RpcReply(ok=False, status=502, error=f"invalid reply from the service: {exc}")

    async def result(self, op: str, args: dict | None = None, token: str | None = None,
                     timeout: float | None = None):
        """The RPC's result, or an HTTPException with the reply's status and message."""
        reply = await self.call(op, args, token, timeout)
        if not reply.ok:
            raise HTTPException(http_status(reply.status), reply.error or "error")
        return reply.result


def http_status(status: int) -> int:
    """The HTTP status of a refused RPC (a service status outside 4xx / 5xx is a 502)."""
    return status if 400 <= status <= 599 else 502
