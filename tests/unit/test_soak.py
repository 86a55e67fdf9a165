"""``dmp-coach bench soak``: its per-minute bookkeeping, the sims' commands per tick, its
arguments, and one short run on the real processes of ``up``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from server.bench import soak
from server.bench.reports import command_summary, sim_command_figures
from server.bench.soak import Minutes, _annotate, _Gaps, _minute_figures, _recording_rate
from server.cli import app


@pytest.mark.parametrize(
    "args, message",
    [
        (["--minutes", "0"], "--minutes"),
        (["--minutes", "601"], "--minutes"),
        (["--rate", "0"], "--rate"),
        (["--cap-mb", "0.01"], "--cap-mb"),
    ],
)
def test_bad_arguments_are_refused_before_anything_starts(args, message):
    result = CliRunner().invoke(app, ["bench", "soak", *args])
    assert result.exit_code == 2
    assert message in result.output
    with pytest.raises(ValueError, match="--minutes"):
        soak.check_minutes(0.0)


def test_requests_and_gaps_land_in_their_minute_and_long_ones_are_stalls():
    m = Minutes(t0=1000.0, minute_s=60.0)
    m.request(1010.0, 0.02, 200, "s-a")
    m.request(1070.0, 0.35, 200, "s-a")  # minute 1, a stall that began at 69.65 s
    m.request(1071.0, 0.01, 503, "s-b")
    m.gap("telemetry", 1030.0, 0.02, "planar3")
    m.gap("command", 1031.0, 1.2, "talos_left_arm")
    assert m.bins[0]["rest_s"] == [0.02] and m.bins[0]["command_gap_s"] == 1.2 and m.bins[0]["commands"] == 1
    assert m.bins[1]["rest_errors"] == 1 and m.bins[1]["rest_status"] == {"503": 1}
    assert [(s["minute"], s["source"], s["session"], s["duration_ms"]) for s in m.stalls] == [
        (1, "rest", "s-a", 350.0),
        (0, "command", "talos_left_arm", 1200.0),
    ]
    assert m.stalls[0]["t_s"] == pytest.approx(69.65)


def test_gaps_are_between_consecutive_events(monkeypatch):
    m = Minutes(t0=0.0)
    clock = iter([1.0, 1.02, 1.5])
    monkeypatch.setattr(soak.time, "monotonic", lambda: next(clock))
    g = _Gaps(m, "telemetry", "planar3")
    g(), g(), g()
    assert m.bins[0]["telemetry_gap_s"] == pytest.approx(0.48) and m.bins[0]["telemetry"] == 2
    assert len(m.stalls) == 1 and m.stalls[0]["source"] == "telemetry"


def test_the_sims_commands_per_tick_come_from_their_last_stats_line():
    first = {
        "ticks": 10,
        "commands_per_tick": {"0": 5, "1": 5, "2": 0, "3+": 0},
        "fresh_share": 0.5,
        "superseded": 0,
        "robots": {"p": 0.5},
    }
    last = {
        "ticks": 100,
        "commands_per_tick": {"0": 4, "1": 90, "2": 6, "3+": 0},
        "fresh_share": 0.96,
        "superseded": 6,
        "robots": {"p": 0.96},
    }
    talos = {
        "ticks": 100,
        "commands_per_tick": {"0": 16, "1": 70, "2": 10, "3+": 4},
        "fresh_share": 0.84,
        "superseded": 18,
        "robots": {"t": 0.84},
    }
    text = "\n".join(
        [
            f"[sim p] INFO robot_sim.sim: sim stats {json.dumps(first)}",
            "[api] noise sim stats {bad",
            f"[sim p] INFO robot_sim.sim: sim stats {json.dumps(last)}",
            f"[sim t] INFO robot_sim.sim: sim stats {json.dumps(talos)}",
        ]
    )
    robots = sim_command_figures(text)
    assert robots["p"]["ticks"] == 100 and robots["t"]["fresh_share"] == 0.84
    summary = command_summary(robots)
    assert summary["ticks"] == 200 and summary["commands_per_tick"] == {"0": 20, "1": 160, "2": 16, "3+": 4}
    assert summary["fresh_share"] == 0.9 and summary["superseded"] == 24
    assert summary["least_fresh"] == {"robot_id": "t", "fresh_share": 0.84}
    assert command_summary({})["fresh_share"] is None


def _sample(t, ticks, late, on_disk, dropped=0, segments=1, gc=(0, 0, 0)):
    rec = {"bytes_on_disk": on_disk, "dropped_chunks": dropped, "segments": segments, "missed_states": late}
    return {
        "t": t,
        "processes": {"service": {"rss_mib": 280.0, "fds": 23}},
        "gc": {"collections": list(gc), "pause_ms_max": [1.0, 2.0, 0.0]},
        "sessions": {"planar3": {"ticks": ticks, "late_ticks": late, "recording": rec}},
    }


def test_minute_figures_are_the_change_over_each_minute_and_the_recording_rate_is_before_the_cap():
    m = Minutes(t0=0.0)
    m.request(10.0, 0.01, 200, "s")
    m.request(70.0, 0.2, 200, "s")
    samples = [
        _sample(0.0, 0, 0, 0),
        _sample(60.0, 30000, 3, 6_000_000, gc=(5, 1, 0)),
        _sample(120.0, 60000, 3, 8_000_000, dropped=2, segments=8, gc=(9, 1, 0)),
    ]
    figures = _minute_figures(m, samples)
    assert [f["rest"]["n"] for f in figures] == [1, 1]
    s0, s1 = figures[0]["sessions"]["planar3"], figures[1]["sessions"]["planar3"]
    assert (s0["ticks"], s0["late_ticks"], s0["late_share"], s0["recording_mb"]) == (30000, 3, 0.0001, 6.0)
    assert (s1["late_ticks"], s1["recording_dropped_chunks"], s1["recording_segments"]) == (0, 2, 8)
    assert figures[1]["service_gc"]["collections"] == [4, 0, 0]
    assert _recording_rate(samples) == {"planar3": 3.0}  # MB per 30 s over the first minute
    stalls = _annotate(
        m.stalls,
        [
            {"t_s": 71.0, "session": "planar3", "segments": 8, "dropped_chunks": 2},
            {"t_s": 90.0, "session": "planar3", "segments": 8, "dropped_chunks": 3},
        ],
    )
    assert [len(s["recording_events_near"]) for s in stalls] == [1]


@pytest.mark.integration
def test_the_push_in_gesture_fits_the_path_in_its_own_dimension():
    circle = [[1.0 + np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 50, endpoint=False)]
    gesture = soak.push_in_gesture(circle)
    assert gesture["kind"] == "point"
    assert gesture["o"] == pytest.approx([2.5, 0.0], abs=1e-3) and gesture["d"] == pytest.approx([-1.0, 0.0])
    arm = [[0.3, 0.1 * np.cos(a), 0.8 + 0.1 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, 40, endpoint=False)]
    o, d = soak.push_in_gesture(arm)["o"], soak.push_in_gesture(arm)["d"]
    assert len(o) == len(d) == 3 and np.linalg.norm(d) == pytest.approx(1.0)
    assert o == pytest.approx([0.3, 0.15, 0.8], abs=1e-3)  # outside the path, pointing at its centre


def test_a_short_soak_on_the_processes_of_up_reports_every_figure():
    result = soak.soak_benchmark(minutes=2.0, watchers=2, rate_hz=20.0, step_s=4.0, cap_mb=1.0, minute_s=6.0)
    assert result["benchmark"] == "soak" and result["errors"] == []
    assert result["steps_ended"] >= 2  # both sessions, at least once
    assert len(result["minutes"]) == 2
    for minute in result["minutes"]:
        assert set(minute["sessions"]) == {"planar3", "talos_left_arm"}
        assert minute["rest"]["n"] > 0
        assert minute["rest"]["non_2xx_status"].get("422", 0) == 0  # each gesture fits its robot
        assert {"service", "api", "router"} <= {name.split()[0] for name in minute["processes"]}
        assert all(p["rss_mib"] and p["fds"] for p in minute["processes"].values())
    per_tick = result["commands_per_robot_tick"]
    assert set(per_tick["robots"]) == {"planar3", "talos_left_arm"} and per_tick["ticks"] > 0
    assert 0.0 < per_tick["fresh_share"] <= 1.0
    assert set(result["recording_mb_per_30s"]) == {"planar3", "talos_left_arm"}
    for stall in result["stalls"]:
        assert stall["duration_ms"] > 100.0 and stall["source"] in ("rest", "telemetry", "command")
