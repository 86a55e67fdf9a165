"""Ros2Node on a real zenoh router on loopback: data keys, attachments, tokens, transient local.

The other side is plain zenoh (what rmw_zenoh's C++ does on the wire) and rosbags' CDR bytes.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from server.rmw_zenoh.attachment import Attachment, decode_attachment, encode_attachment
from server.rmw_zenoh.graph import COMMAND_QOS, LATCHED_QOS, SENSOR_QOS, Qos, data_key, gid_of, parse_token
from server.rmw_zenoh.messages import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    STRING,
    decode_float64_multi_array,
    decode_joint_state,
    decode_string,
    encode_float64_multi_array,
    encode_string,
)
from server.rmw_zenoh.node import Ros2Node, Ros2NodeError, enable_timestamping
from server.wire.fabric import client_config, open_router
from tests.support.stack import free_port, wait_until

pytestmark = pytest.mark.integration

TIMEOUT_S = 15.0
TS = get_typestore(Stores.ROS2_JAZZY)


class Inbox:
    """Samples handed over by a zenoh callback; waits on their count."""

    def __init__(self):
        self.items = []
        self._cond = threading.Condition()

    def __call__(self, *item):
        with self._cond:
            self.items.append(item if len(item) > 1 else item[0])
            self._cond.notify_all()

    def wait(self, n: int, timeout: float = TIMEOUT_S):
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.items) >= n, timeout), (
                f"{len(self.items)} of {n} samples arrived"
            )
            return list(self.items)


@pytest.fixture
def fabric():
    """A router on a free loopback port and a way to open sessions to it (all closed after)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    sessions = []

    def open_session(timestamping: bool = False) -> zenoh.Session:
        config = client_config(endpoint)
        if timestamping:
            enable_timestamping(config)
        session = zenoh.open(config)
        sessions.append(session)
        return session

    yield open_session
    for session in reversed(sessions):
        session.close()
    router.close()


def test_publisher_sample_reaches_plain_subscriber_on_the_data_key(fabric):
    ours, theirs = fabric(), fabric()
    node = Ros2Node(ours, "dmp_coach", namespace="/ur")
    publisher = node.publisher("forward_position_controller/commands", FLOAT64_MULTI_ARRAY, COMMAND_QOS)
    key = data_key(0, "/ur/forward_position_controller/commands", FLOAT64_MULTI_ARRAY)
    assert (
        publisher.key
        == key
        == (
            "0/ur/forward_position_controller/commands/std_msgs::msg::dds_::"
            "Float64MultiArray_/" + FLOAT64_MULTI_ARRAY.type_hash
        )
    )
    inbox = Inbox()
    subscriber = theirs.declare_subscriber(key, lambda s: inbox(s.payload.to_bytes(), s.attachment.to_bytes()))
    wait_until(lambda: publisher.matched, TIMEOUT_S, message="publisher matched")
    assert publisher.put(encode_float64_multi_array(np.arange(7.0))) == 1
    assert publisher.put(encode_float64_multi_array([0.5])) == 2
    (p1, a1), (p2, a2) = inbox.wait(2)[:2]
    assert np.array_equal(decode_float64_multi_array(p1), np.arange(7.0))
    assert decode_float64_multi_array(p2).tolist() == [0.5]
    assert len(a1) == 33 and len(a2) == 33
    first, second = decode_attachment(a1), decode_attachment(a2)
    assert (first.sequence_number, second.sequence_number) == (1, 2)
    assert first.gid == second.gid == publisher.gid == gid_of(publisher.token_key)
    assert 0 < second.source_timestamp_ns - first.source_timestamp_ns < 60 * 10**9
    # the same bytes as rosbags writes
    theirs_bytes = TS.serialize_cdr(TS.deserialize_cdr(p1, FLOAT64_MULTI_ARRAY.name), FLOAT64_MULTI_ARRAY.name)
    assert theirs_bytes == p1
    subscriber.undeclare()
    node.close()


def _rosbags_joint_state() -> bytes:
    T = TS.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=34), frame_id="base")
    msg = T[JOINT_STATE.name](
        header=header,
        name=[f"j{i}" for i in range(7)],
        position=np.linspace(0, 1, 7),
        velocity=np.zeros(7),
        effort=np.ones(7),
    )
    return bytes(TS.serialize_cdr(msg, JOINT_STATE.name))


def test_plain_put_reaches_subscription_and_bad_attachments_are_reported(fabric):
    ours, theirs = fabric(), fabric()
    node = Ros2Node(ours, "dmp_coach")
    inbox = Inbox()
    subscription = node.subscription("/joint_states", JOINT_STATE, SENSOR_QOS, inbox)
    raising = node.subscription("/joint_states", JOINT_STATE, SENSOR_QOS, lambda *a: 1 / 0)
    key = data_key(0, "/joint_states", JOINT_STATE)
    publisher = theirs.declare_publisher(key)
    wait_until(lambda: publisher.matching_status.matching, TIMEOUT_S, message="subscription matched")
    payload = _rosbags_joint_state()
    gid = bytes(range(16))
    publisher.put(payload, attachment=encode_attachment(Attachment(1, 1_000, gid)))
    publisher.put(payload)  # no attachment: rmw_zenoh drops it; we report it
    publisher.put(payload, attachment=b"\x01\x02\x03")
    publisher.put(payload, attachment=encode_attachment(Attachment(2, 2_000, gid)))
    received = inbox.wait(4)
    (p, a, e), (_, a_none, e_none), (_, a_bad, e_bad), (_, a4, e4) = received[:4]
    assert p == payload and e is None and a == Attachment(1, 1_000, gid)
    msg = decode_joint_state(p)
    assert msg.stamp_ns == 12 * 10**9 + 34 and msg.name[0] == "j0" and msg.effort.tolist() == [1.0] * 7
    assert a_none is None and "without attachment" in e_none
    assert a_bad is None and "3 bytes" in e_bad
    assert e4 is None and a4.sequence_number == 2
    assert subscription.received == 4 and subscription.dropped == 2
    wait_until(lambda: raising.callback_errors == 4, TIMEOUT_S, message="the raising callback ran 4 times")
    assert raising.received == 4  # its exceptions stayed out of zenoh; the other callback went on
    node.close()
    publisher.undeclare()


def test_other_type_hashes_are_reported_and_each_sample_comes_once(fabric):
    ours, theirs = fabric(), fabric()
    node = Ros2Node(ours, "dmp_coach")
    inbox = Inbox()
    subscription = node.subscription("/joint_states", JOINT_STATE, SENSOR_QOS, inbox, other_type_hashes=True)
    key = data_key(0, "/joint_states", JOINT_STATE)
    right = theirs.declare_publisher(key)
    other_hash = theirs.declare_publisher(key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64)
    other_type = theirs.declare_publisher(data_key(0, "/joint_states", STRING))
    for publisher in (right, other_hash, other_type):
        wait_until(lambda p=publisher: p.matching_status.matching, TIMEOUT_S, message="subscription matched")
    payload, gid = _rosbags_joint_state(), bytes(range(16))
    right.put(payload, attachment=encode_attachment(Attachment(1, 1_000, gid)))
    other_hash.put(payload, attachment=encode_attachment(Attachment(1, 1_000, gid)))
    other_type.put(encode_string("x"), attachment=encode_attachment(Attachment(1, 1_000, gid)))
    right.put(payload, attachment=encode_attachment(Attachment(2, 2_000, gid)))
    received = inbox.wait(4)
    (p1, a1, e1), (p2, a2, e2), (p3, a3, e3), (p4, a4, e4) = received[:4]
    assert p1 == p4 == payload and e1 is None is e4 and (a1.sequence_number, a4.sequence_number) == (1, 2)
    assert p2 is a2 is None and e2.startswith("type hash RIHS01_" + "0" * 64 + " on /joint_states, expected ")
    assert p3 is a3 is None and e3.startswith(f"type hash {STRING.type_hash} on /joint_states")
    # the right samples came once each (one subscriber for all types), in order with the others
    assert subscription.received == 4 and subscription.dropped == 2
    with pytest.raises(ValueError, match="volatile"):
        node.subscription("/x", STRING, LATCHED_QOS, inbox, other_type_hashes=True)
    for publisher in (right, other_hash, other_type):
        publisher.undeclare()
    node.close()


def test_liveliness_tokens_are_visible_and_go_away(fabric):
    ours, theirs = fabric(), fabric()
    node = Ros2Node(ours, "dmp_coach", namespace="/ur", domain=7)
    pub = node.publisher("~/commands", FLOAT64_MULTI_ARRAY, COMMAND_QOS)
    sub = node.subscription("joint_states", JOINT_STATE, SENSOR_QOS, lambda *a: None)
    zid = str(ours.zid())

    def tokens() -> set[str]:
        return {
            str(reply.ok.key_expr)
            for reply in theirs.liveliness().get("@ros2_lv/**", timeout=5.0)
            if reply.ok is not None
        }

    expected = {node.token_key, pub.token_key, sub.token_key}
    assert wait_until(lambda: expected <= tokens(), TIMEOUT_S, message="tokens visible")
    assert node.token_key == f"@ros2_lv/7/{zid}/{node.node_id}/{node.node_id}/NN/%/%ur/dmp_coach"
    p, s = parse_token(pub.token_key), parse_token(sub.token_key)
    assert (p.kind, p.topic, p.qos_text) == ("MP", "/ur/dmp_coach/commands", "::,10:,:,:,,")
    assert (s.kind, s.topic, s.qos_text) == ("MS", "/ur/joint_states", "2::,5:,:,:,,")
    assert p.zid == s.zid == zid and int(p.node_id) == node.node_id
    assert node.node_id < int(p.entity_id) < int(s.entity_id)
    node.close()
    node.close()  # idempotent
    assert pub.put(b"\x00\x01\x00\x00") == 0  # closed: nothing sent
    with pytest.raises(Ros2NodeError):
        node.publisher("x", STRING, COMMAND_QOS)
    assert wait_until(lambda: not (expected & tokens()), TIMEOUT_S, message="tokens gone")


def test_transient_local_reaches_late_subscriptions_and_subscriptions_before_publishers(fabric):
    robot, coach, other = fabric(timestamping=True), fabric(), fabric(timestamping=True)
    urdf = "<robot name='ur5e'>" + "<link name='l'/>" * 100 + "</robot>"
    publisher_node = Ros2Node(robot, "robot_state_publisher", namespace="/ur")
    latched = publisher_node.publisher("robot_description", STRING, LATCHED_QOS)
    assert latched.put(encode_string(urdf)) == 1
    coach_node = Ros2Node(coach, "dmp_coach")
    # a subscription created after the put still gets it (the publisher's cache)
    late = Inbox()
    coach_node.subscription("/ur/robot_description", STRING, LATCHED_QOS, late)
    payload, attachment, error = late.wait(1)[0]
    assert decode_string(payload) == urdf and error is None
    assert attachment.sequence_number == 1 and attachment.gid == latched.gid
    # a subscription waiting before its publisher exists: the publisher's first put arrives
    early = Inbox()
    coach_node.subscription("/other/robot_description", STRING, LATCHED_QOS, early)
    other_node = Ros2Node(other, "robot_state_publisher", namespace="/other")
    other_node.publisher("robot_description", STRING, LATCHED_QOS).put(encode_string("<robot name='b'/>"))
    payload, attachment, error = early.wait(1)[0]
    assert decode_string(payload) == "<robot name='b'/>" and attachment.sequence_number == 1
    for node in (coach_node, other_node, publisher_node):
        node.close()


def test_transient_local_without_timestamping_is_a_clear_error(fabric):
    node = Ros2Node(fabric(), "n")
    # best effort: zenoh-ext orders the cache by timestamps (reliable ones by sequence numbers)
    with pytest.raises(Ros2NodeError, match="timestamping"):
        node.publisher("robot_description", STRING, Qos(reliable=False, transient_local=True, depth=1))
    node.subscription("robot_description", STRING, LATCHED_QOS, lambda *a: None)  # subscribing needs none
    node.close()


def test_nodes_on_one_session_take_ids_from_one_counter(fabric):
    session = fabric()
    a = Ros2Node(session, "a")
    pub = a.publisher("t", STRING, COMMAND_QOS)
    b = Ros2Node(session, "b")
    assert a.node_id < int(parse_token(pub.token_key).entity_id) < b.node_id
    with pytest.raises(ValueError):
        Ros2Node(session, "bad-name")
    with pytest.raises(ValueError):
        a.publisher("bad topic", STRING, COMMAND_QOS)
    with pytest.raises(ValueError):
        a.subscription("t", STRING, COMMAND_QOS, on_sample="not callable")
    a.close()
    b.close()
