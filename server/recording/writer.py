"""The writer side of a session recording: queued messages encoded into MCAP chunks, finished
chunks compressed and appended to the segment files.

:class:`ChunkWriter` takes the recorder's queued ``(channel id, t, payload)`` tuples (ids from
:data:`server.recording.channels.CHANNEL_IDS`), encodes each into the chunk in progress
(:class:`~server.recording.chunks.ChunkBuilder`; a state that does not follow the last one
adds a ``/robot/state_missed`` message, :class:`StateGaps`), and finishes a chunk at about
``CHUNK_BYTES`` of data (or ``CHUNK_SECONDS``): compressed (zstd) and appended to the
:class:`~server.recording.segments.Segments`. A payload that cannot be encoded is counted
(``invalid``), never raised. Not thread-safe: the recorder's lock guards it.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from typing import Callable

import zstandard

from server.recording import channels
from server.recording.chunks import ENCODERS, ChunkBuilder, publisher_seq
from server.recording.segments import Segments

log = logging.getLogger(__name__)

#: A chunk is finished at this many uncompressed bytes (at most a quarter of a segment) ...
CHUNK_BYTES = 512 * 1024
#: ... or when its oldest message is this old (wall clock of the writer), seconds.
CHUNK_SECONDS = 5.0
ZSTD_LEVEL = 3

_ID = channels.CHANNEL_IDS
_STATE, _COMMAND, _MISSED = _ID[channels.STATE], _ID[channels.COMMAND], _ID[channels.STATE_MISSED]


class StateGaps:
    """Missed robot states by ``seq``: :meth:`check` returns the ``/robot/state_missed``
    message for a state that does not follow the last one (None otherwise)."""

    def __init__(self):
        self.last: int | None = None
        self.missed = self.gaps = self.restarts = 0

    def check(self, seq: int | None) -> dict | None:
        last, self.last = self.last, seq if seq is not None else self.last
        if seq is None or last is None or seq == last + 1:
            return None
        if seq <= last:  # the robot restarted (or a duplicate): a new count from here
            self.restarts += 1
            return None
        n = seq - last - 1
        self.missed += n
        self.gaps += 1
        return {"first_seq": last + 1, "last_seq": seq - 1, "missed": n, "missed_total": self.missed}


class ChunkWriter:
    """Encodes a session recording's messages into chunks and writes them to ``segments``.

    Parameters
    ----------
    segments : Segments
        Where finished chunks go; the chunk size follows from its ``segment_bytes``.
    on_chunk : callable
        Called after every chunk finished (the recorder publishes its counters).

    Counters: ``messages`` (encoded), ``invalid`` (not encodable), ``gaps`` (missed states).
    """

    def __init__(self, segments: Segments, on_chunk: Callable[[], None]):
        self.segments = segments
        self.chunk_bytes = min(CHUNK_BYTES, max(16 * 1024, segments.segment_bytes // 4))
        self.chunk = ChunkBuilder(len(channels.SESSION_CHANNELS))
        self.gaps = StateGaps()
        self.messages = self.invalid = 0
        self._encoders = [None] + [ENCODERS[topic] for topic in channels.SESSION_CHANNELS]  # by channel id
        self._compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self._on_chunk = on_chunk

    @property
    def full(self) -> bool:
        """The chunk in progress is full (to finish)."""
        return len(self.chunk) >= self.chunk_bytes

    @property
    def due(self) -> bool:
        """The chunk in progress holds a message older than ``CHUNK_SECONDS`` (to finish)."""
        return bool(self.chunk.messages) and time.monotonic() - self.chunk.opened > CHUNK_SECONDS

    def drain(self, queue: deque, limit: int | None = None, finish: bool = True) -> int:
        """Encode messages taken from ``queue`` into the chunk in progress, finishing it when it
        is full; with ``finish`` False, stop when it is full instead. Returns how many."""
        n = 0
        while queue and (limit is None or n < limit):
            channel_id, t, payload = queue.popleft()
            n += 1
            try:
                self._add(channel_id, t, payload)
            except Exception as exc:  # bad payload: counted, never raised to anyone
                self.invalid += 1
                if self.invalid <= 5 or self.invalid % 1000 == 0:
                    log.warning(
                        "recording %s: %s message not recorded (%d so far): %s",
                        self.segments.name,
                        channels.SESSION_CHANNELS[channel_id - 1],
                        self.invalid,
                        exc,
                    )
            if len(self.chunk) >= self.chunk_bytes:
                if not finish:
                    break
                self.finish_chunk()
        return n

    def _add(self, channel_id: int, t: float, payload) -> None:
        if not 0.0 <= t < math.inf:  # False for NaN too; a non-number raises (counted invalid)
            raise ValueError(f"log time {t!r} is not a finite time >= 0")
        data = self._encoders[channel_id](payload)
        log_time = round(t * 1e9)
        seq = None
        if channel_id == _STATE or channel_id == _COMMAND:
            seq = publisher_seq(payload)
            if channel_id == _STATE:
                gap = self.gaps.check(seq)
                if gap is not None:  # recorded before the state that ends it, at its log time
                    self.chunk.add(_MISSED, log_time, self._encoders[_MISSED](gap))
                    self.messages += 1
        self.chunk.add(channel_id, log_time, data, seq)
        self.messages += 1

    def finish_chunk(self) -> None:
        """Compress the chunk in progress (if any) and append it to the current segment."""
        finished = self.chunk.finish(self._compressor)
        if finished is not None:
            self.segments.append(*finished)
        self._on_chunk()
