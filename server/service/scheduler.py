"""One scheduler per service: a single deadline loop steps every session, batched by model.

Each control period (2 ms at 500 Hz) the scheduler thread, under the engine lock:

1. applies pending joins and leaves (a session's loop joins the :class:`~server.coaching.batch.
   LoopBatch` of its robot model; the batch is rebuilt, which moves the loops' arrays);
2. runs :meth:`SessionRuntime.prepare` for every session (gestures, robot state, reset);
3. steps each model's batch once (:meth:`LoopBatch.step`: the engine kernels over all its
   sessions), bounds the weights learned this tick and passes the DMP output through the
   batch's command limiter (:mod:`server.coaching.limiter`) into the commands;
4. runs :meth:`SessionRuntime.finish` (counters, encoding),

then, without the lock, publishes every command and telemetry sample; after that, under the
lock again, it takes the robot states that arrived (:meth:`SessionRuntime.take_states`: a
commanding session's tick does not use them, so they wait until its command is out), and in the
time left before the next tick encodes the sessions' recordings
(:mod:`server.recording.recorder`). The loop is a
:class:`~server.realtime.deadline.DeadlineLoop` (absolute deadlines, late and skipped ticks
counted, lateness histogram); its clock is injected so the scheduler runs on a fake clock in
the unit tests. No thread per session.
"""

from __future__ import annotations

import logging
import threading
import time
from time import perf_counter
from dataclasses import dataclass, field

import numpy as np

from server.coaching.batch import LoopBatch
from server.coaching.limiter import JointLimits, LimiterState
from server.coaching.weight_bound import bound_weights_batch
from server.realtime import DeadlineLoop, set_realtime_priority
from server.service.runtime import IDLE, RESET, TICK, SessionRuntime

log = logging.getLogger(__name__)

#: Stages of a tick whose time ``stats()`` reports per session-tick: gestures, reset, and the
#: robot states of sessions not commanding yet (``prepare``); the batched engine (``engine``); weight bound and command limiter
#: (``limit``); counters and JSON encoding (``finish``); zenoh puts (``publish``); then, after
#: the commands are out, the robot states (``states``) and encoding the recordings in the slack
#: (``record``); these two are not part of the tick's cost (``us_per_session_tick``).
STAGES = ("prepare", "engine", "limit", "finish", "publish", "states", "record")
#: Recording messages encoded per recorder and turn; the time kept free before the next tick,
#: and the most spent on recordings per tick (the rest of the core is left to the other
#: processes and threads: a starved thread holding the interpreter lock stalls the next tick).
RECORD_BATCH = 16
RECORD_MARGIN_S = 0.0006
RECORD_BUDGET_S = 0.0003
#: Ticks in which every session's states are taken at the least (a robot at the control rate
#: then has at most this many waiting, half of STATE_RING), however short the slack.
STATE_TURNS = 8


@dataclass(eq=False)
class ModelGroup:
    """The sessions of one robot model: their engine batch, command limiter and weight bounds.

    The limiter's state (:class:`~server.coaching.limiter.LimiterState`) has one row per
    session, like the batch; ``weight_hits`` counts the weights clipped by the bound
    (:func:`~server.coaching.weight_bound.bound_weights`), per session and joint.
    """

    key: tuple
    runtimes: list = field(default_factory=list)
    batch: LoopBatch | None = None
    limits: JointLimits | None = None
    limiter: LimiterState | None = None
    weight_lo: np.ndarray | None = None
    weight_hi: np.ndarray | None = None
    weight_hits: np.ndarray | None = None
    modes: np.ndarray | None = None
    _members: list = field(default_factory=list)  # the runtimes the arrays were stacked for

    def rebuild(self) -> None:
        """Re-stack the batch and the limiter after sessions joined or left (rows move)."""
        previous = {id(rt): s for s, rt in enumerate(self._members)} if self.limiter is not None else {}
        old_limiter, old_hits = self.limiter, self.weight_hits
        if self.batch is not None:
            self.batch.release()
        self._members = list(self.runtimes)
        self.batch = self.limiter = None
        if not self.runtimes:
            return
        self.batch = LoopBatch([rt.loop for rt in self.runtimes])
        self.limits = self.runtimes[0].limits  # one robot model: the same limits for every session
        S, k = len(self.runtimes), self.batch.parameters.n_joints
        self.limiter = LimiterState.zeros(S, k)
        self.weight_hits = np.zeros((S, k), dtype=np.int64)
        self.weight_lo = np.array([rt.weight_bounds[0] for rt in self.runtimes])
        self.weight_hi = np.array([rt.weight_bounds[1] for rt in self.runtimes])
        for s, rt in enumerate(self.runtimes):
            old = previous.get(id(rt))
            if old is not None:  # a session that stays keeps its limiter state and counters
                for name in ("q", "qd", "qdd", "q_ref", "qd_ref", "low", "high", "hits"):
                    getattr(self.limiter, name)[s] = getattr(old_limiter, name)[old]
                self.weight_hits[s] = old_hits[old]
            rt.limiter_row = (self, s)
        self.modes = np.zeros(S, dtype=np.int8)

    def limit(self, idle: np.ndarray) -> None:
        """Bound every session's weights, then limit the DMP positions into the commands.

        Idle sessions hold their last command (their target is their limiter position)."""
        dmp, state = self.batch.dmp, self.limiter
        bound_weights_batch(dmp.weights, self.weight_lo, self.weight_hi, self.weight_hits)
        target = dmp.y
        if idle.any():
            target = target.copy()
            target[idle] = state.q[idle]
        state.limit(target, self.limits)


class Scheduler:
    """Steps every session of a service at one rate in one thread (see the module docstring).

    Parameters
    ----------
    period : float
        Control period in seconds.
    clock, wait : callable, optional
        Injected into the :class:`DeadlineLoop` (fake clock in tests).
    realtime_priority : int
        SCHED_FIFO priority for the scheduler thread when the process may set it (0: never).
    """

    def __init__(self, period: float, *, clock=time.monotonic, wait=None, realtime_priority: int = 0):
        self.period = float(period)
        self.lock = threading.RLock()  # the engine lock: held for a whole tick but the puts
        self.clock = clock
        self.groups: dict[tuple, ModelGroup] = {}
        self._pending: list[tuple[str, SessionRuntime]] = []
        self._stop = threading.Event()
        self.loop = DeadlineLoop(self.period, self.tick, clock=clock, wait=wait, name="scheduler")
        self.realtime_priority = int(realtime_priority)
        self._thread: threading.Thread | None = None
        self._skipped_seen = 0
        self.session_ticks = 0
        self.tick_busy_s = 0.0
        self.tick_cpu_s = 0.0  # the scheduler thread's CPU time in the ticks (busy_s less waiting)
        #: seconds spent per stage of the tick, summed over every tick (see ``stats()``)
        self.stage_s = dict.fromkeys(STAGES, 0.0)
        #: the longest time of each stage in one tick (of one model group for the engine stages), seconds
        self.stage_max_s = dict.fromkeys(STAGES, 0.0)
        self._record_cursor = 0
        self._state_cursor = 0

    # ------------------------------------------------------------------ membership
    def add(self, runtime: SessionRuntime) -> None:
        """Start stepping ``runtime`` from the next tick."""
        with self.lock:
            self._pending.append(("add", runtime))
        if self._thread is None:  # not running (tests stepping by hand): apply now
            with self.lock:
                self._apply_pending()

    def remove(self, runtime: SessionRuntime) -> None:
        """Stop stepping ``runtime``; returns once no tick uses it any more."""
        with self.lock:
            self._pending.append(("remove", runtime))
            self._apply_pending()

    def _apply_pending(self) -> None:
        touched = set()
        for what, rt in self._pending:
            key = (rt.robot.name, rt.loop.parameters.dmp, rt.robot.n_joints)
            group = self.groups.setdefault(key, ModelGroup(key))
            if what == "add" and rt not in group.runtimes:
                group.runtimes.append(rt)
            elif what == "remove" and rt in group.runtimes:
                group.runtimes.remove(rt)
            touched.add(key)
        self._pending.clear()
        for key in touched:
            group = self.groups[key]
            group.rebuild()
            if not group.runtimes:
                del self.groups[key]

    @property
    def runtimes(self) -> list[SessionRuntime]:
        return [rt for g in self.groups.values() for rt in g.runtimes]

    # ------------------------------------------------------------------ the thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="scheduler", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self.realtime_priority > 0:
            set_realtime_priority(self.realtime_priority)
        self.loop.run(self._stop)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    # ------------------------------------------------------------------ one tick
    def tick(self, k: int = 0, deadline: float | None = None) -> None:
        """One control period of every session (steps 1-4 of the module docstring), then the puts."""
        clock = self.clock
        cpu = time.thread_time()
        started = clock()
        deadline = started if deadline is None else deadline
        out = []
        with self.lock:
            if self._pending:
                self._apply_pending()
            for group in self.groups.values():
                out.extend(self._tick_group(group, started))
        t = perf_counter()
        for rt, command, telemetry in out:
            rt.publish(command, telemetry)
        self._account("publish", perf_counter() - t)
        done = clock()
        self.session_ticks += len(out)
        self.tick_busy_s += done - started
        late = done - deadline > self.period
        skipped = self.loop.skipped - self._skipped_seen
        if late or skipped:
            self._skipped_seen = self.loop.skipped
            for rt, _, _ in out:
                rt.late_ticks += int(late) + skipped
                if skipped:
                    rt.counters["skipped_ticks"] += skipped
        self.tick_cpu_s += time.thread_time() - cpu
        slack_ends = deadline + self.period - RECORD_MARGIN_S
        self._take_states(slack_ends)
        self._encode_recordings(out, min(slack_ends, clock() + RECORD_BUDGET_S))

    def _take_states(self, until: float) -> None:
        """Every session's robot states that arrived (:meth:`SessionRuntime.take_states`), from
        where the last tick stopped, until the clock reaches ``until``: a burst of states may take
        more than the slack, the rest waits in zenoh's ring for the next tick. At least one
        session in ``STATE_TURNS`` is served each tick, so every ring is emptied before it fills."""
        t = perf_counter()
        with self.lock:
            runtimes = self.runtimes
            n, clock = len(runtimes), self.clock
            i = self._state_cursor % n if n else 0
            at_least = -(-n // STATE_TURNS)
            for done in range(1, n + 1):
                rt = runtimes[i]
                i = (i + 1) % n
                try:
                    rt.take_states()
                except Exception as exc:
                    _count_error(rt, exc)
                if done >= at_least and clock() >= until:
                    break
            self._state_cursor = i
        self._account("states", perf_counter() - t)

    def _encode_recordings(self, out: list, until: float) -> None:
        """Encode the sessions' queued recording messages until the clock reaches ``until``, a
        batch per recorder in turn (so no other Python thread competes for the interpreter lock
        during the ticks; with no slack, a recording's queue fills and drops, counted)."""
        recorders = [rt.recorder for rt, _, _ in out if rt.recorder is not None]
        if not recorders:
            return
        clock, n = self.clock, len(recorders)
        t = perf_counter()
        idle_round = 0
        i = self._record_cursor % n
        while idle_round < n and clock() < until:
            if recorders[i % n].encode_pending(RECORD_BATCH):
                idle_round = 0
            else:
                idle_round += 1
            i += 1
        self._record_cursor = i
        self._account("record", perf_counter() - t)

    def _account(self, stage: str, seconds: float) -> None:
        """Add one tick's time of ``stage`` to its total and its worst case."""
        self.stage_s[stage] += seconds
        if seconds > self.stage_max_s[stage]:
            self.stage_max_s[stage] = seconds

    def _tick_group(self, group: ModelGroup, now: float) -> list:
        """Steps 2-4 of the module docstring for the sessions of one robot model: returns
        ``(runtime, command, telemetry)`` of every session whose tick did not fail."""
        group.batch.flags.clear()
        t0 = perf_counter()
        modes, resets = self._prepare_sessions(group, now)
        t1 = perf_counter()
        group.batch.step()
        t2 = perf_counter()
        group.limit(group.modes != TICK)  # idle and reset rows hold; reset rows are then set below
        for s, q, qd in resets:  # the first command is the robot's measured state (clamped)
            group.limiter.reset(s, group.limits, q, qd)
        t3 = perf_counter()
        out = self._finish_sessions(group, now, modes)
        t4 = perf_counter()
        account = self._account
        account("prepare", t1 - t0)
        account("engine", t2 - t1)
        account("limit", t3 - t2)
        account("finish", t4 - t3)
        return out

    def _prepare_sessions(self, group: ModelGroup, now: float) -> tuple[list, list]:
        """:meth:`SessionRuntime.prepare` of every session of ``group`` (which arms its batch row).

        Returns each session's mode (IDLE, RESET or TICK, also put in ``group.modes``) and the
        resets ``(s, q, qd)``: the robot states the limiter restarts at."""
        batch = group.batch
        ticking = batch.flags.ticking
        resets = []
        modes = []  # Python ints: a numpy scalar per session costs more than its compare
        for s, rt in enumerate(group.runtimes):
            try:
                mode, q, qd = rt.prepare(now, batch, s)
            except Exception as exc:
                mode = IDLE
                ticking[s] = False
                _count_error(rt, exc)
            modes.append(mode)
            if mode == RESET:
                resets.append((s, q, qd))
        group.modes[:] = modes
        return modes, resets

    def _finish_sessions(self, group: ModelGroup, now: float, modes: list) -> list:
        """:meth:`SessionRuntime.finish` of every session of ``group``: its limited command and
        what its engine row did this tick. Returns ``(runtime, command, telemetry)`` of each
        session whose finish did not fail."""
        batch, limiter = group.batch, group.limiter
        dmp, field, flags = batch.dmp, batch.field, batch.flags
        finite = (np.isfinite(limiter.q).all(axis=1) & np.isfinite(limiter.qd).all(axis=1)).tolist()
        # the per-session half reads plain lists, taken from the batch's arrays once per tick
        # (indexing numpy arrays one scalar at a time costs more than the engine)
        q_rows, qd_rows = limiter.q.tolist(), limiter.qd.tolist()
        phases, omegas, gates = dmp.tick_phase.tolist(), dmp.omega.tolist(), field.gate.tolist()
        gestures, learned = flags.gesture.tolist(), flags.learned.tolist()
        x_rows = field.x
        batch.sync_phases()
        out = []
        for s, rt in enumerate(group.runtimes):
            mode = modes[s]
            try:
                q = qd = None
                ticked = mode == TICK
                if ticked:
                    st = rt.loop.state
                    st.phase, st.omega = phases[s], omegas[s]
                    st.gate = gates[s] if gestures[s] else 0.0
                    st.learned = learned[s]
                if mode != IDLE:
                    if finite[s]:
                        q, qd = q_rows[s], qd_rows[s]
                    else:  # cannot happen (the limiter holds on non-finite input): never published
                        rt.counters["nonfinite_commands"] += 1
                x_task = x_rows[s] if ticked and gestures[s] else None
                command, telemetry = rt.finish(now, q, qd, ticked and learned[s], ticked, x_task)
            except Exception as exc:
                _count_error(rt, exc)
                continue
            out.append((rt, command, telemetry))
        return out

    # ------------------------------------------------------------------ reading
    def stats(self) -> dict:
        """The loop's counters and what a session-tick costs (service-wide)."""
        s = self.loop.stats()
        n = max(self.session_ticks, 1)
        s.update(
            sessions=sum(len(g.runtimes) for g in self.groups.values()),
            groups=len(self.groups),
            session_ticks=self.session_ticks,
            us_per_session_tick=1e6 * self.tick_busy_s / n if self.session_ticks else None,
            cpu_us_per_session_tick=1e6 * self.tick_cpu_s / n if self.session_ticks else None,
            stage_us_per_session_tick={k: 1e6 * v / n for k, v in self.stage_s.items()},
            stage_max_us={k: 1e6 * v for k, v in self.stage_max_s.items()},
        )
        return s


def _count_error(rt: SessionRuntime, exc: Exception) -> None:
    rt.counters["tick_errors"] += 1
    n = rt.counters["tick_errors"]
    if n <= 5 or n % 1000 == 0:
        log.error(
            "session %s: tick failed (%d so far): %s: %s", rt.session_id, n, type(exc).__name__, exc, exc_info=n == 1
        )
