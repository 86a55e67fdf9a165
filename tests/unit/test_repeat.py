"""tests/support/repeat.py: every test file alone, round after round, and what ever failed."""

from __future__ import annotations

import json

from tests.support.repeat import main, report, run_rounds


def test_rounds_run_each_file_alone_go_on_where_they_stopped_and_report_every_failure(tmp_path):
    tree = tmp_path / "tree"
    (tree / "tests").mkdir(parents=True)
    (tree / "tests" / "test_a.py").write_text("def test_passes():\n    pass\n")
    (tree / "tests" / "test_b.py").write_text(
        "import os\n\ndef test_fails_in_the_second_round():\n    assert not os.path.exists('second'), 'second round'\n"
    )
    results = tmp_path / "results"
    results.mkdir()
    run_rounds(results, 1, root=tree)
    (tree / "second").write_text("")
    run_rounds(results, 2, root=tree)  # round 1 is done: only round 2 runs
    assert len((results / "log").read_text().splitlines()) == 4
    found = report(results)
    assert found["rounds_per_file"] == {"min": 2, "max": 2}
    assert found["tests"] == 2 and found["fewest_runs_of_a_test"] == 2
    (failed,) = found["failed"].items()
    assert failed[0] == "tests.test_b::test_fails_in_the_second_round"
    assert failed[1]["runs"] == 2
    assert [(f["round"], f["kind"]) for f in failed[1]["failures"]] == [(2, "failure")]
    assert "second round" in failed[1]["failures"][0]["message"]


def test_report_prints_json(tmp_path, capsys):
    assert main(["report", "--results", str(tmp_path)]) == 0
    assert json.loads(capsys.readouterr().out)["tests"] == 0
