"""The figures of one ROS 2 link: state rate, age of the last state, drops by cause.

Every dropped message is counted under one cause of ``LINK_DROP_CAUSES``
(``server.wire.protocol``) and logged once per cause (the counts go on in ``snapshot()``, which
the driver's info reply, ``GET /api/robots`` and ``/metrics`` show).
"""

from __future__ import annotations

import logging
import math
import time

from server.wire.protocol import LINK_DROP_CAUSES

log = logging.getLogger(__name__)

#: The state rate is the count of states over windows of this length, s.
RATE_WINDOW_S = 1.0
#: A flapping link logs its silences at most this often (s).
SILENCE_LOG_PERIOD_S = 5.0


class LinkStats:
    """Counters of one link (one thread writes them: the driver's).

    Parameters
    ----------
    robot_id : str
        For the log lines.
    clock : callable
        Monotonic clock, seconds.
    """

    def __init__(self, robot_id: str, clock=time.monotonic):
        self.robot_id = robot_id
        self._clock = clock
        self.dropped = dict.fromkeys(LINK_DROP_CAUSES, 0)
        self.states = 0
        self.commands_sent = 0
        self.last_state_at: float | None = None
        self.rate_hz: float | None = None
        self._window_start = clock()
        self._window_count = 0
        self.silences = 0
        self._silence_logged_at, self._silence_logged = -math.inf, 0

    def drop(self, cause: str, detail: str) -> None:
        """Count one dropped message; the first of each cause is logged."""
        if cause not in self.dropped:
            cause = "cdr" if cause not in LINK_DROP_CAUSES else cause
        self.dropped[cause] += 1
        if self.dropped[cause] == 1:
            log.warning(
                "robot %s: dropped a message (%s): %s (logged once per cause; the counts are in "
                "GET /api/robots and /metrics)",
                self.robot_id,
                cause,
                str(detail)[:200],
            )

    def state(self, now: float) -> None:
        """Count one accepted joint state received at ``now``."""
        self.states += 1
        self.last_state_at = now
        self._window_count += 1
        elapsed = now - self._window_start
        if elapsed >= RATE_WINDOW_S:
            self.rate_hz = self._window_count / elapsed
            self._window_start, self._window_count = now, 0

    def age(self, now: float | None = None) -> float | None:
        """Seconds since the last accepted state (None before the first)."""
        if self.last_state_at is None:
            return None
        return max(0.0, (self._clock() if now is None else now) - self.last_state_at)

    def silent(self, now: float, topic: str) -> None:
        """The states on ``topic`` stopped: counted, logged (at most every
        ``SILENCE_LOG_PERIOD_S``); the rate is unknown until a window is full again."""
        self.rate_hz = None
        self._window_start, self._window_count = self._clock(), 0
        self.silences += 1
        if now - self._silence_logged_at < SILENCE_LOG_PERIOD_S:
            return
        more = self.silences - self._silence_logged - 1
        log.warning(
            "robot %s: no valid joint state on %s for %.0f ms: commands stopped, robot off the "
            "coach fabric until its states come back%s",
            self.robot_id,
            topic,
            1000 * (self.age(now) or 0.0),
            f" ({more} more silences since the last report)" if more else "",
        )
        self._silence_logged_at, self._silence_logged = now, self.silences

    def snapshot(self) -> dict:
        """The fields of ``RobotLink`` this object knows (rate, age, counts)."""
        rate = self.rate_hz
        age = self.age()
        if rate is not None and age is not None and age > RATE_WINDOW_S:
            rate = 0.0  # no state for longer than a window
        return {
            "state_rate_hz": None if rate is None else round(rate, 1),
            "state_age_s": None if age is None else round(age, 4),
            "states": self.states,
            "commands_sent": self.commands_sent,
            "dropped": dict(self.dropped),
        }
