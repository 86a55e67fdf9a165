"""A demonstration, and the one check every recorded demonstration passes.

Files (``server/models/demo_files.py``), uploads and live recordings all end in
:func:`demonstration_from_samples`; the reference circles (``server/models/demos.py``) and the
default movement of any arm (``server/models/default_movement.py``) build a
:class:`Demonstration` directly.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAX_GAP",
    "MIN_PERIODS",
    "MIN_SAMPLES",
    "STILL_JOINT",
    "Demonstration",
    "DemonstrationError",
    "demonstration_from_samples",
    "sample_times",
]

MIN_SAMPLES = 10
"""Fewest samples a loaded demonstration may have."""

MIN_PERIODS = 2.0
"""Fewest periods a recording must span (its frequency and its pattern need two)."""

MAX_GAP = 3.0
"""A recorded time step longer than this many median steps is a gap."""

STILL_JOINT = 1e-9
"""A joint whose recorded range is below this (relative to its value) never moves."""

# Relative spread of the time steps below which a recording counts as uniformly sampled.
_UNIFORM_RTOL = 1e-6


class DemonstrationError(ValueError):
    """A demonstration cannot be made or read (one-line message naming the problem)."""


@dataclass(frozen=True)
class Demonstration:
    """A demonstrated joint trajectory.

    Attributes
    ----------
    time : numpy.ndarray, shape (T,)
        Sample times in seconds, strictly increasing and uniformly spaced.
    positions : numpy.ndarray, shape (T, n_joints)
        Joint positions at ``time``.
    frequency_hz : float or None
        Known fundamental frequency; None lets the adaptive oscillator find it.
    periodic : bool
        True: ``positions`` is exactly one period, sample ``T`` would equal sample 0.
    name : str
        A label (generator name or file stem).
    """

    time: np.ndarray
    positions: np.ndarray
    frequency_hz: float | None = None
    periodic: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.time, dtype=float)
        q = np.asarray(self.positions, dtype=float)
        if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0]:
            raise DemonstrationError(
                f"demonstration needs time (T,) and positions (T, n_joints), got {t.shape} and {q.shape}"
            )
        if t.shape[0] < 2:
            raise DemonstrationError(f"demonstration has {t.shape[0]} samples, needs at least 2")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise DemonstrationError("demonstration has non-finite values")
        if np.any(np.diff(t) <= 0):
            raise DemonstrationError("demonstration time is not strictly increasing")
        if self.frequency_hz is not None and not (math.isfinite(self.frequency_hz) and self.frequency_hz > 0):
            raise DemonstrationError(f"frequency_hz must be positive, got {self.frequency_hz}")
        object.__setattr__(self, "time", t)
        object.__setattr__(self, "positions", q)

    @property
    def n_samples(self) -> int:
        """Number of samples T."""
        return int(self.time.shape[0])

    @property
    def n_joints(self) -> int:
        """Number of joints."""
        return int(self.positions.shape[1])

    @property
    def dt(self) -> float:
        """Sampling period in seconds."""
        return float((self.time[-1] - self.time[0]) / (self.n_samples - 1))


def sample_times(frequency_hz: float, dt: float) -> np.ndarray:
    """``k dt`` for k = 0..T-1 with ``T dt = 1 / frequency_hz``: exactly one period."""
    if not (frequency_hz > 0 and dt > 0):
        raise DemonstrationError(f"need frequency_hz > 0 and dt > 0, got {frequency_hz}, {dt}")
    n = 1.0 / (frequency_hz * dt)
    T = int(round(n))
    if T < MIN_SAMPLES or abs(n - T) > 1e-9 * n:
        raise DemonstrationError(
            f"one period (1/{frequency_hz} s) must be a whole number (>= {MIN_SAMPLES}) of steps dt = {dt}"
        )
    return np.arange(T) * dt


def demonstration_from_samples(
    time,
    positions,
    *,
    frequency_hz: float | None = None,
    joint_names: Sequence[str] | None = None,
    active: Sequence[int] | None = None,
    name: str = "recording",
    source: str | None = None,
) -> Demonstration:
    """A recorded demonstration from its samples, checked as every recording is.

    Files, uploads and live recordings all pass this check. The time is shifted to start at
    0; a non-uniformly sampled recording is resampled, by linear interpolation per joint,
    onto a uniform grid whose step is the median of the recorded steps (spanning the recorded
    duration, the last partial step dropped); a step longer than :data:`MAX_GAP` median steps
    is a gap and refused (interpolating across it would invent motion).

    Parameters
    ----------
    time : array_like, shape (T,)
        Seconds, strictly increasing.
    positions : array_like, shape (T, n_joints)
        Joint positions (rad or m).
    frequency_hz : float, optional
        The recording's frequency, if known: it must then span at least :data:`MIN_PERIODS`
        periods. Without it the imitation extracts the frequency and refuses fewer than
        :data:`MIN_PERIODS` periods (``server.coaching.imitation.fit_pattern``).
    joint_names : sequence of str, optional
        Names of the columns (only for messages).
    active : sequence of int, optional
        Indices of the joints that take part; the others may stay still. Default: all.
    name : str
        The demonstration's label.
    source : str, optional
        What the samples came from (a path), to start every message with.

    Returns
    -------
    Demonstration
        ``frequency_hz`` as given, ``periodic=False``.

    Raises
    ------
    DemonstrationError
        Wrong shapes, non-finite values, fewer than ``MIN_SAMPLES`` samples, time not
        strictly increasing, a gap, no active joint that moves (a frozen robot), bad active
        indices, fewer than two periods of ``frequency_hz``.
    """
    where = f"{source}: " if source else ""
    t, q = _checked_arrays(time, positions, where)
    labels = _labels(joint_names, q.shape[1], where)
    median = _recorded_step(t, where)
    _require_motion(q, _active_indices(active, q.shape[1], where), labels, where)
    t, q = _uniform(t, q)
    if frequency_hz is not None:
        _require_periods(frequency_hz, t[-1] - t[0] + median, where)
    return Demonstration(t - t[0], q, None if frequency_hz is None else float(frequency_hz), False, name)


def _checked_arrays(time, positions, where: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        if np.iscomplexobj(time) or np.iscomplexobj(positions):  # astype(float) would drop the imaginary part
            raise TypeError
        t = np.array(time, dtype=float)
        q = np.array(positions, dtype=float)
    except (TypeError, ValueError):
        raise DemonstrationError(f"{where}time and positions must be arrays of real numbers") from None
    if q.ndim == 1 and t.ndim == 1 and q.shape == t.shape:
        q = q[:, None]
    if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0] or q.shape[1] < 1:
        raise DemonstrationError(
            f"{where}need time (T,) and positions (T, n_joints), got shapes {t.shape} and {q.shape}"
        )
    for label, arr in (("time", t), ("positions", q)):
        rows = np.flatnonzero(~np.all(np.isfinite(arr.reshape(arr.shape[0], -1)), axis=1))
        if rows.size:
            raise DemonstrationError(f"{where}non-finite {label} at sample {rows[0]} (0-based)")
    if t.shape[0] < MIN_SAMPLES:
        raise DemonstrationError(f"{where}{t.shape[0]} samples, need at least {MIN_SAMPLES}")
    return t, q


def _labels(joint_names, n: int, where: str) -> list[str]:
    if joint_names is None:
        return [f"joint {j + 1}" for j in range(n)]
    names = [str(x) for x in joint_names]
    if len(names) != n:
        raise DemonstrationError(f"{where}{n} joint columns but {len(names)} joint names")
    return [f"joint {j + 1} ({x})" for j, x in enumerate(names)]


def _recorded_step(t: np.ndarray, where: str) -> float:
    """The recording's step, the median of its time steps; refuse time that is not strictly
    increasing, and a gap (a step longer than :data:`MAX_GAP` median steps)."""
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise DemonstrationError(
            f"{where}time not strictly increasing at sample {bad[0] + 1} "
            f"({float(t[bad[0]]):.6g} s then {float(t[bad[0] + 1]):.6g} s)"
        )
    median = float(np.median(steps))
    gap = int(np.argmax(steps))
    if steps[gap] > MAX_GAP * median:
        raise DemonstrationError(
            f"{where}gap of {steps[gap]:.4g} s at t = {t[gap] - t[0]:.4g} s (sample {gap + 1}), "
            f"the recording's step is {median:.4g} s: record without interruption"
        )
    return median


def _active_indices(active, n: int, where: str) -> np.ndarray:
    if active is None:
        return np.arange(n)
    try:
        idx = np.array(list(active), dtype=int)
    except (TypeError, ValueError):
        raise DemonstrationError(f"{where}active joints must be joint indices, got {active!r}") from None
    if idx.size == 0 or idx.ndim != 1 or np.any(idx < 0) or np.any(idx >= n) or np.unique(idx).size != idx.size:
        raise DemonstrationError(f"{where}active joints must be distinct indices in 0..{n - 1}, got {idx.tolist()}")
    return idx


def _require_motion(q: np.ndarray, active: np.ndarray, labels: list[str], where: str) -> None:
    """Refuse a recording in which no active joint moves (a frozen robot).

    A single still joint is no reason to refuse (a wrist joint that does not move the
    end-effector, a joint the coach kept still): its pattern is constant.
    """
    span = np.ptp(q[:, active], axis=0)
    still = span <= STILL_JOINT * np.maximum(1.0, np.abs(q[:, active]).max(axis=0))
    if np.all(still):
        joints = ", ".join(labels[j] for j in active[:4]) + (", ..." if active.size > 4 else "")
        raise DemonstrationError(
            f"{where}the robot never moves (no active joint changes: {joints}): record while "
            "the arm is moved, or check that the joint states arrive"
        )


def _uniform(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep a uniformly sampled recording; resample a non-uniform one (median step)."""
    steps = np.diff(t)
    dt = float(np.median(steps))
    if np.max(np.abs(steps - dt)) <= _UNIFORM_RTOL * dt:
        return t, q
    n = int(math.floor((t[-1] - t[0]) / dt * (1 + 1e-12))) + 1
    grid = t[0] + dt * np.arange(n)
    resampled = np.column_stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])])
    return grid, resampled


def _require_periods(frequency_hz, duration: float, where: str) -> None:
    """Refuse a frequency that is not a positive number of Hz, and a recording of ``duration``
    seconds that spans fewer than :data:`MIN_PERIODS` of its periods."""
    if (
        isinstance(frequency_hz, bool)
        or not isinstance(frequency_hz, numbers.Real)
        or not (math.isfinite(frequency_hz) and frequency_hz > 0)
    ):
        raise DemonstrationError(f"frequency must be a positive number of Hz, got {frequency_hz!r}")
    periods = duration * frequency_hz
    if periods < MIN_PERIODS:
        raise DemonstrationError(
            f"{where}{periods:.2f} periods of {frequency_hz:g} Hz; record at least {MIN_PERIODS:g} "
            f"({MIN_PERIODS / frequency_hz:.3g} s; 3 or more is better)"
        )
