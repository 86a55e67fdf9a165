"""Record a coaching session to MCAP, bounded on disk, downloadable while it records.

The control thread calls :class:`SessionRecorder`'s ``state`` / ``command`` / ``telemetry`` /
``gesture`` / ``event`` at up to 500 Hz; each call only appends a tuple to a bounded queue
(O(1), never blocks, never raises: a full queue drops the message and counts it). The queued
messages are encoded as JSON into MCAP chunks of about ``writer.CHUNK_BYTES`` (or
``CHUNK_SECONDS`` of data); a writer thread compresses each finished chunk (zstd) and appends
it, with its message indexes, to the current *segment* file of the session's directory. Who encodes: the writer
thread by default; in the service, the scheduler, in the slack after each tick
(``encode_in_writer=False``, :meth:`SessionRecorder.encode_pending`), so that no other Python
thread holds the interpreter lock while the control thread needs it.

Missed states: a state whose robot ``seq`` is not the one after the last recorded state's
adds a ``/robot/state_missed`` message (first and last missing seq) and counts them
(``missed_states``, ``state_gaps``; a ``seq`` that goes back, a restarted robot, counts as a
``state_seq_restarts``). :meth:`SessionRecorder.configuration` writes the session's coaching
parameters, learner and weights (``/session/configuration``; the first also as metadata).

The parts: chunk encoding (:mod:`server.recording.chunks`), the writer side that encodes the
queue into chunks and writes them (:mod:`server.recording.writer`), the segment files with the
disk cap (:mod:`server.recording.segments`), snapshots (:mod:`server.recording.snapshots`).

Bounded on disk: a segment is closed at ``cap_bytes / SEGMENTS_PER_CAP``; when the segments
together exceed ``cap_bytes`` the oldest are deleted, and their chunks and messages counted
(``dropped_chunks``, ``dropped_chunk_messages``).

Downloads while recording: :meth:`SessionRecorder.open_snapshot` finishes the chunk in
progress and freezes the list of chunks kept; the snapshot is a complete MCAP file built on
the fly from a prefix (magic, header, schemas, channels, metadata), the chunk bytes read from
the segment files, and a summary section (schemas, channels, statistics, chunk and metadata
indexes, footer) computed for exactly those chunks. Segments a snapshot uses are not deleted
until it is released (its last byte read, or idle for ``snapshots.SNAPSHOT_TTL_S``).
:func:`recording_chunk` serves one byte range of a snapshot to the service's RPC
(``recording.get``).

Log time of every message, on every channel, is the wall-clock time ``t`` given by the caller
(ns since the Unix epoch); the payload's own ``t`` (robot / session clock) is kept inside the
message, and a state's or command's MCAP ``sequence`` is its publisher's ``seq``.
"""

from __future__ import annotations

import collections
import logging
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Iterator

from server.recording import channels
from server.recording.kept import kept_name
from server.recording.segments import Segments
from server.recording.snapshots import (  # noqa: F401  (re-exported: the recorder's API)
    MAX_RANGE_BYTES,
    OpenSnapshots,
    RecordingClosed,
    build_layout,
    recording_chunk,
)
from server.recording.writer import ChunkWriter
from server.wire.keys import valid_id

log = logging.getLogger(__name__)

#: Disk cap of one session's recording (segments together), bytes.
DEFAULT_CAP_BYTES = 64 * 1024 * 1024
#: Environment variable: another cap, MB (e.g. to reach it sooner in ``bench soak --cap-mb``).
CAP_ENV = "DMP_COACH_RECORDING_CAP_MB"
#: Segments per cap: the granularity of what is dropped when the cap is reached.
SEGMENTS_PER_CAP = 8
#: Messages waiting for the writer, at most (about 10 s of a 500 Hz session).
QUEUE_LIMIT = 20_000
#: Messages the writer encodes per turn before letting a snapshot in.
DRAIN_BATCH = 2_000
#: The writer's poll period when the queue is empty, seconds.
POLL_S = 0.1
#: Without ``encode_in_writer``, the writer wakes at least this often (time-based chunk ends), s.
WRITER_WAKE_S = 1.0

_ID = channels.CHANNEL_IDS
_STATE, _COMMAND, _TELEMETRY = _ID[channels.STATE], _ID[channels.COMMAND], _ID[channels.TELEMETRY]
_GESTURE, _EVENTS, _CONFIGURATION = _ID[channels.GESTURE], _ID[channels.EVENTS], _ID[channels.CONFIGURATION]


def default_cap_bytes() -> int:
    """``DEFAULT_CAP_BYTES``, or ``CAP_ENV`` MB when set (``ValueError`` when not a number)."""
    text = os.environ.get(CAP_ENV, "").strip()
    if not text:
        return DEFAULT_CAP_BYTES
    try:
        return int(float(text) * 1e6)
    except ValueError:
        raise ValueError(f"{CAP_ENV} must be a number of MB, got {text!r}") from None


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
    cap_bytes : int, optional
        Disk cap of the segments, bytes (at least 64 KiB; default :func:`default_cap_bytes`).
    configuration : dict, optional
        The session's configuration when recording begins (``learner``, ``coupling``,
        ``gesture``, ``weights``, ...): the ``configuration`` metadata record and the first
        ``/session/configuration`` message (``reason`` "start").

    Notes
    -----
    A payload is encoded later, by the writer thread: pass a dict (or pydantic model) that is
    not changed after the call, or the JSON bytes already published (cheapest: no encoding).
    """

    def __init__(
        self,
        directory: Path,
        session_id: str,
        *,
        robot: dict,
        cap_bytes: int | None = None,
        encode_in_writer: bool = True,
        configuration: dict | None = None,
    ):
        if not valid_id(session_id):
            raise ValueError(f"invalid session id {session_id!r}")
        cap_bytes = default_cap_bytes() if cap_bytes is None else int(cap_bytes)
        if cap_bytes < 64 * 1024:
            raise ValueError(f"cap_bytes must be at least 65536, got {cap_bytes}")
        self.session_id = session_id
        self.cap_bytes = cap_bytes
        self.directory = Path(directory) / session_id
        if self.directory.exists():
            shutil.rmtree(self.directory)
        self.directory.mkdir(parents=True)
        self.started_at = time.time()
        self._layout = build_layout(channels.SESSION_CHANNELS, self._metadata(robot, configuration))

        # producer side: lock-free appends (deque.append is atomic); the lock only for drops
        self._queue: collections.deque = collections.deque()
        self._drop_lock = threading.Lock()
        self._dropped_messages = 0

        # writer side, guarded by self._lock
        self._lock = threading.Lock()
        self._segments = Segments(self.directory, cap_bytes, cap_bytes // SEGMENTS_PER_CAP, session_id)
        self._writer = ChunkWriter(self._segments, self._publish_stats)
        self._snapshots = OpenSnapshots()
        self._stats: dict = {}
        self._publish_stats()

        # False: the owner encodes the queue (``encode_pending``, the service's scheduler in the
        # slack of its ticks) and the writer thread only compresses and writes finished chunks
        self.encode_in_writer = bool(encode_in_writer)
        self._chunk_full = threading.Event()
        self._closed = False
        if configuration is not None:
            self.configuration(self.started_at, {"reason": "start", **configuration})
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"recorder-{session_id}", daemon=True)
        self._thread.start()

    def _metadata(self, robot: dict, configuration: dict | None) -> list[tuple[str, dict]]:
        session = {
            "session_id": self.session_id,
            "started_at": repr(self.started_at),
            "log_time": "wall clock of the service, ns since the Unix epoch, on every channel",
            "cap_bytes": str(self.cap_bytes),
            "recorder": channels.LIBRARY,
        }
        out = [(channels.METADATA_ROBOT, robot or {}), (channels.METADATA_SESSION, session)]
        if configuration is not None:
            out.append((channels.METADATA_CONFIGURATION, configuration))
        return out

    # ------------------------------------------------------------------ producer (any thread)
    def _put(self, channel_id: int, t: float, payload) -> None:
        if len(self._queue) >= QUEUE_LIMIT or self._closed:
            with self._drop_lock:
                self._dropped_messages += 1
            return
        self._queue.append((channel_id, t, payload))

    def state(self, t: float, payload: dict) -> None:
        """A robot state (``StatePayload`` fields, a dict, model or its JSON bytes) at wall time ``t``."""
        self._put(_STATE, t, payload)

    def command(self, t: float, payload: dict) -> None:
        """A command (``CommandPayload`` fields) at wall time ``t``."""
        self._put(_COMMAND, t, payload)

    def telemetry(self, t: float, payload: dict) -> None:
        """A telemetry sample (``TelemetryPayload`` fields; |C_y| is added as ``c_y_norm``)."""
        self._put(_TELEMETRY, t, payload)

    def gesture(self, t: float, gesture: dict, source: str) -> None:
        """A gesture as received (point / skeleton / release) and its door: rest, ws or zenoh."""
        self._put(_GESTURE, t, (gesture, source))

    def event(self, t: float, kind: str, detail: dict) -> None:
        """A session event (coaching_start, coaching_pause, coaching_stop, step, undo, pattern, load, calibration)."""
        self._put(_EVENTS, t, (kind, detail))

    def configuration(self, t: float, configuration: dict) -> None:
        """The session's configuration (``reason``: start, step, undo, redo, load; ``learner``,
        ``coupling``, ``gesture``, ``weights``, ``behaviour_version``, ``step``): at start and
        after every change of the weights, so the recording alone reproduces the session."""
        self._put(_CONFIGURATION, t, configuration)

    # ------------------------------------------------------------------ encoding, writer thread
    def encode_pending(self, limit: int) -> int:
        """Encode up to ``limit`` queued messages into the chunk in progress, if that can be done
        at once: never waits for the lock, never compresses (a full chunk is left to the writer
        thread). Returns how many were encoded (0: nothing to do now)."""
        writer = self._writer
        if not self._queue or writer.full:
            return 0
        if not self._lock.acquire(blocking=False):
            return 0
        try:
            n = writer.drain(self._queue, limit, finish=False)
        finally:
            self._lock.release()
        if writer.full:
            self._chunk_full.set()  # the writer finishes it
        return n

    def _run(self) -> None:
        writer = self._writer
        while not self._stop.is_set():
            try:
                if self.encode_in_writer and self._queue:
                    with self._lock:
                        writer.drain(self._queue, DRAIN_BATCH)
                elif writer.full:  # filled by ``encode_pending``
                    with self._lock:
                        writer.finish_chunk()
                elif self.encode_in_writer:
                    time.sleep(POLL_S)
                    self._expire_snapshots()
                else:  # woken when a chunk is full: no polling (no thread waking for the GIL)
                    self._chunk_full.wait(WRITER_WAKE_S)
                    self._chunk_full.clear()
                    self._expire_snapshots()
                if writer.due:
                    with self._lock:
                        writer.finish_chunk()
                self._segments.delete_dropped()
            except Exception:  # never let the writer die: the recording would silently stop
                log.exception("recording %s: writer error", self.session_id)
                time.sleep(1.0)

    # ------------------------------------------------------------------ snapshots
    def open_snapshot(self) -> tuple[str, int]:
        """Freeze what is kept now as a complete MCAP; returns ``(snapshot id, size in bytes)``.

        Everything queued before the call is in it. The snapshot stays readable (its segments
        are kept) until its last byte is read, :meth:`release_snapshot`, or ``SNAPSHOT_TTL_S``
        without a read.
        """
        self._expire_snapshots()
        with self._lock:
            if self._closed and not self._segments.items:
                raise RecordingClosed(f"the recording of {self.session_id} is closed")
            self._writer.drain(self._queue)
            self._writer.finish_chunk()
            counters = {k: v for k, v in self._stats_locked().items() if k != "queued"}
            snap = self._snapshots.open(self._layout, self._segments.items, counters)
            for sid in self._snapshots.over_limit():
                self._release_locked(sid)
        return snap.id, snap.size

    def snapshot_size(self, snapshot_id: str) -> int | None:
        """The size of an open snapshot, None if unknown or released."""
        with self._lock:
            snap = self._snapshots.get(snapshot_id)
            return None if snap is None else snap.size

    def read_snapshot(self, snapshot_id: str, offset: int, length: int) -> bytes:
        """Bytes ``[offset, offset + length)`` of a snapshot (``KeyError`` if unknown or released)."""
        with self._lock:
            snap = self._snapshots.read(snapshot_id)
        data = snap.read(offset, length)
        if offset + len(data) >= snap.size:
            self.release_snapshot(snapshot_id)
        return data

    def release_snapshot(self, snapshot_id: str) -> None:
        with self._lock:
            self._release_locked(snapshot_id)
        self._segments.delete_dropped()

    def _release_locked(self, snapshot_id: str) -> None:
        if self._snapshots.release(snapshot_id):  # its segments unpinned: the cap applies to them
            self._segments.enforce_cap()
            self._publish_stats()

    def _expire_snapshots(self) -> None:
        if not self._snapshots:
            return
        with self._lock:
            for sid in self._snapshots.expired():
                self._release_locked(sid)
        self._segments.delete_dropped()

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
        """The counters, without waiting for the writer (a write or an unlink can wait for the
        disk for seconds while the kernel writes back; the service's RPC threads call this): as
        of the last chunk written, with ``messages`` / ``queued`` / ``dropped_messages`` of now.

        ``bytes_on_disk``, ``messages`` (written), ``dropped_messages`` (queue full or closed),
        ``invalid_messages`` (not encodable), ``dropped_chunks`` / ``dropped_chunk_messages``
        (deleted by the cap or lost to a write error), ``missed_states`` / ``state_gaps`` (robot
        states not in the recording, by ``seq``) and ``state_seq_restarts``, ``queued``,
        ``cap_bytes``, ``segments`` (kept) and ``segments_opened``."""
        writer, gaps = self._writer, self._writer.gaps
        return {
            **self._stats,
            "messages": writer.messages,
            "dropped_messages": self._dropped_messages,
            "invalid_messages": writer.invalid,
            "missed_states": gaps.missed,
            "state_gaps": gaps.gaps,
            "state_seq_restarts": gaps.restarts,
            "queued": len(self._queue),
        }

    def _publish_stats(self) -> None:
        self._stats = self._stats_locked()  # one reference assignment: readers see old or new

    def _stats_locked(self) -> dict:
        seg, writer, gaps = self._segments, self._writer, self._writer.gaps
        return {
            "bytes_on_disk": seg.bytes_on_disk,
            "messages": writer.messages,
            "dropped_messages": self._dropped_messages,
            "invalid_messages": writer.invalid,
            "dropped_chunks": seg.dropped_chunks,
            "dropped_chunk_messages": seg.dropped_chunk_messages,
            "missed_states": gaps.missed,
            "state_gaps": gaps.gaps,
            "state_seq_restarts": gaps.restarts,
            "chunks": seg.chunks,
            "segments": len(seg.items),
            "segments_opened": seg.opened,
            "queued": len(self._queue),
            "cap_bytes": self.cap_bytes,
            "write_errors": seg.write_errors,
        }

    def flush(self) -> None:
        """Write everything queued so far and finish the chunk in progress."""
        with self._lock:
            self._writer.drain(self._queue)
            self._writer.finish_chunk()
        self._segments.delete_dropped()

    def _kept_path(self) -> Path:
        """``<directory>/<session_id>-<start, UTC>.mcap``, numbered when a run of the same
        session that started in the same second is kept already (:mod:`server.recording.kept`)."""
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(self.started_at))
        n = 0
        while (path := self.directory.parent / kept_name(self.session_id, stamp, n)).exists():
            n += 1
        return path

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
                kept = Path(keep) if not isinstance(keep, bool) else self._kept_path()
                tmp = kept.with_name(kept.name + ".partial")
                with open(tmp, "wb") as f:
                    for piece in self.snapshot():
                        f.write(piece)
                os.replace(tmp, kept)
        except Exception as exc:
            log.warning("recording %s: could not keep the recording: %s", self.session_id, exc)
            kept = None
        with self._lock:
            for sid in self._snapshots.ids():
                self._release_locked(sid)
            self._segments.close()
            self._publish_stats()
        shutil.rmtree(self.directory, ignore_errors=True)
        return kept
