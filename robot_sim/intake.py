"""The simulated robots' command intake: what each robot takes from its command subscriber.

Commands per tick (docs/simulator.md, "Commands per robot tick"): the service's 500 Hz loop
and the robot's drift against each other, so a tick finds zero, one or several new commands
(a ``RingChannel(COMMAND_RING)`` per robot, read with ``try_recv``: no Python callback per
sample). Every command of a tick is checked and counted; the newest valid one is followed
(older ones of the same tick are superseded, counted).

Input safety: a command is accepted only if it comes from a running coaching service (its
``source_info`` names the zenoh id of a session holding a ``coach/alive/service/<sid>/<zid>``
token, docs/security.md) and passes ``parse_command`` and the robot's ``CommandFence``;
anything else is dropped, counted per robot and reason and logged at a limited rate.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from server.wire.fabric import source_zid
from server.wire.protocol import ProtocolError
from server.wire.robot_io import DROP_REASONS, CommandFence, CommandRejected, parse_command

log = logging.getLogger(__name__)

#: Commands a robot's subscriber keeps between two ticks (older ones are lost, counted as superseded).
COMMAND_RING = 8
#: Columns of ``commands_per_tick``: ticks with 0, 1, 2 and 3 or more new commands.
PER_TICK_COLUMNS = ("0", "1", "2", "3+")
#: How often the process logs its commands-per-tick figures (``sim stats`` line, JSON), s.
STATS_LOG_S = 60.0
DROP_LOG_PERIOD_S = 5.0


class DroppedCommands:
    """Dropped commands, counted per robot and reason (``counts[i]``), logged at most once per
    ``DROP_LOG_PERIOD_S`` (the others counted towards the next report)."""

    def __init__(self, robot_ids: list[str]):
        self.robot_ids = robot_ids
        self.counts = [dict.fromkeys(DROP_REASONS, 0) for _ in robot_ids]
        self._logged_at = -np.inf
        self._pending = 0

    def count(self, i: int, reason: str, exc: Exception) -> None:
        """Count a command of robot ``i`` dropped for ``reason`` (``exc`` says why)."""
        self.counts[i][reason] += 1
        now = time.monotonic()
        if now - self._logged_at >= DROP_LOG_PERIOD_S:
            more = f" (+{self._pending} more since the last report)" if self._pending else ""
            self._logged_at = now
            self._pending = 0
            log.warning("robot %s: dropped a command (%s): %s%s", self.robot_ids[i], reason, str(exc)[:200], more)
        else:
            self._pending += 1


class CommandIntake:
    """The latest accepted command of each of ``count`` robots, and the counts of what came.

    Parameters
    ----------
    robot_ids : list of str
        The robots, in the order of the state arrays.
    q : numpy.ndarray
        ``(count, n_joints)`` initial positions: the command until one is accepted (never
        received: the receipt time is -inf, so the robot holds).
    clock : callable
        Monotonic clock of command receipt.
    started : float
        When the robots started (``clock``'s time): the figures are first logged
        ``STATS_LOG_S`` later.

    ``rings`` are the robots' command subscribers (``RingChannel(COMMAND_RING)``, set when the
    process joins the fabric) and ``services`` the live coaching services' zenoh ids
    (``ServiceInstances``; None: every source is taken).
    """

    def __init__(self, robot_ids: list[str], q: np.ndarray, clock, started: float):
        m, n = q.shape
        self.robot_ids = robot_ids
        self.n_joints = n
        self._clock = clock
        # as received (clamped by ``clamped``, all robots at once), and clamped
        self.q_raw, self.qd_raw = q.copy(), np.zeros((m, n))
        self.q_cmd, self.qd_cmd = q.copy(), np.zeros((m, n))
        self.seq = np.zeros(m, dtype=np.int64)
        self.received = np.full(m, -np.inf)
        self.accepted = np.zeros(m, dtype=np.int64)
        # ticks with 0, 1, 2, 3+ new valid commands, per robot; commands superseded in their tick
        self.commands_per_tick = np.zeros((m, len(PER_TICK_COLUMNS)), dtype=np.int64)
        self.superseded = np.zeros(m, dtype=np.int64)
        self.dropped = DroppedCommands(robot_ids)
        #: per robot, the highest fencing number its commands carried (docs/fleet.md)
        self.fences = [CommandFence() for _ in range(m)]
        self.rings: list = []
        self.services = None
        self._figures_logged_at = started

    def on_command(self, data, i: int = 0, now: float | None = None) -> bool:
        """Validate one raw command for robot ``i``; keep it as its latest if valid. Never raises."""
        try:
            q, qd, seq, fence = parse_command(data, self.n_joints)
        except CommandRejected as exc:
            self.dropped.count(i, exc.reason, exc)
            return False
        except Exception as exc:  # anything unexpected from a hostile payload
            self.dropped.count(i, "error", exc)
            return False
        if not self.fences[i].admit(fence):  # from a service whose ownership has ended
            self.dropped.count(i, "fence", ProtocolError(f"fence {fence} is older than {self.fences[i].highest}"))
            return False
        try:
            self.q_raw[i] = q
            self.qd_raw[i] = qd
        except (ValueError, TypeError, OverflowError) as exc:  # pragma: no cover - checked above
            self.dropped.count(i, "error", exc)
            return False
        self.seq[i] = seq
        self.received[i] = self._clock() if now is None else now
        self.accepted[i] += 1
        return True

    def take(self, now: float) -> None:
        """Every command that arrived since the last tick, oldest first: each is checked and
        counted, the newest valid one is followed (``commands_per_tick``, ``superseded``)."""
        last = len(PER_TICK_COLUMNS) - 1
        for i, sub in enumerate(self.rings):
            taken = 0
            for _ in range(COMMAND_RING):
                try:
                    sample = sub.try_recv()
                except Exception as exc:  # a closed session during shutdown
                    self.dropped.count(i, "error", exc)
                    break
                if sample is None:
                    break
                taken += self._take_sample(sample, i, now)
            self.commands_per_tick[i, min(taken, last)] += 1
            if taken > 1:
                self.superseded[i] += taken - 1

    def _take_sample(self, sample, i: int, now: float) -> bool:
        services = self.services
        if services is not None and source_zid(sample) not in services:
            reason = f"not from a running coaching service (source {source_zid(sample)})"
            self.dropped.count(i, "source", ProtocolError(reason))
            return False
        try:
            data = sample.payload.to_bytes()
        except Exception as exc:
            self.dropped.count(i, "error", exc)
            return False
        return self.on_command(data, i, now)

    def clamped(self, lower, upper, vmax) -> tuple[np.ndarray, np.ndarray]:
        """Every robot's latest command, ``q`` clamped to the position limits and ``qd`` to the
        velocity limits (``(count, n_joints)`` each, overwritten next tick)."""
        np.clip(self.q_raw, lower, upper, out=self.q_cmd)
        np.clip(self.qd_raw, -vmax, vmax, out=self.qd_cmd)
        return self.q_cmd, self.qd_cmd

    def figures(self) -> dict:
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

    def figures_due(self, now: float) -> bool:
        """True once every ``STATS_LOG_S``: time to log :meth:`figures` again."""
        if now - self._figures_logged_at < STATS_LOG_S:
            return False
        self._figures_logged_at = now
        return True
