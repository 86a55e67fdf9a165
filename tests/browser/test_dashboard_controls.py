"""The dashboard's smaller controls (issue 8), in real Chromium on a real stack: keyboard
shortcuts and their help, redo (and "Coached" after an undo offers it), the version chip after
a step, the "from behaviour" chip after undoing a load, importing an exported behaviour, the
typed gesture (o and d in inputs, Apply / Release), o following the pointer while held, the
pattern chip and the original path before any coaching (a closed loop), the recording link.

One coach page on a session of ``r1`` for the module; each test starts from whatever state the
others left (it reads the counts it compares against first), so they run alone or in any order.
"""

from __future__ import annotations

import json
import math

import httpx
import pytest
from playwright.sync_api import expect

from tests.browser.conftest import VIEWPORT, ConsoleLog
from tests.support.stack import auth, create_session, get_json, wait_until

RID = "r1"
FRESH = "r2"  # a second planar arm for a session nobody coached


@pytest.fixture(scope="module")
def coach(browser, stack):
    ctx = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    page = ctx.new_page()
    page.console_log = ConsoleLog(page)
    page.set_default_timeout(15_000)
    page.goto(f"{stack.api_url}/")
    expect(page.locator(f'#robot-list [data-robot="{RID}"]')).to_be_visible()
    page.locator("#f-robot").select_option(RID)
    page.get_by_test_id("start-session").click()
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach", timeout=60_000)
    page.wait_for_function("window.dmpCoach.pathView.current.length > 10")
    page.wait_for_function(
        "window.dmpCoach.stats.gestureWs === 'open' && window.dmpCoach.stats.gestureRole === 'coach'"
    )
    yield page
    ctx.close()


def sid_of(page) -> str:
    return page.evaluate("window.dmpCoach.state.sid")


def session(stack, page) -> dict:
    return get_json(f"{stack.api_url}/api/sessions/{sid_of(page)}")


def token_of(page) -> str:
    return json.loads(page.evaluate("localStorage.getItem('dmpCoach.tokens')"))[sid_of(page)]


def telemetry(page) -> dict:
    return page.evaluate("window.dmpCoach.state.telemetry") or {}


def feedback_count(page) -> int:
    return page.evaluate("window.dmpCoach.stats.feedback")


def expect_new_line(page, since: int, kind: str, text: str) -> None:
    """An Activity line written after line ``since`` has the kind and contains text."""
    page.wait_for_function(
        """([since, kind, text]) => [...document.querySelectorAll('#activity li')].some((li) =>
            Number(li.dataset.seq) > since && li.dataset.kind === kind && li.textContent.includes(text))""",
        arg=[since, kind, text],
    )


def press(page, key: str, kind: str, text: str) -> None:
    page.locator("body").focus()
    since = feedback_count(page)
    page.keyboard.press(key)
    expect_new_line(page, since, kind, text)


def chip(page, name: str):
    return page.get_by_test_id(f"chip-{name}")


def ensure_a_step(page, stack) -> dict:
    """At least one finished coaching step to undo (start, stop with the keys)."""
    s = session(stack, page)
    if s["coaching"] != "off":
        press(page, "s", "ok", "Coaching stopped")
    if session(stack, page)["steps"] == 0:
        press(page, " ", "ok", "Coaching on")
        press(page, "s", "ok", "Coaching stopped")
    s = session(stack, page)
    assert s["steps"] >= 1, s
    return s


# ----------------------------------------------------------------------------- tests


def test_before_any_coaching_the_chip_says_original_and_the_original_path_is_a_visible_loop(browser, stack):
    stack.start_sim("planar3", FRESH)
    sid, token = create_session(stack, FRESH)
    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        ctx.add_init_script(
            f"sessionStorage.setItem('dmpCoach.view', JSON.stringify({json.dumps({'sessionId': sid})}));"
            f"localStorage.setItem('dmpCoach.tokens', JSON.stringify({json.dumps({sid: token})}));"
        )
        page = ctx.new_page()
        page.goto(f"{stack.api_url}/")
        page.wait_for_function("window.dmpCoach.pathView.original.length > 10")
        expect(chip(page, "pattern")).to_have_text("pattern: original (not coached yet)")
        expect(page.get_by_test_id("btn-original")).to_have_class("active")
        # Both paths are drawn as closed loops (one period), the original on top: visible where
        # the current one still equals it.
        shapes = page.evaluate("""[...document.querySelectorAll('svg.pathview .path')].map((p) =>
            ({tag: p.tagName, cls: p.getAttribute('class'), n: p.points.numberOfItems}))""")
        assert [(s["tag"], s["cls"]) for s in shapes] == [("polygon", "path current"), ("polygon", "path original")]
        assert all(s["n"] > 10 for s in shapes), shapes
        expect(page.locator("svg.pathview .path.original")).to_be_visible()
    finally:
        ctx.close()
        httpx.delete(f"{stack.api_url}/api/sessions/{sid}", headers=auth(token), timeout=20)
        stack.kill_sim(FRESH)


def test_keyboard_shortcuts_drive_the_session_and_the_version_chip_follows(coach, stack):
    page = coach
    s0 = session(stack, page)
    if s0["coaching"] != "off":
        press(page, "s", "ok", "Coaching stopped")
        s0 = session(stack, page)
    press(page, " ", "ok", "Coaching on")
    expect(chip(page, "coaching")).to_have_attribute("data-value", "on")
    press(page, " ", "ok", "Coaching paused")
    expect(chip(page, "coaching")).to_have_attribute("data-value", "paused")
    press(page, "s", "ok", "Coaching stopped")
    s1 = session(stack, page)
    assert s1["steps"] == s0["steps"] + 1 and s1["behaviour_version"] > s0["behaviour_version"], (s0, s1)
    expect(chip(page, "version")).to_have_attribute("data-value", str(s1["behaviour_version"]))
    press(page, "u", "ok", "undone")
    s2 = session(stack, page)
    assert s2["steps"] == s0["steps"] and s2["behaviour_version"] > s1["behaviour_version"], (s1, s2)
    expect(chip(page, "version")).to_have_attribute("data-value", str(s2["behaviour_version"]))
    press(page, "r", "ok", "redone")
    assert session(stack, page)["steps"] == s1["steps"]
    press(page, "o", "ok", "original pattern")
    expect(chip(page, "pattern")).to_have_attribute("data-value", "original")
    press(page, "c", "ok", "coached pattern")
    expect(chip(page, "pattern")).to_have_attribute("data-value", "coached")
    # The help overlay lists them; Esc closes it.
    page.keyboard.press("?")
    expect(page.get_by_test_id("help")).to_be_visible()
    for key in ("Space", "Esc", "U", "R"):
        expect(page.locator("#help-keys")).to_contain_text(key)
    page.keyboard.press("Escape")
    expect(page.get_by_test_id("help")).to_be_hidden()


def test_coached_after_an_undo_offers_redo_and_redo_brings_the_step_back(coach, stack):
    page = coach
    s1 = ensure_a_step(page, stack)
    url = f"{stack.api_url}/api/sessions/{s1['session_id']}/weights"
    w1 = get_json(url)
    since = feedback_count(page)
    page.get_by_test_id("btn-undo").click()
    expect_new_line(page, since, "ok", "undone")
    assert session(stack, page)["steps"] == s1["steps"] - 1
    since = feedback_count(page)
    page.get_by_test_id("btn-coached").click()
    expect_new_line(page, since, "warn", "Redo (R) brings it back")
    expect(page.get_by_test_id("btn-redo")).to_be_enabled()
    since = feedback_count(page)
    page.get_by_test_id("btn-redo").click()
    expect_new_line(page, since, "ok", "redone")
    s2 = session(stack, page)
    assert s2["steps"] == s1["steps"]
    assert get_json(url) == w1, "redo did not bring back the undone step's weights"


def test_each_undo_writes_its_own_activity_line_even_right_after_an_equal_one(coach, stack):
    page = coach
    if session(stack, page)["coaching"] != "off":
        press(page, "s", "ok", "Coaching stopped")
    while session(stack, page)["steps"] < 2:
        press(page, " ", "ok", "Coaching on")
        press(page, "s", "ok", "Coaching stopped")
    steps = session(stack, page)["steps"]
    since = feedback_count(page)
    undo = page.get_by_test_id("btn-undo")
    undo.click()
    expect_new_line(page, since, "ok", "undone")
    undo.click()  # within 2 s of the first: the same text, a second line all the same
    page.wait_for_function(
        """(since) => [...document.querySelectorAll('#activity li')].filter((li) =>
            Number(li.dataset.seq) > since && li.dataset.kind === 'ok' && li.textContent.includes('undone')).length === 2""",
        arg=since,
    )
    assert session(stack, page)["steps"] == steps - 2


def test_the_from_behaviour_chip_goes_when_the_load_is_undone(coach, stack):
    page = coach
    sid, token = sid_of(page), token_of(page)
    r = httpx.post(
        f"{stack.api_url}/api/sessions/{sid}/behaviours", json={"name": "for the chip"}, headers=auth(token), timeout=20
    )
    assert r.status_code == 201, r.text
    bid = r.json()["id"]
    before = session(stack, page)["behaviour_id"]
    item = page.locator(f'#behaviour-list li[data-bid="{bid}"]')
    since = feedback_count(page)
    item.get_by_role("button", name="Load").click()
    expect_new_line(page, since, "ok", "Loaded")
    expect(chip(page, "behaviour")).to_contain_text("for the chip")
    since = feedback_count(page)
    page.get_by_test_id("btn-undo").click()
    expect_new_line(page, since, "ok", "undone")
    assert session(stack, page)["behaviour_id"] == before
    if before is None:
        expect(chip(page, "behaviour")).to_have_count(0)
    else:
        expect(chip(page, "behaviour")).not_to_contain_text("for the chip")


def test_an_exported_behaviour_imports_from_a_file(coach, stack, tmp_path):
    page = coach
    sid, token = sid_of(page), token_of(page)
    r = httpx.post(
        f"{stack.api_url}/api/sessions/{sid}/behaviours", json={"name": "to import"}, headers=auth(token), timeout=20
    )
    assert r.status_code == 201, r.text
    exported = get_json(f"{stack.api_url}/api/behaviours/{r.json()['id']}/export")
    ids = {b["id"] for b in get_json(f"{stack.api_url}/api/behaviours")}
    path = tmp_path / "behaviour.json"
    path.write_text(json.dumps(exported))
    since = feedback_count(page)
    page.get_by_test_id("import-file").set_input_files(str(path))
    expect_new_line(page, since, "ok", "Imported")
    new = [b for b in get_json(f"{stack.api_url}/api/behaviours") if b["id"] not in ids]
    assert len(new) == 1, new
    expect(page.locator(f'#behaviour-list li[data-bid="{new[0]["id"]}"]')).to_be_visible()
    # A file that is not JSON is refused with the reason, and nothing is saved.
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    since = feedback_count(page)
    page.get_by_test_id("import-file").set_input_files(str(bad))
    expect_new_line(page, since, "error", "Import refused: bad.json is not JSON")
    assert len(get_json(f"{stack.api_url}/api/behaviours")) == len(ids) + 1


def test_a_typed_gesture_is_applied_until_release(coach, stack):
    page = coach
    o, d = (1.8, -0.6), (0.0, 2.0)
    page.get_by_test_id("o-x").fill(str(o[0]))
    page.get_by_test_id("o-y").fill(str(o[1]))
    page.get_by_test_id("d-x").fill(str(d[0]))
    page.get_by_test_id("d-y").fill(str(d[1]))
    sent = page.evaluate("window.dmpCoach.stats.gesturesSent")
    page.get_by_test_id("typed-apply").click()
    wait_until(lambda: telemetry(page).get("gesture_active"), 5, message="the typed gesture at the service")
    tel = telemetry(page)
    assert tel["gesture_o"][:2] == pytest.approx(o, abs=1e-6)
    assert tel["gesture_d"][:2] == pytest.approx((0.0, 1.0), abs=1e-6)  # normalised
    # Renewed (a gesture lasts 200 ms): many messages, the field still on.
    page.wait_for_function(f"window.dmpCoach.stats.gesturesSent > {sent + 30}")
    assert telemetry(page)["gesture_active"]
    page.get_by_test_id("typed-release").click()
    wait_until(lambda: not telemetry(page).get("gesture_active"), 5, message="the release")
    # Bad input is refused with the reason; nothing is sent.
    page.get_by_test_id("d-y").fill("0")
    since = feedback_count(page)
    sent = page.evaluate("window.dmpCoach.stats.gesturesSent")
    page.get_by_test_id("typed-apply").click()
    expect_new_line(page, since, "error", "d must not be zero")
    assert page.evaluate("window.dmpCoach.stats.gesturesSent") == sent


def test_o_follows_the_pointer_while_held_and_d_is_the_drag_direction(coach, stack):
    page = coach
    page.get_by_test_id("mode-push").click()
    a = page.evaluate("window.dmpCoach.pathView.clientPoint([1.4, -0.8, 0])")
    b = page.evaluate("window.dmpCoach.pathView.clientPoint([1.8, -0.4, 0])")
    page.mouse.move(a["x"], a["y"])
    page.mouse.down()
    page.mouse.move(b["x"], b["y"], steps=6)
    wait_until(
        lambda: (
            telemetry(page).get("gesture_active")
            and telemetry(page)["gesture_o"][:2] == pytest.approx([1.8, -0.4], abs=0.02)
        ),
        5,
        message="o at the pointer",
    )
    d = telemetry(page)["gesture_d"][:2]
    assert d == pytest.approx([math.sqrt(0.5), math.sqrt(0.5)], abs=0.03), d  # from the press, 45 degrees
    page.mouse.up()
    wait_until(lambda: not telemetry(page).get("gesture_active"), 5, message="the release")


def test_the_recording_link_downloads_the_sessions_mcap(coach, stack):
    page = coach
    link = page.get_by_test_id("recording-link")
    expect(link).to_be_visible()
    href = link.get_attribute("href")
    assert href == f"/api/sessions/{sid_of(page)}/recording.mcap"
    r = page.request.get(f"{stack.api_url}{href}")
    assert r.status == 200, r.text()
    assert r.body()[:8] == b"\x89MCAP0\r\n"
