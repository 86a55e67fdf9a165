"""Kept recordings: the MCAP files sessions leave in ``<data-dir>/recordings/``, listed, read
as one MCAP per session, and deleted.

When a recorder closes (the session is deleted, or the service stops) it keeps its recording
as ``<session id>-<start, UTC>.mcap`` (:meth:`SessionRecorder.close`); :func:`write_owner`
puts the session's coach-token hash beside it (``<session id>.owner.json``, 0600), so that
deleting a kept recording needs the coach token of its session, as deleting the session did.
A session restored by a restarted service records anew, so a session can have one kept file
per service run.

:class:`KeptRecordings` reads them:

- :meth:`~KeptRecordings.listing`: one entry per session (robot, model, start and end time,
  bytes on disk, runs), newest first;
- :meth:`~KeptRecordings.chunk`: one byte range of a session's kept recording as ONE complete
  MCAP file (for the RPC ``kept_recording.get``, read range by range like ``recording.get``).
  A single run is its file as it is; several runs are joined without re-encoding: the header,
  the union of their schemas and channels, each run's metadata records and chunks (with their
  message indexes) copied as they are, and a summary section computed for them;
- :meth:`~KeptRecordings.delete`: its files and its owner file.

Every file is checked before it is listed as readable or served: magic at both ends, the
footer, the summary section against its CRC, every chunk and metadata record where its
index says. A file that fails is listed with ``damaged`` (why) and refused (409); the
contents of the chunks are not read (an MCAP reader checks their CRCs).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
import re
import struct
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from server.recording import channels
from server.recording.chunks import MAGIC
from server.recording.snapshots import MAX_RANGE_BYTES, Snapshot
from server.wire.keys import valid_id
from server.wire.protocol import ProtocolError

log = logging.getLogger(__name__)

#: A kept file's name: the session id, the recorder's start (UTC) and, when two runs started
#: in the same second, a number.
FILE_RE = re.compile(r"^(?P<sid>[A-Za-z0-9_-]{1,64}?)-(?P<start>\d{8}T\d{6}Z)(?:-(?P<n>\d+))?\.mcap$")
OWNER_SUFFIX = ".owner.json"
#: The largest record read from a kept file's summary or metadata (a damaged length field
#: must not make the service allocate gigabytes).
RECORD_LIMIT = 64 * 1024 * 1024
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary_start, summary_offset_start, crc
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_VIEWS = 8  # joined views kept in memory


def kept_name(session_id: str, started_at_utc: str, n: int = 0) -> str:
    """The file name of a kept recording (``started_at_utc``: ``%Y%m%dT%H%M%SZ``)."""
    return f"{session_id}-{started_at_utc}{f'-{n}' if n else ''}.mcap"


def write_owner(directory: Path, session_id: str, token_hash: str) -> None:
    """Keep the coach-token hash of ``session_id`` beside its kept recording (0600); never raises."""
    try:
        path = Path(directory) / f"{session_id}{OWNER_SUFFIX}"
        tmp = path.with_name(path.name + ".partial")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump({"session_id": session_id, "token_hash": token_hash}, f)
        os.replace(tmp, path)
    except OSError as exc:
        log.warning(
            "recording %s: could not keep its owner (deleting it will need the file removed by hand): %s",
            session_id,
            exc,
        )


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


def _float(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if out == out and abs(out) != float("inf") else None


class KeptRecordings:
    """The kept recordings in ``directory`` (see the module docstring). Thread-safe."""

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        self._lock = threading.Lock()
        self._runs: dict[Path, Run] = {}  # checked files, by path (again when size or mtime change)
        self._views: collections.OrderedDict[str, Snapshot] = collections.OrderedDict()

    # ------------------------------------------------------------------ files
    def _files(self) -> dict[str, list[Path]]:
        """Session id -> its kept files, in the order of their runs."""
        out: dict[str, list[tuple[tuple, Path]]] = collections.defaultdict(list)
        try:
            entries = list(os.scandir(self.directory))
        except FileNotFoundError:
            return {}
        for entry in entries:
            m = FILE_RE.match(entry.name)
            if m is None or not entry.is_file(follow_symlinks=False):
                continue
            out[m.group("sid")].append(((m.group("start"), int(m.group("n") or 0)), Path(entry.path)))
        return {sid: [p for _, p in sorted(files)] for sid, files in out.items()}

    def files_of(self, session_id: str) -> list[Path]:
        """The kept files of ``session_id`` (404 for an id that is not valid, or none kept)."""
        if not valid_id(session_id):
            raise ProtocolError(f"unknown recording {session_id!r}", 404)
        files = self._files().get(session_id)
        if not files:
            raise ProtocolError(f"no kept recording of session {session_id}", 404)
        return files

    def has(self, session_id: str) -> bool:
        return valid_id(session_id) and bool(self._files().get(session_id))

    def _run(self, path: Path) -> Run:
        try:
            st = path.stat()
        except FileNotFoundError:
            raise ProtocolError(f"the kept recording {path.name} was deleted meanwhile", 404) from None
        with self._lock:
            run = self._runs.get(path)
        if run is not None and (run.size, run.mtime_ns) == (st.st_size, st.st_mtime_ns):
            return run
        try:
            run = inspect(path)
        except FileNotFoundError:
            raise ProtocolError(f"the kept recording {path.name} was deleted meanwhile", 404) from None
        with self._lock:
            self._runs[path] = run
        return run

    def _forget(self, paths) -> None:
        with self._lock:
            for p in paths:
                self._runs.pop(p, None)

    # ------------------------------------------------------------------ listing
    def listing(self, live: set[str] | frozenset = frozenset()) -> list[dict]:
        """One entry per session with a kept recording, newest (by end) first."""
        out = []
        files = self._files()
        present = {p for paths in files.values() for p in paths}
        with self._lock:  # the checks of files gone since are forgotten
            for p in [p for p in self._runs if p not in present]:
                del self._runs[p]
        for sid, paths in files.items():
            runs = []
            for p in paths:
                try:
                    runs.append(self._run(p))
                except ProtocolError:  # deleted meanwhile
                    continue
            if runs:
                out.append(self._entry(sid, runs, sid in live))
        out.sort(key=lambda e: (e["ended_at"] or 0.0, e["session_id"]), reverse=True)
        return out

    @staticmethod
    def _entry(sid: str, runs: list[Run], live: bool) -> dict:
        good = [r for r in runs if r.damaged is None]
        robot = (
            next((r.metadata.get(channels.METADATA_ROBOT) for r in good if channels.METADATA_ROBOT in r.metadata), None)
            or {}
        )
        started = None
        for r in good:
            started = _float(r.metadata.get(channels.METADATA_SESSION, {}).get("started_at"))
            if started is None and r.statistics.message_count:
                started = r.statistics.message_start_time / 1e9
            if started is not None:
                break
        ended = None
        for r in reversed(good):
            if r.statistics.message_count:
                ended = r.statistics.message_end_time / 1e9
                break
        if ended is None:
            ended = max(r.mtime_ns for r in runs) / 1e9
        damaged = "; ".join(f"{r.path.name}: {r.damaged}" for r in runs if r.damaged) or None
        return {
            "session_id": sid,
            "robot_id": robot.get("robot_id"),
            "model": robot.get("model"),
            "started_at": started,
            "ended_at": ended,
            "size_bytes": sum(r.size for r in runs),
            "runs": len(runs),
            "messages": sum(r.statistics.message_count for r in good),
            "session_live": live,
            "damaged": damaged,
        }

    # ------------------------------------------------------------------ download
    def view(self, session_id: str) -> Snapshot:
        """The session's kept recording as one MCAP file (parts to read, size); its ``id`` is a
        fingerprint of the files it is made of. 404: none kept; 409: damaged, or runs that
        cannot be joined."""
        runs = [self._run(p) for p in self.files_of(session_id)]
        fingerprint = hashlib.sha256(
            "\n".join(f"{r.path.name}:{r.size}:{r.mtime_ns}" for r in runs).encode()
        ).hexdigest()[:24]
        with self._lock:
            snap = self._views.get(fingerprint)
            if snap is not None:
                self._views.move_to_end(fingerprint)
                return snap
        damaged = [r for r in runs if r.damaged]
        if damaged:
            raise ProtocolError(
                f"the kept recording of session {session_id} is damaged ({damaged[0].path.name}: "
                f"{damaged[0].damaged}); delete it (DELETE /api/recordings/{session_id}) or "
                f"repair the file in the data dir's recordings/",
                409,
            )
        if len(runs) == 1:
            snap = Snapshot(fingerprint, [(runs[0].path, 0, runs[0].size)], runs[0].size, [], 0.0)
        else:
            parts = joined_parts(runs, session_id)
            snap = Snapshot(fingerprint, parts, sum(len(p) if isinstance(p, bytes) else p[2] for p in parts), [], 0.0)
        with self._lock:
            self._views[fingerprint] = snap
            while len(self._views) > _VIEWS:
                self._views.popitem(last=False)
        return snap

    def chunk(
        self, session_id: str, offset: int = 0, length: int = MAX_RANGE_BYTES, snapshot: str | None = None
    ) -> dict:
        """One byte range of the session's kept recording, the reply of ``recording.get``'s
        form: ``{"snapshot", "size", "offset", "length", "data" (base64), "done"}``; ``snapshot``
        is the fingerprint of the first reply (409 when the files changed since)."""
        import base64

        if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
            raise ProtocolError(f"offset must be an integer >= 0, got {offset!r}")
        if isinstance(length, bool) or not isinstance(length, int) or not 0 < length <= MAX_RANGE_BYTES:
            raise ProtocolError(f"length must be an integer in 1..{MAX_RANGE_BYTES}, got {length!r}")
        if snapshot is not None and not isinstance(snapshot, str):
            raise ProtocolError(f"snapshot must be a string, got {snapshot!r}")
        snap = self.view(session_id)
        if snapshot is not None and snapshot != snap.id:
            raise ProtocolError(
                f"the kept recording of session {session_id} changed during the download: download it again", 409
            )
        if offset > snap.size:
            raise ProtocolError(f"offset {offset} is past the end of the recording ({snap.size} bytes)")
        try:
            data = snap.read(offset, length) if offset < snap.size else b""
        except FileNotFoundError:
            raise ProtocolError(f"the kept recording of session {session_id} was deleted meanwhile", 404) from None
        except OSError as exc:
            raise ProtocolError(f"the kept recording of session {session_id} cannot be read: {exc}", 409) from None
        return {
            "snapshot": snap.id,
            "size": snap.size,
            "offset": offset,
            "length": len(data),
            "data": base64.b64encode(data).decode("ascii"),
            "done": offset + len(data) >= snap.size,
        }

    # ------------------------------------------------------------------ owner, delete
    def owner(self, session_id: str) -> str | None:
        """The coach-token hash kept for ``session_id`` (None: none kept, or unreadable)."""
        if not valid_id(session_id):
            return None
        try:
            data = json.loads((self.directory / f"{session_id}{OWNER_SUFFIX}").read_text())
            value = data.get("token_hash") if data.get("session_id") == session_id else None
        except (OSError, ValueError, AttributeError):
            return None
        return value if isinstance(value, str) and value else None

    def delete(self, session_id: str) -> dict:
        """Delete the session's kept files and its owner file: ``{"deleted", "files", "freed_bytes"}``."""
        paths = self.files_of(session_id)
        freed = 0
        for p in paths:
            try:
                size = p.stat().st_size
                p.unlink()
                freed += size
            except FileNotFoundError:
                pass
        self._forget(paths)
        try:
            (self.directory / f"{session_id}{OWNER_SUFFIX}").unlink()
        except FileNotFoundError:
            pass
        log.info("kept recording of session %s deleted (%d file(s), %d bytes)", session_id, len(paths), freed)
        return {"deleted": session_id, "files": len(paths), "freed_bytes": freed}


def joined_parts(runs: list[Run], session_id: str) -> list:
    """The parts of one MCAP file holding every run: bytes, or ``(path, offset, length)``."""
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
    rb = RecordBuilder()
    first = runs[0].header
    Header(
        profile=first.profile if first else channels.PROFILE, library=first.library if first else channels.LIBRARY
    ).write(rb)
    schema_records = [schemas[i] for i in sorted(schemas)]
    channel_records = [chans[i] for i in sorted(chans)]
    for rec in (*schema_records, *channel_records):
        rec.write(rb)
    prefix = MAGIC + rb.end()
    parts: list = [prefix]
    pos = len(prefix)
    metadata_index, chunk_indexes = [], []
    counts: dict[int, int] = collections.defaultdict(int)
    starts, ends = [], []
    for r in runs:
        for m in r.metadata_indexes:  # each run's metadata records, before its chunks
            parts.append((r.path, m.offset, m.length))
            metadata_index.append(MetadataIndex(offset=pos, length=m.length, name=m.name))
            pos += m.length
        span = None  # (start in the file, length) of adjacent chunks, copied as one part
        for c in r.chunk_indexes:
            length = c.chunk_length + c.message_index_length
            if span is not None and span[0] + span[1] == c.chunk_start_offset:
                span = (span[0], span[1] + length)
            else:
                if span is not None:
                    parts.append((r.path, *span))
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
            parts.append((r.path, *span))
        stats = r.statistics
        for cid, n in stats.channel_message_counts.items():
            counts[cid] += n
        if stats.message_count:
            starts.append(stats.message_start_time)
            ends.append(stats.message_end_time)
    statistics = Statistics(
        attachment_count=0,
        channel_count=len(channel_records),
        channel_message_counts=dict(counts),
        chunk_count=len(chunk_indexes),
        message_count=sum(counts.values()),
        message_end_time=max(ends, default=0),
        message_start_time=min(starts, default=0),
        metadata_count=len(metadata_index),
        schema_count=len(schema_records),
    )
    parts.append(summary_section(pos, schema_records, channel_records, statistics, chunk_indexes, metadata_index))
    return parts


def summary_section(data_end: int, schema_records, channel_records, statistics, chunk_indexes, metadata_index) -> bytes:
    """DataEnd, the summary section (its offsets), footer (with the summary's CRC) and magic of
    a file whose data section ends at ``data_end``."""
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
        if rb.count > start:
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
