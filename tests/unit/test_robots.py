"""Robot models: real Pinocchio, hand-computed kinematics, finite differences."""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from server.models.active_joints import with_active_joints
from server.models.robots import ROBOT_NAMES, Robot, RobotError, example_robot_data_dir, load_robot

Q_TALOS = np.array([-0.3, 0.5, 0.3, -1.5, 0.3, 0.0, 0.0])

TWO_LINK_URDF = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="base"/>
  <link name="l1"/>
  <link name="l2"/>
  <link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.5"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" velocity="3" effort="10"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.4"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" velocity="4" effort="10"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="l2"/><child link="tip"/>
    <origin xyz="0 0 0.3"/>
  </joint>
</robot>
"""


@pytest.fixture(scope="module")
def planar() -> Robot:
    return load_robot("planar3")


@pytest.fixture(scope="module")
def talos() -> Robot:
    return load_robot("talos_left_arm")


@pytest.fixture()
def two_link(tmp_path):
    path = tmp_path / "two_link.urdf"
    path.write_text(TWO_LINK_URDF)
    return path


def fd_jacobian(robot: Robot, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    J = np.empty((robot.task_dim, robot.n_joints))
    for j in range(robot.n_joints):
        dq = np.zeros(robot.n_joints)
        dq[j] = eps
        J[:, j] = (robot.kinematics(q + dq)[0] - robot.kinematics(q - dq)[0]) / (2 * eps)
    return J


def test_names():
    assert ROBOT_NAMES == ("planar3", "talos_left_arm")


# ------------------------------------------------------------------------------- planar3


def test_planar_model(planar):
    assert planar.name == "planar3"
    assert planar.n_joints == 3 and planar.task_dim == 2
    assert planar.ee_frame == "ee"
    assert planar.model.frames[planar.ee_frame_id].name == "ee"
    np.testing.assert_allclose(planar.lower_limits, -np.pi)
    np.testing.assert_allclose(planar.upper_limits, np.pi)
    np.testing.assert_allclose(planar.velocity_limits, 10.0)
    assert len(planar.joint_names) == 3


@pytest.mark.parametrize(
    "q, x",
    [
        ((0, 0, 0), (3, 0)),
        ((math.pi / 2, 0, 0), (0, 3)),
        ((0, math.pi / 2, 0), (1, 2)),
        ((0, 0, -math.pi / 2), (2, -1)),
        ((math.pi / 2, -math.pi / 2, -math.pi / 2), (1, 0)),
    ],
)
def test_planar_forward_kinematics(planar, q, x):
    np.testing.assert_allclose(planar.ee_position(q), [x[0], x[1], 0.0], atol=1e-12)
    x_task, J = planar.kinematics(q)
    assert x_task.shape == (2,) and J.shape == (2, 3)
    np.testing.assert_allclose(x_task, x, atol=1e-12)


def test_planar_jacobian_hand_computed(planar):
    # At q = 0 the arm lies along x: dx/dq = 0, dy/dq_j = distance from joint j to the tip.
    _, J = planar.kinematics(np.zeros(3))
    np.testing.assert_allclose(J, [[0, 0, 0], [3, 2, 1]], atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_planar_jacobian_finite_differences(planar, seed):
    q = np.random.default_rng(seed).uniform(-2, 2, 3)
    np.testing.assert_allclose(planar.kinematics(q)[1], fd_jacobian(planar, q), atol=1e-8)


def test_planar_geometry(planar):
    visual, collision = planar.visual_model, planar.collision_model
    assert visual.ngeoms == 7 and collision.ngeoms == 7  # 3 links, 3 joint axes, the tip
    gdata = visual.createData()
    q = np.array([0.3, -0.4, 0.5])
    pin.forwardKinematics(planar.model, planar.data, q)
    pin.updateGeometryPlacements(planar.model, planar.data, visual, gdata)
    tip = visual.getGeometryId("ee_sphere")
    np.testing.assert_allclose(gdata.oMg[tip].translation, planar.ee_position(q), atol=1e-12)


def test_kinematics_returns_fresh_arrays(planar):
    x1, J1 = planar.kinematics([0, 0, 0])
    x2, J2 = planar.kinematics([1, 1, 1])
    np.testing.assert_allclose(x1, [3, 0], atol=1e-12)
    np.testing.assert_allclose(J1, [[0, 0, 0], [3, 2, 1]], atol=1e-12)
    assert not np.shares_memory(x1, x2) and not np.shares_memory(J1, J2)
    assert J2.flags.c_contiguous
    p1 = planar.ee_position([0, 0, 0])
    planar.ee_position([1, 1, 1])
    np.testing.assert_allclose(p1, [3, 0, 0], atol=1e-12)


def test_clamp_and_limits(planar):
    np.testing.assert_allclose(planar.clamp([4.0, -4.0, 1.0]), [np.pi, -np.pi, 1.0])
    assert planar.within_limits([0.0, 1.0, -1.0])
    assert not planar.within_limits([0.0, 3.2, 0.0])


def test_each_robot_has_its_own_data(planar):
    other = load_robot("planar3")
    assert other.data is not planar.data and other.model is not planar.model
    other.model.upperPositionLimit[:] = 0.0  # never leaks into a fresh robot
    np.testing.assert_allclose(load_robot("planar3").upper_limits, np.pi)


def test_ee_path(planar):
    Q = np.array([[0, 0, 0], [math.pi / 2, 0, 0]])
    np.testing.assert_allclose(planar.ee_path(Q), [[3, 0, 0], [0, 3, 0]], atol=1e-12)


@pytest.mark.parametrize("method", ["ee_position", "kinematics", "clamp"])
@pytest.mark.parametrize("q", [np.zeros(2), np.zeros(4), np.zeros((3, 1))])
def test_bad_joint_count(planar, method, q):
    with pytest.raises(RobotError, match="expects 3 joint positions"):
        getattr(planar, method)(q)


# -------------------------------------------------------------------------- talos_left_arm


def test_talos_reduced_to_the_seven_arm_joints(talos):
    assert talos.name == "talos_left_arm"
    assert talos.n_joints == 7 and talos.task_dim == 3
    assert talos.model.nq == 7 and talos.model.nv == 7
    assert talos.joint_names == [f"arm_left_{i}_joint" for i in range(1, 8)]
    urdf = os.path.join(example_robot_data_dir(), "talos_data/robots/talos_reduced.urdf")
    joints = {j.get("name"): j for j in ET.parse(urdf).getroot().findall("joint")}
    for i, name in enumerate(talos.joint_names):
        limit = joints[name].find("limit")
        assert talos.lower_limits[i] == pytest.approx(float(limit.get("lower")))
        assert talos.upper_limits[i] == pytest.approx(float(limit.get("upper")))
        assert talos.velocity_limits[i] == pytest.approx(float(limit.get("velocity")))


def test_talos_end_effector_past_the_wrist(talos):
    assert talos.ee_frame == "gripper_left_base_link"
    frame = talos.model.frames[talos.ee_frame_id]
    assert frame.parentJoint == 7  # rigidly attached past the last wrist joint
    x0 = talos.ee_position(Q_TALOS)
    for j in (5, 6):  # arm_left_6_joint, arm_left_7_joint: the wrist
        q = Q_TALOS.copy()
        q[j] += 0.2
        assert np.linalg.norm(talos.ee_position(q) - x0) > 5e-3
    _, J = talos.kinematics(Q_TALOS)
    assert np.linalg.norm(J[:, 5]) > 0.05 and np.linalg.norm(J[:, 6]) > 0.05
    assert np.linalg.matrix_rank(J) == 3


@pytest.mark.parametrize("seed", range(3))
def test_talos_jacobian_finite_differences(talos, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(talos.lower_limits, talos.upper_limits)
    x, J = talos.kinematics(q)
    assert x.shape == (3,) and J.shape == (3, 7)
    np.testing.assert_allclose(x, talos.ee_position(q), atol=1e-15)
    np.testing.assert_allclose(J, fd_jacobian(talos, q), atol=1e-8)


def test_talos_alternative_frame():
    robot = load_robot("talos_left_arm", ee_frame="wrist_left_ft_tool_link")
    assert robot.name == "talos_left_arm#wrist_left_ft_tool_link"
    again = load_robot(robot.name)
    assert again.ee_frame == "wrist_left_ft_tool_link"
    np.testing.assert_allclose(again.ee_position(Q_TALOS), robot.ee_position(Q_TALOS))


def test_talos_geometry(talos):
    visual, collision = talos.visual_model, talos.collision_model
    assert visual.ngeoms > 0 and collision.ngeoms > 0
    assert all(g.parentJoint <= 7 for g in visual.geometryObjects)
    gdata = visual.createData()
    pin.forwardKinematics(talos.model, talos.data, Q_TALOS)
    pin.updateGeometryPlacements(talos.model, talos.data, visual, gdata)
    assert all(np.all(np.isfinite(m.translation)) for m in gdata.oMg)


# ----------------------------------------------------------------------------- any URDF


def test_urdf_robot(two_link):
    robot = load_robot(f"urdf:{two_link}#tip")
    assert robot.name == f"urdf:{two_link}#tip"
    assert robot.n_joints == 2 and robot.task_dim == 3
    assert robot.joint_names == ["j1", "j2"]
    np.testing.assert_allclose(robot.lower_limits, [-2, -1.5])
    np.testing.assert_allclose(robot.velocity_limits, [3, 4])
    np.testing.assert_allclose(robot.ee_position([0, 0]), [0, 0, 1.2], atol=1e-12)
    # Rotating about y by +pi/2 turns z into x.
    np.testing.assert_allclose(robot.ee_position([math.pi / 2, 0]), [0.7, 0, 0.5], atol=1e-12)
    q = np.array([0.3, -0.7])
    np.testing.assert_allclose(robot.kinematics(q)[1], fd_jacobian(robot, q), atol=1e-8)
    # Same robot from its name, or from a label and keyword arguments.
    assert load_robot(robot.name).ee_frame == "tip"
    custom = load_robot("custom", urdf=str(two_link), ee_frame="tip")
    assert custom.name == robot.name
    assert custom.visual_model.ngeoms == 0  # no geometry in this file


def test_urdf_default_frame(two_link):
    robot = load_robot(f"urdf:{two_link}")
    assert robot.ee_frame == "tip"
    assert robot.name.endswith("#tip")


def test_unknown_robot_lists_known_names():
    with pytest.raises(RobotError, match="planar3, talos_left_arm") as info:
        load_robot("ur5")
    assert "\n" not in str(info.value)


def test_unknown_frame(two_link):
    with pytest.raises(RobotError, match="no frame 'nope'"):
        load_robot("planar3", ee_frame="nope")
    with pytest.raises(RobotError, match="no frame 'nope'"):
        load_robot("talos_left_arm#nope")
    with pytest.raises(RobotError, match="no frame 'nope'"):
        load_robot(f"urdf:{two_link}#nope")


def test_missing_urdf(tmp_path):
    with pytest.raises(RobotError, match="URDF file not found"):
        load_robot(f"urdf:{tmp_path / 'missing.urdf'}#tip")
    with pytest.raises(RobotError, match="URDF file not found"):
        load_robot("custom", urdf=str(tmp_path / "missing.urdf"))


def test_bad_urdf(tmp_path):
    path = tmp_path / "bad.urdf"
    path.write_text("this is not xml")
    with pytest.raises(RobotError, match="cannot parse URDF") as info:
        load_robot(f"urdf:{path}")
    assert "\n" not in str(info.value)


def test_built_in_name_with_urdf(two_link):
    with pytest.raises(RobotError, match="built in"):
        load_robot("planar3", urdf=str(two_link))


# --------------------------------------------------------------- joint kinds, units, reach

SLIDER_URDF = TWO_LINK_URDF.replace('<joint name="j2" type="revolute">', '<joint name="j2" type="prismatic">').replace(
    '<limit lower="-1.5" upper="1.5" velocity="4"', '<limit lower="-0.1" upper="0.25" velocity="0.5"'
)


def test_joint_kinds_and_units(planar, talos, tmp_path):
    assert planar.joint_kinds == ("revolute",) * 3 and planar.joint_units == ("rad",) * 3
    assert talos.joint_units == ("rad",) * 7
    path = tmp_path / "slider.urdf"
    path.write_text(SLIDER_URDF)
    slider = load_robot(f"urdf:{path}#tip")
    assert slider.joint_kinds == ("revolute", "prismatic") and slider.joint_units == ("rad", "m")
    # reach: 0.4 m link, 0.3 m tip, 0.25 m of the slider's travel (the first joint's offset excluded)
    assert slider.reach == pytest.approx(0.4 + 0.3 + 0.25)


def test_a_continuous_joint_becomes_a_revolute_one_limited_to_a_turn_either_way(tmp_path, two_link):
    path = tmp_path / "wheel.urdf"
    path.write_text(TWO_LINK_URDF.replace('<joint name="j2" type="revolute">', '<joint name="j2" type="continuous">'))
    wheel, plain = load_robot(f"urdf:{path}#tip"), load_robot(f"urdf:{two_link}#tip")
    assert wheel.n_joints == 2 and wheel.model.nq == 2
    assert wheel.joint_kinds == ("revolute", "continuous") and wheel.joint_units == ("rad", "rad")
    np.testing.assert_allclose(wheel.lower_limits, [-2.0, -2 * np.pi])
    np.testing.assert_allclose(wheel.upper_limits, [2.0, 2 * np.pi])
    np.testing.assert_allclose(wheel.velocity_limits, [3.0, 4.0])
    assert [f.name for f in wheel.model.frames] == [f.name for f in plain.model.frames]
    for q in ([0.3, -0.7], [-1.2, 1.4]):  # same kinematics as the revolute version
        np.testing.assert_allclose(wheel.ee_position(q), plain.ee_position(q), atol=1e-12)
        np.testing.assert_allclose(wheel.kinematics(q)[1], plain.kinematics(q)[1], atol=1e-12)


def test_kinova_arms_continuous_joints():
    path = os.path.join(example_robot_data_dir(), "kinova_description/robots/kinova.urdf")
    robot = load_robot(f"urdf:{path}#j2s6s200_end_effector")
    assert robot.joint_kinds == ("continuous", "revolute", "revolute", "continuous", "revolute", "continuous")
    narrowed = with_active_joints(robot, robot.joint_names[:4], robot.neutral())
    assert narrowed.joint_kinds == ("continuous", "revolute", "revolute", "continuous")
    assert robot.visual_model.ngeoms > 0  # the URDF's geometry fits the converted model


def _arms():
    robots = example_robot_data_dir()
    return [
        load_robot("planar3"),
        load_robot("talos_left_arm"),
        load_robot(f"urdf:{os.path.join(robots, 'ur_description/urdf/ur5_robot.urdf')}#tool0"),
        load_robot(f"urdf:{os.path.join(robots, 'panda_description/urdf/panda.urdf')}#panda_hand"),
    ]


def test_reach_bounds_the_end_effectors_distance_from_the_first_joint():
    rng = np.random.default_rng(11)
    for robot in _arms():
        first = next(j for j in range(1, robot.model.njoints) if robot.model.parents[j] == 0)
        farthest = 0.0
        for _ in range(300):
            q = rng.uniform(robot.lower_limits, robot.upper_limits)
            pin.forwardKinematics(robot.model, robot.data, q)
            origin = robot.data.oMi[first].translation
            farthest = max(farthest, float(np.linalg.norm(robot.ee_position(q) - origin)))
        assert farthest <= robot.reach + 1e-9
        assert farthest > 0.6 * robot.reach  # a bound, not a wild one
    assert load_robot("planar3").reach == pytest.approx(3.0)
