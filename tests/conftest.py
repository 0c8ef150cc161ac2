"""What every test file shares: the test tiers and the browser fixtures.

Tiers (markers registered in ``pyproject.toml``, run with ``--strict-markers``):

- ``browser``: a test that drives Debian's Chromium. Every test that takes the ``browser``
  fixture is marked here, so a new browser test cannot land in the fast tier by mistake; a
  test that starts Chromium itself (the gui bench's) says so with ``pytest.mark.browser``.
- ``slow``: builds, installs or runs real-time sessions or whole studies for tens of seconds
  without a browser; marked in its file.

``python -m pytest -q -m "not browser"`` is the developer's fast path; CI runs everything.

Browser fixtures: :func:`need_browser` (skip without Chromium or Playwright, fail on CI),
the module-scoped ``browser`` (one Chromium per test file, launched with the bench's flags),
:func:`wait_for` (a timeout names what it waited for and, in a serve test, the app's state),
and an autouse teardown that ends a session a failed test left running.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from hitl_app.bench.gui import CHROMIUM as CHROMIUM_PATH
from hitl_app.bench.gui import CHROMIUM_ARGS

CHROMIUM = Path(CHROMIUM_PATH)
_CURRENT_APP: list = []  # the ServeApp of the running test, for wait_for's message


def pytest_collection_modifyitems(items) -> None:
    for item in items:
        if "browser" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.browser)


def need_browser() -> None:
    """Skip (fail on CI, ``CI`` set) without Playwright or Debian's Chromium."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        why = "playwright is not installed (pip install playwright)"
    else:
        if CHROMIUM.exists():
            return
        why = f"{CHROMIUM} missing (apt-get install chromium)"
    if os.environ.get("CI"):
        pytest.fail(f"browser tests need a browser on CI: {why}")
    pytest.skip(why)


def _describe(app) -> str:
    snap = app.session.snapshot if app.session is not None else None
    return (
        f"; phase {app.conductor.state.phase}, snapshot {snap},"
        f" presence {app.presence.describe()}, notes {list(app.conductor.state.notes)}"
    )


def wait_for(cond, timeout: float = 20.0, what: str = "condition") -> None:
    """Poll ``cond`` every 50 ms until it is true; after ``timeout`` s an AssertionError that
    names ``what`` (and the serve app's phase, snapshot, presence and notes)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return
        time.sleep(0.05)
    state = _describe(_CURRENT_APP[0]) if _CURRENT_APP else ""
    raise AssertionError(f"timed out after {timeout} s waiting for {what}{state}")


@pytest.fixture(scope="module")
def browser():
    need_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, timeout=30_000)
        yield b
        b.close()


@pytest.fixture(autouse=True)
def _no_session_left(request):
    """A test that fails mid-session leaves no session running into the next one."""
    app = request.getfixturevalue("app") if "app" in request.fixturenames else None
    serving = app is not None and hasattr(app, "conductor")
    _CURRENT_APP[:] = [app] if serving else []
    yield
    if serving and app.active:
        app.call(app.abort)
        wait_for(lambda: not app.active, what="the failed test's session to end")
    _CURRENT_APP.clear()
