"""The experimenter's console: a second viser server (localhost only by default).

The controls are docked left, their tabs (Session, Study, Device test, Recorded sessions)
on one row at 1280 x 800; the live plots are a panel of their own beside them, over viser's
3D canvas, which the console does not use. The tabs:

- **Session**: participant id, study, preset, scenario, condition (adaptive | fixed), duration,
  input device, who steers (the person, or the simulated participant for a pilot), block
  (practice | trial n of N); Start, Pause, Resume, Abort, Break screen; the session's state
  and log path; a warning at the top of the state when the running session has had no
  input from the participant for 10 s (:class:`hitl_app.serve.conductor.NoInputRule`).
- **Study**: a study (built-in name or TOML file), the participant id (empty: the next one),
  pilot, simulated participant, auto-advance; "Assign / resume" shows the participant's plan
  (condition order, Latin-square row, every step done or pending), "Start next step" runs the
  next pending step (a practice or trial session, or a break with its countdown on the
  participant page), "Abort step" ends it (a trial's log then ends "aborted by the
  experimenter", and resume redoes it under a new file name).
- **Participant**: the participant's browsers (viser view, wrapper page, watchers), away
  state, the input as the loop reads it (device, raw, u_h, flags, age), push counts.
- **Device test**: the live gamepad axes and buttons and the arrow keys, whatever the active
  device.
- **Live plots** (the panel beside them; uPlot, refreshed a few times a second, not every
  tick): d_m, u_h, u_a; K_h_hat against K_a; Q_h_hat; closed-loop eigenvalue real parts;
  loop jitter and compute.
- **Recorded sessions**: the log files in the sessions folder, newest first: participant,
  condition, duration and end reason of each (:func:`~hitl_app.log.listing.describe_log`),
  with paths; "Watch it" serves the chosen one's replay view (the participant's scene and
  these plots, played back: :mod:`hitl_app.gui.replay_view`) and shows its link.

Buttons only post intents to the app on its asyncio loop (``post``); the console computes
nothing of the controller, it plots :class:`~hitl_app.session.snapshot.Snapshot` values.
"""

from __future__ import annotations

import html
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import viser

from hitl_app.config import PERSON_DEVICES, PERSON_MODES, preset_names
from hitl_app.log.listing import describe_log
from hitl_app.session.snapshot import Snapshot
from hitl_app.study.config import study_names
from hitl_app.study.fields import MAX_ID_CHARS, MAX_PATH_CHARS, too_long
from hitl_app.study.runner import FILE_CHOICE, SessionSettings, StudyRequest

__all__ = ["ConsoleActions", "ExperimenterConsole", "History", "SessionSettings"]

PLOT_WINDOW_S = 30.0
CONTROLS_WIDTH_PX = 430  # the tabs Session, Study, Device test, Recorded sessions on one row
PANEL_PAD_PX = 15  # viser's gap around a floating panel (client/src/dock/types.ts)
PLOTS_DEFAULT_PX = (1280 - CONTROLS_WIDTH_PX, 800)  # the canvas of a 1280 x 800 window
PLOTS_IN_VIEW = 3  # plots one above the other in the panel's height (the rest scroll)
# every numeric field has bounds, checked here (a browser can send anything): viser keeps an
# int field's value as a Python int and cannot serialise one beyond 64 bits, which locked
# every console out ("Connecting…"); the fields hold floats, clamped when read
MAX_DURATION_S = 4 * 3600.0
MAX_TRIALS = 1000
NO_LOGS = "(no logs yet)"
_COLOURS = ("#4c9be8", "#e8834c", "#5ac86e", "#c85ab4", "#e8d44c", "#8c8c8c")


class ConsoleActions(Protocol):
    """What the console can ask of the app (called on the app's loop)."""

    def start(self, settings: SessionSettings) -> None: ...
    def pause(self) -> None: ...
    def resume(self) -> None: ...
    def abort(self) -> None: ...
    def show_break(self) -> None: ...
    def study_assign(self, request: StudyRequest) -> None: ...
    def study_next(self, *, auto: bool) -> None: ...
    def study_abort(self) -> None: ...
    def study_auto(self, on: bool) -> None: ...
    def watch(self, path: Path) -> None: ...
    def unwatch(self) -> None: ...


class History:
    """The last ``PLOT_WINDOW_S`` of snapshots as columns for the plots (one thread)."""

    FIELDS = (
        ["t", "d_m", "u_h", "u_a"]
        + [f"K_h_hat{i}" for i in range(3)]
        + [f"K_a{i}" for i in range(3)]
        + [f"Q_h_hat{i}" for i in range(3)]
        + [f"eig{i}" for i in range(3)]
        + ["jitter_ms", "compute_ms"]
    )

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.data = np.full((capacity, len(self.FIELDS)), np.nan)
        self.n = 0
        self.last_k = -1

    def clear(self) -> None:
        self.n = 0
        self.last_k = -1

    def add(self, s: Snapshot) -> None:
        if s.k == self.last_k:
            return
        self.last_k = s.k

        def three(v: tuple) -> list[float]:
            v = list(v)[:3]
            return v + [math.nan] * (3 - len(v))

        row = [s.t, s.x[0] if s.x else math.nan, s.u_h, s.u_a]
        row += three(s.K_h_hat) + three(s.K_a) + three(s.q_h_hat) + three(s.eig_real)
        row += [s.jitter_ms, s.compute_ms]
        self.data[self.n % self.capacity] = row
        self.n += 1

    def columns(self, *names: str) -> tuple[np.ndarray, ...]:
        """Oldest-first columns, rows where every named column is finite."""
        m = min(self.n, self.capacity)
        idx = np.arange(self.n - m, self.n) % self.capacity
        cols = [self.FIELDS.index(n) for n in names]
        block = self.data[idx][:, cols]
        ok = np.all(np.isfinite(block), axis=1)
        block = block[ok]
        return tuple(np.ascontiguousarray(block[:, j]) for j in range(block.shape[1]))


def _series(labels: list[str]) -> tuple[dict, ...]:
    out: list[dict] = [{"label": "t [s]"}]
    for i, lab in enumerate(labels):
        dash = [6, 4] if lab.startswith("K_a") else None
        s: dict[str, Any] = {"label": lab, "stroke": _COLOURS[i % 3 if dash else i], "width": 1.5}
        if dash:
            s["dash"] = dash
        out.append(s)
    return tuple(out)


# plot title -> (column names, labels)
PLOTS: dict[str, tuple[list[str], list[str]]] = {
    "deviation and inputs": (["d_m", "u_h", "u_a"], ["d_m [m]", "u_h", "u_a"]),
    "K_h_hat (solid) vs K_a (dashed)": (
        [f"K_h_hat{i}" for i in range(3)] + [f"K_a{i}" for i in range(3)],
        ["K_h_hat d_m", "K_h_hat d_v", "K_h_hat psi", "K_a d_m", "K_a d_v", "K_a psi"],
    ),
    "Q_h_hat (diagonal)": ([f"Q_h_hat{i}" for i in range(3)], ["q d_m", "q d_v", "q psi"]),
    "closed-loop Re(eig) [1/s]": ([f"eig{i}" for i in range(3)], ["eig 1", "eig 2", "eig 3"]),
    "loop timing [ms]": (["jitter_ms", "compute_ms"], ["jitter", "compute"]),
}


def bounded(value: object, lo: float, hi: float, fallback):
    """``value`` as a float within ``[lo, hi]``; ``fallback`` when it is no finite number."""
    if isinstance(value, bool):
        return fallback
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        return fallback
    if not math.isfinite(v):
        return fallback
    return min(max(v, lo), hi)


class ExperimenterConsole:
    """Widgets of the console and their refresh (see the module docstring).

    Parameters
    ----------
    server : viser.ViserServer
    actions : ConsoleActions
        Called on the app's loop through ``post``.
    post : callable (fn) -> None
        Runs ``fn`` on the app's asyncio loop (``loop.call_soon_threadsafe``).
    sessions_dir : Path
    defaults : dict
        Initial values: ``participant``, ``study``, ``preset``, ``duration_s``, ``device``.
    rate_hz : float, optional
        Tick rate, for the plot buffer size.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        actions: ConsoleActions,
        post: Callable[[Callable[[], None]], None],
        sessions_dir: Path,
        defaults: dict,
        rate_hz: float = 25.0,
    ) -> None:
        self.server = server
        self.actions = actions
        self.post = post
        self.sessions_dir = Path(sessions_dir)
        self.history = History(int(PLOT_WINDOW_S * rate_hz))
        gui = server.gui
        gui.configure_theme(
            show_share_button=False,
            show_logo=False,
            control_width="large",
            dark_mode=False,
        )
        # the window is the console's: the controls docked left, the live plots in a panel of
        # their own filling the rest (the empty 3D canvas of viser's default is covered)
        gui.main_panel.dock_left()
        gui.main_panel.set_width(CONTROLS_WIDTH_PX)
        gui.set_panel_label("hitl_app console")
        names = preset_names()
        preset = defaults.get("preset", "paper")
        tabs = gui.add_tab_group()
        with tabs.add_tab("Session"):
            self.participant = gui.add_text("Participant id", defaults.get("participant", "P01"))
            self.study = gui.add_text("Study", defaults.get("study", "adhoc"))
            self.preset = gui.add_dropdown("Preset", names, initial_value=preset)
            self.scenario = gui.add_dropdown("Scenario", names, initial_value=preset)
            self.condition = gui.add_dropdown(
                "Condition", PERSON_MODES, initial_value=defaults.get("mode", "adaptive")
            )
            self.duration = gui.add_number(
                "Duration (s)",
                bounded(defaults.get("duration_s", 120.0), 1.0, MAX_DURATION_S, 120.0),
                min=1.0,
                max=MAX_DURATION_S,
                step=1.0,
            )
            self.device = gui.add_dropdown(
                "Input device",
                PERSON_DEVICES,
                initial_value=defaults.get("device", "slider"),
            )
            self.who = gui.add_dropdown(
                "Who steers", ("person", "simulated (pilot)"), initial_value="person"
            )
            self.block = gui.add_dropdown("Block", ("practice", "trial"), initial_value="trial")
            self.trial = gui.add_number("Trial n", 1.0, min=1.0, max=float(MAX_TRIALS), step=1.0)
            self.trials = gui.add_number("of N", 1.0, min=1.0, max=float(MAX_TRIALS), step=1.0)
            self.start_btn = gui.add_button("Start", color="green")
            self.pause_btn = gui.add_button("Pause")
            self.resume_btn = gui.add_button("Resume")
            self.abort_btn = gui.add_button("Abort", color="red")
            self.break_btn = gui.add_button("Break screen")
            self.state = gui.add_markdown("No session yet.")
            self.status = gui.add_markdown("No browser connected.")
        with tabs.add_tab("Study"):
            choices = (*study_names(), FILE_CHOICE)
            first = defaults.get("study_choice") or (
                "quick-study" if "quick-study" in choices else choices[0]
            )
            self.study_choice = gui.add_dropdown("Study", choices, initial_value=first)
            self.study_file = gui.add_text("Study file (TOML)", defaults.get("study_file", ""))
            self.study_participant = gui.add_text("Participant id (empty: next)", "")
            self.study_pilot = gui.add_checkbox("Pilot", False)
            self.study_simulated = gui.add_checkbox("Simulated participant (pilot)", False)
            self.study_auto_box = gui.add_checkbox("Auto-advance", False)
            self.assign_btn = gui.add_button("Assign / resume", color="blue")
            self.next_btn = gui.add_button("Start next step", color="green")
            self.study_abort_btn = gui.add_button("Abort step", color="red")
            self.study_state = gui.add_markdown(
                "Choose a study and a participant id (empty: the next participant), then"
                " **Assign / resume**. Study, participant, pilot and simulated are read then."
            )
            self.study_plan = gui.add_markdown("")
        with tabs.add_tab("Device test"):
            self.device_test = gui.add_markdown("No gamepad or key messages yet.")
        with tabs.add_tab("Recorded sessions"):
            self.refresh_btn = gui.add_button("Refresh list")
            self.watching = WatchControls(gui, actions, post)
            self.sessions = gui.add_markdown("")
        # floating over viser's (unused) 3D canvas, beside the docked controls: sized for a
        # 1280 x 800 window (:data:`PLOTS_DEFAULT_PX`; a larger one can drag it wider). A
        # browser's canvas size cannot size it: viser's camera messages report the whole
        # window and the canvas by turns, and each resize redraws (and rescales) every plot.
        # Placed before the plots are added: a plot created in a panel without a size draws
        # no lines
        self.plots_panel = gui.add_panel()
        self.plots: dict[str, Any] = {}
        self._plots_size: tuple[float, float] | None = None
        self.fit_plots(*PLOTS_DEFAULT_PX)
        with self.plots_panel.add_tab("Live plots"):
            for title, (cols, labels) in PLOTS.items():
                # two points, not none: viser keeps the x range relative to the data's, and
                # an empty first data set leaves it NaN for good (no lines, no x axis)
                start = (np.array([0.0, 1.0]), *(np.zeros(2) for _ in cols))
                self.plots[title] = gui.add_uplot(
                    start,
                    _series(labels),
                    title=title,
                    scales={"x": {"time": False}},
                    height=self._plot_height,
                )
        self._wire()
        self.refresh_sessions()

    # ------------------------------------------------------------------ layout
    def fit_plots(self, canvas_w: float, canvas_h: float) -> None:
        """Size the plots' panel to a canvas of ``canvas_w`` x ``canvas_h`` CSS pixels (the
        window beside the docked controls) and each plot to show :data:`PLOTS_IN_VIEW` of
        them at once; a change of less than 8 px is left alone."""
        w = max(320.0, float(canvas_w) - 2 * PANEL_PAD_PX)
        h = max(240.0, float(canvas_h) - 2 * PANEL_PAD_PX)
        old = self._plots_size
        if old is not None and abs(old[0] - w) < 8 and abs(old[1] - h) < 8:
            return
        self._plots_size = (w, h)
        self.plots_panel.float(x=PANEL_PAD_PX, y=PANEL_PAD_PX, width=w, height=h)
        self._plot_height = int(max(150.0, (h - 60.0) / PLOTS_IN_VIEW - 24.0))  # tabs, legends
        for plot in self.plots.values():
            plot.height = self._plot_height

    # ------------------------------------------------------------------ intents
    def settings(self) -> SessionSettings:
        """The form's values (read on any thread)."""
        return SessionSettings(
            participant=str(self.participant.value).strip(),  # empty: Start refuses it
            study=str(self.study.value).strip() or "adhoc",
            preset=str(self.preset.value),
            scenario=str(self.scenario.value),
            condition=str(self.condition.value),
            duration_s=bounded(self.duration.value, 1.0, MAX_DURATION_S, None),
            device=str(self.device.value),
            simulated=str(self.who.value).startswith("simulated"),
            block=str(self.block.value),
            trial=int(bounded(self.trial.value, 1, MAX_TRIALS, 1)),
            trials=int(bounded(self.trials.value, 1, MAX_TRIALS, 1)),
        )

    def study_request(self) -> StudyRequest:
        """The Study tab's choice (read on any thread)."""
        choice = str(self.study_choice.value)
        study = str(self.study_file.value).strip() if choice == FILE_CHOICE else choice
        return StudyRequest(
            study=study,
            participant=str(self.study_participant.value).strip(),
            pilot=bool(self.study_pilot.value),
            simulated=bool(self.study_simulated.value),
        )

    def _wire(self) -> None:
        a, post = self.actions, self.post

        def clamp(handle, lo: float, hi: float, fallback: float, whole: bool):
            def _(_) -> None:  # show what will be used (the field's bounds, a whole number)
                v = bounded(handle.value, lo, hi, fallback)
                v = float(round(v)) if whole else v
                if v != handle.value:
                    handle.value = v

            handle.on_update(_)

        def bound_text(handle, name: str, limit: int, say: Callable[[str], None]) -> None:
            last = [str(handle.value)]

            def _(_) -> None:  # a value too long is not taken: the last one is put back
                why = too_long(handle.value, name=name, limit=limit)
                if why is None:
                    last[0] = str(handle.value)
                    return
                handle.value = last[0]
                say(f"{why}: not taken.")

            handle.on_update(_)

        for handle, name, limit, say in (
            (self.participant, "Participant id", MAX_ID_CHARS, self.set_state),
            (self.study, "Study", MAX_ID_CHARS, self.set_state),
            (self.study_file, "Study file", MAX_PATH_CHARS, self.set_study_state),
            (self.study_participant, "Participant id", MAX_ID_CHARS, self.set_study_state),
        ):
            bound_text(handle, name, limit, say)
        clamp(self.duration, 1.0, MAX_DURATION_S, 120.0, False)
        clamp(self.trial, 1.0, MAX_TRIALS, 1.0, True)
        clamp(self.trials, 1.0, MAX_TRIALS, 1.0, True)

        def start(_) -> None:
            st = self.settings()
            post(lambda: a.start(st))

        self.start_btn.on_click(start)
        self.pause_btn.on_click(lambda _: post(a.pause))
        self.resume_btn.on_click(lambda _: post(a.resume))
        self.abort_btn.on_click(lambda _: post(a.abort))
        self.break_btn.on_click(lambda _: post(a.show_break))
        self.refresh_btn.on_click(lambda _: self.refresh_sessions())

        def assign(_) -> None:
            req = self.study_request()
            post(lambda: a.study_assign(req))

        def next_step(_) -> None:
            auto = bool(self.study_auto_box.value)
            post(lambda: a.study_next(auto=auto))

        def auto(_) -> None:
            on = bool(self.study_auto_box.value)
            post(lambda: a.study_auto(on))

        self.assign_btn.on_click(assign)
        self.next_btn.on_click(next_step)
        self.study_abort_btn.on_click(lambda _: post(a.study_abort))
        self.study_auto_box.on_update(auto)

    # ------------------------------------------------------------------ refresh
    def set_state(self, text: str) -> None:
        if self.state.content != text:
            self.state.content = text

    def set_status(self, text: str) -> None:
        if self.status.content != text:
            self.status.content = text

    def set_study_state(self, text: str) -> None:
        if self.study_state.content != text:
            self.study_state.content = text

    def set_study_plan(self, text: str) -> None:
        if self.study_plan.content != text:
            self.study_plan.content = text

    def set_study_participant(self, pid: str) -> None:
        """Fill in the assigned id, so that a later "Assign / resume" resumes this one."""
        if self.study_participant.value != pid:
            self.study_participant.value = pid

    def set_device_test(self, text: str) -> None:
        if self.device_test.content != text:
            self.device_test.content = text

    def update_plots(self) -> None:
        """Send the plot window (call a few times a second)."""
        for title, (cols, _) in PLOTS.items():
            data = self.history.columns("t", *cols)
            if len(data[0]) >= 2:
                self.plots[title].data = data

    def refresh_sessions(self) -> None:
        """List the session logs (ad hoc and in study folders), newest first: participant,
        condition, duration and how it ended, with paths."""
        d = self.sessions_dir
        found = [*d.glob("*.mcap"), *d.glob("*/*.mcap")]
        files = sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)
        self.sessions.content = (
            _log_rows(d, files) if files else f"No session logs in `{d.resolve()}` yet."
        )
        if getattr(self, "watching", None) is not None:
            self.watching.set_logs(d, files[:40])


def _log_rows(d: Path, files: list[Path]) -> str:
    """The recorded sessions' list (markdown), newest first, 40 at most."""
    rows = [f"{len(files)} log(s) in `{d.resolve()}`:", ""]
    for p in files[:40]:
        st = p.stat()
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(st.st_mtime))
        info = describe_log(p)
        if "error" in info:
            what = f"not a readable session log ({info['error'].rsplit(': ', 1)[-1]})"
        else:
            dur = info["duration_s"]
            what = (
                f"**{info['participant']}**, {info['condition']},"
                f" {'?' if dur is None else f'{dur:.1f} s'}, {info['end_reason']}"
            )
        rows.append(f"- {what}: `{p.resolve()}` ({st.st_size / 1024:.0f} KiB, {when})")
    if len(files) > 40:
        rows.append(f"- ... and {len(files) - 40} older")
    return "\n".join(rows)


class WatchControls:
    """The Recorded sessions tab's Watch: a log to choose (the listed ones), "Watch it"
    (the app serves its replay view, :class:`hitl_app.gui.replay_view.ReplayHost`) and
    "Stop watching", and a line saying what happened, with the view's link."""

    def __init__(self, gui, actions: ConsoleActions, post) -> None:
        self.actions, self.post = actions, post
        self.choice = gui.add_dropdown("Log to watch", (NO_LOGS,))
        self.button = gui.add_button("Watch it (replay view)", color="blue")
        self.stop_button = gui.add_button("Stop watching")
        self.link = gui.add_html("")
        self.paths: dict[str, Path] = {}
        self.button.on_click(lambda _: self.clicked())
        self.stop_button.on_click(lambda _: post(actions.unwatch))

    def set_logs(self, folder: Path, files: list[Path]) -> None:
        """The logs to choose from (newest first), named from ``folder``."""
        self.paths = {str(p.relative_to(folder)): p for p in files}
        names = tuple(self.paths) or (NO_LOGS,)
        if tuple(self.choice.options) != names:
            keep = self.choice.value if self.choice.value in names else names[0]
            self.choice.options = names
            self.choice.value = keep

    def clicked(self) -> None:
        """Watch it: the chosen log to the app (which serves its replay view)."""
        path = self.paths.get(str(self.choice.value))
        if path is None:
            self.say("Choose a log first (Refresh list when it is not there).")
            return
        self.say(f"Opening <code>{html.escape(path.name)}</code> &hellip;")
        self.post(lambda: self.actions.watch(path))

    def say(self, text: str, url: str | None = None) -> None:
        """What Watch did: a line of HTML and the replay view's link (a tab of its own)."""
        link = ""
        if url is not None:
            u = html.escape(url, quote=True)
            link = (
                f'<p style="margin:4px 0"><a href="{u}" target="_blank" rel="noopener"'
                f' style="font-weight:700">Open the replay view</a><br>'
                f'<span style="font-size:12px;word-break:break-all">{html.escape(url)}</span></p>'
            )
        content = f'<div style="font-size:14px;padding:0 8px">{text}{link}</div>'
        if self.link.content != content:
            self.link.content = content
