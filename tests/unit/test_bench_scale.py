"""``dmp-coach bench scale``: its arguments (the benchmark itself prints figures, never asserted)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from server.cli import app
from server.service.bench_scale import check_duration, host_robot_ids, parse_robot_counts, split_robots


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
