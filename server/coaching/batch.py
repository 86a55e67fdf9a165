"""Many coaching loops of one robot model stepped together: the service's batched engine.

A :class:`LoopBatch` holds the state of S :class:`~server.coaching.session.CoachingLoop`
objects of one robot model in stacked arrays, ``(S, k)`` for joints, ``(S, k, N)`` for the
weights, ``(S, N)`` for kernels and per-kernel covariances, grouped as
:mod:`server.coaching.batch_state` defines them (the batch's parameters, the rows of phase and
DMP, of the gesture field, the tick's flags), and re-points every loop's arrays at its rows
(numpy views). The loops keep working as before (``weights``, ``blend_weights``,
``reset_state``, ``path`` all write in place), while one control period of all S loops is
three kernel calls instead of S Python-level ticks:

1. :func:`batch_dmp_step`: kernels, forcing term and transformation step (eq. 4-7) of every
   ticking loop, and the phase advance ``phi += Omega dt`` (fixed frequency);
2. the end-effector position and Jacobian of each loop with an active gesture (Pinocchio,
   per robot instance: the only per-loop Python call);
3. :func:`batch_coaching_step`: ``x' = J y'``, ``C_y`` (eq. 14-16), ``C_q = J# C_y`` (eq. 17)
   and the per-kernel RLS update with ``e_r = C_q`` (eq. 9, 10, 13) for the loops that learn.

The result is the same as ``CoachingLoop.tick`` loop by loop (tests/unit/test_batch.py checks
it to the last bit). Loops whose phase source is not a fixed frequency are not batched.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from server.coaching.batch_state import DMP_ARRAYS, BatchParameters, GestureFieldRows, PeriodicDMPRows, TickFlags
from server.coaching.dmp import periodic_dmp_step
from server.coaching.learning import per_kernel_coaching_update
from server.coaching.phase import TWO_PI, FixedFrequency
from server.coaching.session import field_to_joints


@njit(cache=True)
def batch_dmp_step(
    ticking,
    phase,
    omega,
    dt,
    weights,
    centers,
    width,
    amplitude,
    goal,
    alpha_z,
    beta_z,
    y,
    z,
    y_dot,
    psi,
    forcing,
    tick_phase,
):
    """One control period of the periodic DMPs (eq. 4-7) of every ticking loop of a batch.

    Parameters
    ----------
    ticking : ndarray of bool, shape (S,)
        Loops to step; the others are left exactly as they are.
    phase, omega : ndarray, shape (S,)
        Phase (advanced in place by ``omega dt``, modulo 2 pi) and frequency (rad/s).
    weights : ndarray, shape (S, k, N)
    centers : ndarray, shape (N,); width, amplitude, alpha_z, beta_z : float
        Shared by every loop of the batch (one DMP parametrisation per model).
    goal, y, z, y_dot, forcing : ndarray, shape (S, k)
    psi : ndarray, shape (S, N)
        Kernel activations at this tick's phase (the RLS regressor of step 3).
    tick_phase : ndarray, shape (S,)
        Receives the phase the forcing term was evaluated at.
    """
    for s in range(ticking.shape[0]):
        if not ticking[s]:
            continue
        tick_phase[s] = phase[s]
        periodic_dmp_step(
            phase[s],
            omega[s],
            dt,
            weights[s],
            centers,
            width,
            amplitude,
            goal[s],
            alpha_z,
            beta_z,
            y[s],
            z[s],
            y_dot[s],
            psi[s],
            forcing[s],
        )
        phase[s] = (phase[s] + dt * omega[s]) % TWO_PI


@njit(cache=True)
def gesture_field_row(jacobian, x, y_dot, origin, direction, field_parameters, x_dot, c_y, c_q):
    """``x' = J y'``, the coupling term ``C_y`` (eq. 14-16) and ``C_q = J# C_y`` (eq. 17) of one row.

    What a loop's own tick computes (:func:`~server.coaching.session.field_to_joints`), with the
    row's field parameters as one array (in :data:`~server.coaching.batch_state.FIELD_PARAMETERS`'
    order). Returns the field gate s (eq. 16).
    """
    p = field_parameters
    return field_to_joints(
        jacobian, x, y_dot, origin, direction, p[0], p[1], p[2], p[3], p[4], p[5], x_dot, c_y, c_q, True
    )


@njit(cache=True)
def batch_coaching_step(
    gesture,
    learn,
    jacobian,
    x,
    y_dot,
    origin,
    direction,
    field_parameters,
    x_dot,
    c_y,
    c_q,
    gate,
    weights,
    covariance,
    psi,
    amplitude,
    forgetting_factor,
    p_min,
    p_max,
    learned,
):
    """Gesture field, its joint mapping and the coaching update of a batch (eq. 9-17).

    Parameters
    ----------
    gesture : ndarray of bool, shape (S,)
        Loops with an active gesture (the others are not touched).
    learn : ndarray of bool, shape (S,)
        Loops whose weights learn from ``C_q`` with the per-kernel RLS (eq. 9, 10, 13); a
        loop with a gesture that does not learn only gets ``C_y``, ``s`` and ``C_q``.
    jacobian : ndarray, shape (S, m, k)
        Position Jacobian of each loop's end-effector at its new ``y``.
    x, origin, direction, x_dot, c_y : ndarray, shape (S, m)
        End-effector position, field origin o and direction d, and the outputs ``x' = J y'``
        and ``C_y`` (eq. 14).
    field_parameters : ndarray, shape (S, 6)
        ``gamma, eta, r_m, beta, singular-value threshold, maximal damping`` per loop.
    c_q : ndarray, shape (S, k)
        Receives ``C_q = J# C_y`` (eq. 17).
    gate : ndarray, shape (S,)
        Receives the field gate ``s(|o - x|)`` (eq. 16).
    weights, covariance, psi : ndarray, shapes (S, k, N), (S, N), (S, N)
        Updated in place where ``learn``.
    learned : ndarray of bool, shape (S,)
        Receives whether the weights changed.
    """
    for s in range(gesture.shape[0]):
        learned[s] = False
        if not gesture[s]:
            continue
        gate[s] = gesture_field_row(
            jacobian[s], x[s], y_dot[s], origin[s], direction[s], field_parameters[s], x_dot[s], c_y[s], c_q[s]
        )
        if learn[s]:
            learned[s] = per_kernel_coaching_update(
                weights[s], covariance[s], psi[s], c_q[s], amplitude, forgetting_factor, p_min, p_max
            )


class LoopBatch:
    """The stacked state of the coaching loops of one robot model (see the module docstring).

    Parameters
    ----------
    loops : list of CoachingLoop
        Same robot model, same DMP parameters, fixed-frequency phase sources.

    Attributes
    ----------
    loops : list of CoachingLoop
        Row s of every array is ``loops[s]``.
    parameters : BatchParameters
        What every row shares: dt, kernels, gains, RLS bounds, sizes.
    dmp : PeriodicDMPRows
        Phase, frequency and periodic DMP of each row (eq. 1, 4-7).
    covariance : ndarray, shape (S, N)
        Per-kernel covariance P of the per-kernel RLS (eq. 10; rows of other learners unused).
    field : GestureFieldRows
        The active gesture of each row, its field and joint mapping (eq. 14-17).
    flags : TickFlags
        Set per tick by the caller (:meth:`arm`); ``flags.learned`` is the step's output.
    per_kernel : ndarray of bool, shape (S,)
        Rows whose learner is the per-kernel RLS (updated in the batch kernel).
    """

    def __init__(self, loops: list) -> None:
        _check_batchable(loops)
        self.loops = list(loops)
        self.parameters = BatchParameters.of(loops[0], len(loops))
        p = self.parameters
        self.dmp = PeriodicDMPRows.zeros(p.size, p.n_joints, p.n_kernels)
        self.covariance = np.ones((p.size, p.n_kernels))
        self.field = GestureFieldRows.zeros(p.size, p.task_dim, p.n_joints)
        self.flags = TickFlags.zeros(p.size)
        self.per_kernel = np.array([loop.learner.name == "per_kernel" for loop in loops])
        for s, loop in enumerate(loops):
            self._adopt(s, loop)

    def _adopt(self, s: int, loop) -> None:
        """Copy loop ``s``'s state into row s and point its arrays at that row."""
        dmp, st, rows, field = loop.dmp, loop.state, self.dmp, self.field
        for name in DMP_ARRAYS:
            row = getattr(rows, name)[s]
            row[...] = getattr(dmp, name)
            setattr(dmp, name, row)
        if loop.learner.name == "per_kernel":
            self.covariance[s] = loop.learner.covariance
            loop.learner.covariance = self.covariance[s]
        field.x[s], field.c_y[s], field.c_q[s] = st.x, st.coupling, st.coupling_joints
        st.q, st.qd, st.x, st.coupling, st.coupling_joints = dmp.y, dmp.y_dot, field.x[s], field.c_y[s], field.c_q[s]
        rows.phase[s], rows.omega[s] = loop.phase_source.phase, loop.phase_source.omega
        c, mp = loop.parameters.coupling, loop.parameters.mapping
        field.parameters[s] = (c.gamma, c.eta, c.r_m, c.beta, mp.singular_value_threshold, mp.max_damping)

    def release(self) -> None:
        """Give every loop its own arrays back (copies of its rows): the batch is dropped."""
        for s, loop in enumerate(self.loops):
            self.sync_phase(s)
            dmp, st = loop.dmp, loop.state
            for name in DMP_ARRAYS:
                setattr(dmp, name, getattr(dmp, name).copy())
            if loop.learner.name == "per_kernel":
                loop.learner.covariance = loop.learner.covariance.copy()
            st.q, st.qd = dmp.y, dmp.y_dot
            st.x, st.coupling, st.coupling_joints = st.x.copy(), st.coupling.copy(), st.coupling_joints.copy()

    def sync_phase(self, s: int) -> None:
        """Write row s's phase back to its loop's phase source (what ``state()`` reports)."""
        self.loops[s].phase_source.phase = float(self.dmp.phase[s])

    def sync_phases(self) -> None:
        """:meth:`sync_phase` of every row (rows that did not tick keep their phase)."""
        for loop, phase in zip(self.loops, self.dmp.phase.tolist()):
            loop.phase_source.phase = phase

    def set_phase(self, s: int, phase: float) -> None:
        self.dmp.phase[s] = phase
        self.loops[s].phase_source.phase = float(phase)

    def arm(self, s: int) -> None:
        """Ready row ``s`` for this tick as ``CoachingLoop.tick`` would: a blend step, the
        gesture's o and d, and whether it learns (coaching, and no blend running)."""
        loop, flags = self.loops[s], self.flags
        if loop.blending:
            loop._blend_step()
        flags.ticking[s] = True
        g = loop.gesture
        flags.gesture[s] = g is not None
        if g is not None:
            field = self.field
            field.origin[s] = g.origin
            field.direction[s] = g.direction
        flags.learn[s] = loop.coaching and not loop.blending

    def step(self) -> None:
        """One control period of every loop whose ``flags.ticking`` is set (steps 1-3 above).

        The caller arms the rows that tick first (:meth:`arm`); a learning loop whose learner is
        not the per-kernel RLS is updated here with its own learner, after the batched field.
        """
        p, dmp, field, flags = self.parameters, self.dmp, self.field, self.flags
        batch_dmp_step(
            flags.ticking,
            dmp.phase,
            dmp.omega,
            p.dt,
            dmp.weights,
            p.centers,
            p.width,
            p.amplitude,
            dmp.goal,
            p.alpha_z,
            p.beta_z,
            dmp.y,
            dmp.z,
            dmp.y_dot,
            dmp.psi,
            dmp.forcing,
            dmp.tick_phase,
        )
        gesture = flags.gesture & flags.ticking
        if not gesture.any():
            flags.learned[:] = False
            return
        self._kinematics(gesture)
        learn = flags.learn & gesture
        batch_coaching_step(
            gesture,
            learn & self.per_kernel,
            field.jacobian,
            field.x,
            dmp.y_dot,
            field.origin,
            field.direction,
            field.parameters,
            field.x_dot,
            field.c_y,
            field.c_q,
            field.gate,
            dmp.weights,
            self.covariance,
            dmp.psi,
            p.amplitude,
            p.forgetting_factor,
            p.p_min,
            p.p_max,
            flags.learned,
        )
        for s in np.flatnonzero(learn & ~self.per_kernel):
            loop = self.loops[s]
            flags.learned[s] = loop.learner.coach(dmp.weights[s], dmp.psi[s], field.c_q[s], p.amplitude)

    def _kinematics(self, gesture: np.ndarray) -> None:
        """Step 2: end-effector position x and Jacobian J at the new y of each row with a gesture
        (Pinocchio, on each loop's own robot instance)."""
        y, field = self.dmp.y, self.field
        for s in np.flatnonzero(gesture):
            x, jacobian = self.loops[s].robot.kinematics(y[s])
            field.x[s] = x
            field.jacobian[s] = jacobian


def _check_batchable(loops: list) -> None:
    """Raise ValueError unless ``loops`` can be one :class:`LoopBatch` (same robot dimensions
    and DMP parameters, fixed-frequency phase sources)."""
    if not loops:
        raise ValueError("a batch needs at least one loop")
    first = loops[0]
    for loop in loops:
        if (
            loop.parameters.dmp != first.parameters.dmp
            or loop.robot.n_joints != first.robot.n_joints
            or loop.robot.task_dim != first.robot.task_dim
        ):
            raise ValueError("every loop of a batch must have the same robot dimensions and DMP parameters")
        if not batchable(loop):
            raise ValueError("only loops with a fixed-frequency phase source can be batched")


def batchable(loop) -> bool:
    """Whether ``loop`` can join a :class:`LoopBatch` (its phase is a fixed frequency)."""
    return type(loop.phase_source) is FixedFrequency and math.isfinite(loop.phase_source.omega)


def compile_batch_kernels() -> None:
    """Compile (or load from numba's cache) the batch kernels, for services at start-up."""
    S, k, m, N = 1, 3, 2, 4
    b = np.ones(S, dtype=bool)
    w = np.zeros((S, k, N))
    batch_dmp_step(
        b,
        np.zeros(S),
        np.ones(S),
        0.002,
        w,
        np.linspace(0, 6, N),
        10.0,
        1.0,
        np.zeros((S, k)),
        8.0,
        2.0,
        np.zeros((S, k)),
        np.zeros((S, k)),
        np.zeros((S, k)),
        np.zeros((S, N)),
        np.zeros((S, k)),
        np.zeros(S),
    )
    for m in (2, 3):
        batch_coaching_step(
            b,
            b,
            np.ones((S, m, k)),
            np.zeros((S, m)),
            np.ones((S, k)),
            np.ones((S, m)),
            np.ones((S, m)) / math.sqrt(m),
            np.array([[1.0, 1.0, 0.1, -1.0, 0.05, 0.05]]),
            np.zeros((S, m)),
            np.zeros((S, m)),
            np.zeros((S, k)),
            np.zeros(S),
            w,
            np.ones((S, N)),
            np.ones((S, N)),
            1.0,
            0.9995,
            1e-9,
            1.0,
            np.zeros(S, dtype=bool),
        )
