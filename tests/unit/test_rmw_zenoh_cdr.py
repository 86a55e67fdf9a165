"""The CDR codec of server.rmw_zenoh.messages against rosbags' (an independent implementation)."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from server.rmw_zenoh.messages import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    STRING,
    CdrError,
    JointState,
    MessageType,
    decode_float64_multi_array,
    decode_joint_state,
    decode_string,
    encode_float64_multi_array,
    encode_joint_state,
    encode_string,
)

TS = get_typestore(Stores.ROS2_JAZZY)
JS, F64MA, STR = "sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray", "std_msgs/msg/String"
T = TS.types

texts = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=12)
doubles = st.floats(allow_nan=True, allow_infinity=True)


def rosbags_joint_state(msg: JointState):
    sec, nanosec = divmod(msg.stamp_ns, 1_000_000_000)
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=msg.frame_id
    )
    return T[JS](
        header=header,
        name=list(msg.name),
        position=np.asarray(msg.position, dtype=np.float64),
        velocity=np.asarray(msg.velocity, dtype=np.float64),
        effort=np.asarray(msg.effort, dtype=np.float64),
    )


@st.composite
def joint_states(draw):
    n = draw(st.integers(0, 9))
    values = st.lists(doubles, min_size=n, max_size=n)
    maybe = st.one_of(st.just([]), values) if n else st.just([])
    return JointState(
        stamp_ns=draw(st.integers(-(2**31) * 10**9, (2**31) * 10**9 - 1)),
        frame_id=draw(texts),
        name=draw(st.lists(texts, min_size=n, max_size=n)),
        position=np.array(draw(maybe), dtype=np.float64),
        velocity=np.array(draw(maybe), dtype=np.float64),
        effort=np.array(draw(maybe), dtype=np.float64),
    )


def same(a: JointState, b: JointState) -> bool:
    return (
        a.stamp_ns == b.stamp_ns
        and a.frame_id == b.frame_id
        and list(a.name) == list(b.name)
        and all(
            np.array_equal(np.asarray(x, dtype=float), np.asarray(y, dtype=float), equal_nan=True)
            for x, y in ((a.position, b.position), (a.velocity, b.velocity), (a.effort, b.effort))
        )
    )


def seven_joints(**overrides) -> JointState:
    fields = dict(
        stamp_ns=1_700_000_000_123_456_789,
        frame_id="base_link",
        name=[f"joint_{i}" for i in range(1, 8)],
        position=np.linspace(-1, 1, 7),
        velocity=np.linspace(0, 0.6, 7),
        effort=np.linspace(5, 11, 7),
    )
    fields.update(overrides)
    return JointState(**fields)


# -- byte for byte with rosbags ------------------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(joint_states())
def test_joint_state_bytes_equal_rosbags(msg):
    ours = encode_joint_state(msg)
    assert ours == TS.serialize_cdr(rosbags_joint_state(msg), JS)
    assert same(decode_joint_state(ours), msg)


@settings(max_examples=100, deadline=None)
@given(joint_states())
def test_joint_state_decodes_rosbags_bytes(msg):
    theirs = TS.serialize_cdr(rosbags_joint_state(msg), JS)
    assert same(decode_joint_state(theirs), msg)
    assert same(decode_joint_state(memoryview(theirs)), msg)
    assert same(decode_joint_state(bytearray(theirs)), msg)


@settings(max_examples=100, deadline=None)
@given(st.lists(doubles, max_size=20))
def test_float64_multi_array_bytes_equal_rosbags(values):
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    theirs = TS.serialize_cdr(T[F64MA](layout=layout, data=np.array(values, dtype=np.float64)), F64MA)
    assert encode_float64_multi_array(values) == theirs
    assert encode_float64_multi_array(np.array(values)) == theirs
    assert np.array_equal(decode_float64_multi_array(theirs), np.array(values, dtype=float), equal_nan=True)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.tuples(texts, st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)), max_size=3),
    st.integers(0, 2**32 - 1),
    st.lists(doubles, max_size=8),
)
def test_float64_multi_array_with_a_layout_decodes(dims, offset, values):
    dim = [T["std_msgs/msg/MultiArrayDimension"](label=label, size=size, stride=stride) for label, size, stride in dims]
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=dim, data_offset=offset)
    theirs = TS.serialize_cdr(T[F64MA](layout=layout, data=np.array(values, dtype=np.float64)), F64MA)
    assert np.array_equal(decode_float64_multi_array(theirs), np.array(values, dtype=float), equal_nan=True)


@settings(max_examples=100, deadline=None)
@given(st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=300))
def test_string_bytes_equal_rosbags(text):
    theirs = TS.serialize_cdr(T[STR](data=text), STR)
    assert encode_string(text) == theirs
    assert decode_string(theirs) == text


def test_type_hashes_are_rosbags():
    for mt in (JOINT_STATE, FLOAT64_MULTI_ARRAY, STRING):
        assert mt.type_hash == TS.hash_rihs01(mt.name)
    assert JOINT_STATE.dds_name == "sensor_msgs::msg::dds_::JointState_"
    assert FLOAT64_MULTI_ARRAY.dds_name == "std_msgs::msg::dds_::Float64MultiArray_"
    assert STRING.dds_name == "std_msgs::msg::dds_::String_"
    with pytest.raises(ValueError):
        MessageType("JointState", JOINT_STATE.type_hash)
    with pytest.raises(ValueError):
        MessageType("sensor_msgs/msg/JointState", "RIHS01_xyz")


def test_literal_float64_multi_array_layout():
    # header, dim count 0, data_offset 0, data count 2, 4 bytes of padding, 1.0 and 2.0
    assert encode_float64_multi_array([1.0, 2.0]).hex() == (
        "0001000000000000000000000200000000000000000000000000f03f0000000000000040"
    )
    assert encode_float64_multi_array([]).hex() == "00010000000000000000000000000000"


# -- what the decoder gives back -----------------------------------------------------------------


def test_decoded_arrays_are_writable_and_own_their_data():
    buf = bytearray(encode_joint_state(seven_joints()))
    msg = decode_joint_state(buf)
    msg.position[0] = 42.0
    msg.effort += 1.0
    buf[-8:] = b"\xff" * 8
    again = decode_joint_state(encode_joint_state(seven_joints()))
    assert msg.velocity.tolist() == again.velocity.tolist()
    assert msg.position[0] == 42.0 and msg.position.dtype == np.float64


def test_names_are_decoded_again_when_they_change():
    a = seven_joints()
    b = seven_joints(name=[f"j{i}" for i in range(7)])
    for msg in (a, b, a, seven_joints(name=a.name[:-1] + ["joint_x"])):
        assert decode_joint_state(encode_joint_state(msg)).name == list(msg.name)
    decoded = decode_joint_state(encode_joint_state(a))
    decoded.name.append("mutated")
    assert decode_joint_state(encode_joint_state(a)).name == list(a.name)


def test_states_of_one_layout_are_read_afresh_and_checked():
    # the decoder reuses the last state's layout (length, frame_id, names): stamps and values
    # must still be read from every state, and counts that differ must still be refused
    for k in range(5):
        msg = seven_joints(stamp_ns=10**9 * k + k, position=np.full(7, float(k)), effort=np.arange(7.0) * k)
        assert same(decode_joint_state(encode_joint_state(msg)), msg)
    buf = _js()
    decode_joint_state(buf)
    start = len(buf) - 8 * (3 * 7 + 2)
    for offset in (start + 8 * 7, start + 16 * 7 + 8):  # the velocity count, the effort count
        with pytest.raises(CdrError):
            decode_joint_state(_patch_u32(buf, offset, 6))
    with pytest.raises(CdrError, match="nanosec"):
        decode_joint_state(_patch_u32(buf, 8, 2_000_000_000))
    other = seven_joints(frame_id="base_lin_")  # same length, another frame_id
    assert decode_joint_state(encode_joint_state(other)).frame_id == "base_lin_"
    assert decode_joint_state(buf).frame_id == "base_link"


def test_empty_velocity_and_effort_and_nan_pass_through():
    msg = seven_joints(
        velocity=np.empty(0), effort=np.empty(0), position=np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e308, 5e-324])
    )
    assert same(decode_joint_state(encode_joint_state(msg)), msg)


# -- malformed input: CdrError, never another exception --------------------------------------------


@pytest.mark.parametrize(
    "payload",
    [
        encode_joint_state(seven_joints()),
        encode_joint_state(seven_joints(velocity=np.empty(0), frame_id="")),
        encode_joint_state(JointState()),
    ],
)
def test_every_truncation_of_a_joint_state_is_refused(payload):
    for cut in range(len(payload)):
        with pytest.raises(CdrError):
            decode_joint_state(payload[:cut])


def test_every_truncation_of_the_others_is_refused():
    for payload, decode in (
        (encode_float64_multi_array(np.arange(7.0)), decode_float64_multi_array),
        (encode_string("robot"), decode_string),
    ):
        for cut in range(len(payload)):
            with pytest.raises(CdrError):
                decode(payload[:cut])


def _js() -> bytes:
    return encode_joint_state(seven_joints())


def _patch_u32(buf: bytes, offset: int, value: int) -> bytes:
    return buf[:offset] + struct.pack("<I", value) + buf[offset + 4 :]


def test_huge_lengths_are_refused_at_once():
    buf = _js()
    for offset in (12, 28):  # frame_id length, name count
        for value in (0xFFFFFFFF, 0x7FFFFFFF, len(buf)):
            with pytest.raises(CdrError):
                decode_joint_state(_patch_u32(buf, offset, value))
    # the position count (after the names): far more doubles than bytes
    pos_count = encode_joint_state(seven_joints(velocity=np.empty(0), effort=np.empty(0), position=np.empty(0)))
    with pytest.raises(CdrError, match="position count"):
        decode_joint_state(_patch_u32(pos_count, len(pos_count) - 12, 0xFFFFFFFF))
    f = encode_float64_multi_array([1.0])
    with pytest.raises(CdrError):
        decode_float64_multi_array(_patch_u32(f, 12, 0xFFFFFFFF))
    with pytest.raises(CdrError):
        decode_float64_multi_array(_patch_u32(f, 4, 0xFFFFFFFF))  # dim count
    with pytest.raises(CdrError):
        decode_string(_patch_u32(encode_string("x"), 4, 0xFFFFFFFF))


def test_bad_headers_are_refused_and_big_endian_named():
    buf = _js()
    with pytest.raises(CdrError, match="big-endian"):
        decode_joint_state(b"\x00\x00" + buf[2:])
    for header in (b"\x01\x01", b"\x00\x07", b"\x00\x0b", b"\xff\xff"):
        with pytest.raises(CdrError, match="encapsulation"):
            decode_joint_state(header + buf[2:])
    for decode in (decode_joint_state, decode_float64_multi_array, decode_string):
        with pytest.raises(CdrError):
            decode(b"")
        with pytest.raises(CdrError):
            decode(b"\x00\x01\x00")
        for not_bytes in (12, "\x00\x01\x00\x00", None):
            with pytest.raises(CdrError, match="bytes-like"):
                decode(not_bytes)
    # the options bytes are ignored, as Fast-CDR ignores them
    assert decode_joint_state(buf[:2] + b"\x00\x03" + buf[4:]).name == seven_joints().name


def test_lengths_that_disagree_are_refused():
    for field in ("position", "velocity", "effort"):
        msg = seven_joints(**{field: np.arange(5.0)})
        with pytest.raises(CdrError, match=f"{field} has 5 values for 7 names"):
            encode_joint_state(msg)
        good = seven_joints()
        setattr(good, field, np.arange(5.0))
        # build the bytes with rosbags, which does not judge the lengths
        with pytest.raises(CdrError, match=f"{field} has 5 values for 7 names"):
            decode_joint_state(TS.serialize_cdr(rosbags_joint_state(good), JS))


def test_bad_strings_are_refused():
    buf = _js()
    frame = buf.index(b"base_link")
    with pytest.raises(CdrError, match="UTF-8"):
        decode_joint_state(buf[:frame] + b"\xff" + buf[frame + 1 :])
    name = buf.index(b"joint_3")
    with pytest.raises(CdrError, match="UTF-8"):
        decode_joint_state(buf[:name] + b"\xc3\x28" + buf[name + 2 :])
    nul = frame + len("base_link")
    with pytest.raises(CdrError, match="NUL"):
        decode_joint_state(buf[:nul] + b"x" + buf[nul + 1 :])
    assert decode_string(b"\x00\x01\x00\x00" + b"\x00" * 4) == ""  # length 0: empty, as Fast-CDR reads it


def test_trailing_bytes_policy():
    for payload, decode in (
        (_js(), decode_joint_state),
        (encode_float64_multi_array([1.0]), decode_float64_multi_array),
        (encode_string("ab"), decode_string),
    ):
        decode(payload + b"\x00\x00\x00")  # padding to 4: accepted
        for extra in (b"\x00" * 4, b"\x01", b"\x00\x00\x07", b"garbage!"):
            with pytest.raises(CdrError, match="unexpected bytes"):
                decode(payload + extra)


def test_stamp_policies():
    with pytest.raises(CdrError, match="nanosec"):
        decode_joint_state(_patch_u32(_js(), 8, 1_000_000_000))
    for stamp in (2**31 * 10**9, -(2**31) * 10**9 - 1):
        with pytest.raises(CdrError, match="int32"):
            encode_joint_state(seven_joints(stamp_ns=stamp))
    assert decode_joint_state(encode_joint_state(seven_joints(stamp_ns=-1))).stamp_ns == -1


def test_encoder_refuses_what_cannot_be_a_message():
    with pytest.raises(CdrError):
        encode_joint_state(seven_joints(name=[1, 2, 3, 4, 5, 6, 7]))
    with pytest.raises(CdrError):
        encode_joint_state(seven_joints(position=np.zeros((7, 1))))
    with pytest.raises(CdrError):
        encode_float64_multi_array(["a"])
    with pytest.raises(CdrError):
        encode_float64_multi_array(np.zeros((2, 2)))
    with pytest.raises(CdrError):
        encode_string(b"bytes")
    with pytest.raises(CdrError):
        encode_string("\ud800")  # a lone surrogate has no UTF-8


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_cdr_error(data):
    for decode in (decode_joint_state, decode_float64_multi_array, decode_string):
        for payload in (data, b"\x00\x01\x00\x00" + data):
            try:
                decode(payload)
            except CdrError:
                pass


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_corrupted_joint_states_raise_only_cdr_error(data):
    buf = bytearray(data.draw(st.sampled_from([_js(), encode_joint_state(seven_joints(velocity=np.empty(0)))])))
    for _ in range(data.draw(st.integers(1, 4))):
        buf[data.draw(st.integers(0, len(buf) - 1))] = data.draw(st.integers(0, 255))
    try:
        msg = decode_joint_state(bytes(buf))
    except CdrError:
        return
    assert isinstance(msg, JointState)


# -- the benchmark command (figures printed, never asserted) ---------------------------------------


def test_bench_ros2_codec_prints_ours_and_rosbags_medians():
    dmp_coach = str(Path(sys.executable).with_name("dmp-coach"))
    result = subprocess.run(
        [dmp_coach, "bench", "ros2-codec", "--iterations", "20", "--batches", "2", "--json", "-"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert figures["joints"] == 7 and figures["rosbags"]["same_bytes"] is True and figures["speedup"] > 0
    for side in ("ours", "rosbags"):
        assert figures[side]["tick_us"] == pytest.approx(
            figures[side]["decode_joint_state_us"] + figures[side]["encode_float64_multi_array_us"]
        )
    bad = subprocess.run(
        [dmp_coach, "bench", "ros2-codec", "--joints", "0"], capture_output=True, text=True, timeout=300
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
