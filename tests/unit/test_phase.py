"""Phase sources: eq. 1-3 by hand, and the oscillator's lock onto a two-harmonic signal."""

import math

import numpy as np
import pytest

from server.coaching.parameters import OscillatorParameters
from server.coaching.phase import AdaptiveFrequencyOscillator, FixedFrequency, oscillator_step


def test_fixed_frequency_advances_and_wraps():
    source = FixedFrequency(math.pi, phase=2 * math.pi - 0.001)
    source.step(0.002)
    assert source.phase == pytest.approx((2 * math.pi - 0.001 + 0.002 * math.pi) % (2 * math.pi))
    with pytest.raises(ValueError):
        FixedFrequency(float("nan"))


def test_oscillator_step_matches_eq_1_to_3_by_hand():
    phase, omega, dt, K, eta = 0.5, 3.0, 0.01, 2.0, 2.0
    alpha = np.array([0.1, 0.4, 0.2])
    beta = np.array([0.0, 0.0, 0.3])
    v = 0.7
    v_hat = 0.1 + 0.4 * math.cos(0.5) + 0.2 * math.cos(1.0) + 0.3 * math.sin(1.0)  # eq. 3
    e = v - v_hat
    expected_phase = phase + dt * (omega - K * e * math.sin(phase))  # eq. 1
    expected_omega = omega - dt * K * e * math.sin(phase)  # eq. 2
    expected_alpha2 = 0.2 + dt * eta * e * math.cos(2 * phase)
    expected_beta2 = 0.3 + dt * eta * e * math.sin(2 * phase)
    new_phase, new_omega, estimate = oscillator_step(phase, omega, alpha, beta, v, dt, K, eta)
    assert estimate == pytest.approx(v_hat)
    assert new_phase == pytest.approx(expected_phase)
    assert new_omega == pytest.approx(expected_omega)
    assert alpha[2] == pytest.approx(expected_alpha2)
    assert beta[2] == pytest.approx(expected_beta2)
    assert beta[1] == 0.0  # held at zero: the phase is anchored to the fundamental


def two_harmonic(t, omega):
    return 0.4 + 0.8 * math.sin(omega * t) + 0.35 * math.cos(2 * omega * t + 0.3)


@pytest.mark.parametrize("start", [0.7, 1.3], ids=["30%-below", "30%-above"])
def test_oscillator_locks_within_one_percent_in_30_s_and_stays(start):
    omega_true, dt = 2 * math.pi * 0.5, 0.002
    samples = np.array([two_harmonic(t, omega_true) for t in np.arange(0, 20, dt)])
    oscillator = AdaptiveFrequencyOscillator(
        start * omega_true,
        OscillatorParameters(),
        signal_offset=samples.mean(),
        signal_scale=math.sqrt(2) * samples.std(),
    )
    relative = []
    for k in range(int(60 / dt)):
        oscillator.step(dt, two_harmonic(k * dt, omega_true))
        relative.append(abs(oscillator.omega / omega_true - 1))
    relative = np.array(relative)
    after_30_s = relative[int(30 / dt) :]
    assert after_30_s.max() < 0.01, f"not locked after 30 s: worst {after_30_s.max():.4f}"
    assert relative[-int(5 / dt) :].max() < 1e-3  # and it stays, tighter still


def test_oscillator_free_runs_without_a_signal():
    oscillator = AdaptiveFrequencyOscillator(2.0)
    oscillator.step(0.01, None)
    oscillator.step(0.01, float("nan"))  # a non-finite input is ignored, never integrated
    assert oscillator.omega == 2.0
    assert oscillator.phase == pytest.approx(0.04)


def test_a_frequency_below_the_floor_is_refused_everywhere_it_would_divide():
    from server.coaching.dmp import PeriodicDMP, imitation_target
    from server.coaching.phase import OMEGA_MIN

    for bad in (0.0, -1.0, 0.5 * OMEGA_MIN, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="frequency"):
            FixedFrequency(bad)
        with pytest.raises(ValueError, match="frequency"):
            AdaptiveFrequencyOscillator(bad)
        with pytest.raises(ValueError, match="frequency"):
            imitation_target(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), bad, 8.0, 2.0)
        dmp = PeriodicDMP(1)
        with pytest.raises(ValueError, match="frequency"):
            dmp.reset(np.zeros(1), np.ones(1), bad)
        with pytest.raises(ValueError, match="frequency"):
            dmp.limit_cycle(bad, 0.002)


def test_an_input_that_drives_omega_down_cannot_stop_or_reverse_the_phase():
    from server.coaching.phase import OMEGA_MIN

    # A strong coupling and an input locked half a period away push Omega down hard (eq. 2).
    oscillator = AdaptiveFrequencyOscillator(0.2, OscillatorParameters(coupling_strength=200.0))
    lowest = oscillator.omega
    for k in range(20_000):
        oscillator.step(0.002, -math.cos(oscillator.phase))
        lowest = min(lowest, oscillator.omega)
    assert lowest >= OMEGA_MIN
    assert math.isfinite(oscillator.phase) and 0.0 <= oscillator.phase < 2 * math.pi
