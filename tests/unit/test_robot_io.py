"""What every robot process announces of its joints (``--joints`` of ``sim`` and ``ros2``)."""

from __future__ import annotations

import pytest

from server.models.robots import example_robot_data_dir, load_robot
from server.ros2.driver import robot_info
from server.wire.robot_io import active_joints, parse_joint_names

PANDA = f"urdf:{example_robot_data_dir()}/panda_description/urdf/panda.urdf#panda_hand"


def test_joint_names_are_parsed_from_commas_or_spaces():
    assert parse_joint_names("a, b c") == ["a", "b", "c"]
    assert parse_joint_names(None) is None and parse_joint_names(" , ") is None


def test_the_announced_joints_are_in_the_model_order_and_the_ros2_info_carries_them():
    panda = load_robot(PANDA)
    arm = [f"panda_joint{i}" for i in range(7, 0, -1)]  # any order in, the model's out
    announced = active_joints(panda, arm)
    assert announced == [f"panda_joint{i}" for i in range(1, 8)]
    info = robot_info(panda, "panda", None, announced)
    assert info.active_joints == announced and info.n_joints == 9
    assert robot_info(panda, "panda").active_joints is None  # all joints take part


def test_a_joint_the_model_lacks_is_a_clear_error():
    with pytest.raises(ValueError, match=r"has no joint 'wrist_9'.*its joints: panda_joint1"):
        active_joints(load_robot(PANDA), ["panda_joint1", "wrist_9"])
