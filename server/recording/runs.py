"""The kept files of a session, one per service run: each checked, several joined into one MCAP.

:func:`inspect` checks a kept file before it is listed as readable or served: magic at both
ends, the footer, the summary section against its CRC, every chunk and metadata record where
its index says; a file that fails is a :class:`Run` with ``damaged`` (why). The contents of the
chunks are not read (an MCAP reader checks their CRCs).

:func:`joined_parts` joins several runs without re-encoding: the header, the union of their
schemas and channels, each run's metadata records and chunks (with their message indexes)
copied as they are, and a summary section computed for them.
"""

from __future__ import annotations

import collections
import logging
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, ChunkIndex, Header, MetadataIndex, Schema, Statistics

from server.recording import channels
from server.recording.chunks import MAGIC
from server.recording.snapshots import summary_section
from server.wire.protocol import ProtocolError

log = logging.getLogger(__name__)

#: The largest record read from a kept file's summary or metadata (a damaged length field
#: must not make the service allocate gigabytes).
RECORD_LIMIT = 64 * 1024 * 1024
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary_start, summary_offset_start, crc
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length


class Damaged(ValueError):
    """A kept file that is not a complete MCAP file as the recorder writes them."""


@dataclass
class Run:
    """One kept file (one service run of a session), as checked by :func:`inspect`."""

    path: Path
    size: int
    mtime_ns: int
    header: Header | None = None
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    statistics: Statistics | None = None
    chunk_indexes: list = field(default_factory=list)
    metadata_indexes: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)  # name -> values, the first record of each name
    damaged: str | None = None


def _read_at(f, offset: int, n: int) -> bytes:
    f.seek(offset)
    data = f.read(n)
    if len(data) != n:
        raise Damaged(f"the file ends before byte {offset + n}")
    return data


def _check_record(f, offset: int, length: int, opcode: Opcode, what: str) -> None:
    op, n = _RECORD_HEAD.unpack(_read_at(f, offset, _RECORD_HEAD.size))
    if op != opcode or _RECORD_HEAD.size + n != length:
        raise Damaged(f"no {what} record of {length} bytes at byte {offset}")


def inspect(path: Path) -> Run:
    """Check a kept file (see the module docstring); ``damaged`` says why it failed."""
    st = path.stat()
    run = Run(path, st.st_size, st.st_mtime_ns)
    try:
        _inspect(run)
    except Damaged as exc:
        run.damaged = str(exc)
    except Exception as exc:  # any parse error of a damaged file: never a 500
        run.damaged = f"{type(exc).__name__}: {exc}"
    if run.damaged:
        log.warning("kept recording %s is damaged: %s", path.name, run.damaged)
    return run


def _inspect(run: Run) -> None:
    tail = len(MAGIC) + _FOOTER.size
    if run.size < len(MAGIC) + tail:
        raise Damaged(f"{run.size} bytes: too short for an MCAP file")
    with open(run.path, "rb") as f:
        if _read_at(f, 0, len(MAGIC)) != MAGIC or _read_at(f, run.size - len(MAGIC), len(MAGIC)) != MAGIC:
            raise Damaged("not an MCAP file, or cut short (no magic at its start or its end)")
        footer_at = run.size - tail
        op, n, summary_start, summary_offset_start, crc = _FOOTER.unpack(_read_at(f, footer_at, _FOOTER.size))
        if op != Opcode.FOOTER or n != _FOOTER.size - _RECORD_HEAD.size:
            raise Damaged("no footer at the end of the file")
        if not 0 < summary_start <= summary_offset_start <= footer_at:
            raise Damaged("the file has no summary section (an index of its chunks)")
        if crc:
            summary = _read_at(f, summary_start, footer_at - summary_start)
            head = struct.pack("<BQQQ", Opcode.FOOTER, n, summary_start, summary_offset_start)
            if zlib.crc32(head, zlib.crc32(summary)) != crc:
                raise Damaged("its summary section does not match its CRC")
        f.seek(0)
        reader = SeekingReader(f, record_size_limit=RECORD_LIMIT)
        run.header = reader.get_header()
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            raise Damaged("the file has no summary statistics")
        run.schemas, run.channels, run.statistics = summary.schemas, summary.channels, summary.statistics
        run.chunk_indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        run.metadata_indexes = sorted(summary.metadata_indexes, key=lambda m: m.offset)
        for ch in run.channels.values():
            if ch.schema_id and ch.schema_id not in run.schemas:
                raise Damaged(f"channel {ch.topic} names schema {ch.schema_id}, which the file does not have")
        end = len(MAGIC)
        for c in run.chunk_indexes:
            if (
                c.chunk_start_offset < end
                or c.chunk_start_offset + c.chunk_length + c.message_index_length > summary_start
            ):
                raise Damaged(f"the chunk at byte {c.chunk_start_offset} lies outside the data section")
            _check_record(f, c.chunk_start_offset, c.chunk_length, Opcode.CHUNK, "chunk")
            end = c.chunk_start_offset + c.chunk_length + c.message_index_length
            for offset in c.message_index_offsets.values():
                if not c.chunk_start_offset + c.chunk_length <= offset < end:
                    raise Damaged(f"a message index of the chunk at byte {c.chunk_start_offset} lies outside it")
        for m in run.metadata_indexes:
            if m.offset < len(MAGIC) or m.offset + m.length > summary_start:
                raise Damaged(f"the metadata record {m.name!r} lies outside the data section")
            _check_record(f, m.offset, m.length, Opcode.METADATA, "metadata")
        for record in reader.iter_metadata():
            run.metadata.setdefault(record.name, dict(record.metadata))
        counts = run.statistics.channel_message_counts
        if counts and sum(counts.values()) != run.statistics.message_count:
            raise Damaged("its statistics do not add up")


def joined_parts(runs: list[Run], session_id: str) -> list:
    """The parts of one MCAP file holding every run: bytes, or ``(path, offset, length)``
    (409 for runs whose channels and schemas differ)."""
    schema_records, channel_records = _shared_records(runs, session_id)
    rb = RecordBuilder()
    first = runs[0].header
    Header(
        profile=first.profile if first else channels.PROFILE, library=first.library if first else channels.LIBRARY
    ).write(rb)
    for rec in (*schema_records, *channel_records):
        rec.write(rb)
    prefix = MAGIC + rb.end()
    parts: list = [prefix]
    pos = len(prefix)
    metadata_index, chunk_indexes = [], []
    for r in runs:
        for m in r.metadata_indexes:  # each run's metadata records, before its chunks
            parts.append((r.path, m.offset, m.length))
            metadata_index.append(MetadataIndex(offset=pos, length=m.length, name=m.name))
            pos += m.length
        pos = _copy_chunks(r, pos, parts, chunk_indexes)
    statistics = _joined_statistics(runs, len(schema_records), len(channel_records), chunk_indexes, metadata_index)
    parts.append(summary_section(pos, schema_records, channel_records, statistics, chunk_indexes, metadata_index))
    return parts


def _shared_records(runs: list[Run], session_id: str) -> tuple[list[Schema], list[Channel]]:
    """The union of the runs' schemas and channels, by id (409 when one id differs)."""
    schemas: dict[int, Schema] = {}
    chans: dict[int, Channel] = {}
    for r in runs:
        for table, records in ((schemas, r.schemas), (chans, r.channels)):
            for rid, rec in records.items():
                if table.setdefault(rid, rec) != rec:
                    raise ProtocolError(
                        f"the runs of session {session_id}'s recording do not share their channels and schemas "
                        f"(recorded by different versions): take its files from the data dir's recordings/",
                        409,
                    )
    return [schemas[i] for i in sorted(schemas)], [chans[i] for i in sorted(chans)]


def _copy_chunks(run: Run, pos: int, parts: list, chunk_indexes: list) -> int:
    """Append the run's chunks (adjacent ones as one part) and their indexes at ``pos`` in the
    joined file; returns where they end."""
    span = None  # (start in the file, length) of adjacent chunks, copied as one part
    for c in run.chunk_indexes:
        length = c.chunk_length + c.message_index_length
        if span is not None and span[0] + span[1] == c.chunk_start_offset:
            span = (span[0], span[1] + length)
        else:
            if span is not None:
                parts.append((run.path, *span))
            span = (c.chunk_start_offset, length)
        shift = pos - c.chunk_start_offset
        chunk_indexes.append(
            ChunkIndex(
                message_start_time=c.message_start_time,
                message_end_time=c.message_end_time,
                chunk_start_offset=c.chunk_start_offset + shift,
                chunk_length=c.chunk_length,
                message_index_offsets={k: v + shift for k, v in c.message_index_offsets.items()},
                message_index_length=c.message_index_length,
                compression=c.compression,
                compressed_size=c.compressed_size,
                uncompressed_size=c.uncompressed_size,
            )
        )
        pos += length
    if span is not None:
        parts.append((run.path, *span))
    return pos


def _joined_statistics(runs: list[Run], n_schemas: int, n_channels: int, chunk_indexes, metadata_index) -> Statistics:
    counts: dict[int, int] = collections.defaultdict(int)
    starts, ends = [], []
    for r in runs:
        stats = r.statistics
        for cid, n in stats.channel_message_counts.items():
            counts[cid] += n
        if stats.message_count:
            starts.append(stats.message_start_time)
            ends.append(stats.message_end_time)
    return Statistics(
        attachment_count=0,
        channel_count=n_channels,
        channel_message_counts=dict(counts),
        chunk_count=len(chunk_indexes),
        message_count=sum(counts.values()),
        message_end_time=max(ends, default=0),
        message_start_time=min(starts, default=0),
        metadata_count=len(metadata_index),
        schema_count=n_schemas,
    )
