"""XCDR1 (plain CDR) kernels: the few reads and writes ROS 2 messages need, little-endian only.

A ROS 2 payload on rmw_zenoh is a 4-byte encapsulation header followed by the message in
plain CDR (XCDR1). The header ``00 01 <options>`` says "CDR, little-endian"; ``00 00`` is
big-endian CDR, which this codec refuses (:class:`CdrError`): every ROS 2 platform is
little-endian and Fast-CDR writes the host's byte order, so a big-endian payload only comes
from a foreign encoder. The two option bytes are ignored, as Fast-CDR ignores them.

Alignment is relative to the first byte after the header: a primitive of size ``a`` starts at
a body offset that is a multiple of ``a`` (doubles at multiples of 8). An empty sequence is
its 4-byte count only; its elements' alignment is not applied (Fast-CDR and rosbags agree).
A string is a uint32 length counting the terminating NUL, its UTF-8 bytes and the NUL; a
length of 0 is read as the empty string (Fast-CDR accepts it), a missing NUL is refused.

Positions below are absolute offsets into the whole buffer (header included): the body
starts at 4, so 4-alignment is the same in both, and 8-alignment means ``pos % 8 == 4``.

Every read checks its bounds before it allocates, so a huge count in a short buffer is a
:class:`CdrError` at once, and no other exception leaves this module for malformed input.
"""

from __future__ import annotations

import struct

import numpy as np

#: The encapsulation header this codec writes: CDR (XCDR1), little-endian, no options.
HEADER = b"\x00\x01\x00\x00"

U32 = struct.Struct("<I")
_F64 = np.dtype("<f8")
#: Trailing bytes tolerated after the last field: at most 3, all zero (padding to 4).
MAX_TRAILING_PADDING = 3


class CdrError(ValueError):
    """A payload is not a valid message of the expected type (one-line reason)."""


def check_header(buf: bytes) -> None:
    """Refuse a buffer without a little-endian plain-CDR encapsulation header."""
    if len(buf) < 4:
        raise CdrError(f"payload of {len(buf)} bytes is shorter than the 4-byte CDR header")
    if buf[0] != 0 or buf[1] != 1:
        if buf[0] == 0 and buf[1] == 0:
            raise CdrError("big-endian CDR (header 00 00) is not supported; ROS 2 sends little-endian 00 01")
        raise CdrError(
            f"unsupported CDR encapsulation {buf[0]:02x} {buf[1]:02x} (expected 00 01, plain CDR little-endian)"
        )


def align4(pos: int) -> int:
    """The next 4-aligned position (the body starts at 4, a multiple of 4)."""
    return (pos + 3) & ~3


def align8(pos: int) -> int:
    """The next position that is 8-aligned relative to the body (absolute ``pos % 8 == 4``)."""
    return ((pos + 3) & ~7) + 4


def read_u32(buf: bytes, pos: int, what: str) -> tuple[int, int]:
    """A uint32 at the next 4-aligned position: ``(value, position after it)``."""
    pos = (pos + 3) & ~3
    if pos + 4 > len(buf):
        raise CdrError(f"truncated: {what} at byte {pos} past the end ({len(buf)} bytes)")
    return U32.unpack_from(buf, pos)[0], pos + 4


def read_string(buf: bytes, pos: int, what: str) -> tuple[str, int]:
    """A CDR string at the next 4-aligned position: ``(text, position after its NUL)``."""
    length, pos = read_u32(buf, pos, what)
    if length == 0:
        return "", pos
    end = pos + length
    if end > len(buf):
        raise CdrError(f"truncated: {what} of {length} bytes at byte {pos}, {len(buf) - pos} left")
    if buf[end - 1] != 0:
        raise CdrError(f"{what} is not NUL-terminated")
    try:
        return buf[pos : end - 1].decode("utf-8"), end
    except UnicodeDecodeError:
        raise CdrError(f"{what} is not valid UTF-8") from None


def read_string_sequence(buf: bytes, pos: int, what: str) -> tuple[list[str], int]:
    """A ``sequence<string>``: ``(list of texts, position after the last one)``."""
    count, pos = read_u32(buf, pos, f"{what} count")
    if count * 4 > len(buf) - pos:  # every string needs at least its 4-byte length
        raise CdrError(f"{what} count {count} does not fit in the {len(buf) - pos} bytes left")
    out = []
    for i in range(count):
        text, pos = read_string(buf, pos, f"{what}[{i}]")
        out.append(text)
    return out, pos


def read_float64_sequence(buf: bytes, pos: int, what: str) -> tuple[np.ndarray, int]:
    """A ``sequence<float64>`` as a new writable array: ``(values, position after them)``."""
    count, pos = read_u32(buf, pos, f"{what} count")
    if count == 0:
        return np.empty(0, dtype=np.float64), pos
    start = ((pos + 3) & ~7) + 4
    end = start + 8 * count
    if end > len(buf):
        raise CdrError(
            f"truncated: {what} count {count} needs {8 * count} bytes at byte {start}, {max(len(buf) - start, 0)} left"
        )
    return np.frombuffer(buf, dtype=_F64, count=count, offset=start).copy(), end


def check_end(buf: bytes, pos: int) -> None:
    """Refuse bytes after the last field, except up to 3 zero bytes of padding."""
    extra = len(buf) - pos
    if extra == 0:
        return
    if extra > MAX_TRAILING_PADDING or any(buf[pos:]):
        raise CdrError(f"{extra} unexpected bytes after the end of the message")


# -- writing: a bytearray that starts with the header, so len(out) is the absolute position ------


def pad4(out: bytearray) -> None:
    """Zero bytes up to the next 4-aligned position."""
    out += b"\x00" * (-len(out) & 3)


def pad8(out: bytearray) -> None:
    """Zero bytes up to the next position 8-aligned relative to the body."""
    out += b"\x00" * ((4 - len(out)) & 7)


def write_u32(out: bytearray, value: int, what: str) -> None:
    """A uint32 at the next 4-aligned position."""
    if not 0 <= value <= 0xFFFFFFFF:
        raise CdrError(f"{what} {value} does not fit in a uint32")
    pad4(out)
    out += U32.pack(value)


def write_string(out: bytearray, text: str, what: str) -> None:
    """A CDR string (length with NUL, UTF-8 bytes, NUL) at the next 4-aligned position."""
    if not isinstance(text, str):
        raise CdrError(f"{what} must be a str, got {type(text).__name__}")
    try:
        data = text.encode("utf-8")
    except UnicodeEncodeError:
        raise CdrError(f"{what} cannot be encoded as UTF-8") from None
    write_u32(out, len(data) + 1, what)
    out += data
    out += b"\x00"


def write_string_sequence(out: bytearray, texts, what: str) -> None:
    """A ``sequence<string>``."""
    texts = list(texts)
    write_u32(out, len(texts), f"{what} count")
    for i, text in enumerate(texts):
        write_string(out, text, f"{what}[{i}]")


def as_float64(values, what: str) -> np.ndarray:
    """``values`` as a contiguous 1-D little-endian float64 array (NaN and inf allowed)."""
    try:
        array = np.ascontiguousarray(values, dtype=_F64)
    except (TypeError, ValueError) as error:
        raise CdrError(f"{what} must be numbers: {error}") from None
    if array.ndim != 1:
        raise CdrError(f"{what} must be one-dimensional, got shape {array.shape}")
    return array


def write_float64_sequence(out: bytearray, values: np.ndarray, what: str) -> None:
    """A ``sequence<float64>`` (``values`` from :func:`as_float64`)."""
    write_u32(out, values.size, f"{what} count")
    if values.size:
        pad8(out)
        out += values.tobytes()
