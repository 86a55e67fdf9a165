"""Per-session fan-out of the WebSocket doors: telemetry, state, gestures, back-pressure.

* ``TelemetryHub``: one zenoh subscriber per session while it has sockets (not one per
  socket) and one shared session-state poll per session. Each telemetry sample becomes one
  frame string, built once on the zenoh thread, and that same string is queued for every
  socket of the session.
* ``Outbox``: what one socket still has to send. Telemetry is a bounded ring: a socket that
  cannot keep up drops *its own* oldest telemetry frames, counted and reported in its next
  state frame (``telemetry_dropped``); the shared poll never waits for it. Answers (errors,
  gesture acks) are a bounded FIFO whose only producers are the socket's own receiver and
  gesture forwarder: when it is full they wait, which slows only that socket's client.
* ``GestureForwarder``: at most one gesture RPC in flight per coach socket; gestures arriving
  meanwhile are batched into the next RPC (``op: "gestures"``, at most ``MAX_GESTURES``; the
  service counts all and applies the last). When more arrive than one batch holds, the oldest
  waiting ones are dropped (superseded: the service would only apply the newest) and said so
  in the next ack. Every gesture is answered: an ack ``{"type": "gestures", "accepted": n,
  "dropped": m, "seq": s}`` or an error frame with ``"refused": n``, and counted.

Everything here runs on the event loop thread, except the zenoh callback, which only builds
the frame and hands it over with ``loop.call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections import Counter, deque

from server.api.gateway import http_status
from server.wire import keys
from server.wire.protocol import MAX_GESTURES

log = logging.getLogger(__name__)

#: Telemetry frames a socket may have waiting (~1 s at 50 Hz); older ones are dropped.
TELEMETRY_QUEUE = 50
#: Answers a socket may have waiting before its own receiver waits for the client.
CONTROL_QUEUE = 256
#: Period of the shared session-state poll, seconds.
STATE_PERIOD_S = 1.0

_CLOSE = object()  # control item: send nothing more, close the socket


def error_frame(status: int, detail: str, **extra) -> str:
    return json.dumps({"type": "error", "status": int(status), "detail": detail, **extra}, separators=(",", ":"))


class ApiCounters:
    """The API's own counters (event loop thread only), exported on ``/metrics``."""

    def __init__(self):
        self.requests: Counter = Counter()  # (method, route, status)
        self.sockets_open: Counter = Counter()  # role
        self.sockets_opened: Counter = Counter()  # role
        self.telemetry_sent = 0
        self.telemetry_dropped = 0
        self.gestures: Counter = Counter()  # (door, outcome): forwarded / refused / dropped
        self.gesture_rpcs: Counter = Counter()  # door: gesture RPCs sent (batches)


class Outbox:
    """The frames one socket still has to send (see the module docstring)."""

    def __init__(
        self,
        role: str,
        counters: ApiCounters,
        *,
        telemetry_limit: int = TELEMETRY_QUEUE,
        control_limit: int = CONTROL_QUEUE,
    ):
        self.role = role
        self.counters = counters
        self.telemetry: deque[str] = deque()
        self.telemetry_limit = telemetry_limit
        self.control: deque = deque()
        self.control_limit = control_limit
        self.status: tuple[str, str] | None = None  # latest ("state", session JSON) or ("error", frame)
        self.dropped = 0  # telemetry frames dropped since the last state frame
        self.dropped_total = 0
        self.closed = False
        self._wake = asyncio.Event()
        self._space = asyncio.Event()
        self._space.set()

    # -- producers ---------------------------------------------------------------------------
    def telemetry_frame(self, frame: str) -> None:
        if len(self.telemetry) >= self.telemetry_limit:
            self.telemetry.popleft()
            self.dropped += 1
            self.dropped_total += 1
            self.counters.telemetry_dropped += 1
        self.telemetry.append(frame)
        self._wake.set()

    def session_state(self, session_json: str) -> None:
        """The latest session state (replaces one not sent yet)."""
        self.status = ("state", session_json)
        self._wake.set()

    def status_error(self, frame: str) -> None:
        """The latest poll error (replaces a state not sent yet)."""
        self.status = ("error", frame)
        self._wake.set()

    async def answer(self, frame: str) -> None:
        """Queue an answer; waits while this socket has ``control_limit`` answers unsent."""
        while len(self.control) >= self.control_limit and not self.closed:
            self._space.clear()
            await self._space.wait()
        if not self.closed:
            self.control.append(frame)
            self._wake.set()

    def finish(self, frame: str | None = None) -> None:
        """Send ``frame`` (if any) after the answers already queued, then close."""
        if frame is not None:
            self.control.append(frame)
        self.control.append(_CLOSE)
        self._wake.set()

    def close(self) -> None:
        self.closed = True
        self._space.set()

    # -- the socket's sender -----------------------------------------------------------------
    def _state_frame(self, session_json: str) -> str:
        n, self.dropped = self.dropped, 0
        return (
            f'{{"type":"state","role":"{self.role}","telemetry_dropped":{n},'
            f'"telemetry_dropped_total":{self.dropped_total},"session":{session_json}}}'
        )

    async def next(self):
        """The next frame to send (answers first, then the status, then telemetry); ``None``
        when the socket is to be closed."""
        while True:
            if self.control:
                item = self.control.popleft()
                self._space.set()
                return None if item is _CLOSE else item
            if self.status is not None:
                kind, value = self.status
                self.status = None
                return self._state_frame(value) if kind == "state" else value
            if self.telemetry:
                self.counters.telemetry_sent += 1
                return self.telemetry.popleft()
            self._wake.clear()
            await self._wake.wait()


class SessionChannel:
    """The sockets of one session, its telemetry subscriber and its state poll."""

    def __init__(self, hub: "TelemetryHub", sid: str, robot_id: str):
        self.hub = hub
        self.sid = sid
        self.robot_id = robot_id
        self.outboxes: set[Outbox] = set()
        self.subscriber = None
        self.poll_task: asyncio.Task | None = None
        self.samples = 0

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        fan_out = self.fan_out

        def on_sample(sample) -> None:  # zenoh thread: build the frame once, hand it over
            try:
                raw = sample.payload.to_bytes()
                if len(raw) < 3 or raw[:1] != b"{":
                    return
                frame = '{"type":"telemetry",' + raw[1:].decode("utf-8")
                loop.call_soon_threadsafe(fan_out, frame)
            except Exception:  # a closed loop or a payload that is not UTF-8: nothing to send
                return

        self.subscriber = self.hub.zsession.declare_subscriber(
            keys.robot_telemetry(self.robot_id), self.hub.callback(on_sample)
        )
        self.poll_task = asyncio.create_task(self._poll(), name=f"state-poll-{self.sid}")

    def fan_out(self, frame: str) -> None:  # event loop
        self.samples += 1
        for box in self.outboxes:
            box.telemetry_frame(frame)

    async def _poll(self) -> None:
        gw = self.hub.gateway
        while self.outboxes:
            await asyncio.sleep(self.hub.state_period)
            r = await gw.call("session.get", {"session_id": self.sid}, timeout=2.0)
            if r.ok:
                try:
                    text = json.dumps(r.result, allow_nan=False, separators=(",", ":"))
                except ValueError:
                    continue
                for box in self.outboxes:
                    box.session_state(text)
            elif r.status == 404:  # the session is gone: tell every socket, then close them
                frame = error_frame(404, r.error or f"unknown session {self.sid}")
                for box in list(self.outboxes):
                    box.finish(frame)
                return
            else:
                frame = error_frame(http_status(r.status), r.error or "error")
                for box in self.outboxes:
                    box.status_error(frame)

    def stop(self) -> None:
        if self.poll_task is not None:
            self.poll_task.cancel()
        if self.subscriber is not None:
            try:
                self.subscriber.undeclare()
            except Exception:
                pass
            self.subscriber = None


class TelemetryHub:
    """Session id -> ``SessionChannel`` while the session has sockets."""

    def __init__(
        self, zsession, gateway, counters: ApiCounters, *, state_period: float = STATE_PERIOD_S, callback=None
    ):
        from server.api.gateway import _callback

        self.zsession = zsession
        self.gateway = gateway
        self.counters = counters
        self.state_period = state_period
        self.channels: dict[str, SessionChannel] = {}
        self._make_callback = callback or _callback

    def callback(self, on_sample):
        return self._make_callback(on_sample, None)

    def join(self, sid: str, robot_id: str, box: Outbox) -> SessionChannel:
        """Add a socket's outbox to its session's channel (opened on the first socket)."""
        channel = self.channels.get(sid)
        if channel is None or channel.robot_id != robot_id:
            if channel is not None:
                channel.stop()
            channel = SessionChannel(self, sid, robot_id)
            channel.outboxes.add(box)
            try:
                channel.start()
            except Exception:
                channel.stop()
                raise
            self.channels[sid] = channel
        else:
            channel.outboxes.add(box)
        return channel

    def leave(self, sid: str, box: Outbox) -> None:
        """Remove a socket; the last one closes the session's subscriber and poll."""
        channel = self.channels.get(sid)
        if channel is None:
            return
        channel.outboxes.discard(box)
        if not channel.outboxes:
            channel.stop()
            del self.channels[sid]

    def close(self) -> None:
        for channel in list(self.channels.values()):
            channel.stop()
        self.channels.clear()


class GestureForwarder:
    """One coach socket's gestures to the service: one RPC in flight, batched, all answered."""

    def __init__(self, gateway, sid: str, token: str, box: Outbox, counters: ApiCounters):
        self.gateway = gateway
        self.sid = sid
        self.token = token
        self.box = box
        self.counters = counters
        self.pending: deque[tuple[dict, int | None]] = deque()
        self.dropped = 0  # superseded since the last answer
        self._wake = asyncio.Event()
        self._closing = False
        self._holding = False  # the last gesture offered holds the field (not a release)

    def offer(self, gesture: dict, seq: int | None) -> None:
        """Queue one validated gesture for the next RPC (never waits)."""
        if len(self.pending) >= MAX_GESTURES:
            self.pending.popleft()
            self.dropped += 1
            self.counters.gestures["ws", "dropped"] += 1
        self.pending.append((gesture, seq))
        self._holding = gesture.get("kind") != "release"
        self._wake.set()

    def close(self) -> None:
        """Forward what is waiting, then stop (the socket is gone: answers go nowhere). If the
        socket's last gesture still holds the field, a release follows it: a coach who has gone
        does not keep pushing for the rest of a lease."""
        self._closing = True
        self._wake.set()

    async def run(self) -> None:
        while True:
            if not self.pending:
                if self._closing:
                    if self._holding:  # the API's own release: counted apart from the client's
                        r = await self.gateway.gestures(self.sid, self.token, [{"v": 1, "kind": "release"}], "ws")
                        if r.ok:
                            self.counters.gestures["ws", "released_at_close"] += 1
                        else:  # the service said no (session gone): nothing holds a field there
                            log.warning("session %s: release after the socket closed refused: %s", self.sid, r.error)
                    return
                self._wake.clear()
                await self._wake.wait()
                continue
            batch = list(self.pending)
            self.pending.clear()
            dropped, self.dropped = self.dropped, 0
            await self._forward(batch, dropped)

    async def _forward(self, batch: list[tuple[dict, int | None]], dropped: int) -> None:
        seqs = [s for _, s in batch if s is not None]
        seq = seqs[-1] if seqs else None
        self.counters.gesture_rpcs["ws"] += 1
        r = await self.gateway.gestures(self.sid, self.token, [g for g, _ in batch], "ws")
        if r.ok:
            accepted = r.result.get("accepted", len(batch)) if isinstance(r.result, dict) else len(batch)
            self.counters.gestures["ws", "forwarded"] += accepted
            frame = json.dumps(
                {"type": "gestures", "accepted": accepted, "dropped": dropped, "seq": seq}, separators=(",", ":")
            )
        else:
            self.counters.gestures["ws", "refused"] += len(batch)
            frame = error_frame(
                http_status(r.status),
                r.error or "error",
                refused=len(batch),
                dropped=dropped,
                seq=seq,
                first_seq=seqs[0] if seqs else None,
            )
        await self.box.answer(frame)
