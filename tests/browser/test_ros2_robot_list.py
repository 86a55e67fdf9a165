"""The dashboard's Live robots tell a ROS 2 robot from a simulated one and show its link (issue
19, item 4), in Chromium.

Stack: router, service, API, a simulated planar3 ``r1``, and a ROS 2 arm written independently
of the project (``tests/support/ros2_robot.py``: zenoh-python and rosbags) on a ROS 2 router of
its own, joined by ``dmp-coach ros2`` as ``arm1``.
"""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import VIEWPORT, ConsoleLog
from tests.support import ros2_robot
from tests.support.ros2_robot import ARM3_JOINTS, ARM3_PUBLISHED, ARM3_Q0, ARM3_URDF, JOINT_STATE, Ros2Arm
from tests.support.stack import Stack, free_port, get_json, wait_until

RID = "arm1"


@pytest.fixture(scope="module")
def stack(tmp_path_factory, dashboard_dist):
    ros_ep = f"tcp/127.0.0.1:{free_port()}"
    ros_router = ros2_robot.router(ros_ep)
    arm = Ros2Arm(ros_ep, ARM3_PUBLISHED, ARM3_Q0, namespace=f"/{RID}", controller_joints=ARM3_JOINTS, urdf=ARM3_URDF)
    try:
        with Stack(tmp_path_factory.mktemp("ros2-list")) as st:
            st.start_sim("planar3", "r1")
            proc = st._spawn(
                f"ros2-{RID}",
                [
                    "ros2",
                    "--robot-id",
                    RID,
                    "--ros-connect",
                    ros_ep,
                    "--connect",
                    st.zenoh_endpoint,
                    "--data-dir",
                    str(st.data_dir),
                    "--namespace",
                    f"/{RID}",
                    "--state-timeout",
                    "2",
                ],
            )
            wait_until(
                lambda: (
                    st._check_alive(proc)
                    and any(r["robot_id"] == RID and r.get("link") for r in get_json(f"{st.api_url}/api/robots"))
                ),
                120,
                0.2,
                message="the API to list the ROS 2 arm with its link",
            )
            yield st, arm
    finally:
        arm.close()
        ros_router.close()


def test_live_robots_show_a_ros2_robot_s_link_and_its_drops(browser, stack):
    st, arm = stack
    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        page = ctx.new_page()
        console = ConsoleLog(page)
        page.set_default_timeout(60_000)
        page.goto(f"{st.api_url}/")
        link = page.get_by_test_id(f"robot-link-{RID}")
        expect(link).to_contain_text(f"ROS 2 /{RID}", timeout=60_000)
        expect(link).to_contain_text(" Hz, last state ")
        assert "joint_states" in link.get_attribute("title")
        # a simulated robot has no link line
        expect(page.get_by_test_id("robot-r1")).to_be_visible()
        expect(page.get_by_test_id("robot-link-r1")).to_have_count(0)
        # a malformed message is dropped, counted by cause, and shown at the next listing
        arm.put_raw("joint_states", JOINT_STATE, b"\x00\x01\x00\x00\xff\xff\xff\x7f")
        expect(link).to_contain_text("dropped 1 cdr", timeout=60_000)
        assert console.errors() == []
    finally:
        ctx.close()
