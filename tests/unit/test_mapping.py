"""Damped least-squares J# (eq. 17): the pseudo-inverse away from singularities, bounded at them."""

import math

import numpy as np
import pytest

from server.coaching.mapping import (
    DampedJacobianMapping,
    damped_pseudo_inverse,
    damping_factor,
    map_coupling_to_joints,
)
from server.coaching.parameters import MappingParameters

THR = MappingParameters().singular_value_threshold  # 0.05
MAXD = MappingParameters().max_damping  # 0.05


def planar_jacobian(q, lengths=(1.0, 1.0, 1.0)):
    """x-y position Jacobian of a planar serial arm, by hand: column k sums the links >= k."""
    angles = np.cumsum(q)
    sx = -np.asarray(lengths) * np.sin(angles)
    cx = np.asarray(lengths) * np.cos(angles)
    J = np.empty((2, len(q)))
    for k in range(len(q)):
        J[0, k] = sx[k:].sum()
        J[1, k] = cx[k:].sum()
    return J


def test_hand_jacobian_matches_finite_differences():
    q = np.array([0.3, 0.8, -0.5])

    def fk(q):
        a = np.cumsum(q)
        return np.array([np.cos(a).sum(), np.sin(a).sum()])

    eps = 1e-7
    J_fd = np.column_stack([(fk(q + eps * e) - fk(q - eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(planar_jacobian(q), J_fd, atol=1e-8)


def test_damping_factor():
    assert damping_factor(THR, THR, MAXD) == 0.0
    assert damping_factor(1.0, THR, MAXD) == 0.0
    assert damping_factor(0.0, THR, MAXD) == pytest.approx(MAXD**2)
    assert damping_factor(THR / 2, THR, MAXD) == pytest.approx(0.75 * MAXD**2)
    assert damping_factor(0.0, 0.0, MAXD) == 0.0  # threshold 0: never damped


def test_equals_pinv_for_planar_arm_at_generic_configuration():
    J = planar_jacobian(np.array([0.3, 0.8, -0.5]))
    assert np.linalg.svd(J, compute_uv=False).min() > THR
    np.testing.assert_allclose(damped_pseudo_inverse(J, THR, MAXD), np.linalg.pinv(J), atol=1e-12)
    c_y = np.array([0.0, 73.1])
    out = np.empty(3)
    sigma_min = map_coupling_to_joints(J, c_y, THR, MAXD, out)
    np.testing.assert_allclose(out, np.linalg.pinv(J) @ c_y, atol=1e-10)
    assert sigma_min == pytest.approx(np.linalg.svd(J, compute_uv=False).min(), rel=1e-12)
    np.testing.assert_allclose(J @ out, c_y, atol=1e-10)  # exact in the task space


@pytest.mark.parametrize(("m", "n"), [(2, 3), (2, 7), (3, 3), (3, 7)])
def test_equals_pinv_away_from_singularities(m, n):
    rng = np.random.default_rng(m * 10 + n)
    checked = 0
    for _ in range(200):
        J = rng.normal(size=(m, n))
        if np.linalg.svd(J, compute_uv=False).min() < THR:
            continue
        checked += 1
        np.testing.assert_allclose(damped_pseudo_inverse(J, THR, MAXD), np.linalg.pinv(J), atol=1e-10)
        c_y = rng.normal(size=m)
        out = np.empty(n)
        map_coupling_to_joints(J, c_y, THR, MAXD, out)
        np.testing.assert_allclose(out, np.linalg.pinv(J) @ c_y, atol=1e-10)
    assert checked > 100


def test_sigma_min_of_3x3_is_accurate_near_singularity():
    rng = np.random.default_rng(3)
    for target in (0.2, 0.05, 1e-3, 1e-6):
        u, _, vt = np.linalg.svd(rng.normal(size=(3, 7)), full_matrices=False)
        J = u @ np.diag([2.0, 0.7, target]) @ vt
        sigma = map_coupling_to_joints(J, np.ones(3), THR, MAXD, np.empty(7))
        assert sigma == pytest.approx(target, abs=1e-7)


def _stretched_arm():
    return planar_jacobian(np.array([0.4, 0.0, 0.0]))  # rank 1: all links aligned


def test_bounded_at_exact_singularity_stretched_arm():
    J = _stretched_arm()
    assert np.linalg.svd(J, compute_uv=False).min() < 1e-12
    J_sharp = damped_pseudo_inverse(J, THR, MAXD)
    assert np.all(np.isfinite(J_sharp))
    # lambda = max_damping at sigma_min = 0: J^T (J J^T + max_damping^2 I)^-1.
    expected = J.T @ np.linalg.inv(J @ J.T + MAXD**2 * np.eye(2))
    np.testing.assert_allclose(J_sharp, expected, atol=1e-9)
    assert np.linalg.norm(J_sharp, 2) <= 1.0 / THR + 1e-9
    # a push along the singular direction (along the arm) gives a bounded, finite C_q
    along = np.array([math.cos(0.4), math.sin(0.4)]) * 100.0
    out = np.empty(3)
    assert map_coupling_to_joints(J, along, THR, MAXD, out) < 1e-6
    assert np.all(np.isfinite(out)) and np.linalg.norm(out) <= 100.0 / THR


def test_bounded_and_continuous_through_singularity():
    c_y = np.array([math.cos(0.4), math.sin(0.4)])  # along the stretched arm: the worst case
    norms = []
    for q2 in np.linspace(-0.3, 0.3, 601):
        J = planar_jacobian(np.array([0.4, q2, 0.5 * q2]))
        out = np.empty(3)
        map_coupling_to_joints(J, c_y, THR, MAXD, out)
        assert np.linalg.norm(damped_pseudo_inverse(J, THR, MAXD), 2) <= 1.0 / THR + 1e-9
        norms.append(np.linalg.norm(out))
    norms = np.array(norms)
    assert np.all(np.isfinite(norms)) and norms.max() <= 1.0 / THR + 1e-9
    assert np.abs(np.diff(norms)).max() < 0.5  # no jump where the damping switches on


def test_bounded_for_3d_singular_jacobian():
    J = np.zeros((3, 7))
    J[:2, :3] = _stretched_arm()  # a planar arm seen in 3-D: no z motion at all
    J6 = np.zeros((6, 7))
    J6[:3] = J
    out = np.empty(7)
    sigma = map_coupling_to_joints(J6[:3], np.array([0.0, 0.0, 10.0]), THR, MAXD, out)
    assert sigma < 1e-6  # closed-form eigenvalue: ~sqrt(eps * lambda_max) near 0
    np.testing.assert_allclose(out, 0.0, atol=1e-12)  # nothing can move z
    J_sharp = damped_pseudo_inverse(J, THR, MAXD)
    assert np.all(np.isfinite(J_sharp)) and np.linalg.norm(J_sharp, 2) <= 1.0 / THR + 1e-9


def test_undamped_exact_singularity_gives_zero_not_nan():
    J = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    out = np.empty(3)
    map_coupling_to_joints(J, np.array([1.0, 1.0]), 0.0, 0.0, out)
    np.testing.assert_array_equal(out, 0.0)


def test_refuses_wrong_shapes():
    with pytest.raises(ValueError):
        map_coupling_to_joints(np.ones((4, 7)), np.ones(4), THR, MAXD, np.empty(7))
    with pytest.raises(ValueError):
        map_coupling_to_joints(np.ones((3, 7)), np.ones(2), THR, MAXD, np.empty(7))
    with pytest.raises(ValueError):
        map_coupling_to_joints(np.ones((3, 7)), np.ones(3), THR, MAXD, np.empty(6))
    with pytest.raises(ValueError):
        damped_pseudo_inverse(np.ones((1, 3)), THR, MAXD)


def test_object_matches_kernel_on_pinocchio_style_slices():
    mapping = DampedJacobianMapping(MappingParameters())
    rng = np.random.default_rng(7)
    J6 = rng.normal(size=(6, 7))
    J = J6[:3]
    assert J.flags.c_contiguous
    c_y = np.array([1.0, -2.0, 0.5])
    c_q = mapping.coupling_to_joints(J, c_y)
    assert c_q.shape == (7,)
    np.testing.assert_allclose(c_q, damped_pseudo_inverse(J, THR, MAXD) @ c_y, atol=1e-12)
    planar = planar_jacobian(np.array([0.3, 0.8, -0.5]))
    np.testing.assert_allclose(
        mapping.coupling_to_joints(planar, np.array([0.0, 1.0])), np.linalg.pinv(planar) @ [0.0, 1.0], atol=1e-12
    )


def test_object_validates_parameters():
    assert DampedJacobianMapping().parameters == MappingParameters()
    with pytest.raises(ValueError):
        DampedJacobianMapping(MappingParameters(singular_value_threshold=-1.0))
    with pytest.raises(ValueError):
        DampedJacobianMapping(MappingParameters(max_damping=math.inf))
