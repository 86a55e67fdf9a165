"""Record a coaching session to MCAP, bounded on disk, downloadable while it records.

The control thread calls :class:`SessionRecorder`'s ``state`` / ``command`` / ``telemetry`` /
``gesture`` / ``event`` at up to 500 Hz; each call only appends a tuple to a bounded queue
(O(1), never blocks, never raises: a full queue drops the message and counts it). The queued
messages are encoded as JSON into MCAP chunks of about ``CHUNK_BYTES`` (or ``CHUNK_SECONDS`` of
data); a writer thread compresses each finished chunk (zstd) and appends it, with its message
indexes, to the current *segment* file of the session's directory. Who encodes: the writer
thread by default; in the service, the scheduler, in the slack after each tick
(``encode_in_writer=False``, :meth:`SessionRecorder.encode_pending`), so that no other Python
thread holds the interpreter lock while the control thread needs it.

Bounded on disk: a segment is closed at ``cap_bytes / SEGMENTS_PER_CAP``; when the segments
together exceed ``cap_bytes`` the oldest are deleted, and their chunks and messages counted
(``dropped_chunks``, ``dropped_chunk_messages``).

Downloads while recording: :meth:`SessionRecorder.open_snapshot` finishes the chunk in
progress and freezes the list of chunks kept; the snapshot is a complete MCAP file built on
the fly from a prefix (magic, header, schemas, channels, metadata), the chunk bytes read from
the segment files, and a summary section (schemas, channels, statistics, chunk and metadata
indexes, footer) computed for exactly those chunks. Segments a snapshot uses are not deleted
until it is released (its last byte read, or idle for ``SNAPSHOT_TTL_S``). :func:`recording_chunk`
serves one byte range of a snapshot to the service's RPC (``recording.get``).

Log time of every message is the wall-clock time ``t`` given by the caller (ns since the Unix
epoch); the payload's own ``t`` (session / robot clock) is kept inside the message.
"""

from __future__ import annotations

import base64
import collections
import json
import logging
import math
import os
import shutil
import struct
import threading
import time
import uuid
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import orjson
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from server.recording import channels
from server.wire.keys import valid_id
from server.wire.protocol import ProtocolError

log = logging.getLogger(__name__)

MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_OP_MESSAGE = int(Opcode.MESSAGE)

#: Disk cap of one session's recording (segments together), bytes.
DEFAULT_CAP_BYTES = 64 * 1024 * 1024
#: Segments per cap: the granularity of what is dropped when the cap is reached.
SEGMENTS_PER_CAP = 8
#: A chunk is finished at this many uncompressed bytes ...
CHUNK_BYTES = 512 * 1024
#: ... or when its oldest message is this old (wall clock of the writer), seconds.
CHUNK_SECONDS = 5.0
#: Messages waiting for the writer, at most (about 10 s of a 500 Hz session).
QUEUE_LIMIT = 20_000
#: Messages the writer encodes per turn before letting a snapshot in.
DRAIN_BATCH = 2_000
#: The writer's poll period when the queue is empty, seconds.
POLL_S = 0.1
#: Without ``encode_in_writer``, the writer wakes at least this often (time-based chunk ends), s.
WRITER_WAKE_S = 1.0
#: A snapshot nobody read for this long is released, seconds.
SNAPSHOT_TTL_S = 120.0
#: Snapshots alive at once (the oldest is released when another is opened).
MAX_SNAPSHOTS = 4
#: Largest byte range one ``recording.get`` returns (base64 of it fits a 1 MiB RPC reply).
MAX_RANGE_BYTES = 512 * 1024
ZSTD_LEVEL = 3


class RecordingClosed(RuntimeError):
    """The recorder was closed."""


@dataclass
class _ChunkRef:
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


@dataclass
class _Segment:
    number: int
    path: Path
    size: int = 0
    chunks: list[_ChunkRef] = field(default_factory=list)
    pins: int = 0
    file: Any = None


@dataclass
class _Snapshot:
    id: str
    parts: list  # bytes, or (path, offset, length)
    size: int
    segments: list[_Segment]
    last_access: float
    released: bool = False

    def read(self, offset: int, length: int) -> bytes:
        out = []
        pos = 0
        end = min(self.size, offset + length)
        for part in self.parts:
            n = len(part) if isinstance(part, bytes) else part[2]
            lo, hi = max(offset, pos), min(end, pos + n)
            if lo < hi:
                if isinstance(part, bytes):
                    out.append(part[lo - pos:hi - pos])
                else:
                    path, base, _ = part
                    with open(path, "rb") as f:
                        f.seek(base + lo - pos)
                        data = f.read(hi - lo)
                    if len(data) != hi - lo:
                        raise OSError(f"segment {path.name} is shorter than recorded")
                    out.append(data)
            pos += n
            if pos >= end:
                break
        return b"".join(out)


def _json_default(value):
    tolist = getattr(value, "tolist", None)  # numpy arrays and scalars
    if tolist is not None:
        return tolist()
    dump = getattr(value, "model_dump", None)  # pydantic models
    if dump is not None:
        return dump(mode="json", exclude_none=True)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _message_index(channel_id: int, flat: list[int]) -> bytes:
    """A MessageIndex record (``mcap.records.MessageIndex.write``'s bytes) from the flat list
    ``[log time, offset, ...]``, packed in one call (the chunk's index is built under the
    interpreter lock: one ``struct.pack`` per entry held it for milliseconds)."""
    body = struct.pack(f"<HI{len(flat)}Q", channel_id, 8 * len(flat), *flat)
    return struct.pack("<BQ", Opcode.MESSAGE_INDEX, len(body)) + body


def _dumps(obj) -> bytes:
    # json, not orjson: a NaN must be refused (counted), not written as null
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default).encode("utf-8")


def _as_dict(payload) -> dict:
    if isinstance(payload, (bytes, bytearray, memoryview)):
        return orjson.loads(payload)
    if hasattr(payload, "model_dump"):
        return payload.model_dump(mode="json", exclude_none=True)
    return dict(payload)


def _encode_plain(payload) -> bytes:
    if type(payload) is bytes:  # the JSON bytes as published (states, commands): written as they are
        return payload
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    if hasattr(payload, "model_dump_json"):
        return payload.model_dump_json(exclude_none=True).encode("utf-8")
    return _dumps(payload)


def _encode_telemetry(payload) -> bytes:
    msg = _as_dict(payload)
    c_y = msg.get("c_y") or []
    norm = math.hypot(*map(float, c_y))
    if not math.isfinite(norm):
        raise ValueError(f"|C_y| is not finite: {norm!r}")
    msg["c_y_norm"] = norm
    if isinstance(payload, (bytes, bytearray, memoryview)):
        # parsed by orjson, which refuses NaN and infinity: every number is finite, so the fast
        # encoder cannot write one as null (it is 5x faster than json.dumps, per sample at 50 Hz)
        return orjson.dumps(msg)
    return _dumps(msg)


def _encode_gesture(payload) -> bytes:
    gesture, source = payload
    return _dumps({**_as_dict(gesture), "source": source})


def _encode_event(payload) -> bytes:
    kind, detail = payload
    return _dumps({"kind": str(kind), "detail": detail if detail is not None else {}})


_ENCODERS = {
    channels.STATE: _encode_plain,
    channels.COMMAND: _encode_plain,
    channels.TELEMETRY: _encode_telemetry,
    channels.GESTURE: _encode_gesture,
    channels.EVENTS: _encode_event,
}


class SessionRecorder:
    """One session's MCAP recording (see the module docstring).

    Parameters
    ----------
    directory : Path
        Where recordings live; this session's segments go to ``directory / session_id``
        (emptied when the recorder starts: a recording covers one run of the service); the
        whole recording is kept in ``directory`` when the recorder closes (:meth:`close`).
    session_id : str
        The session's id (``^[A-Za-z0-9_-]{1,64}$``).
    robot : dict
        ``robot_id``, ``model``, ``n_joints``, ``joint_names``, ``task_dim``: written as the
        ``robot`` metadata record.
    cap_bytes : int
        Disk cap of the segments, bytes (at least 64 KiB).

    Notes
    -----
    A payload is encoded later, by the writer thread: pass a dict (or pydantic model) that is
    not changed after the call, or the JSON bytes already published (cheapest: no encoding).
    """

    def __init__(self, directory: Path, session_id: str, *, robot: dict, cap_bytes: int = DEFAULT_CAP_BYTES,
                 encode_in_writer: bool = True):
        if not valid_id(session_id):
            raise ValueError(f"invalid session id {session_id!r}")
        cap_bytes = int(cap_bytes)
        if cap_bytes < 64 * 1024:
            raise ValueError(f"cap_bytes must be at least 65536, got {cap_bytes}")
        self.session_id = session_id
        self.cap_bytes = cap_bytes
        self.segment_bytes = cap_bytes // SEGMENTS_PER_CAP
        self.chunk_bytes = min(CHUNK_BYTES, max(16 * 1024, self.segment_bytes // 4))
        self.directory = Path(directory) / session_id
        if self.directory.exists():
            shutil.rmtree(self.directory)
        self.directory.mkdir(parents=True)
        self.started_at = time.time()

        self._topics = channels.SESSION_CHANNELS
        self._schemas = channels.channel_schemas()
        self._prefix, self._metadata_index, self._schema_records, self._channel_records = \
            self._build_prefix(robot)

        # producer side: lock-free appends (deque.append is atomic); the lock only for drops
        self._queue: collections.deque = collections.deque()
        self._drop_lock = threading.Lock()
        self._dropped_messages = 0

        # writer side, guarded by self._lock
        self._lock = threading.Lock()
        self._compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self._segments: list[_Segment] = []
        self._next_segment = 1
        self._chunk = bytearray()  # the records of the chunk in progress
        self._indices: dict[int, list[int]] = {}  # channel id -> [log time, offset, log time, ...]
        self._chunk_start = self._chunk_end = 0
        self._chunk_messages = 0
        self._chunk_opened = 0.0
        self._sequence = [0] * (len(self._topics) + 1)
        self._encoders = [None] + [_ENCODERS[topic] for topic in self._topics]  # by channel id
        self._messages = 0
        self._invalid = 0
        self._dropped_chunks = 0
        self._dropped_chunk_messages = 0
        self._snapshots: dict[str, _Snapshot] = {}
        self._write_errors = 0
        self._open_segment()

        # False: the owner encodes the queue (``encode_pending``, the service's scheduler in the
        # slack of its ticks) and the writer thread only compresses and writes finished chunks
        self.encode_in_writer = bool(encode_in_writer)
        self._chunk_full = threading.Event()
        self._closed = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"recorder-{session_id}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ producer (any thread)
    def _put(self, channel_id: int, t: float, payload) -> None:
        if len(self._queue) >= QUEUE_LIMIT or self._closed:
            with self._drop_lock:
                self._dropped_messages += 1
            return
        self._queue.append((channel_id, t, payload))

    def state(self, t: float, payload: dict) -> None:
        """A robot state (``StatePayload`` fields, a dict, model or its JSON bytes) at wall time ``t``."""
        self._put(1, t, payload)

    def command(self, t: float, payload: dict) -> None:
        """A command (``CommandPayload`` fields) at wall time ``t``."""
        self._put(2, t, payload)

    def telemetry(self, t: float, payload: dict) -> None:
        """A telemetry sample (``TelemetryPayload`` fields; |C_y| is added as ``c_y_norm``)."""
        self._put(3, t, payload)

    def gesture(self, t: float, gesture: dict, source: str) -> None:
        """A gesture as received (point / skeleton / release) and its door: rest, ws or zenoh."""
        self._put(4, t, (gesture, source))

    def event(self, t: float, kind: str, detail: dict) -> None:
        """A session event (coaching_start, coaching_pause, coaching_stop, step, undo, pattern, load, calibration)."""
        self._put(5, t, (kind, detail))

    # ------------------------------------------------------------------ writer thread
    def encode_pending(self, limit: int) -> int:
        """Encode up to ``limit`` queued messages into the chunk in progress, if that can be done
        at once: never waits for the lock, never compresses (a full chunk is left to the writer
        thread). Returns how many were encoded (0: nothing to do now)."""
        if not self._queue or len(self._chunk) >= self.chunk_bytes:
            return 0
        if not self._lock.acquire(blocking=False):
            return 0
        try:
            n = self._drain(limit, finish=False)
        finally:
            self._lock.release()
        if len(self._chunk) >= self.chunk_bytes:
            self._chunk_full.set()  # the writer finishes it
        return n

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                if self.encode_in_writer and self._queue:
                    with self._lock:
                        self._drain(DRAIN_BATCH)
                elif len(self._chunk) >= self.chunk_bytes:  # filled by ``encode_pending``
                    with self._lock:
                        self._finish_chunk()
                elif self.encode_in_writer:
                    time.sleep(POLL_S)
                    self._expire_snapshots()
                else:  # woken when a chunk is full: no polling (no thread waking for the GIL)
                    self._chunk_full.wait(WRITER_WAKE_S)
                    self._chunk_full.clear()
                    self._expire_snapshots()
                if self._chunk_messages and time.monotonic() - self._chunk_opened > CHUNK_SECONDS:
                    with self._lock:
                        self._finish_chunk()
            except Exception:  # never let the writer die: the recording would silently stop
                log.exception("recording %s: writer error", self.session_id)
                time.sleep(1.0)

    def _drain(self, limit: int | None = None, finish: bool = True) -> int:
        """Encode queued messages into the current chunk (caller holds the lock); with
        ``finish`` False, stop when the chunk is full instead of finishing it. Returns how many."""
        n = 0
        queue = self._queue
        while queue and (limit is None or n < limit):
            channel_id, t, payload = queue.popleft()
            n += 1
            try:
                self._add(channel_id, t, payload)
            except Exception as exc:  # bad payload: counted, never raised to anyone
                self._invalid += 1
                if self._invalid <= 5 or self._invalid % 1000 == 0:
                    log.warning("recording %s: %s message not recorded (%d so far): %s",
                                self.session_id, self._topics[channel_id - 1], self._invalid, exc)
            if len(self._chunk) >= self.chunk_bytes:
                if not finish:
                    break
                self._finish_chunk()
        return n

    def _add(self, channel_id: int, t: float, payload) -> None:
        if not 0.0 <= t < math.inf:  # False for NaN too; a non-number raises (counted invalid)
            raise ValueError(f"log time {t!r} is not a finite time >= 0")
        data = self._encoders[channel_id](payload)
        log_time = round(t * 1e9)
        buf = self._chunk
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
            self._chunk_opened = time.monotonic()
        seq = self._sequence[channel_id] = (self._sequence[channel_id] + 1) & 0xFFFFFFFF
        self._indices.setdefault(channel_id, []).extend((log_time, len(buf)))
        # one Message record (opcode, length, channel, sequence, log and publish time, data)
        buf += _MESSAGE_HEAD.pack(_OP_MESSAGE, 22 + len(data), channel_id, seq, log_time, log_time)
        buf += data
        if log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        self._messages += 1

    def _open_segment(self) -> None:
        seg = _Segment(self._next_segment, self.directory / f"segment-{self._next_segment:06d}.chunks")
        self._next_segment += 1
        seg.file = open(seg.path, "wb")
        self._segments.append(seg)

    def _finish_chunk(self) -> None:
        """Compress the chunk in progress and append it to the current segment (lock held)."""
        if self._chunk_messages == 0:
            return
        data = bytes(self._chunk)
        self._chunk = bytearray()
        compressed = self._compressor.compress(data)
        rb = RecordBuilder()
        Chunk(compression="zstd", data=compressed, message_start_time=self._chunk_start,
              message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(data),
              uncompressed_size=len(data)).write(rb)
        chunk_length = rb.count
        index_offsets = {}
        counts = {}
        for cid in sorted(self._indices):
            flat = self._indices[cid]
            index_offsets[cid] = rb.count
            counts[cid] = len(flat) // 2
            rb.write(_message_index(cid, flat))
        blob = rb.end()
        ref = _ChunkRef(offset=0, chunk_length=chunk_length, index_offsets=index_offsets,
                        index_length=len(blob) - chunk_length, start=self._chunk_start, end=self._chunk_end,
                        compressed_size=len(compressed), uncompressed_size=len(data), counts=counts)
        self._indices = {}
        self._chunk_messages = 0
        seg = self._segments[-1]
        try:
            seg.file.write(blob)
            seg.file.flush()
        except OSError as exc:  # disk full or gone: the chunk is lost, counted, recording goes on
            try:  # keep the segment's chunks contiguous: cut off what was partly written
                seg.file.seek(seg.size)
                seg.file.truncate()
            except OSError:
                pass
            self._write_errors += 1
            self._dropped_chunks += 1
            self._dropped_chunk_messages += sum(counts.values())
            log.warning("recording %s: chunk not written: %s", self.session_id, exc)
            return
        ref.offset = seg.size
        seg.size += len(blob)
        seg.chunks.append(ref)
        if seg.size >= self.segment_bytes:
            seg.file.close()
            seg.file = None
            self._open_segment()
        self._enforce_cap()

    def _enforce_cap(self) -> None:
        """Delete the oldest closed segments while the recording is over its cap (lock held)."""
        total = sum(s.size for s in self._segments)
        while total > self.cap_bytes and len(self._segments) > 1 and self._segments[0].pins == 0:
            seg = self._segments.pop(0)
            total -= seg.size
            self._dropped_chunks += len(seg.chunks)
            self._dropped_chunk_messages += sum(sum(c.counts.values()) for c in seg.chunks)
            try:
                seg.path.unlink()
            except OSError as exc:
                log.warning("recording %s: could not delete %s: %s", self.session_id, seg.path, exc)

    # ------------------------------------------------------------------ the file layout
    def _build_prefix(self, robot: dict):
        rb = RecordBuilder()
        Header(profile=channels.PROFILE, library=channels.LIBRARY).write(rb)
        schema_records, channel_records = [], []
        for i, topic in enumerate(self._topics, start=1):
            name, schema = self._schemas[topic]
            rec = Schema(id=i, data=channels.schema_bytes(schema), encoding=channels.SCHEMA_ENCODING, name=name)
            rec.write(rb)
            schema_records.append(rec)
        for i, topic in enumerate(self._topics, start=1):
            rec = Channel(id=i, topic=topic, message_encoding=channels.MESSAGE_ENCODING, schema_id=i, metadata={})
            rec.write(rb)
            channel_records.append(rec)
        robot_meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in (robot or {}).items()}
        session_meta = {"session_id": self.session_id, "started_at": repr(self.started_at),
                        "log_time": "wall clock, ns since the Unix epoch", "cap_bytes": str(self.cap_bytes),
                        "recorder": channels.LIBRARY}
        metadata_index = []
        for name, data in ((channels.METADATA_ROBOT, robot_meta), (channels.METADATA_SESSION, session_meta)):
            start = len(MAGIC) + rb.count
            Metadata(name=name, metadata=data).write(rb)
            metadata_index.append(MetadataIndex(offset=start, length=len(MAGIC) + rb.count - start, name=name))
        return MAGIC + rb.end(), metadata_index, schema_records, channel_records

    def _summary(self, data_end: int, refs: list[tuple[int, _ChunkRef]]) -> bytes:
        """DataEnd, the summary section, footer and magic for chunks at the given file offsets."""
        rb = RecordBuilder()
        # the recorder's counters when the snapshot was taken: what the cap dropped before it
        counters = {k: str(v) for k, v in self._stats_locked().items() if k != "queued"}
        Metadata(name=channels.METADATA_RECORDING, metadata=counters).write(rb)
        metadata_index = [*self._metadata_index,
                          MetadataIndex(offset=data_end, length=rb.count, name=channels.METADATA_RECORDING)]
        DataEnd(data_section_crc=0).write(rb)
        summary_start = data_end + rb.count
        offsets = []

        def group(opcode, records):
            start = rb.count
            for r in records:
                r.write(rb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=data_end + start,
                                         group_length=rb.count - start))

        counts: dict[int, int] = collections.defaultdict(int)
        for _, ref in refs:
            for cid, n in ref.counts.items():
                counts[cid] += n
        stats = Statistics(
            attachment_count=0, channel_count=len(self._channel_records), channel_message_counts=dict(counts),
            chunk_count=len(refs), message_count=sum(counts.values()),
            message_end_time=max((r.end for _, r in refs), default=0),
            message_start_time=min((r.start for _, r in refs), default=0),
            metadata_count=len(metadata_index), schema_count=len(self._schema_records))
        chunk_indexes = [
            ChunkIndex(message_start_time=r.start, message_end_time=r.end, chunk_start_offset=off,
                       chunk_length=r.chunk_length,
                       message_index_offsets={cid: off + rel for cid, rel in r.index_offsets.items()},
                       message_index_length=r.index_length, compression="zstd",
                       compressed_size=r.compressed_size, uncompressed_size=r.uncompressed_size)
            for off, r in refs
        ]
        group(Opcode.SCHEMA, self._schema_records)
        group(Opcode.CHANNEL, self._channel_records)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, chunk_indexes)
        group(Opcode.METADATA_INDEX, metadata_index)
        summary_offset_start = data_end + rb.count
        for o in offsets:
            o.write(rb)
        body = rb.end()
        summary = body[summary_start - data_end:]
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        rb2 = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(rb2)
        return body + rb2.end() + MAGIC

    # ------------------------------------------------------------------ snapshots
    def open_snapshot(self) -> tuple[str, int]:
        """Freeze what is kept now as a complete MCAP; returns ``(snapshot id, size in bytes)``.

        Everything queued before the call is in it. The snapshot stays readable (its segments
        are kept) until its last byte is read, :meth:`release_snapshot`, or ``SNAPSHOT_TTL_S``
        without a read.
        """
        self._expire_snapshots()
        with self._lock:
            if self._closed and not self._segments:
                raise RecordingClosed(f"the recording of {self.session_id} is closed")
            self._drain()
            self._finish_chunk()
            parts: list = [self._prefix]
            refs = []
            pos = len(self._prefix)
            used = []
            for seg in self._segments:
                if not seg.chunks:
                    continue
                seg.pins += 1
                used.append(seg)
                first = seg.chunks[0].offset
                last = seg.chunks[-1]
                parts.append((seg.path, first, last.offset + last.length - first))
                for ref in seg.chunks:
                    refs.append((pos + ref.offset - first, ref))
                pos += last.offset + last.length - first
            parts.append(self._summary(pos, refs))
            size = pos + len(parts[-1])
            snap = _Snapshot(uuid.uuid4().hex[:16], parts, size, used, time.monotonic())
            self._snapshots[snap.id] = snap
            while len(self._snapshots) > MAX_SNAPSHOTS:
                self._release_locked(next(iter(self._snapshots)))
        return snap.id, size

    def read_snapshot(self, snapshot_id: str, offset: int, length: int) -> bytes:
        """Bytes ``[offset, offset + length)`` of a snapshot (``KeyError`` if unknown or released)."""
        with self._lock:
            snap = self._snapshots[snapshot_id]
            snap.last_access = time.monotonic()
        data = snap.read(offset, length)
        if offset + len(data) >= snap.size:
            self.release_snapshot(snapshot_id)
        return data

    def release_snapshot(self, snapshot_id: str) -> None:
        with self._lock:
            self._release_locked(snapshot_id)

    def _release_locked(self, snapshot_id: str) -> None:
        snap = self._snapshots.pop(snapshot_id, None)
        if snap is None or snap.released:
            return
        snap.released = True
        for seg in snap.segments:
            seg.pins -= 1
        self._enforce_cap()

    def _expire_snapshots(self) -> None:
        now = time.monotonic()
        if not self._snapshots:
            return
        with self._lock:
            for sid in [s.id for s in self._snapshots.values() if now - s.last_access > SNAPSHOT_TTL_S]:
                self._release_locked(sid)

    def snapshot(self, piece_bytes: int = 1 << 20) -> Iterator[bytes]:
        """A complete, valid MCAP of what is kept now, as an iterator of byte pieces."""
        sid, size = self.open_snapshot()
        try:
            offset = 0
            while offset < size:
                with self._lock:
                    snap = self._snapshots.get(sid)
                if snap is None:
                    raise RecordingClosed("the snapshot was released before it was read")
                data = snap.read(offset, min(piece_bytes, size - offset))
                offset += len(data)
                yield data
        finally:
            self.release_snapshot(sid)

    # ------------------------------------------------------------------ stats, close
    def stats(self) -> dict:
        """``bytes_on_disk``, ``messages`` (written), ``dropped_messages`` (queue full or closed),
        ``invalid_messages`` (not encodable), ``dropped_chunks`` / ``dropped_chunk_messages``
        (deleted by the cap or lost to a write error), ``queued``, ``cap_bytes``."""
        with self._lock:
            return self._stats_locked()

    def _stats_locked(self) -> dict:
        return {
            "bytes_on_disk": sum(s.size for s in self._segments),
            "messages": self._messages,
            "dropped_messages": self._dropped_messages,
            "invalid_messages": self._invalid,
            "dropped_chunks": self._dropped_chunks,
            "dropped_chunk_messages": self._dropped_chunk_messages,
            "chunks": sum(len(s.chunks) for s in self._segments),
            "segments": len(self._segments),
            "queued": len(self._queue),
            "cap_bytes": self.cap_bytes,
            "write_errors": self._write_errors,
        }

    def flush(self) -> None:
        """Write everything queued so far and finish the chunk in progress."""
        with self._lock:
            self._drain()
            self._finish_chunk()

    def close(self, keep: bool | Path = True) -> Path | None:
        """Stop recording (everything queued is written first) and delete the segments.

        With ``keep`` (the default) the whole recording is kept as one MCAP file,
        ``<directory>/<session_id>-<start, UTC>.mcap`` (or the path given), which is returned:
        a session's recording outlives the session and the service run. Never raises.
        """
        if self._closed:
            return None
        self._closed = True
        self._stop.set()
        self._chunk_full.set()  # a writer waiting for a full chunk wakes now
        self._thread.join(timeout=10)
        kept = None
        try:
            self.flush()
            if keep:
                kept = Path(keep) if not isinstance(keep, bool) else self.directory.parent / (
                    f"{self.session_id}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(self.started_at))}.mcap")
                tmp = kept.with_name(kept.name + ".partial")
                with open(tmp, "wb") as f:
                    for piece in self.snapshot():
                        f.write(piece)
                os.replace(tmp, kept)
        except Exception as exc:
            log.warning("recording %s: could not keep the recording: %s", self.session_id, exc)
            kept = None
        with self._lock:
            for sid in list(self._snapshots):
                self._release_locked(sid)
            for seg in self._segments:
                if seg.file is not None:
                    seg.file.close()
                    seg.file = None
            self._segments = []
        shutil.rmtree(self.directory, ignore_errors=True)
        return kept


def recording_chunk(recorder: SessionRecorder, offset: int = 0, length: int = MAX_RANGE_BYTES,
                    snapshot: str | None = None) -> dict:
    """One byte range of a recording snapshot, for the service's RPC ``recording.get``.

    Without ``snapshot`` a new snapshot of what is kept now is opened. The reply is JSON: ``{"snapshot", "size", "offset",
    "length", "data" (base64), "done"}``; a client asks again with the snapshot id and
    ``offset + length`` until ``done``.

    Raises
    ------
    ProtocolError
        422 for a bad offset / length, 404 for an unknown or expired snapshot, 410 when the
        recording is closed.
    """
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise ProtocolError(f"offset must be an integer >= 0, got {offset!r}")
    if isinstance(length, bool) or not isinstance(length, int) or not 0 < length <= MAX_RANGE_BYTES:
        raise ProtocolError(f"length must be an integer in 1..{MAX_RANGE_BYTES}, got {length!r}")
    if snapshot is None:
        try:
            snapshot, _ = recorder.open_snapshot()
        except RecordingClosed as exc:
            raise ProtocolError(str(exc), 410) from None
    elif not isinstance(snapshot, str):
        raise ProtocolError(f"snapshot must be a string, got {snapshot!r}")
    with recorder._lock:
        snap = recorder._snapshots.get(snapshot)
        size = snap.size if snap is not None else None
    if size is None:
        raise ProtocolError(f"unknown or expired recording snapshot {snapshot!r}: download it again", 404)
    if offset > size:
        raise ProtocolError(f"offset {offset} is past the end of the snapshot ({size} bytes)")
    try:
        data = recorder.read_snapshot(snapshot, offset, length) if offset < size else b""
    except KeyError:
        raise ProtocolError(f"unknown or expired recording snapshot {snapshot!r}: download it again", 404) from None
    except OSError as exc:  # the recording was closed (session deleted) during the download
        raise ProtocolError(f"the recording is no longer available: {exc}", 410) from None
    return {"snapshot": snapshot, "size": size, "offset": offset, "length": len(data),
            "data": base64.b64encode(data).decode("ascii"), "done": offset + len(data) >= size}
