"""Robots narrowed to the joints that take part (with_active_joints): real Pinocchio
models of the Panda (two prismatic finger joints held) and Talos' arm."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from server.models.active_joints import ActiveJointsRobot, with_active_joints
from server.models.robots import RobotError, example_robot_data_dir, load_robot

PANDA_ARM = [f"panda_joint{i}" for i in range(1, 8)]


@pytest.fixture(scope="module")
def panda_full():
    path = os.path.join(example_robot_data_dir(), "panda_description/urdf/panda.urdf")
    return load_robot(f"urdf:{path}#panda_hand")


@pytest.fixture(scope="module")
def panda(panda_full):
    hold = panda_full.neutral()
    hold[7:] = 0.03
    return with_active_joints(panda_full, PANDA_ARM, hold)


def test_the_panda_has_two_prismatic_finger_joints_in_metres(panda_full, panda):
    assert panda_full.joint_kinds == ("revolute",) * 7 + ("prismatic",) * 2
    assert panda_full.joint_units == ("rad",) * 7 + ("m",) * 2
    assert panda.joint_kinds == ("revolute",) * 7 and panda.joint_units == ("rad",) * 7


def test_the_narrowed_robot_has_only_the_active_joints(panda_full, panda):
    assert isinstance(panda, ActiveJointsRobot)
    assert panda.n_joints == 7 and panda.joint_names == PANDA_ARM
    assert panda.parent_joint_names == panda_full.joint_names
    np.testing.assert_array_equal(panda.active_indices, np.arange(7))
    np.testing.assert_array_equal(panda.q_hold[7:], [0.03, 0.03])
    np.testing.assert_array_equal(panda.lower_limits, panda_full.lower_limits[:7])
    np.testing.assert_array_equal(panda.velocity_limits, panda_full.velocity_limits[:7])
    assert panda.ee_frame == "panda_hand" and panda.task_dim == 3
    assert panda.name == f"{panda_full.name}[{','.join(PANDA_ARM)}; held 0.03,0.03]"
    assert panda.reach == pytest.approx(panda_full.reach)


def test_kinematics_match_the_full_model_with_the_held_joints(panda_full, panda):
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(panda.lower_limits, panda.upper_limits)
        full = panda.expand(q)
        np.testing.assert_allclose(panda.ee_position(q), panda_full.ee_position(full), atol=1e-12)
        x, J = panda.kinematics(q)
        x_full, J_full = panda_full.kinematics(full)
        np.testing.assert_allclose(x, x_full, atol=1e-12)
        np.testing.assert_allclose(J, J_full[:, panda.active_indices], atol=1e-12)


def test_held_joints_change_the_kinematics_of_a_chain(panda_full):
    """Holding joint 4 of the arm elsewhere moves the hand: q_hold is really used."""
    names = [n for n in PANDA_ARM if n != "panda_joint4"]
    a = with_active_joints(panda_full, names, np.r_[np.zeros(3), -1.0, np.zeros(5)])
    b = with_active_joints(panda_full, names, np.r_[np.zeros(3), -2.0, np.zeros(5)])
    assert a.name != b.name
    q = np.zeros(6)
    assert np.linalg.norm(a.ee_position(q) - b.ee_position(q)) > 0.1
    np.testing.assert_allclose(a.ee_position(q), panda_full.ee_position(a.expand(q)), atol=1e-12)


def test_order_of_names_does_not_matter_and_narrowing_again_starts_from_the_parent(panda_full, panda):
    shuffled = with_active_joints(panda_full, PANDA_ARM[::-1], panda.q_hold)
    assert shuffled.joint_names == PANDA_ARM and shuffled.name == panda.name
    again = with_active_joints(panda, PANDA_ARM[:6])
    assert again.parent is panda_full and again.n_joints == 6
    np.testing.assert_array_equal(again.q_hold, panda.q_hold)


def test_talos_arm_without_its_wrist(panda_full):
    talos = load_robot("talos_left_arm")
    arm = with_active_joints(talos, [f"arm_left_{i}_joint" for i in range(1, 5)], talos.neutral())
    assert arm.n_joints == 4
    np.testing.assert_array_equal(arm.active_indices, [0, 1, 2, 3])
    q = np.array([-0.3, 0.5, 0.3, -1.5])
    np.testing.assert_allclose(arm.ee_position(q), talos.ee_position(arm.expand(q)), atol=1e-12)


def test_a_plain_robot_expands_and_restricts_as_the_identity(panda_full):
    q = panda_full.neutral()
    np.testing.assert_array_equal(panda_full.expand(q), q)
    np.testing.assert_array_equal(panda_full.restrict(q), q)
    np.testing.assert_array_equal(panda_full.active_indices, np.arange(9))
    assert panda_full.parent_joint_names == panda_full.joint_names
    with pytest.raises(RobotError, match="expects 9 joint positions"):
        panda_full.expand(np.zeros(7))


@pytest.mark.parametrize(
    "names, message",
    [
        ([], "name at least one active joint"),
        ("panda_joint1", "must be a list of joint names"),
        ([1, 2], "must be a list of joint names"),
        (["panda_joint1", "panda_joint1"], "named twice: panda_joint1"),
        (["panda_joint1", "elbow"], "has no joint 'elbow'; its joints: panda_joint1, "),
    ],
)
def test_bad_joint_names_are_refused(panda_full, names, message):
    with pytest.raises(RobotError, match=message) as info:
        with_active_joints(panda_full, names, panda_full.neutral())
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("hold", [np.zeros(7), np.full(9, np.nan), np.zeros((2, 9)), ["x"] * 9])
def test_a_bad_hold_is_refused(panda_full, hold):
    with pytest.raises(RobotError, match="joint positions|finite numbers"):
        with_active_joints(panda_full, PANDA_ARM, hold)


def test_a_hold_outside_the_limits_is_clipped_into_them(panda_full):
    hold = panda_full.neutral()
    hold[7:] = 0.5  # fingers open 0.04 m at most
    robot = with_active_joints(panda_full, PANDA_ARM, hold)
    np.testing.assert_array_equal(robot.q_hold[7:], [0.04, 0.04])


def test_load_robot_does_not_rebuild_a_narrowed_robot(panda):
    with pytest.raises(RobotError, match="narrowed to some of its joints"):
        load_robot(panda.name)


def test_wrong_shapes_are_refused(panda):
    with pytest.raises(RobotError, match="expects 7 joint positions"):
        panda.expand(np.zeros(9))
    with pytest.raises(RobotError, match="expects 9 joint positions"):
        panda.restrict(np.zeros(7))
    with pytest.raises(RobotError):
        panda.expand(3.0)


def test_geometry_is_reduced_with_the_model(panda):
    assert panda.visual_model.ngeoms > 0
    assert all(g.parentJoint < panda.model.njoints for g in panda.visual_model.geometryObjects)


finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(q=arrays(float, (7,), elements=finite), batch=st.integers(0, 3))
def test_expand_then_restrict_is_the_identity(panda, q, batch):
    q = np.broadcast_to(q, (batch, 7)) if batch else q
    full = panda.expand(q)
    assert full.shape == q.shape[:-1] + (9,)
    np.testing.assert_array_equal(panda.restrict(full), q)
    np.testing.assert_array_equal(full[..., 7:], np.broadcast_to(panda.q_hold[7:], full[..., 7:].shape))


@settings(max_examples=60, deadline=None)
@given(q=arrays(float, (9,), elements=finite), subset=st.sets(st.integers(0, 8), min_size=1))
def test_restrict_then_expand_keeps_the_active_joints_and_holds_the_others(panda_full, q, subset):
    names = [panda_full.joint_names[i] for i in sorted(subset)]
    robot = with_active_joints(panda_full, names, panda_full.neutral())
    back = robot.expand(robot.restrict(q))
    active = robot.active_indices
    np.testing.assert_array_equal(active, sorted(subset))
    np.testing.assert_array_equal(back[active], q[active])
    held = np.setdiff1d(np.arange(9), active)
    np.testing.assert_array_equal(back[held], robot.q_hold[held])
