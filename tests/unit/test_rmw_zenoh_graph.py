"""Keys, liveliness tokens, QoS strings, GIDs and attachments as rmw_zenoh writes them.

The literal examples are rmw_zenoh's own: ``docs/design.md`` (the talker / listener tokens and
keys) and a Jazzy talker's token and GID captured from rmw_zenoh_cpp 0.2.13.
"""

from __future__ import annotations

import pytest
import xxhash
from hypothesis import given, settings
from hypothesis import strategies as st
from zenoh.ext import Int64, z_serialize

from server.rmw_zenoh.attachment import Attachment, AttachmentError, decode_attachment, encode_attachment
from server.rmw_zenoh.graph import (
    COMMAND_QOS,
    LATCHED_QOS,
    SENSOR_QOS,
    Qos,
    data_key,
    endpoint_token,
    gid_of,
    mangle,
    node_token,
    parse_token,
    resolve_topic,
)
from server.rmw_zenoh.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE, STRING

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


# -- design.md's examples ---------------------------------------------------------------------------


def test_node_token_of_design_md():
    assert (
        node_token(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "", "", "listener")
        == "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    assert node_token(0, "z", 0, "/", "/", "listener") == "@ros2_lv/0/z/0/0/NN/%/%/listener"


def test_publisher_token_of_design_md():
    token = endpoint_token(
        0, "8b20917502ee955ac4476e0266340d5c", 0, 10, "MP", "", "", "talker", "/chatter", STRING, Qos(depth=7)
    )
    assert token == (
        "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
    )


def test_data_keys_of_design_md():
    assert data_key(0, "/chatter", STRING) == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert data_key(0, "/robot1/chatter", STRING) == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert data_key(3, "/ur/joint_states", JOINT_STATE) == (
        "3/ur/joint_states/sensor_msgs::msg::dds_::JointState_/" + JOINT_STATE.type_hash
    )
    with pytest.raises(ValueError):
        data_key(233, "/x", STRING)
    with pytest.raises(ValueError):
        data_key(0, "/", STRING)


def test_namespaced_tokens_mangle_every_slash():
    token = endpoint_token(
        1,
        "ab",
        2,
        5,
        "MS",
        "/secure/enclave",
        "/ur/left",
        "fwd",
        "/ur/left/fwd/commands",
        FLOAT64_MULTI_ARRAY,
        COMMAND_QOS,
    )
    assert token == (
        "@ros2_lv/1/ab/2/5/MS/%secure%enclave/%ur%left/fwd/%ur%left%fwd%commands/"
        f"std_msgs::msg::dds_::Float64MultiArray_/{FLOAT64_MULTI_ARRAY.type_hash}/::,10:,:,:,,"
    )
    assert mangle("/") == "%" and mangle("") == "%"
    with pytest.raises(ValueError):
        endpoint_token(0, "z", 0, 1, "XX", "", "", "n", "/t", STRING, COMMAND_QOS)


# -- QoS strings (qos_to_keyexpr; rmw/types.h enum values) --------------------------------------------


def test_qos_token_text():
    assert Qos(depth=10).token_text() == "::,10:,:,:,,"  # rclcpp's default QoS(10): the listener
    assert Qos(depth=1000).token_text() == "::,1000:,:,:,,"  # /parameter_events
    assert Qos(depth=42).token_text() == "::,:,:,:,,"  # rmw_zenoh's defaults throughout
    assert Qos(depth=0).token_text() == "::,:,:,:,,"  # depth 0 asks for the default
    assert LATCHED_QOS.token_text() == ":1:,1:,:,:,,"  # transient local (1), depth 1
    assert SENSOR_QOS.token_text() == "2::,5:,:,:,,"  # best effort (2), depth 5
    assert COMMAND_QOS.token_text() == "::,10:,:,:,,"
    assert Qos(keep_last=False).token_text() == "::2,10:,:,:,,"  # keep all (2)
    for bad in (-1, 1.5, True, 2**31):
        with pytest.raises(ValueError):
            Qos(depth=bad)


# -- topic names ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "topic, namespace, node, expected",
    [
        ("joint_states", "/ur", "drv", "/ur/joint_states"),
        ("joint_states", "ur", "drv", "/ur/joint_states"),
        ("joint_states", "", "drv", "/joint_states"),
        ("joint_states", "/", "drv", "/joint_states"),
        ("/joint_states", "/ur", "drv", "/joint_states"),
        ("~/commands", "/ns", "node", "/ns/node/commands"),
        ("~/commands", "", "forward_position_controller", "/forward_position_controller/commands"),
        ("~", "/a/b", "n", "/a/b/n"),
        ("controller/commands", "/a/b", "n", "/a/b/controller/commands"),
    ],
)
def test_resolve_topic(topic, namespace, node, expected):
    assert resolve_topic(topic, namespace, node) == expected


@pytest.mark.parametrize(
    "topic, namespace, node",
    [
        ("", "", "n"),
        ("a//b", "", "n"),
        ("a/", "", "n"),
        ("1abc", "", "n"),
        ("a b", "", "n"),
        ("{node}/x", "", "n"),
        ("x", "/bad ns", "n"),
        ("x", "", "bad-node"),
        ("x", "", "9node"),
        ("~x", "", "n"),
        (None, "", "n"),
    ],
)
def test_resolve_topic_refuses_invalid_names(topic, namespace, node):
    with pytest.raises(ValueError):
        resolve_topic(topic, namespace, node)


# -- GIDs ----------------------------------------------------------------------------------------------


def test_gid_of_a_captured_jazzy_talker():
    # a Jazzy talker's /chatter publisher (rmw_zenoh_cpp 0.2.13, domain 87) and the GID in the
    # attachment of one of its samples
    token = (
        "@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/std_msgs::msg::dds_::"
        f"String_/{STRING_HASH}/::,7:,:,:,,"
    )
    assert gid_of(token) == bytes.fromhex("31b1bb10e2fda68e3b7018e216540748")
    assert token == endpoint_token(
        87, "78cf7f7f723020cd89f943acf3eb2710", 0, 11, "MP", "", "", "talker", "/chatter", STRING, Qos(depth=7)
    )


def test_gid_is_xxh3_128_low_then_high_little_endian():
    assert xxhash.xxh3_128_hexdigest(b"") == "99aa06d3014798d86001c324468d497f"  # xxHash's reference vector
    h = xxhash.xxh3_128_intdigest(b"@ros2_lv/0/z/0/0/NN/%/%/n")
    low, high = h & (2**64 - 1), h >> 64
    assert gid_of("@ros2_lv/0/z/0/0/NN/%/%/n") == low.to_bytes(8, "little") + high.to_bytes(8, "little")
    assert len({gid_of(f"@ros2_lv/0/z/0/{i}/MP/x") for i in range(100)}) == 100


# -- parsing other nodes' tokens ------------------------------------------------------------------------


def test_parse_token_round_trips():
    key = endpoint_token(4, "abc", 1, 7, "MP", "", "/ur", "broadcaster", "/ur/joint_states", JOINT_STATE, SENSOR_QOS)
    t = parse_token(key)
    assert (t.domain, t.zid, t.node_id, t.entity_id, t.kind) == (4, "abc", "1", "7", "MP")
    assert (t.enclave, t.namespace, t.node_name, t.topic) == ("/", "/ur", "broadcaster", "/ur/joint_states")
    assert (t.dds_type, t.type_hash, t.qos_text) == (JOINT_STATE.dds_name, JOINT_STATE.type_hash, "2::,5:,:,:,,")
    n = parse_token(node_token(0, "abc", 3, "", "", "n"))
    assert n.kind == "NN" and n.topic is None and n.node_name == "n" and n.namespace == "/"
    # Rolling's optional buffer-backends part (rmw_zenoh's test_graph_cache.cpp) is tolerated
    rolling = parse_token(
        "@ros2_lv/0/session99/0/1/MP/%/%/my_test_node/%test_pub_removal_topic/"
        "std_msgs::msg::dds_::String_/RIHS01_abc123/::,10:,:,:,/backends:cpu:;cuda:meta"
    )
    assert rolling.topic == "/test_pub_removal_topic" and rolling.qos_text == "::,10:,:,:,"


ros_tokens = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 232),
    st.lists(ros_tokens, max_size=3),
    ros_tokens,
    st.lists(ros_tokens, min_size=1, max_size=3),
    st.sampled_from(["MP", "MS"]),
    st.booleans(),
    st.booleans(),
    st.integers(0, 5000),
)
def test_tokens_round_trip_through_parse(domain, ns_parts, node, topic_parts, kind, reliable, latched, depth):
    namespace = "/" + "/".join(ns_parts)
    topic = resolve_topic("/".join(topic_parts), namespace, node)
    qos = Qos(reliable=reliable, transient_local=latched, depth=depth)
    key = endpoint_token(domain, "0123abcd", 3, 9, kind, "", namespace, node, topic, JOINT_STATE, qos)
    t = parse_token(key)
    assert (t.domain, t.kind, t.namespace, t.node_name, t.topic) == (domain, kind, namespace, node, topic)
    assert t.qos_text == qos.token_text() and len(gid_of(key)) == 16
    assert data_key(domain, topic, JOINT_STATE).split("/")[1:-2] == topic.strip("/").split("/")


@pytest.mark.parametrize(
    "key",
    [
        "",
        "@ros2_lv/0/z",
        "@other/0/z/0/0/NN/%/%/n",
        "@ros2_lv/x/z/0/0/NN/%/%/n",
        "@ros2_lv/0/z/0/0/XX/%/%/n",
        "@ros2_lv/0/z/0/0/MP/%/%/n",
        "@ros2_lv/0/z/0//NN/%/%/n",
    ],
)
def test_parse_token_refuses_other_keys(key):
    with pytest.raises(ValueError):
        parse_token(key)


# -- attachments ---------------------------------------------------------------------------------------


GID = bytes(range(16))


def test_attachment_33_bytes_is_zenoh_ext_serialization():
    a = Attachment(1, 1_700_000_000_000_000_000, GID)
    raw = encode_attachment(a)
    assert len(raw) == 33 and raw[16] == 0x10
    assert raw == z_serialize((Int64(1), Int64(1_700_000_000_000_000_000), GID)).to_bytes()
    assert raw.hex() == "010000000000000000002a36fe9c971710" + GID.hex()
    assert decode_attachment(raw) == a
    assert decode_attachment(memoryview(raw)) == a


def test_attachment_77_bytes_labelled_form_decodes():
    raw = z_serialize(("sequence_number", Int64(9), "source_timestamp", Int64(-5), "source_gid", GID)).to_bytes()
    assert len(raw) == 77
    assert decode_attachment(raw) == Attachment(9, -5, GID)
    with pytest.raises(AttachmentError, match="labels"):
        decode_attachment(raw.replace(b"source_gid", b"source_xyz"))


@settings(max_examples=100, deadline=None)
@given(st.integers(-(2**63), 2**63 - 1), st.integers(-(2**63), 2**63 - 1), st.binary(min_size=16, max_size=16))
def test_attachment_round_trips(seq, stamp, gid):
    a = Attachment(seq, stamp, gid)
    assert decode_attachment(encode_attachment(a)) == a


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=100))
def test_malformed_attachments_raise_attachment_error(raw):
    try:
        decode_attachment(raw)
    except AttachmentError:
        pass


def test_attachment_refusals():
    good = encode_attachment(Attachment(1, 2, GID))
    with pytest.raises(AttachmentError, match="GID length"):
        decode_attachment(good[:16] + b"\x0f" + good[17:])
    with pytest.raises(AttachmentError):
        decode_attachment(good + b"\x00")
    for not_bytes in (None, 33, "x" * 33):
        with pytest.raises(AttachmentError, match="bytes-like"):
            decode_attachment(not_bytes)
    for bad in (dict(gid=b"short"), dict(sequence_number=2**63), dict(source_timestamp_ns=1.5)):
        with pytest.raises(AttachmentError):
            Attachment(**{**dict(sequence_number=1, source_timestamp_ns=2, gid=GID), **bad})
