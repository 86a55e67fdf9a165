"""Coach tokens in the dashboard (issue 8): a pasted token is checked with the service
(``GET /api/sessions/{sid}/role``) before the page claims Coach; a wrong one is said so and
never stored (nothing survives a reload); "Take control" stays reachable; a watcher's controls
are disabled with the reason shown, and its drags do not pretend to stream.

Each test opens its own browser context (fresh storage) on one session of a real stack.
"""

from __future__ import annotations

import json

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import VIEWPORT, ConsoleLog
from tests.support.stack import create_session, get_json

RID = "r1"
WRONG = "not-the-coach-token-0123456789abcdef"
CONTROLS = [
    "btn-start",
    "btn-pause",
    "btn-stop",
    "btn-undo",
    "btn-redo",
    "btn-original",
    "btn-coached",
    "btn-save",
    "btn-delete",
    "typed-apply",
]


@pytest.fixture(scope="module")
def session(stack):
    """(session_id, coach_token) of a session on r1."""
    return create_session(stack, RID)


@pytest.fixture
def open_page(browser, stack):
    """``open_page(sid, tokens=None) -> page``: a fresh browser (its own storage) showing sid."""
    contexts = []

    def open_(sid: str, tokens: dict | None = None):
        ctx = browser.new_context(viewport=VIEWPORT)
        contexts.append(ctx)
        init = f"sessionStorage.setItem('dmpCoach.view', JSON.stringify({json.dumps({'sessionId': sid})}));"
        if tokens:
            init += (
                f"if (!localStorage.getItem('seeded')) {{ localStorage.setItem('seeded', '1');"
                f" localStorage.setItem('dmpCoach.tokens', JSON.stringify({json.dumps(tokens)})); }}"
            )
        ctx.add_init_script(init)
        page = ctx.new_page()
        page.console_log = ConsoleLog(page)
        page.set_default_timeout(15_000)
        page.goto(f"{stack.api_url}/")
        page.wait_for_function(f"window.dmpCoach.state.session?.session_id === {json.dumps(sid)}")
        return page

    yield open_
    for ctx in contexts:
        ctx.close()


def stored_tokens(page) -> dict:
    return json.loads(page.evaluate("localStorage.getItem('dmpCoach.tokens')") or "{}")


def expect_watcher(page):
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "watcher")
    expect(page.get_by_test_id("claim-form")).to_be_visible()  # "Take control" reachable
    expect(page.get_by_test_id("readonly-reason")).to_be_visible()


def test_a_wrong_token_is_said_so_forgotten_and_take_control_stays_reachable(open_page, stack, session):
    sid, token = session
    page = open_page(sid)
    expect_watcher(page)

    page.get_by_test_id("claim-token").fill(WRONG)
    page.get_by_test_id("btn-claim").click()
    expect(page.get_by_test_id("claim-msg")).to_contain_text("Wrong token")
    expect(page.locator("#activity")).to_contain_text("Take control refused: wrong coach token")
    expect_watcher(page)  # not Coach, and the box for the right token is still there
    assert sid not in stored_tokens(page)
    expect(page.get_by_test_id("claim-token")).to_have_value("")

    # Nothing survives a reload.
    page.reload()
    page.wait_for_function(f"window.dmpCoach.state.session?.session_id === {json.dumps(sid)}")
    expect_watcher(page)
    assert sid not in stored_tokens(page)

    # The right token, checked, makes the page the coach (and is kept).
    page.get_by_test_id("claim-token").fill(token)
    page.get_by_test_id("btn-claim").click()
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    expect(page.get_by_test_id("claim-form")).to_be_hidden()
    expect(page.get_by_test_id("readonly-reason")).to_be_hidden()
    assert stored_tokens(page).get(sid) == token
    expect(page.get_by_test_id("btn-start")).to_be_enabled()
    page.wait_for_function("window.dmpCoach.stats.gestureRole === 'coach'")
    # the refused check is the only failed request (Chromium logs it); nothing else went wrong
    assert [e for e in page.console_log.errors() if "status of 403" not in e] == []


def test_a_stored_token_the_service_refuses_is_forgotten(open_page, stack, session):
    """A token in this browser's storage that the service does not accept (e.g. written by an
    older page) is dropped once the session's socket says "watcher"."""
    sid, _ = session
    page = open_page(sid, tokens={sid: WRONG})
    expect(page.locator("#activity")).to_contain_text("does not accept this browser's coach token: forgotten")
    expect_watcher(page)
    assert sid not in stored_tokens(page)
    page.reload()
    page.wait_for_function(f"window.dmpCoach.state.session?.session_id === {json.dumps(sid)}")
    expect_watcher(page)


def test_a_watchers_controls_are_disabled_with_the_reason_and_drags_do_not_stream(open_page, stack, session):
    sid, _ = session
    before = get_json(f"{stack.api_url}/api/sessions/{sid}")
    page = open_page(sid)
    expect_watcher(page)
    expect(page.get_by_test_id("readonly-reason")).to_contain_text("without its coach token")
    for testid in CONTROLS:
        button = page.get_by_test_id(testid)
        expect(button).to_be_disabled()
        expect(button).to_have_attribute(
            "title", "Read-only: you are watching without this session's coach token (paste it in “Take control”)"
        )
    expect(page.get_by_test_id("save-name")).to_be_disabled()

    # A drag: no gesture is streamed, the status line says why, the session does not move.
    page.wait_for_function("window.dmpCoach.pathView.current.length > 10")
    p = page.evaluate("window.dmpCoach.pathView.clientPoint([1.8, -0.6, 0.0])")
    page.mouse.move(p["x"], p["y"])
    page.mouse.down()
    page.mouse.move(p["x"], p["y"] - 60, steps=10)
    expect(page.get_by_test_id("gesture-status")).to_contain_text("Watching: drags do not coach")
    page.mouse.up()
    stats = page.evaluate("window.dmpCoach.stats")
    assert stats["gesturesSent"] == 0 and stats["gestureHeld"] is False, stats
    assert page.evaluate("window.dmpCoach.pathView.pointer") is None
    # A shortcut says read-only too, and changes nothing.
    n = page.evaluate("window.dmpCoach.stats.feedback")
    page.keyboard.press("s")
    expect(page.locator(f'#activity li[data-seq="{n + 1}"]')).to_contain_text("Read-only")
    after = get_json(f"{stack.api_url}/api/sessions/{sid}")
    assert after["gestures_received"] == before["gestures_received"]
    assert (after["coaching"], after["behaviour_version"], after["steps"]) == (
        before["coaching"],
        before["behaviour_version"],
        before["steps"],
    )
