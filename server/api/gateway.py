"""The API's only link to the service: one RPC query per REST call (stateless gateway).

An RPC never blocks the event loop and takes no thread: ``Session.get`` is given a zenoh
callback handler whose reply callback and drop callback (called once the query is finished:
every reply in, the timeout passed, or no queryable matched) only hand the raw reply over to
the event loop with ``loop.call_soon_threadsafe``. Zenoh callbacks must not call the zenoh
API, and these do not. So any number of requests wait concurrently, each only for its own
round trip.

Where a query goes follows the operation's ``route`` (``server.wire.operations``,
docs/fleet.md). An answer counts only if it comes from a running service instance (its zenoh
id holds a ``coach/alive/service/<sid>/<zid>`` token, which only the service identity may
declare); any other answer is dropped and counted (``foreign_replies``), docs/security.md.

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
from server.wire.operations import OPERATIONS, timeout_of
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


def rpc_request(op: str, args: dict | None = None, token: str | None = None) -> str:
    """The JSON of an ``RpcRequest`` (``ValueError`` for a non-finite number in ``args``)."""
    return json.dumps({"v": 1, "op": op, "token": token, "args": args or {}}, allow_nan=False, separators=(",", ":"))


#: The reply of a query that no queryable answered (503 to a caller that does not look further).
NOBODY = RpcReply(ok=False, status=503, error="nobody answers on this key (no service declares it)")


class Gateway:
    """Turns calls into RPC queries, routed by the operation's ``route`` (docs/fleet.md,
    "Routing"): an operation of one session goes to ``coach/session/<id>/rpc``, which only the
    service owning the session now declares, so the API needs no service id; the others go to
    the live services' ``coach/service/<sid>/rpc`` (one of them, each of them merged, each in
    turn until one has it, or the one the placement rule picks for a new session)."""

    def __init__(self, zsession):
        self.zsession = zsession
        self.instances = ServiceInstances(zsession)
        self.foreign_replies = 0

    @staticmethod
    def _unreachable(who: str, why: str) -> RpcReply:
        return RpcReply(ok=False, status=503, error=f"{who} {why}")

    async def call(
        self, op: str, args: dict | None = None, token: str | None = None, timeout: float | None = None
    ) -> RpcReply:
        """One RPC; the reply, or a 503 (unreachable, timeout) / 502 (invalid reply) ``RpcReply``."""
        timeout = timeout or timeout_of(op)
        try:
            payload = rpc_request(op, args, token)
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
        operation = OPERATIONS.get(op)
        route = operation.route if operation is not None else "one"  # an unknown op: a service refuses it
        if route == "session":
            sid = (args or {}).get("session_id")
            if not keys.valid_id(sid):
                return RpcReply(ok=False, status=404, error=f"unknown session {sid!r}")
            reply = await self._query(keys.session_rpc(sid), payload, timeout, f"the service of session {sid}")
            if reply is not NOBODY:
                return reply
            # no service holds it now (unknown, ended, or being taken over): one of them says
            # which, from the store; never a second try of an operation a holder may have run
            route = "one"
        services = await self._services()
        if not services:
            return self._unreachable("no coaching service", "is up (none has a liveliness token on the fabric)")
        if route == "one":
            for sid in services:  # the first that is there (a refusal or a time-out is the answer)
                reply = await self._query(keys.service_rpc(sid), payload, timeout, f"coaching service {sid}")
                if reply is not NOBODY:
                    break
            return reply
        if route == "find":
            for sid in services:
                reply = await self._query(keys.service_rpc(sid), payload, timeout, f"coaching service {sid}")
                if reply is not NOBODY and reply.status != 404:
                    return reply
            return reply
        if route == "place":
            sid = await self._placed(services)
            return await self._query(keys.service_rpc(sid), payload, timeout, f"coaching service {sid}")
        replies = await asyncio.gather(
            *(self._query(keys.service_rpc(sid), payload, timeout, f"coaching service {sid}") for sid in services)
        )
        return merged(op, dict(zip(services, replies)))

    async def _services(self) -> list[str]:
        """The live services' ids; asked of the fabric when none is known yet (just started)."""
        services = self.instances.service_ids
        if not services:
            await asyncio.to_thread(self.instances.refresh)
            services = self.instances.service_ids
        return services

    async def _placed(self, services: list[str]) -> str:
        """The placement rule (docs/fleet.md): the service holding the fewest sessions, the
        first by id among equals; one that does not answer its health is not a candidate."""
        if len(services) == 1:
            return services[0]
        payload = rpc_request("health")
        healths = await asyncio.gather(
            *(self._query(keys.service_rpc(sid), payload, 2.0, f"coaching service {sid}") for sid in services)
        )
        load = {sid: h.result.get("sessions", 0) for sid, h in zip(services, healths) if h.ok}
        return min(load, key=lambda sid: (load[sid], sid)) if load else services[0]

    async def _query(self, key: str, payload: str, timeout: float, who: str) -> RpcReply:
        """One query on ``key``; its reply, 503 when none came (``NOBODY`` when the query ended
        before its timeout without an answer: no queryable for ``key``), 502 when the answer is
        invalid or not from a running service instance."""
        loop = asyncio.get_running_loop()
        started = loop.time()
        fut: asyncio.Future = loop.create_future()

        def settle(value) -> None:  # event loop
            if not fut.done():
                fut.set_result(value)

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
                loop.call_soon_threadsafe(settle, (zid, data))  # checked again on the event loop: the token may be new
                return
            loop.call_soon_threadsafe(settle, data)

        def on_done() -> None:  # zenoh thread: the query is finished
            try:
                loop.call_soon_threadsafe(settle, None)
            except RuntimeError:  # the loop is closed: nobody waits any more
                pass

        try:
            self.zsession.get(
                key, _callback(on_reply, on_done), payload=payload, timeout=timeout, express=True
            )  # sent at once, not batched with other traffic
        except Exception as exc:
            log.warning("RPC on %s failed: %s", key, exc)
            return self._unreachable(who, f"is not reachable: {exc}")
        try:
            data = await asyncio.wait_for(fut, timeout + GRACE_S)
        except asyncio.TimeoutError:
            data = None
        if isinstance(data, tuple):  # answered by a zenoh id without a service instance token
            zid, data = data
            if zid is None or zid not in await asyncio.to_thread(self.instances.refresh):
                self.foreign_replies += 1
                log.warning("dropped an RPC answer on %s from zenoh id %s: not a running service instance", key, zid)
                return RpcReply(
                    ok=False, status=502, error=f"the answer did not come from a coaching service (zenoh id {zid})"
                )
        if data is None:
            if loop.time() - started < timeout:  # finished unanswered at once: nobody declares ``key``
                return NOBODY
            return self._unreachable(who, "did not answer (not running, or timeout)")
        try:
            return decode(RpcReply, data)
        except ProtocolError as exc:
            log.warning("invalid RPC reply on %s: %s", key, exc)
            return RpcReply(ok=False, status=502, error=f"invalid reply from {who}: {exc}")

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


def merged(op: str, replies: dict[str, RpcReply]) -> RpcReply:
    """The answers of every service to an ``every`` operation as one (docs/fleet.md): lists
    joined (robots once each, the one with a session first), the health of the first service
    by id with every service's summary under ``services``. The first refusal when none answered."""
    answered = {sid: r for sid, r in replies.items() if r.ok}
    if not answered:
        return next(iter(replies.values()))
    if op == "health":
        first = dict(next(iter(answered.values())).result)
        first["services"] = [
            {"service_id": sid, "status": r.result.get("status"), "sessions": r.result.get("sessions")}
            if r.ok
            else {"service_id": sid, "status": "unreachable", "error": r.error}
            for sid, r in replies.items()
        ]
        first["sessions"] = sum(int(r.result.get("sessions") or 0) for r in answered.values())
        if len(answered) < len(replies) and first.get("status") == "ok":
            first["status"] = "degraded"
        return RpcReply(ok=True, status=200, result=first)
    rows = [row for r in answered.values() for row in (r.result or [])]
    if op == "robots.list":  # every service sees every robot: one entry each, its session's if any
        by_robot: dict[str, dict] = {}
        for row in rows:
            seen = by_robot.get(row.get("robot_id"))
            if seen is None or (row.get("session_id") and not seen.get("session_id")):
                by_robot[row.get("robot_id")] = row
        rows = sorted(by_robot.values(), key=lambda row: str(row.get("robot_id")))
    elif op == "kept_recording.list":  # newest first, as each service lists them
        rows.sort(key=lambda e: (e.get("ended_at") or 0.0, str(e.get("session_id"))), reverse=True)
    return RpcReply(ok=True, status=200, result=rows)


def http_status(status: int) -> int:
    """The HTTP status of a refused RPC (a service status outside 4xx / 5xx is a 502)."""
    return status if 400 <= status <= 599 else 502
