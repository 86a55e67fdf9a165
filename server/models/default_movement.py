"""The default movement of any arm: a small circle of its end-effector, by damped inverse kinematics.

A robot without a demonstration gets one period of a circle around the end-effector's
position at a posture (docs/architecture.md, "Demonstrations"):

1. **Posture** ``q_ref``: the current joint state (or the model's neutral posture), pulled
   :data:`LIMIT_MARGIN` of each joint's range inside its limits. Near a singularity (the
   smallest singular value of the position Jacobian below :data:`SIGMA_FRACTION` times the
   reach) the nearest well-conditioned posture of a seeded search is taken instead, then the
   middle of the joint ranges.
2. **Circle**: centred at the end-effector's position at ``q_ref``, radius
   :data:`RADIUS_FRACTION` of the reach (within :data:`RADIUS_RANGE`), in the plane of the two
   task directions the arm moves best at ``q_ref`` (the first two left singular vectors of
   the position Jacobian; planar3: its x-y plane). The end-effector starts at
   ``centre + radius * u1``.
3. **Joint path**: closed-loop damped IK, per sample ``q <- q + J# (x_d - x(q)) + (I - J# J)
   k (q_ref - q)``, the posture task in the null space, repeated until one period maps onto
   itself (the map contracts, so the path is periodic to ~1e-13 rad), each sample then put on
   the circle by Newton steps.
4. **Frequency**: the joint path does not depend on the time, so its speed scales with the
   frequency: the highest multiple of 0.05 Hz, at most :data:`MAX_FREQUENCY_HZ`, that keeps
   every joint below :data:`SPEED_TARGET` of its velocity limit (the promise is below half).

Every sample must lie :data:`INSIDE_FRACTION` of the range inside the joint limits; a circle
that does not fit is tried at half and a quarter of the radius, then at the next posture.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from server.models.demonstration import Demonstration, DemonstrationError
from server.models.robots import Robot

__all__ = ["DefaultMovement", "default_movement", "default_movement_plan"]

SAMPLES_PER_PERIOD = 500
"""Samples of one period (4 ms at 0.5 Hz: plenty for 25 kernels, and half the IK's time)."""

MAX_FREQUENCY_HZ = 0.5
"""Fastest default movement (the paper's 0.5 Hz)."""

FREQUENCY_STEP_HZ = 0.05
"""The frequency is a multiple of this, at least one step."""

SPEED_TARGET = 0.4
"""Largest joint speed aimed at, as a fraction of the velocity limit (promised: below 0.5)."""

RADIUS_FRACTION = 0.1
"""Circle radius as a fraction of ``Robot.reach``."""

RADIUS_RANGE = (0.02, 0.15)
"""Bounds of the radius (m)."""

LIMIT_MARGIN = 0.1
"""Fraction of each joint's range the posture keeps from either limit."""

INSIDE_FRACTION = 0.05
"""Fraction of each joint's range every sample keeps from either limit."""

SIGMA_FRACTION = 0.05
"""A posture is well conditioned when sigma_min(J) >= this times the reach (m/rad)."""

_K_POSTURE = 0.04  # null-space gain per sample: contracts a period by e^-20
_SEARCH_DRAWS = 256
_cache: dict[tuple, DefaultMovement] = {}
_cache_lock = threading.Lock()
_CACHE_SIZE = 64


@dataclass(frozen=True)
class DefaultMovement:
    """A default movement and how it was chosen.

    Attributes
    ----------
    demonstration : Demonstration
        One period, ``periodic=True``, named ``"default_movement"``.
    posture : numpy.ndarray
        ``q_ref``, the posture of the null-space task (the circle's centre is its end-effector).
    centre : numpy.ndarray, shape (task_dim,)
    plane : numpy.ndarray, shape (2, task_dim)
        Orthonormal directions u1, u2 of the circle.
    radius, frequency_hz, peak_speed_fraction : float
        Radius (m), frequency (Hz), largest |q'| / velocity limit over all joints.
    """

    demonstration: Demonstration
    posture: np.ndarray
    centre: np.ndarray
    plane: np.ndarray
    radius: float
    frequency_hz: float
    peak_speed_fraction: float


def default_movement(robot: Robot, q_current=None) -> Demonstration:
    """One period of a small circle of the end-effector around its pose (module docstring).

    Parameters
    ----------
    robot : Robot
        Any arm (``task_dim`` 2 or 3), e.g. a URDF robot narrowed to its arm joints.
    q_current : array_like, shape (n_joints,), optional
        The robot's joint state; default: ``robot.neutral()``.

    Returns
    -------
    Demonstration
        ``periodic=True``, its known frequency, every sample inside the joint limits and
        below half the velocity limits. Cached per robot and posture.

    Raises
    ------
    DemonstrationError
        A non-finite or wrongly sized ``q_current``, or no circle fits (the message says why
        and what to do).
    """
    return default_movement_plan(robot, q_current).demonstration


def default_movement_plan(robot: Robot, q_current=None) -> DefaultMovement:
    """:func:`default_movement` with the circle it draws (:class:`DefaultMovement`)."""
    if q_current is not None:
        try:
            q_current = np.asarray(q_current, dtype=float)
        except (TypeError, ValueError):
            q_current = np.full(0, np.nan)
        if q_current.shape != (robot.n_joints,) or not np.all(np.isfinite(q_current)):
            raise DemonstrationError(
                f"robot {robot.name!r}: the current posture must be {robot.n_joints} finite joint "
                f"positions, got shape {q_current.shape}"
            )
    # the name, the limits and the hand at the neutral posture: a URDF edited in place is another robot
    key = (
        robot.name,
        robot.lower_limits.tobytes(),
        robot.upper_limits.tobytes(),
        robot.velocity_limits.tobytes(),
        _Kinematics(robot)(robot.neutral())[0].tobytes(),
        None if q_current is None else q_current.tobytes(),
    )
    with _cache_lock:
        if key not in _cache:
            if len(_cache) >= _CACHE_SIZE:
                _cache.pop(next(iter(_cache)))
            _cache[key] = _plan(robot, q_current)
        plan = _cache[key]
    d = plan.demonstration
    return DefaultMovement(
        Demonstration(d.time.copy(), d.positions.copy(), d.frequency_hz, True, d.name),
        plan.posture.copy(),
        plan.centre.copy(),
        plan.plane.copy(),
        plan.radius,
        plan.frequency_hz,
        plan.peak_speed_fraction,
    )


# --------------------------------------------------------------------------- kernels
class _Kinematics:
    """Task position and Jacobian on a private ``data`` (the robot's may be in use)."""

    def __init__(self, robot: Robot):
        self.model, self.data = robot.model, robot.model.createData()
        self.fid, self.m = robot.ee_frame_id, robot.task_dim
        self.damping2 = (1e-3 * max(robot.reach, 0.1)) ** 2

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        J = pin.computeFrameJacobian(self.model, self.data, q, self.fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        x = pin.updateFramePlacement(self.model, self.data, self.fid).translation[: self.m].copy()
        return x, J[: self.m]

    def step(self, J: np.ndarray, error: np.ndarray, posture: np.ndarray) -> np.ndarray:
        """``J# error + (I - J# J) posture`` with ``J# = J^T (J J^T + lambda^2 I)^-1``.

        Written as ``posture + J^T A^-1 (error - J posture)``: one small solve, no n x n
        matrix (this runs a few thousand times per movement).
        """
        A = J @ J.T
        A.flat[:: A.shape[0] + 1] += self.damping2
        return posture + J.T @ solve_small(A, error - J @ posture)

    def sigma_min(self, q: np.ndarray) -> float:
        return float(np.linalg.svd(self(q)[1], compute_uv=False)[-1])


def solve_small(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^-1 b`` for a symmetric positive definite 2x2 or 3x3 ``A`` (cofactors; faster than LAPACK here)."""
    if A.shape[0] == 2:
        (a, c), (_, d) = A.tolist()
        b0, b1 = b.tolist()
        det = a * d - c * c
        return np.array([d * b0 - c * b1, a * b1 - c * b0]) / det
    (a, b_, c), (_, d, e), (_, _, f) = A.tolist()
    c00, c01, c02 = d * f - e * e, c * e - b_ * f, b_ * e - c * d
    c11, c12, c22 = a * f - c * c, b_ * c - a * e, a * d - b_ * b_
    det = a * c00 + b_ * c01 + c * c02
    x0, x1, x2 = b.tolist()
    return (
        np.array([c00 * x0 + c01 * x1 + c02 * x2, c01 * x0 + c11 * x1 + c12 * x2, c02 * x0 + c12 * x1 + c22 * x2]) / det
    )


def inner_limits(robot: Robot, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """The joint limits pulled ``fraction`` of each (finite) range inwards."""
    lo, hi = robot.lower_limits, robot.upper_limits
    span = hi - lo
    margin = np.where(np.isfinite(span), fraction * span, 0.0)
    return lo + margin, hi - margin


def circle_plane(J: np.ndarray) -> np.ndarray:
    """The two task directions of largest singular value, signs fixed (largest entry > 0), (2, m)."""
    if J.shape[0] == 2:
        return np.eye(2)
    U = np.linalg.svd(J)[0][:, :2].T.copy()
    for u in U:
        if u[np.argmax(np.abs(u))] < 0:
            u *= -1.0
    return U


def circle_targets(centre: np.ndarray, plane: np.ndarray, radius: float, n: int) -> np.ndarray:
    """``n`` points of one period, ``centre + radius (cos th u1 + sin th u2)``, (n, m)."""
    theta = 2.0 * np.pi * np.arange(n) / n
    return centre + radius * (np.cos(theta)[:, None] * plane[0] + np.sin(theta)[:, None] * plane[1])


# --------------------------------------------------------------------------- planning
def _plan(robot: Robot, q_current) -> DefaultMovement:
    if robot.task_dim < 2:
        raise DemonstrationError(
            f"robot {robot.name!r}: no default movement (a circle needs a task space of 2 or 3 "
            "dimensions): record or upload a demonstration"
        )
    if not robot.reach > 0:
        raise DemonstrationError(
            f"robot {robot.name!r}: no default movement (its end-effector frame is on the first "
            "joint's axis origin, reach 0): choose an end-effector frame past the last joint"
        )
    kin = _Kinematics(robot)
    radius0 = float(np.clip(RADIUS_FRACTION * robot.reach, *RADIUS_RANGE))
    reasons = []
    for q_ref in _postures(robot, kin, q_current):
        for radius in (radius0, radius0 / 2, radius0 / 4):
            plan = _circle(robot, kin, q_ref, radius)
            if isinstance(plan, DefaultMovement):
                return plan
            reasons.append(plan)
    raise DemonstrationError(
        f"robot {robot.name!r}: no default movement fits ({reasons[0] if reasons else 'no posture'}"
        f"{'; ' + reasons[-1] if len(reasons) > 1 else ''}): record or upload a demonstration"
    )


def _postures(robot: Robot, kin: _Kinematics, q_current):
    """Postures to centre the circle at, best first (module docstring, step 1).

    The current posture if it is well conditioned, else the nearest comfortable one found
    around it; without a current posture the neutral one and the middle of the ranges, the
    better conditioned first. Each is pulled :data:`LIMIT_MARGIN` inside the limits.
    """
    lo, hi = inner_limits(robot, LIMIT_MARGIN)
    target = SIGMA_FRACTION * robot.reach
    middle = np.clip(np.where(np.isfinite(hi - lo), 0.5 * (lo + hi), robot.neutral()), lo, hi)
    starts = [np.clip(robot.neutral() if q_current is None else q_current, lo, hi)]
    if q_current is None and np.max(np.abs(middle - starts[0])) > 1e-9:
        starts.append(middle)
        starts.sort(key=lambda q: -kin.sigma_min(q))
    for q_ref in starts:
        yield q_ref if kin.sigma_min(q_ref) >= target else _search(robot, kin, q_ref, lo, hi, target)
    if q_current is not None and np.max(np.abs(middle - starts[0])) > 1e-9:
        yield middle if kin.sigma_min(middle) >= target else _search(robot, kin, middle, lo, hi, target)


def _search(robot, kin, q_ref, lo, hi, target) -> np.ndarray:
    """The comfortable posture (sigma_min at least twice the target) nearest ``q_ref``, among
    seeded random draws around it; the best conditioned draw if none is."""
    scale = np.where(np.isfinite(hi - lo), 0.25 * np.minimum(hi - lo, 2 * np.pi), 0.5)
    rng = np.random.default_rng(0)
    draws = np.clip(q_ref + rng.normal(size=(_SEARCH_DRAWS, robot.n_joints)) * scale, lo, hi)
    sigma = np.array([kin.sigma_min(q) for q in draws])
    distance = np.linalg.norm((draws - q_ref) / scale, axis=1)
    good = np.flatnonzero(sigma >= 2.0 * target)
    best = good[np.argmin(distance[good])] if good.size else int(np.argmax(sigma))
    return draws[best]


def _circle(robot: Robot, kin: _Kinematics, q_ref: np.ndarray, radius: float) -> DefaultMovement | str:
    """The default movement on one posture and radius, or why it does not fit."""
    x_ref, J_ref = kin(q_ref)
    plane = circle_plane(J_ref)
    targets = circle_targets(x_ref, plane, radius, SAMPLES_PER_PERIOD)
    positions = _periodic_ik(kin, q_ref, targets)
    if isinstance(positions, str):
        return positions
    lo, hi = inner_limits(robot, INSIDE_FRACTION)
    outside = np.flatnonzero((positions.min(axis=0) < lo) | (positions.max(axis=0) > hi))
    if outside.size:
        return f"a {radius:.3g} m circle takes {robot.joint_names[outside[0]]} to its limits"
    # Speed at f Hz is f * n * (largest step per sample), since the path is independent of time.
    step = np.abs(np.roll(positions, -1, axis=0) - np.roll(positions, 1, axis=0)).max(axis=0) / 2.0
    moving = step > 0
    vmax = robot.velocity_limits
    if np.any(moving & ~(np.isfinite(vmax) & (vmax > 0))):
        j = int(np.flatnonzero(moving & ~(np.isfinite(vmax) & (vmax > 0)))[0])
        return f"joint {robot.joint_names[j]} has no velocity limit in the model (give it one)"
    per_hz = float(np.max(np.where(moving, step * SAMPLES_PER_PERIOD / np.where(moving, vmax, 1.0), 0.0)))
    frequency = MAX_FREQUENCY_HZ if per_hz == 0 else min(MAX_FREQUENCY_HZ, SPEED_TARGET / per_hz)
    frequency = math.floor(frequency / FREQUENCY_STEP_HZ + 1e-9) * FREQUENCY_STEP_HZ
    if frequency < FREQUENCY_STEP_HZ - 1e-12:
        return f"a {radius:.3g} m circle is too fast for the velocity limits even at {FREQUENCY_STEP_HZ:g} Hz"
    frequency = round(frequency, 6)
    dt = 1.0 / (frequency * SAMPLES_PER_PERIOD)
    demo = Demonstration(np.arange(SAMPLES_PER_PERIOD) * dt, positions, frequency, True, "default_movement")
    return DefaultMovement(demo, q_ref.copy(), x_ref, plane, float(radius), frequency, per_hz * frequency)


def _periodic_ik(kin: _Kinematics, q_ref: np.ndarray, targets: np.ndarray, max_periods: int = 8):
    """The settled periodic joint path through ``targets`` (module docstring, step 3), or why not."""
    n, T = q_ref.shape[0], targets.shape[0]
    zero = np.zeros(n)
    q = q_ref.copy()
    for _ in range(100):  # reach the start point; the CLIK then starts on the circle
        x, J = kin(q)
        q = q + kin.step(J, targets[0] - x, 5 * _K_POSTURE * (q_ref - q))
    positions = np.empty((T, n))
    repeat = math.inf
    for _period in range(max_periods):
        q_start = q.copy()
        for k in range(T):
            positions[k] = q
            x, J = kin(q)
            q = q + kin.step(J, targets[(k + 1) % T] - x, _K_POSTURE * (q_ref - q))
        repeat = float(np.max(np.abs(q - q_start)))
        if not math.isfinite(repeat) or (_period >= 2 and repeat > 1e-6):
            break  # diverging, or not contracting: give up early (this posture is tried next)
        if repeat < 1e-12:
            break
    if repeat > 1e-9:
        return f"the inverse kinematics did not settle on a periodic path (change {repeat:.1e} rad per period)"
    off = 0.0
    for k in range(T):  # Newton steps onto the circle: a function of the sample, so still periodic
        q = positions[k]
        for _ in range(3):
            x, J = kin(q)
            err = targets[k] - x
            if np.max(np.abs(err)) < 1e-13:
                break
            q = q + kin.step(J, err, zero)
        positions[k] = q
        off = max(off, float(np.linalg.norm(targets[k] - kin(q)[0])))
    if off > 1e-6:
        return f"the circle is out of reach ({off:.1e} m off)"
    return positions
