"""The service's queryables and the worker threads that answer them.

- ``coach/service/<sid>/rpc``: the RPC (operations: :mod:`server.service.rpc`, the table
  :mod:`server.wire.operations`);
- ``coach/session/<id>/rpc`` for each session the service holds: the same RPC, where the API
  reaches a session wherever it lives (docs/fleet.md);
- ``coach/robot/<rid>/session`` (:data:`~server.wire.keys.ALL_SESSIONS`): the state of a robot's session.

Queries arrive through FIFO channels (the session RPC keys through one queue: their callback
only queues, it never calls zenoh) and a pool of worker threads answers them. Every refusal
is a :class:`~server.wire.protocol.ProtocolError` whose ``status`` is the reply's.
"""

from __future__ import annotations

import logging
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Callable

from server.rmw_zenoh.node import undeclare
from server.service import rpc
from server.store import StaleOwner
from server.store.location import is_unreachable
from server.wire import keys
from server.wire.fabric import payload_bytes
from server.wire.protocol import ProtocolError, RpcReply, RpcRequest, decode, encode

if TYPE_CHECKING:  # pragma: no cover
    from server.service.drops import Drops
    from server.service.rpc import Service

log = logging.getLogger(__name__)

#: Worker threads answering queries (RPC and session state).
QUERY_WORKERS = 8
#: Queries waiting in each zenoh FIFO channel.
CHANNEL_SIZE = 256


class QueryServer:
    """The RPC and session-state queryables of one service, answered by a worker pool.

    Parameters
    ----------
    zsession : the service's zenoh session
    service_id : the service's id on the fabric
    service : what the RPC handlers work on (:class:`~server.service.rpc.Service`)
    drops : where invalid requests are counted
    robot_state : the state of a robot's session, None when it has none
    on_stale_owner : called when an RPC finds that another service holds its session now
    store_where : the store, as named in the log
    stop : set when the service stops
    """

    def __init__(
        self,
        zsession,
        service_id: str,
        service: Service,
        drops: Drops,
        *,
        robot_state: Callable[[str], dict | None],
        on_stale_owner: Callable[[], None],
        store_where: str,
        stop: threading.Event,
    ):
        self._zsession = zsession
        self._service_id = service_id
        self._service = service
        self._drops = drops
        self._robot_state = robot_state
        self._on_stale_owner = on_stale_owner
        self._store_where = store_where
        self._stop = stop
        self._pool = ThreadPoolExecutor(max_workers=QUERY_WORKERS, thread_name_prefix="rpc")
        self._session_rpcs: queue.Queue = queue.Queue()
        self._session_keys: dict[str, object] = {}  # session id -> its RPC queryable
        self._queryables: list = []
        self._threads: list[threading.Thread] = []

    def start(self) -> None:
        """Declare the service's queryables and start answering (the session keys too)."""
        import zenoh

        z = self._zsession
        rpc_q = z.declare_queryable(keys.service_rpc(self._service_id), zenoh.handlers.FifoChannel(CHANNEL_SIZE))
        session_q = z.declare_queryable(keys.ALL_SESSIONS, zenoh.handlers.FifoChannel(CHANNEL_SIZE))
        self._queryables += [rpc_q, session_q]
        for name, queries, handler in (
            ("rpc", rpc_q, self._handle_rpc),
            ("session-rpc", self._session_rpcs, self._handle_rpc),
            ("session-q", session_q, self._handle_session_query),
        ):
            t = threading.Thread(target=self._serve, args=(queries, handler), name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Undeclare every queryable and stop the workers (queries under way are not waited for)."""
        undeclare(*self._queryables, *self._session_keys.values())
        self._session_keys.clear()
        self._session_rpcs.put(None)
        for t in self._threads:
            t.join(timeout=2.0)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def open_session(self, session_id: str) -> None:
        """Answer ``coach/session/<session_id>/rpc`` like the service's own RPC key."""
        self.close_session(session_id)  # declared once per session
        self._session_keys[session_id] = self._zsession.declare_queryable(
            keys.session_rpc(session_id), self._session_rpcs.put
        )

    def close_session(self, session_id: str) -> None:
        """Stop answering on ``coach/session/<session_id>/rpc``."""
        undeclare(self._session_keys.pop(session_id, None))

    # ------------------------------------------------------------------ workers
    def _serve(self, queries, handler: Callable) -> None:
        """Hand each query of ``queries`` (a zenoh FIFO channel, or the queue of the session
        RPC keys) to the worker pool, until it closes."""
        receive = queries.get if isinstance(queries, queue.Queue) else queries.recv
        while not self._stop.is_set():
            try:
                query = receive()
            except Exception:
                return  # channel closed
            if query is None:
                return
            self._pool.submit(self._answer, query, handler)

    @staticmethod
    def _answer(query, handler: Callable) -> None:
        try:
            with query:
                try:
                    payload = handler(query)
                except Exception as exc:  # handler bug: still answer
                    log.exception("query handler failed")
                    payload = encode(RpcReply(ok=False, status=500, error=f"internal error: {type(exc).__name__}"))
                query.reply(query.key_expr, payload)
        except Exception as exc:
            log.debug("reply failed: %s", exc)

    def _handle_session_query(self, query) -> bytes:
        rid = keys.robot_id_of(str(query.key_expr))
        state = self._robot_state(rid) if rid else None
        if state is None:
            return encode(RpcReply(ok=False, status=404, error=f"no session for robot {rid}"))
        return encode(RpcReply(ok=True, status=200, result=state))

    def _handle_rpc(self, query) -> bytes:
        try:
            data = payload_bytes(query)
            if data is None:
                raise ProtocolError("empty RPC request", 400)
            req = decode(RpcRequest, data)
        except ProtocolError as exc:
            self._drops.count("rpc_invalid")
            self._drops.log(f"dropped an RPC request: {exc}")
            return encode(RpcReply(ok=False, status=400, error=str(exc)))
        return self.call(req.op, req.args, req.token)

    def call(self, op: str, args: dict, token: str | None = None) -> bytes:
        """Carry out one RPC; returns the encoded ``RpcReply``."""
        try:
            status, result = rpc.dispatch(self._service, op, args or {}, token)
            reply = RpcReply(ok=True, status=status, result=result)
        except ProtocolError as exc:  # every refusal: its status is the reply's
            reply = RpcReply(ok=False, status=exc.status, error=str(exc))
        except StaleOwner as exc:  # another service holds the session now: this one gives it up
            self._on_stale_owner()
            reply = RpcReply(ok=False, status=409, error=f"{exc}; nothing was changed, ask again")
        except Exception as exc:
            reply = self._failed(op, exc)
        try:
            return encode(reply)
        except Exception as exc:  # e.g. a NaN in a result: never expected
            log.exception("rpc %s: reply not encodable", op)
            return encode(RpcReply(ok=False, status=500, error=f"reply of {op} not encodable: {exc}"))

    def _failed(self, op: str, exc: Exception) -> RpcReply:
        """The reply of an RPC that failed other than by a refusal."""
        if is_unreachable(exc):  # nothing of it was stored; running sessions go on
            log.error("rpc %s: the store %s cannot be used: %s", op, self._store_where, exc)
            return RpcReply(
                ok=False,
                status=503,
                error=f"the store cannot be used now ({str(exc).splitlines()[0][:200]}): {op} was not stored; "
                "coaching goes on with the last behaviour, try again when the store is back",
            )
        log.exception("rpc %s failed", op)
        return RpcReply(ok=False, status=500, error=f"internal error in {op}: {type(exc).__name__}: {exc}")
