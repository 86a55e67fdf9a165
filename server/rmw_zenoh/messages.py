"""The ROS 2 messages dmp-coach exchanges with a ros2_control robot, and their CDR codec.

``sensor_msgs/msg/JointState`` (from ``joint_state_broadcaster``), ``std_msgs/msg/Float64MultiArray``
(to ``forward_command_controller``'s ``~/commands``) and ``std_msgs/msg/String``
(``robot_description``). The layouts are fixed, so each codec is a handful of ``struct`` and
``numpy.frombuffer`` calls (``server.rmw_zenoh.cdr``), byte for byte what rosbags' and
Fast-CDR's serializers write, several times faster than a generic codec (``dmp-coach bench
ros2-codec``).

Policies (docs/ros2.md):

* decoding accepts ``bytes``, ``bytearray`` or ``memoryview``; anything malformed is a
  :class:`CdrError` with a one-line reason, never another exception;
* NaN and infinities pass through both ways: the codec is not where values are judged;
* a JointState's ``position``, ``velocity`` and ``effort`` each have one value per name or
  none (the message's own contract); other lengths are a :class:`CdrError`;
* up to 3 zero bytes of padding after the message are accepted, anything else trailing is not;
* the decoded arrays are new, writable float64 arrays (no view on the payload).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from server.rmw_zenoh.cdr import (
    HEADER,
    CdrError,
    as_float64,
    check_end,
    check_header,
    read_float64_sequence,
    read_string,
    read_string_sequence,
    read_u32,
    write_float64_sequence,
    write_string,
    write_string_sequence,
)

__all__ = [
    "CdrError",
    "MessageType",
    "JOINT_STATE",
    "FLOAT64_MULTI_ARRAY",
    "STRING",
    "JointState",
    "encode_joint_state",
    "decode_joint_state",
    "encode_float64_multi_array",
    "decode_float64_multi_array",
    "encode_string",
    "decode_string",
]

_NS = 1_000_000_000
_STAMP = struct.Struct("<iI")
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


@dataclass(frozen=True)
class MessageType:
    """A ROS 2 message type as rmw_zenoh names it on the wire.

    Parameters
    ----------
    name : str
        ROS 2 name, ``"sensor_msgs/msg/JointState"``.
    type_hash : str
        Its RIHS01 type hash, ``"RIHS01_<64 lowercase hex>"`` (REP 2011).
    """

    name: str
    type_hash: str

    def __post_init__(self) -> None:
        parts = self.name.split("/")
        if len(parts) != 3 or not all(parts) or parts[1] not in ("msg", "srv", "action"):
            raise ValueError(f"message type {self.name!r} is not of the form package/msg/Name")
        h = self.type_hash
        if not (h.startswith("RIHS01_") and len(h) == 71 and all(c in "0123456789abcdef" for c in h[7:])):
            raise ValueError(f"type hash {h!r} is not RIHS01_ followed by 64 lowercase hex digits")

    @property
    def dds_name(self) -> str:
        """The DDS-mangled name in keys and tokens: ``"sensor_msgs::msg::dds_::JointState_"``."""
        package, kind, name = self.name.split("/")
        return f"{package}::{kind}::dds_::{name}_"


# The hashes are rosbags' hash_rihs01 (the same in Humble, Jazzy and Kilted; tests check them).
JOINT_STATE = MessageType(
    "sensor_msgs/msg/JointState", "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
)
FLOAT64_MULTI_ARRAY = MessageType(
    "std_msgs/msg/Float64MultiArray", "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f"
)
STRING = MessageType("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")


def _empty() -> np.ndarray:
    return np.empty(0, dtype=np.float64)


@dataclass(slots=True)
class JointState:
    """``sensor_msgs/msg/JointState``; the header's stamp as integer nanoseconds since the epoch."""

    stamp_ns: int = 0
    frame_id: str = ""
    name: list[str] = field(default_factory=list)
    position: np.ndarray = field(default_factory=_empty)
    velocity: np.ndarray = field(default_factory=_empty)
    effort: np.ndarray = field(default_factory=_empty)


def _check_lengths(n_names: int, position, velocity, effort) -> None:
    for what, values in (("position", position), ("velocity", velocity), ("effort", effort)):
        if values.size not in (0, n_names):
            raise CdrError(f"JointState {what} has {values.size} values for {n_names} names (one per name, or none)")


def encode_joint_state(msg: JointState) -> bytes:
    """The CDR payload (header included) of a JointState; :class:`CdrError` if it cannot be one."""
    position = as_float64(msg.position, "position")
    velocity = as_float64(msg.velocity, "velocity")
    effort = as_float64(msg.effort, "effort")
    names = list(msg.name)
    _check_lengths(len(names), position, velocity, effort)
    try:
        sec, nanosec = divmod(int(msg.stamp_ns), _NS)
    except (TypeError, ValueError):
        raise CdrError(f"stamp_ns must be an integer, got {msg.stamp_ns!r}") from None
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise CdrError(f"stamp_ns {msg.stamp_ns} is outside builtin_interfaces/Time (int32 seconds)")
    out = bytearray(HEADER)
    out += _STAMP.pack(sec, nanosec)
    write_string(out, msg.frame_id, "frame_id")
    write_string_sequence(out, names, "name")
    write_float64_sequence(out, position, "position")
    write_float64_sequence(out, velocity, "velocity")
    write_float64_sequence(out, effort, "effort")
    return bytes(out)


def _as_bytes(buf) -> bytes:
    if type(buf) is bytes:
        return buf
    try:
        return memoryview(buf).tobytes()  # not bytes(buf): bytes(12) would be 12 zero bytes
    except TypeError:
        raise CdrError(f"payload must be bytes-like, got {type(buf).__name__}") from None


def decode_joint_state(buf) -> JointState:
    """A JointState from its CDR payload (bytes or memoryview); :class:`CdrError` when malformed."""
    if type(buf) is not bytes:
        buf = _as_bytes(buf)
    try:
        layout = _last_layout
        if len(buf) == layout[0] and buf.startswith(layout[1], 12) and buf[0] == 0 and buf[1] == 1:
            msg = _decode_same_layout(buf, layout)
            if msg is not None:
                return msg
        msg = _decode_joint_state_fast(buf)
    except (_Slow, struct.error, IndexError, ValueError):
        # the careful decoder names what is wrong (or decodes what the fast path did not)
        return _decode_joint_state_careful(buf)
    return msg


class _Slow(Exception):
    """The fast path met something it does not handle: the careful decoder takes over."""


_HEAD = struct.Struct("<iII")  # stamp sec, nanosec, frame_id length
_u32_at = struct.Struct("<I").unpack_from
_f64 = np.dtype("<f8")
_EMPTY = np.empty(0, dtype=np.float64)
_EMPTY.flags.writeable = False  # one shared empty array: nothing to write into anyway
# The last name block seen (its bytes from the count on) and its names: a robot sends the same
# names in every state, so comparing bytes replaces decoding them. Swapped as one tuple.
_last_names: tuple[bytes, tuple[str, ...]] = (b"", ())
# The last usual state's layout: (payload length, its bytes from offset 12 up to the first
# position value: frame_id, names, position count and padding; n; that offset; frame_id;
# names; the unpack of its stamp and counts). A state of the same length with the same bytes there and n velocities and efforts
# has every field at the same place: only its stamp and values are read.
_last_layout: tuple = (-1, b"", 0, 0, "", (), None)


def _decode_same_layout(buf: bytes, layout: tuple) -> JointState | None:
    """A state laid out as the last usual one (the caller compared length and prefix)."""
    _, _, n, start, frame_id, names, stamp_and_counts = layout
    sec, nanosec, n_velocity, n_effort = stamp_and_counts(buf)
    if nanosec >= _NS or n_velocity != n or n_effort != n:
        return None
    rows = np.ndarray((3, n), _f64, bytearray(buf), start, (8 * (n + 1), 8))
    return JointState(sec * _NS + nanosec, frame_id, list(names), rows[0], rows[1], rows[2])


def _stamp_and_counts(n: int, start: int):
    """One ``unpack_from`` reading the stamp and the velocity and effort counts of a usual state
    of ``n`` joints whose positions start at ``start``."""
    return struct.Struct(f"<4xiI{start + 8 * n - 12}xI{8 * n + 4}xI").unpack_from


def _decode_joint_state_fast(buf: bytes) -> JointState:
    """The common case in few calls; raises on anything unusual, without judging it."""
    global _last_names, _last_layout
    if buf[0] != 0 or buf[1] != 1:
        raise _Slow
    sec, nanosec, length = _HEAD.unpack_from(buf, 4)
    end = 16 + length
    if not length or buf[end - 1] or nanosec >= _NS:
        raise _Slow
    frame_id = buf[16 : end - 1].decode("utf-8")
    p = (end + 3) & ~3
    block, cached = _last_names
    if block and buf.startswith(block, p):
        names = list(cached)
        p += len(block)
    else:
        start = p
        (count,) = _u32_at(buf, p)
        if count * 4 > len(buf) - p:
            raise _Slow
        p += 4
        names = []
        for _ in range(count):
            p = (p + 3) & ~3
            (length,) = _u32_at(buf, p)
            end = p + 4 + length
            if not length or buf[end - 1]:
                raise _Slow
            names.append(buf[p + 4 : end - 1].decode("utf-8"))
            p = end
        _last_names = (buf[start:p], tuple(names))
    # one writable copy of the payload; the arrays are views on it, not on zenoh's buffer
    owned = bytearray(buf)
    n = len(names)
    p = (p + 3) & ~3
    start = ((p + 7) & ~7) + 4  # where the position values start when there are n of them
    if (
        n
        and len(buf) == start + 8 * (3 * n + 2)
        and _u32_at(buf, p)[0] == n
        and _u32_at(buf, start + 8 * n)[0] == n
        and _u32_at(buf, start + 16 * n + 8)[0] == n
    ):
        # the usual state: n positions, velocities and efforts, each run of values 8 bytes
        # (its successor's count and padding) before the next: one strided view, three rows
        rows = np.ndarray((3, n), _f64, owned, start, (8 * (n + 1), 8))
        position, velocity, effort = rows[0], rows[1], rows[2]
        if _last_layout[:4] != (len(buf), buf[12:start], n, start):
            _last_layout = (len(buf), buf[12:start], n, start, frame_id, tuple(names), _stamp_and_counts(n, start))
    else:
        position, p = _view(owned, p)
        velocity, p = _view(owned, p)
        effort, p = _view(owned, p)
        if p != len(buf) or position.size not in (0, n) or velocity.size not in (0, n) or effort.size not in (0, n):
            raise _Slow
    return JointState(sec * _NS + nanosec, frame_id, names, position, velocity, effort)


def _view(owned: bytearray, p: int) -> tuple[np.ndarray, int]:
    """A float64 sequence at ``p`` (4-aligned or not) as a view on ``owned``."""
    p = (p + 3) & ~3
    (count,) = _u32_at(owned, p)
    if not count:
        return _EMPTY, p + 4
    p = ((p + 7) & ~7) + 4
    return np.frombuffer(owned, _f64, count, p), p + 8 * count


def _decode_joint_state_careful(buf: bytes) -> JointState:
    """Field by field with a reason for every refusal."""
    check_header(buf)
    if len(buf) < 12:
        raise CdrError(f"truncated: JointState stamp needs 8 bytes, {len(buf) - 4} left")
    sec, nanosec = _STAMP.unpack_from(buf, 4)
    if nanosec >= _NS:
        raise CdrError(f"JointState stamp nanosec {nanosec} is not below 1e9")
    frame_id, pos = read_string(buf, 12, "frame_id")
    names, pos = read_string_sequence(buf, pos, "name")
    position, pos = read_float64_sequence(buf, pos, "position")
    velocity, pos = read_float64_sequence(buf, pos, "velocity")
    effort, pos = read_float64_sequence(buf, pos, "effort")
    check_end(buf, pos)
    _check_lengths(len(names), position, velocity, effort)
    return JointState(sec * _NS + nanosec, frame_id, names, position, velocity, effort)


# Float64MultiArray with an empty layout: header, dim count 0, data_offset 0, then the data.
_F64MA_PREFIX = HEADER + b"\x00" * 8
_U32_PAD = struct.Struct("<I4x")


def encode_float64_multi_array(values) -> bytes:
    """The CDR payload of a Float64MultiArray with an empty layout (no dims, data_offset 0).

    That is what ``forward_command_controller`` expects: it reads ``data`` only.
    """
    data = as_float64(values, "data")
    if data.size == 0:
        return _F64MA_PREFIX + b"\x00\x00\x00\x00"
    # data's count is at body offset 8; its doubles start at body offset 16 (4 bytes of padding)
    return b"".join((_F64MA_PREFIX, _U32_PAD.pack(data.size), data.tobytes()))


def decode_float64_multi_array(buf) -> np.ndarray:
    """The ``data`` of a Float64MultiArray payload (its layout is read, checked and dropped)."""
    buf = _as_bytes(buf)
    check_header(buf)
    pos = 4
    n_dims, pos = read_u32(buf, pos, "layout.dim count")
    if n_dims * 12 > len(buf) - pos:  # a dimension: label (>= 4 bytes), size, stride
        raise CdrError(f"layout.dim count {n_dims} does not fit in the {len(buf) - pos} bytes left")
    for i in range(n_dims):
        _, pos = read_string(buf, pos, f"layout.dim[{i}].label")
        _, pos = read_u32(buf, pos, f"layout.dim[{i}].size")
        _, pos = read_u32(buf, pos, f"layout.dim[{i}].stride")
    _, pos = read_u32(buf, pos, "layout.data_offset")
    data, pos = read_float64_sequence(buf, pos, "data")
    check_end(buf, pos)
    return data


def encode_string(text: str) -> bytes:
    """The CDR payload of a ``std_msgs/msg/String``."""
    out = bytearray(HEADER)
    write_string(out, text, "data")
    return bytes(out)


def decode_string(buf) -> str:
    """The text of a ``std_msgs/msg/String`` payload."""
    buf = _as_bytes(buf)
    check_header(buf)
    text, pos = read_string(buf, 4, "data")
    check_end(buf, pos)
    return text
