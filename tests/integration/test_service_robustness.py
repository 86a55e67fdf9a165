"""The service under load and edge cases: commands match their schema, big gesture batches,
concurrent behaviour saves, a deleted session takes its steps, robots listed from the cache."""

from __future__ import annotations

import json
import sqlite3
import threading
import time

import httpx
import pytest

from server.wire.protocol import CommandPayload, TelemetryPayload, decode
from server.store import DB_NAME
from tests.support.stack import Stack, StateRecorder, auth, create_session, wait_until

pytestmark = pytest.mark.integration

POINT = {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}


def test_commands_batches_saves_and_delete(tmp_path):
    with Stack(tmp_path) as st:
        st.start_sim("planar3", "r1")
        sid, token = create_session(st, "r1")
        api = st.api_url
        c = httpx.Client(base_url=api, headers=auth(token), timeout=20)
        cmds = StateRecorder(st, "r1", key="coach/robot/r1/command")
        tel = StateRecorder(st, "r1", key="coach/robot/r1/telemetry")
        try:
            wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["commanding"], 20, message="commanding")
            # every published command is a valid CommandPayload (the hot path builds the JSON itself)
            wait_until(lambda: len(cmds.samples) > 50 and len(tel.samples) > 5, 10, message="commands")
            for _, _, _, msg in cmds.samples[:50]:
                cmd = decode(CommandPayload, json.dumps(msg))
                assert len(cmd.q) == 3 and len(cmd.qd) == 3 and cmd.t >= 0
            for _, _, _, msg in tel.samples[:5]:
                decode(TelemetryPayload, json.dumps(msg))

            assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
            # a full batch is accepted and counted; its last gesture is the one that acts
            batch = [{**POINT, "seq": i} for i in range(999)] + [{**POINT, "o": [1.7, -0.6], "seq": 999}]
            r = c.post(f"/api/sessions/{sid}/gestures", json={"gestures": batch})
            assert r.status_code == 200 and r.json() == {"accepted": 1000}, r.text
            s = wait_until(
                lambda: (s := c.get(f"/api/sessions/{sid}").json())["gesture_seq"] == 999 and s,
                10,
                message="the batch applied",
            )
            assert s["gestures_received"] >= 1000
            wait_until(
                lambda: any((m.get("gesture_seq") or -1) >= 999 for *_, m in cmds.samples[-200:]),
                10,
                message="a command reflecting the batch",
            )

            # behaviour saves while gestures stream in: never a 500
            errors = []
            stop = threading.Event()

            def stream():
                with httpx.Client(base_url=api, headers=auth(token), timeout=20) as g:
                    i = 0
                    while not stop.is_set():
                        r = g.post(
                            f"/api/sessions/{sid}/gestures", json={"gestures": [{**POINT, "seq": 1000 + i}] * 20}
                        )
                        if r.status_code != 200:
                            errors.append((r.status_code, r.text))
                        i += 1

            t = threading.Thread(target=stream)
            t.start()
            try:
                for k in range(5):
                    r = c.post(f"/api/sessions/{sid}/behaviours", json={"name": f"b{k}"})
                    assert r.status_code == 201, r.text
                    assert r.json()["provenance"]["saved_during_coaching"]
            finally:
                stop.set()
                t.join()
            assert not errors, errors[:3]

            r = c.post(f"/api/sessions/{sid}/coaching/stop")
            assert r.status_code == 200 and r.json()["step"]["kind"] == "coaching", r.text
            assert r.json()["step"]["summary"]["gesture_count"] >= 1000
            assert r.json()["session"]["steps"] == 1

            # /api/robots answers from the cache, with the session
            robots = httpx.get(f"{api}/api/robots", timeout=10).json()
            assert [(x["robot_id"], x["session_id"], x["model"]) for x in robots] == [("r1", sid, "planar3")]

            # an id with a dot is an unknown session (404), not a 422
            assert c.get("/api/sessions/a.b").status_code == 404

            # deleting the session deletes its steps
            assert c.delete(f"/api/sessions/{sid}").status_code == 200
            db = sqlite3.connect(st.data_dir / DB_NAME)
            try:
                n = db.execute("SELECT COUNT(*) FROM steps WHERE session_id = ?", (sid,)).fetchone()[0]
                assert n == 0
            finally:
                db.close()
            time.sleep(0.2)
            n = len(cmds.samples)
            time.sleep(0.5)
            assert len(cmds.samples) == n, "a deleted session kept commanding"
        finally:
            cmds.close()
            tel.close()
            c.close()
