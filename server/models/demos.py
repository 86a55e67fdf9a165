"""Demonstrations: the joint trajectories a DMP imitates before coaching starts.

The reference demonstrations of the paper's robots (README, "Decisions": the experiments)
are generated here (a circle per robot, exactly one period of an exactly periodic joint
path); any other arm gets its default movement (``server/models/default_movement.py``).
Recorded ones are read from CSV or NPZ files (``server/models/demo_files.py``) and checked,
like uploads and live recordings, by :func:`demonstration_from_samples`
(``server/models/demonstration.py``). This module is the one to import from.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from server.models.default_movement import default_movement
from server.models.demo_files import load_demonstration, save_demonstration
from server.models.demonstration import (
    MAX_GAP,
    MIN_PERIODS,
    MIN_SAMPLES,
    STILL_JOINT,
    Demonstration,
    DemonstrationError,
    demonstration_from_samples,
    sample_times,
)
from server.models.robots import Robot, load_robot

__all__ = [
    "MAX_GAP",
    "MIN_PERIODS",
    "MIN_SAMPLES",
    "STILL_JOINT",
    "Demonstration",
    "DemonstrationError",
    "default_demonstration",
    "default_movement",
    "demonstration_from_samples",
    "load_demonstration",
    "planar_circle",
    "save_demonstration",
    "talos_circle",
]


# --------------------------------------------------------------------------------------
# Reference demonstrations
# --------------------------------------------------------------------------------------

# Orientation of link 3 held fixed along the planar circle, and the elbow branch: chosen
# (by a sweep) so the whole circle keeps every joint >= 0.66 rad inside +-pi and the 2x3
# position Jacobian's smallest singular value >= 0.5 (far from the stretched singularity).
_PLANAR_PHI = math.pi / 4
_PLANAR_ELBOW = 1.0  # +1: q2 > 0 (q2 spans about 45..142 degrees)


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
    t = sample_times(frequency_hz, dt)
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
        raise DemonstrationError(f"robot {robot.name!r} is not the planar3 arm with its tip as end-effector")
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
    t = sample_times(frequency_hz, dt)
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
        raise DemonstrationError(f"talos circle IK did not settle (period-to-period change {repeat:.1e} rad)")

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
    """The demonstration a robot gets when none is given (one period of a circle).

    ``planar3``: :func:`planar_circle`; ``talos_left_arm``: :func:`talos_circle` (the paper's
    experiments, whatever the end-effector frame); any other robot, or a paper robot
    narrowed to some of its joints: :func:`default_movement` around its neutral posture.

    Raises
    ------
    DemonstrationError
        No default movement fits the robot (see :func:`default_movement`).
    """
    base = robot.name.partition("#")[0]
    if robot.name.endswith("]"):  # narrowed to some joints (with_active_joints)
        return default_movement(robot)
    if base == "planar3":
        return planar_circle(robot)
    if base == "talos_left_arm":
        return talos_circle(robot)
    return default_movement(robot)
