"""Your own robot, end to end (issue 18): a UR5 and a Panda from example-robot-data.

Separate processes (router, service, API, one sim per robot, tests/support/stack.py). The UR5
gets the default movement (a small circle around its measured pose), is coached by REST
gestures until its path moves, and the step is undone; a demonstration is uploaded as a CSV
file. The Panda announces its arm joints (``sim --joints``: its fingers held) and replays its
default movement by itself (``sim --replay default``, as a hand would move it): a recording
of it is stored (the still fingers are no reason to refuse it) and a session learns from it,
commanding all 9 joints with the fingers where they were. Every bad input of the issue gets
its 4xx and leaves the sessions as they were.
"""

from __future__ import annotations

import io
import threading

import httpx
import numpy as np
import pytest

from server.models.demos import default_movement
from server.models.robots import example_robot_data_dir, load_robot
from server.wire import keys
from tests.support.stack import Stack, StateRecorder, commanding_session, wait_until

pytestmark = pytest.mark.integration

ERD = example_robot_data_dir()
UR5 = f"urdf:{ERD}/ur_description/urdf/ur5_robot.urdf#tool0"
PANDA = f"urdf:{ERD}/panda_description/urdf/panda.urdf#panda_hand"
PANDA_ARM = [f"panda_joint{i}" for i in range(1, 8)]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with Stack(tmp_path_factory.mktemp("own-robot")) as st:
        st.start_sim(UR5, "ur5")  # holds still: a frozen robot for the recording
        st.start_sim(PANDA, "panda", ["--joints", ",".join(PANDA_ARM), "--replay", "default"])
        yield st


def _csv(time_s: np.ndarray, positions: np.ndarray, names: list[str] | None = None) -> bytes:
    out = io.StringIO()
    header = ",".join(["time"] + (names or [f"q{j + 1}" for j in range(positions.shape[1])]))
    np.savetxt(out, np.column_stack([time_s, positions]), delimiter=",", header=header, comments="", fmt="%.9f")
    return out.getvalue().encode()


def _periods(robot, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` periods of the robot's default movement (around its neutral pose), sampled at 100 Hz."""
    demo = default_movement(robot)
    q = np.tile(demo.positions, (n, 1))
    return np.arange(q.shape[0]) * demo.dt, q


def _coach_and_undo(c: httpx.Client, sid: str) -> None:
    """Push the path where it passes, until it moved more than 5 mm; then undo: the path is back."""
    path0 = c.get(f"/api/sessions/{sid}/path").json()
    orig = np.array(path0["original"])
    o = orig[0]
    assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
    gesture = {"gestures": [{"kind": "point", "o": o.tolist(), "d": [0.0, 0.0, 1.0], "lease_ms": 1000}]}

    def moved():
        r = c.post(f"/api/sessions/{sid}/gestures", json=gesture)
        assert r.status_code == 200, r.text
        cur = np.array(c.get(f"/api/sessions/{sid}/path").json()["current"])
        return float(np.linalg.norm(cur - orig, axis=1).max()) > 0.005

    wait_until(moved, 60, 0.05, message="the coached path to move by 5 mm")
    c.post(f"/api/sessions/{sid}/gestures", json={"gestures": [{"kind": "release"}]})
    stop = c.post(f"/api/sessions/{sid}/coaching/stop")
    assert stop.status_code == 200, stop.text
    r = c.post(f"/api/sessions/{sid}/undo")
    assert r.status_code == 200, r.text
    back = np.array(c.get(f"/api/sessions/{sid}/path").json()["current"])
    np.testing.assert_allclose(back, orig, atol=1e-9)


def test_robots_list_says_units_reach_and_active_joints(stack):
    robots = {r["robot_id"]: r for r in httpx.get(f"{stack.api_url}/api/robots").json()}
    panda, ur5 = robots["panda"], robots["ur5"]
    assert panda["joint_units"] == ["rad"] * 7 + ["m", "m"] and panda["active_joints"] == PANDA_ARM
    assert ur5["joint_units"] == ["rad"] * 6 and ur5["active_joints"] is None and ur5["kind"] == "urdf"
    assert 0.5 < panda["reach"] < 1.5 and 0.5 < ur5["reach"] < 1.5
    # the coupling defaults scale with the robot (smaller than the humanoid arm's paper values)
    assert ur5["coupling_defaults"] == ur5["paper_coupling"] and ur5["coupling_defaults"]["r_m"] != 0.15


def test_ur5_default_movement_coached_then_undone_and_an_upload(stack):
    api = stack.api_url
    # the UR5 holds still (no replay, no session yet): a frozen robot cannot be recorded
    r = httpx.post(f"{api}/api/robots/ur5/demonstrations/record", json={"duration_s": 2.0}, timeout=60)
    assert r.status_code == 422 and "never moves" in r.json()["detail"], r.text
    assert httpx.post(f"{api}/api/robots/ur5/demonstrations/record", json={"duration_s": 1.0}).status_code == 422
    sid, token, c = commanding_session(stack, "ur5", learner="global")
    try:
        state = c.get(f"/api/sessions/{sid}").json()
        assert state["demonstration_id"] is None and state["active_joints"] is None
        _coach_and_undo(c, sid)

        # an upload: 3 periods of a movement, as a CSV file
        ur5 = load_robot(UR5)
        t, q = _periods(ur5, 3)
        r = httpx.post(
            f"{api}/api/robots/ur5/demonstrations", files={"file": ("taught.csv", _csv(t, q), "text/csv")}, timeout=60
        )
        assert r.status_code == 201, r.text
        d = r.json()
        assert d["source"] == "upload" and d["name"] == "taught" and d["joint_units"] == ["rad"] * 6
        f0 = default_movement(ur5).frequency_hz
        assert abs(d["periods"] - 3.0) < 0.05 and abs(d["frequency_hz"] - f0) < 0.01 * f0, d
        listed = httpx.get(f"{api}/api/robots/ur5/demonstrations").json()
        assert d["demonstration_id"] in [x["demonstration_id"] for x in listed]
        full = httpx.get(f"{api}/api/robots/ur5/demonstrations/{d['demonstration_id']}").json()
        assert len(full["time"]) == len(full["positions"]) <= 2000 and len(full["positions"][0]) == 6

        # bad input: each a 4xx naming the problem, the session untouched
        files = lambda data, name="bad.csv": {"file": (name, data, "text/csv")}  # noqa: E731
        cases = [
            (files(_csv(t[: len(t) // 3], q[: len(t) // 3])), 422, "periods"),  # one period
            (files(_csv(t, np.tile(q[:1], (len(t), 1)))), 422, "never moves"),  # frozen
            (files(_csv(np.delete(t, range(50, 150)), np.delete(q, range(50, 150), axis=0))), 422, "gap"),
            (files(_csv(t, q[:, :5])), 422, "joints"),  # a file for another robot
            (files(b"time,q1\n" + b"0,0\n" * (3 << 20)), 413, "limit"),  # over the 8 MiB upload limit
            (files(_csv(t, q), "demo.mat"), 422, ".csv"),
        ]
        for upload, status, words in cases:
            r = httpx.post(f"{api}/api/robots/ur5/demonstrations", files=upload, timeout=60)
            assert r.status_code == status and words in r.json()["detail"], r.text
        r = httpx.post(
            f"{api}/api/robots/ur5/demonstrations",
            data={"joints": "elbow_joint,nose_joint"},
            files=files(_csv(t, q)),
            timeout=60,
        )
        assert r.status_code == 422 and "nose_joint" in r.text, r.text
        r = httpx.post(f"{api}/api/robots/ur5/demonstrations", json={"time": [0.0, 0.1], "positions": [[0.0] * 6]})
        assert r.status_code == 422, r.text
        state = c.get(f"/api/sessions/{sid}").json()
        assert state["steps"] == 0 and state["commanding"]  # undone; nothing else changed

        # the session goes; a new one learns the upload
        assert c.delete(f"/api/sessions/{sid}").status_code == 200
        sid2, token2, c2 = commanding_session(stack, "ur5", learner="global", demonstration_id=d["demonstration_id"])
        try:
            assert c2.get(f"/api/sessions/{sid2}").json()["demonstration_id"] == d["demonstration_id"]
            r = httpx.delete(f"{api}/api/robots/ur5/demonstrations/{d['demonstration_id']}")
            assert r.status_code == 409, r.text  # a session learned it
        finally:
            c2.delete(f"/api/sessions/{sid2}")
            c2.close()
    finally:
        c.close()


def test_panda_recorded_while_it_replays_then_coached_with_its_fingers_held(stack):
    api = stack.api_url
    r = httpx.post(f"{api}/api/robots/panda/demonstrations/record", json={"duration_s": 5.0}, timeout=90)
    assert r.status_code == 201, r.text
    d = r.json()
    assert d["source"] == "recorded" and d["active_joints"] == PANDA_ARM and d["joint_units"][-2:] == ["m", "m"]
    assert d["periods"] >= 2.0 and abs(d["frequency_hz"] - 0.5) < 0.02, d
    # a recording too short for two periods
    r = httpx.post(f"{api}/api/robots/panda/demonstrations/record", json={"duration_s": 2.0}, timeout=60)
    assert r.status_code == 422 and "periods" in r.json()["detail"], r.text
    # a demonstration of another model, joints the model does not have
    r = httpx.post(
        f"{api}/api/sessions", json={"robot_id": "ur5", "demonstration_id": d["demonstration_id"]}, timeout=60
    )
    assert r.status_code == 409 and "model" in r.json()["detail"], r.text
    r = httpx.post(f"{api}/api/sessions", json={"robot_id": "panda", "joints": ["panda_joint1", "wing"]}, timeout=60)
    assert r.status_code == 422 and "wing" in r.text, r.text

    cmd = StateRecorder(stack, "panda", key=keys.robot_command("panda"))
    try:
        sid, token, c = commanding_session(stack, "panda", learner="global", demonstration_id=d["demonstration_id"])
        try:
            state = c.get(f"/api/sessions/{sid}").json()
            assert state["active_joints"] == PANDA_ARM and state["n_joints"] == 9
            assert np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]).shape[0] == 7
            wait_until(lambda: len(cmd.samples) > 50, 30, message="panda commands")
            q = np.array([s[1] for s in cmd.samples[-50:]])
            assert q.shape[1] == 9 and np.ptp(q[:, 7:], axis=0).max() == 0.0  # the fingers are held
            _coach_and_undo(c, sid)
        finally:
            c.delete(f"/api/sessions/{sid}")
            c.close()
    finally:
        cmd.close()


def test_a_robot_that_leaves_during_a_recording_is_a_409(stack):
    """Nothing is stored, and the service goes on."""
    stack.start_sim("planar3", "leaver", ["--replay", "default"])  # any robot: planar3 starts fastest
    result: dict = {}

    def record():
        result["r"] = httpx.post(
            f"{stack.api_url}/api/robots/leaver/demonstrations/record", json={"duration_s": 30.0}, timeout=120
        )

    t = threading.Thread(target=record)
    t.start()
    try:
        wait_until(
            lambda: "leaver" in stack.rpc("health")["result"]["demonstration_recordings"],
            30,
            message="the recording to run",
        )
        stack.kill_sim("leaver")
    finally:
        t.join(timeout=120)
    r = result["r"]
    assert r.status_code == 409 and "left" in r.json()["detail"], r.text
    assert all(x["robot_id"] != "leaver" for x in httpx.get(f"{stack.api_url}/api/robots/leaver/demonstrations").json())
