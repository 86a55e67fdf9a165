"""MCAP chunk encoding: each message's JSON, the chunk in progress, its message indexes.

Small stateless kernels (the per-channel encoders, ``message_index``, ``publisher_seq``)
beside one stateful object, :class:`ChunkBuilder`, the chunk the recorder is filling. The
recorder (:mod:`server.recording.recorder`) decides when a chunk is finished; the segments
(:mod:`server.recording.segments`) store finished chunks.
"""

from __future__ import annotations

import json
import math
import struct
import time
import zlib
from dataclasses import dataclass

import orjson
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Chunk

from server.recording import channels

MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_OP_MESSAGE = int(Opcode.MESSAGE)
_SEQ_KEY = b'"seq":'


@dataclass
class ChunkRef:
    """Where one finished chunk (Chunk record + its MessageIndex records) lies in a segment."""

    offset: int
    chunk_length: int
    index_offsets: dict[int, int]  # channel id -> offset of its MessageIndex, from the chunk start
    index_length: int
    start: int
    end: int
    compressed_size: int
    uncompressed_size: int
    counts: dict[int, int]

    @property
    def length(self) -> int:
        return self.chunk_length + self.index_length

    @property
    def messages(self) -> int:
        return sum(self.counts.values())


def json_default(value):
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars
    if tolist is not None:
        return tolist()
    dump = getattr(value, "model_dump", None)  # pydantic models
    if dump is not None:
        return dump(mode="json", exclude_none=True)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def message_index(channel_id: int, flat: list[int]) -> bytes:
    """A MessageIndex record (``mcap.records.MessageIndex.write``'s bytes) from the flat list
    ``[log time, offset, ...]``, packed in one call (the chunk's index is built under the
    interpreter lock: one ``struct.pack`` per entry held it for milliseconds)."""
    body = struct.pack(f"<HI{len(flat)}Q", channel_id, 8 * len(flat), *flat)
    return struct.pack("<BQ", Opcode.MESSAGE_INDEX, len(body)) + body


def dumps(obj) -> bytes:
    # json, not orjson: a NaN must be refused (counted), not written as null
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=json_default).encode("utf-8")


def as_dict(payload) -> dict:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return orjson.loads(payload)
    if hasattr(payload, "model_dump"):
        return payload.model_dump(mode="json", exclude_none=True)
    return dict(payload)


def publisher_seq(payload) -> int | None:
    """The publisher's ``seq`` of a state or command (JSON bytes, dict or model), None if absent.

    On bytes a search and one ``int`` (the sim writes ``"seq":%d`` right after ``"v":1``), not
    a JSON parse: this runs for every state the service records.
    """
    if type(payload) is bytes:
        i = payload.find(_SEQ_KEY, 0, 64)
        if i < 0:
            return None
        i += len(_SEQ_KEY)
        j = payload.find(b",", i, i + 24)
        try:
            return int(payload[i:j])
        except ValueError:
            return None
    seq = payload.get("seq") if isinstance(payload, dict) else getattr(payload, "seq", None)
    return seq if type(seq) is int else None


def encode_plain(payload) -> bytes:
    if type(payload) is bytes:  # the JSON bytes as published (states, commands): written as they are
        return payload
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    if hasattr(payload, "model_dump_json"):
        return payload.model_dump_json(exclude_none=True).encode("utf-8")
    return dumps(payload)


def encode_telemetry(payload) -> bytes:
    msg = as_dict(payload)
    c_y = msg.get("c_y") or []
    norm = math.hypot(*map(float, c_y))
    if not math.isfinite(norm):
        raise ValueError(f"|C_y| is not finite: {norm!r}")
    msg["c_y_norm"] = norm
    if isinstance(payload, (bytes, bytearray, memoryview)):
        # parsed by orjson, which refuses NaN and infinity: every number is finite, so the fast
        # encoder cannot write one as null (it is 5x faster than json.dumps, per sample at 50 Hz)
        return orjson.dumps(msg)
    return dumps(msg)


def encode_gesture(payload) -> bytes:
    gesture, source = payload
    return dumps({**as_dict(gesture), "source": source})


def encode_event(payload) -> bytes:
    kind, detail = payload
    return dumps({"kind": str(kind), "detail": detail if detail is not None else {}})


def encode_object(payload) -> bytes:
    """A dict written as it is (missed states, session configuration): NaN refused."""
    return dumps(payload)


#: The encoder of each channel's payloads.
ENCODERS = {
    channels.STATE: encode_plain,
    channels.COMMAND: encode_plain,
    channels.TELEMETRY: encode_telemetry,
    channels.GESTURE: encode_gesture,
    channels.EVENTS: encode_event,
    channels.STATE_MISSED: encode_object,
    channels.CONFIGURATION: encode_object,
}


class ChunkBuilder:
    """The records of the chunk in progress and their message indexes (not thread-safe: the
    recorder's lock guards it)."""

    def __init__(self, n_channels: int):
        self.buf = bytearray()
        self.indices: dict[int, list[int]] = {}  # channel id -> [log time, offset, log time, ...]
        self.start = self.end = 0
        self.messages = 0
        self.opened = 0.0  # monotonic time of its first message
        self._sequence = [0] * (n_channels + 1)

    def __len__(self) -> int:
        return len(self.buf)

    def add(self, channel_id: int, log_time: int, data: bytes, sequence: int | None = None) -> None:
        """One Message record; ``sequence`` the publisher's (else a per-channel counter)."""
        buf = self.buf
        if self.messages == 0:
            self.start = self.end = log_time
            self.opened = time.monotonic()
        if sequence is None:
            sequence = self._sequence[channel_id] = (self._sequence[channel_id] + 1) & 0xFFFFFFFF
        else:
            sequence &= 0xFFFFFFFF
        self.indices.setdefault(channel_id, []).extend((log_time, len(buf)))
        # one Message record (opcode, length, channel, sequence, log and publish time, data)
        buf += _MESSAGE_HEAD.pack(_OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, log_time)
        buf += data
        if log_time < self.start:
            self.start = log_time
        elif log_time > self.end:
            self.end = log_time
        self.messages += 1

    def finish(self, compressor) -> tuple[bytes, ChunkRef] | None:
        """The compressed Chunk record with its MessageIndex records, and where they lie
        (``offset`` 0: the segment sets it); the builder is empty again. None if it was empty."""
        if self.messages == 0:
            return None
        data = bytes(self.buf)
        compressed = compressor.compress(data)
        rb = RecordBuilder()
        Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=self.start,
            message_end_time=self.end,
            uncompressed_crc=zlib.crc32(data),
            uncompressed_size=len(data),
        ).write(rb)
        chunk_length = rb.count
        index_offsets, counts = {}, {}
        for cid in sorted(self.indices):
            flat = self.indices[cid]
            index_offsets[cid] = rb.count
            counts[cid] = len(flat) // 2
            rb.write(message_index(cid, flat))
        blob = rb.end()
        ref = ChunkRef(
            offset=0,
            chunk_length=chunk_length,
            index_offsets=index_offsets,
            index_length=len(blob) - chunk_length,
            start=self.start,
            end=self.end,
            compressed_size=len(compressed),
            uncompressed_size=len(data),
            counts=counts,
        )
        self.buf = bytearray()
        self.indices = {}
        self.messages = 0
        return blob, ref
