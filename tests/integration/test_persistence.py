"""Kill -9 the service mid-session and start it again: nothing acknowledged is lost.

Saved behaviours, every finished coaching step (and so the coached weights and the undo
history), the session itself and its coach token are back; a step that was still running
when the service died is not (it was never acknowledged). The SQLite database runs in WAL
mode with synchronous=FULL.
"""

from __future__ import annotations

import signal
import sqlite3
import time

import httpx
import numpy as np
import pytest

from tests.support.stack import Stack, commanding_session, create_session, wait_until

pytestmark = pytest.mark.integration

GESTURE = {"gestures": [{"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}]}


def _coach(c, sid, seconds):
    assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        assert c.post(f"/api/sessions/{sid}/gestures", json=GESTURE).status_code == 200
        time.sleep(0.05)


def test_kill_9_and_restart_keeps_behaviours_and_steps(tmp_path):
    with Stack(tmp_path) as st:
        st.start_sim("planar3", "r1")
        sid, token, c = commanding_session(st, "r1")
        w_start = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])

        # two finished steps and a behaviour saved between them
        _coach(c, sid, 2.0)
        step1 = c.post(f"/api/sessions/{sid}/coaching/stop").json()["step"]
        w1 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
        r = c.post(f"/api/sessions/{sid}/behaviours", json={"name": "pushed in once"})
        assert r.status_code == 201, r.text
        behaviour = r.json()
        _coach(c, sid, 2.0)
        step2 = c.post(f"/api/sessions/{sid}/coaching/stop").json()["step"]
        w2 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
        assert not np.array_equal(w1, w2)
        # a third step still running when the service is killed
        _coach(c, sid, 1.0)

        db = st.data_dir / "dmp-coach.sqlite3"
        with sqlite3.connect(db) as con:
            assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"

        st.kill_service(signal.SIGKILL)
        assert httpx.get(f"{st.api_url}/api/sessions/{sid}", timeout=30).status_code == 503
        st.start_service()

        # behaviours are back, with their weights and provenance
        listed = httpx.get(f"{st.api_url}/api/behaviours").json()
        assert [b["id"] for b in listed] == [behaviour["id"]]
        full = httpx.get(f"{st.api_url}/api/behaviours/{behaviour['id']}").json()
        np.testing.assert_array_equal(np.array(full["weights"]), w1)
        assert [s["id"] for s in full["provenance"]["steps"]] == [step1["id"]]
        export = httpx.get(f"{st.api_url}/api/behaviours/{behaviour['id']}/export")
        assert export.status_code == 200 and "attachment" in export.headers["content-disposition"]
        doc = export.json()
        assert doc["format"] == "dmp-coach.behaviour" and doc["robot"]["model"] == "planar3"
        assert doc["parameters"]["coupling"]["gamma"] == 100.0
        # the gesture log counts the gestures of the steps it came from, by door and hand
        assert doc["provenance"]["gesture_log"]["by_source_hand"] == step1["summary"]["gestures"]
        assert step1["summary"]["gestures"]["rest:point"] > 0

        # the session is back with both finished steps; the unfinished one is gone
        s = wait_until(
            lambda: (r := httpx.get(f"{st.api_url}/api/sessions/{sid}")).status_code == 200 and r.json(),
            20,
            message="the restored session",
        )
        assert s["steps"] == 2 and s["coaching"] == "off"
        wait_until(
            lambda: httpx.get(f"{st.api_url}/api/sessions/{sid}").json()["commanding"],
            20,
            message="the restored session commanding the robot again",
        )
        np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w2)

        # the coach token still works; undo walks the restored history back
        undone = c.post(f"/api/sessions/{sid}/undo")
        assert undone.status_code == 200 and undone.json()["undone"]["id"] == step2["id"]
        np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w1)
        # the undo itself is durable too
        st.kill_service(signal.SIGKILL)
        st.start_service()
        wait_until(lambda: httpx.get(f"{st.api_url}/api/sessions/{sid}").status_code == 200, 20, message="session")
        assert httpx.get(f"{st.api_url}/api/sessions/{sid}").json()["steps"] == 1
        np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w1)
        assert c.post(f"/api/sessions/{sid}/undo").json()["undone"]["id"] == step1["id"]
        np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w_start)

        # loading the saved behaviour is an undoable step as well
        r = c.post(f"/api/sessions/{sid}/behaviours/{behaviour['id']}/load")
        assert r.status_code == 200, r.text
        np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w1)
        # a watcher cannot delete; the coach can
        assert httpx.delete(f"{st.api_url}/api/sessions/{sid}").status_code == 401
        assert c.delete(f"/api/sessions/{sid}").status_code == 200
        assert httpx.get(f"{st.api_url}/api/sessions/{sid}").status_code == 404
        # behaviours outlive their session
        assert len(httpx.get(f"{st.api_url}/api/behaviours").json()) == 1
        # and a new session can start from it
        sid2, _ = create_session(st, "r1", behaviour_id=behaviour["id"])
        np.testing.assert_array_equal(
            np.array(httpx.get(f"{st.api_url}/api/sessions/{sid2}/weights").json()["weights"]), w1
        )
