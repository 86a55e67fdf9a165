"""The dashboard in real Chromium against a real stack (issue 4, "Tests").

The tests of this module share one stack (router, service, API, a simulated planar3 ``r1``);
each makes its own session of ``r1`` and its own page (the session before is deleted), so they
run alone and in any order: load, start a session and see the plots, coach by pointer (mouse,
touch), switch back and undo, save / export / load, a watcher's controls, the sim killed and
restarted, the API killed and restarted (the page reconnects by itself).
"""

from __future__ import annotations

import json
import math
import re

import httpx
import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from playwright.sync_api import expect

from tests.browser.conftest import VIEWPORT, ConsoleLog
from tests.support.stack import auth, commanding_session, get_json, wait_until

RID = "r1"
# The paper's push-in (Fig. 2): o just below the circle centred (1.8, 0.1), radius 0.6; d up.
PUSH_O = (1.8, -0.6, 0.0)
PUSH_D = (0.0, 1.0, 0.0)
DRAG_PX = 60
HOLD_S = 8.0


# ----------------------------------------------------------------------------- helpers


def api_json(stack, path: str):
    return get_json(f"{stack.api_url}{path}", timeout=10)


def session_of(stack, rid=RID):
    for s in api_json(stack, "/api/sessions"):
        if s["robot_id"] == rid:
            return s
    return None


def nearest_index(points, o):
    return min(range(len(points)), key=lambda i: (points[i][0] - o[0]) ** 2 + (points[i][1] - o[1]) ** 2)


def displacement_along(path, o, d):
    """Change of the path where it passes nearest o (equal phase), projected on d."""
    i = nearest_index(path["original"], o)
    a, b = path["original"][i], path["current"][i]
    return sum((b[k] - a[k]) * d[k] for k in range(min(len(a), len(b), len(d))))


def max_difference(path):
    return max(math.dist(a, b) for a, b in zip(path["original"], path["current"]))


def feedback_count(page) -> int:
    """Activity lines the page has written so far (each line carries its number, data-seq)."""
    return page.evaluate("window.dmpCoach.stats.feedback")


def expect_feedback(page, since: int, kind: str, text: str, timeout=10_000) -> str:
    """A NEW activity line (written after the first ``since``) has the kind (ok / error / warn)
    and contains text: a line of an earlier click never passes. Returns its text."""
    try:
        return page.wait_for_function(
            """([since, kind, text]) => {
                for (const li of document.querySelectorAll('#activity li')) {
                    if (Number(li.dataset.seq) <= since) break;  // newest first
                    if (li.dataset.kind === kind && li.textContent.includes(text)) return li.textContent;
                }
                return null;
            }""",
            arg=[since, kind, text],
            timeout=timeout,
        ).json_value()
    except PlaywrightTimeout:
        lines = page.locator("#activity li").all_inner_texts()[:5]
        pytest.fail(f"no new {kind} activity line containing {text!r} after line {since}; newest: {lines}")


def click_expecting(page, target, kind: str, text: str, timeout=10_000) -> str:
    """Click (a data-testid or a locator) and wait for the new activity line it causes."""
    since = feedback_count(page)
    (page.get_by_test_id(target) if isinstance(target, str) else target).click()
    return expect_feedback(page, since, kind, text, timeout)


def chart_data(page, name):
    return page.evaluate(f"window.dmpCoach.charts.{name}.data.map((a) => Array.from(a))")


def telemetry(page):
    return page.evaluate("window.dmpCoach.state.telemetry")


# ----------------------------------------------------------------------------- fixtures
# Each test makes the session it needs (one session per robot: the one before it is deleted).


@pytest.fixture(scope="module")
def made_sessions() -> dict[str, str]:
    """The sessions this module made, ``{session_id: coach_token}``."""
    return {}


@pytest.fixture
def free_robot(stack, made_sessions):
    """``r1`` without a session (the sessions of the tests before are deleted)."""
    for sid, token in list(made_sessions.items()):
        r = httpx.delete(f"{stack.api_url}/api/sessions/{sid}", headers=auth(token), timeout=30)
        assert r.status_code in (200, 404), r.text
        del made_sessions[sid]
    wait_until(lambda: session_of(stack) is None, 10, message="r1 without a session")


@pytest.fixture
def coach_session(stack, made_sessions, free_robot) -> tuple[str, str]:
    """(session_id, coach_token) of a new session on r1 that commands it (made over REST)."""
    sid, token, client = commanding_session(stack, RID)
    client.close()
    made_sessions[sid] = token
    return sid, token


def open_page(browser, stack, sid: str | None = None, token: str | None = None, **context_args):
    """A fresh browser context (its own storage) and page; with ``sid``, showing that session,
    and with ``token`` too, as its coach."""
    ctx = browser.new_context(viewport=VIEWPORT, accept_downloads=True, **context_args)
    init = ""
    if sid:
        init += f"sessionStorage.setItem('dmpCoach.view', JSON.stringify({json.dumps({'sessionId': sid})}));"
    if sid and token:
        init += f"localStorage.setItem('dmpCoach.tokens', JSON.stringify({json.dumps({sid: token})}));"
    if init:
        ctx.add_init_script(init)
    page = ctx.new_page()
    page.console_log = ConsoleLog(page)
    page.set_default_timeout(15_000)
    page.goto(f"{stack.api_url}/")
    return ctx, page


@pytest.fixture
def page(browser, stack):
    """A fresh page on the dashboard, no session chosen."""
    ctx, pg = open_page(browser, stack)
    yield pg
    ctx.close()


@pytest.fixture
def coach(browser, stack, coach_session):
    """The coach's page on a new session of r1 (its token in the page's storage), streaming."""
    sid, token = coach_session
    ctx, pg = open_page(browser, stack, sid, token)
    expect(pg.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    pg.wait_for_function("window.dmpCoach.pathView.current.length > 10")
    pg.wait_for_function("window.dmpCoach.stats.ws === 'open'")
    pg.wait_for_function("window.dmpCoach.stats.gestureWs === 'open' && window.dmpCoach.stats.gestureRole === 'coach'")
    pg.sid, pg.token = sid, token
    yield pg
    ctx.close()


def coach_a_step_over_rest(stack, sid: str, token: str) -> dict:
    """One finished coaching step over REST: the push-in streamed (a REST gesture lasts 200 ms,
    so it is renewed) until the path has moved along d at o, then stopped. Returns the path."""
    with httpx.Client(base_url=stack.api_url, headers=auth(token), timeout=30) as c:
        assert c.post(f"/api/sessions/{sid}/coaching/start").status_code == 200
        gesture = {"kind": "point", "o": list(PUSH_O[:2]), "d": list(PUSH_D[:2])}

        def pushed():
            assert c.post(f"/api/sessions/{sid}/gestures", json={"gestures": [gesture]}).status_code == 200
            return displacement_along(c.get(f"/api/sessions/{sid}/path").json(), PUSH_O, PUSH_D) > 0.02

        wait_until(pushed, 60, 0.05, message="the REST push-in to move the path")
        c.post(f"/api/sessions/{sid}/gestures", json={"gestures": [{"kind": "release"}]})
        r = c.post(f"/api/sessions/{sid}/coaching/stop")
        assert r.status_code == 200, r.text
        return c.get(f"/api/sessions/{sid}/path").json()


# ----------------------------------------------------------------------------- tests


def test_page_loads_without_console_errors_and_lists_the_live_robot(page, stack, screenshot):
    expect(page).to_have_title("dmp-coach · dashboard")
    expect(page.get_by_test_id("robot-list").locator(f'[data-robot="{RID}"]')).to_be_visible()
    expect(page.get_by_test_id("api-status")).to_have_attribute("data-state", "ok")
    # The form is pre-filled with the paper's coaching parameters for the robot.
    robots = api_json(stack, "/api/robots")
    assert [r["robot_id"] for r in robots] == [RID]
    expect(page.locator("#f-robot")).to_have_value(RID)
    expect(page.locator("#f-gamma")).to_have_value("100")
    expect(page.locator("#f-eta")).to_have_value("20")
    expect(page.locator("#f-rm")).to_have_value("0.35")
    assert float(page.locator("#f-beta").input_value()) == pytest.approx(-8 / math.pi, rel=1e-5)
    for _ in range(3):  # three rounds of the page's polling: an error of any would be logged by now
        with page.expect_response(lambda r: r.url.endswith("/api/robots"), timeout=30_000):
            pass
    assert page.console_log.errors() == []
    screenshot(page, "01-loaded")


def test_a_session_starts_and_the_plots_receive_data(free_robot, page, stack, screenshot, made_sessions):
    expect(page.locator(f'#robot-list [data-robot="{RID}"]')).to_be_visible()
    click_expecting(page, "start-session", "ok", "Session started")
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    sess = session_of(stack)
    assert sess is not None, "the API lists no session for r1"
    sid = sess["session_id"]
    # The coach token is kept for the session (survives a reload of the page).
    tokens = json.loads(page.evaluate("localStorage.getItem('dmpCoach.tokens')"))
    assert tokens.get(sid)
    made_sessions[sid] = tokens[sid]
    expect(page.locator(f'#session-list li[data-sid="{sid}"]')).to_have_class("session selected")

    # Plots: what the charts hold, not that a canvas exists (how fast telemetry comes is for
    # the benchmarks: here, that it streamed and what it carries).
    page.wait_for_function("window.dmpCoach.charts.joints.data[0].length >= 150", timeout=20_000)
    joints = chart_data(page, "joints")
    assert len(joints) == 1 + sess["n_joints"]
    t = joints[0]
    assert all(b > a for a, b in zip(t, t[1:])), "time must increase"
    for q in joints[1:]:
        assert all(math.isfinite(v) for v in q)
        assert max(q) - min(q) > 1e-3, "a joint of the periodic movement does not move"
    coupling = chart_data(page, "coupling")
    assert len(coupling) == 3 and len(coupling[0]) >= 150
    assert all(v >= 0 for v in coupling[1]) and all(0 <= v <= 1 for v in coupling[2])
    omega = chart_data(page, "omega")[1]
    assert all(math.isfinite(v) and v > 0 for v in omega)
    # The planar robot's demonstration is at 0.5 Hz: Omega near pi rad/s.
    assert omega[-1] == pytest.approx(math.pi, rel=0.2)
    expect(page.get_by_test_id("ws-status")).to_have_attribute("data-state", "ok")
    expect(page.get_by_test_id("robot-status")).to_have_attribute("data-state", "ok")
    # The path view got both paths.
    page.wait_for_function(
        "window.dmpCoach.pathView.current.length > 10 && window.dmpCoach.pathView.original.length > 10"
    )
    screenshot(page, "02-session")


def test_pointer_drag_streams_gestures_and_moves_the_path_along_the_drag(coach, stack, screenshot):
    page = coach
    sess = session_of(stack)
    assert sess["session_id"] == page.sid
    before = api_json(stack, f"/api/sessions/{sess['session_id']}/path")
    assert max_difference(before) < 1e-6, "current path should start as the original"

    click_expecting(page, "btn-start", "ok", "Coaching on")
    expect(page.get_by_test_id("chip-coaching")).to_have_attribute("data-value", "on")

    # o follows the pointer, d is the drag's direction: press below o, drag up to it.
    end = page.evaluate(f"window.dmpCoach.pathView.clientPoint({list(PUSH_O)})")
    sent0 = page.evaluate("window.dmpCoach.stats.gesturesSent")
    page.mouse.move(end["x"], end["y"] + DRAG_PX)
    page.mouse.down()
    page.mouse.move(end["x"], end["y"], steps=8)  # drag up: d = +y
    # While held, the gesture streams (its rate is the benchmarks' business, not a test's) ...
    page.wait_for_function(f"window.dmpCoach.stats.gesturesSent > {sent0 + 10}", timeout=10_000)

    # ... and reaches the service: the field is on, at o, along d.
    # (o follows the pointer: wait for the service's telemetry of the pointer's last position)
    def at_end():
        t = telemetry(page) or {}
        o = t.get("gesture_o") if t.get("gesture_active") else None
        return o is not None and abs(o[0] - PUSH_O[0]) <= 0.02 and abs(o[1] - PUSH_O[1]) <= 0.02 and t

    tel = wait_until(at_end, 5, message="the field to switch on at the pointer's last position")
    assert tel["gesture_o"][:2] == pytest.approx(PUSH_O[:2], abs=0.02)
    assert tel["gesture_d"][:2] == pytest.approx(PUSH_D[:2], abs=0.05)
    screenshot(page, "03-dragging")
    page.wait_for_timeout(int(HOLD_S * 1000))
    page.mouse.up()
    # Released: a release is sent and the field switches off.
    wait_until(lambda: not telemetry(page)["gesture_active"], 3, message="the field to switch off")
    expect(page.get_by_test_id("gesture-status")).to_contain_text("Released")
    click_expecting(page, "btn-stop", "ok", "Coaching stopped")

    # The effect: after some seconds of coaching the current path has moved along the
    # dragged direction (API).
    path = api_json(stack, f"/api/sessions/{sess['session_id']}/path")
    moved = displacement_along(path, PUSH_O, PUSH_D)
    assert moved > 0.01, f"the path moved {moved:.4f} m along d at o"
    # ... and the page shows that path (it re-fetches /path).
    wait_until(
        lambda: (
            abs(
                page.evaluate(
                    "window.dmpCoach.pathView.current.length && window.dmpCoach.pathView.current"
                    f"[{nearest_index(path['original'], PUSH_O)}][1]"
                )
                - path["current"][nearest_index(path["original"], PUSH_O)][1]
            )
            < 1e-3
        ),
        5,
        message="the page to show the moved path",
    )
    screenshot(page, "04-coached")


def test_touch_drag_works_like_the_mouse_and_pull_reverses_d(browser, stack, coach_session):
    """A touch on a touch-enabled page (the coach's token in storage): pull mode, coaching off."""
    sid, token = coach_session
    ctx = browser.new_context(viewport=VIEWPORT, has_touch=True, is_mobile=False)
    try:
        ctx.add_init_script(
            f"localStorage.setItem('dmpCoach.tokens', JSON.stringify({json.dumps({sid: token})}));"
            f"sessionStorage.setItem('dmpCoach.view', JSON.stringify({json.dumps({'sessionId': sid, 'mode': 'pull'})}));"
        )
        page = ctx.new_page()
        page.goto(f"{stack.api_url}/")
        expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach")
        expect(page.get_by_test_id("mode-pull")).to_have_class("active")
        page.wait_for_function("window.dmpCoach.pathView.current.length > 10")
        page.wait_for_function("window.dmpCoach.stats.ws === 'open'")
        p = page.evaluate(f"window.dmpCoach.pathView.clientPoint({[1.8, 0.8, 0.0]})")
        cdp = ctx.new_cdp_session(page)
        touch = lambda kind, pts: cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": pts})
        touch("touchStart", [{"x": p["x"], "y": p["y"] - 48}])
        for k in range(1, 9):  # drag down onto the circle (o follows): pull gives d = up (+y)
            touch("touchMove", [{"x": p["x"], "y": p["y"] - 48 + 6 * k}])

        # o follows the finger: wait for the service's telemetry of the last touch position
        def at_last_point():
            t = telemetry(page) or {}
            o = t.get("gesture_o") if t.get("gesture_active") else None
            return o is not None and abs(o[0] - 1.8) <= 0.02 and abs(o[1] - 0.8) <= 0.02 and t

        tel = wait_until(at_last_point, 5, message="the touch gesture at the service, at the last touch point")
        assert tel["gesture_o"][:2] == pytest.approx([1.8, 0.8], abs=0.02)
        assert tel["gesture_d"][:2] == pytest.approx([0.0, 1.0], abs=0.05)
        assert page.evaluate("window.dmpCoach.pathView.sent") > 5
        touch("touchEnd", [])
        wait_until(lambda: not telemetry(page)["gesture_active"], 3, message="the touch release")
    finally:
        ctx.close()


def test_switch_back_and_undo_change_the_path_back(coach, stack, screenshot):
    page, sid = coach, coach.sid
    url = f"/api/sessions/{sid}/path"
    coached = coach_a_step_over_rest(stack, sid, coach.token)
    assert displacement_along(coached, PUSH_O, PUSH_D) > 0.01

    click_expecting(page, "btn-original", "ok", "original pattern")
    expect(page.get_by_test_id("chip-pattern")).to_have_attribute("data-value", "original")
    wait_until(lambda: max_difference(api_json(stack, url)) < 1e-3, 5, message="the original path back")
    screenshot(page, "05-original")

    click_expecting(page, "btn-coached", "ok", "coached pattern")
    wait_until(
        lambda: displacement_along(api_json(stack, url), PUSH_O, PUSH_D) > 0.01, 5, message="the coached path again"
    )

    click_expecting(page, "btn-undo", "ok", "undone")
    wait_until(lambda: max_difference(api_json(stack, url)) < 1e-3, 5, message="undo to restore the path")
    # The page follows.
    wait_until(
        lambda: (
            page.evaluate(
                "(() => { const v = window.dmpCoach.pathView; return Math.max(...v.current.map((p, i) =>"
                " Math.hypot(p[0] - v.original[i][0], p[1] - v.original[i][1]))); })()"
            )
            < 1e-3
        ),
        5,
        message="the page to show the restored path",
    )
    screenshot(page, "06-undone")


def test_saved_behaviour_exports_and_loads(coach, stack, screenshot):
    page, sid = coach, coach.sid
    coach_a_step_over_rest(stack, sid, coach.token)
    # saved (it appears in the behaviour list), then undone: loading it must bring it back
    name = f"pushed in {sid}"
    page.get_by_test_id("save-name").fill(name)
    click_expecting(page, "btn-save", "ok", "Saved")
    item = page.locator(f'#behaviour-list li[data-name="{name}"]')
    expect(item).to_be_visible()
    assert any(b["name"] == name for b in api_json(stack, "/api/behaviours"))
    click_expecting(page, "btn-undo", "ok", "undone")
    wait_until(
        lambda: max_difference(api_json(stack, f"/api/sessions/{sid}/path")) < 1e-3,
        5,
        message="undo to restore the path",
    )
    since = feedback_count(page)
    with page.expect_download() as dl:
        item.get_by_role("button", name="Export").click()
    exported = json.loads(open(dl.value.path()).read())
    assert exported, "empty export"
    assert name in json.dumps(exported)
    expect_feedback(page, since, "ok", "Exported")

    click_expecting(page, item.get_by_role("button", name="Load"), "ok", "Loaded")
    wait_until(
        lambda: displacement_along(api_json(stack, f"/api/sessions/{sid}/path"), PUSH_O, PUSH_D) > 0.01,
        5,
        message="the loaded behaviour's path",
    )
    screenshot(page, "07-loaded")


def test_a_watcher_sees_the_session_but_its_controls_are_off(browser, stack, coach_session, screenshot):
    """A fresh browser (no token) watches: the plots stream; the controls are disabled with the
    reason (tests/browser/test_tokens.py has the details) and a drag sends nothing."""
    sid = coach_session[0]
    sess = session_of(stack)
    ctx = browser.new_context(viewport=VIEWPORT)  # fresh storage: no token
    try:
        page = ctx.new_page()
        page.goto(f"{stack.api_url}/")
        item = page.locator(f'#session-list li[data-sid="{sid}"]')
        expect(item).to_contain_text("watch")
        item.click()
        expect(page.get_by_test_id("role")).to_have_attribute("data-role", "watcher")
        page.wait_for_function("window.dmpCoach.charts.joints.data[0].length >= 50", timeout=20_000)
        expect(page.get_by_test_id("readonly-reason")).to_be_visible()
        for testid in ("btn-start", "btn-undo", "btn-original", "btn-save"):
            expect(page.get_by_test_id(testid)).to_be_disabled()
        p = page.evaluate(f"window.dmpCoach.pathView.clientPoint({list(PUSH_O)})")
        page.mouse.move(p["x"], p["y"])
        page.mouse.down()
        page.mouse.move(p["x"], p["y"] - DRAG_PX, steps=5)
        expect(page.get_by_test_id("gesture-status")).to_contain_text("Watching: drags do not coach")
        page.mouse.up()
        assert page.evaluate("window.dmpCoach.stats.gesturesSent") == 0
        screenshot(page, "08-watcher")
    finally:
        ctx.close()
    after = session_of(stack)
    assert after["gestures_received"] == sess["gestures_received"]
    assert (after["coaching"], after["pattern"], after["behaviour_version"]) == (
        sess["coaching"],
        sess["pattern"],
        sess["behaviour_version"],
    )


def test_killing_the_sim_shows_disconnected_and_restarting_recovers(coach, stack, screenshot):
    page = coach
    robot = page.get_by_test_id("robot-status")
    expect(robot).to_have_attribute("data-state", "ok")
    stack.kill_sim(RID)
    expect(robot).to_have_attribute("data-state", "down", timeout=15_000)
    expect(robot).to_contain_text("disconnected")
    expect(page.locator(f'#robot-list [data-robot="{RID}"]')).to_have_count(0, timeout=10_000)
    screenshot(page, "09-robot-gone")

    stack.start_sim("planar3", RID)
    expect(robot).to_have_attribute("data-state", "ok", timeout=30_000)
    expect(page.locator(f'#robot-list [data-robot="{RID}"]')).to_be_visible()
    n = page.evaluate("window.dmpCoach.stats.telemetry")
    page.wait_for_function(f"window.dmpCoach.stats.telemetry > {n + 50}")
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    screenshot(page, "10-robot-back")


def test_the_stream_reconnects_by_itself_and_keeps_the_coach_in_control(coach, stack, screenshot):
    page = coach
    ws = page.get_by_test_id("ws-status")
    expect(ws).to_have_attribute("data-state", "ok")
    sid = page.sid
    stack.kill_api()
    expect(ws).to_have_attribute("data-state", "down", timeout=10_000)
    expect(page.get_by_test_id("api-status")).to_have_attribute("data-state", "down", timeout=10_000)
    screenshot(page, "11-api-down")
    stack.start_api()  # same port
    expect(ws).to_have_attribute("data-state", "ok", timeout=30_000)
    expect(page.get_by_test_id("api-status")).to_have_attribute("data-state", "ok", timeout=10_000)
    # Nothing lost: same session open, still the coach, the controls work.
    assert page.evaluate("window.dmpCoach.state.sid") == sid
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    click_expecting(page, "btn-start", "ok", "Coaching on")
    click_expecting(page, "btn-pause", "ok", "paused")
    expect(page.get_by_test_id("chip-coaching")).to_have_attribute("data-value", "paused")
    n = page.evaluate("window.dmpCoach.stats.telemetry")
    page.wait_for_function(f"window.dmpCoach.stats.telemetry > {n + 25}")
    # The plots kept their buffers and never hold more than their fixed capacity; once they hold
    # more than 10 s of samples they show the newest 10 s.
    page.wait_for_function(
        "(() => { const t = window.dmpCoach.charts.joints.data[0];"
        " return t.length > 1 && t[t.length - 1] - t[0] > 10.2; })()",
        timeout=30_000,
    )
    assert page.evaluate("window.dmpCoach.charts.joints.data[0].length") <= 1024
    span = page.evaluate("(() => { const s = window.dmpCoach.charts.joints.plot.scales.x; return s.max - s.min; })()")
    assert span == pytest.approx(10.0, abs=0.05)
    screenshot(page, "12-reconnected")


def test_the_session_state_comes_from_the_socket_and_the_session_list_keeps_focus(coach, stack):
    """While the WebSocket pushes the session state (once a second) the page does not poll
    GET /api/sessions/{sid}, and the session list is not rebuilt under the keyboard focus."""
    page = coach
    sid = page.evaluate("window.dmpCoach.state.sid")
    expect(page.get_by_test_id("ws-status")).to_have_attribute("data-state", "ok")
    polls = []
    on_request = lambda r: polls.append(r.url) if r.url.endswith(f"/api/sessions/{sid}") else None
    page.on("request", on_request)
    item = page.locator(f'#session-list li[data-sid="{sid}"]')
    item.focus()
    seen = page.evaluate("window.dmpCoach.stats.telemetry")
    for _ in range(6):  # six session-list refreshes (events, not a wait) ...
        with page.expect_response(lambda r: r.url.endswith("/api/sessions"), timeout=30_000):
            pass
    page.wait_for_function(f"window.dmpCoach.stats.telemetry > {seen + 150}")  # ... and 3 s of stream
    page.remove_listener("request", on_request)
    assert page.evaluate("window.dmpCoach.stats.telemetry") > seen, "the stream stopped"
    assert polls == [], f"polled the session while the socket pushes it: {polls}"
    assert page.evaluate("document.activeElement.dataset.sid") == sid, "the focused session entry was rebuilt"


# ----------------------------------------------------------------------------- a page with a
# mocked stream: the test plays the WebSocket's part (nothing reaches the real one)


def synthetic_telemetry(session: dict, t: float, **fields) -> dict:
    """A telemetry message of the WebSocket (``{"type": "telemetry", ...TelemetryPayload}``)."""
    msg = {
        "type": "telemetry",
        "v": 1,
        "session_id": session["session_id"],
        "t": t,
        "tick": round(t * 500),
        "phase": 0.0,
        "omega": math.pi,
        "c_y": [0.0] * session["task_dim"],
        "s": 0.0,
        "active_hand": None,
        "gesture_active": False,
        "gesture_o": None,
        "gesture_d": None,
        "gesture_seq": None,
        "behaviour_version": session["behaviour_version"],
        "q": [0.1] * session["n_joints"],
        "x": [1.8, 0.1, 0.0],
        "coaching": session["coaching"],
        "pattern": session["pattern"],
        "robot": "alive",
        "late_ticks": 0,
    }
    msg.update(fields)
    return msg


@pytest.fixture
def mocked_stream(browser, stack):
    """``open(sid, token=None) -> (page, sockets)``: a fresh page showing session ``sid`` whose
    WebSocket is answered by the test (``sockets``: the routes the page opened; ``.send()`` on
    one delivers a message as the service's socket would). The REST API is the real one."""
    contexts = []

    def open_page(sid: str, token: str | None = None):
        ctx = browser.new_context(viewport=VIEWPORT)
        contexts.append(ctx)
        init = f"sessionStorage.setItem('dmpCoach.view', JSON.stringify({json.dumps({'sessionId': sid})}));"
        if token:
            init += f"localStorage.setItem('dmpCoach.tokens', JSON.stringify({json.dumps({sid: token})}));"
        ctx.add_init_script(init)
        sockets = []
        ctx.route_web_socket(re.compile(r"/api/sessions/[^/]+/ws$"), sockets.append)  # never connects
        page = ctx.new_page()
        page.set_default_timeout(15_000)
        page.goto(f"{stack.api_url}/")
        page.wait_for_function(f"window.dmpCoach.state.session?.session_id === {json.dumps(sid)}")
        page.wait_for_function("window.dmpCoach.stats.ws === 'open'")
        wait_until(lambda: sockets, 5, message="the page's WebSocket")
        return page, sockets

    yield open_page
    for ctx in contexts:
        ctx.close()


def test_a_stalled_stream_does_not_hide_what_a_control_changed(stack, coach_session, mocked_stream):
    """The chips show the telemetry only while it is fresh; once the stream stalls they show the
    session state from the API, so a successful Start shows "on" at once."""
    sid, token = coach_session
    for action in ("start", "pause"):  # coaching paused (REST, the coach's token)
        assert (
            httpx.post(f"{stack.api_url}/api/sessions/{sid}/coaching/{action}", headers=auth(token)).status_code == 200
        )
    page, sockets = mocked_stream(sid, token)
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    session = page.evaluate("window.dmpCoach.state.session")
    assert session["coaching"] == "paused"
    chip = page.get_by_test_id("chip-coaching")
    expect(chip).to_have_attribute("data-value", "paused")

    # One telemetry message (it says "off"), then the stream stalls.
    sockets[0].send(json.dumps(synthetic_telemetry(session, 1.0, coaching="off")))
    expect(chip).to_have_attribute("data-value", "off")  # fresh: the telemetry is newest
    expect(page.get_by_test_id("ws-status")).to_contain_text("stalled")
    expect(chip).to_have_attribute("data-value", "paused")  # stale: the session state again

    click_expecting(page, "btn-start", "ok", "Coaching on")
    expect(chip).to_have_attribute("data-value", "on")
    click_expecting(page, "btn-pause", "ok", "paused")
    expect(chip).to_have_attribute("data-value", "paused")


def test_an_hour_of_telemetry_through_the_socket_handler_keeps_the_plots_memory_flat(
    stack, coach_session, mocked_stream
):
    """180 000 telemetry messages (an hour at 50 Hz) through the page's socket message handler
    (``dmpCoach.receive``, what the WebSocket calls) on a page showing the session: the charts
    keep fixed buffers and are redrawn up to the newest sample, the readout follows, and the JS
    heap does not grow."""
    page, _ = mocked_stream(coach_session[0])  # a watcher; the test is the stream
    session = page.evaluate("window.dmpCoach.state.session")
    template = synthetic_telemetry(session, 0.0)
    cdp = page.context.new_cdp_session(page)
    feed = """async ([template, n]) => {
        const d = window.dmpCoach;
        const last = d.chartsHub.lastT;
        const t0 = Number.isFinite(last) ? last + 0.02 : 0.02;
        // yield to the page now and then: its frames redraw the charts, its polls run
        const frame = () => new Promise((r) => { requestAnimationFrame(() => r()); setTimeout(r, 100); });
        let t = t0;
        for (let i = 0; i < n; i++) {
            t = t0 + 0.02 * i;
            d.receive({...template, t, tick: Math.round(t * 500),
                       q: [Math.sin(t), Math.cos(t), (0.1 * t) % 1], c_y: [Math.sin(3 * t), 0],
                       s: 0.5 + 0.5 * Math.sin(t), x: [1.8 + 0.6 * Math.cos(t), 0.1 + 0.6 * Math.sin(t), 0]});
            if (i % 2000 === 1999) await frame();
        }
        await new Promise((r) => setTimeout(r, 60));  // past the redraw throttle (40 ms)
        await frame();
        return {t, received: d.stats.telemetry};
    }"""

    def heap():
        cdp.send("HeapProfiler.collectGarbage")
        return cdp.send("Runtime.getHeapUsage")["usedSize"]

    page.evaluate(feed, [template, 3000])  # warm up: buffers full, code compiled
    before = heap()
    fed = page.evaluate(feed, [template, 180_000])
    after = heap()
    assert fed["received"] == 183_000
    charts = page.evaluate("""(() => { const c = window.dmpCoach.chartsHub;
        return [c.joints, c.coupling, c.omega].map((ch) => ({
            shown: ch.data[0].length, buffer: ch.ring.buffers[0].length, total: ch.ring.total,
            newest: ch.data[0][ch.data[0].length - 1], series: ch.data.length })); })()""")
    assert [(c["shown"], c["buffer"], c["total"]) for c in charts] == [(1024, 2048, 183_000)] * 3
    assert [c["series"] for c in charts] == [1 + session["n_joints"], 3, 2]
    # redrawn through the page's own frames, up to the newest sample
    assert all(c["newest"] == pytest.approx(fed["t"]) for c in charts), charts
    expect(page.get_by_test_id("readout")).to_contain_text("Ω 3.142 rad/s")
    assert after - before < 2_000_000, f"heap grew by {(after - before) / 1e6:.1f} MB over an hour of samples"
