"""The simulated robots of one process (``dmp-coach sim``).

One ``RobotSimulator`` hosts ``count`` robots of one model (``--count``; one by default), each
its own robot on the Zenoh fabric, stepped together by one ``DeadlineLoop`` thread. For every
robot id it

- subscribes ``coach/robot/<rid>/command`` (``CommandPayload``) and follows the latest valid
  command with a velocity-saturated tracking model that keeps every joint inside its position
  limits and every joint speed within its velocity limit (``robot_sim.tracking``);
- publishes ``coach/robot/<rid>/state`` (``StatePayload``: seq, t, q, qd and the end-effector
  position x from Pinocchio) at ``rate`` Hz on absolute deadlines (``server.realtime``: small
  lags are caught up, a lag of more than 25 periods is skipped and counted);
- answers the queryable ``coach/robot/<rid>/info`` (``RobotInfo``; ``model`` is the robot's
  canonical name, so ``load_robot(info.model)`` rebuilds it), polled about every
  ``INFO_POLL_S`` (50 ms), the robots' polls spread over the ticks;
- declares the liveliness token ``coach/alive/robot/<rid>`` while it runs
  (``robot_sim.entities``).

The per-sample Python cost is kept low: commands wait in a zenoh ``RingChannel(COMMAND_RING)``
per robot (no Python callback per sample) and are read with ``try_recv`` at the start of each
tick (``robot_sim.intake``); they are checked by ``parse_command`` (``orjson``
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
that position (what a real driver's safe stop does; docs/simulator.md, "Braking";
``robot_sim.braking``).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Sequence

import numpy as np

from robot_sim.braking import SafeStop
from robot_sim.entities import FabricEntities, robot_infos
from robot_sim.intake import PER_TICK_COLUMNS, CommandIntake
from robot_sim.tracking import TrackingModel
from server.realtime import DeadlineLoop
from server.wire import keys
from server.wire.keys import MAX_ROBOTS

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
DEFAULT_KP = 50.0  # 1/s: 20 ms time constant of the position error
HOLD_AFTER_S = 0.1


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


def initial_position(robot, q0=None) -> np.ndarray:
    """``q0`` (``n_joints`` finite positions, clamped to the limits), else ``default_q0``."""
    if q0 is None:
        return default_q0(robot)
    n = robot.n_joints
    q = np.asarray(q0, dtype=float).ravel()
    if q.shape != (n,) or not np.all(np.isfinite(q)):
        raise ValueError(f"q0 must be {n} finite joint positions, got {np.asarray(q0).tolist()}")
    return robot.clamp(q)


def check_robot_ids(ids: list[str]) -> None:
    """Raise ValueError unless ``ids`` are 1 to ``MAX_ROBOTS`` distinct, valid robot ids."""
    if not 1 <= len(ids) <= MAX_ROBOTS:
        raise ValueError(f"count must be within [1, {MAX_ROBOTS}], got {len(ids)}")
    for rid in ids:
        keys.check_id(rid)
    if len(set(ids)) != len(ids):
        raise ValueError("robot ids must be distinct")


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
        Simulation and state rate, Hz (``robot_sim.tracking.MIN_RATE_HZ`` .. ``MAX_RATE_HZ``).
    q0 : array_like, optional
        Initial joint positions of every robot (default ``default_q0``), clamped.
    kp, hold_after_s : float
        Tracking gain (1/s) and hold timeout (s).
    clock : callable
        Monotonic clock of the loop and of command receipt.
    active_joints : sequence of str, optional
        The joints a session moves (``--joints``, announced in the info).
    replay : robot_sim.replay.Replay, optional
        Followed by every robot while no service commands it (``--replay``).

    The parts: ``tracking`` (the tracking model: limits, rate, gain), ``commands`` (each
    robot's latest command and the counts of what came), ``braking`` (the hold state and the
    safe stop) and ``fabric`` (the zenoh entities, declared by ``run``).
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
        check_robot_ids(ids)
        self.tracking = model = TrackingModel(robot, rate, kp)  # checks rate and kp
        self.robot = robot
        self.replay = replay  # robot_sim.replay.Replay: followed while no service commands
        self.robot_ids = ids
        self._index = {rid: i for i, rid in enumerate(ids)}
        self.session = session
        self._clock = clock
        m, q = len(ids), initial_position(robot, q0)
        self.q = np.tile(q, (m, 1))
        self.qd = np.zeros((m, robot.n_joints))
        self.x = np.tile(robot.ee_position(q), (m, 1))
        self.braking = SafeStop(model, m, hold_after_s)
        self.seq = 0
        self.t0 = clock()
        self.t = 0.0
        self.commands = CommandIntake(ids, self.q, clock, self.t0)
        self._stop = threading.Event()
        self.loop = DeadlineLoop(model.period, self._tick, clock=clock, name=f"sim {ids[0]}")
        self.fabric = FabricEntities(robot_infos(robot, ids, model, active), model.rate)
        self._state_format = state_format(robot.n_joints)

    @property
    def count(self) -> int:
        """Robots in this process."""
        return len(self.robot_ids)

    @property
    def n_joints(self) -> int:
        """Joints of the model."""
        return self.robot.n_joints

    @property
    def rate(self) -> float:
        """Simulation and state rate, Hz."""
        return self.tracking.rate

    @property
    def period(self) -> float:
        """Simulation period, s."""
        return self.tracking.period

    def index(self, robot_id: str) -> int:
        """Row of ``robot_id`` in the state arrays."""
        return self._index[robot_id]

    # -- commands ----------------------------------------------------------------------------
    def on_command(self, data, i: int = 0, now: float | None = None) -> bool:
        """Validate one raw command for robot ``i``; keep it as its latest if valid. Never raises."""
        return self.commands.on_command(data, i, now)

    def command_figures(self) -> dict:
        """Commands per robot tick since the start (``CommandIntake.figures``)."""
        return self.commands.figures()

    # -- simulation --------------------------------------------------------------------------
    def step(self, now: float | None = None) -> list[bytes]:
        """Advance every robot one period; returns their state payloads (``StatePayload`` JSON)."""
        now = self._clock() if now is None else now
        commands, model, braking = self.commands, self.tracking, self.braking
        q_cmd, qd_cmd = commands.clamped(model.lower, model.upper, model.vmax)
        hold_after_s = braking.hold_after_s
        age = now - commands.received
        fresh = age <= hold_after_s
        # a tick without a new command steps on the command's own time (first-order hold)
        lead = np.clip(age, 0.0, hold_after_s)[:, None]
        target, ff = q_cmd + qd_cmd * lead, qd_cmd
        if self.replay is not None and not fresh.all():  # --replay: uncommanded robots play it (robot_sim/replay.py)
            ff, idle = ff.copy(), ~fresh
            target[idle], ff[idle] = self.replay.at(now - self.t0)
            fresh = np.ones_like(fresh)
        # Every input is finite (validated on receipt / at construction): no per-tick check.
        q, qd = model.step(self.q, target, ff)
        braking.apply(fresh, self.q, self.qd, q, qd)
        self.q, self.qd = q, qd
        fk = self.robot.ee_position_unchecked
        x = self.x
        for i in range(len(x)):
            x[i] = fk(q[i])
        self.seq += 1
        self.t = t = now - self.t0
        head = (self.seq, t)
        fmt = self._state_format
        return [(fmt % (head + tuple(row))).encode() for row in np.hstack((q, qd, x)).tolist()]

    def _tick(self, k: int, deadline: float) -> None:
        now = self._clock()
        commands, fabric = self.commands, self.fabric
        commands.take(now)
        fabric.publish(self.step(now))
        fabric.answer_queries(k)
        if commands.figures_due(now):
            self.log_command_figures()

    def log_command_figures(self) -> None:
        """One ``sim stats {JSON}`` log line: :meth:`command_figures` (read by the benchmarks)."""
        log.info("sim stats %s", json.dumps(self.command_figures(), separators=(",", ":")))

    def stats(self, robot_id: str | None = None) -> dict:
        """Counters of one robot (``robot_id``), or of the process with ``robots`` per id."""
        if robot_id is not None:
            i, commands = self.index(robot_id), self.commands
            drops = dict(commands.dropped.counts[i])
            return {
                "robot_id": robot_id,
                "seq": self.seq,
                "accepted": int(commands.accepted[i]),
                "dropped": drops,
                "dropped_total": sum(drops.values()),
                "holding": bool(self.braking.holding[i]),
                "commands_per_tick": dict(zip(PER_TICK_COLUMNS, map(int, commands.commands_per_tick[i]))),
                "superseded": int(commands.superseded[i]),
                "fence": commands.fences[i].highest,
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
            "publish_errors": self.fabric.publish_errors,
            "robots": {rid: self.stats(rid) for rid in self.robot_ids},
        }

    # -- fabric ------------------------------------------------------------------------------
    def declare(self) -> None:
        """Declare, per robot, publisher, subscriber, queryable and liveliness token."""
        fabric = self.fabric
        if self.session is None or fabric.declared:
            return
        fabric.declare(self.session)
        self.commands.rings, self.commands.services = fabric.subscribers, fabric.services
        names = self.robot_ids[0] if self.count == 1 else f"{self.robot_ids[0]} ... {self.robot_ids[-1]}"
        log.info(
            "%d robot(s) %s (%s) on the fabric, %d joints, %.0f Hz",
            self.count,
            names,
            self.robot.name,
            self.n_joints,
            self.rate,
        )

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
        if not self.fabric.declared:
            return
        self.fabric.close()
        self.commands.rings = []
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
            int(self.commands.accepted.sum()),
            dropped,
        )
