"""The experiment commands as a user runs them: JSON figures, plots, one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DMP_COACH = [str(Path(sys.executable).with_name("dmp-coach"))]


def run(*args, check=True):
    result = subprocess.run(DMP_COACH + list(args), capture_output=True, text=True, timeout=600)
    if check:
        assert result.returncode == 0, result.stderr
    return result


def test_simulate_prints_the_design_figures_as_json_and_plots(tmp_path):
    plot = tmp_path / "push-in.png"
    result = run("simulate", "--robot", "planar3", "--scenario", "push-in", "--json", "-", "--plot", str(plot))
    figures = json.loads(result.stdout)
    for key in ("imitation_error_m", "displacement_m", "far_change_m", "coupling_decay", "max_joint_jerk"):
        assert isinstance(figures[key], float)
    assert figures["displacement_m"] > 0.2
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_every_parameter_is_a_flag():
    result = run(
        "simulate",
        "--robot",
        "planar3",
        "--o",
        "1.8,0.8",
        "--d",
        "0,1",
        "--gamma",
        "50",
        "--eta",
        "20",
        "--r-m",
        "0.3",
        "--beta",
        "-2.5",
        "--coach-from",
        "2",
        "--coach-until",
        "12",
        "--duration",
        "14",
        "--learner",
        "global",
        "--json",
        "-",
    )
    figures = json.loads(result.stdout)
    assert figures["learner"] == "global" and figures["duration_s"] == 14.0
    follow = json.loads(run("simulate", "--follow", "--duration", "12", "--json", "-").stdout)
    assert follow["case"] == "custom" and follow["displacement_m"] > 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--robot", "nope", "--scenario", "push-in"], "unknown robot"),
        (["--o", "1.8,nan", "--d", "0,1"], "finite"),
        (["--o", "1.8", "--d", "0,1"], "need 2 numbers"),
        (["--o", "a,b", "--d", "0,1"], "comma-separated"),
        (["--scenario", "nope"], "unknown scenario"),
        (["--scenario", "push-in", "--gamma", "inf"], "finite"),
        (["--scenario", "push-in", "--learner", "magic"], "--learner"),
        # finite but out of range: refused before a run (no overflow, no NaN in the figures, no
        # array of terabytes)
        (["--scenario", "push-in", "--duration", "1e308"], "at most 3600 s"),
        (["--scenario", "push-in", "--duration", "1e9"], "at most 3600 s"),
        (["--scenario", "push-in", "--gamma", "1e308"], "--gamma must be within [0, 1000]"),
        (["--scenario", "push-in", "--r-m", "11"], "--r-m must be within [0, 10]"),
        (["--o", "1e308,0", "--d", "0,1"], "--o must be numbers within"),
        (["--follow", "--follow-distance", "1e308"], "--follow-distance must be within"),
        (["--scenario", "push-in", "--coach-from", "5", "--coach-until", "1"], "must be after --coach-from"),
        (["--scenario", "push-in", "--json", "/nonexistent-dir/figures.json"], "cannot write --json"),
    ],
)
def test_bad_input_is_one_line_and_non_zero(args, message):
    result = run("simulate", *args, check=False)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "command, level",
    [
        ("api", "warn"),
        ("api", "basic_format"),
        ("service", "basic_format"),
        ("sim", "basic_format"),
        ("router", "basic_format"),
    ],
)
def test_an_unknown_log_level_is_one_line_before_anything_starts(command, level):
    # a level uvicorn does not know ("warn") used to end the API with a traceback once the router
    # answered; a name of the logging module that is no level ("basic_format") at once
    connect = [] if command == "router" else ["--connect", "tcp/127.0.0.1:1"]  # nothing listens there
    result = subprocess.run(
        DMP_COACH + [command, *connect, "--log-level", level], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2, result.stderr
    assert "--log-level must be one of DEBUG, INFO, WARNING, ERROR, CRITICAL" in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_router_names_a_data_dir_that_is_a_file(tmp_path):
    not_a_dir = tmp_path / "data"
    not_a_dir.write_text("")
    result = run("router", "--listen", "tcp/127.0.0.1:1", "--data-dir", str(not_a_dir), check=False)
    assert result.returncode == 2
    assert f"cannot set up the zenoh credentials in {not_a_dir}" in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_recorded_demonstrations_load_and_bad_files_are_refused(tmp_path):
    t = np.arange(0, 24, 0.002)
    q = np.column_stack([-1.2 + 0.4 * np.sin(np.pi * t), 1.6 + 0.5 * np.cos(np.pi * t), 0.3 * np.sin(np.pi * t)])
    good = tmp_path / "demo.csv"
    np.savetxt(good, np.column_stack([t, q]), delimiter=",", header="time,q1,q2,q3")
    figures = json.loads(run("simulate", "--demo", str(good), "--o", "1.8,-0.6", "--d", "0,1", "--json", "-").stdout)
    assert figures["frequency_hz"] == pytest.approx(0.5, rel=0.01)  # found by the oscillator
    wrong_joints = tmp_path / "two.csv"
    np.savetxt(wrong_joints, np.column_stack([t, q[:, :2]]), delimiter=",")
    not_finite = tmp_path / "nan.csv"
    bad = np.column_stack([t, q])
    bad[50, 2] = np.nan
    np.savetxt(not_finite, bad, delimiter=",")
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("this is,not,a\ndemonstration\n")
    for path in (wrong_joints, not_finite, garbage, tmp_path / "missing.csv"):
        result = run("simulate", "--demo", str(path), "--o", "1.8,-0.6", "--d", "0,1", check=False)
        assert result.returncode == 2, path
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_bench_tick_prints_coached_and_uncoached_medians():
    figures = json.loads(run("bench", "tick", "--robot", "planar3", "--json", "-").stdout)
    assert figures["coached_tick_us"] > figures["uncoached_tick_us"] > 0
    assert set(figures["components"]) == {
        "phase_us",
        "dmp_step_us",
        "kinematics_us",
        "coupling_term_us",
        "damped_inverse_us",
        "rls_update_us",
    }


def test_paper_regenerates_every_figure(tmp_path):
    result = run("paper", str(tmp_path))
    summary = json.loads((tmp_path / "figures.json").read_text())
    names = {Path(f).name for f in summary["files"]}
    assert {
        "fig1_coupling.png",
        "fig2_push_in.png",
        "fig3_push_out.png",
        "fig4_follow.png",
        "fig7_timeline.png",
        "fig9_cases.png",
    } <= names
    assert all((tmp_path / name).stat().st_size > 10_000 for name in names)
    timeline = summary["runs"]["talos_left_arm/timeline"]
    assert timeline["displacement_before_switch_m"] > 0.03
    assert timeline["switch_back_error_m"] < 1e-3
    for case in ("xy-push", "xy-pull", "yz-push", "yz-pull"):
        assert summary["runs"][f"talos_left_arm/{case}"]["displacement_m"] > 0.03
    assert "figures.json" in result.stdout
