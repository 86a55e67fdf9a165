"""A session's gestures: the inbox the doors fill, and the gesture that acts (its lease).

Zenoh, REST and WebSocket gestures are validated and converted once, when they arrive
(:meth:`GestureInbox.batch`), and queued as one :class:`QueuedGestures` per accepted batch
(:meth:`GestureInbox.put`); the scheduler's next tick takes the queue and applies the last
gesture (``SessionRuntime._apply_inbox``), which then holds for its lease (``lease_ms``, else
the session's gesture timeout) unless another one renews it. The scheduler reads and writes the
fields directly (no method call per tick); the methods are for the doors and the readers.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from server.coaching.gestures import GestureError, Hand, interpret_skeleton, point_gesture, to_task_space
from server.coaching.gestures import SkeletonGesture as EngineSkeleton
from server.wire.protocol import PointGesture, ProtocolError, SkeletonGesture
from server.wire.protocol import check_task_vector

#: Longest gesture inbox per session, in accepted batches (the oldest are dropped and counted).
INBOX_LIMIT = 4096
#: Window of the received gesture rate, seconds.
GESTURE_RATE_WINDOW_S = 1.0


@dataclass(slots=True)
class QueuedGestures:
    """One accepted batch of gestures, converted when it arrived; only its last acts.

    ``pg`` is the task-space point gesture (None for a release), ``hands`` counts every
    gesture of the batch by ``source:hand`` (for the step log), ``n`` how many it held.
    """

    pg: object | None
    hand: str | None
    o: list | None
    d: list | None
    seq: int | None
    received: float
    source: str
    n: int
    hands: Counter
    lease: float  # seconds the last gesture holds unrenewed (its lease_ms, else gesture_timeout)


class GestureInbox:
    """The queued gesture batches of one session and the gesture in force.

    Parameters
    ----------
    task_dim : int
        The robot's task space (2 or 3).
    timeout : float
        The lease of a gesture that asks for none (seconds): older, it switches the field off
        (stale-gesture watchdog).
    parameters : GestureParameters
        How a skeleton is interpreted.
    calibration : Calibration, optional
        The coach's calibration (replaced by ``Session.set_calibration``).

    Under the engine lock: ``queue`` (the accepted batches), ``times`` (receipt times, for the
    rate), and the gesture in force: ``active``, ``since`` (its receipt, monotonic), ``lease``,
    ``hand``, ``o`` and ``d`` (task-space origin and direction, lists), ``seq`` (the last
    gesture sequence number seen, carried by every command); ``pending``: the receipt time of the
    gesture whose first command is not published yet, ``latencies``: the seconds from a gesture's
    receipt to the publication of the first command that reflects it (the service's own share of
    the latency), the latest 10000.
    """

    __slots__ = (
        "task_dim",
        "timeout",
        "parameters",
        "calibration",
        "queue",
        "times",
        "active",
        "since",
        "lease",
        "hand",
        "o",
        "d",
        "seq",
        "pending",
        "latencies",
    )

    def __init__(self, task_dim: int, timeout: float, parameters, calibration=None) -> None:
        self.task_dim = int(task_dim)
        self.timeout = float(timeout)
        self.parameters = parameters
        self.calibration = calibration
        self.queue: deque[QueuedGestures] = deque(maxlen=INBOX_LIMIT)
        self.times: deque = deque(maxlen=4096)
        self.active = False
        self.since = 0.0
        self.lease = self.timeout
        self.hand: str | None = None
        self.o: list[float] | None = None
        self.d: list[float] | None = None
        self.seq: int | None = None
        self.pending: float | None = None
        self.latencies: deque = deque(maxlen=10000)

    # ------------------------------------------------------------------ the doors
    def convert(self, g, last_x):
        """The task-space point gesture of ``g`` and its hand, ``(None, None)`` for a release.

        Raises ``ProtocolError`` when ``g`` cannot be applied to this robot (dimensions, not
        interpretable). A skeleton is interpreted at the end-effector position ``last_x``.
        """
        try:
            if isinstance(g, PointGesture):
                check_task_vector("o and d", g.o, self.task_dim)
                return to_task_space(point_gesture(g.o, g.d), self.task_dim), "point"
            if isinstance(g, SkeletonGesture):
                skeleton = EngineSkeleton(
                    left=None if g.left is None else Hand(g.left.wrist, g.left.elbow),
                    right=None if g.right is None else Hand(g.right.wrist, g.right.elbow),
                )
                ig = interpret_skeleton(skeleton, last_x, self.parameters, self.calibration)
                return to_task_space(ig, self.task_dim), ig.active_hand
        except GestureError as exc:
            raise ProtocolError(str(exc)) from None
        return None, None  # ReleaseGesture

    def batch(self, gestures: list, source: str, last_x) -> QueuedGestures:
        """Every gesture of a batch validated and converted, received now (monotonic); refused
        (``ProtocolError`` naming the first invalid one) as a whole."""
        last, seq, hands = None, None, Counter()
        for i, g in enumerate(gestures):
            try:
                pg, hand = self.convert(g, last_x)
            except ProtocolError as exc:
                raise ProtocolError(f"gesture {i}: {exc}" if len(gestures) > 1 else str(exc)) from None
            if hand is not None:
                hands[f"{source}:{hand}"] += 1
            if g.seq is not None:
                seq = int(g.seq)
            last = (pg, hand)
        pg, hand = last
        lease_ms = getattr(gestures[-1], "lease_ms", None)  # the last acts (a release has none)
        return QueuedGestures(
            pg=pg,
            hand=hand,
            o=None if pg is None else [float(v) for v in pg.origin],
            d=None if pg is None else [float(v) for v in pg.direction],
            seq=seq,
            received=time.monotonic(),
            source=source,
            n=len(gestures),
            hands=hands,
            lease=self.timeout if lease_ms is None else lease_ms / 1000.0,
        )

    def put(self, item: QueuedGestures, drops: Counter) -> None:
        """Under the lock: queue ``item``; when the inbox is full its oldest batch makes room
        (counted in ``drops``)."""
        queue = self.queue
        if len(queue) == queue.maxlen:
            old = queue[0]
            drops[f"{old.source}_gesture_overflow"] += old.n
        queue.append(item)
        self.times.extend((item.received,) * item.n)  # the rate counts gestures, not batches

    # ------------------------------------------------------------------ the readers
    def rate(self, now: float) -> float:
        """Gestures received per second over the last ``GESTURE_RATE_WINDOW_S``."""
        n = 0
        for t in reversed(self.times):
            if now - t > GESTURE_RATE_WINDOW_S:
                break
            n += 1
        return n / GESTURE_RATE_WINDOW_S

    def latency_ms(self) -> dict[str, float]:
        """Percentiles of the service's share of the gesture-to-command latency, ms."""
        lat = np.fromiter(self.latencies, dtype=float)
        if lat.size == 0:
            return {}
        p50, p99 = np.percentile(lat, [50, 99])
        return {"p50": 1e3 * p50, "p99": 1e3 * p99, "max": 1e3 * lat.max(), "n": float(lat.size)}
