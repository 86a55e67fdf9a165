"""The simulated robots of one process (``dmp-coach sim``).

One ``RobotSimulator`` hosts ``count`` robots of one model (``--count``; one by default), each
its own robot on the Zenoh fabric, stepped together by one ``DeadlineLoop`` thread. For every
robot id it

- subscribes ``coach/robot/<rid>/command`` (``CommandPayload``) and follows the latest valid
  command with a velocity-saturated tracking model that keeps every joint inside its position
  limits and every joint speed within its velocity limit;
- publishes ``coach/robot/<rid>/state`` (``StatePayload``: seq, t, q, qd and the end-effector
  position x from Pinocchio) at ``rate`` Hz on absolute deadlines (``server.realtime``: small
  lags are caught up, a lag of more than 25 periods is skipped and counted);
- answers the queryable ``coach/robot/<rid>/info`` (``RobotInfo``; ``model`` is the robot's
  canonical name, so ``load_robot(info.model)`` rebuilds it), polled about every
  ``INFO_POLL_S`` (50 ms), the robots' polls spread over the ticks;
- declares the liveliness token ``coach/alive/robot/<rid>`` while it runs.

The per-sample Python cost is kept low: commands wait in a zenoh ``RingChannel(COMMAND_RING)``
per robot (no Python callback per sample) and are read with ``try_recv`` at the start of each
tick; they are checked by ``parse_command`` (``orjson``
and one numpy conversion, no schema object); the tracking model runs on ``(count, n_joints)``
arrays; states are formatted straight to JSON bytes (``state_format``).

Input safety: a command is accepted only if it comes from a running coaching service (its
``source_info`` names the zenoh id of a session holding a ``coach/alive/service/<sid>/<zid>``
token, docs/security.md), is at most ``MAX_COMMAND_BYTES`` long, valid JSON of the
``CommandPayload`` schema (no unknown field), with ``n_joints`` finite values (at most
``MAX_ABS``) in ``q`` and ``qd``; its ``q`` is clamped to the position limits and its ``qd`` to
the velocity limits. Anything else is dropped, counted per robot and reason (``size``,
``schema``, ``non_finite``, ``n_joints``, ``error``, ``source``, ``fence``: a command of a
service whose ownership of the session has ended, ``CommandFence``; ``stats()``) and logged at
a limited rate. States are published with the publisher's ``source_info``. Whatever
arrives, the state stays finite and inside the limits: the initial position, every accepted
command, the gain and the velocity limits are finite (checked once, on receipt or at
construction), so the control tick itself needs no check.

Commands per tick (docs/simulator.md, "Commands per robot tick"): the service's 500 Hz loop
and the robot's drift against each other, so a tick finds zero, one or several new commands
(a ``RingChannel(COMMAND_RING)``). Every command of a tick is checked and counted; the newest
valid one is followed (older ones of the same tick are superseded, counted). A tick without a
new command steps on the command's own time: the target is the last command extrapolated by
its velocity, ``q_cmd + qd_cmd * age`` (a first-order hold), until the brake below.

When no valid command has arrived for ``hold_after_s`` (100 ms), a robot brakes: every joint's
speed falls at most ``a_max dt`` per tick (``a_max`` the command limiter's acceleration bound,
``v_max / 0.1 s``), so it stops within 0.1 s and ``v^2 / (2 a_max)`` of travel, and then holds
that position (what a real driver's safe stop does; docs/simulator.md, "Braking").

Tracking model (per joint, period dt): the position error decays exactly as the first-order
system e' = -kp e over one period (not an Euler step of it, which oscillates once kp dt > 2,
i.e. below 25 Hz with kp = 50), then the speed is saturated and the position clipped::

    qd_des = clip(qd_cmd + (q_cmd - q) * (1 - exp(-kp dt)) / dt, -v_max, v_max)
    q'     = clip(q + qd_des * dt, lower, upper)
    qd     = (q' - q) / dt                 # what is published, |qd| <= v_max

With qd_cmd = 0 the error shrinks by the factor exp(-kp dt) in (0, 1) per tick (less when
saturated), so a step converges monotonically, without overshoot, at any rate.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Sequence

import numpy as np

from server.coaching.parameters import LimitParameters
from server.realtime import DeadlineLoop
from server.wire import keys
from server.wire.keys import MAX_ROBOTS
from server.wire.fabric import ServiceInstances, source_info_of, source_zid
from server.wire.protocol import ProtocolError, RobotInfo, encode

# the command check and the state encoding every robot process shares (re-exported here)
from server.wire.robot_io import (  # noqa: F401
    COMMAND_FIELDS,
    DROP_REASONS,
    FALLBACK_VELOCITY_LIMIT,
    MAX_COMMAND_BYTES,
    CommandFence,
    CommandRejected,
    effective_velocity_limits,
    encode_state,
    parse_command,
    state_format,
)
from server.wire.robot_io import active_joints as announced_joints

log = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 500.0
#: Accepted simulation rates, Hz.
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 2000.0
DEFAULT_KP = 50.0  # 1/s: 20 ms time constant of the position error
HOLD_AFTER_S = 0.1
#: Commands a robot's subscriber keeps between two ticks (older ones are lost, counted as superseded).
COMMAND_RING = 8
#: Columns of ``commands_per_tick``: ticks with 0, 1, 2 and 3 or more new commands.
PER_TICK_COLUMNS = ("0", "1", "2", "3+")
#: How often the process logs its commands-per-tick figures (``sim stats`` line, JSON), s.
STATS_LOG_S = 60.0
DROP_LOG_PERIOD_S = 5.0
#: How often each robot's info queryable is polled (the simulation thread answers it).
INFO_POLL_S = 0.05


def tracking_gain(kp: float, dt: float) -> float:
    """The gain that makes one period of ``track`` the exact first-order decay exp(-kp dt)."""
    return float(-np.expm1(-kp * dt) / dt)


def track(q, q_cmd, qd_cmd, dt, kp, lower, upper, vmax, gain=None):
    """One step of the tracking model; returns (q_next, qd). Pure, vectorised.

    Any shape that broadcasts: ``(n,)`` for one robot, ``(count, n)`` for a batch with the
    limits of shape ``(n,)``. ``gain`` is ``tracking_gain(kp, dt)`` (computed when not given):
    below 1/dt at any rate, so the error never changes sign within a period.
    """
    if gain is None:
        gain = tracking_gain(kp, dt)
    qd_des = np.clip(qd_cmd + gain * (q_cmd - q), -vmax, vmax)
    q_next = np.clip(q + qd_des * dt, lower, upper)
    # Clipping q can only shrink |qd|, so |qd| <= vmax.
    return q_next, (q_next - q) / dt


def brake(q, qd, dv, dt, lower, upper):
    """One tick of a safe stop; returns (q_next, qd). Pure, vectorised.

    Each joint's speed falls by at most ``dv`` (``a_max dt``) towards zero, so the backward
    differences a driver sees keep ``|qdd| <= a_max``; once at rest it stays there. A joint that
    reaches its position limit stops there (clipped, as in ``track``).
    """
    v = np.sign(qd) * np.maximum(np.abs(qd) - dv, 0.0)
    q_next = np.clip(q + v * dt, lower, upper)
    return q_next, (q_next - q) / dt


def default_q0(robot) -> np.ndarray:
    """First sample of the robot's default demonstration, else ``robot.neutral()``, in limits."""
    q0 = None
    try:
        from server.models.demos import default_demonstration

        demo = default_demonstration(robot)
        q0 = np.asarray(demo.positions[0], dtype=float)
        if q0.shape != (robot.n_joints,) or not np.all(np.isfinite(q0)):
            q0 = None
    except Exception as exc:  # demos not available for this robot (e.g. a URDF)
        log.debug("no default demonstration for %s: %s", robot.name, exc)
    if q0 is None:
        return robot.neutral()
    return robot.clamp(q0)


class RobotSimulator:
    """``count`` simulated robots of one model (``session=None``: no Zenoh, for tests).

    Parameters
    ----------
    robot : server.models.robots.Robot
        The model shared by every robot of this process.
    robot_ids : str or sequence of str
        One id, or one per robot (distinct, valid ids).
    session : zenoh.Session, optional
    rate : float
        Simulation and state rate, Hz (``MIN_RATE_HZ`` .. ``MAX_RATE_HZ``).
    q0 : array_like, optional
        Initial joint positions of every robot (default ``default_q0``), clamped.
    kp, hold_after_s : float
        Tracking gain (1/s) and hold timeout (s).
    clock : callable
        Monotonic clock of the loop and of command receipt.
    """

    def __init__(
        self,
        robot,
        robot_ids: str | Sequence[str],
        session=None,
        *,
        rate: float = DEFAULT_RATE_HZ,
        q0=None,
        kp: float = DEFAULT_KP,
        hold_after_s: float = HOLD_AFTER_S,
        clock=time.monotonic,
        active_joints=None,
        replay=None,
    ):
        ids = [robot_ids] if isinstance(robot_ids, str) else list(robot_ids)
        active = announced_joints(robot, active_joints)
        if not 1 <= len(ids) <= MAX_ROBOTS:
            raise ValueError(f"count must be within [1, {MAX_ROBOTS}], got {len(ids)}")
        for rid in ids:
            keys.check_id(rid)
        if len(set(ids)) != len(ids):
            raise ValueError("robot ids must be distinct")
        if not (np.isfinite(rate) and MIN_RATE_HZ <= rate <= MAX_RATE_HZ):
            raise ValueError(f"rate must be within [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, got {rate}")
        if not (np.isfinite(kp) and kp > 0):
            raise ValueError(f"kp must be a positive number, got {kp}")
        self.robot = robot
        self.replay = replay  # robot_sim.replay.Replay: followed while no service commands
        self.robot_ids = ids
        self.count = m = len(ids)
        self._index = {rid: i for i, rid in enumerate(ids)}
        self.session = session
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.kp = float(kp)
        self._gain = tracking_gain(self.kp, self.period)
        self.hold_after_s = float(hold_after_s)
        self._clock = clock
        self.n_joints = n = robot.n_joints
        self.lower = np.asarray(robot.lower_limits, dtype=float).copy()
        self.upper = np.asarray(robot.upper_limits, dtype=float).copy()
        self.vmax = effective_velocity_limits(robot)
        if q0 is None:
            q = default_q0(robot)
        else:
            q = np.asarray(q0, dtype=float).ravel()
            if q.shape != (n,) or not np.all(np.isfinite(q)):
                raise ValueError(f"q0 must be {n} finite joint positions, got {np.asarray(q0).tolist()}")
            q = robot.clamp(q)
        self.q = np.tile(q, (m, 1))
        self.qd = np.zeros((m, n))
        self.x = np.tile(robot.ee_position(q), (m, 1))
        # Latest accepted command per robot, as received and clamped; never received: the
        # receipt time is -inf (the robot holds).
        self._q_raw = self.q.copy()
        self._qd_raw = np.zeros((m, n))
        self.q_cmd = self.q.copy()
        self.qd_cmd = np.zeros((m, n))
        self.cmd_seq = np.zeros(m, dtype=np.int64)
        self.cmd_received = np.full(m, -np.inf)
        self.holding = np.ones(m, dtype=bool)
        #: the brake's deceleration: the command limiter's acceleration bound (docs/limits.md)
        self.amax = self.vmax / LimitParameters().acceleration_time
        self.seq = 0
        self.t0 = clock()
        self.t = 0.0
        self.accepted = np.zeros(m, dtype=np.int64)
        # ticks with 0, 1, 2, 3+ new valid commands, per robot; commands superseded in their tick
        self.commands_per_tick = np.zeros((m, len(PER_TICK_COLUMNS)), dtype=np.int64)
        self.superseded = np.zeros(m, dtype=np.int64)
        self._stats_logged_at = self.t0
        self._drops = [dict.fromkeys(DROP_REASONS, 0) for _ in range(m)]
        #: per robot, the highest fencing number its commands carried (docs/fleet.md)
        self.fences = [CommandFence() for _ in range(m)]
        self.publish_errors = 0
        self._drop_log_at = -np.inf
        self._drop_log_pending = 0
        self._stop = threading.Event()
        self.loop = DeadlineLoop(self.period, self._tick, clock=clock, name=f"sim {ids[0]}")
        self._declared = False
        self._pubs: list = []
        self._sources: list = []  # zenoh.SourceInfo per state publisher: the service binds us by it
        #: the live coaching services' zenoh ids: commands from any other session are dropped
        self._services = None
        self._subs: list = []
        self._queryables: list = []
        self._tokens: list = []
        self._state_format = state_format(n)
        self._info_every = max(1, int(round(self.rate * INFO_POLL_S)))
        self.infos = [
            RobotInfo(
                robot_id=rid,
                model=robot.name,
                n_joints=n,
                joint_names=list(robot.joint_names),
                lower=[float(v) for v in np.clip(self.lower, -1e6, 1e6)],
                upper=[float(v) for v in np.clip(self.upper, -1e6, 1e6)],
                velocity_limit=[float(v) for v in self.vmax],
                active_joints=active,
            )
            for rid in ids
        ]
        self._info_bytes = [encode(info) for info in self.infos]

    def index(self, robot_id: str) -> int:
        """Row of ``robot_id`` in the state arrays."""
        return self._index[robot_id]

    # -- commands ----------------------------------------------------------------------------
    def on_command(self, data, i: int = 0, now: float | None = None) -> bool:
        """Validate one raw command for robot ``i``; keep it as its latest if valid. Never raises."""
        try:
            q, qd, seq, fence = parse_command(data, self.n_joints)
        except CommandRejected as exc:
            self._drop(i, exc.reason, exc)
            return False
        except Exception as exc:  # anything unexpected from a hostile payload
            self._drop(i, "error", exc)
            return False
        if not self.fences[i].admit(fence):  # from a service whose ownership has ended
            self._drop(i, "fence", ProtocolError(f"fence {fence} is older than {self.fences[i].highest}"))
            return False
        try:
            self._q_raw[i] = q  # clamped to the limits in ``step``, all robots at once
            self._qd_raw[i] = qd
        except (ValueError, TypeError, OverflowError) as exc:  # pragma: no cover - checked above
            self._drop(i, "error", exc)
            return False
        self.cmd_seq[i] = seq
        self.cmd_received[i] = self._clock() if now is None else now
        self.accepted[i] += 1
        return True

    def _drop(self, i: int, reason: str, exc: Exception) -> None:
        self._drops[i][reason] += 1
        now = time.monotonic()
        if now - self._drop_log_at >= DROP_LOG_PERIOD_S:
            more = f" (+{self._drop_log_pending} more since the last report)" if self._drop_log_pending else ""
            self._drop_log_at = now
            self._drop_log_pending = 0
            log.warning("robot %s: dropped a command (%s): %s%s", self.robot_ids[i], reason, str(exc)[:200], more)
        else:
            self._drop_log_pending += 1

    def _take_commands(self, now: float) -> None:
        """Every command that arrived since the last tick, oldest first: each is checked and
        counted, the newest valid one is followed (``commands_per_tick``, ``superseded``)."""
        last = len(PER_TICK_COLUMNS) - 1
        for i, sub in enumerate(self._subs):
            taken = 0
            for _ in range(COMMAND_RING):
                try:
                    sample = sub.try_recv()
                except Exception as exc:  # a closed session during shutdown
                    self._drop(i, "error", exc)
                    break
                if sample is None:
                    break
                taken += self._take_sample(sample, i, now)
            self.commands_per_tick[i, min(taken, last)] += 1
            if taken > 1:
                self.superseded[i] += taken - 1

    def _take_sample(self, sample, i: int, now: float) -> bool:
        services = self._services
        if services is not None and source_zid(sample) not in services:
            self._drop(i, "source", ProtocolError(f"not from a running coaching service (source {source_zid(sample)})"))
            return False
        try:
            data = sample.payload.to_bytes()
        except Exception as exc:
            self._drop(i, "error", exc)
            return False
        return self.on_command(data, i, now)

    def command_figures(self) -> dict:
        """Commands per robot tick since the start: ``ticks`` counted, ticks with 0, 1, 2, 3+ new
        valid commands (``commands_per_tick``), ``fresh_share`` (ticks with at least one) and
        ``superseded`` commands, for the process and per robot (``fresh_share`` by id)."""
        per = self.commands_per_tick
        total = per.sum(axis=0)
        ticks = int(total.sum())

        def share(row) -> float | None:
            n = int(row.sum())
            return round(1.0 - float(row[0]) / n, 6) if n else None

        return {
            "ticks": ticks,
            "commands_per_tick": dict(zip(PER_TICK_COLUMNS, map(int, total))),
            "fresh_share": share(total),
            "superseded": int(self.superseded.sum()),
            "robots": {rid: share(per[i]) for i, rid in enumerate(self.robot_ids)},
        }

    # -- simulation --------------------------------------------------------------------------
    def step(self, now: float | None = None) -> list[bytes]:
        """Advance every robot one period; returns their state payloads (``StatePayload`` JSON)."""
        now = self._clock() if now is None else now
        np.clip(self._q_raw, self.lower, self.upper, out=self.q_cmd)
        np.clip(self._qd_raw, -self.vmax, self.vmax, out=self.qd_cmd)
        age = now - self.cmd_received
        fresh = age <= self.hold_after_s
        # a tick without a new command steps on the command's own time (first-order hold)
        lead = np.clip(age, 0.0, self.hold_after_s)[:, None]
        target, ff = self.q_cmd + self.qd_cmd * lead, self.qd_cmd
        if self.replay is not None and not fresh.all():  # --replay: uncommanded robots play it (robot_sim/replay.py)
            ff, idle = ff.copy(), ~fresh
            target[idle], ff[idle] = self.replay.at(now - self.t0)
            fresh = np.ones_like(fresh)
        # Every input is finite (validated on receipt / at construction): no per-tick check.
        q, qd = track(self.q, target, ff, self.period, self.kp, self.lower, self.upper, self.vmax, self._gain)
        self.holding = ~fresh
        if not fresh.all():
            b = self.holding
            q[b], qd[b] = brake(self.q[b], self.qd[b], self.amax * self.period, self.period, self.lower, self.upper)
        self.q, self.qd = q, qd
        fk = self.robot.ee_position_unchecked
        x = self.x
        for i in range(self.count):
            x[i] = fk(q[i])
        self.seq += 1
        self.t = t = now - self.t0
        head = (self.seq, t)
        fmt = self._state_format
        return [(fmt % (head + tuple(row))).encode() for row in np.hstack((q, qd, x)).tolist()]

    def _tick(self, k: int, deadline: float) -> None:
        now = self._clock()
        self._take_commands(now)
        states = self.step(now)
        for pub, source, payload in zip(self._pubs, self._sources, states):
            try:
                pub.put(payload, source_info=source)
            except Exception as exc:  # a closed session during shutdown
                self.publish_errors += 1
                if self.publish_errors == 1 or self.publish_errors % 5000 == 0:
                    log.warning("publishing states failed (%d times): %s", self.publish_errors, exc)
        self._answer_queries(k)
        if now - self._stats_logged_at >= STATS_LOG_S:
            self._stats_logged_at = now
            self.log_command_figures()

    def log_command_figures(self) -> None:
        """One ``sim stats {JSON}`` log line: :meth:`command_figures` (read by the benchmarks)."""
        log.info("sim stats %s", json.dumps(self.command_figures(), separators=(",", ":")))

    def stats(self, robot_id: str | None = None) -> dict:
        """Counters of one robot (``robot_id``), or of the process with ``robots`` per id."""
        if robot_id is not None:
            i = self.index(robot_id)
            drops = dict(self._drops[i])
            return {
                "robot_id": robot_id,
                "seq": self.seq,
                "accepted": int(self.accepted[i]),
                "dropped": drops,
                "dropped_total": sum(drops.values()),
                "holding": bool(self.holding[i]),
                "commands_per_tick": dict(zip(PER_TICK_COLUMNS, map(int, self.commands_per_tick[i]))),
                "superseded": int(self.superseded[i]),
                "fence": self.fences[i].highest,
            }
        loop = self.loop.stats()
        return {
            "count": self.count,
            "seq": self.seq,
            "late_ticks": loop["late"],
            "skipped_ticks": loop["skipped"],
            "tick_errors": loop["tick_errors"],
            "max_lateness_ms": 1000.0 * loop["max_lateness_s"],
            "lateness_p99_ms": 1000.0 * loop["lateness_p99_s"],
            "us_per_tick": loop["step_mean_us"],
            "publish_errors": self.publish_errors,
            "robots": {rid: self.stats(rid) for rid in self.robot_ids},
        }

    # -- fabric ------------------------------------------------------------------------------
    def declare(self) -> None:
        """Declare, per robot, publisher, subscriber, queryable and liveliness token."""
        if self.session is None or self._declared:
            return
        import zenoh

        s = self.session
        self._services = ServiceInstances(s)
        for rid in self.robot_ids:
            # Not express: the states of one tick leave in one batch (one write instead of one
            # per robot; express puts cost 4x as much CPU with 24 robots).
            self._pubs.append(
                s.declare_publisher(
                    keys.robot_state(rid), express=False, congestion_control=zenoh.CongestionControl.DROP
                )
            )
            self._sources.append(source_info_of(self._pubs[-1]))
            self._subs.append(s.declare_subscriber(keys.robot_command(rid), zenoh.handlers.RingChannel(COMMAND_RING)))
            self._queryables.append(s.declare_queryable(keys.robot_info(rid), zenoh.handlers.FifoChannel(64)))
            self._tokens.append(s.liveliness().declare_token(keys.alive_robot(rid)))
        self._declared = True
        names = self.robot_ids[0] if self.count == 1 else f"{self.robot_ids[0]} ... {self.robot_ids[-1]}"
        log.info(
            "%d robot(s) %s (%s) on the fabric, %d joints, %.0f Hz",
            self.count,
            names,
            self.robot.name,
            self.n_joints,
            self.rate,
        )

    def _answer_queries(self, k: int, budget: int = 64) -> None:
        """Poll the info queryables of the robots whose turn it is at tick ``k``."""
        every = self._info_every
        for i in range(k % every, len(self._queryables), every):
            queryable = self._queryables[i]
            for _ in range(budget):
                try:
                    query = queryable.try_recv()
                except Exception:
                    break
                if query is None:
                    break
                try:
                    with query:  # leaving the block finalises the query (the querier stops waiting)
                        query.reply(keys.robot_info(self.robot_ids[i]), self._info_bytes[i])
                except Exception as exc:
                    log.debug("info reply failed: %s", exc)

    def stop(self) -> None:
        """Ask ``run`` to return (thread- and signal-safe)."""
        self._stop.set()

    def run(self, duration: float | None = None) -> None:
        """Step and publish at ``rate`` Hz until ``stop()`` (or ``duration`` seconds)."""
        self.declare()
        try:
            self.loop.run(self._stop, duration)
        finally:
            self.close()

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        if not self._declared:
            return
        self._declared = False
        for ent in (*self._tokens, *self._queryables, *self._subs, *self._pubs):
            try:
                ent.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %s", exc)
        self._tokens, self._queryables, self._subs, self._pubs, self._sources = [], [], [], [], []
        if self._services is not None:
            self._services.close()
        self.log_command_figures()
        st = self.stats()
        dropped = sum(r["dropped_total"] for r in st["robots"].values())
        log.info(
            "%d robot(s) stopped after %d ticks: %d late, %d skipped, max lateness %.2f ms, "
            "%d commands accepted, %d dropped",
            self.count,
            st["seq"],
            st["late_ticks"],
            st["skipped_ticks"],
            st["max_lateness_ms"],
            int(self.accepted.sum()),
            dropped,
        )
