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
  A single run is its file as it is; several runs are joined without re-encoding
  (:func:`server.recording.runs.joined_parts`);
- :meth:`~KeptRecordings.delete`: its files and its owner file.

Every file is checked before it is listed as readable or served
(:func:`server.recording.runs.inspect`); a file that fails is listed with ``damaged`` (why)
and refused (409).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
import re
import threading
from pathlib import Path

from server.recording import channels
from server.recording.runs import Run, inspect, joined_parts
from server.recording.snapshots import MAX_RANGE_BYTES, Snapshot, check_range, range_reply
from server.wire.keys import valid_id
from server.wire.protocol import ProtocolError

log = logging.getLogger(__name__)

#: A kept file's name: the session id, the recorder's start (UTC) and, when two runs started
#: in the same second, a number.
FILE_RE = re.compile(r"^(?P<sid>[A-Za-z0-9_-]{1,64}?)-(?P<start>\d{8}T\d{6}Z)(?:-(?P<n>\d+))?\.mcap$")
OWNER_SUFFIX = ".owner.json"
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
        check_range(offset, length)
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
        return range_reply(snap.id, snap.size, offset, data)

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
