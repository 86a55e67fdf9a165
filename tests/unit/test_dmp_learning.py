"""DMP kernels (eq. 4-8) and RLS (eq. 9-13) against hand-computed values; RLS safety."""

import math

import numpy as np
import pytest

from server.coaching.dmp import (
    DiscreteDMP,
    PeriodicDMP,
    forcing_term,
    imitation_target,
    periodic_kernels,
    transformation_step,
)
from server.coaching.learning import GlobalRLS, PerKernelRLS, make_learner
from server.coaching.parameters import DMPParameters, LearningParameters


def test_kernels_eq7_and_forcing_term_eq6_by_hand():
    centers = np.array([0.0, math.pi / 2, math.pi])
    psi = periodic_kernels(0.3, centers, 2.0, np.empty(3))
    expected = [math.exp(2.0 * (math.cos(0.3 - c) - 1)) for c in centers]
    assert psi == pytest.approx(expected)
    weights = np.array([[1.0, 2.0, 3.0], [-1.0, 0.0, 4.0]])
    f = forcing_term(weights, psi, 0.5, np.empty(2))
    assert f == pytest.approx(0.5 * (weights @ psi) / psi.sum())


def test_transformation_step_eq4_5_by_hand():
    y, z, y_dot = np.array([0.2]), np.array([0.1]), np.zeros(1)
    goal, f, omega, a_z, b_z, dt = np.array([0.5]), np.array([1.5]), 3.0, 8.0, 2.0, 0.01
    z_new = 0.1 + dt * omega * (a_z * (b_z * (0.5 - 0.2) - 0.1) + 1.5)
    transformation_step(y, z, y_dot, goal, f, omega, a_z, b_z, dt)
    assert z[0] == pytest.approx(z_new)
    assert y_dot[0] == pytest.approx(omega * z_new)
    assert y[0] == pytest.approx(0.2 + dt * omega * z_new)


def test_imitation_target_eq8_by_hand():
    value = imitation_target(np.array([0.3]), np.array([0.6]), np.array([-1.2]), np.array([0.1]), 2.0, 8.0, 2.0)
    assert value[0] == pytest.approx(-1.2 / 4 - 8 * (2 * (0.1 - 0.3) - 0.6 / 2))


def test_per_kernel_rls_eq9_to_11_by_hand():
    learner = PerKernelRLS(2, LearningParameters(forgetting_factor=0.9, initial_covariance=1.0))
    weights = np.array([[0.5, -0.2]])
    psi, r, target = np.array([0.8, 0.1]), 2.0, np.array([1.0])
    lam = 0.9
    p_new = [(1.0 - 1.0 * r**2 / (lam / p + 1.0 * r**2)) / lam for p in psi]  # eq. 9 with P = 1
    w_new = [w + p_i * pn * r * (1.0 - w * r) for w, p_i, pn in zip(weights[0], psi, p_new)]  # eq. 10-11
    # eq. 9 can give P above the bound; keep the test's numbers inside it
    learner.parameters = LearningParameters(forgetting_factor=0.9, max_covariance=10.0)
    assert learner.imitate(weights, psi, target, r)
    assert learner.covariance == pytest.approx(p_new)
    assert weights[0] == pytest.approx(w_new)


def test_coaching_update_eq9_and_eq13_by_hand():
    """Coaching mode: eq. 9 for P_i, then w_ji += psi_i P_i r e_r with e_r = C_q,j (eq. 10, 13), twice."""
    lam, p0, r = 0.9, 0.5, 1.5
    learner = PerKernelRLS(3, LearningParameters(forgetting_factor=lam, initial_covariance=p0, max_covariance=10.0))
    weights = np.array([[0.2, -0.1, 0.4], [0.0, 0.3, -0.2]])
    psi = np.array([0.9, 0.2, 0.0])  # the last kernel is silent
    coupling = np.array([0.3, -0.6])
    expected_w, expected_p = weights.copy(), np.full(3, p0)
    for _ in range(2):
        expected_p = np.array(
            [(p - p**2 * r**2 / (lam / s + p * r**2)) / lam if s > 0 else p / lam for p, s in zip(expected_p, psi)]
        )  # eq. 9 as printed; psi = 0: P / lambda
        expected_w = expected_w + np.outer(coupling, psi * expected_p * r)
        assert learner.coach(weights, psi, coupling, r)
        assert learner.covariance == pytest.approx(expected_p)
        assert weights == pytest.approx(expected_w)
    assert weights[:, 2] == pytest.approx([0.4, -0.2])  # a silent kernel is not changed


@pytest.mark.parametrize("learner_name", ["per_kernel", "global"])
def test_non_finite_error_leaves_weights_untouched(learner_name):
    learner = make_learner(5, LearningParameters(learner=learner_name))
    weights = np.random.default_rng(0).normal(size=(3, 5))
    before, covariance = weights.copy(), learner.covariance.copy()
    psi = np.full(5, 0.5)
    for bad in (np.array([np.nan, 0, 0]), np.array([0, np.inf, 0]), np.array([0, 0, -np.inf])):
        assert learner.coach(weights, psi, bad, 1.0) is False
        assert learner.imitate(weights, psi, bad, 1.0) is False
    assert learner.coach(weights, psi, np.zeros(3), float("nan")) is False
    assert np.array_equal(weights, before)
    assert np.array_equal(learner.covariance, covariance)


@pytest.mark.parametrize("learner_name", ["per_kernel", "global"])
@pytest.mark.parametrize("excitation", ["silent kernels", "stopped phase"])
def test_covariance_stays_bounded_after_a_million_steps_without_excitation(learner_name, excitation):
    parameters = LearningParameters(learner=learner_name)
    learner = make_learner(25, parameters)
    dmp = PeriodicDMP(1, DMPParameters())
    # "stopped phase": the phase sits between two kernels for ever
    psi = np.zeros(25) if excitation == "silent kernels" else dmp.kernels(dmp.centers[3] + math.pi / 25)
    weights = np.zeros((1, 25))
    zero = np.zeros(1)
    for _ in range(1_000_000):
        learner.coach(weights, psi, zero, 1.0)
    covariance = np.asarray(learner.covariance)
    assert np.all(np.isfinite(covariance))
    if learner_name == "per_kernel":
        assert covariance.max() <= parameters.max_covariance
        assert covariance.min() >= parameters.min_covariance
    else:
        assert np.trace(covariance) <= 25 * parameters.max_covariance * 1.001
        assert np.abs(covariance).max() <= 25 * parameters.max_covariance


def test_unknown_learner_is_refused():
    with pytest.raises(ValueError, match="unknown learner"):
        make_learner(5, LearningParameters(learner="magic"))  # type: ignore[arg-type]


def test_global_learner_fits_the_normalised_regressor_exactly():
    """With the exact regressor of eq. 6, RLS recovers weights that generated the forcing term."""
    dmp = PeriodicDMP(2, DMPParameters(n_kernels=10))
    true_weights = np.random.default_rng(1).normal(size=(2, 10))
    learner = GlobalRLS(10, LearningParameters(forgetting_factor=1.0, initial_covariance=1e4, max_covariance=1e6))
    for phase in np.linspace(0, 20 * math.pi, 4000):
        psi = dmp.kernels(phase)
        learner.imitate(dmp.weights, psi, dmp.forcing_at(phase, true_weights), 1.0)
    assert dmp.weights == pytest.approx(true_weights, abs=1e-3)


def test_discrete_dmp_reaches_its_goal():
    dmp = DiscreteDMP(2, duration=1.0)
    dmp.reset(np.array([0.0, 1.0]), np.array([1.0, -1.0]))
    for _ in range(1500):
        dmp.step(0.002)
    assert dmp.y == pytest.approx([1.0, -1.0], abs=1e-3)
