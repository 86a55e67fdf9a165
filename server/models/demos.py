"""Demonstrations: the joint trajectories a DMP imitates before coaching starts.

The reference demonstrations (README, "Decisions": the experiments) are generated here (a circle per robot,
exactly one period of an exactly periodic joint path); recorded ones are read from CSV or
NPZ files by :func:`load_demonstration` and written by :func:`save_demonstration`.
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass

import numpy as np

from server.models.robots import Robot, load_robot

__all__ = [
    "MAX_GAP",
    "MIN_PERIODS",
    "MIN_SAMPLES",
    "Demonstration",
    "DemonstrationError",
    "default_demonstration",
    "load_demonstration",
    "planar_circle",
    "save_demonstration",
    "talos_circle",
]

MIN_SAMPLES = 10
"""Fewest samples a loaded demonstration may have."""

MIN_PERIODS = 2.0
"""Fewest periods a recording must span (its frequency and its pattern need two)."""

MAX_GAP = 3.0
"""A recorded time step longer than this many median steps is a gap."""

STILL_JOINT = 1e-9
"""A joint whose recorded range is below this (relative to its value, rad) never moves."""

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
                f"demonstration needs time (T,) and positions (T, n_joints), got "
                f"{t.shape} and {q.shape}"
            )
        if t.shape[0] < 2:
            raise DemonstrationError(f"demonstration has {t.shape[0]} samples, needs at least 2")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise DemonstrationError("demonstration has non-finite values")
        if np.any(np.diff(t) <= 0):
            raise DemonstrationError("demonstration time is not strictly increasing")
        if self.frequency_hz is not None and not (
            math.isfinite(self.frequency_hz) and self.frequency_hz > 0
        ):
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


# --------------------------------------------------------------------------------------
# Reference demonstrations
# --------------------------------------------------------------------------------------

# Orientation of link 3 held fixed along the planar circle, and the elbow branch: chosen
# (by a sweep) so the whole circle keeps every joint >= 0.66 rad inside +-pi and the 2x3
# position Jacobian's smallest singular value >= 0.5 (far from the stretched singularity).
_PLANAR_PHI = math.pi / 4
_PLANAR_ELBOW = 1.0  # +1: q2 > 0 (q2 spans about 45..142 degrees)


def _samples(frequency_hz: float, dt: float) -> np.ndarray:
    if not (frequency_hz > 0 and dt > 0):
        raise DemonstrationError(f"need frequency_hz > 0 and dt > 0, got {frequency_hz}, {dt}")
    n = 1.0 / (frequency_hz * dt)
    T = int(round(n))
    # Exactly one period: t_k = k*dt, k = 0..T-1, T*dt = 1/f.
    if T < MIN_SAMPLES or abs(n - T) > 1e-9 * n:
        raise DemonstrationError(
            f"one period (1/{frequency_hz} s) must be a whole number (>= {MIN_SAMPLES}) "
            f"of steps dt = {dt}"
        )
    return np.arange(T) * dt


def planar_circle(
    robot: Robot,
    center=(1.8, 0.1),
    radius: float = 0.6,
    frequency_hz: float = 0.5,
    dt: float = 0.002,
) -> Demonstration:
    """One period of the planar robot drawing a circle (paper Sec. III).

    Analytic inverse kinematics with link 3 held at 45 degrees and the elbow branch
    ``q2 > 0``, so the joint path is smooth and exactly periodic. The end-effector starts
    at ``center + (radius, 0)`` and runs counter-clockwise.

    Parameters
    ----------
    robot : Robot
        ``planar3`` (three 1 m links, end-effector at the tip).
    center : (float, float)
        Circle centre in the x-y plane (m).
    radius : float
        Circle radius (m).
    frequency_hz : float
        Frequency of the motion; one period must be a whole number of steps ``dt``.
    dt : float
        Sampling period (s).

    Returns
    -------
    Demonstration
        ``time`` = k*dt for k = 0..T-1 with T*dt = 1/frequency_hz, ``periodic=True``.

    Raises
    ------
    DemonstrationError
        Not the planar robot, a circle out of reach, or joint limits violated.
    """
    if robot.n_joints != 3 or robot.task_dim != 2:
        raise DemonstrationError(f"planar_circle needs the planar3 robot, got {robot.name!r}")
    t = _samples(frequency_hz, dt)
    theta = 2.0 * np.pi * frequency_hz * t
    p = np.asarray(center, dtype=float)[None, :] + radius * np.c_[np.cos(theta), np.sin(theta)]
    # Wrist (joint 3) position with link 3 at angle phi, then two-link IK for it.
    w = p - np.array([math.cos(_PLANAR_PHI), math.sin(_PLANAR_PHI)])
    c2 = (np.sum(w * w, axis=1) - 2.0) / 2.0
    if np.any(np.abs(c2) > 1.0 - 1e-9):
        raise DemonstrationError(f"circle centre {tuple(center)} radius {radius} is out of reach")
    q2 = _PLANAR_ELBOW * np.arccos(c2)
    q1 = np.arctan2(w[:, 1], w[:, 0]) - np.arctan2(np.sin(q2), 1.0 + np.cos(q2))
    q3 = _PLANAR_PHI - q1 - q2
    positions = np.c_[q1, q2, q3]
    if np.any(np.abs(np.diff(positions, axis=0)) > 0.5) or not all(
        robot.within_limits(q) for q in (positions.min(0), positions.max(0))
    ):
        raise DemonstrationError("planar circle leaves the joint limits or is discontinuous")
    # Guard against a robot whose end-effector frame is not the tip of link 3.
    x0 = load_robot(robot.name).ee_position(positions[0])[:2]
    if np.linalg.norm(x0 - p[0]) > 1e-9:
        raise DemonstrationError(
            f"robot {robot.name!r} is not the planar3 arm with its tip as end-effector"
        )
    return Demonstration(t, positions, float(frequency_hz), True, "planar_circle")


_TALOS_Q_REF = (-0.3, 0.5, 0.3, -1.5, 0.3, 0.0, 0.0)
_talos_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_talos_lock = threading.Lock()


def talos_circle(
    robot: Robot,
    radius: float = 0.1,
    frequency_hz: float = 0.5,
    q_ref=_TALOS_Q_REF,
    dt: float = 0.002,
) -> Demonstration:
    """One period of the Talos arm drawing a circle in the y-z plane (paper Sec. IV).

    The circle is centred at the end-effector position of ``q_ref``; the end-effector
    starts at ``centre + (0, radius, 0)`` and runs counter-clockwise seen from +x. The
    redundancy (7 joints, 3-D task) is resolved by discrete closed-loop IK, per step

        q <- q + J# (x_d - x(q)) + (I - J# J) k_p (q_ref - q),

    with J# the damped pseudo-inverse of the position Jacobian and a posture task pulling
    towards ``q_ref`` in the null space. The map over one period contracts, so after a few
    periods the joint path repeats (to ~1e-15 rad); the last period, polished by Newton
    steps onto the circle, is returned. Results are cached per robot and arguments.

    Parameters
    ----------
    robot : Robot
        A 7-joint robot with a 3-D task, e.g. ``talos_left_arm``.
    radius : float
        Circle radius (m).
    frequency_hz : float
        Frequency of the motion; one period must be a whole number of steps ``dt``.
    q_ref : sequence of float
        Posture at whose end-effector position the circle is centred.
    dt : float
        Sampling period (s).

    Returns
    -------
    Demonstration
        One period, ``periodic=True``.

    Raises
    ------
    DemonstrationError
        The IK does not settle on a periodic path, leaves the circle or the joint limits.
    """
    q_ref = np.asarray(q_ref, dtype=float)
    if robot.task_dim != 3 or q_ref.shape != (robot.n_joints,):
        raise DemonstrationError(
            f"talos_circle needs a 3-D task and q_ref with {robot.n_joints} joints, "
            f"got task_dim {robot.task_dim} and {q_ref.shape[0]} values"
        )
    key = (robot.name, float(radius), float(frequency_hz), tuple(q_ref.tolist()), float(dt))
    with _talos_lock:
        if key not in _talos_cache:
            _talos_cache[key] = _talos_circle(robot.name, radius, frequency_hz, q_ref, dt)
        t, positions = _talos_cache[key]
    return Demonstration(t.copy(), positions.copy(), float(frequency_hz), True, "talos_circle")


def _talos_circle(name, radius, frequency_hz, q_ref, dt):
    # A private robot: never touch the caller's data (its loop may be running).
    robot = load_robot(name)
    t = _samples(frequency_hz, dt)
    T = t.shape[0]
    theta = 2.0 * np.pi * frequency_hz * t
    center = robot.ee_position(q_ref)
    targets = center + radius * np.c_[np.zeros(T), np.cos(theta), np.sin(theta)]

    n = robot.n_joints
    eye = np.eye(n)
    damping2 = 1e-6  # (1e-3)^2: the arm stays far from singular, this only guards
    k_posture = 0.02  # per step: 10 /s at dt = 2 ms, contracts the null space quickly

    def pinv(J):
        return J.T @ np.linalg.inv(J @ J.T + damping2 * np.eye(3))

    # Reach the start point from q_ref first (the CLIK below then starts on the circle).
    q = q_ref.copy()
    for _ in range(100):
        x, J = robot.kinematics(q)
        Jp = pinv(J)
        q = q + Jp @ (targets[0] - x) + (eye - Jp @ J) @ (k_posture * 5 * (q_ref - q))

    positions = np.empty((T, n))
    repeat = np.inf
    for _period in range(60):
        q_start = q.copy()
        for k in range(T):
            positions[k] = q
            x, J = robot.kinematics(q)
            Jp = pinv(J)
            q = q + Jp @ (targets[(k + 1) % T] - x) + (eye - Jp @ J) @ (k_posture * (q_ref - q))
        repeat = float(np.max(np.abs(q - q_start)))
        if repeat < 1e-14:
            break
    if repeat > 1e-10:
        raise DemonstrationError(
            f"talos circle IK did not settle (period-to-period change {repeat:.1e} rad)"
        )

    # Polish every sample onto the circle by minimum-norm Newton steps; a function of the
    # sample alone, so the polished path is as periodic as the settled one.
    for k in range(T):
        q = positions[k]
        for _ in range(3):
            x, J = robot.kinematics(q)
            err = targets[k] - x
            if np.max(np.abs(err)) < 1e-13:
                break
            q = q + pinv(J) @ err
        positions[k] = q
    off = float(np.max(np.linalg.norm(robot.ee_path(positions) - targets, axis=1)))
    if off > 1e-6:
        raise DemonstrationError(f"talos circle IK is {off:.1e} m off the circle")
    if not all(robot.within_limits(q) for q in positions):
        raise DemonstrationError("talos circle leaves the joint limits")
    return t, positions


def default_demonstration(robot: Robot) -> Demonstration:
    """The reference demonstration of a built-in robot (one period of a circle).

    ``planar3``: :func:`planar_circle`; ``talos_left_arm``: :func:`talos_circle`.

    Raises
    ------
    DemonstrationError
        For any other robot (a URDF robot needs a recorded file, see
        :func:`load_demonstration`).
    """
    base = robot.name.partition("#")[0]
    if base == "planar3":
        return planar_circle(robot)
    if base == "talos_left_arm":
        return talos_circle(robot)
    raise DemonstrationError(
        f"robot {robot.name!r} has no default demonstration; record one and load it "
        "(CSV or NPZ)"
    )


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------


def load_demonstration(path, n_joints: int, frequency_hz: float | None = None) -> Demonstration:
    """Read a recorded demonstration from a CSV or NPZ file.

    CSV: one row per sample, columns ``time, q_1, ..., q_n`` separated by commas,
    semicolons or whitespace; an optional header line; blank lines and lines starting
    with ``#`` are skipped. NPZ: arrays ``time`` and ``positions`` (or ``t`` and ``q``),
    positions of shape (T, n_joints).

    The time is shifted to start at 0. A non-uniformly sampled recording is resampled,
    by linear interpolation per joint, onto a uniform grid whose step is the median of
    the recorded steps (spanning the recorded duration, the last partial step dropped);
    a step longer than :data:`MAX_GAP` median steps is a gap and refused (interpolating
    across it would invent motion).

    Parameters
    ----------
    path : str or os.PathLike
        ``.csv`` (or ``.txt``) or ``.npz`` file.
    n_joints : int
        Number of joints the robot has.
    frequency_hz : float, optional
        The recording's frequency, if known: it must then span at least
        :data:`MIN_PERIODS` periods. Without it the imitation extracts the frequency and
        counts the periods itself.

    Returns
    -------
    Demonstration
        ``frequency_hz`` as given (None: the imitation extracts it), ``periodic=False``.

    Raises
    ------
    DemonstrationError
        Missing file, unknown extension, unreadable or malformed content, wrong joint
        count, non-finite values, fewer than ``MIN_SAMPLES`` samples, time not strictly
        increasing, a gap, a joint that never moves, fewer than two periods of
        ``frequency_hz``.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".csv", ".txt", ".npz"):
        raise DemonstrationError(_unknown_type(ext))
    if not os.path.isfile(path):
        raise DemonstrationError(f"demonstration file not found: {path}")
    if ext == ".npz":
        t, q = _read_npz(path, n_joints)
    else:
        t, q = _read_csv(path, n_joints)
    if t.shape[0] < MIN_SAMPLES:
        raise DemonstrationError(f"{path}: {t.shape[0]} samples, need at least {MIN_SAMPLES}")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        raise DemonstrationError(
            f"{path}: time not strictly increasing at sample {bad[0] + 1} "
            f"({float(t[bad[0]]):.6g} s then {float(t[bad[0] + 1]):.6g} s)"
        )
    median = float(np.median(steps))
    gap = int(np.argmax(steps))
    if steps[gap] > MAX_GAP * median:
        raise DemonstrationError(
            f"{path}: gap of {steps[gap]:.4g} s at t = {t[gap] - t[0]:.4g} s (sample {gap + 1}), "
            f"the recording's step is {median:.4g} s: record without interruption"
        )
    still = np.flatnonzero(np.ptp(q, axis=0) <= STILL_JOINT * np.maximum(1.0, np.abs(q).max(axis=0)))
    if still.size:
        raise DemonstrationError(
            f"{path}: joint {still[0] + 1} never moves (constant {q[0, still[0]]:.6g}): "
            "a dead channel or a wrong column? every joint must be recorded"
        )
    t, q = _uniform(t, q)
    if frequency_hz is not None:
        if not (math.isfinite(frequency_hz) and frequency_hz > 0):
            raise DemonstrationError(f"frequency must be a positive number of Hz, got {frequency_hz!r}")
        periods = (t[-1] - t[0] + median) * frequency_hz
        if periods < MIN_PERIODS:
            raise DemonstrationError(
                f"{path}: {periods:.2f} periods of {frequency_hz:g} Hz; record at least {MIN_PERIODS:g} "
                f"({MIN_PERIODS / frequency_hz:.3g} s; 3 or more is better)"
            )
    stem = os.path.splitext(os.path.basename(path))[0]
    return Demonstration(t - t[0], q, None if frequency_hz is None else float(frequency_hz), False, stem)


def _unknown_type(ext: str) -> str:
    return f"unknown demonstration file type {ext or '(none)'!r} (use .csv or .npz)"


def _read_npz(path: str, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = set(archive.files)
            for tk, qk in (("time", "positions"), ("t", "q")):
                if tk in keys and qk in keys:
                    t = np.array(archive[tk])
                    q = np.array(archive[qk])
                    break
            else:
                raise DemonstrationError(
                    f"{path}: NPZ needs arrays 'time' and 'positions' (or 't' and 'q'), "
                    f"has {sorted(keys)}"
                )
    except DemonstrationError:
        raise
    except Exception as exc:  # bad zip, pickled objects, truncated file
        reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        raise DemonstrationError(f"{path}: unreadable NPZ file ({reason})") from None
    # real numbers only: a complex array would lose its imaginary part in astype(float)
    if not (np.issubdtype(t.dtype, np.number) and np.issubdtype(q.dtype, np.number)) or \
            np.iscomplexobj(t) or np.iscomplexobj(q):
        raise DemonstrationError(f"{path}: time and positions must be arrays of real numbers")
    t = t.astype(float)
    q = q.astype(float)
    if t.ndim == 2 and 1 in t.shape:
        t = t.ravel()
    if q.ndim == 1 and n_joints == 1:
        q = q[:, None]
    if t.ndim != 1:
        raise DemonstrationError(f"{path}: time must be 1-D, got shape {t.shape}")
    if q.ndim != 2 or q.shape[0] != t.shape[0]:
        raise DemonstrationError(
            f"{path}: positions must have shape ({t.shape[0]}, {n_joints}), got {q.shape}"
        )
    if q.shape[1] != n_joints:
        raise DemonstrationError(f"{path}: expected {n_joints} joints, got {q.shape[1]}")
    for label, arr in (("time", t), ("positions", q)):
        rows = np.flatnonzero(~np.all(np.isfinite(arr.reshape(arr.shape[0], -1)), axis=1))
        if rows.size:
            raise DemonstrationError(f"{path}: non-finite {label} at sample {rows[0]} (0-based)")
    return t, q


def _read_csv(path: str, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(path, encoding="utf-8-sig") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise DemonstrationError(f"{path}: unreadable CSV file ({type(exc).__name__})") from None
    lines = [
        (i + 1, line.strip())
        for i, line in enumerate(text.splitlines())
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise DemonstrationError(f"{path}: empty CSV file")
    first = lines[0][1]
    sep = "," if "," in first else (";" if ";" in first else None)
    expected = 1 + n_joints
    rows = []
    for idx, (lineno, line) in enumerate(lines):
        cells = [c.strip() for c in line.split(sep)]
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if idx == 0:  # a header line
                if len(cells) != expected:
                    raise DemonstrationError(
                        f"{path}: expected {n_joints} joints (time + {n_joints} columns), "
                        f"header has {len(cells) - 1}"
                    ) from None
                continue
            raise DemonstrationError(
                f"{path}: line {lineno}: not a number in {line[:60]!r}"
            ) from None
        if len(values) != expected:
            raise DemonstrationError(
                f"{path}: line {lineno}: expected {n_joints} joints (time + {n_joints} "
                f"columns), got {len(values) - 1}"
            )
        if not all(math.isfinite(v) for v in values):
            raise DemonstrationError(f"{path}: line {lineno}: non-finite value")
        rows.append(values)
    if not rows:
        raise DemonstrationError(f"{path}: no data rows")
    data = np.array(rows, dtype=float)
    return data[:, 0], data[:, 1:]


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


def save_demonstration(path, demo: Demonstration) -> None:
    """Write a demonstration as CSV (header ``time,q1..qn``, 17 digits) or NPZ.

    Parameters
    ----------
    path : str or os.PathLike
        ``.csv`` or ``.npz``.
    demo : Demonstration

    Raises
    ------
    DemonstrationError
        Unknown extension or the file cannot be written.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext in (".csv", ".txt"):
            header = ",".join(["time"] + [f"q{j + 1}" for j in range(demo.n_joints)])
            np.savetxt(
                path,
                np.column_stack([demo.time, demo.positions]),
                delimiter=",",
                header=header,
                comments="",
                fmt="%.17g",
            )
        elif ext == ".npz":
            np.savez(path, time=demo.time, positions=demo.positions)
        else:
            raise DemonstrationError(_unknown_type(ext))
    except OSError as exc:
        raise DemonstrationError(f"cannot write {path}: {exc.strerror or exc}") from None
