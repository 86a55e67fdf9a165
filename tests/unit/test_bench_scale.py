"""``dmp-coach bench scale``: its arguments (the benchmark itself prints figures, never asserted)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from server.cli import app
from server.bench.scale import check_duration, compare_fabrics, host_robot_ids, parse_robot_counts, split_robots


@pytest.mark.parametrize(
    "args, message",
    [
        (["--robots", "0"], "each count must be within [1, 200], got 0"),
        (["--robots", "201"], "each count must be within [1, 200], got 201"),
        (["--robots", "1,,3"], "--robots must be comma-separated robot counts"),
        (["--robots", "1,x"], "--robots must be comma-separated robot counts"),
        (["--robots", ""], "--robots must be comma-separated robot counts"),
        (["--robots", "2.5"], "--robots must be comma-separated robot counts"),
        (["--duration", "1"], "--duration must be within [2, 3600] s"),
        (["--duration", "nan"], "--duration must be within [2, 3600] s"),
        (["--duration", "inf"], "--duration must be within [2, 3600] s"),
    ],
)
def test_bad_arguments_are_one_line_errors_before_anything_starts(args, message):
    result = CliRunner().invoke(app, ["bench", "scale", *args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("error: ")
    assert result.stdout == ""  # no JSON, nothing was started


def test_counts_and_how_the_robots_are_split_over_two_sim_hosts():
    assert parse_robot_counts("1,10,25") == [1, 10, 25]
    assert parse_robot_counts(" 4 , 200") == [4, 200]
    assert check_duration(20) == 20.0
    assert split_robots(1) == [("planar3", "p", 1)]
    assert split_robots(25) == [("planar3", "p", 13), ("talos_left_arm", "t", 12)]
    assert split_robots(200) == [("planar3", "p", 100), ("talos_left_arm", "t", 100)]
    # a host of one robot keeps the id as is, as `dmp-coach sim` does
    assert host_robot_ids("p", 1) == ["p"] and host_robot_ids("t", 3) == ["t-1", "t-2", "t-3"]


def test_the_open_fabric_comparison_takes_medians_of_each_fabric():
    def run(fabric, p50, p99):
        return {"fabric": fabric, "gesture_to_command": {"p50_ms": p50, "p99_ms": p99}}

    runs = [
        run("closed", 3.0, 8.0),
        run("open", 2.0, 9.0),
        run("closed", 5.0, 6.0),
        run("open", 4.0, 5.0),
        run("closed", 4.0, 7.0),
        run("open", 3.5, 6.0),
    ]
    out = compare_fabrics(runs)
    assert out["pairs"] == 3
    assert (out["closed_p50_ms"], out["open_p50_ms"], out["closed_minus_open_p50_ms"]) == (4.0, 3.5, 0.5)
    assert (out["closed_p99_ms"], out["open_p99_ms"], out["closed_minus_open_p99_ms"]) == (7.0, 6.0, 1.0)
    assert compare_fabrics([run("closed", 1.0, 2.0)])["closed_minus_open_p50_ms"] is None


def test_the_scheduler_figures_are_those_of_the_window_between_two_readings():
    from server.realtime.deadline import LATENESS_EDGES_S
    from server.bench.reports import scheduler_window

    bins = len(LATENESS_EDGES_S) + 2
    start_up = [0] * bins
    start_up[0], start_up[-1] = 100, 50  # 50 ticks in the overflow while sessions were created
    window = [0] * bins
    window[0], window[20] = 980, 20  # 2 % late, all in bin 20 (upper edge LATENESS_EDGES_S[19])
    before = {
        "session_ticks": 1000,
        "us_per_session_tick": 100.0,
        "cpu_us_per_session_tick": 90.0,
        "stage_us_per_session_tick": {"prepare": 50.0},
        "ticks": 150,
        "late": 50,
        "late_started": 40,
        "overran": 10,
        "lateness_histogram": start_up,
    }
    after = {
        "session_ticks": 3000,
        "us_per_session_tick": 40.0,
        "cpu_us_per_session_tick": 35.0,
        "stage_us_per_session_tick": {"prepare": 20.0},
        "ticks": 1150,
        "late": 70,
        "late_started": 45,
        "overran": 12,
        "step_max_us": 9000.0,
        "max_lateness_s": 1.0,
        "lateness_histogram": [a + b for a, b in zip(start_up, window)],
    }
    w = scheduler_window(before, after)
    assert w["service_us_per_session_tick"] == pytest.approx((40.0 * 3000 - 100.0 * 1000) / 2000)
    assert w["service_cpu_us_per_session_tick"] == pytest.approx((35.0 * 3000 - 90.0 * 1000) / 2000)
    assert w["service_stage_us_per_session_tick"] == {"prepare": 5.0}
    assert w["service_loop"]["ticks"] == 1000 and w["service_loop"]["late"] == 20
    assert w["service_loop"]["late_started"] == 5 and w["service_loop"]["overran"] == 2
    # the start-up's overflow does not count: the window's p99 and worst are bin 20's upper edge
    assert w["lateness_p99_ms"] == pytest.approx(1e3 * LATENESS_EDGES_S[19])
    assert w["max_lateness_ms"] == pytest.approx(1e3 * LATENESS_EDGES_S[19])
    assert scheduler_window(None, after) == {}


def test_the_session_figures_are_the_change_of_every_session_over_the_window():
    from server.bench.reports import session_window

    before = {
        "p-1": {"ticks": 100, "late_ticks": 2, "counters": {"skipped_ticks": 1}},
        "t-1": {"ticks": 100, "late_ticks": 0},
    }
    after = {
        "p-1": {"ticks": 1100, "late_ticks": 12, "counters": {"skipped_ticks": 6}, "lateness_p99_ms": 1.5},
        "t-1": {"ticks": 1095, "late_ticks": 5, "lateness_p99_ms": 2.5, "max_lateness_ms": 9.0},
        "t-2": {"ticks": 5, "late_ticks": 0},  # a session that began in the window counts from 0
    }
    w = session_window(before, after)
    assert (w["session_ticks"], w["skipped_ticks"], w["late_ticks"]) == (2000, 5, 15)
    assert w["late_share"] == pytest.approx(15 / 2005)  # skipped ticks were due too
    assert (w["lateness_p99_ms"], w["max_lateness_ms"]) == (2.5, 9.0)
    assert session_window({}, {})["late_share"] is None
