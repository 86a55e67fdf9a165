"""The default movement of any arm (real Pinocchio models of a UR5 and a Panda from
example-robot-data): inside the limits, periodic, learned within 5 mm, and so is a recording of it."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from server.coaching.parameters import EngineParameters, LearningParameters
from server.coaching.session import CoachingLoop
from server.experiments.scenarios import demonstration_path
from server.models.default_movement import SPEED_TARGET, default_movement_plan, inner_limits
from server.models.demos import (
    DemonstrationError,
    default_demonstration,
    default_movement,
    demonstration_from_samples,
)
from server.models.active_joints import with_active_joints
from server.models.robots import example_robot_data_dir, load_robot

GLOBAL = EngineParameters(learning=LearningParameters(learner="global"))
PANDA_ARM = tuple(f"panda_joint{i}" for i in range(1, 8))


def ur5():
    return load_robot(f"urdf:{os.path.join(example_robot_data_dir(), 'ur_description/urdf/ur5_robot.urdf')}#tool0")


def panda_full():
    path = os.path.join(example_robot_data_dir(), "panda_description/urdf/panda.urdf")
    return load_robot(f"urdf:{path}#panda_hand")


def panda():
    """The Panda's seven arm joints; the two prismatic finger joints held half open."""
    full = panda_full()
    hold = full.neutral()
    hold[7:] = 0.02
    return with_active_joints(full, PANDA_ARM, hold)


def kinova():
    """A Jaco arm whose joints 1, 4 and 6 are URDF continuous joints."""
    path = os.path.join(example_robot_data_dir(), "kinova_description/robots/kinova.urdf")
    return load_robot(f"urdf:{path}#j2s6s200_end_effector")


@pytest.fixture(scope="module", params=["ur5", "panda", "kinova"])
def arm(request):
    robot = {"ur5": ur5, "panda": panda, "kinova": kinova}[request.param]()
    return robot, default_movement_plan(robot)


def _wrapped_velocity(demo):
    Q = demo.positions
    return (np.roll(Q, -1, axis=0) - np.roll(Q, 1, axis=0)) / (2.0 * demo.dt)


def test_every_sample_inside_the_limits_and_below_half_the_velocity_limits(arm):
    robot, plan = arm
    demo = plan.demonstration
    assert demo.periodic and demo.frequency_hz == plan.frequency_hz and 0 < demo.frequency_hz <= 0.5
    assert all(robot.within_limits(q) for q in demo.positions)
    lo, hi = inner_limits(robot, 0.05)
    assert np.all(demo.positions >= lo) and np.all(demo.positions <= hi)
    speed = np.abs(_wrapped_velocity(demo)) / robot.velocity_limits
    assert speed.max() < 0.5
    assert speed.max() <= SPEED_TARGET + 1e-9
    assert speed.max() == pytest.approx(plan.peak_speed_fraction, rel=1e-9)


def test_the_end_effector_draws_the_circle_around_the_posture(arm):
    robot, plan = arm
    path = robot.ee_path(plan.demonstration.positions)
    np.testing.assert_allclose(plan.centre, robot.ee_position(plan.posture), atol=1e-12)
    offset = path - plan.centre
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), plan.radius, atol=1e-6)
    normal = np.cross(plan.plane[0], plan.plane[1])
    np.testing.assert_allclose(offset @ normal, 0.0, atol=1e-6)
    np.testing.assert_allclose(path[0], plan.centre + plan.radius * plan.plane[0], atol=1e-6)
    # a circle of a tenth of the reach (clamped to 2-15 cm)
    assert plan.radius == pytest.approx(min(max(0.1 * robot.reach, 0.02), 0.15))


def test_the_joint_path_is_periodic_and_smooth(arm):
    _, plan = arm
    Q = plan.demonstration.positions
    steps = np.abs(np.diff(np.vstack([Q, Q[:1]]), axis=0)).max(axis=1)
    # the wrap from the last sample to the first is an ordinary step
    assert steps[-1] <= 1.2 * steps[:-1].max()
    second = np.diff(np.vstack([Q[-2:], Q, Q[:2]]), n=2, axis=0)
    assert np.abs(second[[0, 1, -2, -1]]).max() <= np.abs(second[2:-2]).max() + 1e-9


def _imitation_error(robot, demo, loop) -> float:
    learned = loop.path(360)
    return float(np.linalg.norm(learned - demonstration_path(robot, demo, loop.imitation, learned), axis=1).max())


def test_the_default_movement_is_learned_within_5_mm(arm):
    robot, plan = arm
    loop = CoachingLoop.from_demonstration(robot, plan.demonstration, GLOBAL)
    assert _imitation_error(robot, plan.demonstration, loop) < 0.005


def test_a_recording_of_the_default_movement_is_learned_within_5_mm(arm):
    """Taught by moving the robot along its default movement: 2.6 periods from a random phase,
    1 mrad of joint noise and a slow drift, the frequency extracted (not given)."""
    robot, plan = arm
    demo = plan.demonstration
    rng = np.random.default_rng(7)
    n = demo.n_samples
    start = int(rng.integers(n))
    index = (start + np.arange(int(2.6 * n))) % n
    time = np.arange(index.size) * demo.dt
    positions = demo.positions[index] + rng.normal(0.0, 1e-3, (index.size, robot.n_joints))
    positions += 0.003 * (time / time[-1])[:, None]  # 3 mrad of drift of the mean
    recording = demonstration_from_samples(time, positions, joint_names=robot.joint_names)
    loop = CoachingLoop.from_demonstration(robot, recording, GLOBAL)
    assert loop.imitation.omega / (2 * math.pi) == pytest.approx(demo.frequency_hz, rel=1e-3)
    assert _imitation_error(robot, recording, loop) < 0.005


def test_another_circle_from_another_posture_is_learned_within_5_mm():
    robot = panda()
    q = robot.neutral()
    q[[1, 3, 5]] = [-0.6, -2.2, 1.6]
    plan = default_movement_plan(robot, q)
    np.testing.assert_allclose(plan.posture, q)  # well conditioned and inside: taken as it is
    loop = CoachingLoop.from_demonstration(robot, plan.demonstration, GLOBAL)
    assert _imitation_error(robot, plan.demonstration, loop) < 0.005


def test_default_demonstration_of_any_arm_is_its_default_movement():
    robot = ur5()
    np.testing.assert_array_equal(default_demonstration(robot).positions, default_movement(robot).positions)
    # cached per robot and posture, and the caller gets its own arrays
    a, b = default_movement(robot), default_movement(robot)
    assert a.positions is not b.positions
    a.positions[0, 0] = 99.0
    assert default_movement(robot).positions[0, 0] != 99.0


def test_a_singular_posture_is_left_for_a_well_conditioned_one():
    robot = ur5()
    stretched = np.zeros(robot.n_joints)
    stretched[[1, 3]] = -math.pi / 2  # arm and wrist straight up: the position Jacobian loses rank
    sigma = np.linalg.svd(robot.kinematics(stretched)[1], compute_uv=False)[-1]
    assert sigma < 0.01
    plan = default_movement_plan(robot, stretched)
    assert np.linalg.svd(robot.kinematics(plan.posture)[1], compute_uv=False)[-1] >= 0.05 * robot.reach
    assert all(robot.within_limits(q) for q in plan.demonstration.positions)


def test_a_posture_at_a_limit_is_pulled_inside():
    robot = panda()
    plan = default_movement_plan(robot, robot.upper_limits.copy())
    lo, hi = inner_limits(robot, 0.1)
    assert np.all(plan.posture >= lo - 1e-12) and np.all(plan.posture <= hi + 1e-12)
    assert all(robot.within_limits(q) for q in plan.demonstration.positions)


@pytest.mark.parametrize("q", [np.full(7, np.nan), np.zeros(6), np.zeros((2, 7)), ["a"] * 7, [None] * 7])
def test_a_bad_posture_is_refused(q):
    with pytest.raises(DemonstrationError, match="7 finite joint positions"):
        default_movement(panda(), q)


def test_an_arm_too_slow_for_any_circle_gets_a_clear_error(tmp_path):
    path = tmp_path / "slow.urdf"
    path.write_text(
        '<robot name="slow"><link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="tip"/>'
        '<joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>'
        '<limit lower="-2" upper="2" velocity="0.0001" effort="1"/></joint>'
        '<joint name="j2" type="revolute"><parent link="b"/><child link="c"/><origin xyz="0.5 0 0"/>'
        '<axis xyz="0 1 0"/><limit lower="-2" upper="2" velocity="0.0001" effort="1"/></joint>'
        '<joint name="j3" type="revolute"><parent link="c"/><child link="d"/><origin xyz="0.5 0 0"/>'
        '<axis xyz="0 1 0"/><limit lower="-2" upper="2" velocity="0.0001" effort="1"/></joint>'
        '<joint name="f" type="fixed"><parent link="d"/><child link="tip"/><origin xyz="0.4 0 0"/></joint>'
        "</robot>"
    )
    with pytest.raises(DemonstrationError, match="no default movement fits .*too fast.*record or upload"):
        default_movement(load_robot(f"urdf:{path}#tip"))
