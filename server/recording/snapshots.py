"""A recording as a complete MCAP file, built on the fly from the chunks it keeps.

A snapshot is a prefix (magic, header, schemas, channels, metadata), the chunk bytes read
from the segment files, and a summary section (the recorder's counters as metadata,
schemas, channels, statistics, chunk and metadata indexes, footer) computed for exactly those
chunks. :class:`OpenSnapshots` keeps a recorder's snapshots while they are read (at most
``MAX_SNAPSHOTS``, each released after ``SNAPSHOT_TTL_S`` without a read), pinning the segments
they read. :func:`recording_chunk` serves one byte range of a snapshot to the service's RPC
(``recording.get``).
"""

from __future__ import annotations

import base64
import collections
import json
import struct
import time
import uuid
import zlib
from dataclasses import dataclass
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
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
from server.recording.chunks import MAGIC, ChunkRef, json_default
from server.wire.protocol import ProtocolError

#: Largest byte range one ``recording.get`` returns (base64 of it fits a 1 MiB RPC reply).
MAX_RANGE_BYTES = 512 * 1024
#: A snapshot nobody read for this long is released, seconds.
SNAPSHOT_TTL_S = 120.0
#: Snapshots alive at once (the oldest is released when another is opened).
MAX_SNAPSHOTS = 4


class RecordingClosed(RuntimeError):
    """The recorder was closed."""


@dataclass
class Snapshot:
    id: str
    parts: list  # bytes, or (path, offset, length)
    size: int
    segments: list  # the Segments it pins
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
                out.append(
                    part[lo - pos : hi - pos] if isinstance(part, bytes) else _read_file(part, lo - pos, hi - lo)
                )
            pos += n
            if pos >= end:
                break
        return b"".join(out)


def _read_file(part: tuple[Path, int, int], at: int, n: int) -> bytes:
    path, base, _ = part
    with open(path, "rb") as f:
        f.seek(base + at)
        data = f.read(n)
    if len(data) != n:
        raise OSError(f"segment {path.name} is shorter than recorded")
    return data


class OpenSnapshots:
    """The snapshots open on one recording, by id, oldest first (see the module docstring).

    Not thread-safe: the recorder's lock guards it. Releasing a snapshot unpins its segments;
    the recorder then applies the cap again.
    """

    def __init__(self):
        self._open: dict[str, Snapshot] = {}

    def __len__(self) -> int:
        return len(self._open)

    def open(self, layout: Layout, segments, counters: dict) -> Snapshot:
        """A snapshot of the chunks of ``segments`` now (those segments pinned); ``counters``:
        its ``recording`` metadata."""
        used = [seg for seg in segments if seg.chunks]
        for seg in used:
            seg.pins += 1
        parts, refs, data_end = snapshot_parts(layout, used)
        parts.append(build_summary(layout, data_end, refs, counters))
        snap = Snapshot(uuid.uuid4().hex[:16], parts, data_end + len(parts[-1]), used, time.monotonic())
        self._open[snap.id] = snap
        return snap

    def get(self, snapshot_id: str) -> Snapshot | None:
        return self._open.get(snapshot_id)

    def read(self, snapshot_id: str) -> Snapshot:
        """The snapshot, its last read now (``KeyError`` if unknown or released)."""
        snap = self._open[snapshot_id]
        snap.last_access = time.monotonic()
        return snap

    def release(self, snapshot_id: str) -> bool:
        """Forget a snapshot and unpin its segments; False if it was not open."""
        snap = self._open.pop(snapshot_id, None)
        if snap is None or snap.released:
            return False
        snap.released = True
        for seg in snap.segments:
            seg.pins -= 1
        return True

    def over_limit(self) -> list[str]:
        """The oldest snapshots beyond ``MAX_SNAPSHOTS``, to release."""
        return list(self._open)[: max(0, len(self._open) - MAX_SNAPSHOTS)]

    def expired(self) -> list[str]:
        """The snapshots nobody read for ``SNAPSHOT_TTL_S``, to release."""
        now = time.monotonic()
        return [s.id for s in self._open.values() if now - s.last_access > SNAPSHOT_TTL_S]

    def ids(self) -> list[str]:
        return list(self._open)


@dataclass
class Layout:
    """What every snapshot of one recording shares: its prefix and the records it indexes."""

    prefix: bytes
    metadata_index: list
    schema_records: list
    channel_records: list


def build_layout(topics, metadata: list[tuple[str, dict]]) -> Layout:
    """Magic, header, a schema and a channel per topic (ids from 1 in ``topics``' order) and the
    metadata records; each metadata value is a string (others are written as JSON)."""
    schemas = channels.channel_schemas()
    rb = RecordBuilder()
    Header(profile=channels.PROFILE, library=channels.LIBRARY).write(rb)
    schema_records, channel_records = [], []
    for i, topic in enumerate(topics, start=1):
        name, schema = schemas[topic]
        rec = Schema(id=i, data=channels.schema_bytes(schema), encoding=channels.SCHEMA_ENCODING, name=name)
        rec.write(rb)
        schema_records.append(rec)
    for i, topic in enumerate(topics, start=1):
        rec = Channel(id=i, topic=topic, message_encoding=channels.MESSAGE_ENCODING, schema_id=i, metadata={})
        rec.write(rb)
        channel_records.append(rec)
    metadata_index = []
    for name, data in metadata:
        data = {k: v if isinstance(v, str) else json.dumps(v, default=json_default) for k, v in (data or {}).items()}
        start = len(MAGIC) + rb.count
        Metadata(name=name, metadata=data).write(rb)
        metadata_index.append(MetadataIndex(offset=start, length=len(MAGIC) + rb.count - start, name=name))
    return Layout(MAGIC + rb.end(), metadata_index, schema_records, channel_records)


def build_summary(layout: Layout, data_end: int, refs: list[tuple[int, ChunkRef]], counters: dict) -> bytes:
    """The ``recording`` metadata (``counters``, the recorder's when the snapshot was taken),
    then DataEnd, the summary section, footer and magic for chunks at the given file offsets."""
    rb = RecordBuilder()
    Metadata(name=channels.METADATA_RECORDING, metadata={k: str(v) for k, v in counters.items()}).write(rb)
    recording = rb.end()
    metadata_index = [
        *layout.metadata_index,
        MetadataIndex(offset=data_end, length=len(recording), name=channels.METADATA_RECORDING),
    ]
    counts: dict[int, int] = collections.defaultdict(int)
    for _, ref in refs:
        for cid, n in ref.counts.items():
            counts[cid] += n
    stats = Statistics(
        attachment_count=0,
        channel_count=len(layout.channel_records),
        channel_message_counts=dict(counts),
        chunk_count=len(refs),
        message_count=sum(counts.values()),
        message_end_time=max((r.end for _, r in refs), default=0),
        message_start_time=min((r.start for _, r in refs), default=0),
        metadata_count=len(metadata_index),
        schema_count=len(layout.schema_records),
    )
    chunk_indexes = [
        ChunkIndex(
            message_start_time=r.start,
            message_end_time=r.end,
            chunk_start_offset=off,
            chunk_length=r.chunk_length,
            message_index_offsets={c: off + rel for c, rel in r.index_offsets.items()},
            message_index_length=r.index_length,
            compression="zstd",
            compressed_size=r.compressed_size,
            uncompressed_size=r.uncompressed_size,
        )
        for off, r in refs
    ]
    records = (layout.schema_records, layout.channel_records, stats, chunk_indexes, metadata_index)
    return recording + summary_section(data_end + len(recording), *records, empty_groups=True)


def summary_section(
    data_end: int, schema_records, channel_records, statistics, chunk_indexes, metadata_index, empty_groups=False
) -> bytes:
    """DataEnd, the summary section (its offsets), footer (with the summary's CRC) and magic of
    a file whose data section ends at ``data_end``. With ``empty_groups`` an empty group (no
    chunks) has its summary offset too (as the recorder has always written them)."""
    rb = RecordBuilder()
    DataEnd(data_section_crc=0).write(rb)
    summary_start = data_end + rb.count
    offsets = []
    for opcode, records in (
        (Opcode.SCHEMA, schema_records),
        (Opcode.CHANNEL, channel_records),
        (Opcode.STATISTICS, [statistics]),
        (Opcode.CHUNK_INDEX, chunk_indexes),
        (Opcode.METADATA_INDEX, metadata_index),
    ):
        start = rb.count
        for rec in records:
            rec.write(rb)
        if empty_groups or rb.count > start:
            offsets.append(
                SummaryOffset(group_opcode=opcode, group_start=data_end + start, group_length=rb.count - start)
            )
    summary_offset_start = data_end + rb.count
    for o in offsets:
        o.write(rb)
    body = rb.end()
    crc = zlib.crc32(body[summary_start - data_end :])
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
    rb2 = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(rb2)
    return body + rb2.end() + MAGIC


def snapshot_parts(layout: Layout, segments) -> tuple[list, list, int]:
    """The parts of a snapshot of ``segments`` (their chunks as file ranges), the chunk
    offsets in it, and where its data section ends."""
    parts: list = [layout.prefix]
    refs = []
    pos = len(layout.prefix)
    for seg in segments:
        first = seg.chunks[0].offset
        last = seg.chunks[-1]
        parts.append((seg.path, first, last.offset + last.length - first))
        for ref in seg.chunks:
            refs.append((pos + ref.offset - first, ref))
        pos += last.offset + last.length - first
    return parts, refs, pos


def _expired(snapshot) -> ProtocolError:
    return ProtocolError(f"unknown or expired recording snapshot {snapshot!r}: download it again", 404)


def recording_chunk(recorder, offset: int = 0, length: int = MAX_RANGE_BYTES, snapshot: str | None = None) -> dict:
    """One byte range of a recording snapshot, for the service's RPC ``recording.get``.

    Without ``snapshot`` a new snapshot of what is kept now is opened. The reply is JSON:
    ``{"snapshot", "size", "offset", "length", "data" (base64), "done"}``; a client asks
    again with the snapshot id and ``offset + length`` until ``done``.

    Raises
    ------
    ProtocolError
        422 for a bad offset / length, 404 for an unknown or expired snapshot, 410 when the
        recording is closed.
    """
    check_range(offset, length)
    if snapshot is None:
        try:
            snapshot, _ = recorder.open_snapshot()
        except RecordingClosed as exc:
            raise ProtocolError(str(exc), 410) from None
    elif not isinstance(snapshot, str):
        raise ProtocolError(f"snapshot must be a string, got {snapshot!r}")
    size = recorder.snapshot_size(snapshot)
    if size is None:
        raise _expired(snapshot)
    if offset > size:
        raise ProtocolError(f"offset {offset} is past the end of the snapshot ({size} bytes)")
    try:
        data = recorder.read_snapshot(snapshot, offset, length) if offset < size else b""
    except KeyError:
        raise _expired(snapshot) from None
    except OSError as exc:  # the recording was closed (session deleted) during the download
        raise ProtocolError(f"the recording is no longer available: {exc}", 410) from None
    return range_reply(snapshot, size, offset, data)


def check_range(offset, length) -> None:
    """``ProtocolError`` (422) unless ``offset`` >= 0 and ``length`` in 1..``MAX_RANGE_BYTES``."""
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise ProtocolError(f"offset must be an integer >= 0, got {offset!r}")
    if isinstance(length, bool) or not isinstance(length, int) or not 0 < length <= MAX_RANGE_BYTES:
        raise ProtocolError(f"length must be an integer in 1..{MAX_RANGE_BYTES}, got {length!r}")


def range_reply(snapshot_id: str, size: int, offset: int, data: bytes) -> dict:
    """The reply to one byte range of a download: ``{"snapshot", "size", "offset", "length",
    "data" (base64), "done"}``."""
    return {
        "snapshot": snapshot_id,
        "size": size,
        "offset": offset,
        "length": len(data),
        "data": base64.b64encode(data).decode("ascii"),
        "done": offset + len(data) >= size,
    }
