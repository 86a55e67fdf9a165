"""The attachment rmw_zenoh puts on every sample: sequence number, source timestamp, publisher GID.

rmw_zenoh drops a sample without one. Two forms exist, both zenoh-ext serializations
(``attachment_helpers.cpp``):

* **33 bytes** (rmw_zenoh 0.6 / Kilted, Rolling, and Jazzy from 0.2.4 on; what we write):
  int64 LE sequence number, int64 LE source timestamp (ns since the epoch, system clock),
  then the GID as a zenoh-ext sequence: its LEB128 length (``0x10``) and 16 bytes;
* **77 bytes** (Jazzy 0.2.0-0.2.3): the same three values, each after its label as a zenoh-ext
  string (LEB128 length, UTF-8): ``"sequence_number"``, ``"source_timestamp"``, ``"source_gid"``.

A publisher's sequence number starts at 1 and counts every sample it puts.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = ["AttachmentError", "Attachment", "encode_attachment", "decode_attachment", "GID_SIZE"]

#: ``RMW_GID_STORAGE_SIZE``.
GID_SIZE = 16

_SHORT = struct.Struct("<qqB16s")  # 33 bytes
_LABELLED = struct.Struct("<B15sqB16sqB10sB16s")  # 77 bytes
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


class AttachmentError(ValueError):
    """An attachment that is neither of rmw_zenoh's forms (one-line reason)."""


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to a sample.

    Parameters
    ----------
    sequence_number : int
        The publisher's count of samples, from 1.
    source_timestamp_ns : int
        When it was published, ns since the epoch (the publisher's system clock).
    gid : bytes
        The publisher's 16-byte GID (``server.rmw_zenoh.graph.gid_of`` its liveliness token).
    """

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def __post_init__(self) -> None:
        if not isinstance(self.gid, bytes) or len(self.gid) != GID_SIZE:
            raise AttachmentError(f"gid must be {GID_SIZE} bytes, got {self.gid!r}")
        for what in ("sequence_number", "source_timestamp_ns"):
            value = getattr(self, what)
            if not isinstance(value, int) or not _INT64_MIN <= value <= _INT64_MAX:
                raise AttachmentError(f"{what} must be an int64, got {value!r}")


def encode_attachment(a: Attachment) -> bytes:
    """The 33-byte form."""
    return _SHORT.pack(a.sequence_number, a.source_timestamp_ns, GID_SIZE, a.gid)


def decode_attachment(buf) -> Attachment:
    """Either form (33 or 77 bytes); :class:`AttachmentError` for anything else."""
    try:
        buf = memoryview(buf).tobytes()  # not bytes(buf): bytes(33) would be 33 zero bytes
    except TypeError:
        raise AttachmentError(f"attachment must be bytes-like, got {type(buf).__name__}") from None
    if len(buf) == _SHORT.size:
        seq, stamp, n, gid = _SHORT.unpack(buf)
        if n != GID_SIZE:
            raise AttachmentError(f"attachment GID length is {n}, expected {GID_SIZE}")
        return Attachment(seq, stamp, gid)
    if len(buf) == _LABELLED.size:
        n1, l1, seq, n2, l2, stamp, n3, l3, n4, gid = _LABELLED.unpack(buf)
        if (n1, l1, n2, l2, n3, l3, n4) != (15, b"sequence_number", 16, b"source_timestamp", 10, b"source_gid", 16):
            raise AttachmentError(
                "77-byte attachment without rmw_zenoh's labels (sequence_number, source_timestamp, source_gid)"
            )
        return Attachment(seq, stamp, gid)
    raise AttachmentError(f"attachment of {len(buf)} bytes is neither rmw_zenoh form (33 or 77 bytes)")
