"""The coach shares control, and the dashboard's details (issue 20, items 7 and 11), in Chromium.

Item 7: the coach's "Share control" shows its coach token and copies it to the clipboard; a
second browser pastes it into "Take control" and becomes a coach; a watcher has no such button.

Item 11, each checked at 1280 and 1920 px wide (screenshots in artifacts/screenshots/):
a robot whose id is its model is named once ("planar3", not "planar3 · planar3" or
"planar3 (planar3)"); a 64-character robot id stays inside the Live robots card; "End session"
keeps one line (also at 1440 px); a toast does not cover the webcam panel's buttons; the
wrong-token message says "wrong coach token" once; the start form offers a robot without a
session.

Stack: router, service, API, a planar3 sim with the id ``planar3`` and one with a 64-character
id. Each test opens its own browser context (fresh storage).
"""

from __future__ import annotations

import json

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import ConsoleLog
from tests.support.stack import Stack, create_session

RID = "planar3"
LONG = "a-robot-with-a-very-long-name-that-must-wrap-inside-its-card-0123"[:64]
WIDTHS = [1280, 1920]


@pytest.fixture(autouse=True)
def patient_expect():
    """A loaded machine (the browser tests share it) is slow, not wrong: expect() waits up to
    30 s here, then the default again for other modules."""
    expect.set_options(timeout=30_000)
    yield
    expect.set_options(timeout=5_000)


@pytest.fixture(scope="module")
def stack(tmp_path_factory, dashboard_dist):
    with Stack(tmp_path_factory.mktemp("share-stack")) as s:
        s.start_sim("planar3", RID)
        s.start_sim("planar3", LONG)
        yield s


@pytest.fixture(scope="module")
def session(stack):
    """(session_id, coach_token) of a session on the robot ``planar3`` (none on LONG)."""
    return create_session(stack, RID)


@pytest.fixture
def open_page(browser, stack):
    """``open_page(sid=None, tokens=None, width=1440, held_clock=False) -> page``: a fresh browser
    showing sid; ``held_clock``: the page's clock is Playwright's (``page.clock``), running until
    the test holds it."""
    contexts = []

    def open_(sid: str | None = None, tokens: dict | None = None, width: int = 1440, held_clock: bool = False):
        ctx = browser.new_context(viewport={"width": width, "height": 1000})
        ctx.grant_permissions(["clipboard-read", "clipboard-write"], origin=stack.api_url)
        contexts.append(ctx)
        init = ""
        if sid:
            init += f"sessionStorage.setItem('dmpCoach.view', JSON.stringify({json.dumps({'sessionId': sid})}));"
        if tokens:
            init += (
                f"if (!localStorage.getItem('seeded')) {{ localStorage.setItem('seeded', '1');"
                f" localStorage.setItem('dmpCoach.tokens', JSON.stringify({json.dumps(tokens)})); }}"
            )
        if init:
            ctx.add_init_script(init)
        page = ctx.new_page()
        page.console_log = ConsoleLog(page)
        page.set_default_timeout(120_000)  # generous: a loaded machine is slow, not wrong
        if held_clock:
            page.clock.install()
        page.goto(f"{stack.api_url}/", wait_until="domcontentloaded", timeout=180_000)
        expect(page.get_by_test_id(f"robot-{LONG}")).to_be_visible()
        if sid:
            page.wait_for_function(f"window.dmpCoach.state.session?.session_id === {json.dumps(sid)}")
        return page

    yield open_
    for ctx in contexts:
        ctx.close()


def box(locator) -> dict:
    """The bounding box of a visible element (an element that is not shown has none)."""
    expect(locator).to_be_visible()
    b = locator.bounding_box()
    assert b is not None, locator
    return b


def inside(inner: dict, outer: dict, slack: float = 1.0) -> bool:
    return (
        inner["x"] >= outer["x"] - slack
        and inner["y"] >= outer["y"] - slack
        and inner["x"] + inner["width"] <= outer["x"] + outer["width"] + slack
        and inner["y"] + inner["height"] <= outer["y"] + outer["height"] + slack
    )


def overlap(a: dict, b: dict) -> bool:
    return not (
        a["x"] + a["width"] <= b["x"]
        or b["x"] + b["width"] <= a["x"]
        or a["y"] + a["height"] <= b["y"]
        or b["y"] + b["height"] <= a["y"]
    )


def test_share_control_shows_and_copies_the_token_and_another_browser_takes_control(open_page, session):
    sid, token = session
    coach = open_page(sid, tokens={sid: token})
    expect(coach.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    expect(coach.get_by_test_id("share-panel")).to_be_hidden()
    coach.get_by_test_id("btn-share").click()
    expect(coach.get_by_test_id("share-panel")).to_be_visible()
    expect(coach.get_by_test_id("share-token")).to_have_value(token)
    coach.get_by_test_id("share-copy").click()
    expect(coach.get_by_test_id("share-msg")).to_contain_text("Copied")
    assert coach.evaluate("navigator.clipboard.readText()") == token

    # A watcher has nothing to share; with the pasted token it becomes a coach.
    other = open_page(sid)
    expect(other.get_by_test_id("role")).to_have_attribute("data-role", "watcher")
    expect(other.get_by_test_id("btn-share")).to_be_hidden()
    other.get_by_test_id("claim-token").fill(token)
    other.get_by_test_id("btn-claim").click()
    expect(other.get_by_test_id("role")).to_have_attribute("data-role", "coach")
    expect(other.get_by_test_id("btn-share")).to_be_visible()
    assert coach.console_log.errors() == [] and other.console_log.errors() == []


# Issue #20 item 11: at 1280 px a box was None (the robot list re-rendered at every poll and
# detached the element measured; it now re-renders on change only).
@pytest.mark.parametrize("width", WIDTHS)
def test_dashboard_details_at_width(open_page, session, screenshot, width):
    sid, token = session
    page = open_page(sid, tokens={sid: token}, width=width, held_clock=True)
    # A robot whose id is its model is named once: title, robot list, form choice.
    expect(page.locator("#session-title")).to_have_text(RID)
    expect(page.get_by_test_id(f"robot-{RID}")).not_to_contain_text(f"{RID} · {RID}")
    options = page.locator("#f-robot option").all_text_contents()
    assert RID in options and f"{RID} ({RID})" not in options, options

    # The long id stays inside the Live robots card.
    card = box(page.locator("#robots-card"))
    item = box(page.get_by_test_id(f"robot-{LONG}"))
    assert inside(item, card), (item, card)
    name = box(page.get_by_test_id(f"robot-{LONG}").locator("b"))
    assert inside(name, card), (name, card)

    # "End session" keeps one line: as tall as "Start".
    end = box(page.get_by_test_id("btn-delete"))
    start = box(page.get_by_test_id("btn-start"))
    assert abs(end["height"] - start["height"]) < 2, (end, start)

    # The start form offers the robot without a session.
    expect(page.get_by_test_id("f-robot")).to_have_value(LONG)
    screenshot(page, f"details-{width}")

    # A toast does not cover the webcam panel's buttons.
    # any action's toast: here a refused recording time, which says what is accepted. The page's
    # clock is held while the toast is measured: it hides after 6 s, and a loaded machine has
    # taken longer between the click and the measurement.
    page.clock.pause_at(page.evaluate("Date.now()") + 1)
    page.get_by_test_id("demo-duration").fill("1")
    page.get_by_test_id("demo-record").click()
    page.get_by_test_id("webcam-start").scroll_into_view_if_needed()
    toast = page.get_by_test_id("toast")
    expect(toast).to_have_class("show error")
    toast_box = box(toast)
    for testid in ("webcam-start", "webcam-calibrate"):
        b = box(page.get_by_test_id(testid))
        assert not overlap(toast_box, b), (testid, toast_box, b)
    screenshot(page, f"details-toast-{width}")
    page.clock.resume()


def test_end_session_keeps_one_line_at_1440(open_page, session):
    sid, token = session
    page = open_page(sid, tokens={sid: token}, width=1440)
    end = page.get_by_test_id("btn-delete").bounding_box()
    start = page.get_by_test_id("btn-start").bounding_box()
    assert abs(end["height"] - start["height"]) < 2, (end, start)


def test_the_wrong_token_message_says_it_once(open_page, session):
    sid, _ = session
    page = open_page(sid)
    page.get_by_test_id("claim-token").fill("not-the-coach-token-0123456789abcdef")
    page.get_by_test_id("btn-claim").click()
    toast = page.get_by_test_id("toast")
    expect(toast).to_contain_text("Take control refused")
    text = toast.text_content()
    assert text.count("wrong coach token") == 1 and text.count("(HTTP 403)") == 1, text
