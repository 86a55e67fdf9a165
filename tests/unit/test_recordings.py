"""Learning from a user's recording: any length, noisy, drifting, starting at any phase.

The recordings are the planar3 reference circle resampled to a 2 ms CSV ``time,q1,q2,q3``
(exactly, through its Fourier series) from an arbitrary phase, clean or with 3 mrad joint
noise and a slow drift of the mean. Each is learned at the given frequency and with the
frequency extracted, and run through the paper's push-in case.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from server.models.demos import (
    Demonstration,
    DemonstrationError,
    default_demonstration,
    load_demonstration,
    save_demonstration,
)
from server.models.robots import load_robot
from server.cli import app
from server.coaching.imitation import MAX_PASSES, estimate_frequency, imitate
from server.coaching.parameters import EngineParameters
from server.coaching.session import CoachingLoop
from server.experiments.metrics import figures
from server.experiments.scenarios import demonstration_path, named_cases, run_case

NOISE = 0.003  # rad, per joint and sample
DRIFT = 0.03  # rad: the mean moves this much over the recording (zero on average)
START = 0.37  # of a period: the recording starts here on the circle


@pytest.fixture(scope="module")
def planar():
    return load_robot("planar3")


def recording(robot, periods, noisy=False, start=START, dt=0.002, seed=0) -> Demonstration:
    """``periods`` of the reference circle sampled every ``dt`` from phase ``2 pi start``."""
    demo = default_demonstration(robot)
    coefficients = np.fft.rfft(demo.positions, axis=0) / demo.n_samples
    period = demo.n_samples * demo.dt
    t = np.arange(int(round(periods * period / dt))) * dt
    harmonics = np.arange(coefficients.shape[0])
    twice = np.where((harmonics == 0) | (harmonics == demo.n_samples // 2), 1.0, 2.0)
    q = np.real(np.exp(1j * np.outer(2 * np.pi * (t / period + start), harmonics)) @ (coefficients * twice[:, None]))
    if noisy:
        q = q + np.random.default_rng(seed).normal(0.0, NOISE, q.shape)
        q = q + DRIFT * (t / t[-1] - 0.5)[:, None] * np.array([1.0, -1.0, 0.5])
    return Demonstration(t, q, None, False, f"circle-{periods}")


@pytest.fixture(scope="module")
def built_in(planar):
    """The reference demonstration's push-in figures: what every recording is held to."""
    return figures(run_case(planar, named_cases(planar)["push-in"]))


@pytest.mark.parametrize("periods", [2.0, 2.5, 3.0, 12.0])
@pytest.mark.parametrize("noisy", [False, True], ids=["clean", "noisy"])
def test_frequency_from_two_or_more_periods_within_one_percent(planar, periods, noisy):
    demo = recording(planar, periods, noisy, start=0.81)
    omega = estimate_frequency(demo.time, demo.positions)
    assert omega / (2 * math.pi) == pytest.approx(0.5, rel=0.01)


@pytest.mark.parametrize("periods", [2.5, 3.0, 12.0])
@pytest.mark.parametrize("noisy", [False, True], ids=["clean", "noisy"])
@pytest.mark.parametrize("frequency", [0.5, None], ids=["given", "extracted"])
def test_a_recording_learns_and_coaches_like_the_built_in_demonstration(
    planar, built_in, tmp_path, periods, noisy, frequency
):
    path = tmp_path / "recording.csv"
    save_demonstration(path, recording(planar, periods, noisy))
    demo = load_demonstration(path, 3, frequency)
    record = run_case(planar, named_cases(planar, demo)["push-in"], demonstration=demo)
    result = figures(record)
    # against the recording itself (its mean period) and against the circle it was taken from
    truth = demonstration_path(planar, recording(planar, periods), record.imitation, record.learned_path)
    to_truth = float(np.linalg.norm(record.learned_path - truth, axis=1).max())
    assert result["frequency_hz"] == pytest.approx(0.5, rel=0.01)
    assert result["imitation_error_m"] < 1.5 * built_in["imitation_error_m"]
    assert to_truth < 1.5 * built_in["imitation_error_m"]
    assert result["displacement_m"] == pytest.approx(built_in["displacement_m"], rel=0.10)


def test_the_imitation_error_compares_equal_phases(planar):
    """A pattern learned half a period off would still lie on the circle: the metric must see it."""
    demo = recording(planar, 3.0)
    record = run_case(planar, replace(named_cases(planar)["push-in"], duration=4.0, coach_from=0.0), demonstration=demo)
    assert figures(record)["imitation_error_m"] < 0.03
    shifted = np.roll(record.learned_path, record.learned_path.shape[0] // 2, axis=0)
    record.learned_path = shifted
    assert figures(record)["imitation_error_m"] > 1.0  # the circle is 1.2 m across


def test_the_oscillator_started_by_the_imitation_follows_the_recording(planar):
    """Extracted frequency: the loop's oscillator has the recording's phase, so fed the joint
    it was fitted to, from the sample at phase 0 on, it keeps phase and frequency."""
    demo = recording(planar, 3.0, noisy=True)
    loop = CoachingLoop.from_demonstration(planar, demo)
    imitation = loop.imitation
    joint = int(np.argmax(np.ptp(demo.positions, axis=0)))
    first = math.ceil(imitation.phase_offset / (2 * math.pi)) * 2 * math.pi  # phase 0 of the first whole period
    start = int(round((first - imitation.phase_offset) / (imitation.omega * demo.dt)))
    signal = np.tile(recording(planar, 12.0, start=START).positions[:, joint], 2)[start:]
    phase_error = []
    for k in range(10_000):  # 20 s
        expected = (k * loop.dt * imitation.omega) % (2 * math.pi)
        phase_error.append(abs((loop.phase_source.phase - expected + math.pi) % (2 * math.pi) - math.pi))
        loop.tick(float(signal[k]))
    assert loop.phase_source.omega == pytest.approx(math.pi, rel=0.01)
    assert max(phase_error) < 0.05  # rad: locked from the first tick


@pytest.mark.parametrize("frequency", [0.5, None], ids=["given", "extracted"])
def test_fewer_than_two_periods_are_refused_saying_how_many_are_needed(planar, frequency):
    demo = replace(recording(planar, 1.5), frequency_hz=frequency)
    with pytest.raises(DemonstrationError, match=r"1\.\d\d periods .*record at least 2") as info:
        CoachingLoop.from_demonstration(planar, demo)
    assert "\n" not in str(info.value)


def test_imitation_passes_are_bounded(planar):
    parameters = EngineParameters(imitation_periods=10**9)
    demo = recording(planar, 2.0)
    loop = CoachingLoop.from_demonstration(planar, demo)
    loop.parameters = parameters
    assert imitate(loop, demo, loop.imitation) == MAX_PASSES


@pytest.mark.parametrize(
    "problem, message",
    [
        ("short", "1.50 periods of 0.5 Hz; record at least 2"),
        ("short-extracted", "1.50 periods of 0.5 Hz; record at least 2"),
        ("gap", "gap of 0.502 s at t = 1.998 s"),
        ("backwards", "time not strictly increasing at sample 1000 (1.998 s then 1.997 s)"),
        ("still", "the robot never moves"),
    ],
)
def test_bad_recordings_give_one_line_and_exit_2(planar, tmp_path, problem, message):
    demo = recording(planar, 1.5 if problem.startswith("short") else 3.0)
    t, q = demo.time.copy(), demo.positions.copy()
    if problem == "gap":
        t[1000:] += 0.5
    elif problem == "backwards":
        t[1000] = t[999] - 0.001
    elif problem == "still":  # a frozen robot (a single still joint is taken: test_demos.py)
        q[:] = 1.25
    path = tmp_path / f"{problem}.csv"
    path.write_text("time,q1,q2,q3\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in np.c_[t, q]) + "\n")
    args = ["simulate", "--robot", "planar3", "--scenario", "push-in", "--demo", str(path)]
    if problem != "short-extracted":
        args += ["--frequency", "0.5"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.stderr
