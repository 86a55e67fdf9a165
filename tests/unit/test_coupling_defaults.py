"""Coupling defaults per robot: the paper's for its two robots, scaled from the reach for others."""

from __future__ import annotations

import math
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.coaching.parameters import (
    COUPLING_RANGES,
    PAPER_COUPLING,
    PAPER_REACH,
    coupling_defaults,
    paper_coupling,
)
from server.models.robots import example_robot_data_dir, load_robot


@pytest.mark.parametrize(
    "name",
    [
        "planar3",
        "talos_left_arm",
        "talos_left_arm#wrist_left_ft_tool_link",
        "talos_left_arm[arm_left_1_joint,arm_left_2_joint; held 0]",
    ],
)
def test_the_paper_robots_keep_the_papers_values(name):
    base = name.partition("#")[0].partition("[")[0]
    assert coupling_defaults(name) == PAPER_COUPLING[base]
    assert coupling_defaults(name, reach=5.0) == PAPER_COUPLING[base]
    assert paper_coupling(name) == PAPER_COUPLING[base]


def test_the_paper_reach_is_the_models():
    for name, reach in PAPER_REACH.items():
        assert load_robot(name).reach == pytest.approx(reach, abs=1e-4)


def test_at_the_paper_robots_reach_any_robot_gets_their_values():
    for name, reach in PAPER_REACH.items():
        got, want = coupling_defaults("urdf:/x.urdf#tip", reach), PAPER_COUPLING[name]
        for field in ("gamma", "eta", "r_m", "beta"):
            assert getattr(got, field) == pytest.approx(getattr(want, field), rel=1e-12)


def test_ur5_and_panda_lie_between_the_paper_robots():
    robots = example_robot_data_dir()
    for path, frame in (
        ("ur_description/urdf/ur5_robot.urdf", "tool0"),
        ("panda_description/urdf/panda.urdf", "panda_hand"),
    ):
        robot = load_robot(f"urdf:{os.path.join(robots, path)}#{frame}")
        assert PAPER_REACH["talos_left_arm"] < robot.reach < PAPER_REACH["planar3"]
        c = coupling_defaults(robot.name, robot.reach)
        assert 10.0 < c.gamma < 100.0 and 10.0 < c.eta < 20.0 and 0.15 < c.r_m < 0.35


def test_beyond_the_paper_robots_the_field_scales_with_the_robot():
    small = coupling_defaults("urdf:/a.urdf#tip", PAPER_REACH["talos_left_arm"] / 2)
    humanoid = PAPER_COUPLING["talos_left_arm"]
    assert small.r_m == pytest.approx(humanoid.r_m / 2)
    assert small.gamma == pytest.approx(humanoid.gamma / 2)
    assert small.eta == pytest.approx(humanoid.eta * 2)
    assert small.beta == humanoid.beta
    big = coupling_defaults("urdf:/a.urdf#tip", 2 * PAPER_REACH["planar3"])
    assert big.r_m == pytest.approx(0.7) and big.gamma == pytest.approx(200.0) and big.eta == pytest.approx(10.0)


@pytest.mark.parametrize("reach", [None, 0.0, -1.0, math.nan, math.inf])
def test_no_usable_reach_gives_the_humanoid_arms_values(reach):
    assert coupling_defaults("urdf:/a.urdf#tip", reach) == PAPER_COUPLING["talos_left_arm"]


@settings(max_examples=100, deadline=None)
@given(reach=st.floats(1e-4, 1e4))
def test_any_reach_gives_accepted_finite_monotone_values(reach):
    c = coupling_defaults("urdf:/a.urdf#tip", reach)
    for field, (lo, hi) in COUPLING_RANGES.items():
        value = getattr(c, field)
        assert math.isfinite(value) and lo <= value <= hi
    bigger = coupling_defaults("urdf:/a.urdf#tip", reach * 1.1)
    assert bigger.r_m >= c.r_m and bigger.gamma >= c.gamma  # a bigger robot, a bigger field
