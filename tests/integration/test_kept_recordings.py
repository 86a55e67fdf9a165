"""Kept recordings on a real stack (router, service, API, simulated robot on loopback).

1. A coached planar3 session records, then ends (``DELETE /api/sessions/{sid}``): its recording
   is listed by ``GET /api/recordings`` (robot, model, times, size), downloads from
   ``GET /api/recordings/{sid}/recording.mcap`` as one MCAP file that the ``mcap`` reader opens
   with CRC checks, holding everything the recorder wrote: the session's states (each state
   between the first and the last recorded or listed as missed) and events; the live route's
   404 names the kept one. ``DELETE /api/recordings/{sid}`` needs the session's coach token
   (401 without, 403 with another), then the files are gone and the recording is 404.
2. Bad input: ids that are not ids (path traversal, too long), an unknown id, a damaged file
   and a file kept without a known token: a clear 4xx each, never a 500.
3. A session that outlives a service restart has two kept runs: listed live after the first,
   one recording of both runs after it ends.
"""

from __future__ import annotations

import io
import json
import signal
import time

import httpx
import pytest
from mcap.reader import make_reader

from tests.support.stack import Stack, auth, commanding_session, wait_until

pytestmark = pytest.mark.integration


def _kept(c: httpx.Client) -> dict[str, dict]:
    r = c.get("/api/recordings")
    assert r.status_code == 200, r.text
    entries = r.json()
    ends = [e["ended_at"] for e in entries]
    assert ends == sorted(ends, reverse=True)  # newest first
    return {e["session_id"]: e for e in entries}


def _read(content: bytes) -> tuple[dict[str, list], list]:
    """The messages of an MCAP file by topic (log time, body), read with CRC checks, and its metadata."""
    reader = make_reader(io.BytesIO(content), validate_crcs=True)
    messages: dict[str, list] = {}
    for _, channel, message in reader.iter_messages():
        messages.setdefault(channel.topic, []).append((message.log_time / 1e9, json.loads(message.data)))
    return messages, list(reader.iter_metadata())


def _check_states(messages: dict[str, list], counters: dict) -> list[int]:
    """The recorded states' seqs: in order, and every state between the first and the last is
    in the file or listed as missed (by the robot's seq), as the recorder counted."""
    seqs = [body["seq"] for _, body in messages["/robot/state"]]
    gaps = {body["first_seq"]: body["last_seq"] for _, body in messages.get("/robot/state_missed", [])}
    for before, after in zip(seqs, seqs[1:]):
        assert after == before + 1 or gaps.get(before + 1) == after - 1, (before, after)
    assert int(counters["missed_states"]) == sum(last - first + 1 for first, last in gaps.items())
    return seqs


def _recorded(c: httpx.Client, sid: str, messages: int) -> dict:
    """Wait until the session's recorder has written ``messages`` messages (states, commands,
    telemetry, ...) and return its counters."""
    return wait_until(
        lambda: (rec := c.get(f"/api/sessions/{sid}").json()["recording"])["messages"] >= messages and rec,
        60,
        message=f"{messages} recorded messages",
    )


def test_an_ended_sessions_recording_is_listed_downloaded_and_deleted(tmp_path):
    with Stack(tmp_path) as stack:
        stack.start_sim("planar3", "r1")
        sid, token, c = commanding_session(stack, "r1")
        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
        gestures = [{"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0], "seq": k + 1} for k in range(5)]
        assert c.post(f"/api/sessions/{sid}/gestures", json={"gestures": gestures}).status_code == 200
        assert c.post(f"/api/sessions/{sid}/coaching/stop").status_code == 200
        _recorded(c, sid, 2000)
        assert sid not in _kept(c)  # recorded, not kept yet: the live route serves it

        started = c.get(f"/api/sessions/{sid}").json()
        assert c.delete(f"/api/sessions/{sid}").status_code == 200  # the session ends
        ended = time.time()
        assert c.get(f"/api/sessions/{sid}").status_code == 404
        live = c.get(f"/api/sessions/{sid}/recording.mcap")
        assert live.status_code == 404 and f"/api/recordings/{sid}/recording.mcap" in live.json()["detail"]

        entry = _kept(c)[sid]
        assert entry["robot_id"] == "r1" and entry["model"] == "planar3" == started["model"]
        assert entry["session_live"] is False and entry["runs"] == 1 and entry["damaged"] is None
        assert entry["started_at"] < entry["ended_at"] <= ended + 1.0
        files = sorted((stack.data_dir / "recordings").glob(f"{sid}-*.mcap"))
        assert len(files) == 1 and entry["size_bytes"] == files[0].stat().st_size

        r = c.get(f"/api/recordings/{sid}/recording.mcap")
        assert r.status_code == 200, r.text[:300]
        assert r.headers["content-type"] == "application/octet-stream"
        assert f'filename="{sid}.mcap"' in r.headers["content-disposition"]
        assert int(r.headers["content-length"]) == len(r.content) == entry["size_bytes"]
        messages, metadata = _read(r.content)
        meta = {m.name: m.metadata for m in metadata}
        assert meta["robot"]["robot_id"] == "r1" and meta["robot"]["model"] == "planar3"
        assert meta["session"]["session_id"] == sid
        # everything the recorder wrote is in it (nothing dropped by the cap), every state accounted for
        assert entry["messages"] == sum(len(v) for v in messages.values()) == int(meta["recording"]["messages"])
        assert int(meta["recording"]["dropped_chunks"]) == 0
        assert len(_check_states(messages, meta["recording"])) >= 100
        assert len(messages["/robot/state"][0][1]["q"]) == 3 and messages["/robot/command"]
        kinds = [body["kind"] for _, body in messages["/events"]]
        assert "coaching_start" in kinds and "coaching_stop" in kinds

        # deleting it needs the coach token the session had
        anonymous = httpx.Client(base_url=stack.api_url, timeout=30)
        assert anonymous.delete(f"/api/recordings/{sid}").status_code == 401
        assert anonymous.delete(f"/api/recordings/{sid}", headers=auth("not-the-token")).status_code == 403
        assert anonymous.get(f"/api/recordings/{sid}/recording.mcap").status_code == 200  # reading needs none
        r = c.delete(f"/api/recordings/{sid}")
        assert r.status_code == 200 and r.json()["deleted"] == sid, r.text
        assert sid not in _kept(c)
        assert c.get(f"/api/recordings/{sid}/recording.mcap").status_code == 404
        assert c.delete(f"/api/recordings/{sid}").status_code == 404
        assert not list((stack.data_dir / "recordings").glob(f"{sid}*"))


def test_bad_input_is_a_clear_4xx(tmp_path):
    with Stack(tmp_path) as stack:
        stack.start_sim("planar3", "r1")
        sid, token, c = commanding_session(stack, "r1")
        _recorded(c, sid, 1000)
        assert c.delete(f"/api/sessions/{sid}").status_code == 200
        [good] = (stack.data_dir / "recordings").glob(f"{sid}-*.mcap")
        # a damaged file (cut short) and a complete one whose session's token nobody knows
        damaged = stack.data_dir / "recordings" / "s-damaged-20250101T000000Z.mcap"
        damaged.write_bytes(good.read_bytes()[:5000])
        orphan = stack.data_dir / "recordings" / "s-orphan-20250101T000000Z.mcap"
        orphan.write_bytes(good.read_bytes())
        outside = stack.data_dir / "outside-20250101T000000Z.mcap"
        outside.write_bytes(good.read_bytes())

        kept = _kept(c)
        assert kept["s-damaged"]["damaged"] and kept["s-damaged"]["size_bytes"] == 5000
        assert kept["s-orphan"]["damaged"] is None and "outside" not in kept
        r = c.get("/api/recordings/s-damaged/recording.mcap")
        assert r.status_code == 409 and "damaged" in r.json()["detail"], r.text
        r = c.delete("/api/recordings/s-orphan")
        assert r.status_code == 403 and "by hand" in r.json()["detail"], r.text
        assert c.get("/api/recordings/s-orphan/recording.mcap").content == good.read_bytes()

        for path in (
            "/api/recordings/%2E%2E/recording.mcap",
            "/api/recordings/..%2Foutside/recording.mcap",
            "/api/recordings/%2E%2E%2F%2E%2E%2Fetc/recording.mcap",
            f"/api/recordings/{'x' * 65}/recording.mcap",
            "/api/recordings/s-nothing/recording.mcap",
            "/api/recordings/outside/recording.mcap",
            "/api/recordings/s-orphan.mcap/recording.mcap",
        ):
            r = c.get(path)
            assert r.status_code == 404, (path, r.status_code, r.text)
        for path in ("/api/recordings/%2E%2E", "/api/recordings/s-nothing", "/api/recordings/x%00y"):
            r = c.delete(path)
            assert r.status_code == 404, (path, r.status_code, r.text)
        assert outside.exists() and orphan.exists() and damaged.exists() and good.exists()


def test_a_session_over_a_service_restart_keeps_one_recording_of_both_runs(tmp_path):
    with Stack(tmp_path) as stack:
        stack.start_sim("planar3", "r1")
        sid, token, c = commanding_session(stack, "r1")
        _recorded(c, sid, 1000)
        stack.kill_service(signal.SIGTERM)  # a clean stop keeps the run's recording
        stopped = time.time()  # the first run's states are older, the second's newer
        stack.start_service()
        wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["commanding"], 60, message="the restored session")
        entry = _kept(c)[sid]
        assert entry["session_live"] is True and entry["runs"] == 1
        _recorded(c, sid, 1000)  # the restored session records anew

        assert c.delete(f"/api/sessions/{sid}").status_code == 200
        entry = _kept(c)[sid]
        assert entry["session_live"] is False and entry["runs"] == 2 and entry["damaged"] is None
        r = c.get(f"/api/recordings/{sid}/recording.mcap")
        assert r.status_code == 200 and int(r.headers["content-length"]) == len(r.content), r.text[:300]
        messages, metadata = _read(r.content)
        assert [m.name for m in metadata].count("session") == 2  # each run's metadata
        times = [t for t, _ in messages["/robot/state"]]
        first = [t for t in times if t < stopped]
        assert len(first) >= 100 and len(times) - len(first) >= 100  # states of both runs
        seqs = [body["seq"] for _, body in messages["/robot/state"]]
        assert seqs == sorted(seqs)  # the robot ran on: its seq goes on over the gap
        assert c.delete(f"/api/recordings/{sid}").status_code == 200
        assert sid not in _kept(c)
