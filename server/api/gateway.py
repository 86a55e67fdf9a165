"""The API's only link to the service: one RPC query per REST call (stateless gateway)."""

from __future__ import annotations

import json
import logging

import anyio
from fastapi import HTTPException

from server.wire import keys
from server.wire.fabric import payload_bytes
from server.wire.protocol import ProtocolError, RpcReply, decode

log = logging.getLogger(__name__)

#: RPC timeouts, seconds (creating a session learns the demonstration first).
DEFAULT_TIMEOUT_S = 10.0
SLOW_OPS = {"session.create": 60.0, "behaviour.load": 20.0, "path": 20.0}


class Gateway:
    """Turns calls into RPC queries on ``coach/service/<sid>/rpc``."""

    def __init__(self, zsession, service_id: str):
        self.zsession = zsession
        self.service_id = keys.check_id(service_id)
        self.key = keys.service_rpc(service_id)

    def call_blocking(self, op: str, args: dict | None = None, token: str | None = None,
                      timeout: float | None = None) -> RpcReply:
        timeout = timeout or SLOW_OPS.get(op, DEFAULT_TIMEOUT_S)
        payload = json.dumps({"v": 1, "op": op, "token": token, "args": args or {}}, allow_nan=False)
        try:
            replies = self.zsession.get(self.key, payload=payload, timeout=timeout)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    return decode(RpcReply, payload_bytes(reply.ok))
                except ProtocolError as exc:
                    log.warning("invalid RPC reply from the service: %s", exc)
                    return RpcReply(ok=False, status=502, error=f"invalid reply from the service: {exc}")
        except Exception as exc:
            log.warning("RPC %s failed: %s", op, exc)
            return RpcReply(ok=False, status=503, error=f"coaching service {self.service_id} not reachable: {exc}")
        return RpcReply(ok=False, status=503, error=f"coaching service {self.service_id} did not answer (timeout)")

    async def call(self, op: str, args: dict | None = None, token: str | None = None,
                   timeout: float | None = None) -> RpcReply:
        return await anyio.to_thread.run_sync(self.call_blocking, op, args, token, timeout)

    async def result(self, op: str, args: dict | None = None, token: str | None = None,
                     timeout: float | None = None):
        """The RPC's result, or an HTTPException with the reply's status and message."""
        reply = await self.call(op, args, token, timeout)
        if not reply.ok:
            status = reply.status if 400 <= reply.status <= 599 else 502
            raise HTTPException(status, reply.error or "error")
        return reply.result
