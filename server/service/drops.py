"""The service-wide dropped inputs: counted by reason, logged at most every 2 s.

Any thread counts and logs here (zenoh callbacks, the RPC workers, the info queries); the
counts are the ``drops`` of the ``health`` RPC. A session's own drops are its runtime's.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter

log = logging.getLogger(__name__)

#: Seconds between two warnings of dropped inputs (the drops between are counted in the next).
LOG_EVERY_S = 2.0


class Drops:
    """Counted and throttled-logged dropped inputs (``count``, ``log``, ``counts``)."""

    def __init__(self, clock=time.monotonic):
        self._counts: Counter = Counter()
        self._lock = threading.Lock()
        self._clock = clock
        self._logged_at = 0.0
        self._suppressed = 0

    def count(self, reason: str) -> None:
        """Count a dropped input under ``reason``."""
        with self._lock:
            self._counts[reason] += 1

    def log(self, message: str) -> None:
        """Warn with ``message``, or count it towards the next warning when one was made < 2 s ago."""
        with self._lock:
            now = self._clock()
            if now - self._logged_at < LOG_EVERY_S:
                self._suppressed += 1
                return
            extra = f" (+{self._suppressed} more dropped since)" if self._suppressed else ""
            self._logged_at, self._suppressed = now, 0
        log.warning("%s%s", message[:300], extra)

    def counts(self) -> dict[str, int]:
        """The counts by reason (a copy)."""
        with self._lock:
            return dict(self._counts)
