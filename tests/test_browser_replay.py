"""The replay view in a real browser: open a short logged session, play it, seek by the
timeline and by an event, and keep three screenshots (tests/artifacts/screens/replay_*.png)."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import pytest
from conftest import need_browser, wait_for
from replay_fixtures import offroad_log

from hitl_app.gui.playback import Recording
from hitl_app.gui.replay_view import ReplayView

SCREENS = Path(__file__).parent / "artifacts" / "screens"
WHATIF = ["game.Q_g=[200, 1, 3]"]


@pytest.fixture(scope="module")
def view(tmp_path_factory):
    need_browser()
    rec = Recording.read(offroad_log(tmp_path_factory.mktemp("replay")), WHATIF)
    v = ReplayView(rec)
    loop = asyncio.new_event_loop()
    started = threading.Event()

    def main() -> None:
        asyncio.set_event_loop(loop)
        loop.run_until_complete(v.start())
        started.set()
        loop.run_forever()

    th = threading.Thread(target=main, name="replay-view", daemon=True)
    th.start()
    assert started.wait(20), "the replay view did not start"
    yield v
    asyncio.run_coroutine_threadsafe(v.stop(), loop).result(10)
    loop.call_soon_threadsafe(loop.stop)
    th.join(10)


def _state(page) -> dict:
    return page.evaluate("window.__replayState || null") or {}


def _scene_tick(page) -> int:
    """The tick whose scene the frame drew last (static/view-probe.js)."""
    for f in page.frames:
        if "/view" in f.url:
            return int(f.evaluate("window.__hitlProbe ? window.__hitlProbe.tick : -1"))
    return -1


def _car_colour(page) -> str:
    """The vehicle's colour as the scene's frame has it (its three.js material)."""
    js = """() => { const m = window.__viserMutable;
      const o = m && m.nodeRefFromName && m.nodeRefFromName["/car"]; let c = "";
      if (o) o.traverse((x) => {
        if (x.material && x.material.color) c = x.material.color.getHexString(); });
      return c; }"""
    for f in page.frames:
        if "/view" in f.url:
            return str(f.evaluate(js))
    return ""


def _frames_pass(page, n: int = 3) -> None:
    """Let the scene's frame draw ``n`` more animation frames (a software renderer on a busy
    machine draws a few a second: a screenshot right after a change can show the last one)."""
    frame = next(f for f in page.frames if "/view" in f.url)
    frame.evaluate(
        "() => { if (window.__shots === undefined) { window.__shots = 0;"
        " const f = () => { window.__shots += 1; requestAnimationFrame(f); };"
        " requestAnimationFrame(f); } }"
    )
    n0 = frame.evaluate("window.__shots")
    wait_for(lambda: frame.evaluate("window.__shots") >= n0 + n, what=f"{n} frames drawn")


def test_replay_page_plays_seeks_and_shows_the_off_road_moment(view, browser):
    SCREENS.mkdir(parents=True, exist_ok=True)
    rec = view.rec
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    try:
        page.goto(view.url, timeout=15_000)
        page.frame_locator("#view").locator("canvas").first.wait_for(timeout=20_000)
        wait_for(lambda: _state(page).get("k") == 0, what="the page's first state")
        wait_for(lambda: _scene_tick(page) == 0, what="the scene drawing tick 0")
        assert "what-if: game.Q_g=[200, 1, 3]" in page.locator("#whatif").inner_text()
        assert page.locator(".ev").count() == len(rec.events) >= 4
        _frames_pass(page)
        page.screenshot(path=str(SCREENS / "replay_1_start.png"))

        page.locator(".speeds button", has_text="0.5\u00d7").click()
        wait_for(lambda: _state(page).get("speed") == 0.5, what="the speed")
        page.locator("#play").click()
        wait_for(lambda: _state(page).get("t", 0) >= 0.8, what="play")
        st = _state(page)
        assert st["playing"] or st["t"] == rec.t[-1]  # (a very slow machine: at the end)
        page.screenshot(path=str(SCREENS / "replay_2_playing.png"))
        page.locator("#play").click()  # pause
        wait_for(lambda: not _state(page).get("playing", True), what="the pause")
        t_paused = _state(page)["t"]
        page.wait_for_timeout(300)
        assert _state(page)["t"] == t_paused  # paused: the clock stands

        # seek by the timeline: a click where the vehicle is off the road
        i0 = int(rec.off_road.argmax())
        t_off = float(rec.t[i0]) + 0.4
        box = page.locator("#timeline").bounding_box()
        x = box["x"] + 8 + (box["width"] - 16) * t_off / rec.duration_s
        page.mouse.click(x, box["y"] + box["height"] / 2)
        wait_for(lambda: abs(_state(page).get("t", -9) - t_off) < 0.1, what="the seek")
        st = _state(page)
        assert st["readout"]["off_road"] and not st["playing"]
        wait_for(lambda: _scene_tick(page) == st["k"], what="the scene drawing the sought tick")
        wait_for(lambda: _car_colour(page) == "c8102e", what="the vehicle drawn red (off road)")
        assert page.locator("#offroad").is_visible()
        assert "off road" in page.locator("#readout").inner_text()
        assert page.locator(".ev.now").inner_text().find("off road") >= 0  # the event at hand
        _frames_pass(page)
        page.screenshot(path=str(SCREENS / "replay_3_offroad.png"))

        # an event in the list seeks to its tick
        back = next(e for e in rec.events if e["text"] == "back on the road")
        page.locator(".ev", has_text="back on the road").click()
        wait_for(lambda: _state(page).get("k") == back["tick"], what="the event's tick")
        assert not _state(page)["readout"]["off_road"]
        wait_for(lambda: _car_colour(page) == "2b2b2b", what="the vehicle drawn dark again")
        assert not page.locator("#offroad").is_visible()
    finally:
        ctx.close()
