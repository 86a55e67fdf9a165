"""Benchmark of the control tick (``dmp-coach bench tick``).

Medians over repeated batches, beside a baseline measured in the same process (a 3 x 7
matrix-vector product through numpy), so a noisy shared machine can be read fairly.
"""

from __future__ import annotations

import platform
import time

import numpy as np

from server.models.demos import default_demonstration
from server.models.robots import load_robot
from server.coaching.gestures import point_gesture
from server.coaching.parameters import EngineParameters, LearningParameters, coupling_defaults
from server.coaching.session import CoachingLoop


def _median_us(fn, batches: int, batch_size: int) -> float:
    samples = []
    for _ in range(batches):
        start = time.perf_counter()
        for _ in range(batch_size):
            fn()
        samples.append((time.perf_counter() - start) / batch_size * 1e6)
    return float(np.median(samples))


def _coached_loop(robot, learner: str):
    """The robot's coaching loop on its default demonstration, and a point gesture on its path
    (so the field is active)."""
    parameters = EngineParameters(
        coupling=coupling_defaults(robot.name, robot.reach), learning=LearningParameters(learner=learner)
    )
    loop = CoachingLoop.from_demonstration(robot, default_demonstration(robot), parameters)
    path = loop.path(100)[:, : robot.task_dim]
    origin = path[0] + 0.05 * (path[0] - path.mean(axis=0)) / np.linalg.norm(path[0] - path.mean(axis=0))
    return loop, point_gesture(origin, path.mean(axis=0) - path[0])


def _tick_us(loop, gesture, batches: int, batch_size: int) -> tuple[float, float]:
    """Median us of an uncoached tick, then of a coached one (``gesture`` set), each after a warm-up."""
    for _ in range(2000):  # compile and warm caches
        loop.tick()
    uncoached = _median_us(loop.tick, batches, batch_size)
    loop.set_gesture(gesture)
    loop.coaching = True
    for _ in range(2000):
        loop.tick()
    return _median_us(loop.tick, batches, batch_size), uncoached


def _components_us(robot, loop, gesture, batches: int, batch_size: int) -> tuple[dict, float]:
    """The coached tick's parts, each measured alone on the loop's own objects, and the baseline."""
    q, qd = loop.dmp.y.copy(), loop.dmp.y_dot.copy()
    x, jacobian = robot.kinematics(q)
    x_dot = jacobian @ qd
    c_y, _ = loop.coupling_term.coupling_term(x, x_dot, gesture.origin, gesture.direction)
    c_q = loop.mapping.coupling_to_joints(jacobian, c_y) * 1e-6
    weights = loop.dmp.weights.copy()
    psi = loop.dmp.psi.copy()
    small = dict(batches=batches, batch_size=batch_size // 2)
    components = {
        "phase_us": _median_us(lambda: loop.phase_source.step(loop.dt), **small),
        "dmp_step_us": _median_us(lambda: loop.dmp.step(0.0, loop.phase_source.omega, 0.0), **small),
        "kinematics_us": _median_us(lambda: robot.kinematics(q), **small),
        "coupling_term_us": _median_us(
            lambda: loop.coupling_term.coupling_term(x, x_dot, gesture.origin, gesture.direction), **small
        ),
        "damped_inverse_us": _median_us(lambda: loop.mapping.coupling_to_joints(jacobian, c_y), **small),
        "rls_update_us": _median_us(lambda: loop.learner.coach(weights, psi, c_q, 1.0), **small),
    }
    return components, _median_us(lambda: jacobian @ qd, **small)


def tick_benchmark(
    robot_name: str = "talos_left_arm", learner: str = "per_kernel", batches: int = 21, batch_size: int = 2000
) -> dict:
    """Median microseconds per coached and uncoached control tick, with a breakdown.

    The coached tick is what the service runs while a coach points: phase, DMP step,
    Jacobian (Pinocchio), coupling term, damped inverse and RLS update. The gesture sits on
    the path so the field is active.
    """
    robot = load_robot(robot_name)
    loop, gesture = _coached_loop(robot, learner)
    coached, uncoached = _tick_us(loop, gesture, batches, batch_size)
    components, baseline = _components_us(robot, loop, gesture, batches, batch_size)
    return {
        "benchmark": "tick",
        "robot": robot.name,
        "n_joints": robot.n_joints,
        "learner": learner,
        "coached_tick_us": coached,
        "uncoached_tick_us": uncoached,
        "budget_us": 20.0,
        "control_period_us": loop.dt * 1e6,
        "components": components,
        "baseline_matvec_us": baseline,
        "batches": batches,
        "batch_size": batch_size,
        "statistic": "median of batch means",
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
