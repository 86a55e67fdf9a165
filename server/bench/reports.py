"""What the stack's processes report of themselves, as a benchmark's figures.

The sims' ``sim stats`` log lines (each robot's commands per tick since its sim started), and
the differences over a measured window between two readings of the sessions' counters
(``session.list``) and of the service scheduler's ``health`` (``bench scale``, ``bench soak``).
"""

from __future__ import annotations

import json
import math
import re

from server.realtime.deadline import LATENESS_EDGES_S, histogram_quantile

_SIM_STATS = re.compile(r"sim stats (\{.*\})")


def sim_command_figures(log_text: str) -> dict[str, dict]:
    """Each robot's commands per tick from the last ``sim stats`` line its sim logged."""
    robots: dict[str, dict] = {}
    for m in _SIM_STATS.finditer(log_text):
        try:
            figures = json.loads(m.group(1))
        except ValueError:
            continue
        for rid in figures.get("robots", {}):
            robots[rid] = {k: figures.get(k) for k in ("ticks", "commands_per_tick", "fresh_share", "superseded")}
    return robots


def command_summary(robots: dict[str, dict]) -> dict:
    """The robots' commands per tick together: ticks with 0, 1, 2, 3+ new commands, the share
    with at least one (``fresh_share``), superseded commands, and the robot with the least."""
    columns = ("0", "1", "2", "3+")
    total = {c: sum((r.get("commands_per_tick") or {}).get(c, 0) for r in robots.values()) for c in columns}
    ticks = sum(total.values())
    worst = min(robots, key=lambda rid: robots[rid].get("fresh_share") or 0.0, default=None)
    return {
        "ticks": ticks,
        "commands_per_tick": total,
        "fresh_share": round(1 - total["0"] / ticks, 6) if ticks else None,
        "superseded": sum(r.get("superseded") or 0 for r in robots.values()),
        "least_fresh": None if worst is None else {"robot_id": worst, "fresh_share": robots[worst].get("fresh_share")},
    }


def session_window(before: dict[str, dict], after: dict[str, dict]) -> dict:
    """The sessions' ticks, skipped and late ticks over the window between two ``session.list``
    readings (by robot id), the late share of the ticks due, and the worst lateness p99 and
    maximum the sessions report."""
    ticks = late = skipped = 0
    p99 = worst = None
    for rid, a in after.items():
        b = before.get(rid, {})
        ticks += a.get("ticks", 0) - b.get("ticks", 0)
        late += a.get("late_ticks", 0) - b.get("late_ticks", 0)  # skipped ticks count as late
        skipped += (a.get("counters") or {}).get("skipped_ticks", 0) - (b.get("counters") or {}).get("skipped_ticks", 0)
        if a.get("lateness_p99_ms") is not None:
            p99 = max(p99 or 0.0, float(a["lateness_p99_ms"]))
        if a.get("max_lateness_ms") is not None:
            worst = max(worst or 0.0, float(a["max_lateness_ms"]))
    due = ticks + skipped
    return {
        "session_ticks": ticks,
        "skipped_ticks": skipped,
        "late_ticks": late,
        "late_share": late / due if due else None,
        "lateness_p99_ms": p99,
        "max_lateness_ms": worst,
    }


def scheduler_window(before: dict | None, after: dict | None) -> dict:
    """The service scheduler's figures over the window between two ``health`` readings: the
    time per session-tick (wall and the scheduler thread's CPU) and per stage, the loop's counts
    of late starts and overruns, and the lateness p99 and worst bin from its histogram. Empty
    when the service did not answer."""
    if not isinstance(before, dict) or not isinstance(after, dict):
        return {}
    n = after.get("session_ticks", 0) - before.get("session_ticks", 0)

    def per_tick(a, b) -> float | None:  # a mean per session-tick over the window
        if a is None or b is None or n <= 0:
            return None
        return (a * after["session_ticks"] - b * before["session_ticks"]) / n

    stages_a, stages_b = after.get("stage_us_per_session_tick") or {}, before.get("stage_us_per_session_tick") or {}
    loop = {k: after.get(k, 0) - before.get(k, 0) for k in ("ticks", "late", "late_started", "overran")}
    out = {
        "service_us_per_session_tick": per_tick(after.get("us_per_session_tick"), before.get("us_per_session_tick")),
        # the scheduler thread's CPU time of it (the rest: waiting for the interpreter lock, preempted)
        "service_cpu_us_per_session_tick": per_tick(
            after.get("cpu_us_per_session_tick"), before.get("cpu_us_per_session_tick")
        ),
        # the same, stage by stage (server/service/scheduler.py STAGES), wall time in the tick
        "service_stage_us_per_session_tick": {
            k: round(v, 1) for k in stages_a if (v := per_tick(stages_a[k], stages_b.get(k, 0.0))) is not None
        },
        # the service loop's own counts of the two causes of a late tick (DeadlineLoop.stats), and
        # its longest step and stages since start-up
        "service_loop": {
            **loop,
            "step_max_us": after.get("step_max_us"),
            "stage_max_us": {k: round(v) for k, v in (after.get("stage_max_us") or {}).items()},
        },
    }
    hist_a, hist_b = after.get("lateness_histogram"), before.get("lateness_histogram")
    if hist_a and hist_b and len(hist_a) == len(hist_b):
        hist = [x - y for x, y in zip(hist_a, hist_b)]
        out["lateness_p99_ms"] = 1e3 * histogram_quantile(hist, LATENESS_EDGES_S, 0.99)
        top = max((i for i, c in enumerate(hist) if c > 0), default=0)  # the highest bin reached
        out["max_lateness_ms"] = (
            0.0
            if top == 0
            else 1e3
            * min(
                LATENESS_EDGES_S[top - 1] if top <= len(LATENESS_EDGES_S) else math.inf,
                float(after.get("max_lateness_s", math.inf)),
            )
        )
    return out
