"""Recursive least squares with forgetting for DMP weights: imitation (eq. 8) and coaching (eq. 13).

Two learners with one interface:

* :class:`PerKernelRLS`, the paper's (eq. 9-11): every kernel i keeps its own scalar
  covariance ``P_i`` and fits its weight locally, weighted by ``psi_i``.
* :class:`GlobalRLS`: RLS over the normalised kernel vector ``r psi / sum(psi)`` (the exact
  regressor of eq. 6) with a full N x N covariance. It has no bias from the narrow kernels.

The covariance depends only on the phase, which every joint shares, so one covariance serves
all joints: this is the same as keeping one per joint, k times cheaper. Both learners keep it
inside fixed bounds (an idle kernel or a stopped phase cannot wind it up) and refuse a
non-finite target or error: the weights are then left untouched and ``update`` returns False.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from server.coaching.parameters import LearningParameters


# --------------------------------------------------------------------------- kernels
@njit(cache=True)
def all_finite(values):
    for v in values.flat:
        if not math.isfinite(v):
            return False
    return True


@njit(cache=True)
def per_kernel_covariance_update(covariance, psi, amplitude, forgetting_factor, p_min, p_max):
    """``P_i <- (P_i - P_i^2 r^2 / (lambda / psi_i + P_i r^2)) / lambda`` (eq. 9), bounded.

    Written as the equivalent ``P_i / (lambda + psi_i P_i r^2)``, which stays exact for
    ``psi_i -> 0`` (then ``P_i / lambda``, the wind-up the upper bound stops).
    """
    r2 = amplitude * amplitude
    for i in range(covariance.shape[0]):
        p = covariance[i] / (forgetting_factor + psi[i] * covariance[i] * r2)
        covariance[i] = min(max(p, p_min), p_max)


@njit(cache=True)
def per_kernel_imitation_update(weights, covariance, psi, target, amplitude, forgetting_factor, p_min, p_max):
    """Imitation step: eq. 9, then ``w_i += psi_i P_i r (f_d - w_i r)`` (eq. 10-11) per joint."""
    if not (all_finite(target) and math.isfinite(amplitude)):
        return False
    per_kernel_covariance_update(covariance, psi, amplitude, forgetting_factor, p_min, p_max)
    for j in range(weights.shape[0]):
        for i in range(psi.shape[0]):
            weights[j, i] += psi[i] * covariance[i] * amplitude * (target[j] - weights[j, i] * amplitude)
    return True


@njit(cache=True)
def per_kernel_coaching_update(weights, covariance, psi, error, amplitude, forgetting_factor, p_min, p_max):
    """Coaching step: eq. 9, then ``w_i += psi_i P_i r e_r`` with ``e_r = C_q,j`` (eq. 10, 13)."""
    if not (all_finite(error) and math.isfinite(amplitude)):
        return False
    per_kernel_covariance_update(covariance, psi, amplitude, forgetting_factor, p_min, p_max)
    for j in range(weights.shape[0]):
        for i in range(psi.shape[0]):
            weights[j, i] += psi[i] * covariance[i] * amplitude * error[j]
    return True


@njit(cache=True)
def global_rls_update(weights, covariance, regressor, error, forgetting_factor, max_trace, gain):
    """One RLS step over the full regressor ``phi`` with covariance ``P`` (N x N).

    ``k = P phi / (lambda + phi^T P phi)``, ``w_j += k e_j``, ``P <- (P - k (P phi)^T) / lambda``.
    Forgetting is suspended while ``trace(P) > max_trace`` so P stays bounded when the
    regressor stops exciting some direction. ``gain`` is a work array of size N.
    """
    n = regressor.shape[0]
    denominator = forgetting_factor
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += covariance[a, b] * regressor[b]
        gain[a] = acc
        denominator += regressor[a] * acc
    trace = 0.0
    for a in range(n):
        trace += covariance[a, a]
    divisor = forgetting_factor if trace <= max_trace else 1.0
    for j in range(weights.shape[0]):
        e = error[j] / denominator
        for a in range(n):
            weights[j, a] += gain[a] * e
    for a in range(n):
        for b in range(n):
            value = (covariance[a, b] - gain[a] * gain[b] / denominator) / divisor
            covariance[a, b] = value if abs(value) > 1e-150 else 0.0  # no subnormals (see REGRESSOR_FLOOR)


#: Regressor entries below this are set to zero: far kernels' activations (~1e-55) would
#: otherwise fill the covariance with subnormal numbers, which are ~100x slower to compute with.
REGRESSOR_FLOOR = 1e-12


@njit(cache=True)
def normalised_regressor(psi, amplitude, out):
    """``r psi_i / sum(psi)``: the regressor of the forcing term of eq. 6."""
    total = 0.0
    for i in range(psi.shape[0]):
        total += psi[i]
    scale = amplitude / max(total, 1e-300)
    for i in range(psi.shape[0]):
        value = psi[i] * scale
        out[i] = value if abs(value) > REGRESSOR_FLOOR else 0.0
    return out


@njit(cache=True)
def global_imitation_update(
    weights, covariance, psi, target, amplitude, forgetting_factor, max_trace, regressor, gain, error
):
    """Imitation step of the global learner: ``e_j = f_d,j - w_j . phi``."""
    if not (all_finite(target) and math.isfinite(amplitude)):
        return False
    normalised_regressor(psi, amplitude, regressor)
    for j in range(weights.shape[0]):
        acc = 0.0
        for a in range(regressor.shape[0]):
            acc += weights[j, a] * regressor[a]
        error[j] = target[j] - acc
    global_rls_update(weights, covariance, regressor, error, forgetting_factor, max_trace, gain)
    return True


@njit(cache=True)
def global_coaching_update(
    weights, covariance, psi, coupling, amplitude, forgetting_factor, max_trace, regressor, gain
):
    """Coaching step of the global learner: the error is the joint coupling term (eq. 13)."""
    if not (all_finite(coupling) and math.isfinite(amplitude)):
        return False
    normalised_regressor(psi, amplitude, regressor)
    global_rls_update(weights, covariance, regressor, coupling, forgetting_factor, max_trace, gain)
    return True


# --------------------------------------------------------------------------- learners
class PerKernelRLS:
    """The paper's per-kernel RLS (eq. 9-11): one scalar covariance per kernel.

    Parameters
    ----------
    n_kernels : int
    parameters : LearningParameters
        Forgetting factor lambda, P(0) and the covariance bounds.
    """

    name = "per_kernel"

    def __init__(self, n_kernels: int, parameters: LearningParameters | None = None) -> None:
        self.parameters = parameters or LearningParameters()
        self.covariance = np.full(n_kernels, self.parameters.initial_covariance)

    def imitate(self, weights: np.ndarray, psi: np.ndarray, target: np.ndarray, amplitude: float = 1.0) -> bool:
        """Update ``weights`` in place towards the forcing-term target ``f_d`` (eq. 8-11)."""
        p = self.parameters
        return per_kernel_imitation_update(
            weights, self.covariance, psi, target, amplitude, p.forgetting_factor, p.min_covariance, p.max_covariance
        )

    def coach(self, weights: np.ndarray, psi: np.ndarray, coupling: np.ndarray, amplitude: float = 1.0) -> bool:
        """Update ``weights`` in place from the joint coupling term ``C_q`` (eq. 13)."""
        p = self.parameters
        return per_kernel_coaching_update(
            weights, self.covariance, psi, coupling, amplitude, p.forgetting_factor, p.min_covariance, p.max_covariance
        )

    def state(self) -> dict:
        return {"covariance": self.covariance.tolist()}

    def load_state(self, state: dict) -> None:
        self.covariance[:] = np.clip(
            state["covariance"], self.parameters.min_covariance, self.parameters.max_covariance
        )


class GlobalRLS:
    """RLS over the normalised kernel vector with a full N x N covariance.

    Parameters
    ----------
    n_kernels : int
    parameters : LearningParameters
        ``P(0) = initial_covariance * I``; ``trace(P)`` is kept below ``N * max_covariance``.
    """

    name = "global"

    def __init__(self, n_kernels: int, parameters: LearningParameters | None = None) -> None:
        self.parameters = parameters or LearningParameters()
        self.covariance = np.eye(n_kernels) * self.parameters.initial_covariance
        self.max_trace = n_kernels * self.parameters.max_covariance
        self._regressor = np.zeros(n_kernels)
        self._gain = np.zeros(n_kernels)
        self._error = np.zeros(0)

    def imitate(self, weights: np.ndarray, psi: np.ndarray, target: np.ndarray, amplitude: float = 1.0) -> bool:
        """Update ``weights`` in place towards the forcing-term target ``f_d`` (eq. 8)."""
        if self._error.shape[0] != weights.shape[0]:
            self._error = np.zeros(weights.shape[0])
        return global_imitation_update(
            weights,
            self.covariance,
            psi,
            target,
            amplitude,
            self.parameters.forgetting_factor,
            self.max_trace,
            self._regressor,
            self._gain,
            self._error,
        )

    def coach(self, weights: np.ndarray, psi: np.ndarray, coupling: np.ndarray, amplitude: float = 1.0) -> bool:
        """Update ``weights`` in place from the joint coupling term ``C_q`` (eq. 13)."""
        return global_coaching_update(
            weights,
            self.covariance,
            psi,
            coupling,
            amplitude,
            self.parameters.forgetting_factor,
            self.max_trace,
            self._regressor,
            self._gain,
        )

    def state(self) -> dict:
        return {"covariance": self.covariance.tolist()}

    def load_state(self, state: dict) -> None:
        self.covariance[:] = np.asarray(state["covariance"], dtype=float)


def make_learner(n_kernels: int, parameters: LearningParameters | None = None) -> PerKernelRLS | GlobalRLS:
    """The learner named by ``parameters.learner`` ("per_kernel", the paper's, or "global")."""
    parameters = parameters or LearningParameters()
    learners = {PerKernelRLS.name: PerKernelRLS, GlobalRLS.name: GlobalRLS}
    if parameters.learner not in learners:
        raise ValueError(f"unknown learner {parameters.learner!r}; choose one of {sorted(learners)}")
    return learners[parameters.learner](n_kernels, parameters)
