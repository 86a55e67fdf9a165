"""The ROS 2 driver against a ROS 2 arm written independently of our code (``tests/support/
ros2_robot.py``: zenoh-python and rosbags only), on real zenoh routers on loopback.

Two set-ups:

- ``link``: the driver in this process (``Ros2Driver.run`` in a thread) between the arm's ROS 2
  router and an open coach router, with this test acting as the coaching service (a service
  instance token, commands put with the publisher's source info, info queries): the bad-input
  cases, silence and return, the command rate;
- ``stack``: ``dmp-coach ros2`` as a process beside the real router, service and API
  (``tests/support/stack.py``), the model from the arm's transient-local robot_description
  (a first one that is not a URDF is dropped): a REST session coaches the arm end to end.
"""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import pytest

from server.wire import keys
from server.wire.fabric import open_router, open_session, source_info_of
from server.wire.protocol import RobotInfo
from tests.support import ros2_robot
from tests.support.ros2_robot import (
    ARM3_JOINTS as MODEL_JOINTS,
    ARM3_PUBLISHED as PUBLISHED,
    ARM3_Q0 as Q0,
    ARM3_URDF as URDF,
    JOINT_STATE,
    Ros2Arm,
    attachment,
    joint_state_bytes,
)
from tests.support.stack import Stack, commanding_session, free_port, get_json, wait_until

pytestmark = pytest.mark.integration

LOWER, UPPER = np.array([-2.5, -2.0, -2.0]), np.array([2.5, 2.0, 2.0])


def model_order(measured: dict) -> list[float]:
    return [measured[j] for j in MODEL_JOINTS]


# ---------------------------------------------------------------------------------------------
# The driver in this process, the test as the coaching service
# ---------------------------------------------------------------------------------------------


class Link:
    """ROS 2 router + arm, coach router, the driver in a thread, the test's service session."""

    def __init__(self, tmp_path):
        from server.models.robots import load_robot
        from server.rmw_zenoh.node import Ros2Node
        from server.ros2.driver import Ros2Driver

        self.ros_ep, self.coach_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
        self.ros_router = ros2_robot.router(self.ros_ep)
        self.coach_router = open_router(self.coach_ep)
        self.arm = Ros2Arm(self.ros_ep, PUBLISHED, Q0, namespace="/arm", controller_joints=MODEL_JOINTS)
        path = tmp_path / "arm3.urdf"
        path.write_text(URDF)
        robot = load_robot(f"urdf:{path}")
        self.ros_session = open_session(self.ros_ep)
        self.node = Ros2Node(self.ros_session, "dmp_coach_test", namespace="/arm")
        self.coach = open_session(self.coach_ep)
        self.service = open_session(self.coach_ep)
        self.token = self.service.liveliness().declare_token(
            keys.alive_service_instance("test", str(self.service.zid()))
        )
        self.driver = Ros2Driver(robot, "arm", self.coach, self.node, namespace="/arm", description=str(path))
        self.thread = threading.Thread(target=self.driver.run, daemon=True)
        self.thread.start()
        self.pub = self.service.declare_publisher(keys.robot_command("arm"))
        self.source = source_info_of(self.pub)
        self.seq = 0

    def alive(self) -> bool:
        return any(r.ok is not None for r in self.service.liveliness().get(keys.alive_robot("arm"), timeout=1.0))

    def info(self) -> RobotInfo:
        for reply in self.service.get(keys.robot_info("arm"), timeout=2.0):
            if reply.ok is not None:
                return RobotInfo.model_validate_json(reply.ok.payload.to_bytes())
        raise AssertionError("no info reply")

    def command(self, q, raw: bytes | None = None) -> None:
        self.seq += 1
        payload = (
            raw
            if raw is not None
            else json.dumps({"v": 1, "seq": self.seq, "t": 0.0, "q": list(q), "qd": [0.0] * len(q)})
        )
        self.pub.put(payload, source_info=self.source)

    def dropped(self, cause: str) -> int:
        return self.info().link.dropped.get(cause, 0)

    def close(self) -> None:
        self.driver.stop()
        self.thread.join(timeout=10)
        self.arm.close()
        self.node.close()
        for s in (self.service, self.coach, self.ros_session):
            s.close()
        self.coach_router.close()
        self.ros_router.close()


@pytest.fixture(scope="module")
def link(tmp_path_factory):
    lk = Link(tmp_path_factory.mktemp("ros2link"))
    try:
        wait_until(lk.alive, 30, message="the driven robot on the coach fabric")
        lk.info()  # the service's info query: from now on commands are forwarded
        yield lk
    finally:
        lk.close()


def _commanded(link, q, timeout=20.0) -> list:
    """Put commands ``q`` until the arm has received one equal to it; returns it."""

    def arrived():
        if not link.driver.armed:  # back after a stall of the loaded machine: the service asks again
            link.info()
        link.command(q)
        last = link.arm.last_command()
        return last if last is not None and np.allclose(last[1], q, atol=1e-12) else None

    return wait_until(arrived, timeout, 0.01, message=f"command {q} at the arm")


def test_info_and_the_link(link):
    info = link.info()
    assert info.joint_names == MODEL_JOINTS and info.n_joints == 3
    np.testing.assert_allclose(info.lower, LOWER)
    np.testing.assert_allclose(info.velocity_limit, [3.0, 3.0, 3.0])
    assert info.link.kind == "ros2" and info.link.namespace == "/arm"
    assert info.link.joint_states == "/arm/joint_states"
    assert info.link.commands == "/arm/forward_position_controller/commands"
    wait_until(lambda: link.info().link.state_rate_hz, 10, message="a state rate")
    assert link.info().link.states > 0


def test_states_in_model_order_and_commands_in_model_order(link):
    """Names matched in any order, the extra joint ignored; a command goes out in the model's
    order, decoded by rosbags at the arm, clamped to the URDF's limits."""
    import zenoh

    sub = link.service.declare_subscriber(keys.robot_state("arm"), zenoh.handlers.RingChannel(1))
    try:
        target = [0.3, -0.2, 0.25]
        at, data, att = _commanded(link, target)
        assert att is not None and len(att) == 33 and att[16] == 16  # rmw_zenoh's attachment
        state = wait_until(lambda: (s := sub.try_recv()) and json.loads(s.payload.to_bytes()), 10, message="a state")
        measured = link.arm.measured()
        assert measured["finger"] == pytest.approx(0.01)  # not commanded

        # states measured before the arm took the command may still be on their way (a loaded
        # machine): the arm's state in the model's order comes to equal the target
        def at_target():
            s = sub.try_recv()
            return s is not None and np.allclose(json.loads(s.payload.to_bytes())["q"], target, atol=1e-9)

        wait_until(at_target, 10, message=f"a state at {target} in the model's order")
        assert len(state["x"]) == 3

        def clamped():
            link.command([9.0, -9.0, 0.0])  # beyond the limits
            return np.allclose(link.arm.last_command()[1], [2.5, -2.0, 0.0])

        wait_until(clamped, 10, 0.01, message="the clamped command")
    finally:
        sub.undeclare()


BAD_STATES = {
    "cdr": lambda arm: arm.put_raw("joint_states", JOINT_STATE, b"\x00\x01\x00\x00\xff\xff\xff\x7f"),
    "type_hash": lambda arm: arm.put_raw(
        "joint_states", JOINT_STATE, joint_state_bytes(PUBLISHED, Q0), type_hash="RIHS01_" + "0" * 64
    ),
    "non_finite": lambda arm: arm.put_raw(
        "joint_states", JOINT_STATE, joint_state_bytes(PUBLISHED, [math.nan, 0.0, 0.1, math.inf])
    ),
    "length": lambda arm: arm.put_raw("joint_states", JOINT_STATE, joint_state_bytes(PUBLISHED, Q0[:3])),
    "missing_joint": lambda arm: arm.put_raw(
        "joint_states", JOINT_STATE, joint_state_bytes(["wrist", "shoulder"], [0.0, 0.0])
    ),
    "attachment": lambda arm: (
        arm.put_raw("joint_states", JOINT_STATE, joint_state_bytes(PUBLISHED, Q0), att=None),
        arm.put_raw("joint_states", JOINT_STATE, joint_state_bytes(PUBLISHED, Q0), att=b"\x01\x02\x03"),
    ),
    # a gripper's broadcaster on the same topic: another GID, other joints
    "other_publisher": lambda arm: arm.put_raw(
        "joint_states",
        JOINT_STATE,
        joint_state_bytes(["finger_left", "finger_right"], [0.0, 0.0]),
        att=attachment(1, b"\x07" * 16),
    ),
}


@pytest.mark.parametrize("cause", sorted(BAD_STATES))
def test_a_bad_joint_state_is_counted_by_cause_and_never_commands(link, cause):
    before = link.dropped(cause)
    commands_before = len(link.arm.commands)
    BAD_STATES[cause](link.arm)
    wait_until(lambda: link.dropped(cause) > before, 10, message=f"a drop counted as {cause}")
    # the driver goes on: the arm's good states still come in and commands still go out
    target = [0.1 * (len(link.arm.commands) % 5), 0.2, -0.1]
    _commanded(link, target)
    assert len(link.arm.commands) > commands_before
    assert link.arm.command_errors == 0
    for _, data, _ in link.arm.commands:
        assert len(data) == 3 and np.all(np.isfinite(data))
        assert np.all(np.asarray(data) >= LOWER) and np.all(np.asarray(data) <= UPPER)


@pytest.mark.parametrize(
    "payload",
    [
        b"{",
        b'{"v": 1, "seq": 1, "t": 0, "q": [NaN, 0, 0], "qd": [0, 0, 0]}',
        b'{"v": 1, "seq": 1, "t": 0, "q": [0, 0], "qd": [0, 0]}',
    ],
)
def test_a_bad_service_command_is_counted_and_not_forwarded(link, payload):
    before = link.dropped("command")
    n = len(link.arm.commands)
    link.command(None, raw=payload)
    wait_until(lambda: link.dropped("command") > before, 10, message="the refused command counted")
    assert all(np.all(np.isfinite(c[1])) and len(c[1]) == 3 for c in link.arm.commands[n:])


def test_silence_stops_commanding_until_a_service_asked_again(link):
    """Silent ROS 2 side: the token goes, commands are held; back: the token returns, and
    commands are forwarded only after the service's info query (its reset comes next; the
    stack test below checks that it equals the measured state)."""
    import time

    _commanded(link, [0.2, 0.3, -0.3])
    link.arm.pause()
    wait_until(lambda: not link.alive(), 10, message="the robot off the fabric")
    held = link.driver.held
    for _ in range(20):  # the service does not know yet: its commands are held, never forwarded
        link.command([1.0, 1.0, 1.0])
    assert link.info().link.state_age_s > link.driver.state_timeout
    resumed = time.monotonic()
    link.arm.resume()
    wait_until(link.alive, 10, message="the robot back on the fabric")
    link.command([1.0, 1.0, 1.0])  # before the service asked for the info again: held
    wait_until(lambda: link.driver.held > held + 20, 10, message="the held commands")
    link.info()  # the service's query after the token came back
    _commanded(link, [0.5, 0.5, 0.5])
    later = link.arm.commands_since(resumed)
    assert later and later[0][1] == [0.5, 0.5, 0.5], "the first command after the silence"
    assert all(not np.allclose(c[1], [1.0, 1.0, 1.0]) for c in link.arm.commands)


def test_commands_go_out_at_the_state_rate(link):
    """A service faster than the arm: at most one command per joint state (plus the credit)."""
    states0, sent0 = link.driver.stats.states, link.driver.stats.commands_sent
    for k in range(3000):
        link.command([0.001 * (k % 100), 0.0, 0.0])
    wait_until(lambda: link.driver.stats.states > states0 + 10, 10, message="states")
    sent = link.driver.stats.commands_sent - sent0
    states = link.driver.stats.states - states0
    assert 0 < sent <= states + 2


# ---------------------------------------------------------------------------------------------
# dmp-coach ros2 in the real stack
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    base = tmp_path_factory.mktemp("ros2stack")
    ros_ep = f"tcp/127.0.0.1:{free_port()}"
    ros_router = ros2_robot.router(ros_ep)
    arm = Ros2Arm(
        ros_ep,
        PUBLISHED,
        Q0,
        namespace="/arm1",
        controller_joints=MODEL_JOINTS,
        urdf="<sdf version='1.9'><model name='not_a_urdf'/></sdf>",
    )
    try:
        with Stack(base) as st:
            proc = st._spawn(
                "ros2-arm1",
                [
                    "ros2",
                    "--robot-id",
                    "arm1",
                    "--ros-connect",
                    ros_ep,
                    "--connect",
                    st.zenoh_endpoint,
                    "--data-dir",
                    str(st.data_dir),
                    "--namespace",
                    "/arm1",
                    "--state-timeout",
                    "2",
                ],
            )
            wait_until(
                lambda: st._check_alive(proc) and "dropped a message (description)" in proc.tail(200),
                120,
                0.1,
                message="the driver to refuse the description that is not a URDF",
            )
            arm.publish_description(URDF)
            wait_until(
                lambda: st._check_alive(proc) and st.robot_alive("arm1"),
                120,
                0.1,
                message="the driven robot on the fabric",
            )
            yield st, arm
    finally:
        arm.close()
        ros_router.close()


def test_a_session_coaches_the_ros2_arm_end_to_end(stack):
    st, arm = stack
    robot = wait_until(
        lambda: next(
            (r for r in get_json(f"{st.api_url}/api/robots") if r["robot_id"] == "arm1" and r.get("link")), None
        ),
        30,
        message="arm1 with its link in GET /api/robots",
    )
    assert robot["link"]["kind"] == "ros2" and robot["link"]["namespace"] == "/arm1"
    assert robot["link"]["joint_states"] == "/arm1/joint_states"
    assert robot["link"]["dropped"]["description"] >= 1
    assert robot["model"].startswith(f"urdf:{st.data_dir}") and robot["joint_names"] == MODEL_JOINTS
    measured = model_order(arm.measured())
    sid, token, c = commanding_session(st, "arm1")
    try:
        first = wait_until(lambda: arm.commands and arm.commands[0], 30, message="the first command at the arm")
        assert first[1] == pytest.approx(measured, abs=1e-9)  # the session starts from the measured state
        w0 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
        ee = np.array(get_json(f"{st.api_url}/api/sessions/{sid}/path")["current"][0])
        gesture = {"gestures": [{"kind": "point", "o": (ee + [0.0, 0.0, -0.05]).tolist(), "d": [0.0, 0.0, 1.0]}]}

        def coached() -> bool:
            assert c.post(f"/api/sessions/{sid}/gestures", json=gesture).status_code == 200
            w = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
            return bool(np.abs(w - w0).max() > 1e-6)

        wait_until(coached, 60, 0.05, message="the weights to learn from the gesture")
        assert c.post(f"/api/sessions/{sid}/coaching/stop").status_code == 200

        # the arm's states stop: the session waits; they come back: it starts from the measured state
        arm.pause()
        wait_until(lambda: not c.get(f"/api/sessions/{sid}").json()["commanding"], 30, message="commanding stopped")
        import time

        resumed, measured = time.monotonic(), model_order(arm.measured())
        arm.resume()
        wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["commanding"], 60, message="commanding again")
        first = wait_until(lambda: arm.commands_since(resumed), 30, message="a command after the return")[0]
        assert first[1] == pytest.approx(measured, abs=1e-9)
        n = len(arm.commands)
        wait_until(lambda: len(arm.commands) > n + 100, 30, message="commands at the arm")
        assert all(len(d) == 3 and np.all(np.isfinite(d)) for _, d, _ in arm.commands)
        labels = '{kind="ros2",namespace="/arm1",robot_id="arm1"}'
        wait_until(
            lambda: next(r for r in get_json(f"{st.api_url}/api/robots") if r["robot_id"] == "arm1")["link"][
                "state_rate_hz"
            ],
            30,
            0.2,
            message="a state rate in GET /api/robots",
        )

        def scraped():
            text = c.get("/metrics").text
            return text if f"dmp_coach_robot_link_state_rate_hz{labels}" in text else None

        metrics = wait_until(scraped, 30, 0.2, message="the link's state rate in /metrics")
        assert f"dmp_coach_robot_link_states_total{labels}" in metrics
        assert (
            'dmp_coach_robot_link_dropped_total{cause="description",kind="ros2",namespace="/arm1",robot_id="arm1"}'
            in metrics
        )
    finally:
        c.delete(f"/api/sessions/{sid}")
        c.close()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--robot-id", "arm", "--namespace", "not a name"], "is not a valid ROS name"),
        (["--robot-id", "arm", "--urdf", "/nonexistent/arm.urdf"], "URDF file not found"),
        (["--robot-id", "arm", "--domain", "300"], "the ROS 2 domain must be within [0, 232]"),
    ],
)
def test_bad_driver_arguments_are_one_line_before_anything_connects(args, message):
    import subprocess

    from tests.support.stack import DMP_COACH

    result = subprocess.run(
        [DMP_COACH, "ros2", "--ros-connect", "tcp/127.0.0.1:1", *args], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
