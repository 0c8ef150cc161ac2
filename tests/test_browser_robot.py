"""A robot participant in the browser, and every screen of the participant's page.

The robot steers through the real page (the page server's wrapper page in Debian's Chromium)
with nothing but what the page shows a person: the readout "Tip to target: 0.23 m left of
it". The only thing it assumes is the sign convention: a right input moves the tip right.
It sends one device per run, as a person would: the arrow keys, a drag of the page's slider
(real mouse events, through the DevTools protocol), a gamepad's stick (a fake pad behind
``navigator.getGamepads``). The automation is on (the adaptive condition). The session's log
then says how well it tracked: the tip's RMS deviation and whether the vehicle stayed on the
road. The same robot with its sign flipped fails the same check: the direction holds end to
end, device to drawn pixels to the participant's correction.

The screens (instructions, countdown, running, pause, break, end, waiting) are written to
``tests/artifacts/screens/`` as PNGs, and the view is checked to hold nothing but viser's
canvas (no panel, settings or scene tree to reach) and to take no clicks.
"""

from __future__ import annotations

import io
import re
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import need_browser, wait_for
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from hitl_app.config import apply_overrides, load_preset
from hitl_app.log.reader import read_session
from hitl_app.serve.app import ServeApp, ServeOptions
from hitl_app.study.runner import SessionSettings

SCREENS = Path(__file__).parent / "artifacts" / "screens"
VIEWPORT = {"width": 960, "height": 600}  # the screens: their pixels are read
# the robot reads only the page's readout, never the scene's pixels: a small window at a low
# pixel ratio costs the software renderer (SwiftShader) a fraction of the CPU
TRACK_VIEWPORT, TRACK_DPR = {"width": 640, "height": 400}, 0.5
FAKE_GAMEPAD = """
window.__axis = 0;
navigator.getGamepads = () => [{id: "robot pad", index: 0, connected: true,
  axes: [window.__axis, 0, 0, 0], buttons: [{value: 0, pressed: false}]}];
"""
# The automation is on, in the offline Nash design ("fixed"), for the screens and the
# flipped robot; the robot also tracks in the adaptive condition, and the vehicle must stay on
# the road there too. (Earlier, before the guard of issue 10, a participant who only tracks
# the tip, the robot, left the road once in three adaptive gamepad runs, max |d_v| 1.5-2.7 m.)
CONDITION = "fixed"
# The robot's runs, one per device, are in the adaptive condition: the page and the devices
# are the same in both, and the fixed condition is the screens', the flipped robot's and the
# missed end's. (Until 2026-12-22 each device also ran fixed: a minute of the suite's ten.
# In that day's whole-file runs no fixed run failed where its adaptive one passed, but for
# the slider's press on the end card, which could hit either: COVER now tests it in every
# slider run.)
ROBOT_CONDITION = "adaptive"
# One robot run per device. 17 s holds the hardest part of the track for it: in 30 s runs
# (keyboard, slider, gamepad, twice each) the tip's largest error came at 3.4 s (the first
# reference step) and the vehicle's largest swing at 14.6-17.0 s (the first bend); the RMS
# of the first 20 s was 0.052-0.072 m against 0.050-0.068 m over 30 s. (20 s until
# 2026-12-22: the whole suite was at ten minutes.)
RUN_S = 17.0
FLIPPED_S = 10.0  # flipped, the tip's RMS is 0.70 m at 10 s (0.43 m at 8 s): far past the bar
RMS_BAR_M = 0.3  # the bar; a good robot reaches 0.05-0.10 m (see test_robot_...)
ROAD_HALF_M = 1.75  # the paper preset's road: 3.5 m wide


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    need_browser()
    cfg = apply_overrides(load_preset("paper"), ["live.countdown_s=3", "live.pause_grace_s=5"])
    opts = ServeOptions(
        config=cfg,
        port=0,
        console_port=0,
        page_port=0,
        sessions_dir=tmp_path_factory.mktemp("robot"),
        autostart=False,
    )
    a = ServeApp(opts)
    th = a.run_in_thread()
    yield a
    a.stop_threadsafe("tests done")
    th.join(15)


def use_countdown(app, seconds: float) -> None:
    """The countdown of the sessions started from now on (the app reads its options' config
    at each start): the screens test shows it, the robot runs need not wait for it."""
    app.opts.config = apply_overrides(app.opts.config, [f"live.countdown_s={seconds:g}"])


# every title the page's screen shows, in order (a MutationObserver on it)
TITLES = """() => {
  window.__titles = [];
  const t = document.getElementById('s-title');
  const note = () => {
    const hidden = document.getElementById('screen').style.display === 'none';
    const v = hidden ? '(scene)' : t.textContent;
    if (window.__titles[window.__titles.length - 1] !== v) window.__titles.push(v);
  };
  new MutationObserver(note).observe(document.body, {subtree: true, childList: true,
    characterData: true, attributes: true, attributeFilter: ['style']});
}"""


def open_page(browser, app, *, gamepad=False, viewport=VIEWPORT, dpr=0.75):
    ctx = browser.new_context(viewport=viewport)
    if gamepad:
        ctx.add_init_script(FAKE_GAMEPAD)
    page = ctx.new_page()
    # a fixed pixel ratio keeps the software renderer's frames short on a loaded machine
    page.goto(app.urls["participant"] + f"?dpr={dpr:g}", timeout=15_000)
    page.frame_locator("#view").locator("canvas").first.wait_for(timeout=30_000)
    wait_for(lambda: app.presence.socket.participant is not None, what="the page's socket")
    wait_for(lambda: app.presence.view.participant is not None, what="the scene's client")
    page.screenshot()  # the first frame (shader set-up) is slow: not in a session
    return ctx, page


@pytest.fixture(scope="module")
def track_page(app, browser):
    """One participant page for the robot's runs, one session after another as on a study
    day (the screens test opens its own, and a later connection). It has the fake gamepad,
    at rest unless the robot holds it: the keyboard and slider runs check that only their
    own device reaches the log."""
    use_countdown(app, 0.0)
    ctx, page = open_page(browser, app, gamepad=True, viewport=TRACK_VIEWPORT, dpr=TRACK_DPR)
    yield page
    ctx.close()


def settings(device: str, duration: float, condition: str = CONDITION) -> SessionSettings:
    return SessionSettings(
        participant="R01",
        study="robot",
        preset="paper",
        scenario="paper",
        condition=condition,
        duration_s=duration,
        device=device,
        simulated=False,
        block="trial",
        trial=1,
        trials=3,
    )


def start(
    app, page, device: str, duration: float, *, shots: dict | None = None, condition=CONDITION
) -> None:
    """Start a session as the experimenter does; press Start on the instructions if shown."""
    app.call(lambda: app.start(settings(device, duration, condition)))
    wait_for(
        lambda: app.conductor.on_ready is not None or app.busy, what="the session or instructions"
    )
    if app.conductor.on_ready is not None:
        button = page.locator("#s-button")
        button.wait_for(state="visible", timeout=10_000)
        if shots is not None:
            shots["instructions"] = page.screenshot(path=str(SCREENS / "instructions.png"))
            assert "target" in page.locator("#s-text").inner_text()  # what to track
        button.click()
    if shots is not None:
        wait_for(lambda: app.conductor.state.phase == "countdown", what="the countdown")
        page.locator("#s-big").wait_for(state="visible", timeout=10_000)
        shots["countdown"] = page.screenshot(path=str(SCREENS / "countdown.png"))
        # the card leaves the controls free: a knob taken during the countdown is held
        below = page.evaluate(
            "(() => { const e = document.elementFromPoint(innerWidth / 2, innerHeight - 44);"
            " return e ? e.id || e.className : null; })()"
        )
        assert below not in ("screen", "card", None), below
    wait_for(
        lambda: app.session is not None and app.session.snapshot.state == "running",
        what="the session to run",
    )


def end(app) -> Path:
    wait_for(lambda: not app.active, timeout=RUN_S + 20, what="the session's end")
    return app.session.path


_READOUT = re.compile(r"([0-9]+\.[0-9]+) m(?: (left|right) of it)?")


class Robot:
    """A participant that sees only the page's readout and assumes only the sign convention.

    The readout says how far the tip is from its target and on which side. The robot pushes
    its control towards the target: the tip right of it, push left (``flip`` pushes the
    other way). Proportional for the slider and the stick; for the keys, hold the key while
    the push it wants is more than a quarter of full (the page's keys ramp).
    """

    KP = 3.0  # full deflection per 0.33 m

    def __init__(self, page, device: str, *, flip: bool = False) -> None:
        self.page, self.device, self.sign = page, device, -1.0 if flip else 1.0
        self.held: str | None = None
        self.cdp = None
        self.looks = self.reads = 0  # readouts looked at, and those that said where the tip is
        self.pressed_on: str | None = None  # the slider's press: the element it landed on
        if device == "slider":
            # the page shows the slider once it is told the device: after another device's
            # run on the same page, that can come a moment after the session runs
            # (visible, then laid out: the box can still be None a moment after, when the
            # page re-renders its controls as the session starts)
            box = None
            for _ in range(100):
                page.locator("#steer").wait_for(state="visible", timeout=10_000)
                box = page.locator("#steer").bounding_box()
                if box is not None:
                    break
                page.wait_for_timeout(100)
            assert box is not None, "the slider is shown but has no box after 10 s"
            self.y = box["y"] + box["height"] / 2
            self.x0 = box["x"] + box["width"] / 2
            self.half = box["width"] / 2 - 24  # the thumb's centre reaches the ends
            self.cdp = page.context.new_cdp_session(page)
            self._mouse("mouseMoved", self.x0, 0)
            self.pressed_on = page.evaluate(
                f"(() => {{ const e = document.elementFromPoint({self.x0}, {self.y});"
                " return e ? e.id || e.className : null; })()"
            )
            self._mouse("mousePressed", self.x0, 1)

    def _mouse(self, kind: str, x: float, buttons: int) -> None:
        # real mouse events without Playwright's drag bookkeeping (it waits on every frame,
        # the scene's too)
        self.cdp.send(
            "Input.dispatchMouseEvent",
            {"type": kind, "x": x, "y": self.y, "button": "left", "buttons": buttons,
             "clickCount": 1},
        )  # fmt: skip

    def position(self) -> float | None:
        """The tip's position relative to its target as the page says it, m, right positive."""
        self.looks += 1
        m = _READOUT.search(self.page.inner_text("#dev"))
        if m is None:
            return None
        self.reads += 1
        return float(m.group(1)) * (-1.0 if m.group(2) == "left" else 1.0)

    def act(self, push: float) -> None:
        """Push the control: ``push`` in [-1, 1], right positive."""
        push = max(-1.0, min(1.0, push))
        if self.device == "gamepad":
            self.page.evaluate(f"window.__axis = {push:.4f}")
        elif self.device == "slider":
            self._mouse("mouseMoved", self.x0 + push * self.half, 1)
        else:
            want = "ArrowRight" if push > 0.25 else "ArrowLeft" if push < -0.25 else None
            if want != self.held:
                if self.held is not None:
                    self.page.keyboard.up(self.held)
                if want is not None:
                    self.page.keyboard.down(want)
                self.held = want

    def steer(self, app, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end and app.active:
            t0 = time.monotonic()
            e = self.position()
            if e is not None:
                self.act(self.sign * -self.KP * e)
            time.sleep(max(0.0, 0.04 - (time.monotonic() - t0)))
        self.release()

    def release(self) -> None:
        if self.device == "slider" and self.cdp is not None:
            self._mouse("mouseReleased", self.x0, 0)
        elif self.device == "keyboard" and self.held is not None:
            self.page.keyboard.up(self.held)
            self.held = None
        elif self.device == "gamepad":
            self.page.evaluate("window.__axis = 0")


def tracking(path: Path) -> dict:
    """How the session went, from its log: the tip's RMS deviation, the vehicle's largest
    distance from the centre line, the off-road events."""
    data = read_session(path)
    x = np.asarray(data.arrays("/plant/state")["x"], dtype=float)
    events = [m["message"] for m in data.messages["/events"]]
    return {
        "rms_d_m": float(np.sqrt(np.mean(x[:, 0] ** 2))),
        "max_d_v": float(np.max(np.abs(x[:, 1]))),
        "off_road": [e for e in events if e.startswith("off road")],
        "input_lost": [e for e in events if e.startswith("input lost")],
        "ticks": len(x),
        "device": sorted(set(data.arrays("/input/raw")["device"])),
        "steered": float(np.mean(np.abs(np.asarray(data.arrays("/input/raw")["u_h"])) > 1e-3)),
        "reason": data.end["reason"],
        "condition": data.config.get("controller", {}).get("mode"),
        "designs": len(data.messages.get("/design", [])),
        "accepted": sum(bool(m.get("accepted")) for m in data.messages.get("/design", [])),
    }


def passes(r: dict) -> bool:
    """The issue's check: tip RMS deviation below the bar and the vehicle on the road."""
    return r["rms_d_m"] < RMS_BAR_M and r["max_d_v"] < ROAD_HALF_M and not r["off_road"]


# --------------------------------------------------------------------------- pixels
def _colour_xy(png: bytes, rgb, tol: int = 40, *, mask=None, box=None):
    """Mean (x, y) (px) of the pixels within ``tol`` of ``rgb`` in a screenshot (inside
    ``box`` = (x0, y0, x1, y1), outside ``mask``), or None if there are fewer than 5."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    hit = np.all(np.abs(img - np.array(rgb)) <= tol, axis=-1)
    if mask is not None:
        hit &= ~mask[: hit.shape[0], : hit.shape[1]]
    if box is not None:
        x0, y0, x1, y1 = box
        keep = np.zeros_like(hit)
        keep[y0:y1, x0:x1] = True
        hit &= keep
    ys, xs = np.nonzero(hit)
    return (float(xs.mean()), float(ys.mean())) if len(xs) >= 5 else None


def _view_clip(page) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """The scene's box (x0, y0, x1, y1) in page pixels and a mask of the page's own boxes
    drawn over it (label, readout, legend): the pixels left are the frame's."""
    v = page.locator("#view").bounding_box()
    mask = np.zeros((VIEWPORT["height"], VIEWPORT["width"]), dtype=bool)
    for sel in ("#label", "#dev", "#offroad", "#legend"):
        b = page.locator(sel).bounding_box()
        if b is not None:
            mask[
                int(b["y"]) : int(b["y"] + b["height"]) + 2,
                int(b["x"]) : int(b["x"] + b["width"]) + 2,
            ] = True
    return mask, (int(v["x"]), int(v["y"]), int(v["x"] + v["width"]), int(v["y"] + v["height"]))


def _drawn_dx(png: bytes, clip) -> float | None:
    """The drawn tip's x minus its target ring's, px (right positive), from a screenshot. The
    ring is read below the tip's centre only: above it the target's preview line starts."""
    mask, (x0, y0, x1, y1) = clip
    tip = _colour_xy(png, TIP_RGB, mask=mask, box=(x0, y0, x1, y1))
    if tip is None:
        return None
    ty = int(round(tip[1]))
    target = _colour_xy(png, TARGET_RGB, mask=mask, box=(x0, ty + 4, x1, min(ty + 40, y1)))
    return None if target is None else tip[0] - target[0]


def _side_on_screen(page, robot, clip, name: str) -> tuple[float, float] | None:
    """(readout m, drawn px) for a screenshot taken while the readout stayed on one side of
    the target, clearly (the frame is drawn later than the page's own readout)."""
    last = None
    for _ in range(10):
        e0 = robot.position()
        png = page.screenshot(path=str(SCREENS / f"{name}.png"))
        e1 = robot.position()
        if e0 is not None and e1 is not None and min(abs(e0), abs(e1)) > 0.06 and e0 * e1 > 0:
            dx = _drawn_dx(png, clip)
            if dx is not None:
                last = (e1, dx)
                # a frame clearly off the target answers; one still on it may be an older
                # frame (software WebGL under load draws a few a second): look again
                if abs(dx) >= 3.0:
                    return last
    return last


TIP_RGB = (23, 70, 209)  # participant.py _COL_TIP, as drawn (lit from above: within tol)
TARGET_RGB = (240, 90, 0)  # _COL_REF
ROAD_RGB, CAR_RGB = (160, 165, 172), (33, 33, 33)  # as drawn


# --------------------------------------------------------------------------- the tests
def test_every_screen_and_the_view_holds_only_the_scene(app, browser):
    SCREENS.mkdir(parents=True, exist_ok=True)
    shots: dict = {}
    use_countdown(app, 3.0)
    ctx, page = open_page(browser, app, gamepad=True)
    try:
        shots["waiting"] = page.screenshot(path=str(SCREENS / "waiting.png"))
        assert page.locator("#s-title").inner_text() == "Please wait"
        page.evaluate(TITLES)
        start(app, page, "gamepad", 40.0, shots=shots)
        # the screens in the order the page showed them: none between Start and the countdown
        seen = page.evaluate("window.__titles")
        # one "Please wait" at most before the instructions (the page opened on it)
        assert seen[: seen.index("How the task works")].count("Please wait") <= 1, seen
        after = seen[seen.index("How the task works") + 1 :]
        assert after and "Please wait" not in after, seen
        assert after[0] == "Get ready", seen
        page.locator("#screen").wait_for(state="hidden", timeout=10_000)
        # the frame: viser's canvas and nothing else, and it takes no clicks
        visible = (
            page.frame_locator("#view")
            .locator("body")
            .evaluate(
                """() => [...document.querySelectorAll('body *')]
                 .filter((e) => getComputedStyle(e).visibility !== 'hidden')
                 .map((e) => e.tagName + ' ' + (e.innerText || '').slice(0, 30))"""
            )
        )
        visible = [v for v in visible if not v.startswith("CANVAS")]
        assert visible == [], visible
        hit = page.evaluate("document.elementFromPoint(480, 200).id || document.elementFromPoint"
                            "(480, 200).tagName")  # fmt: skip
        assert hit != "view", "a click on the scene would reach viser's page"
        assert page.locator("#legend").is_visible() and page.locator("#dev").is_visible()
        time.sleep(1.0)
        shots["running"] = png = page.screenshot(path=str(SCREENS / "running.png"))
        clip = _view_clip(page)
        assert _drawn_dx(png, clip) is not None, "the tip or its target is not on the screen"
        # the legend leaves the road and the vehicle free: beside it and below it, the road's
        # and the vehicle's pixels all lie right of its box
        lg = page.locator("#legend").bounding_box()
        x1, y1 = int(lg["x"] + lg["width"]) + 2, int(lg["y"] + lg["height"]) + 2
        own = np.zeros((VIEWPORT["height"], VIEWPORT["width"]), dtype=bool)
        own[:y1, :x1] = True  # the legend's own swatches and words
        for rgb in (ROAD_RGB, CAR_RGB):
            spot = _colour_xy(png, rgb, 12, mask=own, box=(0, int(lg["y"]), x1 + 40, y1 + 60))
            assert spot is None, f"{rgb} at {spot}: under or against the legend {lg}"
        robot = Robot(page, "gamepad")
        for push in (0.8, -0.8):
            # right on the stick moves the tip right at once (the automation then answers).
            # The target moves too: a reference step at the same moment can carry the
            # readout the other way, so up to three tries (a flipped sign fails all three)
            tries = []
            for _ in range(3):
                e0 = robot.position()
                page.evaluate(f"window.__axis = {push}")
                seen, t_end = [], time.monotonic() + 1.0
                while time.monotonic() < t_end and (not seen or abs(seen[-1] - e0) < 0.03):
                    seen.append(robot.position())
                tries.append((e0, seen))
                if (seen[-1] - e0) * push > 0:
                    break
                page.evaluate("window.__axis = 0")
                time.sleep(1.5)
            assert (seen[-1] - e0) * push > 0, f"stick {push:+}: readout, then: {tries}"
            # and the tip is drawn on the side the readout says (its pixels, in the frame)
            got = _side_on_screen(page, robot, clip, f"stick_{'right' if push > 0 else 'left'}")
            assert got is not None, "the tip never stayed clearly off its target"
            e, dx = got
            assert e * dx > 0 and abs(dx) >= 3.0, f"readout {e:+.2f} m, drawn {dx:+.1f} px"
            page.evaluate("window.__axis = 0")
            time.sleep(1.5)
        app.call(app.pause)
        page.locator("#s-title", has_text="Paused").wait_for(timeout=10_000)
        shots["paused"] = page.screenshot(path=str(SCREENS / "paused.png"))
        app.call(app.resume)
        page.locator("#screen").wait_for(state="hidden", timeout=10_000)
        app.call(app.abort)
        page.locator("#s-title", has_text="Thank you").wait_for(timeout=10_000)
        shots["end"] = page.screenshot(path=str(SCREENS / "end.png"))
    finally:
        ctx.close()
        if app.active:  # a failed check must not leave its session to the next test
            app.call(app.abort)
            wait_for(lambda: not app.active, timeout=20, what="the aborted session's end")
    # a later connection: the waiting screen, not the last one's "Thank you"
    ctx, page = open_page(browser, app)
    try:
        page.locator("#s-title", has_text="Please wait").wait_for(timeout=10_000)
        shots["waiting_later"] = page.screenshot(path=str(SCREENS / "waiting_later.png"))
        app.call(app.show_break)
        page.locator("#s-title", has_text="Break").wait_for(timeout=10_000)
        shots["break"] = page.screenshot(path=str(SCREENS / "break.png"))
        app.call(lambda: setattr(app, "phase", "idle"))
    finally:
        ctx.close()
    for name in ("instructions", "countdown", "running", "paused", "break", "end", "waiting"):
        assert (SCREENS / f"{name}.png").stat().st_size > 5_000, name


# A card over the whole page, as the last session's end card still is for a moment at the
# next one's start (the page's device comes before its screen): a participant who takes the
# knob then presses the card. Once it goes, the button held over the slider is the drag. Until
# the page took that, the slider was dead for the whole session under the held press: in
# whole-file runs the robot's press landed on the end card in 3 of 5 adaptive slider runs
# (steered 0.0, the tip left to the automation: RMS 0.167 m), in both slider runs of one.
COVER = {"title": "Please wait", "text": "", "button": None}


def press_on_a_cover(app, page) -> Robot:
    """The slider robot's press, on COVER over the running session; then the card goes. A
    page message of the session's start can still come after the card and take it away
    before the press (one run in a whole suite): then the card is sent again, up to 5 times."""
    for _ in range(5):
        app.call(lambda: app.router.page_send(dict(app.participant.page_state(), screen=COVER)))
        try:
            page.locator("#screen").wait_for(state="visible", timeout=2_000)
        except PlaywrightTimeout:
            continue
        robot = Robot(page, "slider")
        if robot.pressed_on == "screen":
            app.call(lambda: app.router.page_send(app.participant.page_state()))
            return robot
        robot.release()
    raise AssertionError("the slider's press never landed on the card over the page")


@pytest.mark.parametrize("device", ["keyboard", "slider", "gamepad"])
def test_robot_participant_tracks_through_the_page(app, track_page, device):
    condition = ROBOT_CONDITION
    start(app, track_page, device, RUN_S, condition=condition)
    try:
        robot = (
            press_on_a_cover(app, track_page) if device == "slider" else Robot(track_page, device)
        )
        if device == "slider":  # the knob, pressed (not the tip's blue)
            SCREENS.mkdir(parents=True, exist_ok=True)
            track_page.screenshot(path=str(SCREENS / "slider.png"))
        if device == "slider":
            # under the press, a page message whose copy of the device is older (as the
            # display thread once sent at a session's start, before the new device): the
            # page takes its device from the "device" messages alone, and the drag lives on
            stale = dict(app.participant.page_state(), device="none")
            app.call(lambda: app.router.page_send(stale))
        robot.steer(app, RUN_S + 5)
        r = tracking(end(app))
    finally:  # a failed run must not leave its session to the next device's run on this page
        if app.active:
            app.call(app.abort)
            wait_for(lambda: not app.active, timeout=20, what="the aborted session's end")
    print(
        f"robot {device}, {condition}: {r} ({robot.reads} of {robot.looks} looks read"
        + (f", the slider pressed on #{robot.pressed_on})" if robot.pressed_on else ")")
    )
    assert r["reason"] == "completed" and r["device"] == [device]
    assert r["condition"] == condition
    assert r["ticks"] >= int(RUN_S * 25) - 1
    # the page said where the tip is when the robot looked (up to 25 looks a second: 16-19 at
    # a load of 3-8, 3 at 14; how often is the machine's business, not the page's)
    assert robot.looks >= 2 * RUN_S and robot.reads >= 0.9 * robot.looks, robot.looks
    assert passes(r), r
    # the device steered: with no input at all the tracking check passes too (tip RMS
    # 0.17 m, vehicle 1.74 m off centre, on the road: the automation), so it proves nothing
    # alone; a dead slider drag (the page's controls switched under the press at a session's
    # start) passed it. u_h is not 0 in 17-21 % of the ticks with the keys (held only for a
    # push over a quarter), 78-81 % with the slider and the stick; none without input.
    assert r["steered"] >= 0.1, r
    if device == "keyboard":  # 8-14 presses and releases a run: none reads as lost input
        assert r["input_lost"] == [], r["input_lost"]
    # the page measured its own display latency: each steering input, from its change to the
    # frame that drew the first state that took it in (hitl_app/session/display.py)
    data = read_session(app.session.path, topics=["/display"])
    shown = data.messages["/display"]
    meta = data.metadata
    print(
        f"robot {device}: display {meta.get('display.input_to_drawn_ms_p50')} /"
        f" {meta.get('display.input_to_drawn_ms_p95')} ms over {len(shown)} of"
        f" {meta.get('display.inputs')} inputs taken in: {meta.get('display.status')}"
    )
    # most inputs taken in come back drawn (the last second's report can miss the end; a
    # key robot makes 8-24 changes in a run: how many is the robot's business)
    taken = int(meta["display.inputs"])
    assert taken >= 5 and len(shown) >= max(5, 0.75 * taken), (len(shown), taken)
    assert meta["display.status"] == "ok" and int(meta["display.samples"]) == len(shown)
    assert meta["display.unstamped"] == "0"  # every change of the device came numbered
    assert re.search("SwiftShader|llvmpipe", meta["display.renderer"]), meta["display.renderer"]
    for m in shown:  # the stages in order, on one clock (tick: both, see the module)
        assert 0 <= m["input_to_sent"] <= m["input_to_received"] <= m["input_to_drawn"]
        assert m["tick"] <= m["tick_drawn"] and m["arrival_to_tick"] >= 0
    worst = max(m["input_to_drawn"] for m in shown)
    assert float(meta["display.input_to_drawn_ms_max"]) == pytest.approx(worst, abs=0.05)


def test_robot_with_the_sign_flipped_fails_the_same_check(app, track_page):
    start(app, track_page, "gamepad", FLIPPED_S)
    robot = Robot(track_page, "gamepad", flip=True)
    robot.steer(app, FLIPPED_S + 5)
    r = tracking(end(app))
    print(f"flipped robot: {r}")
    assert r["reason"] == "completed"
    assert not passes(r), r
    assert r["rms_d_m"] > RMS_BAR_M  # it fails on the tip alone, not only on the road


def test_a_session_after_one_whose_end_the_frame_did_not_draw_is_measured(app, track_page):
    """The scene's frame stops drawing while a session ends (here its main thread is held
    for 3 s; a hidden tab or a stalled renderer does the same) and takes the next session's
    first ticks in with the last one's. The next session's ticks start again at 0: the page
    must drop the old ones, not wait for them (it did: no /display sample for 200 ticks and a
    readout frozen for 100, the robot's slider runs after other sessions)."""
    first_s, second_s = 4.0, 6.0
    frame = next(f for f in track_page.frames if f is not track_page.main_frame)
    start(app, track_page, "gamepad", first_s)
    wait_for(lambda: app.session.snapshot.k >= int(first_s * 25) - 10, timeout=first_s + 10,
             what="the first session's last ticks")  # fmt: skip
    frame.evaluate("() => { setTimeout(() => { const t = performance.now();"
                   " while (performance.now() - t < 3000) {} }, 0); }")  # fmt: skip
    end(app)
    start(app, track_page, "gamepad", second_s)
    robot = Robot(track_page, "gamepad")
    robot.steer(app, second_s + 5)
    path = end(app)
    r = tracking(path)
    data = read_session(path, topics=["/display"])
    meta, shown = data.metadata, data.messages["/display"]
    print(
        f"after a missed end: {r}, display {len(shown)} of {meta['display.inputs']} inputs,"
        f" p95 {meta['display.input_to_drawn_ms_p95']} ms, {robot.reads} of {robot.looks} read"
    )
    assert r["reason"] == "completed" and passes(r), r
    assert meta["display.status"] == "ok", meta["display.status"]
    assert len(shown) >= 5 and int(meta["display.samples"]) == len(shown)
    probe = frame.evaluate("() => { const p = window.__hitlProbe;"
                           " return {run: p.run, queued: p.queued()}; }")  # fmt: skip
    # the frame's last drawn tick is of this session's run, and it holds nothing of the last
    assert probe["run"] == app.participant.scene.run and probe["queued"] <= 5, probe


# every animation frame in which the tick marker changed: the marker's run and tick and the
# tip, the target ring and the vehicle as the frame's scene holds them (viser's test hook)
PARTS_RECORDER = """() => {
  const rec = []; window.__hitlParts = rec;
  const names = ["/hitl_tick", "/tip", "/reference", "/car"];
  let last = null;
  const f = () => {
    const m = window.__viserMutable;
    const o = m && m.nodeRefFromName && names.map((n) => m.nodeRefFromName[n]);
    if (o && o.every(Boolean)) {
      const key = o[0].position.z + ":" + o[0].position.x;
      if (key !== last) {
        last = key;
        rec.push([o[0].position.z, o[0].position.x,
                  ...o.slice(1).flatMap((n) => [n.position.x, n.position.y, +n.visible])]);
      }
    }
    requestAnimationFrame(f);
  };
  requestAnimationFrame(f);
  return true;
}"""


def test_the_first_running_frame_and_every_other_draws_one_tick_whole(app, track_page):
    """The tip, the target ring and the vehicle of every frame the scene draws are those of
    one tick: the first frame of a session (the start pose, before its first tick, or one of
    the first ticks) has the tip on its ring and off the vehicle, all shown (once it drew the
    tip on the vehicle with no ring), and each frame the state its tick produced (the log's
    next tick; the start pose: the log's first)."""
    frame = next(f for f in track_page.frames if f is not track_page.main_frame)
    assert frame.evaluate(PARTS_RECORDER)
    start(app, track_page, "gamepad", 6.0)  # >= 10 frames at 2 a second
    path = end(app)
    run = app.participant.scene.run
    rec = np.array(frame.evaluate("window.__hitlParts"), dtype=float).reshape(-1, 11)
    rec = rec[rec[:, 0] == run]
    ref = read_session(path, topics=["/track/reference"]).arrays("/track/reference")
    want = {n: np.asarray(ref[n], dtype=float) for n in ("tip", "manipulator_ref", "vehicle")}
    ticks = rec[:, 1].astype(int)
    print(f"frames of the run: {len(rec)}, first tick {ticks[0]}, ticks {len(want['tip'])}")
    # the page drew the session from its start: the start pose, or on a busy machine (3-8
    # frames a second) one of the first ticks, before the first reference step at 3.4 s
    assert len(rec) >= 10 and ticks[0] < 25, ticks[:5]
    first = rec[0]
    assert first[[4, 7, 10]].tolist() == [1.0, 1.0, 1.0]  # tip, ring and vehicle shown
    assert np.hypot(*(first[2:4] - first[8:10])) > 1.0  # the tip is not on the vehicle
    assert np.hypot(*(first[2:4] - first[5:7])) < 0.05  # it starts on its ring
    n = 0
    for row, k in zip(rec, ticks, strict=True):
        if k + 1 >= len(want["tip"]):
            continue
        for col, name in ((2, "tip"), (5, "manipulator_ref"), (8, "vehicle")):
            got, exp = row[col : col + 2], want[name][k + 1]  # the state tick k produced
            assert np.allclose(got, exp, atol=2e-3), (k, name, got, exp)
        n += 1
    assert n >= 9
