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

Its parts are objects of their own, built before it and read field by field in the ticks: the
robot's zenoh entities (:class:`~server.service.robot_link.RobotChannel`, declared by the host),
the gesture inbox and the gesture in force (:class:`~server.service.gesture_inbox.GestureInbox`),
what it knows of its robot (:class:`~server.service.robot_link.RobotFeed`) and what it sent
(:class:`~server.service.robot_link.CommandStream`).
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter

import numpy as np
import orjson
from pydantic_core import to_json

from server.coaching.limiter import hit_counts
from server.service.gesture_inbox import GestureInbox
from server.service.robot_link import CommandStream, RobotChannel, RobotFeed, state_problem
from server.wire.fabric import source_zid
from server.wire.protocol import ProtocolError, RobotStatus, decode_gesture

log = logging.getLogger(__name__)

#: One telemetry sample per this many commands (50 Hz at 500 Hz).
TELEMETRY_DECIMATION = 10
#: Telemetry while no command goes out (robot waiting or gone): every this many ticks (20 Hz).
IDLE_TELEMETRY_TICKS = 25

IDLE, RESET, TICK = 0, 1, 2


def _finite_list(a) -> list[float]:
    return [float(v) if math.isfinite(v) else 0.0 for v in np.asarray(a, dtype=float).ravel()]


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
    link : RobotChannel
        The robot's publishers and state subscriber (``RobotChannel.unlinked()``: none).
    gestures : GestureInbox
        The gesture inbox and the gesture in force (its lease, the stale-gesture watchdog).
    limits : JointLimits
        The robot model's limits (the scheduler's limiter).
    weight_bounds : tuple of arrays
        ``(w_lo, w_hi)``, (k,) each: the bound of the weights.

    Its parts: ``link``, ``gestures``, ``feed`` (:class:`RobotFeed`: the robot's status and
    states), ``commands`` (:class:`CommandStream`: what went out); ``drops`` and ``counters``
    (every counter an operator sees: session state, /metrics).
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
        link: RobotChannel,
        gestures: GestureInbox,
        limits,
        weight_bounds,
    ) -> None:
        self.session_id = session_id
        self.robot_id = robot_id
        self.robot = robot
        self.loop = loop
        self.steps = steps
        self.lock = lock
        self.link = link
        self.gestures = gestures
        self.limits = limits
        self.weight_bounds = weight_bounds
        self.feed = RobotFeed(len(robot.parent_joint_names))
        # the robot's own joints (its states and commands): the engine moves those at ``active``,
        # the others are held (active_joints.with_active_joints); None: every joint moves
        narrowed = self.feed.n_joints != robot.n_joints
        last_q = [float(v) for v in loop.dmp.y]  # the DMP's start before the first command
        self.commands = CommandStream(
            time.monotonic(),
            last_q,
            np.asarray(robot.ee_position(np.array(last_q)), dtype=float),
            [int(i) for i in robot.active_indices] if narrowed else None,
            [float(v) for v in robot.q_hold] if narrowed else None,
        )
        self.drops: Counter = Counter()
        self.counters: Counter = Counter()
        #: this service's fencing number for the session, carried by every command (docs/fleet.md)
        self.fence = 0
        self.ticks = 0
        self.late_ticks = 0
        self.recorder = None  # set by session_recording
        self.limiter_row = None  # (ModelGroup, row) while the scheduler steps this session

    @property
    def last_q(self) -> np.ndarray:
        """The joint positions last commanded (the DMP's start before the first command)."""
        return np.array(self.commands.last_q, dtype=float)

    # ------------------------------------------------------------------ gestures (one path)
    def submit_gestures(self, gestures: list, source: str) -> int:
        """Validate and convert every gesture, then queue them as one batch (none if one is
        invalid: the whole batch is refused and counted). The next tick applies the last."""
        try:
            item = self.gestures.batch(gestures, source, self.commands.last_x)
        except ProtocolError:
            with self.lock:
                self.drops[f"{source}_gesture_invalid"] += len(gestures)
            raise
        with self.lock:
            self.gestures.put(item, self.drops)
            self.counters["gestures"] += len(gestures)
            self.counters[f"gestures_{source}"] += len(gestures)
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

    def _apply_inbox(self) -> None:
        """Under the lock: take every queued batch, apply only the last gesture."""
        g = self.gestures
        queue, last, n = g.queue, None, 0
        coaching = self.steps.coaching != "off"
        while queue:
            item = queue.popleft()
            n += item.n
            if coaching and item.hands:
                self.steps.step_log.update(item.hands)
            if item.seq is not None:
                g.seq = item.seq
            last = item
        if last is None:
            return
        self.counters["gestures_applied"] += n
        g.pending = last.received
        self.loop.set_gesture(last.pg)
        if last.pg is None:
            g.active = False
            g.hand = None
            g.o = g.d = None
        else:
            g.active = True
            g.since = last.received
            g.lease = last.lease
            g.hand, g.o, g.d = last.hand, last.o, last.d

    # ------------------------------------------------------------------ robot link
    def robot_alive_at_start(self, alive: bool) -> None:
        """Before the first tick: the robot's liveliness token is seen (``WAITING`` for its
        state) or not (``GONE`` until the token comes)."""
        with self.lock:
            self.feed.status = RobotStatus.WAITING if alive else RobotStatus.GONE

    def robot_alive(self, alive: bool) -> None:
        """The robot's liveliness token appeared (again) or went away."""
        with self.lock:
            if alive:
                if self.feed.came_back():
                    log.info("session %s: robot %s is back, waiting for its state", self.session_id, self.robot_id)
            elif self.feed.went():
                log.info("session %s: robot %s is gone, commands stopped", self.session_id, self.robot_id)

    def robot_source(self, zid: str | None) -> None:
        """The zenoh id whose states count from now on (the robot's info answered from it;
        None: not known, the robot is gone or has not answered)."""
        self.feed.robot_zid = zid

    def take_states(self) -> None:
        """Under the lock: the robot's states that arrived since the last call (at most
        ``STATE_RING`` kept by zenoh). Every sample gets a cheap check (JSON object, ``q`` and
        ``qd`` of the robot's joints, finite numbers, from the robot's own session); one that
        fails is dropped and counted. The newest valid one is kept; its full schema is checked
        when it is used (``RobotFeed.decoded``, to start commanding).

        A session that is commanding does not use them in its tick: the scheduler calls this
        after the commands are out (in the slack of the tick); the others in :meth:`prepare`.
        """
        sub = self.link.state_sub
        sample = sub.try_recv()
        if sample is None:
            return
        feed, recorder, drops = self.feed, self.recorder, self.drops
        n_joints, robot_zid = feed.n_joints, feed.robot_zid
        wall = time.time()  # one log time for the states taken together
        while sample is not None:
            data = sample.payload.to_bytes()
            reason = state_problem(data, n_joints)
            if reason is not None:
                drops[reason] += 1
            elif source_zid(sample) != robot_zid:  # not from the session that answered the robot's info
                if robot_zid is None:
                    self.counters["states_before_info"] += 1  # the robot's info is still being asked for
                else:
                    drops["state_source"] += 1
            else:
                feed.latest = data
                feed.count += 1
                if recorder is not None:
                    recorder.state(wall, data)
            sample = sub.try_recv()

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
        g = self.gestures
        if g.queue:
            self._apply_inbox()
        if g.active and now - g.since > g.lease:
            self.loop.set_gesture(None)
            g.active = False
            g.hand = None
            self.counters["gestures_stale"] += 1
        self.ticks += 1
        feed = self.feed
        if feed.status != RobotStatus.ALIVE or feed.need_reset:  # to start commanding it needs a state
            self.take_states()
        if feed.status == RobotStatus.WAITING and feed.count > feed.count_at_wait:
            if feed.decoded(self.drops) is not None:
                feed.status = RobotStatus.ALIVE
        if feed.status != RobotStatus.ALIVE:
            feed.commanding = False
            return IDLE, None, None
        if feed.need_reset:
            return self._reset(feed)
        batch.arm(s)
        self.loop.state.t += self.loop.dt
        return TICK, None, None

    def _reset(self, feed: RobotFeed):
        """The tick that starts commanding: the engine restarts at the robot's latest state."""
        state = feed.decoded(self.drops)
        if state is None:
            return IDLE, None, None
        q, qd = np.asarray(state.q, dtype=float), np.asarray(state.qd, dtype=float)
        active = self.commands.active
        if active is not None:  # the engine's joints of the robot's state
            q, qd = q[active], qd[active]
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            self.drops["state_nonfinite"] += 1
            return IDLE, None, None
        self.loop.reset_state(q, qd)
        feed.need_reset = False
        feed.commanding = True
        return RESET, q, qd

    def finish(self, now: float, q, qd, learned: bool, ticked: bool, x_task=None) -> tuple:
        """Under the lock, after the engine step: count, and encode what goes out.

        ``q``/``qd`` are the limited command as lists (None when nothing is commanded this
        tick); ``x_task`` the engine's end-effector position when it computed one. Returns
        ``(command_bytes or None, telemetry_bytes or None)``.
        """
        if learned:
            self.steps.learned_ticks += 1
        command = telemetry = None
        out = self.commands
        if q is not None:
            out.seq += 1
            # the fields of CommandPayload, in its order
            # (orjson: the lists are the limiter's finite Python floats; a third faster than pydantic's)
            q_out, qd_out = (q, qd) if out.active is None else out.expand(q, qd)
            command = orjson.dumps(
                {
                    "v": 1,
                    "seq": out.seq,
                    "t": now - out.t0,
                    "q": q_out,
                    "qd": qd_out,
                    "gesture_seq": self.gestures.seq,
                    "fence": self.fence,
                }
            )
            out.last_q = q
            if out.seq % TELEMETRY_DECIMATION == 1:
                if ticked and x_task is not None:  # the loop's x (task_dim entries): the rest does not move
                    x = np.concatenate([x_task, out.last_x[len(x_task) :]])
                else:
                    x = np.asarray(self.robot.ee_position(self.last_q), dtype=float)
                out.last_x = x  # replaced, never changed in place: other threads read it
                telemetry = self._telemetry(now, q_out)
        elif self.ticks % IDLE_TELEMETRY_TICKS == 0:  # keep watchers informed (robot gone / waiting)
            q_last = _finite_list(self.last_q)
            telemetry = self._telemetry(now, q_last if out.active is None else out.expand(q_last, q_last)[0])
        return command, telemetry

    def _telemetry(self, now: float, q_list: list) -> bytes:
        """The encoded TelemetryPayload (fields in its order; checked by the protocol tests)."""
        st, steps, g = self.loop.state, self.steps, self.gestures
        active = g.active
        return to_json(
            {
                "v": 1,
                "session_id": self.session_id,
                "t": now - self.commands.t0,
                "tick": self.ticks,
                "phase": float(st.phase),
                "omega": float(st.omega),
                "c_y": _finite_list(st.coupling) if active else [0.0] * g.task_dim,
                "s": float(st.gate) if active and math.isfinite(st.gate) else 0.0,
                "active_hand": g.hand if active else None,
                "gesture_active": active,
                "gesture_o": g.o if active else None,
                "gesture_d": g.d if active else None,
                "gesture_seq": g.seq,
                "behaviour_version": steps.behaviour_version,
                "q": q_list,  # the robot's joints (held ones too)
                "x": _finite_list(self.commands.last_x),
                "coaching": steps.coaching,
                "pattern": steps.pattern,
                "robot": self.feed.status,
                "late_ticks": self.late_ticks,
            }
        )

    def publish(self, command: bytes | None, telemetry: bytes | None) -> None:
        """Scheduler thread, without the lock: put what :meth:`finish` encoded."""
        link = self.link
        try:
            if command is not None:
                link.cmd_pub.put(command, source_info=link.cmd_source)
                g = self.gestures
                if g.pending is not None:
                    # receipt of the gesture -> publication of the first command reflecting it
                    g.latencies.append(time.monotonic() - g.pending)
                    g.pending = None
            if telemetry is not None:
                link.tel_pub.put(telemetry)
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
