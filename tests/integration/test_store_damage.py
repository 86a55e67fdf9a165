"""A damaged database never starts "healthy", and nothing stored is lost silently (docs/store.md).

Real processes and real damaged SQLite files: a session with coached steps is backed up while
the service runs (``dmp-coach store backup``), the service is SIGKILLed and a page of the
steps index is overwritten as ``dd`` would. Then ``store check`` says it is damaged, the
service and ``up`` refuse to start with one line naming the file, ``store restore`` puts the
backup back and the restarted service has the session and its steps. A session whose stored
row cannot be read is shown in health and by the API, and its robot is not given to a new
session until it is deleted with its coach token.
"""

from __future__ import annotations

import random
import sqlite3
import subprocess

import httpx
import pytest

from tests.support.stack import DMP_COACH, Stack, commanding_session, free_port, wait_until

pytestmark = pytest.mark.integration


def _run(st: Stack, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([DMP_COACH, *args], env=st.env, capture_output=True, text=True, timeout=timeout)


def _coach_step(c: httpx.Client, sid: str) -> None:
    assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
    before = c.get(f"/api/sessions/{sid}").json()["gestures_received"]

    def pushed() -> bool:
        r = c.post(
            f"/api/sessions/{sid}/gestures", json={"gestures": [{"kind": "point", "o": [1.8, -0.6], "d": [0, 1]}]}
        )
        assert r.status_code == 200, r.text
        return c.get(f"/api/sessions/{sid}").json()["gestures_received"] >= before + 10

    wait_until(pushed, 60, 0.02, message="gestures taken")
    assert c.post(f"/api/sessions/{sid}/coaching/stop").status_code == 200


def _overwrite_root_page(path, name: str) -> None:
    db = sqlite3.connect(path)
    try:
        page = int(db.execute("SELECT rootpage FROM sqlite_master WHERE name = ?", (name,)).fetchone()[0])
        page_size = int(db.execute("PRAGMA page_size").fetchone()[0])
    finally:
        db.close()
    with open(path, "r+b") as f:  # dd if=/dev/urandom of=FILE bs=4096 seek=page-1 count=1 conv=notrunc
        f.seek((page - 1) * page_size)
        f.write(random.Random(page).randbytes(page_size))


def test_damage_is_refused_backup_restores_and_an_unrestorable_session_is_shown(tmp_path):
    with Stack(tmp_path) as st:
        db = st.data_dir / "dmp-coach.sqlite3"
        st.start_sim("planar3", "r1")
        sid, token, c = commanding_session(st, "r1")
        try:
            _coach_step(c, sid)
            _coach_step(c, sid)
            assert c.get(f"/api/sessions/{sid}").json()["steps"] == 2
        finally:
            c.close()
        backup = tmp_path / "backups" / "b1.sqlite3"
        r = _run(st, "store", "backup", str(backup), "--data-dir", str(st.data_dir))
        assert r.returncode == 0 and "1 session(s), 2 step(s)" in r.stdout, r.stdout + r.stderr

        st.kill_service()
        _overwrite_root_page(db, "steps_session")
        r = _run(st, "store", "check", "--data-dir", str(st.data_dir))
        assert r.returncode == 1 and "damaged" in r.stderr, r.stdout + r.stderr
        r = _run(st, "service", "--connect", st.zenoh_endpoint, "--data-dir", str(st.data_dir), "--no-meshcat")
        err = r.stderr.strip()
        assert r.returncode == 1 and len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert str(db) in err and "damaged" in err and "dmp-coach store restore" in err, err
        r = _run(
            st,
            "up",
            "--data-dir",
            str(st.data_dir),
            "--zenoh-port",
            str(free_port()),
            "--api-port",
            str(free_port()),
            "--no-meshcat",
        )
        assert r.returncode == 1 and str(db) in r.stderr and "damaged" in r.stderr, r.stdout + r.stderr
        assert "dmp-coach is up" not in r.stdout

        r = _run(st, "store", "restore", str(backup), "--data-dir", str(st.data_dir))
        assert r.returncode == 0 and "kept as" in r.stdout, r.stdout + r.stderr
        st.start_service()
        got = httpx.get(f"{st.api_url}/api/sessions/{sid}", timeout=10).json()
        assert got["steps"] == 2 and got["robot_id"] == "r1"

        # a stored row the service cannot read: shown, and its robot stays its own
        st.kill_service()
        con = sqlite3.connect(db)
        con.execute("UPDATE sessions SET params = '{not json' WHERE id = ?", (sid,))
        con.commit()
        con.close()
        st.start_service()
        health = httpx.get(f"{st.api_url}/api/health", timeout=10).json()["service"]
        assert health["status"] == "degraded"
        assert [(u["session_id"], u["robot_id"]) for u in health["unrestored_sessions"]] == [(sid, "r1")]
        assert "token_hash" not in health["unrestored_sessions"][0]
        r = httpx.get(f"{st.api_url}/api/sessions/{sid}", timeout=10)
        assert r.status_code == 409 and "could not be restored" in r.json()["detail"], r.text
        r = httpx.post(f"{st.api_url}/api/sessions", json={"robot_id": "r1"}, timeout=30)
        assert r.status_code == 409 and sid in r.json()["detail"], r.text
        r = httpx.delete(f"{st.api_url}/api/sessions/{sid}", headers={"Authorization": "Bearer wrong"}, timeout=10)
        assert r.status_code == 403, r.text
        r = httpx.delete(f"{st.api_url}/api/sessions/{sid}", headers={"Authorization": f"Bearer {token}"}, timeout=10)
        assert r.status_code == 200, r.text
        assert httpx.get(f"{st.api_url}/api/health", timeout=10).json()["service"]["status"] == "ok"
        r = httpx.post(f"{st.api_url}/api/sessions", json={"robot_id": "r1"}, timeout=30)
        assert r.status_code == 201, r.text
