"""The figures of a run (README, "Measured here"), computed from a :class:`RunRecord`.

"First period" is the period just before coaching starts, "last period" the final whole
period of the run; both are compared at equal phase (interpolated on a common phase grid).
"""

from __future__ import annotations

import math

import numpy as np

from server.experiments.scenarios import RunRecord

PHASE_GRID = 360


def period_at(record: RunRecord, end_time: float, n: int = PHASE_GRID) -> tuple[np.ndarray, np.ndarray]:
    """The end-effector path (n, 3) of the whole period ending at ``end_time``, on the grid
    of phases ``2 pi k / n``, plus the tick indices it came from."""
    end = min(int(round(end_time / record.dt)), record.t.shape[0]) - 1
    phase_end = record.phase[end]
    ticks = np.nonzero((record.phase > phase_end - 2 * math.pi) & (record.phase <= phase_end))[0]
    wrapped = record.phase[ticks] % (2 * math.pi)
    order = np.argsort(wrapped)
    wrapped, ticks = wrapped[order], ticks[order]
    grid = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    path = np.column_stack([np.interp(grid, wrapped, record.x[ticks, a], period=2 * math.pi) for a in range(3)])
    return path, ticks


def _task(points: np.ndarray, record: RunRecord) -> np.ndarray:
    return points[..., : record.robot.task_dim]


def imitation_error(record: RunRecord) -> float:
    """Largest end-effector distance between one period of the learned DMP and the demonstration.

    At equal phase, against the demonstration's own mean period
    (:func:`~server.experiments.scenarios.demonstration_path`): the one period of a reference
    demonstration, the phase-aligned average of a recording's periods.
    """
    return float(np.linalg.norm(record.learned_path - record.demonstration_path, axis=1).max())


def _first_coached_gesture(record: RunRecord, grid: np.ndarray) -> tuple[slice, np.ndarray, np.ndarray]:
    """The ticks of the first coached period, and o and unit d at each phase of ``grid`` over
    them (constant unless o follows the hand)."""
    case, dt = record.case, record.dt
    start = int(round(case.coach_from / dt))
    coached = slice(start, min(start + int(round(2 * math.pi / record.omega / dt)), record.t.shape[0]))
    wrapped = record.phase[coached] % (2 * math.pi)
    order = np.argsort(wrapped)

    def on_grid(values: np.ndarray) -> np.ndarray:
        return np.column_stack(
            [
                np.interp(grid, wrapped[order], values[coached][order, a], period=2 * math.pi)
                for a in range(record.robot.task_dim)
            ]
        )

    direction = on_grid(record.direction)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return coached, on_grid(record.origin), direction


def _far_figures(record: RunRecord, first: np.ndarray, last: np.ndarray, far: np.ndarray) -> tuple:
    """``far_change_m`` and ``far_path_deviation_m`` of the far phases ``far`` (None without any)."""
    if not np.any(far):
        return None, None
    change = _task(last, record) - _task(first, record)
    far_change = float(np.linalg.norm(change[far], axis=1).max())
    # The same locality seen geometrically: how far the far points of the first period are
    # from the last period's path (equal-phase changes also count sliding along the path).
    far_deviation = float(max(np.linalg.norm(_task(last, record) - p, axis=1).min() for p in _task(first, record)[far]))
    return far_change, far_deviation


def _switch_back_figures(record: RunRecord, first: np.ndarray, last: np.ndarray, toward: np.ndarray, nearest: int):
    """Fig. 7: what coaching achieved before the switch back (along ``toward`` at the phase
    ``nearest``), and how far the last period is from the first; empty without a switch back."""
    case = record.case
    if case.switch_back_at is None:
        return {}
    coached_end = case.switch_back_at if case.coach_until is None else min(case.coach_until, case.switch_back_at)
    before, _ = period_at(record, coached_end)
    return {
        "displacement_before_switch_m": float((_task(before, record) - _task(first, record))[nearest] @ toward),
        "switch_back_error_m": float(np.linalg.norm(last - first, axis=1).max()),
    }


def figures(record: RunRecord) -> dict:
    """``imitation_error_m``, ``displacement_m``, ``far_change_m``, ``coupling_decay``, ``max_joint_jerk``.

    Also ``far_path_deviation_m``: the largest distance from a far point of the first period to
    the last period's path. ``far_change_m`` is None when no phase of the first period is farther than 2 r_m from o
    (the follow case, whose o travels with the end-effector).
    """
    case, dt = record.case, record.dt
    period = 2 * math.pi / record.omega
    first, _ = period_at(record, case.coach_from)
    last, _ = period_at(record, case.duration)
    grid = np.linspace(0.0, 2 * math.pi, PHASE_GRID, endpoint=False)
    coached, origin, direction = _first_coached_gesture(record, grid)

    distance = np.linalg.norm(_task(first, record) - origin, axis=1)
    nearest = int(np.argmin(distance))
    displacement = float((_task(last, record) - _task(first, record))[nearest] @ direction[nearest])
    far_change, far_deviation = _far_figures(record, first, last, distance > 2 * record.parameters.coupling.r_m)

    first_peak = float(record.coupling[coached].max())
    last_window = record.t >= case.duration - period
    coupling_decay = float(record.coupling[last_window].max() / first_peak) if first_peak > 0 else None

    jerk = np.diff(record.q, n=3, axis=0) / dt**3
    return _switch_back_figures(record, first, last, direction[nearest], nearest) | {
        "robot": record.robot.name,
        "case": case.name,
        "learner": record.parameters.learning.learner,
        "imitation_error_m": imitation_error(record),
        "displacement_m": displacement,
        "far_change_m": far_change,
        "far_path_deviation_m": far_deviation,
        "coupling_decay": coupling_decay,
        "max_joint_jerk": float(np.abs(jerk).max()),
        "first_coupling_peak": first_peak,
        "frequency_hz": record.omega / (2 * math.pi),
        "coach_from_s": case.coach_from,
        "duration_s": case.duration,
    }
