"""End to end over separate processes: router, sim, service and API on loopback.

A session is created over REST, the push-in gesture (paper Fig. 2: o = (1.8, -0.6), d = (0, 1),
the paper's planar coupling defaults) is posted over REST at 20 Hz for 12 s of coaching (counted in control ticks), and
the robot's *published joint states* (the sim's end-effector x) show the lower part of the
circle pushed in along d while the far side barely moves. Undo restores the previous weights;
switching to the original pattern gives the original path back.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from server.wire import keys
from tests.support.stack import StateRecorder, auth, commanding_session, create_session, wait_until

pytestmark = pytest.mark.integration

O = np.array([1.8, -0.6])
D = np.array([0.0, 1.0])
PERIOD_S = 2.0  # the planar demonstration is 0.5 Hz
COACH_S = 12.0


@pytest.fixture(scope="module")
def r1(planar3_stack):
    """r1's session, created with its robot states, commands and telemetry recorded from before."""
    rec = StateRecorder(planar3_stack, "r1")
    cmd = StateRecorder(planar3_stack, "r1", key=keys.robot_command("r1"))
    tel = StateRecorder(planar3_stack, "r1", key=keys.robot_telemetry("r1"))
    try:
        sid, token = create_session(planar3_stack, "r1")
        with httpx.Client(base_url=planar3_stack.api_url, headers=auth(token), timeout=30) as c:
            yield {"sid": sid, "token": token, "c": c, "rec": rec, "cmd": cmd, "tel": tel}
    finally:
        for r in (rec, cmd, tel):
            r.close()


def _tick(tel: StateRecorder) -> int:
    return wait_until(lambda: tel.samples and tel.samples[-1][3]["tick"], 30, 0.002, message="telemetry")


def _wait_ticks(tel: StateRecorder, n: int) -> None:
    """Wait until the session's control loop has run ``n`` more ticks (telemetry tick numbers)."""
    target = _tick(tel) + n
    wait_until(lambda: _tick(tel) >= target, 60, 0.01, message=f"{n} control ticks")


def _observed_period(rec: StateRecorder) -> np.ndarray:
    """x-y of the robot's published end-effector positions over its last period (robot time)."""
    samples = list(rec.samples)
    last = samples[-1][3]["t"]
    xs = np.array([s[2] for s in samples if s[3]["t"] > last - PERIOD_S], dtype=float)
    assert xs.shape[0] > 100, "too few robot states received"
    return xs[:, :2]


def _displacement_near_o(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """From two observed periods (compared as curves: the observation windows differ in phase):
    how far the path moved along d where it passed nearest to o, and the largest change of the
    far side (points of `before` farther than 2 r_m from o)."""
    near = before[int(np.argmin(np.linalg.norm(before - O, axis=1)))]
    column = after[np.abs(after[:, 0] - near[0]) < 0.05]  # the part of `after` above / below it
    assert column.size, "the observed path no longer passes near o's x"
    shift = float((column @ D).min() - near @ D)
    far = before[np.linalg.norm(before - O, axis=1) > 2 * 0.35]
    far_change = max(float(np.linalg.norm(after - p, axis=1).min()) for p in far)
    return shift, far_change


def test_push_in_over_rest_moves_the_robot_then_undo_and_switch_back(planar3_stack, r1):
    sid, c, rec, cmd, tel = r1["sid"], r1["c"], r1["rec"], r1["cmd"], r1["tel"]
    period_ticks = round(PERIOD_S / 0.002)

    # the first command equals the robot's state it started from; no jump afterwards
    wait_until(lambda: len(cmd.samples) > 500, 30, message="commands")
    first = cmd.samples[0][3]
    states_before = [s for s in rec.samples if s[0] <= cmd.samples[0][0]]
    assert states_before, "no robot state before the first command"
    np.testing.assert_allclose(first["q"], states_before[-1][1], atol=1e-9)
    q = np.array([s[1] for s in cmd.samples[:500]])
    seq = np.array([s[3]["seq"] for s in cmd.samples[:500]], dtype=float)
    assert np.all(np.diff(seq) > 0), "commands out of order"
    per_tick = np.abs(np.diff(q, axis=0)) / np.diff(seq)[:, None]  # a sample lost on a loaded machine is no jump
    assert per_tick.max() < 0.03  # < 15 rad/s: never a jump

    # let the robot settle on the pattern (two periods of control ticks)
    wait_until(lambda: c.get(f"/api/sessions/{sid}").json()["commanding"], 10, message="commanding")
    _wait_ticks(tel, 2 * period_ticks)
    before = _observed_period(rec)
    w0 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
    path0 = c.get(f"/api/sessions/{sid}/path").json()

    assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
    end = _tick(tel) + round(COACH_S / 0.002)
    gesture = {"gestures": [{"kind": "point", "o": O.tolist(), "d": D.tolist()}]}
    posted = 0
    while _tick(tel) < end:
        r = c.post(f"/api/sessions/{sid}/gestures", json=gesture)
        assert r.status_code == 200, r.text
        posted += 1
        time.sleep(0.05)  # the coach's pace (20 Hz); nothing is asserted on it
    # stale-gesture watchdog: without fresh gestures the field goes off by itself
    wait_until(
        lambda: not c.get(f"/api/sessions/{sid}").json()["gesture_active"],
        10,
        message="the field to go off without fresh gestures",
    )
    stop = c.post(f"/api/sessions/{sid}/coaching/stop")
    assert stop.status_code == 200, stop.text
    step = stop.json()["step"]
    assert step["kind"] == "coaching" and 0 < step["summary"]["gesture_count"] <= posted

    _wait_ticks(tel, 2 * period_ticks)  # the robot follows the new pattern
    after = _observed_period(rec)
    shift, far_change = _displacement_near_o(before, after)
    print(f"observed: moved {shift:.3f} m along d near o, far side {far_change:.3f} m")
    assert shift > 0.15, f"the path near o moved only {shift:.3f} m along d\n{planar3_stack.logs()}"
    assert far_change < 0.5 * shift, f"far side moved {far_change:.3f} m vs {shift:.3f} m near o"

    # the service's own path answer agrees: current differs from the original near o
    path1 = c.get(f"/api/sessions/{sid}/path").json()
    orig, cur = np.array(path1["original"])[:, :2], np.array(path1["current"])[:, :2]
    np.testing.assert_allclose(orig, np.array(path0["original"])[:, :2])
    k = int(np.argmin(np.linalg.norm(orig - O, axis=1)))
    assert (cur[k] - orig[k]) @ D > 0.15

    w1 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
    assert np.abs(w1 - w0).max() > 1.0

    # undo: the weights before the step are back
    r = c.post(f"/api/sessions/{sid}/undo")
    assert r.status_code == 200, r.text
    w2 = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
    np.testing.assert_array_equal(w2, w0)
    assert c.post(f"/api/sessions/{sid}/undo").status_code == 409  # nothing left to undo

    # coach again until the weights change, then switch to the original pattern: the original path
    c.post(f"/api/sessions/{sid}/coaching/start")

    def coached_a_little():
        c.post(f"/api/sessions/{sid}/gestures", json=gesture)
        return not np.array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), w0)

    wait_until(coached_a_little, 30, 0.05, message="coaching to change the weights")
    c.post(f"/api/sessions/{sid}/coaching/stop")
    coached = np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])
    r = c.post(f"/api/sessions/{sid}/pattern", json={"pattern": "original"})
    assert r.status_code == 200 and r.json()["pattern"] == "original"
    data = c.get(f"/api/sessions/{sid}/weights").json()
    np.testing.assert_array_equal(np.array(data["weights"]), np.array(data["original"]))
    p = c.get(f"/api/sessions/{sid}/path").json()
    np.testing.assert_allclose(np.array(p["current"]), np.array(p["original"]), atol=1e-12)
    _wait_ticks(tel, 2 * period_ticks)
    back = _observed_period(rec)
    dist = max(float(np.linalg.norm(back - q_, axis=1).min()) for q_ in orig[::10])
    assert dist < 0.03, f"the robot's path is {dist:.3f} m off the original"
    # coaching needs the coached pattern; forward again restores the coached weights
    assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 409
    r = c.post(f"/api/sessions/{sid}/pattern", json={"pattern": "coached"})
    assert r.status_code == 200
    np.testing.assert_array_equal(np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"]), coached)

    state = c.get(f"/api/sessions/{sid}").json()
    assert state["robot"] == "alive" and state["ticks"] > 0
    assert "late_ticks" in state and "late_tick_share" in state


def test_watchers_read_but_cannot_change(planar3_stack, r1):
    api = planar3_stack.api_url
    sid = r1["sid"]
    assert sid in [s["session_id"] for s in httpx.get(f"{api}/api/sessions").json()]
    assert httpx.get(f"{api}/api/sessions/{sid}").status_code == 200
    assert httpx.get(f"{api}/api/sessions/{sid}/path").status_code == 200
    for path in ("coaching/start", "undo", "behaviours"):
        body = {"name": "x"} if path == "behaviours" else None
        r = httpx.post(f"{api}/api/sessions/{sid}/{path}", json=body)
        assert r.status_code == 401, r.text
        r = httpx.post(f"{api}/api/sessions/{sid}/{path}", json=body, headers=auth("not-the-token"))
        assert r.status_code == 403, r.text
    robots = {r["robot_id"]: r for r in httpx.get(f"{api}/api/robots").json()}
    assert robots["r1"]["model"] == "planar3" and robots["r1"]["paper_coupling"]["gamma"] == 100.0
    assert robots["r1"]["session_id"] == sid
    # one session per robot
    r = httpx.post(f"{api}/api/sessions", json={"robot_id": "r1"}, timeout=30)
    assert r.status_code == 409
    # the session state is also a queryable on the fabric
    import json

    from server.wire import keys

    replies = [r for r in planar3_stack.zenoh().get(keys.robot_session("r1"), timeout=5) if r.ok is not None]
    reply = json.loads(replies[0].ok.payload.to_bytes())
    assert reply["ok"] and reply["result"]["session_id"] == sid and reply["result"]["v"] == 1


def test_pause_suspends_learning_within_one_step(planar3_stack):
    # a session of its own, on a second robot
    planar3_stack.start_sim("planar3", "r2")
    sid, token, c = commanding_session(planar3_stack, "r2")
    tel = StateRecorder(planar3_stack, "r2", key=keys.robot_telemetry("r2"))
    gesture = {"gestures": [{"kind": "point", "o": O.tolist(), "d": D.tolist()}]}

    def weights():
        return np.array(c.get(f"/api/sessions/{sid}/weights").json()["weights"])

    def coach_until(predicate, message):
        def step():
            assert c.post(f"/api/sessions/{sid}/gestures", json=gesture).status_code == 200
            return predicate()

        return wait_until(step, 30, 0.05, message=message)

    try:
        w0 = weights()
        assert c.post(f"/api/sessions/{sid}/coaching/pause").status_code == 409  # not running
        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
        coach_until(lambda: not np.array_equal(weights(), w0), "coaching to change the weights")
        r = c.post(f"/api/sessions/{sid}/coaching/pause")
        assert r.status_code == 200 and r.json()["session"]["coaching"] == "paused"
        w_paused = weights()
        # the field stays on while paused, for a quarter period of control ticks, and nothing is learned
        paused_from = _tick(tel)
        coach_until(
            lambda: (
                sum(
                    1
                    for *_, m in list(tel.samples)
                    if m["tick"] > paused_from and m["gesture_active"] and m["coaching"] == "paused"
                )
                >= 10
                and _tick(tel) > paused_from + 250
            ),
            "the field on while paused",
        )
        np.testing.assert_array_equal(weights(), w_paused)
        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200  # resume, same step
        coach_until(lambda: not np.array_equal(weights(), w_paused), "learning again after the resume")
        step = c.post(f"/api/sessions/{sid}/coaching/stop").json()["step"]
        assert c.get(f"/api/sessions/{sid}").json()["steps"] == 1
        assert step["summary"]["gesture_count"] > 0
        # one undo takes the whole step (both coached parts) back
        assert c.post(f"/api/sessions/{sid}/undo").status_code == 200
        np.testing.assert_array_equal(weights(), w0)
    finally:
        tel.close()


def test_the_service_freezes_its_start_up_objects_and_reports_its_collections(planar3_stack):
    gc = planar3_stack.rpc("health")["result"]["gc"]
    # numba, Pinocchio and pydantic alone leave far more than this alive after start-up
    assert gc["frozen"] > 10_000
    assert len(gc["collections"]) == len(gc["pause_ms_total"]) == len(gc["pause_ms_max"]) == 3
    assert all(m <= t for m, t in zip(gc["pause_ms_max"], gc["pause_ms_total"]))  # since start-up
