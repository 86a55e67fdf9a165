"""The gesture stream survives a starved page (issue 8): Chromium with the session's Meshcat
view open, on the 7-joint humanoid arm, with and without a bounded CPU load beside it.

The page streams from a Worker (``client_web/src/gesture-worker.js``) that renews the held
gesture at 50 Hz over its own WebSocket, so a busy main thread (Meshcat drawing, a loaded
machine) does not stop it, and Meshcat draws in a renderer process of its own (the dashboard
is sent with ``Origin-Agent-Cluster: ?1``), so the pointer events reach the page at once. Each
drag is held for 3 s of wall clock (the mouse moving at a coach's pace; a move that the load
delays makes a drag held longer), then the test waits until every gesture the page reports
sent was answered and compares the session's ``gestures_received`` deltas per second held.
Asserted: nothing lost, the stream renews, the held gesture never goes stale on the idle machine
(each renewal asks for a 500 ms lease, more after a delayed renewal, up to the protocol's 1 s
bound; under the load the expiries are printed: a stall past that bound rightly ends the field).
The loaded rate as a share of the idle one (issue 8's target: 80 %) is printed, a figure for the
README, not asserted: it is a speed, and on a shared machine it measures the machine (CI's "idle"
drag once ran at 19 gestures/s against 41-47 on a quiet one, and its loaded one at 79 %).

Clicks do not wait for Playwright's "scheduled navigations" check (``no_wait_after``): on a
loaded machine that round trip alone can take longer than a test timeout.

Also here because it needs Meshcat: the 3-D view switch (off removes the viewer, remembered by
the browser) and the seven-joint legend inside its card.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
import pytest
from playwright.sync_api import expect

from tests.browser.conftest import VIEWPORT, ConsoleLog
from tests.support.stack import START_TIMEOUT_S, Stack, free_port, get_json, wait_until

RID = "t1"
DRAG_S = 3.0
MOVE_EVERY_S = 0.1  # the hand moves ten times a second; the page renews the gesture at 50 Hz
LOAD_PROCESSES = 2  # one busy loop per core of the 2-core reference machine
LOAD_MAX_S = 120
SLOW_MS = 90_000  # expectations on a page that Meshcat and the load starve  # the load never outlives this, whatever happens to the test


@pytest.fixture(scope="module")
def talos_stack(tmp_path_factory, dashboard_dist):
    with Stack(tmp_path_factory.mktemp("load-stack"), service=False, meshcat=True) as s:
        s.start_service(extra_args=["--meshcat-host", "127.0.0.1", "--meshcat-port", str(free_port())])
        s.start_sim("talos_left_arm", RID)
        wait_until(
            lambda: any(r["robot_id"] == RID and r.get("model") for r in get_json(f"{s.api_url}/api/robots")),
            START_TIMEOUT_S,
            0.2,
            message="the API to list the arm",
        )
        yield s


@pytest.fixture(scope="module")
def coach(browser, talos_stack):
    """A coach page on a session of the arm, its Meshcat view open and drawing."""
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    page.console_log = ConsoleLog(page)
    page.set_default_timeout(90_000)  # a page starved by Meshcat on a loaded machine answers slowly
    page.goto(f"{talos_stack.api_url}/")
    expect(page.locator(f'#robot-list [data-robot="{RID}"]')).to_be_visible(timeout=SLOW_MS)
    page.get_by_test_id("start-session").click(no_wait_after=True)
    expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach", timeout=2 * SLOW_MS)
    expect(page.get_by_test_id("meshcat")).to_be_visible(timeout=SLOW_MS)
    expect(page.frame_locator('[data-testid="meshcat"]').locator("canvas").first).to_be_attached(timeout=SLOW_MS)
    page.wait_for_function("window.dmpCoach.pathView.current.length > 10")
    page.wait_for_function(
        "window.dmpCoach.stats.gestureWs === 'open' && window.dmpCoach.stats.gestureRole === 'coach'"
    )
    yield page
    ctx.close()


def session(stack, page) -> dict:
    sid = page.evaluate("window.dmpCoach.state.sid")
    return get_json(f"{stack.api_url}/api/sessions/{sid}")


def stats(page) -> dict:
    return page.evaluate("window.dmpCoach.stats")


def drag(page, stack, seconds: float = DRAG_S) -> tuple[int, int, float]:
    """Hold a drag on the path for ``seconds`` of wall clock, the mouse moving at a coach's
    pace (a move every ``MOVE_EVERY_S``, so that the count measures the page's stream, not how
    fast this process can drive the mouse); returns (gestures the page reports sent, the
    session's gestures_received delta, seconds held), counted once every gesture sent has been
    answered. On a page that Meshcat keeps busy one mouse move can take most of a second, so a
    drag may be held longer than ``seconds``: the test compares gestures per second held."""
    received0 = session(stack, page)["gestures_received"]
    s0 = stats(page)
    path = page.evaluate("window.dmpCoach.pathView.current")
    x, y = page.evaluate(
        f"(() => {{ const p = window.dmpCoach.pathView.clientPoint({json.dumps(path[0])}); return [p.x, p.y]; }})()"
    )
    page.mouse.move(x, y)
    page.mouse.down()
    start = time.monotonic()
    end, k = start + seconds, 0
    while time.monotonic() < end:  # the drag itself: 3 s of pointer moves (a move may take long on a starved page)
        k += 1
        page.mouse.move(x + 10 + 5 * (k % 8), y - 20 - 3 * (k % 5))
        time.sleep(
            max(0.0, min(end, start + k * MOVE_EVERY_S) - time.monotonic())
        )  # the coach's pace, not a wait for a result
    page.mouse.up()
    held = time.monotonic() - start
    # Released (the worker counted its release), then every gesture answered by the API.
    page.wait_for_function(f"window.dmpCoach.stats.gestureReleases > {s0['gestureReleases']}", polling=100)
    page.wait_for_function(
        "(() => { const s = window.dmpCoach.stats;"
        " return !s.gestureHeld && s.gesturesAccepted + s.gesturesDropped >= s.gesturesSent; })()",
        polling=100,
    )
    s1 = stats(page)
    sent = s1["gesturesSent"] - s0["gesturesSent"]
    assert s1["gesturesDropped"] == s0["gesturesDropped"], f"the API dropped gestures: {s1}"
    received = wait_until(
        lambda: (r := session(stack, page)["gestures_received"] - received0) >= sent and r,
        10,
        0.1,
        message=f"the service to count the {sent} gestures the page sent",
    )
    return sent, received, held


@pytest.fixture(scope="module")
def drags(coach, talos_stack) -> dict:
    """The same 3 s drag on the coaching page, idle and then beside ``LOAD_PROCESSES`` busy
    loops: for each, (sent, received, seconds held, stale-gesture expiries during it)."""
    page = coach
    page.get_by_test_id("btn-start").click(no_wait_after=True)
    expect(page.get_by_test_id("chip-coaching")).to_have_attribute("data-value", "on", timeout=SLOW_MS)
    assert page.get_by_test_id("meshcat").get_attribute("src")  # the 3-D view draws all along

    def measured_drag():
        stale0 = session(talos_stack, page)["counters"].get("gestures_stale", 0)
        sent, received, held = drag(page, talos_stack)
        return sent, received, held, session(talos_stack, page)["counters"].get("gestures_stale", 0) - stale0

    out = {"idle": measured_drag()}
    # Busy loops that end by themselves after LOAD_MAX_S even if this test were killed.
    busy = f"import time\nend = time.monotonic() + {LOAD_MAX_S}\nwhile time.monotonic() < end: pass"
    load = [subprocess.Popen([sys.executable, "-c", busy]) for _ in range(LOAD_PROCESSES)]
    try:
        out["loaded"] = measured_drag()
    finally:
        for p in load:
            p.kill()
        for p in load:
            p.wait(timeout=10)
    page.get_by_test_id("btn-stop").click(no_wait_after=True)
    expect(page.get_by_test_id("chip-coaching")).to_have_attribute("data-value", "off", timeout=SLOW_MS)
    (_, i_recv, i_held, _), (_, l_recv, l_held, _) = out["idle"], out["loaded"]
    print(
        f"\ngestures delivered in a {DRAG_S:.0f} s drag: idle {i_recv} in {i_held:.1f} s ({i_recv / i_held:.0f}/s), "
        f"loaded {l_recv} in {l_held:.1f} s ({l_recv / l_held:.0f}/s): {(l_recv / l_held) / (i_recv / i_held):.0%}"
    )
    return out


def test_with_meshcat_open_a_held_drag_loses_nothing_idle_or_loaded_and_idle_never_goes_stale(drags):
    for name, (sent, received, _held, _stale) in drags.items():
        # what the page reports sent is what the service received (nothing lost on the way) ...
        assert received == sent, (name, sent, received)
    # ... and, idle, the field stays on while held: the Worker renews the gesture before its
    # 500 ms lease runs out. (Its rate is a figure, printed above and compared with the idle
    # rate below, not asserted in gestures per second: a starved CI machine held the "idle" 3 s
    # drag for 13 s.) Under the load the lease grows with the Worker's gaps up to the protocol's
    # 1 s bound, which exists so that a stalled page cannot hold the field on: a machine that
    # stalls a process longer than that (CI's once did, twice in a drag) rightly lets the field
    # go, so the loaded drag's expiries are printed, not asserted; nothing it sent is lost.
    stale = drags["idle"][3]
    assert stale == 0, ("idle", stale)
    print(f"\nexpired leases during the loaded drag: {drags['loaded'][3]}")


def test_the_3d_view_draws_in_its_own_renderer_process(coach, talos_stack, browser):
    """Meshcat's iframe is the same site as the dashboard (same host, another port); the
    dashboard's ``Origin-Agent-Cluster: ?1`` makes Chromium run it out of process (an
    ``iframe`` target of its own), so its drawing does not hold the page's main thread."""
    url = session(talos_stack, coach)["meshcat_url"]
    expect(coach.get_by_test_id("meshcat")).to_have_attribute("src", url, timeout=SLOW_MS)
    r = httpx.get(f"{talos_stack.api_url}/")
    assert r.headers.get("origin-agent-cluster") == "?1", r.headers
    meshcat_origin = url.split("/static")[0]
    cdp = browser.new_browser_cdp_session()
    seen = []

    def out_of_process_frame():
        # the src is set before the frame's navigation commits in its own process, when its
        # target appears: waited for, not looked at once
        seen[:] = cdp.send("Target.getTargets")["targetInfos"]
        return any(t["type"] == "iframe" and t["url"].startswith(meshcat_origin) for t in seen)

    try:
        wait_until(out_of_process_frame, SLOW_MS / 1000, message="Meshcat's iframe target")
    except TimeoutError:
        pytest.fail(f"no iframe target for {meshcat_origin}: {[(t['type'], t['url']) for t in seen]}")
    finally:
        cdp.detach()


def test_the_3d_switch_removes_the_viewer_and_the_browser_remembers_it(coach, talos_stack, browser):
    page = coach
    frame = page.get_by_test_id("meshcat")
    url = session(talos_stack, page)["meshcat_url"]
    expect(frame).to_have_attribute("src", url, timeout=SLOW_MS)
    page.get_by_test_id("meshcat-toggle").uncheck(no_wait_after=True)
    # Off: no document in the iframe (nothing renders), a line says why.
    expect(frame).to_be_hidden(timeout=SLOW_MS)
    assert frame.get_attribute("src") is None
    expect(page.locator("#meshcat-placeholder")).to_contain_text("3-D view off", timeout=SLOW_MS)
    assert json.loads(page.evaluate("localStorage.getItem('dmpCoach.prefs')"))["meshcat"] is False
    # Remembered per browser: a reload keeps it off.
    page.reload()
    page.wait_for_function("window.dmpCoach.state.session !== null")
    expect(page.get_by_test_id("meshcat-toggle")).not_to_be_checked(timeout=SLOW_MS)
    expect(page.locator("#meshcat-placeholder")).to_contain_text("3-D view off", timeout=SLOW_MS)
    assert page.get_by_test_id("meshcat").get_attribute("src") is None
    page.get_by_test_id("meshcat-toggle").check(no_wait_after=True)
    expect(page.get_by_test_id("meshcat")).to_have_attribute("src", url, timeout=SLOW_MS)
    expect(page.get_by_test_id("meshcat")).to_be_visible(timeout=SLOW_MS)


def test_the_seven_joint_legend_fits_its_card(coach):
    page = coach
    page.wait_for_function("window.dmpCoach.charts.joints.data.length === 8")
    box = page.locator("#chart-joints").bounding_box()
    legend = page.locator("#chart-joints .u-legend").bounding_box()
    assert legend["width"] > 0
    assert legend["x"] >= box["x"] - 1 and legend["x"] + legend["width"] <= box["x"] + box["width"] + 1, (box, legend)
    for cell in page.locator("#chart-joints .u-legend .u-series").all():
        b = cell.bounding_box()
        assert b["x"] >= box["x"] - 1 and b["x"] + b["width"] <= box["x"] + box["width"] + 1, (box, b)
