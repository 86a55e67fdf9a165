"""The segment files of one session's recording, bounded on disk.

Finished chunks are appended to the current segment file; a segment is closed at
``segment_bytes`` and a new one opened; when the segments together exceed ``cap_bytes`` the
oldest unpinned ones are dropped and their chunks and messages counted. A snapshot pins the
segments it reads so they outlive the cap until it is released. Not thread-safe: the
recorder's lock guards it, except :meth:`delete_dropped`, which removes the dropped files and
is called without the lock (an unlink can wait for the disk: the file's pages may be under
writeback, and nothing else should wait behind it).
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from server.recording.chunks import ChunkRef

log = logging.getLogger(__name__)


@dataclass
class Segment:
    number: int
    path: Path
    size: int = 0
    chunks: list[ChunkRef] = field(default_factory=list)
    pins: int = 0
    file: Any = None


class Segments:
    """The segments of a recording in ``directory`` (see the module docstring).

    Counters: ``dropped_chunks`` / ``dropped_chunk_messages`` (deleted by the cap or lost to a
    write error), ``write_errors``, ``opened`` (segments opened so far).
    """

    def __init__(self, directory: Path, cap_bytes: int, segment_bytes: int, name: str = ""):
        self.directory = Path(directory)
        self.cap_bytes, self.segment_bytes = int(cap_bytes), int(segment_bytes)
        self.name = name or self.directory.name
        self.items: list[Segment] = []
        self.opened = 0
        self.dropped_chunks = self.dropped_chunk_messages = self.write_errors = 0
        self._dropped_paths: collections.deque = collections.deque()  # to delete, without the lock
        self._open()

    @property
    def bytes_on_disk(self) -> int:
        return sum(s.size for s in self.items)

    @property
    def chunks(self) -> int:
        return sum(len(s.chunks) for s in self.items)

    def _open(self) -> None:
        self.opened += 1
        seg = Segment(self.opened, self.directory / f"segment-{self.opened:06d}.chunks")
        seg.file = open(seg.path, "wb")
        self.items.append(seg)

    def append(self, blob: bytes, ref: ChunkRef) -> None:
        """Write a finished chunk to the current segment; rotate and apply the cap."""
        seg = self.items[-1]
        try:
            seg.file.write(blob)
            seg.file.flush()
        except OSError as exc:  # disk full or gone: the chunk is lost, counted, recording goes on
            try:  # keep the segment's chunks contiguous: cut off what was partly written
                seg.file.seek(seg.size)
                seg.file.truncate()
            except OSError:
                pass
            self.write_errors += 1
            self.dropped_chunks += 1
            self.dropped_chunk_messages += ref.messages
            log.warning("recording %s: chunk not written: %s", self.name, exc)
            return
        ref.offset = seg.size
        seg.size += len(blob)
        seg.chunks.append(ref)
        if seg.size >= self.segment_bytes:
            seg.file.close()
            seg.file = None
            self._open()
        self.enforce_cap()

    def enforce_cap(self) -> None:
        """Delete the oldest closed, unpinned segments while the recording is over its cap."""
        total = self.bytes_on_disk
        while total > self.cap_bytes and len(self.items) > 1 and self.items[0].pins == 0:
            seg = self.items.pop(0)
            total -= seg.size
            self.dropped_chunks += len(seg.chunks)
            self.dropped_chunk_messages += sum(c.messages for c in seg.chunks)
            self._dropped_paths.append(seg.path)

    def delete_dropped(self) -> None:
        """Delete the files of the segments the cap dropped (any thread, no lock needed)."""
        while True:
            try:
                path = self._dropped_paths.popleft()
            except IndexError:
                return
            try:
                path.unlink()
            except OSError as exc:
                log.warning("recording %s: could not delete %s: %s", self.name, path, exc)

    def close(self) -> None:
        for seg in self.items:
            if seg.file is not None:
                seg.file.close()
                seg.file = None
        self.items = []
