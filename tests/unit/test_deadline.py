"""The deadline loop on a fake clock: absolute deadlines, catch-up, skips, counters, errors."""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import pytest

from server.realtime.deadline import LATENESS_EDGES_S, DeadlineLoop, histogram_quantile

P = 0.002


class FakeTime:
    """A clock that moves only when the loop waits or a step says it took time."""

    def __init__(self, t: float = 1000.0):
        self.t = t
        self.waits: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> bool:
        self.waits.append(seconds)
        self.t += seconds
        return False


def make(costs=None, n=100, fail_at=(), **kw):
    """A loop over ``n`` ticks; ``costs[k]`` is how long step k takes (in periods)."""
    ft = FakeTime()
    stop = threading.Event()
    calls: list[tuple[int, float, float]] = []

    def step(k, deadline):
        calls.append((k, deadline, ft.t))
        ft.t += P * (costs or {}).get(k, 0.0)
        if len(calls) >= n:
            stop.set()
        if k in fail_at:
            raise RuntimeError(f"boom {k}")

    loop = DeadlineLoop(P, step, clock=ft.now, wait=ft.sleep, **kw)
    return loop, ft, stop, calls


def test_steps_on_absolute_deadlines_and_waits_exactly_to_them():
    loop, ft, stop, calls = make(n=50)
    t0 = ft.t
    loop.run(stop)
    assert [c[0] for c in calls] == list(range(50))
    for k, deadline, started in calls:
        assert deadline == pytest.approx(t0 + k * P, abs=1e-12)
        assert started == pytest.approx(deadline, abs=1e-12)
    s = loop.stats()
    assert s["ticks"] == 50 and s["late"] == 0 and s["skipped"] == 0 and s["tick_errors"] == 0
    assert s["max_lateness_s"] == 0.0 and s["lateness_p99_s"] == 0.0
    assert all(w == pytest.approx(P) for w in ft.waits)


def test_a_small_lag_is_caught_up_without_re_basing():
    # Tick 10 takes 3.5 periods: ticks 10, 11, 12 finish after their next deadline, 13 is on time.
    loop, ft, stop, calls = make({10: 3.5}, n=40)
    t0 = ft.t
    loop.run(stop)
    ks = [c[0] for c in calls]
    assert ks == list(range(40))  # nothing skipped
    for k, deadline, _ in calls:
        assert deadline == pytest.approx(t0 + k * P, abs=1e-12)  # the schedule never moved
    started = {k: s for k, _, s in calls}
    assert started[11] == pytest.approx(t0 + 13.5 * P)  # at once after the slow tick
    assert started[14] == pytest.approx(t0 + 14 * P)  # back on the original grid
    s = loop.stats()
    assert s["late"] == 3 and s["skipped"] == 0
    assert s["max_lateness_s"] == pytest.approx(2.5 * P)
    assert s["busy_s"] == pytest.approx(3.5 * P)


def test_a_lag_beyond_max_catch_up_skips_the_missed_ticks_and_counts_them():
    loop, ft, stop, calls = make({5: 100.0}, n=20)
    t0 = ft.t
    loop.run(stop)
    ks = [c[0] for c in calls]
    assert ks[:6] == [0, 1, 2, 3, 4, 5]
    assert ks[6] == 105  # ticks 6..104 skipped; 105's deadline is the one that just passed
    assert calls[6][1] == pytest.approx(t0 + 105 * P) and calls[6][2] == pytest.approx(t0 + 105 * P)
    assert ks[7:] == list(range(106, 106 + len(ks) - 7))
    s = loop.stats()
    assert s["skipped"] == 99
    assert s["late"] == 1 + 99  # the slow tick and every skipped one
    assert s["ticks"] == 20
    assert s["late_share"] == pytest.approx(100 / 119)


def test_a_lag_up_to_max_catch_up_is_not_skipped():
    loop, ft, stop, calls = make({5: 20.0}, n=40, max_catch_up=25)
    loop.run(stop)
    assert [c[0] for c in calls] == list(range(40))
    assert loop.stats()["skipped"] == 0


def test_step_errors_are_counted_logged_rate_limited_and_never_stop_the_loop(caplog):
    fails = set(range(3, 3000, 2))
    loop, ft, stop, calls = make(n=3000, fail_at=fails, name="testloop")
    with caplog.at_level(logging.ERROR, logger="server.realtime.deadline"):
        loop.run(stop)
    s = loop.stats()
    assert s["ticks"] == 3000 and s["tick_errors"] == len(fails)
    lines = [r for r in caplog.records if "testloop: tick failed" in r.getMessage()]
    # 3000 ticks = 6 s of fake time, one report per 5 s at most
    assert 1 <= len(lines) <= 2
    assert "more since the last report" in lines[-1].getMessage() or len(lines) == 1


def test_p99_lateness_from_the_histogram():
    # Every 50th tick overruns its period by 0.3 ms: 2 % of the ticks are late by 0.3 ms,
    # 0.1 % by 0.5 ms.
    costs = {k: 1.0 + 0.3e-3 / P for k in range(0, 5000, 50)}
    costs.update({k: 1.0 + 0.5e-3 / P for k in range(25, 5000, 1000)})  # 0.1 % late by 0.5 ms
    loop, ft, stop, calls = make(costs, n=5000)
    loop.run(stop)
    s = loop.stats()
    assert s["late"] == 105
    assert s["max_lateness_s"] == pytest.approx(0.5e-3)
    assert 0.3e-3 <= s["lateness_p99_s"] <= 0.3e-3 * 1.07  # the upper edge of its bin
    assert loop.lateness_quantile(0.9999) == s["max_lateness_s"]  # an edge, capped at the largest seen
    assert loop.lateness_quantile(0.5) == 0.0


def test_histogram_quantile_matches_numpy_within_a_bin():
    rng = np.random.default_rng(1)
    lateness = np.concatenate([np.zeros(900), rng.uniform(1e-5, 5e-3, 100)])
    counts = [0] * (len(LATENESS_EDGES_S) + 2)
    import bisect

    for x in lateness:
        counts[0 if x <= 0 else 1 + bisect.bisect_left(LATENESS_EDGES_S, x)] += 1
    for q in (0.95, 0.99, 0.999):
        exact = float(np.quantile(lateness, q, method="inverted_cdf"))
        got = histogram_quantile(counts, LATENESS_EDGES_S, q)
        assert exact <= got <= exact * 10 ** (1 / 40) + 1e-15
    assert histogram_quantile(counts, LATENESS_EDGES_S, 0.5) == 0.0
    assert histogram_quantile([0] * len(counts), LATENESS_EDGES_S, 0.99) == 0.0
    over = [0] * len(counts)
    over[-1] = 1
    assert histogram_quantile(over, LATENESS_EDGES_S, 0.99) == math.inf


def test_duration_ends_the_run_and_stats_report_the_elapsed_time():
    ft = FakeTime()
    loop = DeadlineLoop(P, lambda k, d: None, clock=ft.now, wait=ft.sleep)
    loop.run(duration=1.0)
    s = loop.stats()
    assert s["ticks"] == 501  # ticks at 0, P, ..., 1.0 s
    assert s["elapsed_s"] == pytest.approx(1.0)
    assert not s["running"]
    assert set(s) == {
        "period_s",
        "ticks",
        "late",
        "skipped",
        "tick_errors",
        "late_share",
        "late_started",
        "overran",
        "max_lateness_s",
        "lateness_p99_s",
        "busy_s",
        "step_mean_us",
        "step_max_us",
        "elapsed_s",
        "running",
        "lateness_histogram",
    }
    # every tick run or skipped is in the histogram once (two readings give a window's figures)
    assert sum(s["lateness_histogram"]) == s["ticks"] + s["skipped"]


def test_a_wait_that_reports_stop_ends_the_loop():
    ft = FakeTime()
    ticks = []

    def wait(seconds):
        ft.t += seconds
        return len(ticks) >= 7

    DeadlineLoop(P, lambda k, d: ticks.append(k), clock=ft.now, wait=wait).run(threading.Event())
    assert ticks == list(range(7))


def test_the_default_wait_is_the_stop_event():
    stop = threading.Event()
    seen = []

    def step(k, deadline):
        seen.append(k)
        if len(seen) == 3:
            stop.set()

    # real clock, tiny period: returns right after the third step (on a loaded machine a stall
    # of 25 periods skips ticks, so the third step's k may be more than 2)
    DeadlineLoop(1e-4, step).run(stop)
    assert len(seen) == 3 and seen == sorted(set(seen))


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "1"])
def test_bad_periods_are_refused(bad):
    with pytest.raises(ValueError, match="period"):
        DeadlineLoop(bad, lambda k, d: None)


def test_a_late_tick_is_told_apart_by_its_cause_a_long_step_or_a_late_start():
    # step 10 takes 1.2 periods: it overran; step 11 then starts 0.2 periods late (under half a
    # period: not a late start). Step 20 takes 2.7 periods: step 21 starts 1.7 periods late and
    # step 22 0.7 periods late (both late starts); step 23 is on time again.
    loop, ft, stop, calls = make(costs={10: 1.2, 20: 2.7}, n=40)
    loop.run(stop)
    s = loop.stats()
    assert s["overran"] == 2
    assert s["late_started"] == 2
    starts = {k: (started - deadline) / P for k, deadline, started in calls}
    assert starts[11] == pytest.approx(0.2) and starts[21] == pytest.approx(1.7) and starts[22] == pytest.approx(0.7)
    assert starts[23] == pytest.approx(0.0)
