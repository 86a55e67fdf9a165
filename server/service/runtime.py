"""The real-time part of one session: gestures in, robot state in, command and telemetry out.

A :class:`SessionRuntime` is stepped by the service's single scheduler thread
(:mod:`server.service.scheduler`) in two halves around the batched engine step:

- :meth:`prepare` (under the engine lock): take the gesture inbox (only the latest gesture
  acts; all are counted), switch a gesture off whose lease ran out (stale), and say what this
  tick does: nothing (robot waiting or gone), a reset (the first command is exactly the
  robot's last state) or an engine tick (the batch row's flags set). Until it commands, it
  takes the robot's states here (:meth:`take_states`; decoded only when one is needed, to
  start or restart commanding);
- :meth:`finish` (under the lock): count what the engine did, encode the command (and the
  telemetry every ``TELEMETRY_DECIMATION``-th command) for publication after the lock;
- :meth:`take_states` of a commanding session: after the puts (its engine tick commands the
  DMP's output and does not read the state).

One gesture path: Zenoh, REST and WebSocket gestures all go through :meth:`submit_gestures`,
validated and converted once, queued as one batch; the next tick applies the batch's last.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
import orjson
from pydantic_core import to_json

from server.coaching.limiter import hit_counts
from server.coaching.gestures import GestureError, Hand, interpret_skeleton, point_gesture, to_task_space
from server.coaching.gestures import SkeletonGesture as EngineSkeleton
from server.wire.fabric import source_zid
from server.wire.protocol import (
    MAX_PAYLOAD_BYTES,
    PointGesture,
    ProtocolError,
    RobotStatus,
    SkeletonGesture,
    StatePayload,
)
from server.wire.protocol import check_task_vector, decode, decode_gesture

log = logging.getLogger(__name__)

#: Longest gesture inbox per session, in accepted batches (the oldest are dropped and counted).
INBOX_LIMIT = 4096
#: One telemetry sample per this many commands (50 Hz at 500 Hz).
TELEMETRY_DECIMATION = 10
#: Telemetry while no command goes out (robot waiting or gone): every this many ticks (20 Hz).
IDLE_TELEMETRY_TICKS = 25
#: States a session's subscriber keeps between two ticks (zenoh RingChannel: the oldest go first).
STATE_RING = 16
#: Window of the received gesture rate, seconds.
GESTURE_RATE_WINDOW_S = 1.0

IDLE, RESET, TICK = 0, 1, 2


def _finite_list(a) -> list[float]:
    return [float(v) if math.isfinite(v) else 0.0 for v in np.asarray(a, dtype=float).ravel()]


def _state_problem(data: bytes, n_joints: int) -> str | None:
    """Why a state payload is unusable (a drop reason), None when its q and qd look right."""
    if len(data) > MAX_PAYLOAD_BYTES:
        return "state_invalid"
    try:
        msg = orjson.loads(data)  # refuses NaN / Infinity literals and non-UTF-8 (ValueError)
        q, qd = msg["q"], msg["qd"]
        if len(q) != n_joints or len(qd) != n_joints:
            return "state_dimension"
        if not math.isfinite(math.fsum(q) + math.fsum(qd)):  # NaN, inf; a string raises TypeError
            return "state_invalid"
    except (ValueError, TypeError, KeyError, UnicodeDecodeError):
        return "state_invalid"
    return None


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


class SessionRuntime:
    """Gesture, robot link and publication state of one session (see the module docstring).

    Parameters
    ----------
    session_id, robot_id : str
    robot : server.models.robots.Robot
        The scheduler thread's own instance (Pinocchio data not shared with other threads).
    loop : CoachingLoop
        The engine (its arrays are rows of the scheduler's batch while it runs).
    steps : StepMachine
        Coaching status, pattern and behaviour version (read for the telemetry).
    lock : threading.RLock
        The engine lock (held by the scheduler during a tick).
    gesture_timeout : float
        A gesture older than this (seconds) switches the field off (stale-gesture watchdog),
        unless it asked for another lease (``lease_ms``, up to 1 s).
    """

    def __init__(
        self,
        session_id: str,
        robot_id: str,
        robot,
        loop,
        steps,
        lock,
        *,
        gesture_timeout: float,
        gesture_parameters,
        calibration=None,
    ) -> None:
        self.session_id = session_id
        self.robot_id = robot_id
        self.robot = robot
        self.loop = loop
        self.steps = steps
        self.lock = lock
        self.gesture_timeout = float(gesture_timeout)
        self.gesture_parameters = gesture_parameters
        self.calibration = calibration
        self.n_joints, self.task_dim = robot.n_joints, robot.task_dim
        # The robot's own joints (its states and commands): the engine moves those at ``_active``,
        # the others are held at ``_hold`` (robot.with_active_joints); None: every joint moves.
        self.n_robot_joints = len(robot.parent_joint_names)
        narrowed = self.n_robot_joints != robot.n_joints
        self._active = [int(i) for i in robot.active_indices] if narrowed else None
        self._hold = [float(v) for v in robot.q_hold] if narrowed else None
        self.t_start = time.monotonic()

        self.inbox: deque[QueuedGestures] = deque(maxlen=INBOX_LIMIT)
        self.drops: Counter = Counter()
        #: every counter an operator sees (session state, /metrics)
        self.counters: Counter = Counter()
        self.gesture_times: deque = deque(maxlen=4096)  # receipt times (monotonic), for the rate

        # robot link
        self.robot_status = RobotStatus.WAITING
        self.state_sub = None  # zenoh subscriber with a RingChannel(STATE_RING) handler (set by the host)
        #: zenoh id of the session that answered the robot's info query: only its states count
        self.robot_zid: str | None = None
        self.cmd_source = None  # zenoh.SourceInfo put with every command (set by the host)
        self.latest_state_bytes: bytes | None = None
        self.state_count = 0
        self.state_count_at_wait = 0
        self.need_reset = True
        self.commanding = False
        #: this service's fencing number for the session, carried by every command (docs/fleet.md)
        self.fence = 0

        # gesture
        self.gesture_active = False
        self.gesture_time = 0.0
        self.gesture_lease = self.gesture_timeout  # of the active gesture (its ``lease_ms``)
        self.gesture_seq: int | None = None
        self.active_hand: str | None = None
        self.gesture_o: list[float] | None = None
        self.gesture_d: list[float] | None = None
        #: seconds from a gesture's receipt to the publication of the first command that
        #: reflects it (the service's own share of the latency), the latest 10000
        self.gesture_latencies: deque = deque(maxlen=10000)
        self.pending_latency: float | None = None

        # output
        self.ticks = 0
        self.late_ticks = 0
        self.cmd_seq = 0
        self._last_q = [float(v) for v in loop.dmp.y]  # the last command's q (a list, replaced)
        #: end-effector position (3,), replaced (never changed in place) by the scheduler
        self.last_x = np.asarray(robot.ee_position(self.last_q), dtype=float)
        self.cmd_pub = None
        self.tel_pub = None
        self.recorder = None
        # set by the session and the scheduler
        self.limits = None  # JointLimits of the robot model
        self.weight_bounds = None  # (w_lo, w_hi), (k,) each
        self.limiter_row = None  # (ModelGroup, row) while the scheduler steps this session

    @property
    def last_q(self) -> np.ndarray:
        """The joint positions last commanded (the DMP's start before the first command)."""
        return np.array(self._last_q, dtype=float)

    # ------------------------------------------------------------------ gestures (one path)
    def convert_gesture(self, g):
        """The task-space point gesture of ``g`` and its hand, ``(None, None)`` for a release.

        Raises ``ProtocolError`` when ``g`` cannot be applied to this robot (dimensions, not
        interpretable). A skeleton is interpreted at the latest end-effector position.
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
                ig = interpret_skeleton(skeleton, self.last_x, self.gesture_parameters, self.calibration)
                return to_task_space(ig, self.task_dim), ig.active_hand
        except GestureError as exc:
            raise ProtocolError(str(exc)) from None
        return None, None  # ReleaseGesture

    def submit_gestures(self, gestures: list, source: str) -> int:
        """Validate and convert every gesture, then queue them as one batch (none if one is
        invalid: the whole batch is refused and counted). The next tick applies the last."""
        last, seq, hands = None, None, Counter()
        for i, g in enumerate(gestures):
            try:
                pg, hand = self.convert_gesture(g)
            except ProtocolError as exc:
                with self.lock:
                    self.drops[f"{source}_gesture_invalid"] += len(gestures)
                raise ProtocolError(f"gesture {i}: {exc}" if len(gestures) > 1 else str(exc)) from None
            if hand is not None:
                hands[f"{source}:{hand}"] += 1
            if g.seq is not None:
                seq = int(g.seq)
            last = (pg, hand)
        pg, hand = last
        lease_ms = getattr(gestures[-1], "lease_ms", None)  # the last acts (a release has none)
        lease = self.gesture_timeout if lease_ms is None else lease_ms / 1000.0
        now = time.monotonic()
        item = QueuedGestures(
            pg=pg,
            hand=hand,
            o=None if pg is None else [float(v) for v in pg.origin],
            d=None if pg is None else [float(v) for v in pg.direction],
            seq=seq,
            received=now,
            source=source,
            n=len(gestures),
            hands=hands,
            lease=lease,
        )
        with self.lock:
            if len(self.inbox) == self.inbox.maxlen:  # the oldest batch makes room (dropped)
                old = self.inbox[0]
                self.drops[f"{old.source}_gesture_overflow"] += old.n
            self.inbox.append(item)
            self.counters["gestures"] += len(gestures)
            self.counters[f"gestures_{source}"] += len(gestures)
            self.gesture_times.extend((now,) * len(gestures))  # the rate counts gestures, not batches
        if self.recorder is not None:
            for g in gestures:
                self.recorder.gesture(time.time(), g.model_dump(mode="json"), source)
        return len(gestures)

    def on_zenoh_gesture(self, data: bytes | None) -> None:
        """Zenoh thread: parse, validate and queue one gesture, or count the drop."""
        try:
            if data is None:
                raise ProtocolError("empty payload")
            gesture = decode_gesture(data)
        except ProtocolError as exc:
            with self.lock:
                self.drops["zenoh_gesture_invalid"] += 1
            raise ProtocolError(f"session {self.session_id}: dropped a zenoh gesture: {exc}") from None
        try:
            self.submit_gestures([gesture], "zenoh")  # counts its own refusals
        except ProtocolError as exc:
            raise ProtocolError(f"session {self.session_id}: dropped a zenoh gesture: {exc}") from None

    def gesture_rate(self, now: float | None = None) -> float:
        """Gestures received per second over the last ``GESTURE_RATE_WINDOW_S``."""
        now = time.monotonic() if now is None else now
        times = self.gesture_times
        n = 0
        for t in reversed(times):
            if now - t > GESTURE_RATE_WINDOW_S:
                break
            n += 1
        return n / GESTURE_RATE_WINDOW_S

    def gesture_latency_ms(self) -> dict[str, float]:
        """Percentiles of the service's share of the gesture-to-command latency, ms."""
        lat = np.fromiter(self.gesture_latencies, dtype=float)
        if lat.size == 0:
            return {}
        p50, p99 = np.percentile(lat, [50, 99])
        return {"p50": 1e3 * p50, "p99": 1e3 * p99, "max": 1e3 * lat.max(), "n": float(lat.size)}

    def _apply_inbox(self) -> None:
        """Under the lock: take every queued batch, apply only the last gesture."""
        inbox, last, n = self.inbox, None, 0
        coaching = self.steps.coaching != "off"
        while inbox:
            item = inbox.popleft()
            n += item.n
            if coaching and item.hands:
                self.steps.step_log.update(item.hands)
            if item.seq is not None:
                self.gesture_seq = item.seq
            last = item
        if last is None:
            return
        self.counters["gestures_applied"] += n
        self.pending_latency = last.received
        self.loop.set_gesture(last.pg)
        if last.pg is None:
            self.gesture_active = False
            self.active_hand = None
            self.gesture_o = self.gesture_d = None
        else:
            self.gesture_active = True
            self.gesture_time = last.received
            self.gesture_lease = last.lease
            self.active_hand, self.gesture_o, self.gesture_d = last.hand, last.o, last.d

    # ------------------------------------------------------------------ robot link
    def robot_alive_at_start(self, alive: bool) -> None:
        """Before the first tick: the robot's liveliness token is seen (``WAITING`` for its
        state) or not (``GONE`` until the token comes)."""
        with self.lock:
            self.robot_status = RobotStatus.WAITING if alive else RobotStatus.GONE

    def robot_alive(self, alive: bool) -> None:
        """The robot's liveliness token appeared (again) or went away."""
        with self.lock:
            if alive:
                if self.robot_status == RobotStatus.GONE:
                    log.info("session %s: robot %s is back, waiting for its state", self.session_id, self.robot_id)
                    self.robot_status = RobotStatus.WAITING
                    self.state_count_at_wait = self.state_count
                    self.need_reset = True
            else:
                if self.robot_status != RobotStatus.GONE:
                    log.info("session %s: robot %s is gone, commands stopped", self.session_id, self.robot_id)
                self.robot_status = RobotStatus.GONE
                self.commanding = False
                self.need_reset = True

    def take_states(self) -> None:
        """Under the lock: the robot's states that arrived since the last call (at most
        ``STATE_RING`` kept by zenoh). Every sample gets a cheap check (JSON object, ``q`` and
        ``qd`` of ``n_joints`` finite numbers, from the robot's own session); one that fails is
        dropped and counted. The newest valid one is kept; its full schema is checked when it is
        used (:meth:`_decoded_state`, to start commanding).

        A session that is commanding does not use them in its tick: the scheduler calls this
        after the commands are out (in the slack of the tick); the others in :meth:`prepare`.
        """
        sub = self.state_sub
        if sub is None:
            return
        sample = sub.try_recv()
        if sample is None:
            return
        recorder, n_joints, drops = self.recorder, self.n_robot_joints, self.drops
        wall = time.time()  # one log time for the states taken together
        while sample is not None:
            data = sample.payload.to_bytes()
            reason = _state_problem(data, n_joints)
            if reason is not None:
                drops[reason] += 1
            elif source_zid(sample) != self.robot_zid:  # not from the session that answered the robot's info
                if self.robot_zid is None:
                    self.counters["states_before_info"] += 1  # the robot's info is still being asked for
                else:
                    drops["state_source"] += 1
            else:
                self.latest_state_bytes = data
                self.state_count += 1
                if recorder is not None:
                    recorder.state(wall, data)
            sample = sub.try_recv()

    def _decoded_state(self) -> StatePayload | None:
        """The latest state, decoded and checked (None, counted, when it is unusable)."""
        data = self.latest_state_bytes
        if data is None:
            return None
        try:
            state = decode(StatePayload, data)
        except ProtocolError:
            self.drops["state_invalid"] += 1
            self.latest_state_bytes = None
            return None
        if len(state.q) != self.n_robot_joints or len(state.qd) != self.n_robot_joints:
            self.drops["state_dimension"] += 1
            self.latest_state_bytes = None
            return None
        return state

    def limiter_hits(self) -> dict[str, list[int]]:
        """Under the lock: limit hits per kind (position ... nonfinite, weight) and joint."""
        if self.limiter_row is None:
            return {}
        group, s = self.limiter_row
        hits = hit_counts(group.limiter.hits[s])
        hits["weight"] = [int(c) for c in group.weight_hits[s]]
        return hits

    # ------------------------------------------------------------------ the two halves of a tick
    def prepare(self, now: float, batch, s: int):
        """Under the lock, before the engine step: what this tick does (IDLE, RESET or TICK).

        For RESET, returns ``(RESET, q, qd)`` of the robot's state; for TICK, the batch row's
        flags are set and ``(TICK, None, None)`` is returned.
        """
        if self.inbox:
            self._apply_inbox()
        if self.gesture_active and now - self.gesture_time > self.gesture_lease:
            self.loop.set_gesture(None)
            self.gesture_active = False
            self.active_hand = None
            self.counters["gestures_stale"] += 1
        self.ticks += 1
        if self.robot_status != RobotStatus.ALIVE or self.need_reset:  # to start commanding it needs a state
            self.take_states()
        if self.robot_status == RobotStatus.WAITING and self.state_count > self.state_count_at_wait:
            if self._decoded_state() is not None:
                self.robot_status = RobotStatus.ALIVE
        if self.robot_status != RobotStatus.ALIVE:
            self.commanding = False
            return IDLE, None, None
        if self.need_reset:
            state = self._decoded_state()
            if state is None:
                return IDLE, None, None
            q, qd = np.asarray(state.q, dtype=float), np.asarray(state.qd, dtype=float)
            if self._active is not None:  # the engine's joints of the robot's state
                q, qd = q[self._active], qd[self._active]
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
                self.drops["state_nonfinite"] += 1
                return IDLE, None, None
            self.loop.reset_state(q, qd)
            self.need_reset = False
            self.commanding = True
            return RESET, q, qd
        batch.arm(s)
        self.loop.state.t += self.loop.dt
        return TICK, None, None

    def finish(self, now: float, q, qd, learned: bool, ticked: bool, x_task=None) -> tuple:
        """Under the lock, after the engine step: count, and encode what goes out.

        ``q``/``qd`` are the limited command as lists (None when nothing is commanded this
        tick); ``x_task`` the engine's end-effector position when it computed one. Returns
        ``(command_bytes or None, telemetry_bytes or None)``.
        """
        if learned:
            self.steps.learned_ticks += 1
        command = telemetry = None
        if q is not None:
            self.cmd_seq += 1
            # the fields of CommandPayload, in its order
            # (orjson: the lists are the limiter's finite Python floats; a third faster than pydantic's)
            q_out, qd_out = (q, qd) if self._active is None else self._expand(q, qd)
            command = orjson.dumps(
                {
                    "v": 1,
                    "seq": self.cmd_seq,
                    "t": now - self.t_start,
                    "q": q_out,
                    "qd": qd_out,
                    "gesture_seq": self.gesture_seq,
                    "fence": self.fence,
                }
            )
            self._last_q = q
            if self.cmd_seq % TELEMETRY_DECIMATION == 1:
                if ticked and x_task is not None:  # the loop's x (task_dim entries): the rest does not move
                    x = np.concatenate([x_task, self.last_x[len(x_task) :]])
                else:
                    x = np.asarray(self.robot.ee_position(self.last_q), dtype=float)
                self.last_x = x  # replaced, never changed in place: other threads read it
                telemetry = self._telemetry(now, q_out)
        elif self.ticks % IDLE_TELEMETRY_TICKS == 0:  # keep watchers informed (robot gone / waiting)
            q_last = _finite_list(self.last_q)
            telemetry = self._telemetry(now, q_last if self._active is None else self._expand(q_last, q_last)[0])
        return command, telemetry

    def _expand(self, q: list, qd: list) -> tuple[list, list]:
        """The robot's full command from the engine's joints: the held joints at rest where held."""
        q_full, qd_full = list(self._hold), [0.0] * self.n_robot_joints
        for k, i in enumerate(self._active):
            q_full[i] = q[k]
            qd_full[i] = qd[k]
        return q_full, qd_full

    def _telemetry(self, now: float, q_list: list) -> bytes:
        """The encoded TelemetryPayload (fields in its order; checked by the protocol tests)."""
        st, steps, active = self.loop.state, self.steps, self.gesture_active
        return to_json(
            {
                "v": 1,
                "session_id": self.session_id,
                "t": now - self.t_start,
                "tick": self.ticks,
                "phase": float(st.phase),
                "omega": float(st.omega),
                "c_y": _finite_list(st.coupling) if active else [0.0] * self.task_dim,
                "s": float(st.gate) if active and math.isfinite(st.gate) else 0.0,
                "active_hand": self.active_hand if active else None,
                "gesture_active": active,
                "gesture_o": self.gesture_o if active else None,
                "gesture_d": self.gesture_d if active else None,
                "gesture_seq": self.gesture_seq,
                "behaviour_version": steps.behaviour_version,
                "q": q_list,  # the robot's joints (held ones too)
                "x": _finite_list(self.last_x),
                "coaching": steps.coaching,
                "pattern": steps.pattern,
                "robot": self.robot_status,
                "late_ticks": self.late_ticks,
            }
        )

    def publish(self, command: bytes | None, telemetry: bytes | None) -> None:
        """Scheduler thread, without the lock: put what :meth:`finish` encoded."""
        try:
            if command is not None:
                self.cmd_pub.put(command, source_info=self.cmd_source)
                if self.pending_latency is not None:
                    # receipt of the gesture -> publication of the first command reflecting it
                    self.gesture_latencies.append(time.monotonic() - self.pending_latency)
                    self.pending_latency = None
            if telemetry is not None:
                self.tel_pub.put(telemetry)
        except Exception as exc:
            self.counters["publish_errors"] += 1
            if self.counters["publish_errors"] in (1, 1000):
                log.warning("session %s: publish failed: %s", self.session_id, exc)
        recorder = self.recorder
        if recorder is not None:
            wall = time.time()
            if command is not None:
                recorder.command(wall, command)
            if telemetry is not None:
                recorder.telemetry(wall, telemetry)
