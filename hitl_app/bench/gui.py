"""``hitl-app bench --only gui``: the live loop with everything on, measured.

A :class:`~hitl_app.serve.app.ServeApp` runs in the bench's process (free ports on 127.0.0.1)
with a headless Chromium on the participant's wrapper page, whose fake gamepad (an init
script in place of ``navigator.getGamepads``) streams a changing axis over the websocket, and
a second page on the console with the live plots open; the session logs as usual. Over 60 s
(2 s with ``quick``, which runs only the second) each run (:data:`RUNS`) reports

- the loop's jitter (wake-up minus deadline) p50 / p99 of every tick, read from the session's
  log, and the overruns from the session's result;
- the tick's compute time;
- the input latency: from a gamepad message arriving at the server to the tick that reads it
  (target: within one tick, 40 ms at 25 Hz).

Then, in one more run (the session in its own process, as ``serve`` runs it), the latency a
participant sees (:func:`bench_input_to_screen`): from a key press or a change of the
gamepad's axis in the wrapper page to the frame in which the drawn tip shows the first state
that took the input in (target: p95 <= 100 ms), and the same inputs' stage budget
(:func:`stage_budget_ms`): input -> server, -> tick, -> update sent, -> update received by
the page, -> drawn, p50 and p95 each (target: up to "received" p95 <= 60 ms on a quiet
machine), beside the session's own measurement (``hitl_app.display`` in its log).

The browser draws WebGL in software here (:data:`RENDERERS`: SwiftShader or Mesa's
llvmpipe, ``--renderer``).
"""

from __future__ import annotations

import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np

from hitl_app.bench.timing import Timing, single, summarize
from hitl_app.config import PERSON_DEVICES, apply_overrides, load_preset
from hitl_app.errors import HitlError

__all__ = ["bench_gui"]

CHROMIUM = "/usr/bin/chromium"
_COMMON_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
#: How headless Chromium draws WebGL without a GPU: Google's SwiftShader (``--disable-gpu``:
#: ANGLE on SwiftShader's Vulkan) or Mesa's llvmpipe (ANGLE on OpenGL ES through EGL, no X
#: server needed; Debian's libgl1-mesa-dri and libegl-mesa0). ``hitl-app bench --only gui
#: --renderer NAME`` picks one; the page reports the renderer string it got.
RENDERERS: dict[str, list[str]] = {
    "swiftshader": [*_COMMON_ARGS, "--disable-gpu"],
    "llvmpipe": [*_COMMON_ARGS, "--use-gl=angle", "--use-angle=gl-egl", "--ignore-gpu-blocklist"],
}
#: The faster of the two here: side by side under the same load (two pages drawing at
#: once, three rounds) llvmpipe drew 1.5-7.7 frames a second where SwiftShader drew
#: 0.2-1.5 (docs/results/display.md).
DEFAULT_RENDERER = "llvmpipe"
#: The launch flags of the browser tests and of the bench by default.
CHROMIUM_ARGS = RENDERERS[DEFAULT_RENDERER]
MOVING_GAMEPAD = """
navigator.getGamepads = () => [{id: "bench pad", index: 0, connected: true,
  axes: [0.8 * Math.sin(performance.now() / 700), 0, 0, 0], buttons: []}];
"""


def _wait(cond, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise HitlError(f"bench gui: timed out waiting for {what}")
        time.sleep(0.05)


def _renice_browsers(niceness: int) -> int:
    """Lower the CPU priority of every Chromium process (and so of the ones they spawn)."""
    import os

    count = 0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")[0]
        except OSError:
            continue
        if cmd.endswith(b"chromium") or b"chromium/chromium" in cmd:
            try:
                os.setpriority(os.PRIO_PROCESS, int(entry.name), niceness)
                count += 1
            except OSError:
                pass
    return count


RUNS = (
    # (sessions in their own process, browsers' niceness, label)
    (False, 0, "in-process (baseline), browsers on the same CPUs"),
    (True, 0, "own process, browsers on the same CPUs"),
    (True, 19, "own process, browsers at nice 19"),
)


def bench_gui(*, quick: bool = False, renderer: str | None = None) -> list[Timing]:
    """Loop jitter, overruns, compute and gamepad latency with a browser and the console on,
    in three runs: the session in the server's process (the baseline), the session in its own
    process (what ``hitl-app serve`` does) with the participant's and the experimenter's
    browser on this same 2-core machine rendering WebGL in software, and the same with the
    browsers at the lowest CPU priority, which stands for the lab's setup (the participant's
    browser on its own machine, a GPU rendering the scene). Then the input-to-screen latency
    and its stage budget (:func:`bench_input_to_screen`). ``renderer``: a key of
    :data:`RENDERERS` (default :data:`DEFAULT_RENDERER`)."""
    args = renderer_args(renderer)
    out: list[Timing] = []
    # quick: the run that serve's setup is, alone (a look that every part runs, not figures
    # to compare: those want the baseline beside them)
    for own_process, niceness, label in RUNS[1:2] if quick else RUNS:
        out += _bench_gui_once(quick=quick, niceness=niceness, in_process=not own_process,
                               label=label, args=args)  # fmt: skip
    out += bench_input_to_screen(quick=quick, args=args)
    return out


def renderer_args(renderer: str | None) -> list[str]:
    """Chromium's flags for a renderer of :data:`RENDERERS`; a clear error for another."""
    name = renderer or DEFAULT_RENDERER
    if name not in RENDERERS:
        raise HitlError(f"unknown renderer {name!r}; known: {', '.join(RENDERERS)}")
    return RENDERERS[name]


# In the scene's frame: every animation frame, the tip's pose as viser will draw it in that
# frame (viser's own test hook, window.__viserMutable), recorded when it changes, with the
# time on the shared wall clock (timeOrigin + now: the wrapper page's clock too).
FRAME_RECORDER = """() => {
  if (window.__hitlRec) return true;
  const rec = []; window.__hitlRec = rec;
  let lx = NaN, ly = NaN;
  const tick = () => {
    const m = window.__viserMutable;
    const d = m && m.nodePoseData && m.nodePoseData['/tip'];
    if (d && d.position && (d.position[0] !== lx || d.position[1] !== ly)) {
      lx = d.position[0]; ly = d.position[1];
      rec.push([performance.timeOrigin + performance.now(), lx, ly]);
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
  return !!window.__viserMutable;
}"""
INPUT_STAMPS = """
window.__axis = 0;
window.__hitlInputs = [];
navigator.getGamepads = () => [{id: "bench pad", index: 0, connected: true,
  axes: [window.__axis, 0, 0, 0], buttons: []}];
window.addEventListener("keydown", (e) => {
  if (!e.repeat) window.__hitlInputs.push(performance.timeOrigin + e.timeStamp);
}, true);
"""


#: The participant's scene, drawn three ways for the input-to-screen latency: viser's line
#: segments (before), thin meshes (now), and meshes at half the pixel ratio (?dpr=0.5, the
#: wrapper page's option for machines without a GPU).
SCENE_VARIANTS = (
    ("lines (before)", False, ""),
    ("meshes", True, ""),
    ("meshes, ?dpr=0.5", True, "?dpr=0.5"),
)
RAF_RECORDER = """() => {
  const r = []; window.__hitlRaf = r;
  const f = (t) => { r.push(t); requestAnimationFrame(f); };
  requestAnimationFrame(f);
  return true;
}"""


def _input_to_screen_variant(app, ctx, presses, rng, *, label, meshes, query) -> list[Timing]:
    """One scene variant: a fresh page, the gamepad and then the keyboard."""
    from hitl_app.gui import participant as pview
    from hitl_app.log.reader import read_session
    from hitl_app.study.runner import SessionSettings

    pview.ROAD_LINES_AS_MESHES = meshes
    try:
        app.participant.scene.build()  # between sessions; the same node names: replaced
        app.participant.scene.track = None  # the road is drawn again at the next start
        out: list[Timing] = []
        page = ctx.new_page()
        page.goto(app.urls["participant"] + query, timeout=20_000)
        page.frame_locator("#view").locator("canvas").first.wait_for(timeout=30_000)
        _wait(lambda: app.presence.socket.participant is not None, 30, "the socket")
        page.screenshot()  # the scene's first frames (shader set-up) are slow
        frame = next(f for f in page.frames if "/view" in f.url)
        for device in (d for d in PERSON_DEVICES if d != "slider"):
            st = SessionSettings(
                participant="BENCH", study="bench", preset="paper", scenario="paper",
                condition="fixed", duration_s=presses * 1.8 + 10.0, device=device,
                simulated=False, block="trial", trial=1, trials=1,
            )  # fmt: skip
            app.call(lambda st=st: app.start(st))
            _wait(lambda: app.active and app.session.snapshot.state == "running", 30,
                  "start")  # fmt: skip
            page.evaluate("window.__hitlInputs.length = 0; window.__hitlSamples.length = 0")
            frame.evaluate("() => { if (window.__hitlRec) window.__hitlRec.length = 0; }")
            if not frame.evaluate(FRAME_RECORDER):
                raise HitlError("bench gui: viser's test hook is missing in the frame")
            frame.evaluate(RAF_RECORDER)
            time.sleep(1.5)
            taken_ms: list[float] = []  # this process's CPU time taking the backlog in
            for _ in range(presses):
                taken_ms.append(_take_events(page))
                if device == "gamepad":
                    page.evaluate(
                        "window.__axis = 0.8;"
                        "window.__hitlInputs.push(performance.timeOrigin"
                        " + performance.now())"
                    )
                else:
                    page.keyboard.down("ArrowRight")
                time.sleep(0.5)
                taken_ms.append(_take_events(page))
                if device == "gamepad":
                    page.evaluate("window.__axis = 0")
                else:
                    page.keyboard.up("ArrowRight")
                time.sleep(1.0 + 0.2 * rng.random())  # u_h back to 0 (key ramp)
            # a busy machine's page draws seconds late: wait until it drew what was sent
            k_end = app.session.snapshot.k
            _wait_drawn(frame, k_end, 20.0)
            time.sleep(1.2)  # the page's last display report (once a second)
            inputs = np.array(page.evaluate("window.__hitlInputs"), dtype=float)
            frames = np.array(frame.evaluate("window.__hitlRec"), dtype=float)
            raf = np.diff(np.array(frame.evaluate("window.__hitlRaf"), dtype=float))
            samples = np.array(page.evaluate("window.__hitlSamples"), dtype=float)
            sent_at = _copy(app.participant.scene.sent_at)
            arrivals = _copy(app.router.arrivals)
            session = app.session
            app.call(app.abort)
            _wait(lambda: not app.active, 20, "the end")
            data = read_session(session.path, topics=["/input/raw", "/track/reference", "/display"])
            u_h = np.asarray(data.arrays("/input/raw")["u_h"], dtype=float)
            tip = np.asarray(data.arrays("/track/reference")["tip"], dtype=float)
            lat = input_to_screen_ms(inputs, u_h, tip, frames)
            p95 = float(np.percentile(lat, 95))
            t = summarize(
                f"gui {label}: {device} -> drawn tip (p95 {p95:.0f} ms, max {lat.max():.0f} ms)",
                lat,
            )
            t.target, t.met = "p95 <= 100 ms", p95 <= 100.0
            out.append(t)
            fps = 1e3 / float(np.median(raf)) if len(raf) else 0.0
            out.append(summarize(f"gui {label}: {device} run, frame interval ({fps:.1f} fps)", raf))
            out.append(
                summarize(
                    f"gui {label}: {device} the bench's Playwright backlog before each input"
                    " (CPU ms in this process)",
                    np.array(taken_ms),
                )
            )
            shown_log = data.messages["/display"]
            waits = {int(r["seq"]): r.get("arrival_to_tick") for r in shown_log}
            took = {int(r["seq"]): int(r["tick"]) for r in shown_log}
            stages = stage_budget_ms(samples, arrivals, waits, sent_at, WALL_MINUS_PERF, took)
            # the ticks between the one that took an input in and the one the page drew it
            # with: 0-2 while the page takes every update in; more, the updates it skipped
            skipped = np.array([r["tick_drawn"] - r["tick"] for r in shown_log], float)
            if len(skipped):
                t = summarize(
                    f"gui {label}: {device} ticks from the one that took an input in to the one"
                    f" drawn (max {skipped.max():.0f})",
                    skipped,
                )
                t.unit = "ticks"
                out.append(t)
            shown = data.metadata.get("display.renderer", "?")
            for name, v in stages.items():
                if not len(v):
                    raise HitlError(f"bench gui: no input measured through {name!r}")
                p95 = float(np.percentile(v, 95))
                t = summarize(f"gui {label}: {device} input {name} (p95 {p95:.0f} ms)", v)
                if name == "-> update received":
                    t.target, t.met = "p95 <= 60 ms", p95 <= 60.0
                out.append(t)
            p95 = data.metadata.get("display.input_to_drawn_ms_p95", "nan")
            out.append(
                single(
                    f"gui {label}: {device} the page's own p95 (log), {shown[:40]}",
                    float(p95), target="the session's measurement",
                )
            )  # fmt: skip
        page.close()
        _wait(lambda: app.presence.socket.participant is None, 15, "the page to close")
    finally:
        pview.ROAD_LINES_AS_MESHES = True
    return out


def _take_events(page) -> float:
    """Let Playwright take in what its driver sent while the bench slept, before an input.

    The driver reports every websocket frame of the page (the scene's updates and the side
    socket's messages, about 115 a second here) to this process, where the serve app under
    test runs too; the sync API reads them during the next call. A key press made by that call
    (``keyboard.down``) then happened while this process parsed a second of them, holding
    the GIL the side server and the display thread need: the keys' input reached the server
    and its tick's update left later than the stick's, whose value the page's poll reads
    after the call has returned. A no-op call takes them in first, for both devices.
    Returns the CPU time it took this thread, ms."""
    t0 = time.thread_time()
    page.evaluate("0")
    return (time.thread_time() - t0) * 1e3


REST_TICKS = 15  # 0.6 s at 25 Hz: the bench rests 1.0-1.2 s between inputs

#: The stages of one input's way to the screen, each from the input's change on the page.
STAGES = ("-> server", "-> tick", "-> update sent", "-> update received", "-> drawn")
#: time.time() - time.perf_counter(), s: the server's stamps on the wall clock (the page's
#: stamps are wall times, performance.timeOrigin + now; one machine, one clock)
WALL_MINUS_PERF = time.time() - time.perf_counter()


def _wait_drawn(frame, k: int, timeout: float) -> None:
    """Until the scene's frame has drawn tick ``k`` (its probe, ``static/view-probe.js``),
    or ``timeout`` s."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        drawn = frame.evaluate("() => (window.__hitlProbe || {tick: -1}).tick")
        if isinstance(drawn, int | float) and drawn >= k:
            return
        time.sleep(0.1)


def _copy(d: dict) -> dict:
    """A copy of a dict another thread writes to."""
    for _ in range(20):
        try:
            return dict(d)
        except RuntimeError:  # it changed size meanwhile
            time.sleep(0.001)
    return dict(d)


def stage_budget_ms(
    samples: np.ndarray,
    arrivals: dict[int, float],
    waits: dict[int, float | None],
    sent_at: dict[int, float],
    wall_minus_perf: float,
    took: dict[int, int] | None = None,
) -> dict[str, np.ndarray]:
    """Each input's way to the screen in stages (:data:`STAGES`), ms from its change.

    Parameters
    ----------
    samples : ndarray, shape (n, 6)
        The page's records (``window.__hitlSamples``): seq, the tick drawn, and the wall
        times (ms) of the input, its message leaving, the scene update's arrival in the page
        and the frame that drew it.
    arrivals : dict
        seq -> the arrival of its first message at the server (``time.perf_counter``, s).
    waits : dict
        seq -> arrival to the read of the tick that took it in (ms; the ``/display`` log).
    sent_at : dict
        tick -> the end of its scene update's flush (``time.perf_counter``, s).
    wall_minus_perf : float
        ``time.time() - time.perf_counter()``, s.
    took : dict, optional
        seq -> the tick that took it in (the ``/display`` log's ``tick``): "update sent" is
        that tick's. None: the tick the page drew it with, a later one when the page drew
        none of the ticks in between. A page that stalled for a second then showed as a
        display thread a second late, though every tick's update had left on time (each
        tick's move stamped on the server, 2026-12-22: docs/results/display.md).

    An input without all its stamps (its message or its tick not seen) is left out.
    """
    rows = []
    for seq, k, t_in, _sent, t_rx, t_dr in np.asarray(samples, dtype=float).reshape(-1, 6):
        tick = int(k) if took is None else took.get(int(seq), -1)
        a, w, sent = arrivals.get(int(seq)), waits.get(int(seq)), sent_at.get(tick)
        if a is None or w is None or sent is None or not np.isfinite(w):
            continue
        a_ms = (a + wall_minus_perf) * 1e3
        sent_ms = (sent + wall_minus_perf) * 1e3
        rows.append([a_ms - t_in, a_ms + w - t_in, sent_ms - t_in, t_rx - t_in, t_dr - t_in])
    arr = np.array(rows, dtype=float).reshape(-1, len(STAGES))
    return {name: arr[:, i] for i, name in enumerate(STAGES)}


def input_to_screen_ms(
    inputs_ms: np.ndarray, u_h: np.ndarray, tip: np.ndarray, frames: np.ndarray
) -> np.ndarray:
    """Latency of each input to the frame that first draws its effect, ms.

    Parameters
    ----------
    inputs_ms : ndarray, shape (n,)
        Wall-clock times of the inputs (ms), each from rest (u_h = 0 before it).
    u_h : ndarray, shape (K,)
        The session's u_h per tick (its log).
    tip : ndarray, shape (K, 2)
        The tip's world position per tick, as drawn for that tick's snapshot (its log).
    frames : ndarray, shape (F, 3)
        The scene frame's records: wall time (ms), tip x, tip y.

    The i-th input is the i-th tick ``k`` whose u_h leaves 0 after a rest of at least
    :data:`REST_TICKS`; the first state that took it in
    is tick ``k + 1``'s; the latency is the time of the first frame drawing tick ``k + 1``
    or a later one, minus the input's time.
    """
    moving = u_h != 0.0
    onsets = np.flatnonzero(moving[1:] & ~moving[:-1]) + 1
    # an input's onset follows a rest of at least REST_TICKS; a press that drops out for a
    # few ticks (a stalled page: the pad reads neutral after 0.25 s) starts no new one
    onsets = np.array(
        [k for k in onsets if k >= REST_TICKS and not moving[k - REST_TICKS : k].any()], dtype=int
    )
    if len(onsets) != len(inputs_ms):
        raise HitlError(
            f"bench gui: {len(inputs_ms)} inputs but {len(onsets)} onsets of u_h in the log"
        )
    # which tick each frame draws: the tick whose tip it shows (viser sends float32: within
    # 1 mm; ticks are 36 mm apart along the road)
    drawn = np.full(len(frames), -1)
    for i, (_, x, y) in enumerate(frames):
        d = np.hypot(tip[:, 0] - x, tip[:, 1] - y)
        k = int(np.argmin(d))
        if d[k] < 1e-3:
            drawn[i] = k
    out = []
    for t_in, k in zip(inputs_ms, onsets, strict=True):
        hit = np.flatnonzero((drawn >= k + 1) & (frames[:, 0] >= t_in))
        if len(hit) == 0:
            raise HitlError(f"bench gui: tick {k + 1} was never drawn")
        out.append(frames[hit[0], 0] - t_in)
    return np.array(out)


def bench_input_to_screen(*, quick: bool = False, args: list[str] | None = None) -> list[Timing]:
    """Key press / gamepad change -> the drawn tip, p50 and p95, for both devices, and the
    stage budget of the same inputs (:func:`stage_budget_ms`)."""
    args = CHROMIUM_ARGS if args is None else args
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise HitlError("bench gui needs playwright (pip install playwright)") from None
    from hitl_app.serve.app import ServeApp, ServeOptions

    presses = 3 if quick else 25
    variants = SCENE_VARIANTS[1:2] if quick else SCENE_VARIANTS  # quick: the meshes only
    cfg = apply_overrides(load_preset("paper"), ["live.countdown_s=0"])
    rng = np.random.default_rng(0)
    out: list[Timing] = []
    with TemporaryDirectory(prefix="hitl-bench-latency-") as tmp:
        app = ServeApp(
            ServeOptions(
                config=cfg, port=0, console_port=0, page_port=0, sessions_dir=Path(tmp),
                autostart=False, instructions=False,
            )
        )  # fmt: skip
        th = app.run_in_thread(timeout=60.0)
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=args)
                ctx = browser.new_context(viewport={"width": 800, "height": 520})
                ctx.add_init_script(INPUT_STAMPS)
                for vlabel, meshes, query in variants:
                    out += _input_to_screen_variant(
                        app, ctx, presses, rng, label=vlabel, meshes=meshes, query=query
                    )
                browser.close()
        finally:
            app.stop_threadsafe("bench done")
            th.join(20)
    return out


def _bench_gui_once(
    *, quick: bool, niceness: int, in_process: bool, label: str, args: list[str]
) -> list[Timing]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise HitlError("bench gui needs playwright (pip install playwright)") from None
    if not Path(CHROMIUM).exists():
        raise HitlError(f"bench gui needs {CHROMIUM} (apt-get install chromium)")
    from hitl_app.log.reader import read_session
    from hitl_app.serve.app import ServeApp, ServeOptions
    from hitl_app.study.runner import SessionSettings

    duration = 2.0 if quick else 60.0
    cfg = apply_overrides(load_preset("paper"), ["live.countdown_s=0"])
    with TemporaryDirectory(prefix="hitl-bench-gui-") as tmp:
        app = ServeApp(
            ServeOptions(
                config=cfg,
                port=0,
                console_port=0,
                page_port=0,
                sessions_dir=Path(tmp),
                autostart=False,
                in_process=in_process,
                instructions=False,  # the bench's sessions start at once (no Start to press)
            )
        )
        th = app.run_in_thread(timeout=60.0)
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=args)
                if niceness:
                    _renice_browsers(niceness)
                ctx = browser.new_context(viewport={"width": 800, "height": 520})
                ctx.add_init_script(MOVING_GAMEPAD)
                page = ctx.new_page()
                page.goto(app.urls["participant"], timeout=20_000)
                _wait(lambda: app.presence.view.participant is not None, 30, "the view")
                _wait(lambda: app.presence.socket.participant is not None, 30, "the socket")
                console = browser.new_page(viewport={"width": 1200, "height": 800})
                console.goto(app.urls["console"], timeout=20_000)
                # the plots are a panel of their own, always shown beside the controls
                console.locator(".uplot").first.wait_for(timeout=20_000)
                st = SessionSettings(
                    participant="BENCH",
                    study="bench",
                    preset="paper",
                    scenario="paper",
                    condition="adaptive",
                    duration_s=duration + 5.0,
                    device="gamepad",
                    simulated=False,
                    block="trial",
                    trial=1,
                    trials=1,
                )
                app.call(lambda: app.start(st))
                _wait(lambda: app.active and app.session.snapshot.state == "running", 30, "start")
                session = app.session
                if niceness:
                    _renice_browsers(niceness)  # the renderers started since
                time.sleep(duration)
                app.call(app.abort)
                _wait(lambda: not app.active, 20, "the end")
                browser.close()
        finally:
            app.stop_threadsafe("bench done")
            th.join(20)
        result = app.results[-1]
        timing = read_session(result.path, topics=["/timing"]).arrays("/timing")
        latency = session.latency_ms()
    jitter = timing["jitter"] * 1e3  # every tick of the session, from its log
    compute = timing["compute"][1:] * 1e3  # a tick logs the one before's compute
    over = int(result.timing["overruns"])
    ticks = int(result.timing["ticks"])
    t_jitter = summarize(
        f"gui jitter, {label} ({over} overruns/{ticks} ticks, max {jitter.max():.2f} ms)",
        jitter,
        target_ms=1.0,
        target_p99_ms=2.0,
    )
    t_jitter.met = bool(t_jitter.met) and over == 0  # the target: no overruns either
    return [
        t_jitter,
        summarize(f"gui tick compute, {label}", compute, target_ms=5.0, target_p99_ms=20.0),
        summarize(
            f"gui gamepad arrival -> tick, {label}",
            latency if len(latency) else np.array([np.nan]),
            target_ms=1e3 * cfg.dt,
            target_p99_ms=1e3 * cfg.dt,
        ),
    ]
