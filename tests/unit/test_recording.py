"""Session recordings (MCAP) and the gesture replay reader, with the real ``mcap`` library.

Recorder: every channel with its JSON schema (each message validates against it), metadata,
log time = wall time in ns, snapshots readable by ``mcap.reader.make_reader`` while another
thread keeps recording, the disk cap (oldest segments dropped and counted), a full queue
dropped and counted, bad payloads counted and never raised, ranges for the RPC, the size of a
30 s coaching session. Replay: plain skeleton recordings written by the ``mcap`` Writer (as any
tool would), session recordings, malformed files (one-line error, nothing sent), the schedule,
and the CLI against a real local HTTP server.
"""

from __future__ import annotations

import base64
import http.server
import io
import json
import math
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.writer import Writer

from server.recording import channels
from server.recording import recorder as recorder_module
from server.recording.recorder import SessionRecorder, recording_chunk
from server.recording.replay import ReplayError, TimedGesture, read_gestures, replay, skeleton_to_gesture
from server.wire.protocol import ProtocolError

DMP_COACH = str(Path(sys.executable).with_name("dmp-coach"))
ROBOT = {
    "robot_id": "r1",
    "model": "talos_left_arm",
    "n_joints": 7,
    "joint_names": [f"arm_left_{i}_joint" for i in range(1, 8)],
    "task_dim": 3,
}
T0 = 1_765_620_000.0  # wall clock of the first message


def _state(k: int, n: int = 7) -> dict:
    q = [0.3 * math.sin(2 * math.pi * 0.5 * k * 0.002 + j) for j in range(n)]
    return {"v": 1, "seq": k, "t": k * 0.002, "q": q, "qd": [0.1 * c for c in q], "x": [0.1, 0.2 + q[0] / 10, 0.9]}


def _command(k: int, n: int = 7) -> dict:
    s = _state(k, n)
    return {"v": 1, "seq": k, "t": s["t"], "q": s["q"], "qd": s["qd"], "gesture_seq": k // 10}


def _telemetry(k: int) -> dict:
    return {
        "v": 1,
        "session_id": "s-test",
        "t": k * 0.002,
        "tick": k,
        "phase": (k * 0.002 * math.pi) % (2 * math.pi),
        "omega": math.pi,
        "c_y": [3.0, 0.0, 4.0],
        "s": 0.5,
        "active_hand": "right",
        "gesture_active": True,
        "gesture_o": [0.1, 0.3, 0.9],
        "gesture_d": [0.0, 0.0, -1.0],
        "gesture_seq": k // 10,
        "behaviour_version": 1,
        "q": _state(k)["q"],
        "x": [0.1, 0.2, 0.9],
        "coaching": "on",
        "pattern": "coached",
        "robot": "alive",
        "late_ticks": 0,
    }


SKELETON = {"kind": "skeleton", "seq": 5, "right": {"wrist": [0.3, 0.3, 0.9], "elbow": [0.1, 0.3, 0.9]}}


def _coach(rec: SessionRecorder, seconds: float, start: int = 0) -> int:
    """Feed ``seconds`` of a coaching session: 500 Hz states and commands, 50 Hz telemetry and gestures."""
    n = int(round(seconds * 500))
    for k in range(start, start + n):
        t = T0 + k * 0.002
        rec.state(t, _state(k))
        rec.command(t, _command(k))
        if k % 10 == 0:
            rec.telemetry(t, _telemetry(k))
            wrist = [0.3, 0.3 + 0.01 * math.sin(k * 0.002), 0.9]
            rec.gesture(
                t, {"kind": "skeleton", "seq": k // 10, "right": {"wrist": wrist, "elbow": [0.1, 0.3, 0.9]}}, "ws"
            )
    return start + n


@pytest.fixture
def rec(tmp_path):
    r = SessionRecorder(tmp_path / "recordings", "s-test", robot=ROBOT)
    yield r
    r.close(keep=False)


def _read(data: bytes):
    reader = make_reader(io.BytesIO(data))
    return reader, list(reader.iter_messages())


# ----------------------------------------------------------------------------- the recorder


def test_every_channel_has_a_json_schema_and_every_message_validates_against_it(rec):
    rec.state(T0, _state(0))
    rec.command(T0 + 0.001, _command(0))
    rec.telemetry(T0 + 0.002, _telemetry(0))
    rec.gesture(T0 + 0.003, SKELETON, "ws")
    rec.gesture(T0 + 0.004, {"kind": "point", "o": [0.1, 0.3, 0.9], "d": [0.0, 0.0, -1.0]}, "rest")
    rec.gesture(T0 + 0.005, {"kind": "release"}, "zenoh")
    rec.event(T0 + 0.006, "coaching_start", {"step": 1})
    reader, messages = _read(b"".join(rec.snapshot()))

    summary = reader.get_summary()
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == set(channels.SESSION_CHANNELS)
    for channel in topics.values():
        assert channel.message_encoding == "json"
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema" and schema.name.startswith("dmp_coach.")
        jsonschema.Draft202012Validator.check_schema(json.loads(schema.data))
    by_topic: dict[str, list] = {}
    for schema, channel, message in messages:
        body = json.loads(message.data)
        jsonschema.validate(body, json.loads(schema.data))
        by_topic.setdefault(channel.topic, []).append((message.log_time, body))
    assert by_topic[channels.STATE] == [(int(T0 * 1e9), _state(0))]  # log time: wall clock in ns
    assert by_topic[channels.COMMAND][0][1] == _command(0)
    telemetry = by_topic[channels.TELEMETRY][0][1]
    assert telemetry["c_y_norm"] == pytest.approx(5.0) and telemetry["s"] == 0.5 and telemetry["omega"] == math.pi
    gestures = [body for _, body in by_topic[channels.GESTURE]]
    assert [(g["kind"], g["source"]) for g in gestures] == [("skeleton", "ws"), ("point", "rest"), ("release", "zenoh")]
    assert gestures[0]["right"] == SKELETON["right"] and gestures[0]["seq"] == 5
    assert by_topic[channels.EVENTS] == [
        (int(round((T0 + 0.006) * 1e9)), {"kind": "coaching_start", "detail": {"step": 1}})
    ]

    # a schema refuses what it should: the state schema needs q
    bad = {k: v for k, v in _state(0).items() if k != "q"}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, json.loads(summary.schemas[topics[channels.STATE].schema_id].data))

    metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert (
        metadata["robot"]["model"] == "talos_left_arm"
        and json.loads(metadata["robot"]["joint_names"]) == ROBOT["joint_names"]
    )
    assert metadata["session"]["session_id"] == "s-test"


def test_snapshots_are_valid_mcap_while_another_thread_records(rec):
    stop = threading.Event()
    fed = [0]
    progressed = threading.Condition()

    def producer():  # 20 ms of session per turn, paced so the queue never fills
        k = 0
        while not stop.is_set():
            k = _coach(rec, 0.02, k)
            with progressed:
                fed[0] = k
                progressed.notify_all()
            stop.wait(0.005)

    thread = threading.Thread(target=producer)
    thread.start()
    counts = []
    try:
        for i in range(4):
            with progressed:  # wait until more was recorded since the last snapshot
                target = fed[0] + 50
                assert progressed.wait_for(lambda: fed[0] >= target, timeout=60)
            data = b"".join(rec.snapshot())
            readers = (SeekingReader, NonSeekingReader) if i in (0, 3) else (SeekingReader,)
            for reader_cls in readers:
                reader = reader_cls(io.BytesIO(data), validate_crcs=True)
                n = sum(1 for _ in reader.iter_messages())
                assert make_reader(io.BytesIO(data)).get_summary().statistics.message_count == n
            counts.append(n)
    finally:
        stop.set()
        thread.join()
    assert all(b > a for a, b in zip(counts, counts[1:])), counts  # each snapshot holds more
    rec.flush()
    _, messages = _read(b"".join(rec.snapshot()))
    assert rec.stats()["dropped_messages"] == 0
    assert len(messages) == rec.stats()["messages"]  # what was kept is all there


def test_the_cap_drops_the_oldest_chunks_and_counts_them(tmp_path):
    cap = 128 * 1024
    rec = SessionRecorder(tmp_path, "s-cap", robot=ROBOT, cap_bytes=cap)
    try:
        rng = np.random.default_rng(0)
        for k in range(12_000):  # incompressible joint values: about 2 MB of chunks
            t = T0 + k * 0.002
            rec.state(
                t,
                {
                    "v": 1,
                    "seq": k,
                    "t": k * 0.002,
                    "q": rng.normal(size=7).tolist(),
                    "qd": rng.normal(size=7).tolist(),
                    "x": rng.normal(size=3).tolist(),
                },
            )
            if k % 3000 == 0:
                rec.flush()
                assert rec.stats()["bytes_on_disk"] <= cap
        rec.flush()
        stats = rec.stats()
        assert stats["bytes_on_disk"] <= cap and stats["cap_bytes"] == cap
        on_disk = sum(p.stat().st_size for p in (tmp_path / "s-cap").iterdir())
        assert on_disk == stats["bytes_on_disk"]
        assert stats["dropped_chunks"] > 0 and stats["dropped_messages"] == 0
        reader, messages = _read(b"".join(rec.snapshot()))
        kept = [json.loads(m.data)["seq"] for _, _, m in messages]
        # the file itself says what the cap dropped before it
        counters = {m.name: m.metadata for m in reader.iter_metadata()}["recording"]
        assert int(counters["dropped_chunks"]) == stats["dropped_chunks"]
        assert int(counters["dropped_chunk_messages"]) == stats["dropped_chunk_messages"]
        # the newest are kept, the oldest dropped, and every message is either kept or counted
        assert kept[-1] == 11_999 and kept[0] > 0 and kept == sorted(kept)
        assert len(kept) + stats["dropped_chunk_messages"] == 12_000
    finally:
        rec.close(keep=False)


def test_a_snapshot_keeps_its_segments_until_it_is_read(tmp_path):
    rec = SessionRecorder(tmp_path, "s-pin", robot=ROBOT, cap_bytes=128 * 1024)
    try:
        rng = np.random.default_rng(1)
        for k in range(3000):
            rec.state(
                T0 + k * 0.002,
                {"v": 1, "seq": k, "t": 0.0, "q": rng.normal(size=7).tolist(), "qd": [0.0] * 7, "x": [0.0, 0.0, 0.0]},
            )
        first = recording_chunk(rec, 0, 1024)
        for k in range(3000, 12_000):  # far more than the cap while the download is open
            rec.state(
                T0 + k * 0.002,
                {"v": 1, "seq": k, "t": 0.0, "q": rng.normal(size=7).tolist(), "qd": [0.0] * 7, "x": [0.0, 0.0, 0.0]},
            )
        rec.flush()
        stats = rec.stats()
        assert stats["dropped_chunks"] > 0  # the cap went on dropping, but not the snapshot's segments:
        assert stats["bytes_on_disk"] > 128 * 1024  # they are kept beyond the cap meanwhile
        parts, offset, reply = [base64.b64decode(first["data"])], first["length"], first
        while not reply["done"]:
            reply = recording_chunk(rec, offset, recorder_module.MAX_RANGE_BYTES, first["snapshot"])
            parts.append(base64.b64decode(reply["data"]))
            offset += reply["length"]
        data = b"".join(parts)
        assert len(data) == first["size"]
        seqs = [json.loads(m.data)["seq"] for _, _, m in _read(data)[1]]
        assert seqs == list(range(seqs[0], 3000))  # exactly what was kept when the download began
        assert rec.stats()["bytes_on_disk"] <= 128 * 1024  # released after its last byte: cap again
        with pytest.raises(ProtocolError) as exc:  # released: the id is gone
            recording_chunk(rec, 0, 10, first["snapshot"])
        assert exc.value.status == 404
    finally:
        rec.close(keep=False)


def test_ranges_reassemble_the_snapshot_and_bad_ranges_are_refused(rec):
    _coach(rec, 2.0)
    first = recording_chunk(rec, 0, 100_000)
    sid, size = first["snapshot"], first["size"]
    data, offset = base64.b64decode(first["data"]), first["length"]
    while offset < size:
        reply = recording_chunk(rec, offset, 100_000, sid)
        assert reply["size"] == size and reply["offset"] == offset
        data += base64.b64decode(reply["data"])
        offset += reply["length"]
    assert reply["done"] and len(data) == size
    assert sum(1 for _ in _read(data)[1]) == rec.stats()["messages"]
    for offset, length, snapshot, status in (
        (-1, 10, None, 422),
        (0, 0, None, 422),
        (0, recorder_module.MAX_RANGE_BYTES + 1, None, 422),
        (0, 10, "no-such-snapshot", 404),
        (True, 10, None, 422),
    ):
        with pytest.raises(ProtocolError) as exc:
            recording_chunk(rec, offset, length, snapshot)
        assert exc.value.status == status


def test_a_full_queue_drops_and_counts_without_blocking(rec, monkeypatch):
    monkeypatch.setattr(recorder_module, "QUEUE_LIMIT", 100)
    with rec._lock:  # the writer cannot take anything out meanwhile
        for k in range(150):
            rec.state(T0 + k * 0.002, _state(k))
        assert rec._queue.__len__() == 100
    rec.flush()
    stats = rec.stats()
    assert stats["dropped_messages"] == 50 and stats["messages"] == 100


def test_bad_payloads_are_counted_never_raised(rec):
    rec.state(T0, {**_state(0), "q": [float("nan")] * 7})  # non-finite: not JSON
    rec.state(float("inf"), _state(1))  # no log time
    rec.command(T0, {"v": 1, "seq": 1, "t": 0.0, "q": [object()], "qd": [0.0], "gesture_seq": None})
    rec.state(T0 + 0.002, {**_state(2), "q": np.zeros(7)})  # numpy arrays are fine
    rec.state(T0 + 0.004, json.dumps(_state(3)).encode())  # so are the JSON bytes already published
    rec.flush()
    stats = rec.stats()
    assert stats["invalid_messages"] == 3 and stats["messages"] == 2
    seqs = [json.loads(m.data)["seq"] for _, _, m in _read(b"".join(rec.snapshot()))[1]]
    assert seqs == [2, 3]


def test_close_keeps_one_complete_file_and_removes_the_segments(tmp_path):
    rec = SessionRecorder(tmp_path, "s-close", robot=ROBOT)
    _coach(rec, 1.0)
    kept = rec.close()
    assert kept.parent == tmp_path and kept.name.startswith("s-close-") and kept.suffix == ".mcap"
    assert not (tmp_path / "s-close").exists() and sorted(tmp_path.iterdir()) == [kept]
    reader, messages = _read(kept.read_bytes())
    assert Counter(c.topic for _, c, _ in messages)[channels.STATE] == 500
    rec.state(T0, _state(0))  # after close: dropped, counted, no error
    assert rec.stats()["dropped_messages"] == 1
    with pytest.raises(ProtocolError) as exc:
        recording_chunk(rec, 0, 10)
    assert exc.value.status == 410
    assert rec.close() is None  # twice: nothing more

    other = SessionRecorder(tmp_path, "s-drop", robot=ROBOT)
    _coach(other, 0.1)
    assert other.close(keep=False) is None and not (tmp_path / "s-drop").exists()


def test_a_30_s_coaching_session_records_to_under_10_mb(rec, capsys):
    k = 0
    for _ in range(30):  # a second at a time, faster than real time but never more than the queue holds
        k = _coach(rec, 1.0, k)
        rec.flush()
    stats = rec.stats()
    size = sum(len(p) for p in rec.snapshot())
    with capsys.disabled():
        print(
            f"\n30 s talos_left_arm session: {stats['messages']} messages, {stats['bytes_on_disk']} bytes on disk, "
            f"download {size} bytes"
        )
    assert stats["messages"] == 15000 * 2 + 1500 * 2 and stats["dropped_messages"] == 0
    assert size < 10_000_000


def _sim_state(seq: int) -> bytes:
    """A state as the sim publishes it (``robot_sim.sim.state_format``: seq right after v)."""
    return b'{"v":1,"seq":%d,"t":%.17g,"q":[0.1,0.2,0.3,0.4,0.5,0.6,0.7],"qd":[0,0,0,0,0,0,0],"x":[0.1,0.2,0.3]}' % (
        seq,
        seq * 0.002,
    )


def test_missed_states_are_counted_and_recorded_by_the_robots_seq(rec):
    recorded = [*range(100, 110), *range(113, 120), 250, 251, 5, 6]  # gaps of 3 and 130; a restart at 5
    for i, seq in enumerate(recorded):
        t = T0 + i * 0.002
        rec.state(t, _sim_state(seq) if i % 2 else {**_state(seq), "seq": seq})  # bytes and dicts alike
        rec.command(t, _command(seq))
    reader, messages = _read(b"".join(rec.snapshot()))
    states = [(m.sequence, json.loads(m.data)["seq"]) for _, c, m in messages if c.topic == channels.STATE]
    assert states == [(seq, seq) for seq in recorded]  # the MCAP sequence is the robot's seq
    assert [m.sequence for _, c, m in messages if c.topic == channels.COMMAND] == recorded
    gaps = [(m.log_time, json.loads(m.data)) for _, c, m in messages if c.topic == channels.STATE_MISSED]
    assert [g for _, g in gaps] == [
        {"first_seq": 110, "last_seq": 112, "missed": 3, "missed_total": 3},
        {"first_seq": 120, "last_seq": 249, "missed": 130, "missed_total": 133},
    ]
    assert gaps[0][0] == round((T0 + 10 * 0.002) * 1e9)  # logged with the state that ends the gap
    stats = rec.stats()
    assert (stats["missed_states"], stats["state_gaps"], stats["state_seq_restarts"]) == (133, 2, 1)
    counters = {m.name: m.metadata for m in reader.iter_metadata()}["recording"]
    assert counters["missed_states"] == "133"  # the file itself says so
    summary = reader.get_summary()
    for channel in summary.channels.values():  # channel ids come from the channel list
        assert channels.CHANNEL_IDS[channel.topic] == channel.id


def test_the_configuration_is_written_at_start_and_at_each_step(tmp_path):
    start = {
        "learner": "per_kernel",
        "coupling": {"gamma": 10.0, "eta": 10.0, "r_m": 0.15, "beta": -3.18},
        "gesture": {"xi": 0.1},
        "weights": np.arange(14.0).reshape(7, 2),
        "behaviour_version": 0,
    }
    rec = SessionRecorder(tmp_path, "s-conf", robot=ROBOT, configuration=start)
    try:
        rec.configuration(
            rec.started_at + 1.0,
            {
                **start,
                "reason": "step",
                "weights": np.ones((7, 2)),
                "behaviour_version": 1,
                "step": {"id": 1, "kind": "coaching"},
            },
        )
        rec.configuration(rec.started_at + 2.0, {"reason": "step", "weights": [[float("nan")]]})  # refused, counted
        reader, messages = _read(b"".join(rec.snapshot()))
        bodies = [json.loads(m.data) for _, c, m in messages if c.topic == channels.CONFIGURATION]
        schema = json.loads(reader.get_summary().schemas[channels.CHANNEL_IDS[channels.CONFIGURATION]].data)
        for body in bodies:
            jsonschema.validate(body, schema)
        assert [b["reason"] for b in bodies] == ["start", "step"]
        assert bodies[0]["weights"] == np.arange(14.0).reshape(7, 2).tolist() and bodies[1]["weights"][0] == [1.0, 1.0]
        assert bodies[1]["coupling"]["gamma"] == 10.0 and bodies[1]["step"]["id"] == 1
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}["configuration"]
        assert metadata["learner"] == "per_kernel" and json.loads(metadata["coupling"])["r_m"] == 0.15
        assert rec.stats()["invalid_messages"] == 1
    finally:
        rec.close(keep=False)


def test_the_default_cap_comes_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(recorder_module.CAP_ENV, "0.5")
    rec = SessionRecorder(tmp_path, "s-env", robot=ROBOT)
    assert rec.cap_bytes == 500_000
    rec.close(keep=False)
    monkeypatch.setenv(recorder_module.CAP_ENV, "lots")
    with pytest.raises(ValueError, match=recorder_module.CAP_ENV):
        SessionRecorder(tmp_path, "s-env2", robot=ROBOT)
    monkeypatch.delenv(recorder_module.CAP_ENV)
    assert recorder_module.default_cap_bytes() == recorder_module.DEFAULT_CAP_BYTES


def test_recorder_refuses_a_bad_session_id_or_cap(tmp_path):
    with pytest.raises(ValueError):
        SessionRecorder(tmp_path, "../escape", robot=ROBOT)
    with pytest.raises(ValueError):
        SessionRecorder(tmp_path, "s-1", robot=ROBOT, cap_bytes=1000)


# ----------------------------------------------------------------------------- replay: reading


def write_skeleton_file(
    path: Path, frames, topic: str = channels.SKELETON, encoding: str = "json", raw: list[bytes] | None = None
) -> Path:
    """A plain skeleton recording as any tool writes it: ``frames`` = [(log time s, joints)]."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema(
            "dmp_coach.Skeleton", "jsonschema", channels.schema_bytes(channels.skeleton_schema())
        )
        cid = w.register_channel(topic, encoding, schema)
        for i, (t, joints) in enumerate(frames):
            data = raw[i] if raw is not None else json.dumps({"joints": joints}).encode()
            w.add_message(cid, int(t * 1e9), data, int(t * 1e9))
        w.finish()
    return path


def _joints(dx: float = 0.0) -> dict:
    return {
        "left_shoulder": [0.2, -0.2, 1.4],
        "left_elbow": [0.2, -0.3, 1.1],
        "left_wrist": [0.2, -0.3, 0.85],
        "right_shoulder": [0.2, 0.2, 1.4],
        "right_elbow": [0.0 + dx, 0.3, 1.2],
        "right_wrist": [0.25 + dx, 0.3, 1.2],
    }


def test_a_plain_skeleton_recording_becomes_skeleton_gestures(tmp_path):
    frames = [(100.0 + k / 30, _joints(0.01 * k)) for k in range(30)]
    frames.append((101.5, {}))  # tracking lost: no arm
    frames.append((101.6, {"right_elbow": [0.0, 0.3, 1.2], "right_wrist": [0.25, 0.3, 1.2]}))  # one arm only
    gestures = read_gestures(write_skeleton_file(tmp_path / "skel.mcap", frames))
    assert len(gestures) == 32
    assert [g.log_time for g in gestures] == [int(t * 1e9) for t, _ in frames]
    g = gestures[3].gesture
    assert set(g) == {"kind", "left", "right"} and g["kind"] == "skeleton"  # no seq: the replay numbers them
    assert g["left"] == {"wrist": [0.2, -0.3, 0.85], "elbow": [0.2, -0.3, 1.1]}
    assert g["right"]["wrist"] == pytest.approx([0.28, 0.3, 1.2]) and g["right"]["elbow"] == pytest.approx(
        [0.03, 0.3, 1.2]
    )
    assert gestures[30].gesture == {"kind": "release"}
    assert "left" not in gestures[31].gesture and gestures[31].gesture["right"]["elbow"] == [0.0, 0.3, 1.2]


def test_a_session_recording_replays_its_gestures_without_source_or_seq(rec, tmp_path):
    rec.state(T0, _state(0))
    rec.gesture(T0 + 0.1, SKELETON, "ws")
    rec.gesture(T0 + 0.2, {"kind": "point", "o": [0.1, 0.3, 0.9], "d": [0.0, 0.0, -1.0], "seq": 9}, "rest")
    rec.gesture(T0 + 0.3, {"kind": "release"}, "zenoh")
    path = tmp_path / "session.mcap"
    path.write_bytes(b"".join(rec.snapshot()))
    gestures = read_gestures(path)
    assert [g.gesture["kind"] for g in gestures] == ["skeleton", "point", "release"]
    assert all("source" not in g.gesture and "seq" not in g.gesture for g in gestures)
    assert gestures[1].gesture["o"] == [0.1, 0.3, 0.9]
    assert gestures[2].log_time - gestures[0].log_time == pytest.approx(0.2e9, abs=10)


def _nan_frames():
    return [(1.0, _joints()), (1.1, _joints())]


@pytest.mark.parametrize(
    "case, expected",
    [
        ("not-mcap", "does not start with the MCAP magic"),
        ("truncated", "not a valid MCAP file"),
        ("no-gesture-channel", "no gesture channel"),
        ("bad-json", "malformed JSON"),
        ("nan-literal", "not a valid JSON number"),
        ("overflow", "is not finite"),
        ("no-joints", 'expected {"joints"'),
        ("wrist-without-elbow", "joints.right_wrist without joints.right_elbow"),
        ("zero-forearm", "zero length"),
        ("three-strings", "is not a number"),
        ("not-json-encoding", "message encoding 'cdr'"),
        ("empty-channel", "has no gestures"),
        ("bad-session-gesture", "Input should be a finite number"),
    ],
)
def test_malformed_files_are_refused_with_a_message_naming_the_problem(tmp_path, case, expected):
    path = tmp_path / f"{case}.mcap"
    frames = _nan_frames()
    if case == "not-mcap":
        path.write_text("time,q1\n0,1\n")
    elif case == "truncated":
        data = write_skeleton_file(tmp_path / "ok.mcap", frames).read_bytes()
        path.write_bytes(data[: len(data) - 40])
    elif case == "no-gesture-channel":
        write_skeleton_file(path, frames, topic="/camera/image")
    elif case == "bad-json":
        write_skeleton_file(path, frames, raw=[b'{"joints": {', b"{}"])
    elif case == "nan-literal":
        write_skeleton_file(
            path,
            frames,
            raw=[
                json.dumps({"joints": _joints()}).encode(),
                b'{"joints": {"right_wrist": [NaN, 0, 0], "right_elbow": [0, 0, 0]}}',
            ],
        )
    elif case == "overflow":
        write_skeleton_file(
            path, frames, raw=[b'{"joints": {"right_wrist": [1e999, 0, 0], "right_elbow": [0, 0, 0]}}', b"{}"]
        )
    elif case == "no-joints":
        write_skeleton_file(path, frames, raw=[b'{"right_wrist": [0, 0, 0]}', b"{}"])
    elif case == "wrist-without-elbow":
        write_skeleton_file(path, [(1.0, {"right_wrist": [0.1, 0.2, 0.3]})])
    elif case == "zero-forearm":
        write_skeleton_file(path, [(1.0, {"right_wrist": [0.1, 0.2, 0.3], "right_elbow": [0.1, 0.2, 0.3]})])
    elif case == "three-strings":
        write_skeleton_file(path, [(1.0, {"right_wrist": ["a", "b", "c"], "right_elbow": [0.1, 0.2, 0.3]})])
    elif case == "not-json-encoding":
        write_skeleton_file(path, frames, encoding="cdr")
    elif case == "empty-channel":
        write_skeleton_file(path, [])
    elif case == "bad-session-gesture":
        write_skeleton_file(
            path,
            frames,
            topic=channels.GESTURE,
            raw=[b'{"kind": "point", "o": [1e999, 0], "d": [0, 1], "source": "rest"}', b"{}"],
        )
    with pytest.raises(ReplayError) as exc:
        read_gestures(path)
    message = str(exc.value)
    assert expected in message and "\n" not in message, message
    if case in ("bad-json", "nan-literal"):
        assert "message 2" in message or "message 1" in message


def test_skeleton_conversion_follows_the_plain_format():
    g = skeleton_to_gesture({"joints": {"left_elbow": [0, 0, 1], "left_wrist": [0, 0.3, 1]}})
    assert g == {"kind": "skeleton", "left": {"wrist": [0.0, 0.3, 1.0], "elbow": [0.0, 0.0, 1.0]}}
    with pytest.raises(ReplayError, match="unknown joint 'left_hand'"):
        skeleton_to_gesture({"joints": {"left_hand": [0, 0, 1]}})
    with pytest.raises(ReplayError, match=r"must be \[x, y, z\]"):
        skeleton_to_gesture({"joints": {"left_wrist": [0, 0], "left_elbow": [0, 0, 1]}})


# ----------------------------------------------------------------------------- replay: timing


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def sleep(self, dt):
        self.now += dt


def test_replay_sends_at_the_recorded_times_scaled_by_speed_in_batches_when_behind():
    gestures = [
        TimedGesture(int((50 + 0.1 * k) * 1e9), {"kind": "point", "o": [0, 0, k], "d": [1, 0, 0]}, "x")
        for k in range(5)
    ]
    clock, sent = FakeClock(), []
    replay(gestures, lambda batch: sent.append((clock.now, batch)), speed=2.0, clock=clock, sleep=clock.sleep)
    assert [round(t, 9) for t, _ in sent] == [0.0, 0.05, 0.1, 0.15, 0.2, 0.2]
    assert [b[0]["seq"] for _, b in sent] == [1, 2, 3, 4, 5, 6]
    assert sent[-1][1] == [{"kind": "release", "seq": 6}]

    # a sender that takes 0.25 s: the gestures already due go together, in order, schedule kept
    clock, sent = FakeClock(), []

    def slow(batch):
        sent.append((clock.now, [g["seq"] for g in batch]))
        clock.now += 0.25

    replay(gestures, slow, speed=1.0, clock=clock, sleep=clock.sleep, release_at_end=False)
    assert sent == [(0.0, [1]), (0.25, [2, 3]), (0.5, [4, 5])]
    for speed in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ReplayError, match="speed"):
            replay(gestures, slow, speed=speed)


# ----------------------------------------------------------------------------- the CLI


class _Api(http.server.BaseHTTPRequestHandler):
    """A stand-in for the API's two routes the replay uses, recording what it receives."""

    posts: list = []
    status = 200

    def log_message(self, *args):
        pass

    def _reply(self, status: int, body: dict) -> None:
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self):
        if self.path == "/api/sessions/s-1":
            return self._reply(200, {"session_id": "s-1"})
        self._reply(404, {"detail": "unknown session"})

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).posts.append((self.headers.get("Authorization"), body))
        if type(self).status != 200:
            return self._reply(type(self).status, {"detail": "wrong coach token for this session"})
        self._reply(200, {"accepted": len(body["gestures"])})


@pytest.fixture
def api():
    handler = type("Api", (_Api,), {"posts": [], "status": 200})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}", handler
    server.shutdown()
    server.server_close()


def _cli(*args):
    return subprocess.run([DMP_COACH, "gestures", "replay", *args], capture_output=True, text=True, timeout=120)


def test_cli_replays_every_gesture_in_order_then_releases(tmp_path, api):
    url, handler = api
    path = write_skeleton_file(tmp_path / "skel.mcap", [(10.0 + k / 30, _joints(0.01 * k)) for k in range(20)])
    result = _cli(str(path), "--session", "s-1", "--token", "tok", "--api", url, "--speed", "20")
    assert result.returncode == 0, result.stderr
    gestures = [g for _, body in handler.posts for g in body["gestures"]]
    assert [g["seq"] for g in gestures] == list(range(1, 22))
    assert all(g["kind"] == "skeleton" for g in gestures[:20]) and gestures[-1]["kind"] == "release"
    assert gestures[5]["right"]["wrist"][0] == pytest.approx(0.30)
    assert {auth for auth, _ in handler.posts} == {"Bearer tok"}


@pytest.mark.parametrize(
    "problem",
    [
        "malformed",
        "speed",
        "unknown-session",
        "refused",
        "speed-tiny",
        "token-newline",
        "token-unicode",
        "api-port",
        "api-ipv6",
    ],
)
def test_cli_errors_are_one_line_non_zero_and_send_nothing_for_a_bad_file(tmp_path, api, problem):
    url, handler = api
    good = write_skeleton_file(tmp_path / "good.mcap", [(1.0, _joints()), (1.1, _joints())])
    args = [str(good), "--session", "s-1", "--token", "tok", "--api", url]
    if problem == "malformed":
        bad = write_skeleton_file(
            tmp_path / "bad.mcap",
            [(1.0, _joints()), (1.1, _joints())],
            raw=[json.dumps({"joints": _joints()}).encode(), b'{"joints": {"right_wrist": [NaN'],
        )
        args[0] = str(bad)
    elif problem == "speed":
        args += ["--speed", "0"]
    elif problem == "speed-tiny":  # the second gesture's wait overflowed time.sleep
        args += ["--speed", "1e-300"]
    elif problem == "token-newline":  # not a header value
        args[4] = "tok\r\nX-Injected: 1"
    elif problem == "token-unicode":  # not latin-1
        args[4] = "tok\u20ac"
    elif problem == "api-port":
        args[6] = "http://127.0.0.1:99999"
    elif problem == "api-ipv6":
        args[6] = "http://[::1"
    elif problem == "unknown-session":
        args[2] = "s-unknown"
    else:
        handler.status = 403
    result = _cli(*args)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    if problem == "refused":
        assert "403" in lines[0] and "wrong coach token" in lines[0]
        assert len(handler.posts) == 1  # the first refusal ends the replay
    else:
        assert handler.posts == [], "nothing may be sent"
