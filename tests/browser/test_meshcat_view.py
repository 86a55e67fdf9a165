"""The 3-D view: the session's Meshcat viewer embedded in the dashboard, on the humanoid arm.

Its own stack with Meshcat on (on a free port) and a simulated ``talos_left_arm``: the page
embeds the session's ``meshcat_url`` and the viewer answers inside the iframe; the coaching
view picks the plane of the arm's demonstration (its circle is in the y-z plane).
"""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import VIEWPORT, ConsoleLog
from tests.support.stack import START_TIMEOUT_S, Stack, free_port, get_json, wait_until

RID = "t1"
#: In Meshcat's page: the arm's link meshes and the service's paths (lines) are in the scene.
SCENE_DRAWN = """() => {
    if (!window.viewer) return false;
    let lines = 0, meshes = 0;
    window.viewer.scene.traverse((o) => { if (o.isLine) lines++; else if (o.isMesh) meshes++; });
    return lines >= 2 && meshes >= 7;
}"""


@pytest.fixture(scope="module")
def talos_stack(tmp_path_factory, dashboard_dist):
    with Stack(tmp_path_factory.mktemp("meshcat-stack"), service=False, meshcat=True) as s:
        s.start_service(extra_args=["--meshcat-host", "127.0.0.1", "--meshcat-port", str(free_port())])
        s.start_sim("talos_left_arm", RID)
        wait_until(
            lambda: any(r["robot_id"] == RID and r.get("model") for r in get_json(f"{s.api_url}/api/robots")),
            START_TIMEOUT_S,
            0.2,
            message="the API to list the arm",
        )
        yield s


def test_the_sessions_meshcat_viewer_is_embedded(browser, talos_stack, screenshot):
    ctx = browser.new_context(viewport=VIEWPORT)
    try:
        page = ctx.new_page()
        log = ConsoleLog(page)
        page.set_default_timeout(30_000)
        page.goto(f"{talos_stack.api_url}/")
        expect(page.locator(f'#robot-list [data-robot="{RID}"]')).to_be_visible()
        # The humanoid's paper defaults (Sec. IV).
        expect(page.locator("#f-gamma")).to_have_value("10")
        expect(page.locator("#f-rm")).to_have_value("0.15")
        page.get_by_test_id("start-session").click()
        expect(page.get_by_test_id("role")).to_have_attribute("data-role", "coach", timeout=60_000)
        sid = page.evaluate("window.dmpCoach.state.sid")
        url = wait_until(
            lambda: get_json(f"{talos_stack.api_url}/api/sessions/{sid}")["meshcat_url"],
            30,
            0.5,
            message="the session's meshcat_url",
        )
        frame = page.get_by_test_id("meshcat")
        expect(frame).to_be_visible()
        expect(frame).to_have_attribute("src", url)
        # The viewer itself answers inside the iframe (Meshcat's page and its scene canvas).
        inner = page.frame_locator('[data-testid="meshcat"]')
        expect(inner.locator("canvas").first).to_be_attached(timeout=30_000)
        # A 7-joint arm: seven joint series; the coaching view shows the y-z plane.
        page.wait_for_function(
            "window.dmpCoach.charts.joints.data.length === 8 && window.dmpCoach.charts.joints.data[0].length > 50",
            timeout=30_000,
        )
        expect(page.get_by_test_id("plane-yz")).to_have_class("active", timeout=10_000)
        page.wait_for_function("window.dmpCoach.pathView.current.length > 10")
        # Meshcat has the robot and the paths in its scene (three.js objects in the viewer's page).
        viewer = frame.element_handle().content_frame()
        viewer.wait_for_function(SCENE_DRAWN, timeout=60_000)
        screenshot(page, "13-meshcat-talos")
        assert [e for e in log.errors() if "meshcat" not in e.lower()] == []
    finally:
        ctx.close()
