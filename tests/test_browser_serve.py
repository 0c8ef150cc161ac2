"""``hitl-app serve`` in a real browser: Debian's Chromium driven by Playwright.

One app (in-process, on its own thread and loop, free ports on 127.0.0.1) and one browser
serve every test; sessions are short. Without /usr/bin/chromium the tests skip, except on CI
(``CI`` set), where they fail.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import need_browser, wait_for
from study_fixtures import TINY_STUDY

from hitl_app.config import apply_overrides, load_preset
from hitl_app.errors import LogFormatError
from hitl_app.log.reader import read_session
from hitl_app.serve.app import ServeApp, ServeOptions
from hitl_app.study.runner import FILE_CHOICE, SessionSettings

ARTIFACTS = Path(__file__).parent / "artifacts"
# No test here reads the scene's pixels: drawn at half the pixel ratio the software renderer
# (SwiftShader, a full core at 1) leaves the CPU to the server and the session under test
DPR = "?dpr=0.5"
FAKE_GAMEPAD = """
window.__axis = 0.6;
navigator.getGamepads = () => [{id: "fake pad", index: 0, connected: true,
  axes: [window.__axis, 0, 0, 0], buttons: [{value: 0, pressed: false}]}];
"""


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    need_browser()
    cfg = apply_overrides(load_preset("paper"), ["live.countdown_s=0", "live.pause_grace_s=0.6"])
    opts = ServeOptions(
        config=cfg,
        port=0,
        console_port=0,
        page_port=0,
        sessions_dir=tmp_path_factory.mktemp("sessions"),
        autostart=False,
        duration_s=30.0,
        instructions=False,  # test_browser_robot.py reads them
    )
    a = ServeApp(opts)
    th = a.run_in_thread()
    yield a
    a.stop_threadsafe("tests done")
    th.join(15)


def _box(page, selector: str) -> dict:
    """The element's box once it is laid out: visible, it can still have none a moment,
    while the page re-renders its controls as the session starts (a loaded machine)."""
    for _ in range(100):
        page.locator(selector).wait_for(state="visible", timeout=10_000)
        box = page.locator(selector).bounding_box()
        if box is not None:
            return box
        page.wait_for_timeout(100)
    raise AssertionError(f"{selector} is shown but has no box after 10 s")


def start(app: ServeApp, device="slider", duration=30.0, block="trial") -> None:
    st = SessionSettings(
        participant="T01",
        study="browser",
        preset="paper",
        scenario="paper",
        condition="adaptive",
        duration_s=duration,
        device=device,
        simulated=False,
        block=block,
        trial=1,
        trials=2,
    )
    app.call(lambda: app.start(st))
    wait_for(
        lambda: app.session is not None and app.session.snapshot.state == "running",
        what="the session to run",
    )


def ticks(app: ServeApp, n: int) -> None:
    """Let the session run ``n`` more ticks (a fixed sleep gives fewer on a loaded machine)."""
    k0 = app.session.snapshot.k
    wait_for(lambda: app.session.snapshot.k >= k0 + n, what=f"{n} more ticks")


def finish(app: ServeApp) -> Path:
    path = app.session.path
    app.call(app.abort)
    wait_for(lambda: not app.active, what="the session to end")
    return path


def open_participant(browser, app, *, init_script=None):
    ctx = browser.new_context(viewport={"width": 800, "height": 520})
    if init_script:
        ctx.add_init_script(init_script)
    page = ctx.new_page()
    page.goto(app.urls["participant"] + DPR, timeout=15_000)
    frame = page.frame_locator("#view")
    frame.locator("canvas").first.wait_for(timeout=20_000)
    wait_for(lambda: app.presence.view.participant is not None, what="the viser client")
    return ctx, page, frame


def _mouse(cdp, kind: str, x: float, y: float, buttons: int) -> None:
    """A real mouse event (DevTools protocol), without Playwright's drag bookkeeping, which
    waits on every frame's renderer, the busy software-rendered scene's too."""
    cdp.send(
        "Input.dispatchMouseEvent",
        {"type": kind, "x": x, "y": y, "button": "left", "buttons": buttons, "clickCount": 1},
    )


def test_participant_page_renders_and_slider_drives_u_h(app, browser):
    ctx, page, frame = open_participant(browser, app)
    try:
        start(app, device="slider")
        box, thumb = _box(page, "#steer"), _box(page, "#thumb")
        assert box["width"] >= 0.9 * 800 and thumb["width"] >= 24 and thumb["height"] >= 24
        time.sleep(1.0)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "participant.png"))
        cdp = ctx.new_cdp_session(page)
        y, x0 = box["y"] + box["height"] / 2, box["x"] + box["width"] / 2
        _mouse(cdp, "mouseMoved", x0, y, 0)
        _mouse(cdp, "mousePressed", x0, y, 1)
        for f in (0.7, 0.9, 1.0):
            _mouse(cdp, "mouseMoved", box["x"] + f * box["width"], y, 1)
        wait_for(lambda: app.session.snapshot.u_h < -0.99, what="u_h from the slider")
        ticks(app, 8)
        _mouse(cdp, "mouseReleased", box["x"] + box["width"], y, 0)
        wait_for(lambda: app.session.snapshot.u_h == 0.0, what="the slider springing back")
        time.sleep(0.2)
        path = finish(app)
    finally:
        ctx.close()
    raw = read_session(path).arrays("/input/raw")
    assert set(raw["device"]) == {"slider"}
    assert raw["u_h"][0] == 0.0
    # full right = full scale x gain 1, and right is u_h < 0 (the tip goes right)
    assert raw["u_h"].min() == pytest.approx(-1.0)
    assert np.sum(raw["u_h"] < -0.99) >= 5
    assert raw["u_h"][-1] == 0.0 and raw["raw"][-1] == 0.0  # released: back to 0


def test_fake_gamepad_drives_u_h_through_the_wrapper_page(app, browser):
    ctx, page, _ = open_participant(browser, app, init_script=FAKE_GAMEPAD)
    try:
        wait_for(lambda: app.presence.socket.participant is not None, what="the wrapper socket")
        start(app, device="gamepad")
        wait_for(lambda: abs(app.session.snapshot.u_h + 0.6) < 1e-12, what="u_h from the pad")
        ticks(app, 25)
        page.evaluate("window.__axis = -0.3")
        wait_for(lambda: abs(app.session.snapshot.u_h - 0.3) < 1e-12, what="the new axis value")
        ticks(app, 12)
        path = finish(app)
    finally:
        ctx.close()
    raw = read_session(path).arrays("/input/raw")
    assert set(raw["device"]) == {"gamepad"}
    u = raw["u_h"]
    assert np.sum(np.abs(u + 0.6) < 1e-12) >= 20 and np.sum(np.abs(u - 0.3) < 1e-12) >= 8
    lat = app.session.latency_ms()
    assert len(lat) > 10 and np.median(lat) < 40.0  # within one tick


def test_arrow_keys_steer_even_after_a_click_on_the_scene(app, browser):
    ctx, page, frame = open_participant(browser, app)
    try:
        wait_for(lambda: app.presence.socket.participant is not None, what="the wrapper socket")
        page.mouse.click(400, 200)  # a click on the scene: the frame takes no clicks
        assert page.evaluate("document.activeElement.id") != "view"
        start(app, device="keyboard")
        page.locator("#k-right").wait_for(state="visible", timeout=5_000)  # the page says so
        page.mouse.click(400, 200)  # the participant clicks on the scene again
        assert page.evaluate("document.activeElement.id") != "view"
        page.keyboard.down("ArrowRight")
        k = app.base.input.keyboard_step  # right: u_h = -k (the tip goes right)
        wait_for(lambda: app.session.snapshot.u_h == -k, what="u_h from the right arrow")
        ticks(app, 8)
        page.keyboard.up("ArrowRight")
        page.keyboard.down("ArrowLeft")
        wait_for(lambda: app.session.snapshot.u_h == k, what="u_h from the left arrow")
        ticks(app, 8)
        page.keyboard.up("ArrowLeft")
        wait_for(lambda: app.session.snapshot.u_h == 0.0, what="u_h back to neutral")
        path = finish(app)
    finally:
        ctx.close()
    raw = read_session(path).arrays("/input/raw")
    assert set(raw["device"]) == {"keyboard"}
    u = raw["u_h"]
    assert np.sum(u == k) >= 5 and np.sum(u == -k) >= 5  # keyboard_step, held
    ramp = (np.abs(u) > 0) & (np.abs(u) < k)
    assert ramp.sum() >= 10  # it ramps (keyboard_rise_per_s, keyboard_fall_per_s), no jumps
    assert np.max(np.abs(np.diff(u))) <= app.base.input.keyboard_fall_per_s * app.base.dt + 1e-9
    assert u[-1] == 0.0


def test_a_key_on_a_slider_session_shows_a_hint_and_logs_it(app, browser):
    """The issue's participant held the arrow keys on the default slider for 70 s: now the
    page says at once which device steers, and the log has the event."""
    ctx, page, _ = open_participant(browser, app)
    try:
        wait_for(lambda: app.presence.socket.participant is not None, what="the wrapper socket")
        start(app, device="slider")
        ticks(app, 5)
        page.keyboard.down("ArrowRight")
        held = time.monotonic()
        hint = page.locator("#wrong-device")
        hint.wait_for(state="visible", timeout=5_000)
        assert (
            hint.inner_text() == "This session uses the slider: drag the bar at the bottom"
            " of the page."
        )
        page.screenshot(path=str(ARTIFACTS / "participant-wrong-device.png"))
        page.keyboard.up("ArrowRight")
        held = time.monotonic() - held
        assert app.session.snapshot.u_h == 0.0  # the keys still do nothing on a slider
        ticks(app, 3)
        path = finish(app)
    finally:
        ctx.close()
    events = [m["message"] for m in read_session(path).messages["/events"]]
    said = sum("used an arrow key, not the session's slider" in e for e in events)
    assert 1 <= said <= 1 + held // 5.0, (held, events)  # once per 5 s of a held key


def test_the_console_fills_1280_by_800(app, browser):
    """The controls docked left with their tabs on one row, the live plots beside them:
    nothing of the window is viser's empty canvas (at 1280 x 800)."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    try:
        page.goto(app.urls["console"], timeout=15_000)
        tabs = [page.get_by_role("tab", name=n, exact=True) for n in
                ("Session", "Study", "Device test", "Recorded sessions")]  # fmt: skip
        tabs[0].wait_for(timeout=20_000)
        page.locator(".uplot").first.wait_for(timeout=20_000)
        time.sleep(1.0)
        ys = {round(t.bounding_box()["y"]) for t in tabs}
        assert len(ys) == 1, ys  # one row
        right = max(t.bounding_box()["x"] + t.bounding_box()["width"] for t in tabs)
        plots = [b for b in (u.bounding_box() for u in page.locator(".uplot").all()) if b]
        assert len(plots) == 5
        left = min(b["x"] for b in plots)
        assert right <= left  # beside the controls, not under them
        assert all(b["width"] >= 0.6 * 1280 - 20 for b in plots), plots
        assert max(b["x"] + b["width"] for b in plots) >= 1280 - 40
        assert sum(b["y"] < 800 for b in plots) >= 3  # three in view, the rest scroll
        page.screenshot(path=str(ARTIFACTS / "console-1280x800.png"))
    finally:
        ctx.close()


def test_console_starts_and_stops_a_session_that_replays_exactly(app, browser):
    ctx = browser.new_context(viewport={"width": 1200, "height": 900})
    page = ctx.new_page()
    before = set(app.sessions_dir.glob("*.mcap"))
    try:
        page.goto(app.urls["console"], timeout=15_000)
        page.get_by_role("button", name="Start").click(timeout=30_000)
        # nobody on the participant page: the session pauses after the grace time
        wait_for(lambda: app.active and app.session.snapshot.k >= 10, what="the console's session")
        wait_for(lambda: app.session.snapshot.state == "paused", what="the pause: nobody there")
        page.get_by_role("button", name="Abort").click()
        wait_for(lambda: not app.active, what="the abort")
        page.get_by_text("Ended").first.wait_for(timeout=5_000)
        page.screenshot(path=str(ARTIFACTS / "console.png"))
    finally:
        ctx.close()
    new = set(app.sessions_dir.glob("*.mcap")) - before
    assert len(new) == 1
    path = new.pop()
    data = read_session(path)
    assert data.end["reason"] == "aborted by the experimenter"
    events = [m["message"] for m in data.messages["/events"]]
    assert any(e.startswith("pause: participant away: page closed") for e in events), events
    out = subprocess.run(
        [sys.executable, "-m", "hitl_app", "replay", str(path), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert json.loads(out.stdout)["max_abs_diff"] == 0


def test_disconnect_and_hidden_tab_pause_and_resume(app, browser):
    ctx, page, _ = open_participant(browser, app)
    start(app, device="slider")
    ctx.close()
    wait_for(lambda: app.session.snapshot.state == "paused", what="the pause after grace")
    ctx, page, _ = open_participant(browser, app)
    try:
        wait_for(lambda: app.session.snapshot.state == "running", what="the resume")
        wait_for(lambda: app.presence.socket.participant is not None, what="the wrapper socket")
        page.evaluate(
            "Object.defineProperty(document, 'hidden', {value: true, configurable: true});"
            "document.dispatchEvent(new Event('visibilitychange'));"
        )
        wait_for(lambda: app.session.snapshot.state == "paused", what="the pause when hidden")
        page.evaluate(
            "Object.defineProperty(document, 'hidden', {value: false, configurable: true});"
            "document.dispatchEvent(new Event('visibilitychange'));"
        )
        wait_for(lambda: app.session.snapshot.state == "running", what="the resume when shown")
        path = finish(app)
    finally:
        ctx.close()
    data = read_session(path)
    events = [m["message"] for m in data.messages["/events"]]
    text = "\n".join(events)
    # closing a tab hides it first: the reasons are "tab hidden", then "page closed"
    assert re.search(r"participant away: (tab hidden, )?page closed; input neutral", text)
    assert re.search(r"pause: participant away: (tab hidden|page closed)", text)
    assert "participant away: tab hidden; input neutral" in text
    assert text.count("resume: participant back") >= 2, text
    raw = data.arrays("/input/raw")
    away = np.array(["away" in f for f in raw["flags"]])
    assert away.any() and np.all(raw["u_h"][away] == 0.0)


def test_malformed_message_closes_only_that_socket(app, browser):
    ctx, page, _ = open_participant(browser, app)
    try:
        wait_for(lambda: app.presence.socket.participant is not None, what="the wrapper socket")
        first = app.presence.socket.participant
        code = page.evaluate(
            """() => new Promise((done) => {
                 const ws = new WebSocket("ws://" + location.host + "/ws");
                 ws.onopen = () => ws.send("{oops");
                 ws.onclose = (ev) => done(ev.code);
               })"""
        )
        assert code == 1008
        time.sleep(0.2)
        assert app.presence.socket.participant == first  # the page's own socket lives on
        assert any("malformed message: not valid JSON" in n for n in app.conductor.state.notes)
        assert page.evaluate("fetch('/healthz').then(r => r.status)") == 200
    finally:
        ctx.close()


EVIL_PAGE = """<!doctype html><html><body><script>
// what a page of another origin tries: open each of serve's sockets, with the token (as if
// it had leaked) and viser's subprotocol, and say which ones opened
window.__try = (urls) => Promise.all(urls.map((u) => new Promise((done) => {
  const ws = new WebSocket(u, [PROTO]);
  const t = setTimeout(() => done("timeout"), 5000);
  ws.onopen = () => { clearTimeout(t); ws.close(); done("open"); };
  ws.onerror = () => { clearTimeout(t); done("refused"); };
})));
</script></body></html>"""


def test_a_page_of_another_origin_cannot_open_the_console_view_or_side_socket(app, browser):
    import http.server
    import threading

    import viser

    page_html = EVIL_PAGE.replace("PROTO", json.dumps(f"viser-v{viser.__version__}")).encode()

    class Evil(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page_html)))
            self.end_headers()
            self.wfile.write(page_html)

        def log_message(self, *args):
            pass

    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Evil)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    t = app.tokens
    cport, vport, sport = (
        app.console.server.get_port(),
        app.participant.server.get_port(),
        app.side.port,
    )
    urls = [
        f"ws://127.0.0.1:{cport}/{t['console']}",
        f"ws://localhost:{cport}/{t['console']}",
        f"ws://127.0.0.1:{vport}/{t['participant']}",
        f"ws://localhost:{sport}/ws",  # with the participant's cookie: same site, other origin
        f"ws://localhost:{sport}/{t['participant']}/ws",
    ]
    refused = {k: g.refused for k, g in app.guards.items()}
    # the participant's page in the same browser first: its cookie is there to be sent
    ctx, page, _ = open_participant(browser, app)
    try:
        wait_for(lambda: app.presence.socket.participant is not None, what="the wrapper socket")
        own = page.evaluate(
            """() => new Promise((done) => { const ws = new WebSocket("ws://" + location.host
                 + "/ws"); ws.onopen = () => { ws.close(); done("open"); };
                 ws.onerror = () => done("refused"); })"""
        )
        bad = ctx.new_page()
        bad.goto(f"http://127.0.0.1:{evil.server_address[1]}/", timeout=15_000)
        got = bad.evaluate("(urls) => window.__try(urls)", urls)
    finally:
        ctx.close()
        evil.shutdown()
    assert own == "open"  # the same socket from the page's own origin opens
    assert got == ["refused"] * len(urls), dict(zip(urls, got, strict=True))
    assert all(app.guards[k].refused > refused[k] for k in ("console", "view", "side"))
    assert "Origin" in app.guards["console"].last_refusal


def test_console_runs_a_study_aborts_a_trial_and_resumes_it(app, browser, tmp_path):
    study_file = tmp_path / "tiny.toml"
    study_file.write_text(TINY_STUDY)
    folder = app.sessions_dir / "tiny"
    c = app.console
    # what --study tiny.toml preselects; a simulated pilot with auto-advance
    for handle, value in (
        (c.study_choice, FILE_CHOICE),
        (c.study_file, str(study_file)),
        (c.study_simulated, True),
        (c.study_auto_box, True),
    ):
        app.ui(setattr, handle, "value", value)
    wait_for(lambda: c.study_auto_box.value and c.study_file.value, what="the study form")
    ctx = browser.new_context(viewport={"width": 1200, "height": 900})
    page = ctx.new_page()
    try:
        page.goto(app.urls["console"], timeout=15_000)
        page.get_by_role("tab", name="Study").click(timeout=30_000)
        page.get_by_role("button", name="Assign / resume", exact=True).click()
        wait_for(lambda: app.steps.runner is not None, what="the assignment")
        plan = app.steps.runner.plan
        assert plan.participant == "P001" and plan.pilot and not plan.resumed
        page.get_by_text("Condition order").first.wait_for(timeout=5_000)
        page.get_by_role("button", name="Start next step", exact=True).click()
        # the practice runs and completes, then the first trial starts by itself
        wait_for(lambda: app.participant.label.content == "**Practice**", what="the practice")
        wait_for(
            lambda: app.steps.step is not None and app.steps.step.number == 2 and app.active
            and app.session.snapshot.k >= 10,
            what="the first trial",
        )  # fmt: skip
        assert app.participant.label.content == "**Trial 1 of 2**"
        page.get_by_role("button", name="Abort step", exact=True).click()
        wait_for(lambda: not app.busy and app.steps.step is None, what="the abort")
        time.sleep(1.5)  # no auto-advance after an abort
        assert not app.busy
        before = {p.name: p.read_bytes() for p in folder.glob("*.mcap")}
        assert len(before) == 2
        # resume: the same participant id (filled in by the console) redoes the aborted trial
        page.get_by_role("button", name="Assign / resume", exact=True).click()
        wait_for(lambda: app.steps.runner.plan is not plan, what="the resume")
        assert app.steps.runner.plan.resumed and app.steps.runner.plan.order == plan.order
        page.get_by_role("button", name="Start next step", exact=True).click()
        wait_for(lambda: app.conductor.state.phase == "break", what="the break", timeout=20)
        wait_for(lambda: (app.participant._screen or ("",))[0] == "Break", what="the break screen")
        assert app.participant.label.content == "**Break**"
        wait_for(
            lambda: app.steps.runner.next_step() is None and not app.busy,
            what="the end",
            timeout=30,
        )
        page.get_by_text("The participant's study is complete").first.wait_for(timeout=5_000)
        page.screenshot(path=str(ARTIFACTS / "console_study.png"))
    finally:
        ctx.close()
    logs = sorted(folder.glob("*.mcap"))
    assert [p.name for p in logs] == sorted(
        [
            f"tiny_P001_01_{plan.order[0]}.mcap",
            f"tiny_P001_02_{plan.order[0]}.mcap",
            f"tiny_P001_02_{plan.order[0]}-2.mcap",
            f"tiny_P001_03_{plan.order[1]}.mcap",
        ]
    )
    assert {n: (folder / n).read_bytes() for n in before} == before  # byte-identical
    scans = {p.name: read_session(p, metadata_only=True) for p in logs}
    for name, scan in scans.items():
        m = scan.metadata
        assert m["study"] == "tiny" and m["participant"] == "P001"
        assert m["condition_order"] == ",".join(plan.order) and m["pilot"] == "true"
        assert m["participant_kind"] == "simulated" and m["served_by"] == "hitl-app serve"
        assert m["practice"] == ("true" if "_01_" in name else "false")
        assert m["trial_number"] == str(int(name.split("_")[2]))
    reasons = {n: s.end["reason"] for n, s in scans.items()}
    assert reasons.pop(f"tiny_P001_02_{plan.order[0]}.mcap") == "aborted by the experimenter"
    assert set(reasons.values()) == {"completed"}


def _ticks_on_disk(path: Path) -> int:
    """The ticks of a log being written that are already in the file (complete chunks)."""
    try:
        return read_session(path, topics=["/plant/state"]).ticks
    except LogFormatError:  # no complete chunk yet
        return 0


def test_serve_with_stdout_in_a_file_says_session_completed_at_once(browser, tmp_path):
    """stdout redirected to a file (no terminal: block-buffered by default): each session's
    line is there when the session ends, while serve still runs."""
    out_path = tmp_path / "serve.out"
    argv = [sys.executable, "-m", "hitl_app", "serve", "--port", "0", "--console-port", "0",
            "--page-port", "0", "--duration", "2", "--set", "live.countdown_s=0",
            "--sessions", str(tmp_path / "s")]  # fmt: skip
    with out_path.open("w") as out:
        serve = subprocess.Popen(argv, stdout=out, stderr=subprocess.PIPE, text=True)
    ctx = None
    try:
        wait_for(lambda: "participant" in out_path.read_text(), timeout=60, what="the URLs")
        line = next(x for x in out_path.read_text().splitlines() if x.startswith("participant"))
        url = re.search(r"participant\s+(http://\S+)", line).group(1)
        ctx = browser.new_context(viewport={"width": 800, "height": 520})
        page = ctx.new_page()
        page.goto(url + DPR, timeout=15_000)
        page.locator("#s-button").click(timeout=20_000)  # Start, under the instructions
        wait_for(lambda: "session completed:" in out_path.read_text(), timeout=40,
                 what="the session's line in the file")  # fmt: skip
        assert serve.poll() is None  # still serving
        done = next(x for x in out_path.read_text().splitlines() if "session completed" in x)
        assert re.search(r"session completed: \d+ ticks -> .*adhoc_P01_trial1_\w+\.mcap", done)
    finally:
        if ctx is not None:
            ctx.close()
        serve.send_signal(signal.SIGINT)
        try:
            serve.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            serve.kill()
            serve.wait()


def test_the_serve_command_stopped_by_a_signal_finishes_the_log_with_why(browser, tmp_path):
    # the command as a person runs it: a session starts when the participant's page opens;
    # Ctrl-C (SIGINT) or SIGTERM ends it, and its log says so. One serve per signal, side by
    # side: their start-ups (the interpreter, viser, the session process) overlap
    signals = (signal.SIGINT, signal.SIGTERM)
    folders = {sig: tmp_path / sig.name for sig in signals}
    argv = [sys.executable, "-m", "hitl_app", "serve", "--port", "0", "--console-port", "0",
            "--page-port", "0", "--duration", "60", "--set", "live.countdown_s=0"]  # fmt: skip
    serves = {
        sig: subprocess.Popen(
            [*argv, "--sessions", str(folders[sig])],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for sig in signals
    }
    ctxs, pages, paths, ends = [], {}, {}, {}
    try:
        for sig, serve in serves.items():
            line = serve.stdout.readline()
            url = re.search(r"participant\s+(http://\S+)", line)
            assert url, line + serve.stderr.read() if serve.poll() is not None else line
            assert "(steers with the slider at the bottom of the page;" in line, line
            ctxs.append(browser.new_context(viewport={"width": 800, "height": 520}))
            pages[sig] = ctxs[-1].new_page()
            pages[sig].goto(url.group(1) + DPR, timeout=15_000)
        for page in pages.values():
            page.locator("#s-button").click(timeout=20_000)  # Start, under the instructions
        for sig, folder in folders.items():
            wait_for(lambda f=folder: list(f.glob("*.mcap")), what=f"the {sig.name} session's log")
            paths[sig] = next(folder.glob("*.mcap"))
        for sig, path in paths.items():
            # a second of ticks in, on disk (the writer flushes as it goes), whatever the load
            wait_for(lambda p=path: _ticks_on_disk(p) >= 25, timeout=30, what=f"{sig.name}: ticks")
        for sig, serve in serves.items():
            serve.send_signal(sig)
        for sig, serve in serves.items():
            ends[sig] = serve.communicate(timeout=30)
    finally:
        for ctx in ctxs:
            ctx.close()
        for serve in serves.values():
            if serve.poll() is None:
                serve.kill()
                serve.wait()
    for sig, (out, err) in ends.items():
        name = sig.name
        assert serves[sig].returncode == 0, (name, err)
        data = read_session(paths[sig])
        assert data.end["reason"] == f"stopped by {name}" and int(data.end["ticks"]) >= 25
        assert int(data.end["ticks"]) == data.ticks and not data.missing_ticks  # none lost
        assert f"session stopped by {name}" in out and str(paths[sig].name) in out
