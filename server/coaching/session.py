"""One robot's coaching loop: phase source, periodic DMP, gesture field, J#, RLS.

A :class:`CoachingLoop` is stepped once per control period by :meth:`CoachingLoop.tick`.
It holds no I/O: the service feeds it gestures and the robot's state and publishes what it
returns; the experiments drive it in simulated time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from numba import njit

from server.coaching.coupling import GestureCouplingTerm, coupling_term
from server.coaching import imitation as imitation_module
from server.coaching.dmp import PeriodicDMP
from server.coaching.gestures import GestureError, PointGesture
from server.coaching.learning import make_learner
from server.coaching.mapping import DampedJacobianMapping, map_coupling_to_joints
from server.coaching.parameters import EngineParameters


@njit(cache=True)
def field_to_joints(
    jacobian, x, y_dot, origin, direction, gamma, eta, r_m, beta, threshold, max_damping, x_dot, c_y, c_q, map_to_joints
):
    """``x' = J y'``, ``C_y`` (eq. 14-16) and, if ``map_to_joints``, ``C_q = J# C_y`` (eq. 17).

    The coupling and mapping kernels of one control tick in one call (the loop's hot path;
    :class:`GestureCouplingTerm` and :class:`DampedJacobianMapping` wrap the same kernels).
    Returns the field gate s.
    """
    for a in range(jacobian.shape[0]):
        acc = 0.0
        for j in range(jacobian.shape[1]):
            acc += jacobian[a, j] * y_dot[j]
        x_dot[a] = acc
    gate = coupling_term(x, x_dot, origin, direction, gamma, eta, r_m, beta, c_y)
    if map_to_joints:
        map_coupling_to_joints(jacobian, c_y, threshold, max_damping, c_q)
    return gate


@dataclass(eq=False)
class LoopState:
    """What one tick produced. The loop reuses this object and its arrays: copy what you keep.

    Attributes
    ----------
    t : float
        Loop time in seconds (advanced by dt per tick).
    q, qd : ndarray, shape (k,)
        Commanded joint positions and velocities (the DMP's y and y').
    phase, omega : float
        Phase (rad) and frequency (rad/s) the tick's forcing term was evaluated at.
    x : ndarray, shape (task_dim,)
        End-effector position of q (updated while a gesture is active).
    coupling : ndarray, shape (task_dim,)
        Task-space coupling term C_y (eq. 14); zero without a gesture.
    gate : float
        Field gate s(|o - x|) (eq. 16); 0 without a gesture.
    coupling_joints : ndarray, shape (k,)
        C_q = J# C_y (eq. 17), the RLS error while coaching (eq. 13).
    learned : bool
        Whether this tick changed the weights.
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    phase: float
    omega: float
    x: np.ndarray
    coupling: np.ndarray
    gate: float
    coupling_joints: np.ndarray
    learned: bool = False


class CoachingLoop:
    """The coaching loop of one robot (paper Sec. II; docs/architecture.md).

    Parameters
    ----------
    robot : server.models.robots.Robot
        Kinematics: ``kinematics(q) -> (x, J)`` in task space, ``ee_position(q)``.
    dmp : PeriodicDMP
        The movement, with its learned weights.
    phase_source : FixedFrequency or AdaptiveFrequencyOscillator
    parameters : EngineParameters
    learner : PerKernelRLS or GlobalRLS, optional
        Defaults to the learner named by ``parameters.learning``.
    """

    def __init__(
        self, robot, dmp: PeriodicDMP, phase_source, parameters: EngineParameters | None = None, learner=None
    ) -> None:
        self.parameters = parameters or EngineParameters()
        p = self.parameters
        self.robot = robot
        self.dmp = dmp
        self.phase_source = phase_source
        self.learner = learner or make_learner(p.dmp.n_kernels, p.learning)
        self.coupling_term = GestureCouplingTerm(p.coupling)
        self.mapping = DampedJacobianMapping(p.mapping)
        self.dt = float(p.control_period)
        self.amplitude = float(p.dmp.amplitude)
        self.coaching = False
        self.gesture: PointGesture | None = None
        self.original_weights = dmp.weights.copy()
        self.weights_version = 0
        self.imitation: imitation_module.Imitation | None = None  # set by from_demonstration
        self._blend: tuple[np.ndarray, np.ndarray, int, int] | None = None  # from, to, done, total
        k, m = robot.n_joints, robot.task_dim
        c, mp = p.coupling, p.mapping
        self._field_parameters = (
            float(c.gamma),
            float(c.eta),
            float(c.r_m),
            float(c.beta),
            float(mp.singular_value_threshold),
            float(mp.max_damping),
        )
        self._x_dot = np.zeros(m)
        self.state = LoopState(
            0.0, dmp.y, dmp.y_dot, phase_source.phase, phase_source.omega, np.zeros(m), np.zeros(m), 0.0, np.zeros(k)
        )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_demonstration(cls, robot, demonstration, parameters: EngineParameters | None = None) -> CoachingLoop:
        """Learn ``demonstration`` by imitation (eq. 8-11) and return a loop ready to run.

        A reference demonstration (``periodic``: exactly one period) is learned as it is. A
        recording is reduced to its periodic pattern first, each sample at its own phase
        (:mod:`server.coaching.imitation`); with ``frequency_hz`` the phase is a fixed
        frequency, without it the adaptive frequency oscillator (eq. 1-3), started at the
        estimated frequency. The loop learns ``parameters.imitation_periods`` periods in
        whole-period passes and is then settled onto the learned pattern at phase 0 (the
        run's t = 0). ``loop.imitation`` records the frequency and phase it learned at.

        Raises
        ------
        ValueError
            Wrong joint count or non-finite positions; a
            :class:`~server.models.demos.DemonstrationError` for a recording shorter than two
            periods or one that does not move.
        """
        parameters = parameters or EngineParameters()
        positions = np.asarray(demonstration.positions, dtype=float)
        if positions.ndim != 2 or positions.shape[1] != robot.n_joints:
            raise ValueError(
                f"demonstration has {positions.shape[-1] if positions.ndim == 2 else '?'} joints, "
                f"robot {robot.name} has {robot.n_joints}"
            )
        if not np.all(np.isfinite(positions)):
            raise ValueError("demonstration contains non-finite joint positions")
        imitation, phase_source = imitation_module.phase_source_for(demonstration, parameters)
        dmp = PeriodicDMP(robot.n_joints, parameters.dmp, goal=imitation_module.goal_of(demonstration, imitation))
        loop = cls(robot, dmp, phase_source, parameters)
        loop.imitation = imitation
        imitation_module.imitate(loop, demonstration, imitation)
        loop.original_weights = dmp.weights.copy()
        imitation_module.settle(loop, demonstration, imitation)
        return loop

    # ------------------------------------------------------------------ commands
    def reset_state(self, q, qd=None) -> None:
        """Start from the robot's current joint state: the next command continues from ``q``.

        The DMP then converges from there onto the pattern (its attractor), without a jump.
        """
        shape = (self.robot.n_joints,)
        q = np.asarray(q, dtype=float)
        qd = np.zeros(shape) if qd is None else np.asarray(qd, dtype=float)
        if q.shape != shape or qd.shape != shape or not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise ValueError(f"joint positions and velocities must be {self.robot.n_joints} finite numbers each")
        self.dmp.reset(q, qd, self.phase_source.omega)

    def set_gesture(self, gesture: PointGesture | None) -> None:
        """Set (or clear, with None) the coaching point: origin o and unit direction d, task frame."""
        if gesture is not None and gesture.dim != self.robot.task_dim:
            raise GestureError(
                f"gesture has {gesture.dim} dimensions, the robot's task space has {self.robot.task_dim}"
            )
        self.gesture = gesture
        if gesture is None:
            self.state.coupling[:] = 0.0
            self.state.coupling_joints[:] = 0.0
            self.state.gate = 0.0

    @property
    def weights(self) -> np.ndarray:
        """The DMP weights (k, N); assign to replace them (validated, never a jump in q)."""
        return self.dmp.weights

    @weights.setter
    def weights(self, value) -> None:
        value = np.asarray(value, dtype=float)
        if value.shape != self.dmp.weights.shape:
            raise ValueError(f"weights must have shape {self.dmp.weights.shape}, got {value.shape}")
        if not np.all(np.isfinite(value)):
            raise ValueError("weights must be finite")
        self._blend = None
        self.dmp.weights[:] = value  # in place: the kernels keep using the same array
        self.weights_version += 1

    def blend_weights(self, value, duration: float = 0.5) -> None:
        """Move to new weights over ``duration`` seconds (smoothstep), as a real arm needs.

        Assigning :attr:`weights` changes the forcing term at once: q stays continuous, but
        its acceleration jumps. Switching patterns, undoing and loading behaviours blend
        instead; coaching does not learn while a blend runs.
        """
        value = np.asarray(value, dtype=float)
        if value.shape != self.dmp.weights.shape or not np.all(np.isfinite(value)):
            raise ValueError(f"weights must be finite with shape {self.dmp.weights.shape}")
        total = max(1, int(round(duration / self.dt)))
        self._blend = (self.dmp.weights.copy(), value.copy(), 0, total)
        self.weights_version += 1

    @property
    def blending(self) -> bool:
        """Whether a :meth:`blend_weights` is still running."""
        return self._blend is not None

    @property
    def target_weights(self) -> np.ndarray:
        """The weights the loop is on or blending to: what to report, save and draw."""
        return self.dmp.weights if self._blend is None else self._blend[1]

    def _blend_step(self) -> None:
        start, target, done, total = self._blend
        done += 1
        u = done / total
        if done >= total:
            self.dmp.weights[:] = target  # exactly the target, not start + (target - start)
            self._blend = None
        else:
            self.dmp.weights[:] = start + (target - start) * (u * u * (3.0 - 2.0 * u))
            self._blend = (start, target, done, total)

    # ------------------------------------------------------------------ the control tick
    def tick(self, signal: float | None = None) -> LoopState:
        """Advance one control period: phase, DMP step, and with a gesture C_y, C_q and RLS.

        Parameters
        ----------
        signal : float, optional
            External periodic input for the adaptive oscillator to follow.
        """
        ps, dmp, st = self.phase_source, self.dmp, self.state
        if self._blend is not None:
            self._blend_step()
        st.phase, st.omega = ps.phase, ps.omega
        dmp.step(st.phase, st.omega, self.dt)
        ps.step(self.dt, signal)
        st.t += self.dt
        st.learned = False
        gesture = self.gesture
        if gesture is not None:
            x, jacobian = self.robot.kinematics(dmp.y)
            st.x[:] = x
            learn = self.coaching and self._blend is None
            gamma, eta, r_m, beta, threshold, max_damping = self._field_parameters
            st.gate = field_to_joints(
                jacobian,
                x,
                dmp.y_dot,
                gesture.origin,
                gesture.direction,
                gamma,
                eta,
                r_m,
                beta,
                threshold,
                max_damping,
                self._x_dot,
                st.coupling,
                st.coupling_joints,
                learn,
            )
            if learn:
                st.learned = self.learner.coach(dmp.weights, dmp.psi, st.coupling_joints, self.amplitude)
        return st

    # ------------------------------------------------------------------ the pattern
    def joint_cycle(self, n_samples: int = 200, weights=None) -> np.ndarray:
        """Joint positions of one steady period of the current (or given) weights, (n, k)."""
        return self.dmp.limit_cycle(self.phase_source.omega, self.dt, n_samples, weights)

    def path(self, n_samples: int = 200, weights=None, robot=None) -> np.ndarray:
        """End-effector positions (n, 3) of one steady period of the current (or given) weights.

        ``robot``: another instance of the same model, for a caller on another thread than the
        one ticking (each instance has its own Pinocchio data).
        """
        robot = robot or self.robot
        return robot.ee_path(self.joint_cycle(n_samples, weights))


def compile_kernels() -> None:
    """Compile (or load from numba's cache) every kernel a coaching loop runs.

    A fresh install has no compiled kernels; without this, the first session of a service
    would spend its first seconds compiling instead of answering. Services call it at start.
    """
    from server.coaching.dmp import periodic_limit_cycle
    from server.coaching.learning import GlobalRLS, PerKernelRLS
    from server.coaching.phase import AdaptiveFrequencyOscillator

    dmp = PeriodicDMP(2)
    dmp.step(0.0, 1.0, 0.002)
    periodic_limit_cycle(
        dmp.weights, dmp.centers, dmp.width, 1.0, dmp.goal, 8.0, 2.0, 1.0, 0.5, dmp.goal.copy(), np.zeros(2), 1, 4
    )
    AdaptiveFrequencyOscillator(1.0).step(0.002, 0.5)
    for learner in (PerKernelRLS(dmp.centers.shape[0]), GlobalRLS(dmp.centers.shape[0])):
        learner.imitate(dmp.weights, dmp.psi, np.zeros(2))
        learner.coach(dmp.weights, dmp.psi, np.zeros(2))
    for m in (2, 3):
        jacobian = np.ascontiguousarray(np.eye(m, 4))
        field_to_joints(
            jacobian,
            np.zeros(m),
            np.ones(4),
            np.ones(m),
            np.ones(m) / math.sqrt(m),
            1.0,
            1.0,
            0.1,
            -1.0,
            0.05,
            0.05,
            np.zeros(m),
            np.zeros(m),
            np.zeros(4),
            True,
        )
