"""``dmp-coach sim --ros2`` as a ros2_control arm, driven by ``dmp-coach ros2``, coached by the
real service: separate processes on loopback, the arm's ROS 2 side read by the test with
zenoh-python and rosbags only (``tests/support/ros2_robot.py``)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from server.stack.commands import build_plan, ros2_namespace
from tests.support import ros2_robot
from tests.support.ros2_robot import FLOAT64_MULTI_ARRAY, JOINT_STATE, STRING, TYPESTORE, data_key
from tests.support.stack import Stack, commanding_session, free_port, get_json, wait_until

pytestmark = pytest.mark.integration


class Tap:
    """Every sample of one ROS 2 topic, decoded by rosbags."""

    def __init__(self, session, key: str, msg_type: str):
        self.msgs: list = []
        self.atts: list = []
        self._lock = threading.Lock()
        self._msg_type = msg_type
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        msg = TYPESTORE.deserialize_cdr(sample.payload.to_bytes(), self._msg_type)
        with self._lock:
            self.msgs.append(msg)
            self.atts.append(None if sample.attachment is None else sample.attachment.to_bytes())

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    ros_ep = f"tcp/127.0.0.1:{free_port()}"
    ros_router = ros2_robot.router(ros_ep)
    ros = ros2_robot.client(ros_ep)
    states = Tap(ros, data_key(0, "p/joint_states", JOINT_STATE), JOINT_STATE)
    commands = Tap(ros, data_key(0, "p/forward_position_controller/commands", FLOAT64_MULTI_ARRAY), FLOAT64_MULTI_ARRAY)
    try:
        with Stack(tmp_path_factory.mktemp("ros2sim")) as st:
            sim = st._spawn(
                "sim-p",
                ["sim", "--ros2", "--robot", "planar3", "--id", "p", "--ros-connect", ros_ep, "--namespace", "/p"],
            )
            wait_until(
                lambda: st._check_alive(sim) and len(states.msgs) > 10,
                120,
                0.1,
                message="the simulated arm's joint states",
            )
            # a generous state timeout: a loaded test machine stalls the arm for longer than 0.25 s
            driver = st._spawn(
                "ros2-p",
                [
                    "ros2",
                    "--robot-id",
                    "p",
                    "--ros-connect",
                    ros_ep,
                    "--namespace",
                    "/p",
                    "--state-timeout",
                    "2",
                    "--connect",
                    st.zenoh_endpoint,
                    "--data-dir",
                    str(st.data_dir),
                ],
            )
            wait_until(
                lambda: st._check_alive(driver) and st.robot_alive("p"),
                120,
                0.1,
                message="the driven robot on the coach fabric",
            )
            yield st, ros, states, commands
    finally:
        states.close()
        commands.close()
        ros.close()
        ros_router.close()


def test_the_simulated_arm_is_a_ros2_control_arm(world):
    st, ros, states, _ = world
    msg = states.msgs[-1]
    assert list(msg.name) == ["joint1", "joint2", "joint3"] and len(msg.position) == 3
    assert all(a is not None and len(a) == 33 for a in states.atts[-10:])
    # its robot_description is transient local: a late subscriber still gets it
    import zenoh.ext

    got = []
    sub = zenoh.ext.declare_advanced_subscriber(
        ros,
        data_key(0, "p/robot_description", STRING),
        lambda s: got.append(s.payload.to_bytes()),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
    )
    try:
        wait_until(lambda: got, 20, message="the robot_description from the cache")
    finally:
        sub.undeclare()
    assert "<robot" in TYPESTORE.deserialize_cdr(got[0], STRING).data
    # both nodes are in the ROS graph (what `ros2 node list` reads)
    nodes = {
        str(r.ok.key_expr).split("/")[8]
        for r in ros.liveliness().get("@ros2_lv/0/**", timeout=2.0)
        if r.ok is not None and str(r.ok.key_expr).split("/")[5] == "NN"
    }
    assert {"dmp_coach_sim_p", "dmp_coach_p"} <= nodes


def test_a_session_commands_the_simulated_ros2_arm(world):
    st, _, states, commands = world
    robot = next(r for r in get_json(f"{st.api_url}/api/robots") if r["robot_id"] == "p")
    assert robot["model"].startswith("urdf:") and robot["link"]["namespace"] == "/p"
    sid, _, c = commanding_session(st, "p")
    try:
        n = len(commands.msgs)
        wait_until(lambda: len(commands.msgs) > n + 200, 30, message="commands on the ROS 2 topic")
        cmd = np.array(commands.msgs[-1].data)
        assert cmd.shape == (3,) and np.all(np.isfinite(cmd))
        # the arm follows: its joint states come near the last command (a 20 ms time constant)
        wait_until(
            lambda: np.abs(np.array(states.msgs[-1].position) - np.array(commands.msgs[-1].data)).max() < 0.05,
            30,
            message="the arm to follow its commands",
        )
    finally:
        c.delete(f"/api/sessions/{sid}")
        c.close()


def test_up_ros2_plans_a_router_an_arm_and_a_driver_per_robot(tmp_path):
    plan = build_plan(
        data_dir=tmp_path,
        api_port=1,
        zenoh_port=2,
        robots=["planar3", "arm-2"],
        meshcat=False,
        meshcat_port=3,
        models={"arm-2": "planar3"},
        ros2_port=7448,
    )
    names = [c.name for c in plan]
    assert names == [
        "router",
        "service",
        "ros2 router",
        "sim planar3",
        "ros2 planar3",
        "sim arm-2",
        "ros2 arm-2",
        "api",
    ]
    sim = next(c for c in plan if c.name == "sim arm-2").argv
    assert "--ros2" in sim and sim[sim.index("--namespace") + 1] == "/arm_2" == ros2_namespace("arm-2")
    drv = next(c for c in plan if c.name == "ros2 arm-2").argv
    assert drv[drv.index("--ros-connect") + 1] == "tcp/127.0.0.1:7448"
