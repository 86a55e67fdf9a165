"""``dmp-coach simulate``, ``dmp-coach paper`` and ``dmp-coach bench``."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from server.process_setup import fail

LEARNERS = ("per_kernel", "global")
#: Longest simulated run, seconds (its records are held in memory: 1 h is 1.8 M ticks).
MAX_DURATION_S = 3600.0


class CommandError(Exception):
    """A problem with the user's input: printed as one line, exit code 2."""


def parse_vector(text: str | None, name: str) -> tuple[float, ...] | None:
    """``"1.8,-0.6"`` -> (1.8, -0.6); finite numbers only."""
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.replace(" ", "").split(","))
    except ValueError:
        raise CommandError(f"--{name} must be comma-separated numbers like 1.8,-0.6, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise CommandError(f"--{name} must be finite numbers, got {text!r}")
    from server.wire.protocol import MAX_ABS  # the bound of every number on the wire

    if not all(abs(v) <= MAX_ABS for v in values):
        raise CommandError(f"--{name} must be numbers within +-{MAX_ABS:g}, got {text!r}")
    return values


def finite(value: float | None, name: str) -> float | None:
    if value is not None and not math.isfinite(value):
        raise CommandError(f"--{name} must be a finite number, got {value!r}")
    return value


def write_json(figures: dict, target: str) -> None:
    text = json.dumps(figures, indent=2)
    if target == "-":
        typer.echo(text)
    else:
        try:
            Path(target).write_text(text + "\n")
        except OSError as error:
            fail(f"cannot write --json {target}: {error.strerror or error}")


#: ``--learner`` of ``simulate`` and ``paper`` (one of ``LEARNERS``).
LearnerOption = Annotated[str, typer.Option(help="per_kernel (the paper's) or global")]
ScenarioOption = Annotated[
    Optional[str],
    typer.Option(
        help="a named case: push-in, push-out, follow (planar3); xy-push, xy-pull, yz-push, yz-pull, timeline (talos_left_arm)"
    ),
]
FollowOption = Annotated[
    bool, typer.Option("--follow", help="Fig. 4: o follows the end-effector, d towards the path centre")
]
FollowDistanceOption = Annotated[float, typer.Option(help="distance of o from the end-effector with --follow [m]")]
CoachUntilOption = Annotated[
    Optional[float], typer.Option(help="coaching off at this time, seconds (default: the end)")
]
SwitchBackAtOption = Annotated[
    Optional[float], typer.Option(help="switch back to the original pattern at this time, seconds")
]
DurationOption = Annotated[
    Optional[float], typer.Option(help="length of the run in seconds, at most 3600 (held in memory)")
]
DemoOption = Annotated[
    Optional[Path],
    typer.Option(
        help="recorded demonstration (CSV or NPZ: time, one column per joint; at least 2 periods, see README)"
    ),
]
FrequencyOption = Annotated[
    Optional[float], typer.Option(help="frequency of --demo [Hz]; omitted: the oscillator extracts it")
]
JsonOption = Annotated[Optional[str], typer.Option("--json", help="write the figures as JSON to FILE, or - for stdout")]


def simulate(
    robot: Annotated[str, typer.Option(help="planar3, talos_left_arm, or urdf:PATH#FRAME")] = "planar3",
    scenario: ScenarioOption = None,
    o: Annotated[Optional[str], typer.Option("--o", help="coaching point o, e.g. 1.8,-0.6")] = None,
    d: Annotated[Optional[str], typer.Option("--d", help="coaching direction d, e.g. 0,1")] = None,
    follow: FollowOption = False,
    follow_distance: FollowDistanceOption = 0.1,
    gamma: Annotated[Optional[float], typer.Option(help="field strength gamma (eq. 14)")] = None,
    eta: Annotated[Optional[float], typer.Option(help="gate steepness eta (eq. 16)")] = None,
    r_m: Annotated[Optional[float], typer.Option("--r-m", help="field radius r_m (eq. 16) [m]")] = None,
    beta: Annotated[Optional[float], typer.Option(help="angular factor beta (A = exp(-|beta| phi_x))")] = None,
    coach_from: Annotated[Optional[float], typer.Option(help="coaching on at this time, seconds")] = None,
    coach_until: CoachUntilOption = None,
    switch_back_at: SwitchBackAtOption = None,
    duration: DurationOption = None,
    learner: LearnerOption = "per_kernel",
    demo: DemoOption = None,
    frequency: FrequencyOption = None,
    json_out: JsonOption = None,
    plot: Annotated[Optional[Path], typer.Option(help="draw the paper-style figure to FILE.png")] = None,
) -> None:
    """Run one coaching case in simulated time and report its figures (README: "Measured here")."""
    coupling = dict(gamma=gamma, eta=eta, r_m=r_m, beta=beta)
    timing = dict(coach_from=coach_from, coach_until=coach_until, switch_back_at=switch_back_at, duration=duration)
    try:
        _check_numbers(learner, coupling, timing, follow_distance, frequency)
        model, demonstration, cases = _load(robot, demo, frequency)
        case = _case(cases, model, scenario, o, d, follow, follow_distance, timing)
        _check_case(case, model, frequency)
        figures = _run(model, case, _parameters(model, coupling, learner), demonstration, plot)
    except CommandError as error:
        fail(str(error))
    if json_out is not None:
        write_json(figures, json_out)
    else:
        for key, value in figures.items():
            typer.echo(f"{key:>30}: {value}")


def _check_numbers(learner: str, coupling: dict, timing: dict, follow_distance: float, frequency) -> None:
    """``--learner`` one of ``LEARNERS``, the numbers finite and the coupling's within its ranges."""
    from server.coaching.parameters import COUPLING_RANGES
    from server.wire.protocol import MAX_ABS

    if learner not in LEARNERS:
        raise CommandError(f"--learner must be one of {', '.join(LEARNERS)}, got {learner!r}")
    given = {**coupling, **timing, "follow_distance": follow_distance, "frequency": frequency}
    for name in (
        *("gamma", "eta", "r_m", "beta", "coach_from", "coach_until", "duration"),
        *("follow_distance", "frequency", "switch_back_at"),
    ):
        finite(given[name], name.replace("_", "-"))
    for name, value in coupling.items():
        lo, hi = COUPLING_RANGES[name]
        if value is not None and not lo <= value <= hi:
            raise CommandError(f"--{name.replace('_', '-')} must be within [{lo:g}, {hi:g}], got {value!r}")
    if not abs(follow_distance) <= MAX_ABS:
        raise CommandError(f"--follow-distance must be within +-{MAX_ABS:g} m, got {follow_distance!r}")


def _load(robot: str, demo: Path | None, frequency: float | None):
    """``(model, demonstration, cases)``: the robot, ``--demo`` (None without it) and the named
    cases of the two."""
    from server.models.demos import DemonstrationError, load_demonstration
    from server.models.robots import RobotError, load_robot
    from server.experiments.scenarios import named_cases

    try:
        model = load_robot(robot)
    except RobotError as error:
        raise CommandError(str(error)) from None
    try:
        demonstration = None
        if demo is not None:
            if frequency is not None and frequency <= 0:
                raise CommandError("--frequency must be positive")
            demonstration = load_demonstration(demo, model.n_joints, frequency)
        return model, demonstration, named_cases(model, demonstration)
    except (DemonstrationError, RobotError) as error:
        raise CommandError(str(error)) from None


def _case(cases: dict, model, scenario, o, d, follow: bool, follow_distance: float, timing: dict):
    """The ``CoachingCase``: ``--scenario``'s (else the default one) changed by the options given."""
    from server.experiments.scenarios import CoachingCase

    if scenario is not None:
        if scenario not in cases:
            known = ", ".join(cases) or "none"
            raise CommandError(f"unknown scenario {scenario!r} for {model.name}; known: {known}")
        case = cases[scenario]
    else:
        case = CoachingCase()
    origin, direction = parse_vector(o, "o"), parse_vector(d, "d")
    changes = {k: v for k, v in dict(origin=origin, direction=direction, **timing).items() if v is not None}
    if follow:
        changes.update(follow=follow_distance, origin=None, direction=None, skeleton=None)
    elif origin is not None or direction is not None:
        changes["skeleton"] = None
    return replace(case, **changes)


def _check_case(case, model, frequency: float | None) -> None:
    """A case that can run: where and which way to coach, and a timeline that leaves time to."""
    if case.follow is None and (case.origin is None or case.direction is None):
        raise CommandError("give --scenario, or --o and --d, or --follow")
    if case.origin is not None and (len(case.origin) != model.task_dim or len(case.direction) != model.task_dim):
        raise CommandError(f"--o and --d need {model.task_dim} numbers for {model.name}")
    if case.origin is not None and math.hypot(*case.direction) == 0:
        raise CommandError("--d must not be zero")
    if not case.duration > 0 or case.coach_from < 0:
        raise CommandError("--duration must be positive and --coach-from not negative")
    if case.duration > MAX_DURATION_S:
        raise CommandError(f"--duration must be at most {MAX_DURATION_S:g} s, got {case.duration:g}")
    if case.coach_until is not None and case.coach_until <= case.coach_from:
        raise CommandError(f"--coach-until ({case.coach_until:g} s) must be after --coach-from ({case.coach_from:g} s)")
    if case.duration < case.coach_from + 2 * (1 / (frequency or 0.5)):
        raise CommandError("--duration must leave at least two periods of coaching after --coach-from")


def _parameters(model, coupling: dict, learner: str):
    """The engine's parameters: the model's coupling defaults, changed by the options given."""
    from server.coaching.parameters import EngineParameters, LearningParameters, coupling_defaults

    changed = replace(
        coupling_defaults(model.name, model.reach), **{k: v for k, v in coupling.items() if v is not None}
    )
    if changed.eta < 0 or changed.r_m < 0:
        raise CommandError("--eta and --r-m must not be negative")
    return EngineParameters(coupling=changed, learning=LearningParameters(learner=learner))


def _run(model, case, parameters, demonstration, plot: Path | None) -> dict:
    """Run ``case`` in simulated time: its figures (and ``plot``'s path, the figure drawn there)."""
    from server.coaching.gestures import GestureError
    from server.experiments.metrics import figures
    from server.experiments.plots import run_figure
    from server.experiments.scenarios import run_case

    try:
        record = run_case(model, case, parameters, demonstration)
    except (GestureError, ValueError) as error:
        raise CommandError(str(error)) from None
    result = figures(record)
    if plot is not None:
        run_figure(record, plot)
        result["plot"] = str(plot)
    return result


def paper(
    outdir: Annotated[Path, typer.Argument(help="folder for the PNG files and figures.json")],
    learner: LearnerOption = "per_kernel",
) -> None:
    """Regenerate the paper's figures: Fig. 1-4 on planar3, Fig. 7 and 9 on talos_left_arm."""
    if learner not in LEARNERS:
        fail(f"--learner must be one of {', '.join(LEARNERS)}, got {learner!r}")
    from server.experiments.paper import regenerate

    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        fail(f"cannot create {outdir}: {error.strerror}")
    result = regenerate(outdir, learner)
    typer.echo(f"wrote {len(result['files'])} figures and figures.json to {outdir}")


def register(app: typer.Typer) -> None:
    """Add ``simulate`` and ``paper`` to the ``dmp-coach`` application."""
    app.command()(simulate)
    app.command()(paper)
