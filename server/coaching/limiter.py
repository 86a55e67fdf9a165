"""The command limiter between the engine and the robot: its limits, state and counters.

Two safety layers (docs/limits.md): the command limiter, whose stateless kernels and the
invariant that makes them safe are in :mod:`server.coaching.limiter_kernels`, and the bound on
the learned weights (:mod:`server.coaching.weight_bound`). Here are the objects that hold what
they work on: :class:`JointLimits` (one robot model's bounds), :class:`LimiterState` (the state
and counters of S sessions of one model, ``(S, k)`` arrays) and :class:`CommandLimiter` (one
session's limiter), with :func:`hit_counts` and :func:`compile_kernels`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.coaching.limiter_kernels import LIMIT_KINDS, limit_commands, reset_commands
from server.coaching.parameters import LimitParameters
from server.coaching.weight_bound import bound_weights_batch, default_margin, weight_bounds


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Per-joint bounds of one robot model, the limiter's parameters, all ``(k,)`` float64.

    ``lower``/``upper`` already have the margin taken off; ``hard_lower``/``hard_upper`` are
    the robot's own limits.
    """

    lower: np.ndarray
    upper: np.ndarray
    hard_lower: np.ndarray
    hard_upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    dt: float

    @classmethod
    def from_robot(
        cls,
        robot,
        dt: float,
        parameters: LimitParameters | None = None,
        margin=None,
        acceleration=None,
        jerk=None,
        velocity=None,
    ) -> JointLimits:
        """Limits of ``robot`` (``lower_limits``, ``upper_limits``, ``velocity_limits``).

        URDFs carry no acceleration or jerk limits: by default (:class:`LimitParameters`)
        ``a_max = v_max / acceleration_time`` and ``j_max = a_max / jerk_time``, and the margin
        is ``margin_fraction`` of the range. ``margin``, ``acceleration``, ``jerk`` and
        ``velocity`` override them, each a scalar or a ``(k,)`` array.
        """
        lp = parameters or LimitParameters()
        k = robot.n_joints
        hard_lower = np.asarray(robot.lower_limits, dtype=float).copy()
        hard_upper = np.asarray(robot.upper_limits, dtype=float).copy()
        unbounded = ~(np.isfinite(hard_lower) & np.isfinite(hard_upper)) | (hard_upper - hard_lower > 1e6)
        hard_lower[unbounded], hard_upper[unbounded] = -np.inf, np.inf

        def per_joint(value, default, name):
            out = np.array(np.broadcast_to(np.asarray(default if value is None else value, dtype=float), (k,)))
            if not np.all(np.isfinite(out) & (out > 0)):
                raise ValueError(f"robot {robot.name}: {name} must be positive and finite for every joint, got {out}")
            return out

        v = per_joint(velocity, robot.velocity_limits, "velocity limit")
        a = per_joint(acceleration, v / lp.acceleration_time, "acceleration limit")
        j = per_joint(jerk, a / lp.jerk_time, "jerk limit")
        m = default_margin(hard_lower, hard_upper, lp.margin_fraction) if margin is None else margin
        m = np.array(np.broadcast_to(np.asarray(m, dtype=float), (k,)))
        m[unbounded] = 0.0
        if not np.all(np.isfinite(m) & (m >= 0) & (2 * m <= np.where(unbounded, np.inf, hard_upper - hard_lower))):
            raise ValueError(f"robot {robot.name}: margin must be >= 0 and at most half the range, got {m}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive, got {dt}")
        return cls(hard_lower + m, hard_upper - m, hard_lower, hard_upper, v, a, j, float(dt))

    @property
    def margin(self) -> np.ndarray:
        """Margin taken off each side of the robot's limits, (k,)."""
        return np.where(np.isfinite(self.hard_lower), self.lower - self.hard_lower, 0.0)

    def weight_bounds(self, goal, dmp_params) -> tuple[np.ndarray, np.ndarray]:
        """:func:`weight_bounds` inside these limits less their margin, for a DMP with ``goal``."""
        return weight_bounds(self.lower, self.upper, goal, dmp_params, np.zeros_like(self.lower))


@dataclass(frozen=True, eq=False)
class LimiterState:
    """The limiter's state for S sessions of one model, each array ``(S, k)``; ``hits`` (S, k, 5)."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    low: np.ndarray
    high: np.ndarray
    hits: np.ndarray

    @classmethod
    def zeros(cls, n_sessions: int, n_joints: int) -> LimiterState:
        f = lambda: np.zeros((n_sessions, n_joints))  # noqa: E731
        return cls(f(), f(), f(), f(), f(), f(), f(), np.zeros((n_sessions, n_joints, len(LIMIT_KINDS)), np.int64))

    def reset(self, s: int, limits: JointLimits, q, qd=None) -> None:
        """:func:`reset_commands` for session row ``s``."""
        q = np.ascontiguousarray(q, dtype=float)
        qd = np.zeros_like(q) if qd is None else np.ascontiguousarray(qd, dtype=float)
        if q.shape != (self.q.shape[1],) or qd.shape != q.shape:
            raise ValueError(f"measured state must be {self.q.shape[1]} positions and velocities")
        lm = limits
        reset_commands(
            s,
            q,
            qd,
            self.q,
            self.qd,
            self.qdd,
            self.q_ref,
            self.qd_ref,
            self.low,
            self.high,
            lm.lower,
            lm.upper,
            lm.hard_lower,
            lm.hard_upper,
            lm.velocity,
            lm.acceleration,
            lm.jerk,
            lm.dt,
        )

    def limit(self, target: np.ndarray, limits: JointLimits) -> None:
        """:func:`limit_commands` for all rows; ``target`` (S, k) float64, C-contiguous."""
        lm = limits
        limit_commands(
            target,
            self.q,
            self.qd,
            self.qdd,
            self.q_ref,
            self.qd_ref,
            self.low,
            self.high,
            lm.lower,
            lm.upper,
            lm.velocity,
            lm.acceleration,
            lm.jerk,
            lm.dt,
            self.hits,
        )


def hit_counts(hits: np.ndarray) -> dict[str, list[int]]:
    """Counters of one session, ``hits`` (k, 5), as ``{kind: [count per joint]}``."""
    return {kind: [int(c) for c in hits[:, i]] for i, kind in enumerate(LIMIT_KINDS)}


class CommandLimiter:
    """The command limiter of one session: its limits, state and counters.

    Parameters
    ----------
    limits : JointLimits

    Examples
    --------
    >>> limiter = CommandLimiter.from_robot(robot, dt=0.002)   # doctest: +SKIP
    >>> limiter.reset(q_measured, qd_measured)                 # doctest: +SKIP
    >>> q, qd = limiter.limit(engine_q)                        # doctest: +SKIP
    """

    def __init__(self, limits: JointLimits) -> None:
        self.limits = limits
        k = limits.lower.shape[0]
        self.state = LimiterState.zeros(1, k)
        self._target = np.zeros((1, k))
        self.reset(np.clip(np.zeros(k), limits.lower, limits.upper))

    @classmethod
    def from_robot(cls, robot, dt: float, parameters: LimitParameters | None = None, **overrides) -> CommandLimiter:
        """A limiter with :meth:`JointLimits.from_robot` (overrides: ``margin``, ``acceleration``, ``jerk``, ``velocity``)."""
        return cls(JointLimits.from_robot(robot, dt, parameters, **overrides))

    def reset(self, q, qd=None) -> None:
        """Start from the robot's measured joint state (see :func:`reset_commands`)."""
        self.state.reset(0, self.limits, q, qd)

    def limit(self, target) -> tuple[np.ndarray, np.ndarray]:
        """Limit one command; returns ``(q, qd)`` to send (views of the state: copy to keep)."""
        self._target[0] = target
        self.state.limit(self._target, self.limits)
        return self.state.q[0], self.state.qd[0]

    @property
    def hits(self) -> np.ndarray:
        """Limit hits per joint and kind, (k, 5) int64 (the order of :data:`LIMIT_KINDS`)."""
        return self.state.hits[0]

    def hit_counts(self) -> dict[str, list[int]]:
        """``{kind: [count per joint]}`` for the session state."""
        return hit_counts(self.hits)


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the limiter's and the weight bound's kernels."""
    limits = JointLimits(
        np.array([-1.0]),
        np.array([1.0]),
        np.array([-1.1]),
        np.array([1.1]),
        np.array([1.0]),
        np.array([10.0]),
        np.array([500.0]),
        0.002,
    )
    state = LimiterState.zeros(1, 1)
    state.reset(0, limits, np.array([1.05]), np.array([1.0]))
    state.limit(np.array([[np.nan]]), limits)
    state.limit(np.array([[5.0]]), limits)
    bound_weights_batch(np.zeros((1, 1, 2)), np.full((1, 1), -1.0), np.ones((1, 1)), np.zeros((1, 1), np.int64))
