"""Phase sources for periodic DMPs: a fixed frequency and the adaptive frequency oscillator.

The oscillator (paper eq. 1-3) extracts the phase ``phi`` and the frequency ``Omega`` (rad/s)
of an arbitrary periodic input ``v`` while learning a Fourier series ``v_hat`` of it. Both
sources expose ``phase`` in [0, 2 pi), ``omega`` and one method, ``step(dt, signal=None)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from server.coaching.parameters import OscillatorParameters

TWO_PI = 2.0 * math.pi

OMEGA_MIN = TWO_PI * 0.01
"""Lowest frequency (rad/s) a phase source runs at: a 100 s period. The oscillator's Omega is
held at or above it (eq. 2 could otherwise drive it to 0 or below), and everything that
divides by Omega (eq. 8, the DMP's z = y'/Omega, steps per period) can rely on it."""


def require_omega(omega: float) -> float:
    """``omega`` as a float if it is a finite frequency of at least :data:`OMEGA_MIN` rad/s.

    Raises
    ------
    ValueError
        Otherwise, naming the value.
    """
    omega = float(omega)
    if not (math.isfinite(omega) and omega >= OMEGA_MIN):
        raise ValueError(f"frequency must be finite and at least {OMEGA_MIN:.4g} rad/s (0.01 Hz), got {omega!r}")
    return omega


@njit(cache=True)
def fourier_estimate(phase, alpha, beta):
    """Estimated input ``v_hat = sum_c alpha_c cos(c phi) + beta_c sin(c phi)`` (eq. 3)."""
    v_hat = 0.0
    for c in range(alpha.shape[0]):
        v_hat += alpha[c] * math.cos(c * phase) + beta[c] * math.sin(c * phase)
    return v_hat


@njit(cache=True)
def oscillator_step(phase, omega, alpha, beta, signal, dt, coupling_strength, learning_rate):
    """One explicit Euler step of the adaptive frequency oscillator (eq. 1-3).

    ``phi' = Omega - K e sin(phi)`` (eq. 1), ``Omega' = -K e sin(phi)`` (eq. 2),
    ``alpha_c' = eta_f e cos(c phi)``, ``beta_c' = eta_f e sin(c phi)`` with
    ``e = v - v_hat`` (eq. 3). ``beta_1`` is held at 0 so the phase is anchored to the
    fundamental's cosine and therefore well defined. ``alpha`` and ``beta`` are updated in
    place.

    Returns
    -------
    phase, omega, v_hat : float
        The new phase wrapped to [0, 2 pi), the new frequency, and the estimate before the step.
    """
    v_hat = fourier_estimate(phase, alpha, beta)
    e = signal - v_hat
    coupling = coupling_strength * e * math.sin(phase)
    for c in range(alpha.shape[0]):
        alpha[c] += dt * learning_rate * e * math.cos(c * phase)
        beta[c] += dt * learning_rate * e * math.sin(c * phase)
    beta[0] = 0.0
    if beta.shape[0] > 1:
        beta[1] = 0.0
    new_phase = (phase + dt * (omega - coupling)) % TWO_PI
    new_omega = omega - dt * coupling
    return new_phase, new_omega, v_hat


class FixedFrequency:
    """Phase advancing at a constant frequency: ``phi' = Omega``.

    Parameters
    ----------
    omega : float
        Frequency in rad/s.
    phase : float
        Initial phase in rad.
    """

    def __init__(self, omega: float, phase: float = 0.0) -> None:
        self.omega = require_omega(omega)
        self.phase = float(phase) % TWO_PI

    def step(self, dt: float, signal: float | None = None) -> float:
        """Advance by ``dt`` seconds (``signal`` is ignored) and return the new phase."""
        self.phase = (self.phase + dt * self.omega) % TWO_PI
        return self.phase


class AdaptiveFrequencyOscillator:
    """Adaptive frequency oscillator with an adaptive Fourier series (eq. 1-3).

    Parameters
    ----------
    omega : float
        Initial frequency estimate in rad/s.
    parameters : OscillatorParameters
        K, eta_f and the number of harmonics M.
    phase : float
        Initial phase in rad.
    signal_offset, signal_scale : float
        The input is normalised to ``(v - offset) / scale`` before it enters eq. 1-3, so the
        gains K and eta_f mean the same for a joint swinging 0.1 rad or 2 rad (their lock
        depends on K times the input amplitude). Use the signal's mean and
        ``sqrt(2) * std`` (its amplitude were it a sinusoid); ``alpha``/``beta``/``estimate``
        are in normalised units.

    Notes
    -----
    With no ``signal`` (or a non-finite one) the oscillator free-runs at its current
    ``omega``: the error is taken as zero, so the learned frequency and waveform are kept.
    ``omega`` never falls below :data:`OMEGA_MIN` (an input that stops cannot stop the phase).
    """

    def __init__(
        self,
        omega: float,
        parameters: OscillatorParameters | None = None,
        phase: float = 0.0,
        signal_offset: float = 0.0,
        signal_scale: float = 1.0,
    ) -> None:
        omega = require_omega(omega)
        if not (math.isfinite(signal_scale) and signal_scale > 0.0 and math.isfinite(signal_offset)):
            raise ValueError("signal offset must be finite and signal scale positive")
        self.signal_offset = float(signal_offset)
        self.signal_scale = float(signal_scale)
        self.parameters = parameters or OscillatorParameters()
        n = self.parameters.n_harmonics + 1
        self.alpha = np.zeros(n)
        self.beta = np.zeros(n)
        self.omega = float(omega)
        self.phase = float(phase) % TWO_PI
        self.estimate = 0.0

    def step(self, dt: float, signal: float | None = None) -> float:
        """Advance by ``dt`` seconds, locking onto ``signal``; return the new phase."""
        if signal is None or not math.isfinite(signal):
            self.estimate = fourier_estimate(self.phase, self.alpha, self.beta)
            self.phase = (self.phase + dt * self.omega) % TWO_PI
            return self.phase
        p = self.parameters
        phase, omega = self.phase, self.omega
        self.phase, self.omega, self.estimate = oscillator_step(
            self.phase,
            self.omega,
            self.alpha,
            self.beta,
            (float(signal) - self.signal_offset) / self.signal_scale,
            dt,
            p.coupling_strength,
            p.learning_rate,
        )
        if not (math.isfinite(self.phase) and math.isfinite(self.omega)):  # a diverged step: free-run instead
            self.phase, self.omega = (phase + dt * omega) % TWO_PI, omega
        self.omega = max(self.omega, OMEGA_MIN)
        return self.phase
