"""Sensor-to-robot rigid transform from point pairs (Arun/Kabsch, reflection-safe)."""

import json
import math

import numpy as np
import pytest

from server.coaching.calibration import Calibration, CalibrationError, fit_rigid_transform


def rotation_about(axis, angle):
    """Rodrigues' formula."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


R_TRUE = rotation_about([0.3, -0.5, 0.8], 2.1)
T_TRUE = np.array([0.4, -1.2, 0.75])
SENSOR = np.array(
    [[0.1, 0.2, 2.0], [0.5, -0.3, 1.8], [-0.4, 0.1, 2.4], [0.2, 0.6, 1.5], [0.0, -0.5, 2.2], [0.6, 0.4, 2.6]]
)


def test_recovers_a_known_transform_from_exact_points():
    robot = SENSOR @ R_TRUE.T + T_TRUE
    cal = fit_rigid_transform(SENSOR, robot)
    np.testing.assert_allclose(cal.rotation, R_TRUE, atol=1e-9)
    np.testing.assert_allclose(cal.translation, T_TRUE, atol=1e-9)
    assert cal.rms_residual < 1e-12 and cal.max_residual < 1e-12
    assert cal.n_points == 6
    assert np.linalg.det(cal.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(cal.apply(SENSOR), robot, atol=1e-9)


def test_minimum_of_four_points_works():
    robot = SENSOR[:4] @ R_TRUE.T + T_TRUE
    cal = fit_rigid_transform(SENSOR[:4].tolist(), robot.tolist())
    np.testing.assert_allclose(cal.rotation, R_TRUE, atol=1e-9)


def test_residual_is_at_the_noise_level():
    rng = np.random.default_rng(0)
    sensor = rng.uniform(-0.5, 0.5, size=(400, 3)) + [0.0, 0.0, 2.0]
    sigma = 0.005  # 5 mm per coordinate, a body tracker's order
    robot = sensor @ R_TRUE.T + T_TRUE + rng.normal(scale=sigma, size=sensor.shape)
    cal = fit_rigid_transform(sensor, robot)
    expected_rms = sigma * math.sqrt(3.0)  # |3-D Gaussian| has RMS sigma sqrt(3)
    assert 0.9 * expected_rms < cal.rms_residual < 1.1 * expected_rms
    assert cal.max_residual >= cal.rms_residual
    angle_error = math.acos(np.clip((np.trace(cal.rotation @ R_TRUE.T) - 1.0) / 2.0, -1.0, 1.0))
    assert angle_error < 0.01
    np.testing.assert_allclose(cal.translation, T_TRUE, atol=0.01)


def test_coplanar_points_related_by_a_mirror_give_the_proper_rotation():
    # Coplanar sensor points mirrored in x: the mirror equals a 180 deg turn about y on the
    # plane z = 0, so a proper rotation fits exactly; the naive SVD answer is the reflection.
    sensor = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.0], [0.3, 1.0, 0.0], [-0.7, 0.4, 0.0], [0.5, -0.6, 0.0]])
    mirror = np.diag([-1.0, 1.0, 1.0])
    robot = sensor @ mirror.T + T_TRUE
    cal = fit_rigid_transform(sensor, robot)
    assert np.linalg.det(cal.rotation) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(cal.rotation @ cal.rotation.T, np.eye(3), atol=1e-12)
    assert cal.max_residual < 1e-9
    np.testing.assert_allclose(cal.apply(sensor), robot, atol=1e-9)


def test_mirrored_spatial_points_give_the_best_proper_rotation_not_a_reflection():
    robot = SENSOR @ np.diag([1.0, 1.0, -1.0]).T + T_TRUE  # no rotation fits exactly
    sensor_c = SENSOR - SENSOR.mean(0)
    u, _, vt = np.linalg.svd(sensor_c.T @ (robot - robot.mean(0)))
    assert np.linalg.det(vt.T @ u.T) < 0.0  # the unguarded solution would be a reflection
    cal = fit_rigid_transform(SENSOR, robot)
    assert np.linalg.det(cal.rotation) == pytest.approx(1.0, abs=1e-12)
    assert cal.rms_residual > 0.01

    def rms(rotation):
        t = robot.mean(0) - rotation @ SENSOR.mean(0)
        return math.sqrt(np.mean(np.sum((SENSOR @ rotation.T + t - robot) ** 2, axis=1)))

    assert rms(cal.rotation) == pytest.approx(cal.rms_residual, rel=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(200):  # least squares among proper rotations: no nearby rotation is better
        nearby = rotation_about(rng.normal(size=3), rng.uniform(0.0, 0.2)) @ cal.rotation
        assert rms(nearby) >= cal.rms_residual - 1e-12


@pytest.mark.parametrize(
    ("sensor", "robot", "match"),
    [
        (SENSOR[:3], SENSOR[:3], "at least 4"),
        (SENSOR, SENSOR[:5], "as many"),
        (np.where(np.eye(6, 3, dtype=bool), np.nan, SENSOR), SENSOR, "finite"),
        (SENSOR, np.full((6, 3), np.inf), "finite"),
        (SENSOR[:, :2], SENSOR[:, :2], "shape"),
        (np.outer(np.linspace(0.0, 1.0, 5), [1.0, 2.0, 3.0]), np.zeros((5, 3)), "degenerate"),
        (np.tile([0.3, 0.2, 1.0], (5, 1)), np.zeros((5, 3)), "degenerate"),
        ([["a", "b", "c"]] * 4, np.zeros((4, 3)), "numbers"),
    ],
)
def test_refuses_bad_input(sensor, robot, match):
    with pytest.raises(CalibrationError, match=match) as info:
        fit_rigid_transform(sensor, robot)
    assert isinstance(info.value, ValueError)


def test_apply_shapes():
    cal = Calibration(R_TRUE, T_TRUE)
    p = np.array([0.1, 0.2, 0.3])
    np.testing.assert_allclose(cal.apply(p), R_TRUE @ p + T_TRUE)
    assert cal.apply(SENSOR).shape == (6, 3)
    np.testing.assert_allclose(cal.apply(SENSOR)[2], cal.apply(SENSOR[2]))
    with pytest.raises(CalibrationError):
        cal.apply(np.zeros(2))


def test_identity_and_dict_round_trip():
    ident = Calibration.identity()
    np.testing.assert_array_equal(ident.apply(SENSOR), SENSOR)
    assert ident.n_points == 0 and ident.rms_residual == 0.0
    cal = fit_rigid_transform(SENSOR, SENSOR @ R_TRUE.T + T_TRUE)
    data = json.loads(json.dumps(cal.to_dict()))
    back = Calibration.from_dict(data)
    np.testing.assert_array_equal(back.rotation, cal.rotation)
    np.testing.assert_array_equal(back.translation, cal.translation)
    assert (back.rms_residual, back.max_residual, back.n_points) == (cal.rms_residual, cal.max_residual, 6)
    with pytest.raises(ValueError):
        back.rotation[0, 0] = 2.0  # read-only


@pytest.mark.parametrize(
    "data",
    [
        {"rotation": np.diag([1.0, 1.0, -1.0]).tolist(), "translation": [0, 0, 0]},  # reflection
        {"rotation": (2 * np.eye(3)).tolist(), "translation": [0, 0, 0]},  # not orthonormal
        {"rotation": np.eye(3).tolist()},  # missing translation
        {"rotation": np.eye(3).tolist(), "translation": [0, 0]},
        {"rotation": np.eye(3).tolist(), "translation": [0, 0, float("nan")]},
        {"rotation": np.eye(3).tolist(), "translation": [0, 0, 0], "rms_residual": -1.0},
        {"rotation": np.eye(3).tolist(), "translation": [0, 0, 0], "n_points": 2.5},
        [1, 2, 3],
    ],
)
def test_from_dict_refuses_malformed(data):
    with pytest.raises(CalibrationError):
        Calibration.from_dict(data)


def test_points_no_rigid_transform_fits_are_refused_naming_the_residual():
    rng = np.random.default_rng(7)
    sensor = rng.uniform(-1.0, 1.0, size=(6, 3))
    fitted = fit_rigid_transform(sensor, sensor + [0.1, 0.2, 0.3], max_rms_residual=0.05)  # rigid: accepted
    assert fitted.rms_residual < 1e-9
    with pytest.raises(CalibrationError, match=r"RMS residual of the best fit is [0-9.e+]+ m .*bound of 0.05 m"):
        fit_rigid_transform(sensor, sensor * 1e6, max_rms_residual=0.05)  # robot points scaled by 1e6
    loose = fit_rigid_transform(sensor, sensor * 1e6)  # without a bound the fit is only reported
    assert loose.rms_residual > 1e3
