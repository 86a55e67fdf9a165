"""The stacked state of a :class:`~server.coaching.batch.LoopBatch`, one row per coaching loop.

Four objects, each a few arrays the batch kernels read or write as they are (contiguous float64,
or bool flags; allocated once, never re-bound, so the loops' views of their rows stay valid):

- :class:`BatchParameters`: what every row shares, constant while the batch lives;
- :class:`PeriodicDMPRows`: each row's phase, frequency and periodic DMP (eq. 1, 4-7);
- :class:`GestureFieldRows`: each row's gesture, its field and joint mapping (eq. 14-17);
- :class:`TickFlags`: what each row does in this tick, and whether its weights learned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Field parameters per loop, in this order (columns of ``GestureFieldRows.parameters``).
FIELD_PARAMETERS = ("gamma", "eta", "r_m", "beta", "singular_value_threshold", "max_damping")
#: The arrays of ``PeriodicDMPRows`` a loop's PeriodicDMP holds under the same names: in a
#: batch, they are views of its row.
DMP_ARRAYS = ("weights", "goal", "y", "z", "y_dot", "psi", "forcing")


@dataclass(frozen=True, slots=True, eq=False)
class BatchParameters:
    """The parameters every row of a batch shares (one robot model, one DMP parametrisation).

    Attributes
    ----------
    dt : float
        Control period (s).
    centers : ndarray, shape (N,)
        Kernel centres c_i (eq. 5).
    width : float
        Kernel width h (eq. 5).
    amplitude : float
        Amplitude r of the forcing term (eq. 4).
    alpha_z, beta_z : float
        Gains of the transformation system (eq. 6, 7).
    forgetting_factor : float
        lambda of the RLS update (eq. 10).
    p_min, p_max : float
        Bounds of the per-kernel covariance P (eq. 10).
    size, n_joints, task_dim, n_kernels : int
        S rows, k joints, m task dimensions, N kernels.
    """

    dt: float
    centers: np.ndarray
    width: float
    amplitude: float
    alpha_z: float
    beta_z: float
    forgetting_factor: float
    p_min: float
    p_max: float
    size: int
    n_joints: int
    task_dim: int
    n_kernels: int

    @classmethod
    def of(cls, loop, size: int) -> BatchParameters:
        """The parameters of ``size`` rows like ``loop`` (a CoachingLoop)."""
        dmp, learning = loop.parameters.dmp, loop.parameters.learning
        return cls(
            dt=float(loop.dt),
            centers=loop.dmp.centers,
            width=float(loop.dmp.width),
            amplitude=float(dmp.amplitude),
            alpha_z=float(dmp.alpha_z),
            beta_z=float(dmp.beta_z),
            forgetting_factor=float(learning.forgetting_factor),
            p_min=float(learning.min_covariance),
            p_max=float(learning.max_covariance),
            size=size,
            n_joints=loop.robot.n_joints,
            task_dim=loop.robot.task_dim,
            n_kernels=dmp.n_kernels,
        )


@dataclass(slots=True, eq=False)
class PeriodicDMPRows:
    """Each row's phase oscillator and periodic DMP (eq. 1, 4-7).

    Attributes
    ----------
    phase, omega : ndarray, shape (S,)
        Phase phi (rad, advanced by ``omega dt`` per tick) and frequency Omega (rad/s).
    tick_phase : ndarray, shape (S,)
        The phase this tick's forcing term was evaluated at.
    weights : ndarray, shape (S, k, N)
        Weights w_i of the forcing term (eq. 4), learned by the RLS (eq. 9, 10).
    goal, y, z, y_dot, forcing : ndarray, shape (S, k)
        Goal g, position y, scaled velocity z, velocity y' and forcing term f (eq. 4, 6, 7).
    psi : ndarray, shape (S, N)
        Kernel activations Psi_i at this tick's phase (eq. 5; the RLS regressor).
    """

    phase: np.ndarray
    omega: np.ndarray
    tick_phase: np.ndarray
    weights: np.ndarray
    goal: np.ndarray
    y: np.ndarray
    z: np.ndarray
    y_dot: np.ndarray
    forcing: np.ndarray
    psi: np.ndarray

    @classmethod
    def zeros(cls, size: int, n_joints: int, n_kernels: int) -> PeriodicDMPRows:
        S, k, N = size, n_joints, n_kernels
        return cls(
            phase=np.zeros(S),
            omega=np.zeros(S),
            tick_phase=np.zeros(S),
            weights=np.zeros((S, k, N)),
            goal=np.zeros((S, k)),
            y=np.zeros((S, k)),
            z=np.zeros((S, k)),
            y_dot=np.zeros((S, k)),
            forcing=np.zeros((S, k)),
            psi=np.zeros((S, N)),
        )


@dataclass(slots=True, eq=False)
class GestureFieldRows:
    """Each row's gesture, its field in task space and the field's joint mapping (eq. 14-17).

    Rows without an active gesture are not computed (their values are a former tick's).

    Attributes
    ----------
    origin, direction : ndarray, shape (S, m)
        Origin o and direction d of the active gesture.
    parameters : ndarray, shape (S, 6)
        The field's and the mapping's parameters, in :data:`FIELD_PARAMETERS`' order.
    x, x_dot : ndarray, shape (S, m)
        End-effector position x and velocity ``x' = J y'``.
    jacobian : ndarray, shape (S, m, k)
        Position Jacobian J of the end-effector at the new y.
    c_y : ndarray, shape (S, m)
        Coupling term C_y (eq. 14).
    c_q : ndarray, shape (S, k)
        Coupling term in joint space ``C_q = J# C_y`` (eq. 17).
    gate : ndarray, shape (S,)
        Field gate ``s(|o - x|)`` (eq. 16).
    """

    origin: np.ndarray
    direction: np.ndarray
    parameters: np.ndarray
    x: np.ndarray
    x_dot: np.ndarray
    jacobian: np.ndarray
    c_y: np.ndarray
    c_q: np.ndarray
    gate: np.ndarray

    @classmethod
    def zeros(cls, size: int, task_dim: int, n_joints: int) -> GestureFieldRows:
        S, m, k = size, task_dim, n_joints
        return cls(
            origin=np.zeros((S, m)),
            direction=np.zeros((S, m)),
            parameters=np.zeros((S, len(FIELD_PARAMETERS))),
            x=np.zeros((S, m)),
            x_dot=np.zeros((S, m)),
            jacobian=np.zeros((S, m, k)),
            c_y=np.zeros((S, m)),
            c_q=np.zeros((S, k)),
            gate=np.zeros(S),
        )


@dataclass(slots=True, eq=False)
class TickFlags:
    """What each row does in this tick (set by the caller) and what it did (set by the step).

    Attributes
    ----------
    ticking : ndarray of bool, shape (S,)
        Rows stepped this tick; the others are left exactly as they are.
    gesture : ndarray of bool, shape (S,)
        Rows with an active gesture (their field and C_q are computed).
    learn : ndarray of bool, shape (S,)
        Rows whose weights learn from C_q this tick (coaching, no blend running).
    learned : ndarray of bool, shape (S,)
        Output: rows whose weights changed.
    """

    ticking: np.ndarray
    gesture: np.ndarray
    learn: np.ndarray
    learned: np.ndarray

    @classmethod
    def zeros(cls, size: int) -> TickFlags:
        return cls(
            ticking=np.zeros(size, dtype=bool),
            gesture=np.zeros(size, dtype=bool),
            learn=np.zeros(size, dtype=bool),
            learned=np.zeros(size, dtype=bool),
        )

    def clear(self) -> None:
        """No row ticks (the caller then arms the rows that do)."""
        self.ticking[:] = False
        self.gesture[:] = False
        self.learn[:] = False
