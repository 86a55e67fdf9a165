"""The parts of a session recording on their own, on real segment files in a temporary
directory and read back by the real ``mcap`` reader: the writer side (:class:`ChunkWriter`:
chunks finished at their size, a full chunk left to the writer thread, bad payloads counted,
missed states, old chunks due) and the open snapshots (:class:`OpenSnapshots`: segments
pinned while a snapshot is open, the oldest beyond the limit, idle ones expired).
"""

from __future__ import annotations

import collections
import io
import json

from mcap.reader import make_reader

from server.recording import channels, snapshots, writer
from server.recording.segments import Segments
from server.recording.snapshots import OpenSnapshots, build_layout
from server.recording.writer import ChunkWriter, StateGaps

_ID = channels.CHANNEL_IDS
T0 = 1_700_000_000.0


def _state(k: int, seq: int | None = None) -> dict:
    return {"v": 1, "seq": k if seq is None else seq, "t": k * 0.002, "q": [0.1] * 3, "qd": [0.0] * 3, "x": [0.0] * 3}


def _writer(tmp_path, segment_bytes: int = 64 * 1024) -> tuple[ChunkWriter, list]:
    finished = []
    segments = Segments(tmp_path, 8 * segment_bytes, segment_bytes, "s-parts")
    return ChunkWriter(segments, lambda: finished.append(segments.chunks)), finished


def _queue(states) -> collections.deque:
    return collections.deque((_ID[channels.STATE], T0 + k * 0.002, s) for k, s in enumerate(states))


def test_state_gaps_count_missing_seqs_and_restarts():
    gaps = StateGaps()
    assert [gaps.check(s) for s in (1, 2, None, 3)] == [None, None, None, None]
    assert gaps.check(6) == {"first_seq": 4, "last_seq": 5, "missed": 2, "missed_total": 2}
    assert gaps.check(2) is None  # back: the robot restarted
    assert (gaps.missed, gaps.gaps, gaps.restarts) == (2, 1, 1)


def test_the_writer_finishes_chunks_at_their_size_and_reports_each(tmp_path):
    w, finished = _writer(tmp_path)
    assert w.chunk_bytes == 16 * 1024  # a quarter of a segment, at least 16 KiB
    queue = _queue(_state(k) for k in range(2000))
    assert w.drain(queue, limit=500) == 500 and len(queue) == 1500
    assert w.drain(queue) == 1500 and not queue
    assert finished and finished == sorted(finished)  # one report per chunk, chunks accumulate
    w.finish_chunk()
    assert w.messages == 2000 and w.segments.chunks == finished[-1] and not w.chunk.messages


def test_without_finish_the_writer_stops_at_a_full_chunk(tmp_path):
    w, finished = _writer(tmp_path)
    queue = _queue(_state(k) for k in range(2000))
    n = w.drain(queue, finish=False)
    assert 0 < n < 2000 and len(queue) == 2000 - n
    assert w.full and not finished  # left to the writer thread


def test_the_writer_counts_bad_payloads_and_records_missed_states(tmp_path):
    w, _ = _writer(tmp_path)
    queue = _queue([_state(0), {**_state(1), "q": [float("nan")]}, _state(5)])
    queue.append((_ID[channels.STATE], float("nan"), _state(6)))  # no log time
    assert w.drain(queue) == 4
    assert (w.invalid, w.messages) == (2, 3)  # two states and the gap between them
    assert (w.gaps.missed, w.gaps.gaps) == (4, 1)


def test_a_chunk_is_due_when_its_first_message_is_old(tmp_path):
    w, _ = _writer(tmp_path)
    assert not w.due  # nothing in it
    w.drain(_queue([_state(0)]))
    assert not w.due
    w.chunk.opened -= writer.CHUNK_SECONDS + 1.0
    assert w.due


def _layout():
    return build_layout(channels.SESSION_CHANNELS, [(channels.METADATA_ROBOT, {"robot_id": "r1"})])


def test_an_open_snapshot_pins_its_segments_and_is_a_complete_mcap(tmp_path):
    w, _ = _writer(tmp_path)
    w.drain(_queue(_state(k) for k in range(3000)))
    w.finish_chunk()
    table = OpenSnapshots()
    snap = table.open(_layout(), w.segments.items, {"messages": w.messages})
    assert len(table) == 1 and table.get(snap.id) is snap
    assert all(seg.pins == 1 for seg in snap.segments) and all(seg.chunks for seg in snap.segments)
    reader = make_reader(io.BytesIO(snap.read(0, snap.size)), validate_crcs=True)
    seqs = [json.loads(m.data)["seq"] for _, _, m in reader.iter_messages()]
    assert seqs == list(range(3000))
    assert table.release(snap.id) and not table.release(snap.id)
    assert all(seg.pins == 0 for seg in snap.segments) and len(table) == 0


def test_the_oldest_snapshots_beyond_the_limit_and_idle_ones_are_to_release(tmp_path):
    w, _ = _writer(tmp_path)
    w.drain(_queue(_state(k) for k in range(100)))
    w.finish_chunk()
    table, layout = OpenSnapshots(), _layout()
    opened = [table.open(layout, w.segments.items, {}).id for _ in range(snapshots.MAX_SNAPSHOTS + 2)]
    assert table.over_limit() == opened[:2]
    assert table.expired() == []
    for sid in opened[:3]:
        table.get(sid).last_access -= snapshots.SNAPSHOT_TTL_S + 1.0
    table.read(opened[0])  # a read keeps it
    assert table.expired() == opened[1:3]
    assert table.ids() == opened
