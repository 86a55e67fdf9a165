"""A periodic loop on absolute deadlines, with the counters an operator needs.

``DeadlineLoop(period, step).run(stop)`` calls ``step(k, deadline)`` once per period, where
``deadline = t0 + k * period`` is the absolute start time of tick ``k`` on the loop's clock.
The schedule is never re-based for small lags: a tick that starts late is run at once and the
following ones catch up (so the mean rate stays exact). Only a lag of more than
``max_catch_up`` periods (a suspended process, a swap storm) skips the missed ticks: they are
counted as skipped *and* late, and the loop goes on with the latest deadline that has passed.

A tick is *late* when its step finishes after the next deadline (its output is then not ready
when the next period begins). Its *lateness* is ``finish - (deadline + period)``, zero for a
tick on time. Latenesses go into a fixed histogram (geometric bins, 40 per decade from 1 us),
so the p99 costs one ``bisect`` per tick and its reading is the upper edge of its bin (at most
6 % above the true value, and never above the largest lateness).

An exception raised by ``step`` is counted (``tick_errors``) and logged at a limited rate
(:class:`TickErrors`); it never ends the loop.

The clock and the wait are injected so that tests drive the loop with a fake clock::

    loop = DeadlineLoop(0.002, step, clock=fake.now, wait=fake.sleep)
    loop.run(stop)            # returns when ``stop`` is set (or after ``duration``)
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
import time
from typing import Callable

log = logging.getLogger(__name__)

#: Lags longer than this many periods are skipped instead of caught up.
MAX_CATCH_UP = 25
#: At most one log line per this many seconds for exceptions raised by ``step``.
ERROR_LOG_PERIOD_S = 5.0

_BINS_PER_DECADE = 40
_FIRST_EDGE_S = 1e-6
_DECADES = 8  # 1 us ... 100 s
#: Upper edges of the lateness histogram; bin 0 holds the ticks on time (lateness <= 0).
LATENESS_EDGES_S = tuple(_FIRST_EDGE_S * 10.0 ** (i / _BINS_PER_DECADE) for i in range(_BINS_PER_DECADE * _DECADES + 1))


def histogram_quantile(counts, edges, q: float) -> float:
    """The upper edge of the bin holding quantile ``q`` of a lateness histogram.

    Parameters
    ----------
    counts : sequence of int
        ``len(edges) + 2`` counts: on time, then one per bin ``(edges[i-1], edges[i]]``
        (the first from 0), then the overflow above ``edges[-1]``.
    edges : sequence of float
        Increasing upper bin edges, seconds.
    q : float
        Quantile in [0, 1].

    Returns
    -------
    float
        0.0 when the quantile falls among the ticks on time, ``inf`` in the overflow bin,
        else the upper edge of its bin, seconds.
    """
    total = sum(counts)
    if total == 0:
        return 0.0
    rank = q * total
    seen = 0
    for i, c in enumerate(counts):
        seen += c
        if seen >= rank and c > 0:
            if i == 0:
                return 0.0
            return edges[i - 1] if i - 1 < len(edges) else math.inf
    return math.inf  # pragma: no cover - unreachable: the counts sum to total


class TickErrors:
    """The exceptions a loop's step raised: counted, logged at most once per ``period_s``.

    The first one is logged with its traceback; a later report says how many were not logged
    since the one before.

    Parameters
    ----------
    name : str
        The loop's name, in every log line.
    period_s : float, optional
        At most one log line per this many seconds (default ``ERROR_LOG_PERIOD_S``).
    """

    def __init__(self, name: str, period_s: float = ERROR_LOG_PERIOD_S):
        self.name = name
        self.period_s = period_s
        self.count = 0
        self._logged_at = -math.inf
        self._unlogged = 0

    def failed(self, exc: Exception, now: float) -> None:
        """Count ``exc``, raised by the step at ``now`` (the loop's clock); log it at the limited rate."""
        self.count += 1
        if now - self._logged_at >= self.period_s:
            more = f" (+{self._unlogged} more since the last report)" if self._unlogged else ""
            log.error(
                "%s: tick failed: %s: %s%s",
                self.name,
                type(exc).__name__,
                exc,
                more,
                exc_info=self._unlogged == 0 and self.count == 1,
            )
            self._logged_at = now
            self._unlogged = 0
        else:
            self._unlogged += 1


class DeadlineLoop:
    """Call ``step(k, deadline)`` every ``period`` seconds on absolute deadlines.

    Parameters
    ----------
    period : float
        Seconds between deadlines (positive, finite).
    step : callable
        ``step(k, deadline)``: ``k`` the tick index (skipped ticks included), ``deadline``
        its scheduled start on ``clock``. Its return value is ignored; exceptions are counted.
    clock : callable, optional
        Monotonic clock in seconds (default ``time.monotonic``).
    wait : callable, optional
        ``wait(seconds) -> bool`` sleeps up to ``seconds`` and returns True when the loop
        must stop (the ``wait`` method of a ``threading.Event``). Default: the ``wait`` of the
        event given to ``run``.
    max_catch_up : int, optional
        Lags above this many periods are skipped (default 25).
    name : str, optional
        Used in log messages.
    """

    def __init__(
        self,
        period: float,
        step: Callable[[int, float], object],
        *,
        clock: Callable[[], float] = time.monotonic,
        wait: Callable[[float], bool] | None = None,
        max_catch_up: int = MAX_CATCH_UP,
        name: str = "loop",
    ):
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive number of seconds, got {period!r}")
        if int(max_catch_up) < 1:
            raise ValueError(f"max_catch_up must be at least 1, got {max_catch_up!r}")
        self.period = float(period)
        self.step = step
        self.clock = clock
        self.wait = wait
        self.max_catch_up = int(max_catch_up)
        self.name = name
        self.ticks = 0
        self.late = 0
        self.skipped = 0
        self.errors = TickErrors(name)
        self.late_started = 0  # ticks whose step began more than half a period after its deadline
        self.overran = 0  # ticks whose step took longer than a period
        self.max_lateness = 0.0
        self.busy = 0.0
        self.max_step = 0.0
        self._hist = [0] * (len(LATENESS_EDGES_S) + 2)
        self._started: float | None = None
        self._last: float | None = None
        self.running = False

    # -- bookkeeping -------------------------------------------------------------------------
    def _record(self, lateness: float, n: int = 1) -> None:
        if lateness <= 0.0:
            self._hist[0] += n
            return
        self.late += n
        if lateness > self.max_lateness:
            self.max_lateness = lateness
        self._hist[1 + bisect.bisect_left(LATENESS_EDGES_S, lateness)] += n

    # -- the loop ----------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> None:
        """Run until ``stop`` is set (or ``wait`` returns True, or ``duration`` seconds)."""
        stop = stop if stop is not None else threading.Event()
        wait = self.wait if self.wait is not None else stop.wait
        clock, period, step = self.clock, self.period, self.step
        limit = self.max_catch_up * period
        t0 = clock()
        end = math.inf if duration is None else t0 + float(duration)
        self._started = t0
        self.running = True
        k = 0
        try:
            while not stop.is_set():
                deadline = t0 + k * period
                now = clock()
                if now < deadline:
                    if wait(deadline - now) or stop.is_set():
                        break
                    continue  # re-read the clock: a wait may end early
                lag = now - deadline
                if lag > 0.5 * period:
                    self.late_started += 1
                if lag > limit:
                    missed = int(lag // period)
                    self.skipped += missed
                    self._record(lag, missed)
                    k += missed
                    deadline = t0 + k * period
                try:
                    step(k, deadline)
                except Exception as exc:  # a bad tick must not end the loop
                    self.errors.failed(exc, now)
                done = clock()
                busy = done - now
                self.busy += busy
                if busy > period:
                    self.overran += 1
                if busy > self.max_step:
                    self.max_step = busy
                self.ticks += 1
                self._record(done - (deadline + period))
                self._last = done
                k += 1
                if done >= end:
                    break
        finally:
            self.running = False

    # -- reading -----------------------------------------------------------------------------
    def lateness_quantile(self, q: float) -> float:
        """Quantile ``q`` of the lateness of every tick so far (skipped ones included), s.

        The upper edge of its histogram bin, but never above the largest lateness seen.
        """
        return min(histogram_quantile(list(self._hist), LATENESS_EDGES_S, q), self.max_lateness)

    def stats(self) -> dict:
        """Counters and timings so far (safe to call from another thread).

        Returns
        -------
        dict
            ``period_s``; ``ticks`` (steps run); ``late`` (ticks that finished after the next
            deadline, skipped ones included); ``skipped``; ``tick_errors``; ``late_share``
            (``late / (ticks + skipped)``); ``late_started`` (steps that began more than half a
            period after their deadline: the thread woke late) and ``overran`` (steps longer
            than a period), the two causes of a late tick; ``max_lateness_s``; ``lateness_p99_s``;
            ``busy_s`` (seconds spent in ``step``); ``step_mean_us``; ``step_max_us``;
            ``elapsed_s`` (since ``run`` began, to the last tick); ``running``;
            ``lateness_histogram`` (the counts of :func:`histogram_quantile`, bins
            ``LATENESS_EDGES_S``: two readings give the figures of the time between them).
        """
        ticks, skipped = self.ticks, self.skipped
        elapsed = 0.0
        if self._started is not None and self._last is not None:
            elapsed = self._last - self._started
        return {
            "period_s": self.period,
            "ticks": ticks,
            "late": self.late,
            "skipped": skipped,
            "tick_errors": self.errors.count,
            "late_share": self.late / max(ticks + skipped, 1),
            "late_started": self.late_started,
            "overran": self.overran,
            "max_lateness_s": self.max_lateness,
            "lateness_p99_s": self.lateness_quantile(0.99),
            "busy_s": self.busy,
            "step_mean_us": 1e6 * self.busy / max(ticks, 1),
            "step_max_us": 1e6 * self.max_step,
            "elapsed_s": elapsed,
            "running": self.running,
            "lateness_histogram": list(self._hist),
        }
