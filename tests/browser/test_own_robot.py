"""Your own robot in the dashboard (issue 18, part 3), in Chromium: a UR5 and a Panda (fingers
held) from example-robot-data, each coached from the start form: the default movement, then
a demonstration recorded from the live robot (its preview: joints over time with their units,
the extracted frequency, whole periods; Use), a push (from the path's centre out to it) that moves the path, undo.

Bad input in the same form: a recording time out of range, an upload that is not a
demonstration, and no joint ticked each give one message saying what to do.

Stack: router, service, API, and one sim process per robot
(``dmp-coach sim --robot urdf:PATH#FRAME``, the Panda with ``--joints`` naming its seven arm
joints). Each test opens its own browser context; a test ends the sessions it started.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import ConsoleLog
from tests.support.stack import ROOT, Stack, get_json, wait_until

PANDA_ARM = [f"panda_joint{i}" for i in range(1, 8)]
FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]
#: robot id -> (URDF under example-robot-data's robots dir, end-effector frame, extra sim flags)
ROBOTS = {
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "tool0", []),
    "panda": ("panda_description/urdf/panda.urdf", "panda_hand", ["--joints", ",".join(PANDA_ARM)]),
}
RECORD_S = 6  # 3 periods of a 0.5 Hz default movement
DOCS_IMG = ROOT / "docs" / "img" / "own-robot.png"


def robots_dir() -> Path:
    """example-robot-data's robots dir (its cmeel package installs it under site-packages)."""
    import sysconfig

    p = Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
    if not p.is_dir():
        pytest.fail(f"example-robot-data is not installed ({p} missing; pip install example-robot-data)")
    return p


@pytest.fixture(autouse=True)
def patient_expect():
    """A loaded machine (the browser tests share it) is slow, not wrong: expect() waits up to
    30 s here, then the default again for other modules."""
    expect.set_options(timeout=30_000)
    yield
    expect.set_options(timeout=5_000)


@pytest.fixture(scope="module")
def stack(tmp_path_factory, dashboard_dist):
    erd = robots_dir()
    with Stack(tmp_path_factory.mktemp("own-robot-stack")) as s:
        for rid, (urdf, frame, extra) in ROBOTS.items():
            s.start_sim(f"urdf:{erd / urdf}#{frame}", rid, extra_args=extra)
        yield s


@pytest.fixture
def coach(browser, stack):
    """A fresh browser (1280 px wide) on the dashboard, dialogs accepted."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 1000})
    page = ctx.new_page()
    page.console_log = ConsoleLog(page)
    page.set_default_timeout(120_000)  # generous: a loaded machine is slow, not wrong
    page.on("dialog", lambda d: d.accept())
    page.goto(f"{stack.api_url}/", wait_until="domcontentloaded", timeout=180_000)
    yield page
    for s in get_json(f"{stack.api_url}/api/sessions"):  # end what this test started
        tk = page.evaluate(f"window.dmpCoach.store.getToken({json.dumps(s['session_id'])})")
        if tk:
            import httpx

            httpx.delete(f"{stack.api_url}/api/sessions/{s['session_id']}", headers={"Authorization": f"Bearer {tk}"})
    ctx.close()


def api_json(stack, path: str):
    return get_json(f"{stack.api_url}{path}", timeout=10)


def choose_robot(page, rid: str) -> None:
    expect(page.get_by_test_id(f"robot-{rid}")).to_be_visible()
    page.get_by_test_id("f-robot").select_option(rid)
    page.wait_for_function(f"window.dmpCoach.demonstrations.robot === {json.dumps(rid)}")


def start_session(page, stack, rid: str) -> str:
    """Start a session from the form; returns its id once the page shows it with both paths."""
    before = {s["session_id"] for s in api_json(stack, "/api/sessions")}
    page.get_by_test_id("start-session").click()
    sid = wait_until(
        lambda: next(
            (
                s["session_id"]
                for s in api_json(stack, "/api/sessions")
                if s["robot_id"] == rid and s["session_id"] not in before
            ),
            None,
        ),
        120,
        0.2,
        message=f"a new session on {rid}",
    )
    page.wait_for_function(f"window.dmpCoach.state.session?.session_id === {json.dumps(sid)}")
    page.wait_for_function(
        "window.dmpCoach.pathView.current.length > 10 && window.dmpCoach.pathView.original.length > 10"
    )
    wait_until(lambda: api_json(stack, f"/api/sessions/{sid}")["commanding"], 30, message="the session commanding")
    return sid


def end_session(page, stack, sid: str) -> None:
    page.get_by_test_id("btn-delete").click()  # the confirm dialog is accepted
    wait_until(
        lambda: all(s["session_id"] != sid for s in api_json(stack, "/api/sessions")), 20, message="the session to end"
    )
    page.wait_for_function("window.dmpCoach.state.sid === null")


def max_difference(path) -> float:
    return max(math.dist(a, b) for a, b in zip(path["original"], path["current"]))


def push_target(page, session: dict):
    """A push-out gesture on the shown plane: press at the original path's centre and drag to
    its point farthest from the centre (in the plane), so o is on the path and d points out.
    Returns (o, press, end) with the screen points of the drag (both inside the view)."""
    path = page.evaluate("window.dmpCoach.pathView.original")
    axes = {"xy": [0, 1], "yz": [1, 2], "xz": [0, 2]}[page.evaluate("window.dmpCoach.pathView.plane")]
    c = [sum(p[k] for p in path) / len(path) for k in range(3)]
    o = max(path, key=lambda p: sum((p[k] - c[k]) ** 2 for k in axes))
    press = page.evaluate(f"window.dmpCoach.pathView.clientPoint({json.dumps(c)})")
    end = page.evaluate(f"window.dmpCoach.pathView.clientPoint({json.dumps(o)})")
    return o, press, end


def push_until_moved(page, stack, sid: str) -> float:
    """Coach a push-in with the mouse until the path has moved; stop; returns the change (m)."""
    page.get_by_test_id("btn-start").click()
    expect(page.get_by_test_id("chip-coaching")).to_have_attribute("data-value", "on")
    session = api_json(stack, f"/api/sessions/{sid}")
    _, press, end = push_target(page, session)
    page.mouse.move(press["x"], press["y"])
    page.mouse.down()
    page.mouse.move(end["x"], end["y"], steps=8)
    try:
        wait_until(
            lambda: page.evaluate("window.dmpCoach.state.telemetry?.gesture_active"),
            30,
            message="the field to switch on",
        )
        moved = wait_until(
            lambda: (lambda d: d if d > 0.005 else 0)(max_difference(api_json(stack, f"/api/sessions/{sid}/path"))),
            60,
            0.2,
            message="the push to move the path by 5 mm",
        )
    finally:
        page.mouse.up()
    page.get_by_test_id("btn-stop").click()
    wait_until(lambda: api_json(stack, f"/api/sessions/{sid}")["steps"] >= 1, 10, message="the step kept")
    return moved


def undo_restores(page, stack, sid: str) -> None:
    page.get_by_test_id("btn-undo").click()
    wait_until(
        lambda: max_difference(api_json(stack, f"/api/sessions/{sid}/path")) < 1e-3,
        10,
        message="undo to restore the original path",
    )


def record_and_use(page, rid: str, attempts: int = 5) -> tuple[dict, int]:
    """Record RECORD_S s of the live robot from the form, check the preview, Use it. A
    recording refused for a gap (a robot stalled by a loaded machine) is recorded again, as
    its message says to do. Returns the demonstration and how many recordings were refused
    (each one a 422 that Chromium logs)."""
    refused = 0
    for attempt in range(attempts):
        page.get_by_test_id("demo-duration").fill(str(RECORD_S))
        page.get_by_test_id("demo-record").click()
        # while it records (the click handler has started it), the progress shows and the
        # form starts nothing else
        busy = page.evaluate(
            "[window.dmpCoach.demonstrations.recording, document.querySelector('#f-submit').disabled,"
            " !document.querySelector('#demo-recording').hidden]"
        )
        assert busy == [True, True, True], busy
        page.wait_for_function(
            "!document.querySelector('#demo-preview').hidden"
            " || document.querySelector('#demo-msg').dataset.kind === 'error'",
            timeout=(RECORD_S + 90) * 1000,
        )
        msg = page.get_by_test_id("demo-msg")
        if msg.get_attribute("data-kind") != "error":
            break
        text = msg.text_content() or ""
        if "has a gap" not in text or attempt == attempts - 1:
            pytest.fail(f"the recording was refused: {text}")
        refused += 1
    preview = page.get_by_test_id("demo-preview")
    expect(preview).to_be_visible()
    expect(preview).to_have_attribute("data-pending", "true")
    expect(page.get_by_test_id("demo-recording")).to_be_hidden()
    summary = page.get_by_test_id("demo-summary").text_content()
    assert "Hz" in summary and "whole period" in summary, summary
    st = page.evaluate("window.dmpCoach.demonstrations")
    d = get_json(f"{page.url.rstrip('/')}/api/robots/{rid}/demonstrations/{st['pending']}")
    assert d["source"] == "recorded" and d["periods"] >= 2, d
    assert f"{d['frequency_hz']:.3f} Hz" in summary and f"{math.floor(d['periods'])} whole period" in summary
    # joints over time, each with its unit
    assert st["plotSeries"] == [f"{n} ({u})" for n, u in zip(d["joint_names"], d["joint_units"])]
    page.get_by_test_id("demo-use").click()
    expect(page.get_by_test_id("demo-select")).to_have_value(d["demonstration_id"])
    expect(page.get_by_test_id("demo-use")).to_be_hidden()
    return d, refused


@pytest.mark.parametrize("rid", ["ur5", "panda"])
def test_own_robot_default_then_recorded_movement_push_and_undo(coach, stack, screenshot, rid):
    page = coach
    robot = next(r for r in api_json(stack, "/api/robots") if r["robot_id"] == rid)
    choose_robot(page, rid)

    # Joints that take part: the Panda's fingers unticked (it names its arm joints), in metres.
    for name, unit in zip(robot["joint_names"], robot["joint_units"]):
        box = page.get_by_test_id(f"joint-{name}")
        (expect(box).not_to_be_checked() if name in FINGERS else expect(box).to_be_checked())
        expect(page.locator(f'label.joint[title="{name} ({unit})"]')).to_be_visible()
    if rid == "panda":
        assert robot["joint_units"][-2:] == ["m", "m"] and robot["active_joints"] == PANDA_ARM

    # 1. The default movement.
    expect(page.get_by_test_id("demo-select")).to_have_value("")
    sid = start_session(page, stack, rid)
    labels = page.evaluate("window.dmpCoach.charts.joints.plot.series.slice(1).map((s) => s.label)")
    assert labels == [f"{n} ({u})" for n, u in zip(robot["joint_names"], robot["joint_units"])]
    expect(page.locator("#chart-joints .u-title")).to_have_text(
        "Joint positions q (rad, m)" if "m" in robot["joint_units"] else "Joint positions q (rad)"
    )

    # 2. Record the robot moving its default movement; Use it; a new session learns it.
    demo, refused = record_and_use(page, rid)
    if rid == "panda":
        screenshot(page, "own-robot-recorded")
        DOCS_IMG.parent.mkdir(parents=True, exist_ok=True)
        page.evaluate("window.scrollTo(0, 0)")
        page.screenshot(path=str(DOCS_IMG), clip={"x": 0, "y": 0, "width": 1280, "height": 760})
    end_session(page, stack, sid)
    expect(page.get_by_test_id("demo-select")).to_have_value(demo["demonstration_id"])
    sid = start_session(page, stack, rid)

    # 3. A push moves the path; 4. undo restores it.
    moved = push_until_moved(page, stack, sid)
    assert moved > 0.005
    screenshot(page, f"own-robot-{rid}-pushed")
    undo_restores(page, stack, sid)
    end_session(page, stack, sid)
    # a poll of the session just ended may meet its 404 and each recording refused for a gap is
    # a 422 of the record request (Chromium logs both); nothing else went wrong
    errors = [e for e in page.console_log.errors() if "status of 404" not in e]
    gaps = [e for e in errors if "status of 422" in e and f"/api/robots/{rid}/demonstrations/record" in e]
    assert len(gaps) == refused and [e for e in errors if e not in gaps] == [], (refused, errors)


# Issue #18's bad input in the form: each refusal is one message saying what to do, and a bad
# recording time left in its field does not stop the session form (the dashboard checks it,
# not the browser's form validation, which would block Start session without a word).
def test_bad_input_in_the_form_gets_one_message_saying_what_to_do(coach, stack, tmp_path):
    page = coach
    choose_robot(page, "ur5")
    msg = page.get_by_test_id("demo-msg")

    page.get_by_test_id("demo-duration").fill("1")
    page.get_by_test_id("demo-record").click()
    expect(msg).to_have_attribute("data-kind", "error")
    expect(msg).to_contain_text("from 2 to 120 s")

    bad = tmp_path / "not-a-demo.csv"
    bad.write_text("time,q1\n0,0\n0.1,0\n")  # one joint of six, and it never moves
    page.get_by_test_id("demo-file").set_input_files(str(bad))
    expect(msg).to_contain_text("Upload of not-a-demo.csv refused:")
    expect(msg).to_contain_text("(HTTP 4")
    expect(msg).to_contain_text("Choose a CSV")
    assert msg.text_content().count("refused") == 1
    assert page.evaluate("window.dmpCoach.demonstrations.pending") is None

    for name in next(r for r in api_json(stack, "/api/robots") if r["robot_id"] == "ur5")["joint_names"]:
        page.get_by_test_id(f"joint-{name}").uncheck()
    page.get_by_test_id("start-session").click()
    expect(page.locator("#activity")).to_contain_text("Start session refused: Tick at least one joint that takes part")
    assert all(s["robot_id"] != "ur5" for s in api_json(stack, "/api/sessions"))
