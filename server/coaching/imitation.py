"""Imitation of a demonstration (eq. 8-11): its frequency, its phase, its periodic pattern.

A reference demonstration is exactly one period and is learned as it is. A recording (any
length, noisy, starting at any phase) is first reduced to its periodic pattern: the Fourier
series of eq. 3 at the frequency Omega, fitted by least squares to every sample, beside a
slow polynomial trend (the drift of the mean) that is dropped. This is the batch form of
what the adaptive oscillator (eq. 1-3) converges to, and it is why a recording of 2 or 2.5
periods learns as well as a long one: nothing is replayed end-to-start, every sample is
placed at its own phase ``phi = phi_0 + Omega t``. Omega, when not given, comes from a
zero-padded spectrum refined by the least-squares fit itself.

Stateless kernels first, then :class:`PeriodicPattern` and the three steps a
:class:`~server.coaching.session.CoachingLoop` takes when it is built: choose the phase
source, imitate, settle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.models.demos import MIN_PERIODS, DemonstrationError
from server.coaching.dmp import imitation_target, periodic_derivatives
from server.coaching.parameters import EngineParameters
from server.coaching.phase import TWO_PI, AdaptiveFrequencyOscillator, FixedFrequency, require_omega

MAX_PASSES = 50
"""Most imitation passes over a demonstration, whatever ``imitation_periods`` asks."""

TREND_DEGREE = 2
"""Degree of the polynomial fitted as the drift of a recording's mean."""

FIT_SAMPLES = 2048
"""Samples (at most, evenly strided) the frequency search fits at each trial frequency."""


# --------------------------------------------------------------------------- kernels
def fourier_basis(phase: np.ndarray, n_harmonics: int) -> np.ndarray:
    """Columns ``cos(m phi), sin(m phi)`` for m = 1..M (eq. 3 without its constant), (n, 2M)."""
    m = np.arange(1, n_harmonics + 1)
    angles = np.outer(phase, m)
    return np.hstack([np.cos(angles), np.sin(angles)])


def trend_basis(time: np.ndarray, degree: int) -> np.ndarray:
    """Legendre polynomials 0..degree of the time mapped onto [-1, 1], (n, degree + 1).

    The constant column is the pattern's centre g; the others are the drift of the mean.
    """
    span = max(float(time[-1] - time[0]), 1e-12)
    tau = 2.0 * (time - time[0]) / span - 1.0
    return np.polynomial.legendre.legvander(tau, degree)


def fit_fourier_series(time, positions, omega, phase_offset=0.0, n_harmonics=12, degree=TREND_DEGREE):
    """Least-squares fit ``q(t) = trend(t) + sum_m a_m cos(m phi) + b_m sin(m phi)``, ``phi = phi_0 + Omega t``.

    Returns
    -------
    trend : ndarray, shape (degree + 1, k)
        Legendre coefficients of the trend; row 0 is the centre g.
    cosines, sines : ndarray, shape (k, M)
    residual : float
        Root-mean-square residual over all samples and joints (rad).
    """
    basis = np.hstack([trend_basis(time, degree), fourier_basis(phase_offset + omega * time, n_harmonics)])
    coefficients = _least_squares(basis, positions)
    residual = float(np.sqrt(np.mean((positions - np.einsum("ni,ik->nk", basis, coefficients)) ** 2)))
    t, m = degree + 1, n_harmonics
    return coefficients[:t], coefficients[t : t + m].T, coefficients[t + m :].T, residual


def _least_squares(basis: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``argmin_c |basis c - values|`` by the normal equations.

    The columns (Legendre trend, Fourier series over at least two periods) are close to
    orthogonal, so the normal equations are well conditioned; ``einsum`` keeps this off the
    threaded BLAS, which on a shared machine spins more than it computes.
    """
    gram = np.einsum("ni,nj->ij", basis, basis)
    return np.linalg.solve(gram + 1e-12 * np.trace(gram) * np.eye(gram.shape[0]), np.einsum("ni,nk->ik", basis, values))


def spectral_frequency(time: np.ndarray, positions: np.ndarray) -> float:
    """Fundamental frequency (Hz) from the zero-padded spectrum of the detrended joints.

    Hann window, 16x zero padding, the power of all joints summed, the peak refined by a
    parabola through the log power of its three bins. A peak with a sub-harmonic carrying at
    least a tenth of its power, as a local maximum of its own, is a harmonic: the
    sub-harmonic is taken. Frequencies below one
    period per recording are not searched.
    """
    n = time.shape[0]
    dt = float(time[1] - time[0])
    trend = trend_basis(time, TREND_DEGREE)
    detrended = positions - np.einsum("ni,ik->nk", trend, _least_squares(trend, positions))
    size = 1 << int(math.ceil(math.log2(16 * n)))
    power = (np.abs(np.fft.rfft(detrended * np.hanning(n)[:, None], size, axis=0)) ** 2).sum(axis=1)
    frequencies = np.fft.rfftfreq(size, dt)
    lowest = int(math.ceil(size / n))  # bin of one period per recording
    if lowest + 2 >= power.shape[0] or not np.any(power[lowest:] > 0):
        raise DemonstrationError("the recording does not move: no frequency to extract")

    def refined(k):
        k = min(max(k, 1), power.shape[0] - 2)
        a, b, c = np.log(np.maximum(power[k - 1 : k + 2], 1e-300))
        shift = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) < 0 else 0.0
        return float(frequencies[k] + np.clip(shift, -0.5, 0.5) * (frequencies[1] - frequencies[0]))

    peak = lowest + int(np.argmax(power[lowest:]))
    for divisor in (4, 3, 2):  # the lowest sub-harmonic that is really there
        k = int(round(peak / divisor))
        if k < lowest:
            continue
        window = slice(max(k - size // n, lowest), k + size // n + 1)
        local = window.start + int(np.argmax(power[window]))
        # a peak of its own, not the skirt of the main lobe (which rises to the window's edge)
        if window.start < local < window.stop - 1 and power[local] >= 0.1 * power[peak]:
            return refined(local)
    return refined(peak)


def estimate_frequency(time: np.ndarray, positions: np.ndarray, n_harmonics: int = 12) -> float:
    """Frequency (rad/s) of a recording: the spectral peak refined by the Fourier-series fit.

    The fit's residual is minimised over Omega within +-0.3 spectral bins (1/T each) of the
    spectral estimate: first on a grid of 31 points, then by golden-section search around
    the best, on at most :data:`FIT_SAMPLES` of the samples. With 2 or more periods this gives
    Omega within 0.01 % on clean and noisy planar circles (``tests/unit/test_recordings.py``).
    """
    duration = float(time[-1] - time[0]) + float(time[1] - time[0])
    coarse = TWO_PI * spectral_frequency(time, positions)
    half_width = TWO_PI * 0.3 / duration
    low, high = max(coarse - half_width, 0.5 * coarse), coarse + half_width
    # The search needs no more than ~2000 samples (a long 500 Hz recording is oversampled for
    # M harmonics); every sample is used by the final fit (fit_pattern).
    stride = max(1, time.shape[0] // FIT_SAMPLES)
    time, positions = time[::stride], positions[::stride]
    samples_per_period = TWO_PI / (high * float(time[1] - time[0]))
    n_harmonics = max(1, min(n_harmonics, int(samples_per_period / 4)))

    def residual(omega):
        return fit_fourier_series(time, positions, omega, 0.0, n_harmonics)[3]

    grid = np.linspace(low, high, 31)
    best = int(np.argmin([residual(w) for w in grid]))
    a, b = grid[max(best - 1, 0)], grid[min(best + 1, grid.shape[0] - 1)]
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - golden * (b - a), a + golden * (b - a)
    fc, fd = residual(c), residual(d)
    for _ in range(40):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - golden * (b - a)
            fc = residual(c)
        else:
            a, c, fc = c, d, fd
            d = a + golden * (b - a)
            fd = residual(d)
    return 0.5 * (a + b)


# --------------------------------------------------------------------------- the pattern
@dataclass(frozen=True)
class PeriodicPattern:
    """One period of a demonstration: ``q(phi) = g + sum_m a_m cos(m phi) + b_m sin(m phi)``.

    Attributes
    ----------
    omega : float
        Frequency Omega (rad/s).
    phase_offset : float
        Phase at the recording's first sample: sample ``n`` is at ``phi_0 + Omega t_n``.
    goal : ndarray, shape (k,)
        Centre of oscillation g (the trend at the middle of the recording).
    cosines, sines : ndarray, shape (k, M)
    periods : float
        Periods the recording spans (samples times dt times Omega / 2 pi).
    residual : float
        RMS distance of the samples from pattern plus trend (rad): noise, and what the
        series cannot follow.
    """

    omega: float
    phase_offset: float
    goal: np.ndarray
    cosines: np.ndarray
    sines: np.ndarray
    periods: float
    residual: float

    def phase_at(self, time) -> np.ndarray:
        """Phase of the recording at ``time`` (s from its first sample), unwrapped."""
        return self.phase_offset + self.omega * np.asarray(time, dtype=float)

    def positions(self, phase) -> np.ndarray:
        """Joint positions at ``phase``, (n, k)."""
        basis = fourier_basis(np.atleast_1d(phase), self.cosines.shape[1])
        return self.goal + np.einsum("ni,ki->nk", basis, np.hstack([self.cosines, self.sines]))

    def derivatives(self, phase) -> tuple[np.ndarray, np.ndarray]:
        """Joint velocities and accelerations at ``phase`` (time derivatives, at Omega), (n, k) each."""
        m = np.arange(1, self.cosines.shape[1] + 1)
        basis = fourier_basis(np.atleast_1d(phase), m.shape[0])
        velocity = np.hstack([self.sines * m, -self.cosines * m]) * self.omega
        acceleration = -np.hstack([self.cosines * m**2, self.sines * m**2]) * self.omega**2
        return np.einsum("ni,ki->nk", basis, velocity), np.einsum("ni,ki->nk", basis, acceleration)


def fit_pattern(demonstration, n_harmonics: int = 12, frequency_hz: float | None = None) -> PeriodicPattern:
    """The periodic pattern of a recorded demonstration.

    With a frequency (``frequency_hz`` or the demonstration's), phase 0 is the recording's
    first sample. Without, Omega is estimated (:func:`estimate_frequency`) and the phase is
    the oscillator's: phase 0 where the fundamental of the joint that moves most peaks
    (eq. 3 with beta_1 = 0), so an oscillator that later follows that joint keeps it.

    Raises
    ------
    DemonstrationError
        Fewer than :data:`MIN_PERIODS` periods, or nothing moves.
    """
    time = np.asarray(demonstration.time, dtype=float)
    time = time - time[0]
    positions = np.asarray(demonstration.positions, dtype=float)
    dt = float(time[1] - time[0])
    duration = time[-1] + dt
    frequency_hz = frequency_hz if frequency_hz is not None else demonstration.frequency_hz
    if frequency_hz is not None:
        omega = require_omega(TWO_PI * float(frequency_hz))
    else:
        omega = estimate_frequency(time, positions, n_harmonics)
    periods = duration * omega / TWO_PI
    if periods < MIN_PERIODS:
        raise DemonstrationError(
            f"the recording spans {periods:.2f} periods of {omega / TWO_PI:.3g} Hz; record at least "
            f"{MIN_PERIODS:g} whole periods ({MIN_PERIODS / (omega / TWO_PI):.3g} s here; 3 or more is better)"
        )
    n_harmonics = max(1, min(n_harmonics, int(0.5 * TWO_PI / (omega * dt)) - 1))  # below Nyquist
    phase_offset = 0.0
    trend, cosines, sines, residual = fit_fourier_series(time, positions, omega, 0.0, n_harmonics)
    if frequency_hz is None:
        j = int(np.argmax(np.hypot(cosines, sines).sum(axis=1)))
        phase_offset = -math.atan2(sines[j, 0], cosines[j, 0])
        trend, cosines, sines, residual = fit_fourier_series(time, positions, omega, phase_offset, n_harmonics)
    goal = np.polynomial.legendre.legval(0.0, trend)  # the trend at the middle of the recording
    return PeriodicPattern(float(omega), float(phase_offset), goal, cosines, sines, float(periods), residual)


# --------------------------------------------------------------------------- building a loop
@dataclass(frozen=True)
class Imitation:
    """What a loop learned from: the demonstration's frequency, phase and (recordings) pattern.

    ``pattern`` is None for a reference demonstration (exactly one period, learned as is).
    """

    omega: float
    phase_offset: float
    periods: float
    pattern: PeriodicPattern | None = None

    def sample_phases(self, demonstration) -> np.ndarray:
        """The phase (unwrapped, rad) each sample of ``demonstration`` was learned at."""
        time = np.asarray(demonstration.time, dtype=float)
        return self.phase_offset + self.omega * (time - time[0])


def phase_source_for(demonstration, parameters: EngineParameters) -> tuple[Imitation, object]:
    """The imitation's phase and the loop's phase source.

    A given frequency: :class:`FixedFrequency`. A reference demonstration without one: its
    period is its length. A recording without one: an :class:`AdaptiveFrequencyOscillator`
    started on the fitted pattern, i.e. at the estimated Omega with the Fourier series of the
    joint that moves most as its eq. 3 estimate (in its normalised units).
    """
    if demonstration.periodic:
        n, dt = demonstration.positions.shape[0], _sample_period(demonstration)
        frequency = demonstration.frequency_hz or 1.0 / (n * dt)
        omega = require_omega(TWO_PI * float(frequency))
        return Imitation(omega, 0.0, n * dt * omega / TWO_PI), FixedFrequency(omega)
    pattern = fit_pattern(demonstration, parameters.dmp.n_kernels // 2)
    imitation = Imitation(pattern.omega, pattern.phase_offset, pattern.periods, pattern)
    if demonstration.frequency_hz is not None:
        return imitation, FixedFrequency(pattern.omega)
    j = int(np.argmax(np.hypot(pattern.cosines, pattern.sines).sum(axis=1)))
    scale = float(np.sqrt(np.sum(pattern.cosines[j] ** 2 + pattern.sines[j] ** 2)))  # sqrt(2) x std
    oscillator = AdaptiveFrequencyOscillator(pattern.omega, parameters.oscillator, 0.0, float(pattern.goal[j]), scale)
    m = min(oscillator.alpha.shape[0] - 1, pattern.cosines.shape[1])
    oscillator.alpha[1 : m + 1] = pattern.cosines[j, :m] / scale
    oscillator.beta[2 : m + 1] = pattern.sines[j, 1:m] / scale  # beta_1 = 0: the phase convention
    return imitation, oscillator


def imitation_samples(demonstration, imitation: Imitation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Phases, positions, velocities and accelerations of one imitation pass.

    A reference demonstration: its samples, with circular derivatives. A recording: its
    whole periods, each sample at its own phase, the pattern's values there.
    """
    dt = _sample_period(demonstration)
    positions = np.asarray(demonstration.positions, dtype=float)
    if imitation.pattern is None:
        phases = (imitation.omega * dt * np.arange(positions.shape[0])) % TWO_PI
        return (phases, positions, *periodic_derivatives(positions, dt))
    n = int(round(math.floor(imitation.periods + 1e-9) * TWO_PI / (imitation.omega * dt)))
    phases = imitation.pattern.phase_at(dt * np.arange(n)) % TWO_PI
    return (phases, imitation.pattern.positions(phases), *imitation.pattern.derivatives(phases))


def imitate(loop, demonstration, imitation: Imitation) -> int:
    """Imitation learning (eq. 8-11) of ``loop``'s DMP, in passes over whole periods.

    Learns at least ``parameters.imitation_periods`` periods, in at most :data:`MAX_PASSES`
    passes. Returns the number of passes.
    """
    p, dmp = loop.parameters, loop.dmp
    omega = require_omega(imitation.omega)
    phases, y, y_dot, y_ddot = imitation_samples(demonstration, imitation)
    targets = imitation_target(y, y_dot, y_ddot, dmp.goal, omega, p.dmp.alpha_z, p.dmp.beta_z)
    per_pass = max(phases.shape[0] * omega * _sample_period(demonstration) / TWO_PI, 1e-9)
    passes = int(min(MAX_PASSES, max(1, math.ceil(p.imitation_periods / per_pass - 1e-9))))
    psi = np.exp(dmp.width * (np.cos(phases[:, None] - dmp.centers[None, :]) - 1.0))  # eq. 7, every sample
    for _ in range(passes):
        for n in range(phases.shape[0]):
            dmp.psi[:] = psi[n]
            loop.learner.imitate(dmp.weights, dmp.psi, targets[n], loop.amplitude)
    return passes


def settle(loop, demonstration, imitation: Imitation, periods: int = 3) -> None:
    """Run the learned pattern from the demonstration's phase-0 state until it is on its
    limit cycle, and leave the phase at 0 (the run's t = 0)."""
    omega = require_omega(loop.phase_source.omega)
    if imitation.pattern is None:
        positions, dt = np.asarray(demonstration.positions, dtype=float), _sample_period(demonstration)
        y0, y_dot0 = positions[0], (positions[1] - positions[0]) / dt
    else:
        y0 = imitation.pattern.positions(0.0)[0]
        y_dot0 = imitation.pattern.derivatives(0.0)[0][0]
    loop.dmp.reset(y0, y_dot0, omega)
    loop.phase_source.phase = 0.0
    for _ in range(int(round(periods * TWO_PI / (omega * loop.dt)))):
        loop.dmp.step(loop.phase_source.phase, loop.phase_source.omega, loop.dt)
        loop.phase_source.step(loop.dt)
    loop.phase_source.phase = 0.0
    loop.state.t = 0.0


def goal_of(demonstration, imitation: Imitation) -> np.ndarray:
    """The DMP's goal g: the centre of the pattern (a reference demonstration's mean)."""
    if imitation.pattern is None:
        return np.asarray(demonstration.positions, dtype=float).mean(axis=0)
    return imitation.pattern.goal.copy()


def _sample_period(demonstration) -> float:
    time = np.asarray(demonstration.time, dtype=float)
    return float(np.median(np.diff(time)))
