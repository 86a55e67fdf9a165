"""``bench ros2-codec``: the ROS 2 driver's per-tick codec work, ours against rosbags'.

One control tick of the ROS 2 driver decodes the robot's ``JointState`` and encodes one
``Float64MultiArray`` command. Both codecs run in this process on the same messages, in
alternating batches; the figures are the median (and best) over batches of the microseconds
per operation. rosbags (a test dependency) is measured when it is installed, otherwise its
entry is null.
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


def _time_us(fn, iterations: int) -> float:
    """Microseconds per call of ``fn`` over ``iterations`` calls."""
    start = time.perf_counter_ns()
    for _ in range(iterations):
        fn()
    return (time.perf_counter_ns() - start) / iterations / 1000.0


def _sample(joints: int) -> tuple[JointState, np.ndarray]:
    state = JointState(
        stamp_ns=time.time_ns(),
        frame_id="base_link",
        name=[f"joint_{i + 1}" for i in range(joints)],
        position=np.linspace(-1.0, 1.0, joints),
        velocity=np.linspace(0.0, 0.3, joints),
        effort=np.linspace(1.0, 2.0, joints),
    )
    return state, np.linspace(-0.5, 0.5, joints)


def _rosbags_calls(payload: bytes, command: np.ndarray):
    """rosbags' decode and encode of the same messages, or None without rosbags."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        return None
    ts = get_typestore(Stores.ROS2_JAZZY)
    layout = ts.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
    cmd = ts.types[FLOAT64_MULTI_ARRAY.name](layout=layout, data=command)
    same = (
        bytes(ts.serialize_cdr(cmd, FLOAT64_MULTI_ARRAY.name)) == encode_float64_multi_array(command)
        and bytes(ts.serialize_cdr(ts.deserialize_cdr(payload, JOINT_STATE.name), JOINT_STATE.name)) == payload
    )
    return (
        lambda: ts.deserialize_cdr(payload, JOINT_STATE.name),
        lambda: ts.serialize_cdr(cmd, FLOAT64_MULTI_ARRAY.name),
        same,
    )


def _figures(decode: list[float], encode: list[float]) -> dict:
    tick = [d + e for d, e in zip(decode, encode)]
    return {
        "decode_joint_state_us": float(np.median(decode)),
        "encode_float64_multi_array_us": float(np.median(encode)),
        "tick_us": float(np.median(tick)),
        "best_tick_us": float(min(tick)),
    }


def ros2_codec_benchmark(joints: int = 7, iterations: int = 2000, batches: int = 15) -> dict:
    """Median (and best) microseconds of decode JointState(joints) + encode Float64MultiArray(joints).

    The batches of both codecs alternate, so both see the same load on a shared machine: their
    ratio is the steadier figure, the best batch the closest to an idle machine's.
    """
    if not 1 <= joints <= 1000:
        raise ValueError(f"joints must be from 1 to 1000, got {joints}")
    state, command = _sample(joints)
    payload = encode_joint_state(state)
    theirs = _rosbags_calls(payload, command)
    small = max(iterations // 10, 10)  # rosbags is several times slower: fewer calls per batch
    times = {"ours_decode": [], "ours_encode": [], "rosbags_decode": [], "rosbags_encode": []}
    for _ in range(batches):
        times["ours_decode"].append(_time_us(lambda: decode_joint_state(payload), iterations))
        times["ours_encode"].append(_time_us(lambda: encode_float64_multi_array(command), iterations))
        if theirs is not None:
            times["rosbags_decode"].append(_time_us(theirs[0], small))
            times["rosbags_encode"].append(_time_us(theirs[1], small))
    ours = _figures(times["ours_decode"], times["ours_encode"])
    rosbags = None
    if theirs is not None:
        rosbags = {**_figures(times["rosbags_decode"], times["rosbags_encode"]), "same_bytes": theirs[2]}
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
