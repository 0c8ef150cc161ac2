"""``hitl-app bench --only gui``: the live loop with everything on, measured.

A :class:`~hitl_app.gui.app.ServeApp` runs in-process (free ports on 127.0.0.1) with a
headless Chromium on the participant's wrapper page, whose fake gamepad (an init script in
place of ``navigator.getGamepads``) streams a changing axis over the websocket, and a second
page on the console with the live plots open; the session logs as usual. Over 60 s (20 s
with ``quick``) it reports

- the loop's jitter (wake-up minus deadline) p50 / p99 and the overruns, from the session
  loop's own ring buffer;
- the tick's compute time;
- the input latency: from a gamepad message arriving at the server to the tick that reads it
  (target: within one tick, 40 ms at 25 Hz).
"""

from __future__ import annotations

import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np

from hitl_app.bench import Timing, _timing
from hitl_app.config import apply_overrides, load_preset
from hitl_app.errors import HitlError

__all__ = ["bench_gui"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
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


def bench_gui(*, quick: bool = False) -> list[Timing]:
    """Loop jitter, overruns, compute and gamepad latency with a browser and the console on:
    once with the browsers at normal priority (participant's and experimenter's browser on
    this same 2-core machine, rendering WebGL in software) and once with them at the lowest
    CPU priority, which stands for the lab's setup: the participant's browser on its own
    machine (a GPU renders the scene)."""
    out = _bench_gui_once(quick=quick, niceness=0)
    out += _bench_gui_once(quick=quick, niceness=19)
    return out


def _bench_gui_once(*, quick: bool, niceness: int) -> list[Timing]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise HitlError("bench gui needs playwright (pip install playwright)") from None
    if not Path(CHROMIUM).exists():
        raise HitlError(f"bench gui needs {CHROMIUM} (apt-get install chromium)")
    from hitl_app.gui.app import ServeApp, ServeOptions
    from hitl_app.gui.experimenter import SessionSettings

    duration = 20.0 if quick else 60.0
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
            )
        )
        th = app.run_in_thread()
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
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
                console.get_by_role("tab", name="Live plots").click(timeout=20_000)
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
                report = session.loop.timing_report()
                arrays = session.loop.timing_arrays()
                latency = app.hub.latency_ms()
                app.call(app.abort)
                _wait(lambda: not app.active, 20, "the end")
                browser.close()
        finally:
            app.stop_threadsafe("bench done")
            th.join(20)
    label = "browsers at nice 19" if niceness else "browsers on the same CPUs"
    n = min(len(arrays["jitter_s"]), int(duration * cfg.rate_hz))
    jitter = arrays["jitter_s"][-n:] * 1e3
    compute = arrays["compute_s"][-n:] * 1e3
    over = int(report["overruns"])
    ticks = int(report["ticks"])
    return [
        _timing(
            f"gui jitter, {label} ({over} overruns/{ticks} ticks)",
            jitter,
            target_ms=1.0,
            target_p99_ms=2.0,
        ),
        _timing(f"gui tick compute, {label}", compute, target_ms=5.0, target_p99_ms=20.0),
        _timing(
            f"gui gamepad arrival -> tick, {label}",
            latency if len(latency) else np.array([np.nan]),
            target_ms=1e3 * cfg.dt,
            target_p99_ms=1e3 * cfg.dt,
        ),
    ]
