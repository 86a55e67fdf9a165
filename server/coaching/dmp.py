"""Dynamic movement primitives in joint space, vectorised over joints.

Stateless kernels (kernel activations, forcing term, transformation step, imitation target)
and the objects that hold a DMP's state (:class:`PeriodicDMP`, :class:`DiscreteDMP`).
One convention for time: ``Omega`` (rad/s) drives both the phase and the dynamics (no tau).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from server.coaching.parameters import DMPParameters
from server.coaching.phase import require_omega

TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- kernels
@njit(cache=True)
def periodic_kernels(phase, centers, width, out):
    """Von Mises kernels ``psi_i = exp(h (cos(phi - c_i) - 1))`` (eq. 7), written into ``out``."""
    for i in range(centers.shape[0]):
        out[i] = math.exp(width * (math.cos(phase - centers[i]) - 1.0))
    return out


@njit(cache=True)
def forcing_term(weights, psi, amplitude, out):
    """Normalised forcing term ``f_j = r sum_i w_ji psi_i / sum_i psi_i`` (eq. 6), per joint j."""
    total = 0.0
    for i in range(psi.shape[0]):
        total += psi[i]
    scale = amplitude / max(total, 1e-300)
    for j in range(weights.shape[0]):
        acc = 0.0
        for i in range(psi.shape[0]):
            acc += weights[j, i] * psi[i]
        out[j] = acc * scale
    return out


@njit(cache=True)
def transformation_step(y, z, y_dot, goal, forcing, omega, alpha_z, beta_z, dt):
    """Semi-implicit Euler step of ``z' = Omega (a_z (b_z (g - y) - z) + f)``, ``y' = Omega z`` (eq. 4-5).

    ``y``, ``z`` and ``y_dot`` are updated in place (all joints at once); ``z`` first, so the
    step is symplectic for the oscillating part and stable for ``Omega a_z dt < 1``.
    """
    for j in range(y.shape[0]):
        z[j] += dt * omega * (alpha_z * (beta_z * (goal[j] - y[j]) - z[j]) + forcing[j])
        y_dot[j] = omega * z[j]
        y[j] += dt * y_dot[j]


@njit(cache=True)
def periodic_dmp_step(phase, omega, dt, weights, centers, width, amplitude, goal, alpha_z, beta_z, y, z, y_dot, psi, f):
    """Kernels, forcing term and transformation step of one control period (eq. 4-7)."""
    periodic_kernels(phase, centers, width, psi)
    forcing_term(weights, psi, amplitude, f)
    transformation_step(y, z, y_dot, goal, f, omega, alpha_z, beta_z, dt)


@njit(cache=True, nogil=True)  # computed beside running control loops: must not hold the GIL
def periodic_limit_cycle(
    weights, centers, width, amplitude, goal, alpha_z, beta_z, omega, dt, y0, z0, periods, n_samples
):
    """Joint positions of the periodic DMP over one period after ``periods`` settling periods.

    Integrates eq. 4-7 with a fixed frequency from phase 0 and ``(y0, z0)``; returns
    ``(n_samples, n_joints)`` positions at phases ``2 pi k / n_samples`` of the last period,
    interpolated linearly between the two integration steps around each such phase.
    """
    n_joints = weights.shape[0]
    steps_per_period = max(int(round(TWO_PI / (omega * dt))), 1)
    y = y0.copy()
    z = z0.copy()
    y_dot = np.zeros(n_joints)
    y_before = np.zeros(n_joints)
    psi = np.zeros(centers.shape[0])
    f = np.zeros(n_joints)
    out = np.zeros((n_samples, n_joints))
    step_omega = TWO_PI / (steps_per_period * dt)  # an integer number of steps per period
    total = (periods + 1) * steps_per_period
    next_sample = 0
    for k in range(total):
        y_before[:] = y
        phase = (k * step_omega * dt) % TWO_PI
        periodic_dmp_step(
            phase, step_omega, dt, weights, centers, width, amplitude, goal, alpha_z, beta_z, y, z, y_dot, psi, f
        )
        local = k - periods * steps_per_period  # y_before is the state at phase 2 pi local / steps
        if local >= 0:
            while next_sample < n_samples and next_sample * steps_per_period < (local + 1) * n_samples:
                frac = next_sample * steps_per_period / n_samples - local
                for j in range(n_joints):
                    out[next_sample, j] = y_before[j] + frac * (y[j] - y_before[j])
                next_sample += 1
    return out


def imitation_target(y_d, y_d_dot, y_d_ddot, goal, omega, alpha_z, beta_z):
    """Target of the forcing term for imitation, ``f_d = y''/Omega^2 - a_z (b_z (g - y) - y'/Omega)`` (eq. 8).

    Raises ValueError for an Omega below :data:`~server.coaching.phase.OMEGA_MIN`.
    """
    omega = require_omega(omega)
    return y_d_ddot / omega**2 - alpha_z * (beta_z * (goal - y_d) - y_d_dot / omega)


def periodic_derivatives(positions: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocities and accelerations of one exactly periodic sampled period (circular central differences)."""
    forward = np.roll(positions, -1, axis=0)
    backward = np.roll(positions, 1, axis=0)
    return (forward - backward) / (2.0 * dt), (forward - 2.0 * positions + backward) / dt**2


# --------------------------------------------------------------------------- periodic DMP
class PeriodicDMP:
    """A periodic DMP per joint (eq. 4-7), all joints integrated together.

    Parameters
    ----------
    n_joints : int
        Number of joints k.
    parameters : DMPParameters
        Kernel count N and width h, gains a_z and b_z, amplitude r.
    goal : array_like, shape (n_joints,)
        Centre of oscillation g (the mean of the demonstrated joint trajectory).

    Attributes
    ----------
    weights : ndarray, shape (n_joints, N)
        w_ji, learned by RLS (imitation and coaching).
    y, z, y_dot : ndarray, shape (n_joints,)
        Position, scaled velocity and velocity of the transformation system.
    psi : ndarray, shape (N,)
        Kernel activations of the last step (the RLS regressor).
    """

    def __init__(self, n_joints: int, parameters: DMPParameters | None = None, goal=None) -> None:
        self.parameters = parameters or DMPParameters()
        p = self.parameters
        if p.n_kernels < 1 or n_joints < 1:
            raise ValueError("a DMP needs at least one joint and one kernel")
        self.n_joints = int(n_joints)
        self.centers = np.linspace(0.0, TWO_PI, p.n_kernels, endpoint=False)
        self.width = float(p.kernel_width)
        self.weights = np.zeros((n_joints, p.n_kernels))
        self.goal = np.zeros(n_joints) if goal is None else np.array(goal, dtype=float)
        self.y = self.goal.copy()
        self.z = np.zeros(n_joints)
        self.y_dot = np.zeros(n_joints)
        self.psi = np.zeros(p.n_kernels)
        self.forcing = np.zeros(n_joints)

    def reset(self, y, y_dot=None, omega: float = 1.0) -> None:
        """Set the state: position ``y`` and velocity ``y_dot`` (z = y_dot / Omega)."""
        omega = require_omega(omega)
        self.y[:] = y
        self.y_dot[:] = 0.0 if y_dot is None else y_dot
        self.z[:] = self.y_dot / omega

    def step(self, phase: float, omega: float, dt: float) -> np.ndarray:
        """Advance the transformation system by ``dt`` at ``phase``/``omega``; return ``y``."""
        p = self.parameters
        periodic_dmp_step(
            phase,
            omega,
            dt,
            self.weights,
            self.centers,
            self.width,
            p.amplitude,
            self.goal,
            p.alpha_z,
            p.beta_z,
            self.y,
            self.z,
            self.y_dot,
            self.psi,
            self.forcing,
        )
        return self.y

    def kernels(self, phase: float) -> np.ndarray:
        """Kernel activations at ``phase`` (eq. 7), a new array."""
        return periodic_kernels(phase, self.centers, self.width, np.empty_like(self.centers))

    def forcing_at(self, phase: float, weights=None) -> np.ndarray:
        """Forcing term at ``phase`` for the current (or given) weights (eq. 6)."""
        w = self.weights if weights is None else weights
        return forcing_term(w, self.kernels(phase), self.parameters.amplitude, np.empty(self.n_joints))

    def limit_cycle(self, omega: float, dt: float, n_samples: int = 200, weights=None, periods: int = 3) -> np.ndarray:
        """Joint positions over one steady period, ``(n_samples, n_joints)`` at phases ``2 pi k / n``."""
        p = self.parameters
        omega = require_omega(omega)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        w = self.weights if weights is None else np.ascontiguousarray(weights, dtype=float)
        return periodic_limit_cycle(
            w,
            self.centers,
            self.width,
            p.amplitude,
            self.goal,
            p.alpha_z,
            p.beta_z,
            float(omega),
            float(dt),
            self.goal.copy(),
            np.zeros(self.n_joints),
            int(periods),
            int(n_samples),
        )


# --------------------------------------------------------------------------- discrete DMP
@njit(cache=True)
def discrete_kernels(x, centers, widths, out):
    """Gaussian kernels of the discrete phase ``psi_i = exp(-h_i (x - c_i)^2)``."""
    for i in range(centers.shape[0]):
        out[i] = math.exp(-widths[i] * (x - centers[i]) ** 2)
    return out


@njit(cache=True)
def discrete_dmp_step(x, dt, tau, alpha_x, weights, centers, widths, start, goal, alpha_z, beta_z, y, z, y_dot, psi, f):
    """One step of a point-to-point DMP: canonical ``tau x' = -a_x x`` and the transformation
    system ``tau z' = a_z (b_z (g - y) - z) + f(x)``, ``tau y' = z`` with
    ``f_j(x) = x (g_j - y0_j) sum w psi / sum psi``. Returns the new phase ``x``."""
    discrete_kernels(x, centers, widths, psi)
    total = 0.0
    for i in range(psi.shape[0]):
        total += psi[i]
    for j in range(y.shape[0]):
        acc = 0.0
        for i in range(psi.shape[0]):
            acc += weights[j, i] * psi[i]
        f[j] = acc / max(total, 1e-300) * x
    for j in range(y.shape[0]):
        z[j] += dt / tau * (alpha_z * (beta_z * (goal[j] - y[j]) - z[j]) + f[j])
        y_dot[j] = z[j] / tau
        y[j] += dt * y_dot[j]
    return x - dt / tau * alpha_x * x


class DiscreteDMP:
    """A point-to-point DMP per joint, coached by the same RLS rule as the periodic one.

    The forcing term is ``f = x * sum(w psi) / sum(psi)`` with the canonical phase ``x``
    decaying from 1 (the paper notes the coaching carries over to discrete DMPs; its
    regressor is ``x * psi / sum(psi)``, so the learners see ``amplitude = x``).

    Parameters
    ----------
    n_joints : int
    duration : float
        Movement duration tau in seconds.
    n_kernels : int
    alpha_z, beta_z, alpha_x : float
    """

    def __init__(
        self,
        n_joints: int,
        duration: float,
        n_kernels: int = 25,
        alpha_z: float = 25.0,
        beta_z: float = 6.25,
        alpha_x: float = 4.0,
    ) -> None:
        if not duration > 0:
            raise ValueError("duration must be positive")
        self.n_joints = n_joints
        self.tau = float(duration)
        self.alpha_z, self.beta_z, self.alpha_x = alpha_z, beta_z, alpha_x
        self.centers = np.exp(-alpha_x * np.linspace(0.0, 1.0, n_kernels))
        gaps = np.abs(np.diff(self.centers))
        self.widths = 1.0 / np.append(gaps, gaps[-1]) ** 2
        self.weights = np.zeros((n_joints, n_kernels))
        self.start = np.zeros(n_joints)
        self.goal = np.zeros(n_joints)
        self.y = np.zeros(n_joints)
        self.z = np.zeros(n_joints)
        self.y_dot = np.zeros(n_joints)
        self.psi = np.zeros(n_kernels)
        self.forcing = np.zeros(n_joints)
        self.x = 1.0

    def reset(self, start, goal) -> None:
        """Start a movement from ``start`` to ``goal`` (phase x = 1)."""
        self.start[:] = start
        self.goal[:] = goal
        self.y[:] = start
        self.z[:] = 0.0
        self.y_dot[:] = 0.0
        self.x = 1.0

    def step(self, dt: float) -> np.ndarray:
        """Advance by ``dt``; return ``y``."""
        self.x = discrete_dmp_step(
            self.x,
            dt,
            self.tau,
            self.alpha_x,
            self.weights,
            self.centers,
            self.widths,
            self.start,
            self.goal,
            self.alpha_z,
            self.beta_z,
            self.y,
            self.z,
            self.y_dot,
            self.psi,
            self.forcing,
        )
        return self.y

    def regressor_amplitude(self) -> float:
        """The factor multiplying the normalised kernels in ``f`` (the learners' ``r``)."""
        return self.x

    def imitation_target(self, y_d, y_d_dot, y_d_ddot, x):
        """Forcing term that reproduces ``y_d`` : ``tau^2 y'' - a_z (b_z (g - y) - tau y')``, divided by x later."""
        return self.tau**2 * y_d_ddot - self.alpha_z * (self.beta_z * (self.goal - y_d) - self.tau * y_d_dot)
