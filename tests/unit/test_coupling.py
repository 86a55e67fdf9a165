"""Gesture field, eq. 14-16, against hand-computed values."""

import math
import warnings

import numpy as np
import pytest

from server.coaching.coupling import (
    GestureCouplingTerm,
    angular_factor,
    approach_angle,
    coupling_profile,
    coupling_term,
    field_gate,
)
from server.coaching.parameters import PAPER_COUPLING, CouplingParameters

PLANAR = PAPER_COUPLING["planar3"]  # gamma 100, eta 20, r_m 0.35, beta -8/pi
HUMANOID = PAPER_COUPLING["talos_left_arm"]  # gamma 10, eta 10, r_m 0.15, beta -10/pi


# --- s(r), eq. 16 ----------------------------------------------------------------------------


def test_gate_is_one_half_at_r_m():
    assert field_gate(0.35, 20.0, 0.35) == pytest.approx(0.5, abs=1e-15)


@pytest.mark.parametrize(
    ("distance", "expected"),
    [
        (0.35 + math.log(3.0) / 20.0, 0.25),  # e^{eta (r - r_m)} = 3
        (0.35 - math.log(3.0) / 20.0, 0.75),  # e^{eta (r - r_m)} = 1/3
        (0.0, 1.0 / (1.0 + math.exp(-7.0))),  # at the origin: 0.999089
        (1.0, 1.0 / (1.0 + math.exp(13.0))),  # far: 2.26e-6
        (0.3, 1.0 / (1.0 + math.exp(-1.0))),
    ],
)
def test_gate_values(distance, expected):
    assert field_gate(distance, 20.0, 0.35) == pytest.approx(expected, rel=1e-9, abs=1e-15)


def test_gate_is_overflow_safe():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert field_gate(1e6, 20.0, 0.35) == 0.0
        assert field_gate(-1e6, 20.0, 0.35) == 1.0
        assert field_gate(math.inf, 20.0, 0.35) == 0.0
        assert field_gate(1e300, 1e300, 0.0) == 0.0


def test_gate_accepts_arrays():
    r = np.array([0.0, 0.35, 1.0])
    expected = [field_gate(v, 20.0, 0.35) for v in r]
    np.testing.assert_allclose(field_gate(r, 20.0, 0.35), expected, rtol=1e-15)


# --- phi_x, eq. 15 ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("to_origin", "velocity", "expected"),
    [
        ([1.0, 0.0], [2.0, 0.0], 0.0),  # straight towards o
        ([1.0, 0.0], [-0.5, 0.0], math.pi),  # straight away
        ([1.0, 0.0], [0.0, 3.0], math.pi / 2),  # perpendicular
        ([1.0, 0.0], [1.0, 1.0], math.pi / 4),
        ([0.0, 0.0, -2.0], [0.0, 1.0, -1.0], math.pi / 4),
        ([1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], math.pi),
    ],
)
def test_approach_angle(to_origin, velocity, expected):
    phi = approach_angle(np.array(to_origin), np.array(velocity))
    assert phi == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(
    ("to_origin", "velocity"),
    [
        ([1.0, 0.0], [0.0, 0.0]),  # at rest
        ([0.0, 0.0], [1.0, 0.0]),  # on the origin
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([1e-14, 0.0, 0.0], [1.0, 0.0, 0.0]),
    ],
)
def test_approach_angle_degenerate_is_neutral(to_origin, velocity):
    assert approach_angle(np.array(to_origin), np.array(velocity)) == math.pi / 2


def test_approach_angle_clips_rounding():
    r = np.array([0.1, 0.2, 0.3]) * 7.0
    for k in (1.0, 3.0, 1e-3, 1e5):
        toward = approach_angle(r, r * k)
        away = approach_angle(r, -r * k)
        assert math.isfinite(toward) and toward == pytest.approx(0.0, abs=1e-7)
        assert math.isfinite(away) and away == pytest.approx(math.pi, abs=1e-7)


# --- A(phi_x) -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("phi", "expected"),
    [(0.0, 1.0), (math.pi / 2, math.exp(-4.0)), (math.pi, math.exp(-8.0))],
)
def test_angular_factor(phi, expected):
    assert angular_factor(phi, -8.0 / math.pi) == pytest.approx(expected, rel=1e-14)


def test_angular_factor_uses_magnitude_of_beta_and_stays_in_unit_interval():
    phi = np.linspace(0.0, math.pi, 7)
    a_neg = angular_factor(phi, -20.0 / math.pi)
    a_pos = angular_factor(phi, 20.0 / math.pi)
    np.testing.assert_array_equal(a_neg, a_pos)
    assert np.all(a_neg <= 1.0) and np.all(a_neg > 0.0)
    assert np.all(np.diff(a_neg) < 0.0)  # strongest while moving towards o
    assert a_neg[-1] == pytest.approx(math.exp(-20.0), rel=1e-13)


# --- C_y, eq. 14 -----------------------------------------------------------------------------


def _kernel(x, x_dot, o, d, p: CouplingParameters):
    out = np.empty(len(x))
    s = coupling_term(
        np.array(x, float),
        np.array(x_dot, float),
        np.array(o, float),
        np.array(d, float),
        p.gamma,
        p.eta,
        p.r_m,
        p.beta,
        out,
    )
    return out, s


def test_coupling_term_moving_towards_origin():
    # push-in point of Fig. 2; the end-effector is 0.3 m above o, moving down onto it.
    c_y, s = _kernel([1.8, -0.3], [0.0, -1.0], [1.8, -0.6], [0.0, 1.0], PLANAR)
    s_expected = 1.0 / (1.0 + math.exp(-1.0))  # 0.7310585786
    assert s == pytest.approx(s_expected, rel=1e-12)
    np.testing.assert_allclose(c_y, [0.0, 100.0 * s_expected], rtol=1e-12)
    assert c_y[1] == pytest.approx(73.10585786300049, rel=1e-12)


def test_coupling_term_moving_perpendicular():
    c_y, s = _kernel([1.8, -0.3], [1.0, 0.0], [1.8, -0.6], [0.0, 1.0], PLANAR)
    expected = 100.0 / (1.0 + math.exp(-1.0)) * math.exp(-4.0)
    np.testing.assert_allclose(c_y, [0.0, expected], rtol=1e-12)


def test_coupling_term_3d_moving_away_at_r_m():
    d = np.array([0.6, 0.0, 0.8])
    c_y, s = _kernel([0.2, 0.1, 0.0], [0.0, 0.0, -0.3], [0.2, 0.1, 0.15], d, HUMANOID)
    assert s == pytest.approx(0.5, abs=1e-15)
    np.testing.assert_allclose(c_y, 10.0 * 0.5 * math.exp(-10.0) * d, rtol=1e-12)


@pytest.mark.parametrize(
    ("x", "x_dot", "o", "d"),
    [
        ([1.0, 1.0], [0.0, 0.0], [1.2, 1.0], [0.0, 1.0]),  # at rest
        ([1.0, 1.0], [0.3, 0.1], [1.0, 1.0], [0.0, 1.0]),  # on the origin
        ([1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]),  # both
    ],
)
def test_coupling_term_degenerate_is_finite_and_neutral(x, x_dot, o, d):
    c_y, s = _kernel(x, x_dot, o, d, PLANAR)
    r = float(np.linalg.norm(np.subtract(o, x)))
    s_expected = 1.0 / (1.0 + math.exp(20.0 * (r - 0.35)))
    assert np.all(np.isfinite(c_y)) and math.isfinite(s)
    np.testing.assert_allclose(c_y, 100.0 * s_expected * math.exp(-4.0) * np.array(d), rtol=1e-12)


def test_zero_direction_gives_zero_coupling():
    c_y, s = _kernel([1.8, -0.3], [0.0, -1.0], [1.8, -0.6], [0.0, 0.0], PLANAR)
    np.testing.assert_array_equal(c_y, [0.0, 0.0])
    assert s > 0.5


def test_kernel_refuses_mismatched_lengths():
    with pytest.raises(ValueError):
        coupling_term(np.zeros(3), np.zeros(3), np.zeros(2), np.zeros(3), 1.0, 1.0, 1.0, 1.0, np.empty(3))


# --- GestureCouplingTerm ----------------------------------------------------------------------


def test_object_matches_kernel_and_returns_fresh_arrays():
    field = GestureCouplingTerm(PLANAR)
    x, x_dot = np.array([1.8, -0.3]), np.array([0.0, -1.0])
    o, d = np.array([1.8, -0.6]), np.array([0.0, 1.0])
    c1, s1 = field.coupling_term(x, x_dot, o, d)
    c2, s2 = field.coupling_term(x, x_dot, o, d)
    expected, s_expected = _kernel(x, x_dot, o, d, PLANAR)
    np.testing.assert_array_equal(c1, expected)
    assert s1 == s_expected == s2
    assert c1 is not c2
    assert isinstance(s1, float)


def test_object_defaults_and_parameter_validation():
    assert GestureCouplingTerm().parameters == CouplingParameters()
    with pytest.raises(ValueError):
        GestureCouplingTerm(CouplingParameters(gamma=math.nan))
    with pytest.raises(ValueError):
        GestureCouplingTerm(CouplingParameters(r_m=-0.1))


# --- Fig. 1 profile ---------------------------------------------------------------------------


def test_coupling_profile_grid():
    p = CouplingParameters(gamma=1.0, eta=30.0, r_m=0.2, beta=-20.0 / math.pi)  # Fig. 1
    r = np.linspace(0.0, 0.6, 13)
    phi = np.linspace(0.0, math.pi, 9)
    c = coupling_profile(r[:, None], phi[None, :], p)
    assert c.shape == (13, 9)
    gate = 1.0 / (1.0 + np.exp(30.0 * (r - 0.2)))
    expected = gate[:, None] * np.exp(-20.0 / math.pi * phi)[None, :]
    np.testing.assert_allclose(c, expected, rtol=1e-9, atol=1e-15)
    assert np.all(np.diff(c, axis=0) <= 0.0) and np.all(np.diff(c, axis=1) <= 0.0)
    assert c.max() <= 1.0
    assert coupling_profile(0.2, 0.0, p) == pytest.approx(0.5)
    assert coupling_profile(0.2, 0.0, p).shape == ()
