"""``dmp-coach paper``: regenerate the paper's figures as PNG files plus ``figures.json``."""

from __future__ import annotations

import json

from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from server.models.demos import default_demonstration
from server.models.robots import load_robot
from server.coaching.parameters import EngineParameters, LearningParameters, paper_coupling
from server.experiments.metrics import figures
from server.experiments.plots import cases_figure, coupling_figure, run_figure
from server.experiments.scenarios import named_cases, run_case

#: (robot, case, file) of every run, in the paper's order.
RUNS = (
    ("planar3", "push-in", "fig2_push_in.png"),
    ("planar3", "push-out", "fig3_push_out.png"),
    ("planar3", "follow", "fig4_follow.png"),
    ("talos_left_arm", "timeline", "fig7_timeline.png"),
    ("talos_left_arm", "xy-push", "fig9_xy_push.png"),
    ("talos_left_arm", "xy-pull", "fig9_xy_pull.png"),
    ("talos_left_arm", "yz-push", "fig9_yz_push.png"),
    ("talos_left_arm", "yz-pull", "fig9_yz_pull.png"),
)


def regenerate(outdir: Path, learner: str = "per_kernel") -> dict:
    """Run every case, draw every figure, write ``figures.json``; show progress on stderr."""
    outdir = Path(outdir)
    result: dict = {"learner": learner, "files": [], "runs": {}}
    robots = {name: load_robot(name) for name in ("planar3", "talos_left_arm")}
    demos = {name: default_demonstration(robot) for name, robot in robots.items()}
    cases = {name: named_cases(robot, demos[name]) for name, robot in robots.items()}
    fig9 = {}
    with Progress(TextColumn("{task.description:<28}"), BarColumn(), TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("Fig. 1 coupling term", total=len(RUNS) + 2)
        result["files"].append(str(coupling_figure(outdir / "fig1_coupling.png")))
        bar.advance(task)
        for robot_name, case_name, filename in RUNS:
            bar.update(task, description=f"{robot_name} {case_name}")
            robot = robots[robot_name]
            parameters = EngineParameters(
                coupling=paper_coupling(robot.name), learning=LearningParameters(learner=learner)
            )
            case = cases[robot_name][case_name]
            record = run_case(robot, case, parameters, demos[robot_name])
            result["runs"][f"{robot_name}/{case_name}"] = figures(record)
            events = None
            if case_name == "timeline":
                events = {
                    "coaching on": case.coach_from,
                    "coaching off": case.coach_until,
                    "original": case.switch_back_at,
                }
            result["files"].append(str(run_figure(record, outdir / filename, events=events)))
            if filename.startswith("fig9"):
                fig9[case_name] = record
            bar.advance(task)
        bar.update(task, description="Fig. 9 four cases")
        result["files"].append(
            str(
                cases_figure(
                    fig9, outdir / "fig9_cases.png", "talos_left_arm: push and pull, x-y and y-z (skeleton gestures)"
                )
            )
        )
        bar.advance(task)
    (outdir / "figures.json").write_text(json.dumps(result, indent=2) + "\n")
    return result
