"""``dmp-coach bench scale``: its arguments (the benchmark itself prints figures, never asserted)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from server.cli import app
from server.service.bench_scale import check_duration, compare_fabrics, host_robot_ids, parse_robot_counts, split_robots


@pytest.mark.parametrize("args, message", [
    (["--robots", "0"], "each count must be within [1, 200], got 0"),
    (["--robots", "201"], "each count must be within [1, 200], got 201"),
    (["--robots", "1,,3"], "--robots must be comma-separated robot counts"),
    (["--robots", "1,x"], "--robots must be comma-separated robot counts"),
    (["--robots", ""], "--robots must be comma-separated robot counts"),
    (["--robots", "2.5"], "--robots must be comma-separated robot counts"),
    (["--duration", "1"], "--duration must be within [2, 3600] s"),
    (["--duration", "nan"], "--duration must be within [2, 3600] s"),
    (["--duration", "inf"], "--duration must be within [2, 3600] s"),
])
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

    runs = [run("closed", 3.0, 8.0), run("open", 2.0, 9.0), run("closed", 5.0, 6.0), run("open", 4.0, 5.0),
            run("closed", 4.0, 7.0), run("open", 3.5, 6.0)]
    out = compare_fabrics(runs)
    assert out["pairs"] == 3
    assert (out["closed_p50_ms"], out["open_p50_ms"], out["closed_minus_open_p50_ms"]) == (4.0, 3.5, 0.5)
    assert (out["closed_p99_ms"], out["open_p99_ms"], out["closed_minus_open_p99_ms"]) == (7.0, 6.0, 1.0)
    assert compare_fabrics([run("closed", 1.0, 2.0)])["closed_minus_open_p50_ms"] is None
