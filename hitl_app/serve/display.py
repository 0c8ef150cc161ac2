"""The display thread: every viser call of ``hitl-app serve``, off the app's loop.

viser's calls can wait on its locks and on slow browsers (up to 170 ms measured on a loaded
2-core machine); on the loop they would hold up console events and input. :class:`Display`
runs on a thread of its own. Each pass it compares the latest
:class:`~hitl_app.serve.state.ServeState` with the one it drew and draws what changed, draws
the session's latest snapshot (one atomic scene update a tick), the plots about 4 times a
second and the status twice. The status texts are pure functions of what they show.
"""

from __future__ import annotations

import dataclasses
import math
import queue
import threading
import time
from collections.abc import Callable

import numpy as np

from hitl_app.gui.participant import WAITING
from hitl_app.gui.questionnaire import form_markdown, form_screen
from hitl_app.serve.state import Phase, Screen, ServeState
from hitl_app.session.display import WARN_P95_MS, display_stats

__all__ = [
    "Display",
    "device_test_text",
    "display_lines",
    "presence_text",
    "session_text",
    "shown",
]

PLOT_PERIOD_S = 0.25  # live plots 4 times a second
STATUS_PERIOD_S = 0.5


def shown(v: object) -> str:
    """A device value from a browser, for the console: a finite number, or "bad"."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return "bad"
    try:
        f = float(v)
    except OverflowError:
        return "bad"
    return f"{f:+.2f}" if math.isfinite(f) else "bad"


def screen_of(state: ServeState, snap_state: str | None) -> Screen | None:
    """The participant's screen: the state's, but while a session runs its snapshot says
    (paused by the experimenter, or for the participant's absence; else the scene)."""
    if state.phase == Phase.RUNNING and snap_state in ("running", "paused"):
        if snap_state == "paused":
            return ("away" if state.away_paused else "paused", "", None)
        return None
    return state.screen


def session_text(state: ServeState) -> str | None:
    """The console's line about the running session (None when none runs)."""
    s, st = state.session, state.settings
    if s is None or not state.active:
        return None
    snap = s.snapshot
    what = "countdown" if state.phase == Phase.COUNTDOWN else snap.state
    who = "simulated participant (pilot)" if st and st.simulated else "person"
    warn = (
        f"⚠ **No input from the participant for {state.no_input_s:.0f} s** (device"
        f" {st.device if st else '?'}): is the device working, is the participant steering?\n\n"
        if state.no_input_s > 0
        else ""
    )
    return (
        f"{warn}**{what}** · {st.label if st else ''} · {who} · condition"
        f" {s.config.controller.mode} · device {st.device if st else ''}\n\n"
        f"t = {snap.t:6.1f} / {s.duration_s:g} s · tick {snap.k}\n\nLog: `{s.path}`"
    )


def presence_text(p: dict, session, notes: tuple[str, ...]) -> str:
    """The Participant panel: presence (``Presence.describe()``), the input as the loop
    reads it, push counts, input latency and the recent notes."""
    lines = [
        f"**{'AWAY: ' + ', '.join(p['reasons']) if p['away'] else 'present'}**",
        "",
        f"- view: participant browser {p['view_participant']},"
        f" watchers {p['view_watchers'] or 'none'}",
        f"- wrapper page socket: participant {p['socket_participant']},"
        f" watchers {p['socket_watchers'] or 'none'}, hidden {p['hidden']}",
    ]
    smp = session.input_status if session is not None and session.person else None
    if smp is not None:
        age = f"{smp.age_s * 1e3:.0f} ms" if smp.age_s is not None else "-"
        lines.append(
            f"- input {smp.device}: raw {smp.raw}, u_h {smp.u_h:+.3f}, age {age},"
            f" flags {', '.join(smp.flags) or 'none'}"
        )
        dropped = f", {session.dropped_inputs} dropped (the session process is not reading)"
        lines.append(
            f"- pushes: {smp.accepted} accepted, {smp.invalid} invalid,"
            f" {smp.nonfinite} non-finite{dropped if session.dropped_inputs else ''}"
        )
        lat = session.latency_ms(last=250)
        if len(lat):
            lines.append(
                f"- input latency (arrival to tick): p50 {np.median(lat):.1f} ms,"
                f" p99 {np.percentile(lat, 99):.1f} ms"
            )
        lines += display_lines(session)
    if notes:
        lines += ["", "Recent:", *[f"- {n}" for n in notes[-6:]]]
    return "\n".join(lines)


def display_lines(session) -> list[str]:
    """The participant's display latency, live (the page's own measurement, on its machine:
    :mod:`hitl_app.session.display`), with a warning when its p95 is above
    :data:`~hitl_app.session.display.WARN_P95_MS`."""
    shown = list(getattr(session, "display_ms", ()))[-500:]
    info = getattr(session, "display_info", {}) or {}
    if not shown:
        return ["- display latency: no sample from the page yet"] if info else []
    st = display_stats(shown)
    fps = info.get("fps")
    fps_text = f"{fps:.0f} fps" if isinstance(fps, int | float) else "fps -"
    out = [
        f"- display latency (input to drawn, the page's machine): p50 {st['p50']:.0f} ms,"
        f" p95 {st['p95']:.0f} ms, max {st['max']:.0f} ms over {st['samples']} inputs;"
        f" {fps_text}; renderer {str(info.get('renderer') or '?')[:60]}"
    ]
    if st["samples"] >= 10 and st["p95"] > WARN_P95_MS:
        out.append(
            f"- **warning: the page draws late (p95 {st['p95']:.0f} ms > {WARN_P95_MS:.0f} ms):"
            " a faster machine or a GPU for the participant's browser**"
        )
    return out


def device_test_text(sockets: dict[int, dict], now: float) -> str:
    """The Device test panel: each wrapper page's gamepad axes and keys, and its age."""
    dev = []
    for cid, info in sorted(sockets.items()):
        axes = info.get("axes")
        ax = ", ".join(shown(a) for a in axes[:8]) if isinstance(axes, list) and axes else "-"
        dev.append(
            f"- socket {cid} ({info.get('role')}): gamepad {info.get('pad', 'none')};"
            f" axes [{ax}]; keys {shown(info.get('keys', 0))};"
            f" last message {1e3 * (now - info.get('t', now)):.0f} ms ago"
        )
    return "\n".join(dev) or "No wrapper page connected."


class Display:
    """The display thread (see the module docstring).

    Parameters
    ----------
    state : callable () -> ServeState
        The latest state (the conductor's; read, never written).
    participant, console : ParticipantView, ExperimenterConsole
    presence : Presence
        Described in the status.
    sockets : dict
        The wrapper pages' device-test values (the router's).
    report : callable (str)
        Where a failed draw is told (a note), from this thread.
    """

    def __init__(
        self,
        state: Callable[[], ServeState],
        *,
        participant,
        console,
        presence,
        sockets: dict[int, dict],
        report: Callable[[str], None],
    ) -> None:
        self.state, self.participant, self.console = state, participant, console
        self.presence, self.sockets, self.report = presence, sockets, report
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._drawn = ServeState()  # what the pages show (the widgets' first state)
        self._screen: Screen | None = None
        self._form = None  # the questionnaire item drawn
        self._last_k = -1

    def call(self, fn: Callable[..., object], *args: object) -> None:
        """Queue a viser call for the display thread (from any thread)."""
        self._calls.put((fn, args))

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="hitl-display", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        next_plot = next_status = 0.0
        while not self._stop.is_set():
            self._drain()
            s = self.state().session
            if s is None:
                time.sleep(0.1)
            else:
                s.wait_snapshot(0.1)
            self._drain()
            now = time.monotonic()
            try:
                state = self.state()
                self._draw_state(state)
                if self._draw_snapshot(state) and now >= next_plot:
                    next_plot = now + PLOT_PERIOD_S
                    self.console.update_plots()
            except Exception as err:  # a bug or a browser gone mid-update: draw on
                self.report(f"display: {type(err).__name__}: {err}")
            if now >= next_status:
                next_status = now + STATUS_PERIOD_S
                self._status()

    def _drain(self) -> None:
        while True:
            try:
                fn, args = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                fn(*args)
            except Exception as err:  # a browser gone mid-update must not stop the display
                self.report(f"display: {type(err).__name__}: {err}")

    def _draw_state(self, new: ServeState) -> None:
        """Draw what changed since the state drawn last."""
        old, p, c = self._drawn, self.participant, self.console
        self._drawn = new
        # the device first: every page message carries the page's whole state, the device
        # with it, and one sent before it (the new session's slider range) with the last
        # session's device would switch the page's controls back for a moment
        if new.device != old.device:
            p.set_device(new.device)
        if new.session is not old.session and new.session is not None:
            s = new.session
            c.history.clear()
            self._last_k = -1  # the new session's ticks count from 0 again
            p.set_track(s.track, s.duration_s)
            p.set_slider(s.config.input.full_scale, s.config.input.slider_spring)
        if new.label != old.label:
            p.set_label(WAITING if new.label is None else new.label)
        if new.ended != old.ended:
            p.set_deviation(None)
            c.refresh_sessions()
        if new.console != old.console and new.console is not None:
            c.set_state(new.console.text)
        if new.study != old.study and new.study is not None:
            c.set_study_state(new.study.text)
        if new.plan != old.plan and new.plan is not None:
            c.set_study_plan(new.plan)
        if new.study_participant != old.study_participant and new.study_participant:
            c.set_study_participant(new.study_participant)
        s = new.session
        screen = screen_of(new, s.snapshot.state if s is not None else None)
        if screen is not None and screen[0] == "questionnaire":
            if new.form is not None and (screen != self._screen or new.form != self._form):
                self._screen, self._form = screen, new.form
                msg = form_screen(**dataclasses.asdict(new.form))
                p.show_form(msg, form_markdown(msg))
        elif screen != self._screen:
            self._screen, self._form = screen, None
            p.show_screen(*(screen or (None,)))

    def _draw_snapshot(self, state: ServeState) -> bool:
        """The session's latest snapshot on the participant page and into the plots'
        history; False when no session is running."""
        s = state.session
        snap = s.snapshot if s is not None else None
        if snap is None or snap.state not in ("running", "paused"):
            return False
        if snap.k != self._last_k:
            self._last_k = snap.k
            self.participant.update(snap)
            self.console.history.add(snap)
        return True

    def _status(self) -> None:
        state = self.state()
        try:
            text = session_text(state)
            if text is not None:
                self.console.set_state(text)
            p = self.presence.describe()
            self.console.set_status(presence_text(p, state.session, state.notes))
            self.console.set_device_test(device_test_text(self.sockets, time.perf_counter()))
        except RuntimeError:  # a set changed on the loop while we read it: next time
            pass
        except Exception as err:  # never the end of the display thread
            self.report(f"status: {type(err).__name__}: {err}")
