"""Coaching with the body (issue 10): the dashboard's webcam panel in real Chromium.

Chromium's fake camera shows a real photograph of a person that scikit-image ships
(``skimage.data.astronaut()``: shoulders, elbows and wrists in view), written as a Y4M file
in the test's tmp dir. MediaPipe Pose (served from the API's own origin, nothing from
elsewhere) must find the pose and the page must stream skeleton gestures that reach the
session (``gestures_received`` grows, telemetry ``active_hand`` is a hand). The latency from
a camera frame to the telemetry of the tick that applied its gesture is printed (a report,
not an assertion). Without a camera, or with the pose model failing to load, the page says so
and pointer coaching still works. The hint over the camera view goes while a picture is live
and comes back when the camera stops; a disabled Calibrate says why in a line under it. The
first test writes the README's picture of the panel, ``docs/img/body-coaching.png``, when
it is missing or ``DMP_COACH_DOCS_IMAGES=1``.

Screenshots that a test needs wait up to ``POSE_TIMEOUT_MS``; the others are artefacts, given
``ARTEFACT_TIMEOUT_MS`` and left out (said on stdout) if the page paints none in that time.
MediaPipe runs on the page's main thread, on a software GPU here: with the load at 6-15 on the
2 cores each frame was one task of 13-15 s (its start one of 55 s; long tasks filled 89 % of 7
minutes), so any script Playwright runs in the page waits behind one, and a page screenshot
took 47-83 s (in one CI run more than 300 s). Playwright's "waiting for fonts" step is the
first such script of a screenshot (the page has no web fonts: ``document.fonts.ready`` answers
at once when it runs): that is where a screenshot's time-out expires.
"""

from __future__ import annotations

import io
import json
import os
import re
import statistics
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

from playwright.sync_api import TimeoutError as PlaywrightTimeoutError
from playwright.sync_api import expect

from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, SCREENSHOTS, VIEWPORT, _unavailable
from tests.support.stack import ROOT, create_session, get_json, wait_until

RID = "r1"
# MediaPipe needs WebGL 2: with the GPU off (software compositing, as the other browser tests)
# WebGL runs on Chromium's software rasteriser SwiftShader, which this flag allows.
CAMERA_ARGS = CHROMIUM_ARGS + [
    "--enable-unsafe-swiftshader",
    "--use-fake-device-for-media-stream",
    "--use-fake-ui-for-media-stream",
]
POSE_TIMEOUT_MS = 300_000  # first frame: wasm compile + model load on a software GPU, loaded machine
ARTEFACT_TIMEOUT_MS = 60_000  # a screenshot that is only an artefact
LATENCY_WAIT_MS = 20_000  # the latency figure is printed when it comes, never asserted
UI_TIMEOUT_MS = 180_000  # the page answering at all: a loaded machine starves it for a minute or more
DOCS_IMAGE = ROOT / "docs" / "img" / "body-coaching.png"  # docs/img: the committed images (.gitignore)
HINT = re.compile(r"^Start the camera, stand facing it with both arms in view")
# Calibrate's reason, per state (client_web/src/pose/calibration.js, calibrateBlocker)
NEEDS_SESSION = re.compile(r"Calibrate needs a session")
NEEDS_COACH = re.compile(r"Only the coach calibrates")
NEEDS_CAMERA = re.compile(r"Calibrate needs the camera: start it first")
NEEDS_PERSON = re.compile(r"nobody is seen")
# A camera that sees nobody: getUserMedia answers a live stream of an empty grey room (a canvas
# repainted 10 times a second), so the real pose model runs and finds no one.
NOBODY_CAMERA = """
navigator.mediaDevices.getUserMedia = async () => {
  const c = document.createElement('canvas');
  c.width = 320; c.height = 240;
  const g = c.getContext('2d');
  let k = 0;
  const paint = () => { g.fillStyle = '#8a8f98'; g.fillRect(0, 0, 320, 240); g.fillStyle = '#7d828b'; g.fillRect((k++ * 7) % 320, 0, 4, 240); };
  paint();
  setInterval(paint, 100);
  return c.captureStream(10);
};
"""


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
    b = browser.browser_type.launch(
        executable_path=CHROMIUM,
        headless=True,
        args=CAMERA_ARGS + [f"--use-file-for-fake-video-capture={person_video}"],
    )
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
        return [
            u for u in self.urls if urlsplit(u).scheme not in ("data", "blob") and urlsplit(u).hostname != "127.0.0.1"
        ]


def open_coach_page(browser, stack, sid, token, camera: bool):
    """The dashboard with the session open and its coach token stored (as after a reload);
    ``token=None``: the session watched without it; ``sid=None``: no session open."""
    ctx = browser.new_context(viewport=VIEWPORT, permissions=["camera"] if camera else [])
    if token is not None:
        ctx.add_init_script(
            f"localStorage.setItem('dmpCoach.tokens', {json.dumps(json.dumps({sid: token}))});"
            f"localStorage.setItem('dmpCoach.tokens.at', JSON.stringify({{[{json.dumps(sid)}]: Date.now()}}));"
        )
    if sid is not None:
        ctx.add_init_script(f"sessionStorage.setItem('dmpCoach.view', {json.dumps(json.dumps({'sessionId': sid}))});")
    page = ctx.new_page()
    page.set_default_timeout(UI_TIMEOUT_MS)  # a loaded machine: events are waited for, not timed
    page.requests = Requests(page)
    page.goto(f"{stack.api_url}/", wait_until="domcontentloaded")
    if sid is None:
        ready = "window.dmpCoachWebcam && window.dmpCoach.state.sessions.length > 0 && !window.dmpCoach.state.sid"
    else:
        ready = (
            f"window.dmpCoachWebcam && window.dmpCoach.state.session && window.dmpCoach.state.sid === {json.dumps(sid)}"
        )
        if token is not None:
            ready += f" && window.dmpCoach.store.getToken({json.dumps(sid)})"
    page.wait_for_function(ready, timeout=POSE_TIMEOUT_MS, polling=100)
    return ctx, page


def shoot(page, name: str, testid: str | None = None, style: str | None = None, required: bool = True) -> bytes | None:
    """artifacts/screenshots/<name>.png of the page, or of the box of the element ``testid``
    in the full page. Not an element screenshot, and the box read by a plain evaluate: those
    wait for the element through animation frames, which a starved page may not paint for
    minutes. Animations off, a generous time-out; when not ``required`` (an artefact only), at
    most ``ARTEFACT_TIMEOUT_MS``, and None (said on stdout) if the page painted none by then."""
    if not required:
        try:
            return _shoot(page, name, testid, style, ARTEFACT_TIMEOUT_MS)
        except PlaywrightTimeoutError:
            print(f"\nscreenshot {name} not taken: the page painted no frame in {ARTEFACT_TIMEOUT_MS / 1000:.0f} s")
            return None
    return _shoot(page, name, testid, style, POSE_TIMEOUT_MS)


def _shoot(page, name: str, testid: str | None, style: str | None, timeout_ms: float) -> bytes:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    clip = None
    if testid is not None:
        clip = page.evaluate(
            "id => { const r = document.querySelector(`[data-testid=${id}]`).getBoundingClientRect();"
            " return {x: r.x + scrollX, y: r.y + scrollY, width: r.width, height: r.height}; }",
            testid,
        )
    png = page.screenshot(full_page=clip is not None, clip=clip, animations="disabled", style=style, timeout=timeout_ms)
    (SCREENSHOTS / f"{name}.png").write_bytes(png)
    return png


def docs_image_wanted(path: Path = DOCS_IMAGE) -> bool:
    """The README's picture is written when missing or asked for (``DMP_COACH_DOCS_IMAGES=1``),
    so a test run does not rewrite a committed file."""
    return not path.exists() or os.environ.get("DMP_COACH_DOCS_IMAGES") == "1"


def write_docs_image(png: bytes, path: Path = DOCS_IMAGE) -> None:
    """The README's picture (when ``docs_image_wanted``); 256 colours keep the photo small."""
    if not docs_image_wanted(path):
        return
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, optimize=True)
    assert path.stat().st_size < 300_000, f"{path} is {path.stat().st_size} bytes"


def press(page, testid: str):
    """Click a panel button from the page itself: a page busy with the pose model answers
    late, and its layout shifts when the first camera image arrives."""
    page.get_by_test_id(testid).dispatch_event("click", timeout=POSE_TIMEOUT_MS)


def wait_js(page, expression: str, what: str, timeout: float = POSE_TIMEOUT_MS):
    """Wait for a page condition; on time-out fail naming it, with the panel's state."""
    try:
        page.wait_for_function(expression, timeout=timeout, polling=100)  # not rAF: a busy page paints rarely
    except PlaywrightTimeoutError:
        try:
            state = page.evaluate(
                "({status: document.querySelector('[data-testid=webcam-status]').textContent,"
                " stats: JSON.parse(JSON.stringify(window.dmpCoachWebcam.stats))})",
            )
        except Exception as exc:  # the page itself hangs
            state = f"page not answering: {exc}"
        pytest.fail(f"timed out waiting for {what}: {state}", pytrace=False)


def session_state(stack, sid):
    return get_json(f"{stack.api_url}/api/sessions/{sid}", timeout=10)


def webcam_stats(page):
    return page.evaluate("JSON.parse(JSON.stringify(window.dmpCoachWebcam.stats))")


def test_mediapipe_finds_the_pose_and_skeleton_gestures_reach_the_session(camera_browser, stack, coach_session):
    sid, token = coach_session
    ctx, page = open_coach_page(camera_browser, stack, sid, token, camera=True)
    try:
        before = session_state(stack, sid)["gestures_received"]
        placeholder = page.get_by_test_id("webcam-placeholder")
        expect(placeholder).to_be_visible()
        expect(placeholder).to_have_text(HINT)
        press(page, "webcam-start")
        # The camera's picture is live at once (the hint goes), the pose model's frames follow.
        expect(page.get_by_test_id("webcam-view")).to_have_attribute(
            "data-live", re.compile("^(video|canvas)$"), timeout=POSE_TIMEOUT_MS
        )
        expect(placeholder).to_be_hidden(timeout=UI_TIMEOUT_MS)
        # MediaPipe finds the person's shoulders and at least one arm ...
        wait_js(page, "window.dmpCoachWebcam.stats.poses > 0", "MediaPipe to find the pose")
        expect(page.get_by_test_id("webcam-view")).to_have_attribute("data-live", "canvas", timeout=UI_TIMEOUT_MS)
        expect(placeholder).to_be_hidden()
        # ... the page streams skeleton gestures ...
        wait_js(page, "window.dmpCoachWebcam.stats.skeletons >= 3", "skeleton gestures to be sent")
        # ... which the service counts and interprets (eq. 18-21): a hand, not the pointer, is
        # active (session state and telemetry carry the same active_hand), none refused.
        wait_until(
            lambda: (
                (st := session_state(stack, sid))["gestures_received"] > before
                and st["active_hand"] in ("left", "right")
            ),
            POSE_TIMEOUT_MS / 1000,
            0.02,
            message="the session to apply a skeleton gesture of the webcam",
        )
        drops = session_state(stack, sid)["drops"]
        assert not any(k.endswith("_gesture_invalid") for k in drops), drops
        # The latency, frame -> telemetry of the tick that applied its gesture, back in the page:
        # reported, not asserted (a loaded machine may starve the page of telemetry).
        try:
            page.wait_for_function(
                "window.dmpCoachWebcam.stats.latencyMs.length >= 3", timeout=LATENCY_WAIT_MS, polling=100
            )
        except Exception:  # a figure, not a behaviour: then none is reported
            pass
        stats = webcam_stats(page)
        lat = stats["latencyMs"]
        measured = (
            (
                f"median {statistics.median(lat):.0f} ms, min {min(lat):.0f} ms, max {max(lat):.0f} ms over "
                f"{len(lat)} frames"
            )
            if lat
            else "not measured (no telemetry of an applied frame came back)"
        )
        print(
            f"\nwebcam frame -> gesture applied (telemetry back in the page): {measured}; "
            f"{stats['frames']} frames processed, {stats['poses']} with a pose, {stats['skeletons']} skeletons sent; "
            f"active hand in the page {stats['lastHand']}"
        )
        assert page.get_by_test_id("webcam-status").get_attribute("data-state") in ("tracking", "lost")
        expect(placeholder).to_be_hidden()  # nothing over the live picture while it runs
        # Everything (page, scripts, MediaPipe's wasm and models, API, sockets) from 127.0.0.1.
        assert any("/mediapipe/pose/" in u and u.endswith(".wasm") for u in page.requests.urls)
        assert page.requests.foreign() == []
        # The pictures come last: artefacts, not behaviours (a screenshot of a page that paints
        # a frame every few seconds can take minutes), taken within ARTEFACT_TIMEOUT_MS unless
        # the README's picture must be written.
        shoot(page, "10-webcam", required=False)
        # The README's picture of the panel: the photo tracked, the arms drawn, the active hand.
        # (The label naming the active hand is checked apart, on a page that paints:
        # test_the_active_hand_label_follows_the_telemetry.)
        # (Without the latency line: a loaded test machine's figure is none for the README.)
        if docs_image_wanted():
            expect(page.get_by_test_id("webcam-status")).to_have_attribute(
                "data-state", "tracking", timeout=UI_TIMEOUT_MS
            )
            write_docs_image(
                shoot(page, "10-webcam-panel", "webcam", style="[data-testid=webcam-rate] { visibility: hidden; }")
            )
        else:
            shoot(page, "10-webcam-panel", "webcam", required=False)
    finally:
        ctx.close()


def test_calibration_in_the_page_posts_the_held_points_and_shows_the_residual(camera_browser, stack, coach_session):
    sid, token = coach_session
    ctx, page = open_coach_page(camera_browser, stack, sid, token, camera=True)
    try:
        wait_js(page, "window.dmpCoach.state.paths && window.dmpCoach.state.paths.current.length > 10", "the paths")
        reason = page.get_by_test_id("webcam-calibrate-reason")
        expect(page.get_by_test_id("webcam-calibrate")).to_be_disabled()
        expect(reason).to_have_text(NEEDS_CAMERA, timeout=UI_TIMEOUT_MS)
        press(page, "webcam-start")
        wait_js(page, "window.dmpCoachWebcam.stats.poses > 0", "MediaPipe to find the pose")
        # Enabled: no reason line, the tooltip says what it does (read at one instant: the photo's
        # arms may flicker out of MediaPipe's confidence, and Calibrate with them).
        wait_js(
            page,
            "(b => !b.disabled && document.querySelector('[data-testid=webcam-calibrate-reason]').hidden"
            " && b.title.startsWith('Hold a hand still'))(document.querySelector('[data-testid=webcam-calibrate]'))",
            "Calibrate to be enabled, without a reason line",
        )
        with page.expect_response(
            lambda r: r.url.endswith(f"/api/sessions/{sid}/calibration"), timeout=POSE_TIMEOUT_MS
        ) as posted:
            press(page, "webcam-calibrate")
            # The targets are marked on the path view and listed (robot frame).
            wait_js(
                page,
                "document.querySelectorAll('[data-testid=calibration-targets] li').length === 5",
                "5 targets listed",
            )
            wait_js(
                page, "document.querySelectorAll('[data-testid=pose-overlay] .target').length === 5", "5 targets drawn"
            )
            # The photo holds still: every point is taken after a 1 s hold, then the pairs are posted.
        response = posted.value
        body = response.request.post_data_json
        assert len(body["sensor_points"]) == len(body["robot_points"]) == 5
        wait_js(
            page,
            "document.querySelector('[data-testid=calibration-result]').dataset.state !== ''",
            "the calibration's result",
        )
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
        wait_js(
            page,
            "document.querySelector('[data-testid=webcam-status]').dataset.state === 'error'",
            "the no-camera message",
        )
        assert "Pointer coaching still works" in status.inner_text()
        assert webcam_stats(page)["lastError"]["kind"] in ("no-camera", "refused")
        # what failed, over the (empty) view, and Calibrate still says it needs the camera
        expect(page.get_by_test_id("webcam-placeholder")).to_have_text(status.inner_text())
        expect(page.get_by_test_id("webcam-placeholder")).to_be_visible()
        expect(page.get_by_test_id("webcam-calibrate")).to_be_disabled()
        expect(page.get_by_test_id("webcam-calibrate-reason")).to_have_text(NEEDS_CAMERA, timeout=UI_TIMEOUT_MS)
        assert_pointer_still_coaches(page, stack, sid)
    finally:
        ctx.close()


def test_a_pose_model_that_fails_to_load_is_reported_and_the_pointer_still_coaches(
    camera_browser, stack, coach_session
):
    sid, token = coach_session
    ctx, page = open_coach_page(camera_browser, stack, sid, token, camera=True)
    try:
        page.route("**/mediapipe/pose/*.wasm", lambda route: route.abort())
        press(page, "webcam-start")
        wait_js(
            page,
            "document.querySelector('[data-testid=webcam-status]').dataset.state === 'error'",
            "the model failure message",
        )
        assert "pose model failed to load" in page.get_by_test_id("webcam-status").inner_text()
        assert webcam_stats(page)["lastError"]["kind"] == "model"
        assert_pointer_still_coaches(page, stack, sid)
    finally:
        ctx.close()


def test_the_hint_leaves_the_live_picture_and_comes_back_when_the_camera_stops(camera_browser, stack, coach_session):
    """A camera that sees nobody (a live stream of an empty room): the hint goes while the
    picture is live, Calibrate says nobody is seen; Stop camera, or the camera ending by itself,
    brings the text back over the emptied view."""
    sid, token = coach_session
    ctx, page = open_coach_page(camera_browser, stack, sid, token, camera=True)
    try:
        page.evaluate(NOBODY_CAMERA)
        placeholder, view = page.get_by_test_id("webcam-placeholder"), page.get_by_test_id("webcam-view")
        calibrate, reason = page.get_by_test_id("webcam-calibrate"), page.get_by_test_id("webcam-calibrate-reason")
        status = page.get_by_test_id("webcam-status")
        expect(placeholder).to_have_text(HINT)
        expect(reason).to_have_text(NEEDS_CAMERA, timeout=UI_TIMEOUT_MS)
        # The reason is text beside the button (not only its tooltip), and it is what the tooltip says.
        expect(reason).to_be_visible()
        expect(calibrate).to_have_attribute("title", reason.inner_text())
        press(page, "webcam-start")
        expect(view).to_have_attribute("data-live", re.compile("^(video|canvas)$"), timeout=POSE_TIMEOUT_MS)
        expect(placeholder).to_be_hidden(timeout=UI_TIMEOUT_MS)
        # The model runs and finds no one: the field is off, Calibrate says why.
        wait_js(page, "window.dmpCoachWebcam.stats.frames > 0", "the pose model's first frame")
        expect(status).to_have_text("Nobody seen: the field is off.", timeout=UI_TIMEOUT_MS)
        expect(reason).to_have_text(NEEDS_PERSON, timeout=UI_TIMEOUT_MS)
        expect(calibrate).to_be_disabled()
        expect(calibrate).to_have_attribute("title", reason.inner_text())
        expect(view).to_have_attribute("data-live", "canvas")
        expect(placeholder).to_be_hidden()
        # Stop camera: the hint is back over the emptied view, Calibrate needs the camera again.
        press(page, "webcam-start")
        expect(placeholder).to_be_visible(timeout=UI_TIMEOUT_MS)
        expect(placeholder).to_have_text(HINT)
        expect(view).to_have_attribute("data-live", "")
        expect(reason).to_have_text(NEEDS_CAMERA, timeout=UI_TIMEOUT_MS)
        assert webcam_stats(page)["lastError"] is None
        # Again, and the camera ends by itself (unplugged): the page says so over the view.
        press(page, "webcam-start")
        expect(view).to_have_attribute("data-live", re.compile("^(video|canvas)$"), timeout=POSE_TIMEOUT_MS)
        expect(placeholder).to_be_hidden(timeout=UI_TIMEOUT_MS)
        page.evaluate(
            "(() => { const t = window.dmpCoachWebcam.tracker.stream.getVideoTracks()[0];"
            " t.stop(); t.dispatchEvent(new Event('ended')); })()"
        )  # stop() alone fires no 'ended'
        expect(status).to_have_attribute("data-state", "error", timeout=UI_TIMEOUT_MS)
        expect(status).to_have_text(re.compile("^The camera stopped"))
        expect(placeholder).to_be_visible()
        expect(placeholder).to_have_text(status.inner_text())
        expect(view).to_have_attribute("data-live", "")
        expect(page.get_by_test_id("webcam-start")).to_have_text("Start camera")
        expect(reason).to_have_text(NEEDS_CAMERA, timeout=UI_TIMEOUT_MS)
        assert webcam_stats(page)["lastError"]["kind"] == "camera"
    finally:
        ctx.close()


def test_calibrate_says_it_needs_a_session_and_the_coach(browser, stack, coach_session):
    """Without a session open, and watching one without its coach token: Calibrate is off and
    says why, whatever the camera does."""
    sid, _token = coach_session
    for open_sid, why in ((None, NEEDS_SESSION), (sid, NEEDS_COACH)):
        ctx, page = open_coach_page(browser, stack, open_sid, None, camera=False)
        try:
            expect(page.get_by_test_id("webcam-calibrate")).to_be_disabled()
            reason = page.get_by_test_id("webcam-calibrate-reason")
            expect(reason).to_have_text(why, timeout=UI_TIMEOUT_MS)
            expect(reason).to_be_visible()
            expect(page.get_by_test_id("webcam-calibrate")).to_have_attribute("title", reason.inner_text())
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
        wait_until(
            lambda: (s := session_state(stack, sid))["gestures_received"] > before and s["active_hand"] == "point",
            15,
            message="the pointer's gestures to reach the session",
        )
    finally:
        page.mouse.up()


def test_the_active_hand_label_follows_the_telemetry(browser, stack, coach_session):
    """The panel names the hand the service applied (the telemetry's ``active_hand``), checked
    with telemetry handed to the page as its socket would, and the panel's once-a-frame update
    run at once: a page running the pose model on a software GPU paints too rarely to wait on."""
    sid, token = coach_session
    ctx, page = open_coach_page(browser, stack, sid, token, camera=False)
    try:
        for active, label in (("right", "right (pushes)"), ("left", "left (pulls)"), ("point", "pointer"), (None, "—")):
            shown = page.evaluate(
                "(hand) => { const last = window.dmpCoach.state.telemetry || {};"
                " window.dmpCoach.receive({ ...last, type: 'telemetry', active_hand: hand });"
                " window.dmpCoachWebcam.update();"
                " const el = document.querySelector('[data-testid=webcam-hand]');"
                " return [el.dataset.hand, el.textContent]; }",
                active,
            )
            assert shown == [active or "", f"active hand: {label}"], (active, shown)
    finally:
        ctx.close()
