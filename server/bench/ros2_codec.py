"""``bench ros2-codec``: the ROS 2 driver's per-tick codec work, ours against rosbags'.

One control tick of the ROS 2 driver decodes the robot's ``JointState`` and encodes one
``Float64MultiArray`` command. Both codecs run in this process on the same messages; the figure
is the median over batches of the microseconds per operation. rosbags (a test dependency) is
measured when it is installed, otherwise its entries are null.
"""

from __future__ import annotations

import time

import numpy as np

from server.rmw_zenoh.messages import (
    FLOAT64_MULTI_ARRAY,
    JOINT_STATE,
    JointState,
    decode_joint_state,
    encode_float64_multi_array,
    encode_joint_state,
)


def _median_us(fn, iterations: int, batches: int) -> float:
    """Median over ``batches`` of the microseconds per call of ``fn`` (``iterations`` calls each)."""
    per_call = []
    for _ in range(batches):
        start = time.perf_counter_ns()
        for _ in range(iterations):
            fn()
        per_call.append((time.perf_counter_ns() - start) / iterations / 1000.0)
    return float(np.median(per_call))


def _sample(joints: int) -> tuple[JointState, np.ndarray]:
    state = JointState(stamp_ns=time.time_ns(), frame_id="base_link", name=[f"joint_{i + 1}" for i in range(joints)],
                       position=np.linspace(-1.0, 1.0, joints), velocity=np.linspace(0.0, 0.3, joints),
                       effort=np.linspace(1.0, 2.0, joints))
    return state, np.linspace(-0.5, 0.5, joints)


def _rosbags(payload: bytes, command: np.ndarray, iterations: int, batches: int) -> dict | None:
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        return None
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    cmd = T[FLOAT64_MULTI_ARRAY.name](layout=layout, data=command)
    decode = _median_us(lambda: ts.deserialize_cdr(payload, JOINT_STATE.name), iterations, batches)
    encode = _median_us(lambda: ts.serialize_cdr(cmd, FLOAT64_MULTI_ARRAY.name), iterations, batches)
    same = bytes(ts.serialize_cdr(cmd, FLOAT64_MULTI_ARRAY.name)) == encode_float64_multi_array(command)
    same = same and bytes(ts.serialize_cdr(ts.deserialize_cdr(payload, JOINT_STATE.name), JOINT_STATE.name)) == payload
    return {"decode_joint_state_us": decode, "encode_float64_multi_array_us": encode, "tick_us": decode + encode,
            "same_bytes": same}


def ros2_codec_benchmark(joints: int = 7, iterations: int = 2000, batches: int = 15) -> dict:
    """Median microseconds of decode JointState(joints) + encode Float64MultiArray(joints)."""
    if not 1 <= joints <= 1000:
        raise ValueError(f"joints must be from 1 to 1000, got {joints}")
    state, command = _sample(joints)
    payload = encode_joint_state(state)
    decode = _median_us(lambda: decode_joint_state(payload), iterations, batches)
    encode = _median_us(lambda: encode_float64_multi_array(command), iterations, batches)
    ours = {"decode_joint_state_us": decode, "encode_float64_multi_array_us": encode, "tick_us": decode + encode}
    # rosbags is about 20x slower: fewer calls per batch keep the run short
    rosbags = _rosbags(payload, command, max(iterations // 10, 10), batches)
    return {
        "benchmark": "ros2-codec",
        "joints": joints,
        "joint_state_bytes": len(payload),
        "iterations": iterations,
        "batches": batches,
        "ours": ours,
        "rosbags": rosbags,
        "speedup": None if rosbags is None else rosbags["tick_us"] / ours["tick_us"],
    }
