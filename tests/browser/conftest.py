"""Browser tests of the dashboard: Python Playwright driving Debian's Chromium, headless,
against a real stack (router, service, sim, API as separate processes on free ports, from
``tests/support/stack.py``).

Playwright's own browser download does not work here: the tests launch ``/usr/bin/chromium``
(Debian's package, installed by ``.ci/run``). Without it, or without the built dashboard, the
tests are skipped locally and FAIL under ``CI=true``. The pages are the dashboard's test build
(client_web/dist-test, with the ``window.dmpCoach`` hook), not the production one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.support.stack import ROOT, TEST_DASHBOARD, Stack

CHROMIUM = os.environ.get("DMP_COACH_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
WEB_DIR = ROOT / "client_web"
SCREENSHOTS = ROOT / "artifacts" / "screenshots"
SCREENSHOT_TIMEOUT_MS = 120_000
VIEWPORT = {"width": 1440, "height": 1000}
IN_CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def _unavailable(message: str):
    """A missing prerequisite: skip locally, fail in CI (the suite must not pass vacuously)."""
    if IN_CI:
        pytest.fail(f"{message} (CI=true: a missing browser test prerequisite is a failure)", pytrace=False)
    pytest.skip(message)


def pytest_collection_modifyitems(config, items):
    """Mark the browser tests. Each module runs on its own stack (the ``stack`` fixture is
    module-scoped, and pytest-randomly keeps a module's tests together); inside a module every
    test makes the state it needs, so the tests run alone and in any order."""
    here = Path(__file__).parent
    for item in items:
        if Path(str(item.fspath)).is_relative_to(here):
            item.add_marker(pytest.mark.browser)
            item.add_marker(pytest.mark.integration)


def _newest_source() -> float:
    """mtime of the newest file the bundle is built from (sources, page, build config, packages)."""
    files = [p for p in (WEB_DIR / "src").rglob("*") if p.is_file()]
    files += [WEB_DIR / n for n in ("index.html", "vite.config.js", "package.json", "package-lock.json")]
    return max(p.stat().st_mtime for p in files if p.exists())


@pytest.fixture(scope="session")
def dashboard_dist() -> Path:
    """The dashboard's test build (``npm run build:test``: the page with the ``window.dmpCoach``
    test hook, in client_web/dist-test, which every ``Stack``'s API serves), rebuilt here when it
    is missing or older than any of its sources (so ``pytest`` without ``make`` never tests a
    stale bundle)."""
    index = TEST_DASHBOARD / "index.html"
    if not index.exists() or index.stat().st_mtime < _newest_source():
        npm = shutil.which("npm")
        if npm is None:
            _unavailable("client_web/dist-test is missing or stale and npm is not installed")
        installed = WEB_DIR / "node_modules" / ".package-lock.json"
        lock = WEB_DIR / "package-lock.json"
        if not installed.exists() or installed.stat().st_mtime < lock.stat().st_mtime:
            subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=WEB_DIR, check=True)
        subprocess.run([npm, "run", "build:test"], cwd=WEB_DIR, check=True)
    return index.parent


@pytest.fixture(scope="session")
def browser():
    if not Path(CHROMIUM).exists():
        _unavailable(f"Chromium not found at {CHROMIUM} (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:  # pragma: no cover - playwright is a test dependency
        _unavailable("the playwright Python package is not installed")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory, dashboard_dist):
    """Router, service, API and one simulated planar3 robot ``r1``."""
    with Stack(tmp_path_factory.mktemp("browser-stack")) as s:
        s.start_sim("planar3", "r1")
        yield s


@pytest.fixture(scope="session")
def screenshot():
    """``screenshot(page, name)`` saves artifacts/screenshots/<name>.png (not committed)."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)

    def take(page, name: str, full_page: bool = False) -> Path:
        path = SCREENSHOTS / f"{name}.png"
        # waited for, not a pass/fail: a loaded 2-core machine rendering a Meshcat scene in
        # software (SwiftShader) has taken over 30 s, Playwright's default, for one screenshot
        page.screenshot(path=str(path), full_page=full_page, timeout=SCREENSHOT_TIMEOUT_MS)
        return path

    return take


class ConsoleLog:
    """Console messages and uncaught page errors of one page."""

    def __init__(self, page):
        #: (type, text, url): the url is where the message came from; for Chromium's "Failed to
        #: load resource" it is the request's, so a test can tell which request failed
        self.messages: list[tuple[str, str, str]] = []
        page.on("console", lambda m: self.messages.append((m.type, m.text, (m.location or {}).get("url", ""))))
        page.on("pageerror", lambda e: self.messages.append(("pageerror", str(e), "")))

    def errors(self) -> list[str]:
        return [
            f"{t}: {text}" + (f" ({url})" if url else "")
            for t, text, url in self.messages
            if t in ("error", "pageerror")
        ]

    def clear(self) -> None:
        self.messages.clear()
