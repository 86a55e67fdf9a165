"""Coaching with the body (issue 10): the dashboard's webcam panel in real Chromium.

Chromium's fake camera shows a real photograph of a person that scikit-image ships
(``skimage.data.astronaut()``: shoulders, elbows and wrists in view), written as a Y4M file
in the test's tmp dir. MediaPipe Pose (served from the API's own origin, nothing from
elsewhere) must find the pose and the page must stream skeleton gestures that reach the
session (``gestures_received`` grows, telemetry ``active_hand`` is a hand). The latency from
a camera frame to the telemetry of the tick that applied its gesture is printed (a report,
not an assertion). Without a camera, or with the pose model failing to load, the page says so
and pointer coaching still works.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, VIEWPORT, _unavailable
from tests.support.stack import create_session, get_json, wait_until

RID = "r1"
# MediaPipe needs WebGL 2: with the GPU off (software compositing, as the other browser tests)
# WebGL runs on Chromium's software rasteriser SwiftShader, which this flag allows.
CAMERA_ARGS = CHROMIUM_ARGS + [
    "--enable-unsafe-swiftshader",
    "--use-fake-device-for-media-stream",
    "--use-fake-ui-for-media-stream",
]
POSE_TIMEOUT_MS = 300_000  # first frame: wasm compile + model load on a software GPU, loaded machine


def write_y4m(rgb: np.ndarray, path: Path) -> Path:
    """One RGB frame as a Y4M (4:2:0, BT.601 full range as PIL's YCbCr); Chromium loops it."""
    from PIL import Image

    h, w = (rgb.shape[0] // 2) * 2, (rgb.shape[1] // 2) * 2
    ycc = np.asarray(Image.fromarray(np.ascontiguousarray(rgb[:h, :w])).convert("YCbCr"), dtype=np.float64)
    planes = [ycc[..., 0]] + [ycc[..., k].reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3)) for k in (1, 2)]
    with open(path, "wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F30:1 Ip A1:1 C420jpeg\n".encode())
        f.write(b"FRAME\n")
        for p in planes:
            f.write(np.round(p).astype(np.uint8).tobytes())
    return path


@pytest.fixture(scope="module")
def person_video(tmp_path_factory) -> Path:
    try:
        from skimage import data
    except ImportError:  # pragma: no cover - scikit-image is a test dependency
        _unavailable("scikit-image (the photo of a person for the fake camera) is not installed")
    return write_y4m(data.astronaut(), tmp_path_factory.mktemp("camera") / "astronaut.y4m")


@pytest.fixture(scope="module")
def camera_browser(browser, person_video):
    """A second Chromium (of the same Playwright as ``browser``) whose camera shows the photo,
    the permission granted by the fake UI."""
    b = browser.browser_type.launch(executable_path=CHROMIUM, headless=True,
                                    args=CAMERA_ARGS + [f"--use-file-for-fake-video-capture={person_video}"])
    try:
        yield b
    finally:
        b.close()


@pytest.fixture(scope="module")
def coach_session(stack):
    """One session on r1 for this module: (session id, coach token)."""
    return create_session(stack, RID)


class Requests:
    """Every URL a page asks for (documents, scripts, wasm, models, fetches, sockets)."""

    def __init__(self, page):
        self.urls: list[str] = []
        page.on("request", lambda r: self.urls.append(r.url))
        page.on("websocket", lambda ws: self.urls.append(ws.url))

    def foreign(self) -> list[str]:
        return [u for u in self.urls if urlsplit(u).scheme not in ("data", "blob") and urlsplit(u).hostname != "127.0.0.1"]


def open_coach_page(browser, stack, sid, token, camera: bool):
    """The dashboard with the session open and its coach token stored (as after a reload)."""
    ctx = browser.new_context(viewport=VIEWPORT, permissions=["camera"] if camera else [])
    ctx.add_init_script(
        f"localStorage.setItem('dmpCoach.tokens', {json.dumps(json.dumps({sid: token}))});"
        f"localStorage.setItem('dmpCoach.tokens.at', JSON.stringify({{[{json.dumps(sid)}]: Date.now()}}));"
        f"sessionStorage.setItem('dmpCoach.view', {json.dumps(json.dumps({'sessionId': sid}))});"
    )
    page = ctx.new_page()
    page.set_default_timeout(60_000)  # a loaded machine: events are waited for, not timed
    page.requests = Requests(page)
    page.goto(f"{stack.api_url}/", wait_until="domcontentloaded")
    page.wait_for_function("window.dmpCoachWebcam && window.dmpCoach.state.session && window.dmpCoach.state.sid"
                           f" === {json.dumps(sid)} && window.dmpCoach.store.getToken({json.dumps(sid)})",
                           timeout=POSE_TIMEOUT_MS, polling=100)
    return ctx, page


def press(page, testid: str):
    """Click a panel button from the page itself: a page busy with the pose model answers
    late, and its layout shifts when the first camera image arrives."""
    page.get_by_test_id(testid).dispatch_event("click", timeout=POSE_TIMEOUT_MS)


def wait_js(page, expression: str, what: str, timeout: float = POSE_TIMEOUT_MS):
    """Wait for a page condition; on time-out fail naming it, with the panel's state."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(expression, timeout=timeout, polling=100)  # not rAF: a busy page paints rarely
    except PlaywrightTimeout:
        try:
            state = page.evaluate("({status: document.querySelector('[data-testid=webcam-status]').textContent,"
                                  " stats: JSON.parse(JSON.stringify(window.dmpCoachWebcam.stats))})", )
        except Exception as exc:  # the page itself hangs
            state = f"page not answering: {exc}"
        pytest.fail(f"timed out waiting for {what}: {state}", pytrace=False)


def session_state(stack, sid):
    return get_json(f"{stack.api_url}/api/sessions/{sid}", timeout=10)


def webcam_stats(page):
    return page.evaluate("JSON.parse(JSON.stringify(window.dmpCoachWebcam.stats))")


def test_mediapipe_finds_the_pose_and_skeleton_gestures_reach_the_session(camera_browser, stack, coach_session, screenshot):
    sid, token = coach_session
    ctx, page = open_coach_page(camera_browser, stack, sid, token, camera=True)
    try:
        before = session_state(stack, sid)["gestures_received"]
        press(page, "webcam-start")
        # MediaPipe finds the person's shoulders and at least one arm ...
        wait_js(page, "window.dmpCoachWebcam.stats.poses > 0", "MediaPipe to find the pose")
        # ... the page streams skeleton gestures ...
        wait_js(page, "window.dmpCoachWebcam.stats.skeletons >= 3", "skeleton gestures to be sent")
        # ... which the service counts and interprets (eq. 18-21): a hand, not the pointer, is
        # active (session state and telemetry carry the same active_hand), none refused.
        wait_until(lambda: (st := session_state(stack, sid))["gestures_received"] > before
                   and st["active_hand"] in ("left", "right"), POSE_TIMEOUT_MS / 1000, 0.02,
                   message="the session to apply a skeleton gesture of the webcam")
        drops = session_state(stack, sid)["drops"]
        assert not any(k.endswith("_gesture_invalid") for k in drops), drops
        # The latency, frame -> telemetry of the tick that applied its gesture, back in the page:
        # reported, not asserted (a loaded machine may starve the page of telemetry).
        try:
            page.wait_for_function("window.dmpCoachWebcam.stats.latencyMs.length >= 3", timeout=POSE_TIMEOUT_MS / 2, polling=100)
        except Exception:
            pass
        stats = webcam_stats(page)
        lat = stats["latencyMs"]
        measured = (f"median {statistics.median(lat):.0f} ms, min {min(lat):.0f} ms, max {max(lat):.0f} ms over "
                    f"{len(lat)} frames") if lat else "not measured (no telemetry of an applied frame came back)"
        print(f"\nwebcam frame -> gesture applied (telemetry back in the page): {measured}; "
              f"{stats['frames']} frames processed, {stats['poses']} with a pose, {stats['skeletons']} skeletons sent; "
              f"active hand in the page {stats['lastHand']}")
        assert page.get_by_test_id("webcam-status").get_attribute("data-state") in ("tracking", "lost")
        screenshot(page, "10-webcam")
        # Everything (page, scripts, MediaPipe's wasm and models, API, sockets) from 127.0.0.1.
        assert any("/mediapipe/pose/" in u and u.endswith(".wasm") for u in page.requests.urls)
        assert page.requests.foreign() == []
    finally:
        ctx.close()


def test_calibration_in_the_page_posts_the_held_points_and_shows_the_residual(camera_browser, stack, coach_session):
    sid, token = coach_session
    ctx, page = open_coach_page(camera_browser, stack, sid, token, camera=True)
    try:
        wait_js(page, "window.dmpCoach.state.paths && window.dmpCoach.state.paths.current.length > 10", "the paths")
        press(page, "webcam-start")
        wait_js(page, "window.dmpCoachWebcam.stats.poses > 0", "MediaPipe to find the pose")
        wait_js(page, "!document.querySelector('[data-testid=webcam-calibrate]').disabled", "Calibrate to be enabled")
        with page.expect_response(lambda r: r.url.endswith(f"/api/sessions/{sid}/calibration"),
                                  timeout=POSE_TIMEOUT_MS) as posted:
            press(page, "webcam-calibrate")
            # The targets are marked on the path view and listed (robot frame).
            wait_js(page, "document.querySelectorAll('[data-testid=calibration-targets] li').length === 5", "5 targets listed")
            wait_js(page, "document.querySelectorAll('[data-testid=pose-overlay] .target').length === 5", "5 targets drawn")
            # The photo holds still: every point is taken after a 1 s hold, then the pairs are posted.
        response = posted.value
        body = response.request.post_data_json
        assert len(body["sensor_points"]) == len(body["robot_points"]) == 5
        wait_js(page, "document.querySelector('[data-testid=calibration-result]').dataset.state !== ''",
                "the calibration's result")
        result = page.get_by_test_id("calibration-result")
        text = result.inner_text()
        answer = response.json()
        if response.ok:
            # a still hand at five path points: the page shows the fit's residual
            assert result.get_attribute("data-state") == "ok"
            assert f"{100 * answer['rms_residual']:.1f} cm" in text and f"{100 * answer['max_residual']:.1f} cm" in text
            assert session_state(stack, sid)["calibration"]["n_points"] == 5
        else:
            # the API's refusal, in its words (a still hand cannot match five path points)
            assert result.get_attribute("data-state") == "error"
            assert text == f"Calibration refused: {answer['detail']} (HTTP {response.status})"
    finally:
        ctx.close()


def test_without_a_camera_the_page_says_so_and_the_pointer_still_coaches(browser, stack, coach_session):
    """The plain browser fixture has no fake camera: getUserMedia finds no device."""
    sid, token = coach_session
    ctx, page = open_coach_page(browser, stack, sid, token, camera=False)
    try:
        press(page, "webcam-start")
        status = page.get_by_test_id("webcam-status")
        wait_js(page, "document.querySelector('[data-testid=webcam-status]').dataset.state === 'error'", "the no-camera message")
        assert "Pointer coaching still works" in status.inner_text()
        assert webcam_stats(page)["lastError"]["kind"] in ("no-camera", "refused")
        assert_pointer_still_coaches(page, stack, sid)
    finally:
        ctx.close()


def test_a_pose_model_that_fails_to_load_is_reported_and_the_pointer_still_coaches(camera_browser, stack, coach_session):
    sid, token = coach_session
    ctx, page = open_coach_page(camera_browser, stack, sid, token, camera=True)
    try:
        page.route("**/mediapipe/pose/*.wasm", lambda route: route.abort())
        press(page, "webcam-start")
        wait_js(page, "document.querySelector('[data-testid=webcam-status]').dataset.state === 'error'",
                "the model failure message")
        assert "pose model failed to load" in page.get_by_test_id("webcam-status").inner_text()
        assert webcam_stats(page)["lastError"]["kind"] == "model"
        assert_pointer_still_coaches(page, stack, sid)
    finally:
        ctx.close()


def assert_pointer_still_coaches(page, stack, sid):
    """A pointer drag on the path view streams point gestures that the service applies."""
    wait_js(page, "window.dmpCoach.pathView.current.length > 10", "the paths")
    before = session_state(stack, sid)["gestures_received"]
    start = page.evaluate("window.dmpCoach.pathView.clientPoint([1.8, -0.6, 0.0])")
    sent0 = page.evaluate("window.dmpCoach.stats.gesturesSent")
    page.mouse.move(start["x"], start["y"])
    page.mouse.down()
    page.mouse.move(start["x"], start["y"] - 60, steps=8)
    try:
        wait_js(page, f"window.dmpCoach.stats.gesturesSent > {sent0 + 5}", "the pointer's gestures to stream")
        wait_until(lambda: (s := session_state(stack, sid))["gestures_received"] > before and s["active_hand"] == "point",
                   15, message="the pointer's gestures to reach the session")
    finally:
        page.mouse.up()
