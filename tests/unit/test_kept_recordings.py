"""Kept recordings (server/recording/kept.py) with real recorders and the real ``mcap`` reader.

A closed recorder's file is listed (robot, model, times, size, runs) and served range by range
as exactly that file; two service runs of one session (two recorders, the second started in
the same second: numbered) are served as ONE MCAP that the reader opens with CRC checks, with
both runs' messages and metadata; damaged files (cut short, garbage, a changed summary, a
chunk index pointing elsewhere) are listed as damaged and refused with 409; ids that are not
ids are unknown (404); files changing during a download are a 409; delete removes the files
and the owner file.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import stat
import struct
from collections import Counter

import pytest
from mcap.reader import NonSeekingReader, make_reader

from server.recording import channels
from server.recording.kept import FILE_RE, KeptRecordings, write_owner
from server.recording.recorder import SessionRecorder
from server.recording.runs import inspect
from server.wire.protocol import ProtocolError

ROBOT = {"robot_id": "r1", "model": "planar3", "n_joints": 3, "joint_names": ["j1", "j2", "j3"], "task_dim": 2}
T0 = 1_765_620_000.0


def _record(directory, sid: str, seconds: float, start: int = 0, **kwargs) -> SessionRecorder:
    rec = SessionRecorder(directory, sid, robot=ROBOT, cap_bytes=4 * 1024 * 1024, **kwargs)
    for k in range(start, start + int(seconds * 500)):
        t = T0 + k * 0.002
        q = [0.3 * math.sin(k * 0.002 + j) for j in range(3)]
        rec.state(t, {"v": 1, "seq": k, "t": k * 0.002, "q": q, "qd": q, "x": [1.0, 0.5, 0.0]})
        rec.command(t, {"v": 1, "seq": k, "t": k * 0.002, "q": q, "qd": q, "gesture_seq": 0})
        if k % 100 == 0:
            rec.event(t, "coaching_start", {"step": None})
    return rec


def _download(kept: KeptRecordings, sid: str, length: int = 64 * 1024) -> bytes:
    """What the API does: the first range opens the view, the others name its snapshot."""
    first = kept.chunk(sid, 0, length)
    out, offset = [base64.b64decode(first["data"])], first["length"]
    while offset < first["size"]:
        part = kept.chunk(sid, offset, length, first["snapshot"])
        out.append(base64.b64decode(part["data"]))
        offset += part["length"]
    assert part["done"] if offset > first["length"] else first["done"]
    return b"".join(out)


def _states(data: bytes) -> list[int]:
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    return [json.loads(m.data)["seq"] for _, ch, m in reader.iter_messages() if ch.topic == channels.STATE]


def test_a_kept_file_is_listed_and_served_as_it_is(tmp_path):
    directory = tmp_path / "recordings"
    path = _record(directory, "s-one", 2.0).close()
    assert FILE_RE.match(path.name).group("sid") == "s-one"
    kept = KeptRecordings(directory)
    [entry] = kept.listing({"s-other"})
    assert entry["session_id"] == "s-one" and entry["robot_id"] == "r1" and entry["model"] == "planar3"
    assert entry["runs"] == 1 and entry["damaged"] is None and entry["session_live"] is False
    assert entry["size_bytes"] == path.stat().st_size
    assert entry["ended_at"] == pytest.approx(T0 + 999 * 0.002) and entry["started_at"] > 0
    assert entry["messages"] == 1000 + 1000 + 10  # states, commands, events
    data = _download(kept, "s-one")
    assert data == path.read_bytes()
    assert _states(data) == list(range(1000))
    assert kept.listing({"s-one"})[0]["session_live"] is True


def test_two_runs_of_a_session_are_one_valid_mcap(tmp_path):
    directory = tmp_path / "recordings"
    first = _record(directory, "s-two", 1.0)
    first_path = first.close()
    second = _record(directory, "s-two", 1.0, start=700)
    second.started_at = first.started_at  # the same second: the second file is numbered, not overwritten
    second_path = second.close()
    assert second_path != first_path and first_path.exists() and second_path.name.endswith("-1.mcap")
    _record(directory, "s-later", 0.2).close()

    kept = KeptRecordings(directory)
    entries = {e["session_id"]: e for e in kept.listing()}
    assert entries["s-two"]["runs"] == 2 and entries["s-two"]["damaged"] is None
    assert entries["s-two"]["size_bytes"] == first_path.stat().st_size + second_path.stat().st_size

    data = _download(kept, "s-two", length=10_000)
    assert _states(data) == [*range(500), *range(700, 1200)]
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary.statistics.message_count == sum(summary.statistics.channel_message_counts.values())
    assert summary.statistics.channel_message_counts[channels.CHANNEL_IDS[channels.STATE]] == 1000
    names = Counter(m.name for m in reader.iter_metadata())
    assert names[channels.METADATA_SESSION] == 2 and names[channels.METADATA_RECORDING] == 2
    # a linear read checks every record of the file, in order
    records = list(NonSeekingReader(io.BytesIO(data), validate_crcs=True).iter_messages())
    assert len(records) == summary.statistics.message_count
    assert inspect(_write(tmp_path / "joined.mcap", data)).damaged is None


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def _damage(data: bytes, how: str) -> bytes:
    if how == "cut":
        return data[: len(data) // 2]
    if how == "garbage":
        return os.urandom(len(data))
    if how == "empty":
        return b""
    # "summary": a byte of the summary section changed, so its CRC no longer fits
    footer_at = len(data) - 8 - 29
    at = struct.unpack_from("<Q", data, footer_at + 9)[0] + 20
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1 :]


@pytest.mark.parametrize("how", ["cut", "garbage", "empty", "summary"])
def test_a_damaged_file_is_listed_as_damaged_and_refused(tmp_path, how):
    directory = tmp_path / "recordings"
    good = _record(directory, "s-good", 0.5).close()
    bad = directory / "s-bad-20250101T000000Z.mcap"
    bad.write_bytes(_damage(good.read_bytes(), how))
    kept = KeptRecordings(directory)
    entries = {e["session_id"]: e for e in kept.listing()}
    assert entries["s-good"]["damaged"] is None
    assert entries["s-bad"]["damaged"] and entries["s-bad"]["size_bytes"] == bad.stat().st_size
    with pytest.raises(ProtocolError) as exc:
        kept.chunk("s-bad")
    assert exc.value.status == 409 and "damaged" in str(exc.value)
    assert _download(kept, "s-good") == good.read_bytes()


def test_a_chunk_overwritten_where_its_index_points_is_damage(tmp_path):
    directory = tmp_path / "recordings"
    path = _record(directory, "s-over", 1.0).close()
    data = bytearray(path.read_bytes())
    chunk = make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes[-1]
    data[chunk.chunk_start_offset : chunk.chunk_start_offset + 9] = bytes(9)  # the summary (and its CRC) intact
    path.write_bytes(bytes(data))
    run = inspect(path)
    assert run.damaged and f"byte {chunk.chunk_start_offset}" in run.damaged


@pytest.mark.parametrize("sid", ["..", "../recordings", "a/b", "x" * 65, "", None, 7, "s-none"])
def test_ids_that_are_not_kept_recordings_are_unknown(tmp_path, sid):
    directory = tmp_path / "recordings"
    _record(directory, "s-here", 0.1).close()
    kept = KeptRecordings(directory)
    for call in (lambda: kept.chunk(sid), lambda: kept.delete(sid), lambda: kept.files_of(sid)):
        with pytest.raises(ProtocolError) as exc:
            call()
        assert exc.value.status == 404
    assert kept.owner(sid) is None and not kept.has(sid)
    assert KeptRecordings(tmp_path / "missing").listing() == []


def test_bad_ranges_and_a_change_during_the_download_are_refused(tmp_path):
    directory = tmp_path / "recordings"
    _record(directory, "s-r", 0.5).close()
    kept = KeptRecordings(directory)
    first = kept.chunk("s-r", 0, 1000)
    for kwargs in (
        {"offset": -1},
        {"offset": 1.5},
        {"length": 0},
        {"length": 10**7},
        {"offset": True},
        {"snapshot": 5},
        {"offset": first["size"] + 1},
    ):
        with pytest.raises(ProtocolError) as exc:
            kept.chunk("s-r", **kwargs)
        assert exc.value.status == 422, kwargs
    _record(directory, "s-r", 0.2).close()  # another run kept meanwhile
    with pytest.raises(ProtocolError) as exc:
        kept.chunk("s-r", 1000, 1000, first["snapshot"])
    assert exc.value.status == 409 and "again" in str(exc.value)


def test_delete_removes_the_files_and_the_owner(tmp_path):
    directory = tmp_path / "recordings"
    path = _record(directory, "s-del", 0.2).close()
    write_owner(directory, "s-del", "ab" * 32)
    owner = directory / "s-del.owner.json"
    assert stat.S_IMODE(owner.stat().st_mode) == 0o600
    kept = KeptRecordings(directory)
    assert kept.owner("s-del") == "ab" * 32 and kept.has("s-del")
    size = path.stat().st_size
    assert kept.delete("s-del") == {"deleted": "s-del", "files": 1, "freed_bytes": size}
    assert not path.exists() and not owner.exists() and kept.listing() == []
    with pytest.raises(ProtocolError) as exc:
        kept.delete("s-del")
    assert exc.value.status == 404
