"""Push / pull gestures (eq. 18-21), the active hand, validation, planar projection."""

import math

import numpy as np
import pytest

from server.coaching.calibration import Calibration, default_calibration
from server.coaching.gestures import (
    GestureError,
    Hand,
    InterpretedGesture,
    PointGesture,
    SkeletonGesture,
    interpret_skeleton,
    point_gesture,
    pull_gesture,
    push_gesture,
    to_task_space,
)
from server.coaching.parameters import GestureParameters

# Forearms along (0.3, 0, 0.4) (length 0.5): unit (0.6, 0, 0.8).
RIGHT = Hand(wrist=[1.0, -0.4, 1.0], elbow=[0.7, -0.4, 0.6])  # wrist - elbow = (0.3, 0, 0.4)
LEFT = Hand(wrist=[1.0, 0.5, 1.0], elbow=[1.3, 0.5, 1.4])  # elbow - wrist = (0.3, 0, 0.4)
PARAMS = GestureParameters(xi_push=0.1, xi_pull=0.2)
ROBOT_FRAME = Calibration.identity()  # skeletons given directly in the robot frame


def test_push_direction_and_origin_eq_18_20():
    g = push_gesture(RIGHT, 0.1)
    np.testing.assert_allclose(g.direction, [0.6, 0.0, 0.8], atol=1e-15)
    np.testing.assert_allclose(g.origin, [1.06, -0.4, 1.08], atol=1e-15)  # wrist + 0.1 d


def test_pull_direction_and_origin_eq_19_21():
    g = pull_gesture(LEFT, 0.2)
    np.testing.assert_allclose(g.direction, [0.6, 0.0, 0.8], atol=1e-15)
    np.testing.assert_allclose(g.origin, [0.88, 0.5, 0.84], atol=1e-15)  # wrist - 0.2 d


def test_origin_is_in_front_of_the_hand_in_the_pointing_direction():
    # Push: o beyond the wrist, away from the elbow. Pull: o beyond the wrist, away from the
    # elbow too (d points back to the coach, o is moved against d).
    for g, hand in ((push_gesture(RIGHT, 0.1), RIGHT), (pull_gesture(LEFT, 0.1), LEFT)):
        forearm = hand.wrist - hand.elbow
        assert np.dot(g.origin - hand.wrist, forearm) > 0.0
        assert np.linalg.norm(g.origin - hand.wrist) == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("ee", "hand", "origin", "direction"),
    [
        ([1.1, -0.3, 1.0], "right", [1.06, -0.4, 1.08], [0.6, 0.0, 0.8]),
        ([1.1, 0.4, 1.0], "left", [0.88, 0.5, 0.84], [0.6, 0.0, 0.8]),
    ],
)
def test_active_hand_is_the_wrist_nearer_to_the_end_effector(ee, hand, origin, direction):
    g = interpret_skeleton(SkeletonGesture(left=LEFT, right=RIGHT), ee, PARAMS, calibration=ROBOT_FRAME)
    assert isinstance(g, InterpretedGesture)
    assert g.active_hand == hand
    np.testing.assert_allclose(g.origin, origin, atol=1e-15)
    np.testing.assert_allclose(g.direction, direction, atol=1e-15)


def test_one_hand_missing_uses_the_other():
    far_from_left = [1.0, -5.0, 1.0]
    g = interpret_skeleton(SkeletonGesture(left=LEFT, right=None), far_from_left, PARAMS, calibration=ROBOT_FRAME)
    assert g.active_hand == "left"
    g = interpret_skeleton(SkeletonGesture(left=None, right=RIGHT), [1.0, 5.0, 1.0], PARAMS, calibration=ROBOT_FRAME)
    assert g.active_hand == "right"


def test_both_hands_missing_is_an_error():
    with pytest.raises(GestureError, match="neither"):
        interpret_skeleton(SkeletonGesture(), [0.0, 0.0, 0.0], PARAMS, calibration=ROBOT_FRAME)


def test_tie_goes_to_the_right_hand_and_planar_ee_compares_x_y():
    mirrored_left = Hand(wrist=[1.0, 0.4, 1.0], elbow=[1.3, 0.4, 1.4])  # exact mirror of RIGHT
    g = interpret_skeleton(SkeletonGesture(left=mirrored_left, right=RIGHT), [1.0, 0.0, 1.0], calibration=ROBOT_FRAME)
    assert g.active_hand == "right"
    g = interpret_skeleton(SkeletonGesture(left=LEFT, right=RIGHT), [1.0, 0.45], PARAMS, calibration=ROBOT_FRAME)
    assert g.active_hand == "left"
    assert g.dim == 3


def test_skeleton_is_mapped_through_the_calibration_first():
    # sensor -> robot: 90 deg about z, then +2 m in x.
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    cal = Calibration(rz, np.array([2.0, 0.0, 0.0]))
    inv = lambda p: rz.T @ (np.asarray(p) - [2.0, 0.0, 0.0])  # noqa: E731
    sensor = SkeletonGesture(
        left=Hand(inv(LEFT.wrist), inv(LEFT.elbow)), right=Hand(inv(RIGHT.wrist), inv(RIGHT.elbow))
    )
    ee = [1.1, -0.3, 1.0]  # near the right wrist in the robot frame
    # in raw sensor coordinates the left wrist would be the nearer one
    assert np.linalg.norm(sensor.left.wrist - ee) < np.linalg.norm(sensor.right.wrist - ee)
    g = interpret_skeleton(sensor, ee, PARAMS, calibration=cal)
    assert g.active_hand == "right"
    np.testing.assert_allclose(g.origin, [1.06, -0.4, 1.08], atol=1e-12)
    np.testing.assert_allclose(g.direction, [0.6, 0.0, 0.8], atol=1e-12)


def test_an_uncalibrated_skeleton_goes_through_the_default_transform():
    # Coach 2 m in front of the robot, facing it; sensor frame: origin at the coach's mid-hip,
    # x to the coach's left, y up, z towards the robot. Right wrist 0.4 m forward, 0.2 m to
    # the coach's right, 0.1 m up; elbow 0.3 m behind it: the forearm points at the robot.
    wrist, elbow = [-0.2, 0.1, 0.4], [-0.2, 0.1, 0.1]
    # by hand: robot = (2 - z, -x, y) -> wrist (1.6, 0.2, 0.1), elbow (1.9, 0.2, 0.1)
    # eq. 18: d_R = unit(wrist - elbow) = (-1, 0, 0); eq. 20: o_R = wrist + 0.1 d_R
    g = interpret_skeleton(SkeletonGesture(right=Hand(wrist, elbow)), [1.6, 0.0, 0.0], PARAMS)
    np.testing.assert_allclose(g.direction, [-1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(g.origin, [1.5, 0.2, 0.1], atol=1e-15)
    # the left hand (coach's left: robot -y) pulls: eq. 19 d_L = unit(elbow - wrist), eq. 21
    left = Hand([0.3, 0.0, 0.5], [0.3, -0.3, 0.5])  # robot wrist (1.5, -0.3, 0), elbow (1.5, -0.3, -0.3)
    g = interpret_skeleton(SkeletonGesture(left=left, right=Hand(wrist, elbow)), [1.5, -0.4, 0.0], PARAMS)
    assert g.active_hand == "left"
    np.testing.assert_allclose(g.direction, [0.0, 0.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(g.origin, [1.5, -0.3, 0.2], atol=1e-15)  # wrist - 0.2 d_L
    np.testing.assert_allclose(default_calibration().apply([0.0, 0.0, 0.0]), [2.0, 0.0, 0.0])


def test_default_parameters_are_used():
    g = interpret_skeleton(SkeletonGesture(right=RIGHT), [1.0, 0.0, 1.0], calibration=ROBOT_FRAME)
    np.testing.assert_allclose(g.origin, RIGHT.wrist + GestureParameters().xi_push * g.direction)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Hand([0.0, 0.0, math.nan], [0.0, 0.0, 0.0]), "finite"),
        (lambda: Hand([0.0, 0.0], [0.0, 0.0, 0.0]), "shape"),
        (lambda: Hand("abc", [0.0, 0.0, 0.0]), "shape|numbers"),
        (lambda: Hand([[0.0, 0.0, 0.0]], [0.0, 0.0, 0.0]), "shape"),
        (lambda: push_gesture(Hand([1.0, 1.0, 1.0], [1.0, 1.0, 1.0]), 0.1), "zero length"),
        (lambda: pull_gesture(Hand([1.0, 1.0, 1.0], [1.0, 1.0, 1.0]), 0.1), "zero length"),
        (lambda: push_gesture(RIGHT, math.inf), "xi"),
        (lambda: push_gesture(RIGHT, -0.1), "xi"),
        (lambda: push_gesture(None, 0.1), "Hand"),
        (lambda: SkeletonGesture(left=[1, 2, 3]), "Hand"),
        (
            lambda: interpret_skeleton(SkeletonGesture(right=RIGHT), [0.0, math.inf, 0.0], calibration=ROBOT_FRAME),
            "finite",
        ),
        (lambda: interpret_skeleton("skeleton", [0.0, 0.0, 0.0]), "SkeletonGesture"),
        (lambda: point_gesture([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), "zero length"),
        (lambda: point_gesture([0.0, 0.0], [0.0, 1.0, 0.0]), "same length"),
        (lambda: point_gesture([0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]), "shape"),
        (lambda: point_gesture([0.0, math.nan], [0.0, 1.0]), "finite"),
    ],
)
def test_invalid_input_is_a_gesture_error(make, match):
    with pytest.raises(GestureError, match=match) as info:
        make()
    assert isinstance(info.value, ValueError)
    assert "\n" not in str(info.value)


def test_point_gesture_normalises_and_is_read_only():
    g = point_gesture([1.8, -0.6], [0.0, 3.0])
    assert isinstance(g, PointGesture) and g.dim == 2
    np.testing.assert_array_equal(g.direction, [0.0, 1.0])
    np.testing.assert_array_equal(g.origin, [1.8, -0.6])
    with pytest.raises(ValueError):
        g.origin[0] = 0.0


def test_to_task_space_drops_z_and_renormalises():
    g = to_task_space(point_gesture([1.0, 2.0, 3.0], [0.6, 0.0, 0.8]), 2)
    np.testing.assert_array_equal(g.origin, [1.0, 2.0])
    np.testing.assert_allclose(g.direction, [1.0, 0.0], atol=1e-15)
    g = to_task_space(point_gesture([1.0, 2.0, 3.0], [0.3, 0.4, 5.0]), 2)
    np.testing.assert_allclose(g.direction, [0.6, 0.8], atol=1e-15)


def test_to_task_space_keeps_the_active_hand_and_same_dimension():
    g = interpret_skeleton(SkeletonGesture(left=LEFT), [1.0, 0.5, 1.0], PARAMS, calibration=ROBOT_FRAME)
    planar = to_task_space(g, 2)
    assert isinstance(planar, InterpretedGesture) and planar.active_hand == "left"
    assert to_task_space(g, 3) is g
    g2 = point_gesture([1.8, 0.8], [0.0, 1.0])
    assert to_task_space(g2, 2) is g2


@pytest.mark.parametrize(
    ("gesture", "task_dim", "match"),
    [
        (point_gesture([1.0, 2.0, 3.0], [0.0, 0.0, -1.0]), 2, "x-y"),
        (point_gesture([1.0, 2.0], [0.0, 1.0]), 3, "cannot"),
        (point_gesture([1.0, 2.0, 3.0], [0.0, 0.0, 1.0]), 4, "task_dim"),
    ],
)
def test_to_task_space_errors(gesture, task_dim, match):
    with pytest.raises(GestureError, match=match):
        to_task_space(gesture, task_dim)


def test_the_default_transform_is_a_proper_rotation_at_the_stated_distance():
    from server.coaching.calibration import DEFAULT_COACH_DISTANCE, CalibrationError

    cal = default_calibration()
    assert DEFAULT_COACH_DISTANCE == 2.0
    np.testing.assert_allclose(cal.rotation @ cal.rotation.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(cal.rotation) == pytest.approx(1.0)
    # forward (sensor +z) is towards the robot (-x), up is up, the coach's left is the robot's right
    np.testing.assert_allclose(cal.rotation @ [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0])
    np.testing.assert_allclose(cal.rotation @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(cal.rotation @ [1.0, 0.0, 0.0], [0.0, -1.0, 0.0])
    np.testing.assert_allclose(default_calibration(1.5).translation, [1.5, 0.0, 0.0])
    for bad in (-1.0, math.nan, "2"):
        with pytest.raises(CalibrationError, match="distance"):
            default_calibration(bad)
