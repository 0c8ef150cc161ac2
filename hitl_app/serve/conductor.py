"""The rules of a day with one participant, one session at a time: no viser, no threads.

:class:`Conductor` runs on the app's asyncio loop. It starts a session (the instructions
first, for a person's first one), counts down, runs it and shows its end; it pauses, resumes
and aborts for the experimenter; it shows the Break screen; it applies the away rule (input
neutral at once, the session pauses after ``LiveConfig.pause_grace_s`` away, resumes when the
participant is back); a participant's page that connects while nothing runs starts the next
session (``autostart``) or sees the waiting screen.

It decides and writes a new :class:`~hitl_app.serve.state.ServeState`; it never draws. The
sessions come from a :class:`SessionHost` (a :class:`~hitl_app.session.process.SessionProcess`,
or :class:`~hitl_app.session.process.InProcessHost`), which a test replaces by a fake.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from hitl_app.config import SessionConfig, load_preset
from hitl_app.errors import HitlError
from hitl_app.gui.wording import instructions_text
from hitl_app.log.paths import SessionIds
from hitl_app.serve.state import GET_READY_SCREEN, WAITING_SCREEN, Phase, Said, ServeState
from hitl_app.session.runtime import SessionResult
from hitl_app.session.snapshot import Snapshot
from hitl_app.study.runner import SessionSettings

__all__ = [
    "AwayRule",
    "Conductor",
    "NoInputRule",
    "PresenceLike",
    "Session",
    "SessionHost",
    "settings_config",
]

NOTES_KEPT = 8
NO_INPUT_WARN_S = 10.0  # the console warns after this long without the participant's input


class Session(Protocol):
    """A served session, whichever process runs it (what the conductor and routing use)."""

    config: SessionConfig
    path: Path
    track: Any
    duration_s: float
    person: bool
    snapshot: Snapshot

    @property
    def reason(self) -> str: ...
    def push(self, value: object, device: str, t_received: float | None = None) -> None: ...
    def set_away(self, away: bool) -> None: ...
    def pause(self, why: str) -> None: ...
    def resume(self, why: str) -> None: ...
    def stop(self, reason: str) -> None: ...
    def event(self, message: str, *, level: str = "info") -> None: ...
    async def run(self) -> SessionResult: ...


class SessionHost(Protocol):
    """Creates sessions (blocking: the conductor calls it off the loop)."""

    def open(
        self,
        config: SessionConfig,
        *,
        person: bool,
        ids: SessionIds,
        sessions_dir: str | Path,
        duration_s: float | None = None,
        extra_metadata: dict | None = None,
    ) -> Session: ...


class PresenceLike(Protocol):
    """Whether the participant is there (:class:`~hitl_app.gui.presence.Presence`)."""

    @property
    def away(self) -> bool: ...
    def reasons(self) -> list[str]: ...
    def set_needs_websocket(self, needs: bool) -> None: ...


def settings_config(
    st: SessionSettings, *, preset: str, config: SessionConfig | None
) -> SessionConfig:
    """The config of an ad-hoc session: its preset (``config`` when it is serve's own preset,
    loaded with ``--config``/``--set``), its scenario, condition and device."""
    cfg = config if st.preset == preset and config is not None else load_preset(st.preset)
    if st.scenario != st.preset:
        cfg = cfg.model_copy(update={"scenario": load_preset(st.scenario).scenario})
    return cfg.model_copy(
        update={
            "controller": cfg.controller.model_copy(update={"mode": st.condition}),
            "input": cfg.input.model_copy(
                update={"device": "simulated" if st.simulated else st.device}
            ),
        }
    )


ONE_SESSION_OVER = (
    "waiting",
    "This session is over. Please wait for the experimenter.",
    None,
)


def next_adhoc_number(sessions_dir: Path, st: SessionSettings) -> int:
    """The number of the next autostarted session of ``st``'s participant: 1 + the highest
    ``trialN`` of their ad-hoc logs in ``sessions_dir`` (a restarted serve counts on too)."""
    from hitl_app.log.paths import sanitize_id

    try:
        study, who = sanitize_id(st.study, name="study"), sanitize_id(st.participant, name="p")
        stem = f"{study}_{who}_trial"
    except (HitlError, ValueError):  # an id no file name can hold: start says why
        return 1
    pattern = re.compile(re.escape(stem) + r"(\d+)_")
    found = [int(m.group(1)) for p in Path(sessions_dir).glob(f"{stem}*.mcap")
             if (m := pattern.match(p.name))]  # fmt: skip
    return max(found, default=0) + 1


def autostart_next(c: Conductor) -> None:
    """A participant's page connected with nothing running, under autostart: the next
    session, for the next participant (a reopened page may be a new person: the
    instructions again; its label counts on, "Session 2"); with ``one_session``, after the
    one session, the page waits for the experimenter instead."""
    if c.one_session and c.results:
        c.update(screen=ONE_SESSION_OVER, label=None)
        return
    if c.state.phase == Phase.ENDED:
        c.instructed = not c.instructions
    st = c.default_settings()
    c.start(dataclasses.replace(st, trial=next_adhoc_number(c.sessions_dir, st), trials=0))


class AwayRule:
    """Away: the input is neutral at once; past ``LiveConfig.pause_grace_s`` the running
    session pauses; back: it resumes (only a pause of this rule's own, never the
    experimenter's). Told by the presence (on the loop)."""

    def __init__(self, conductor: Conductor) -> None:
        self.c = conductor
        self._grace: asyncio.TimerHandle | None = None

    def changed(self, away: bool, reasons: list[str]) -> None:
        c = self.c
        s = c.session if c.session is not None and c.session.person else None
        if s is not None:
            s.set_away(away)
        if s is None or not c.active or s.snapshot.state not in ("running", "paused"):
            c.note("away" if away else "present", log=False)
            return
        if away:
            c.note(f"participant away: {', '.join(reasons)}; input neutral", level="warning")
            if self._grace is not None or c.state.away_paused:
                return  # still away, for other reasons: the grace time runs on
            grace = s.config.live.pause_grace_s
            self._grace = asyncio.get_running_loop().call_later(grace, self._pause, s)
        else:
            self.cancel()
            c.note("participant back")
            if c.state.away_paused and s.snapshot.state == "paused":
                s.resume("participant back")
            c.update(away_paused=False)

    def _pause(self, s: Session) -> None:
        self._grace = None
        c = self.c
        if s is c.session and c.presence.away and s.snapshot.state == "running":
            s.pause(f"participant away: {', '.join(c.presence.reasons())}")
            c.update(away_paused=True)

    def cancel(self) -> None:
        if self._grace is not None:
            self._grace.cancel()
            self._grace = None


class NoInputRule:
    """The console's warning when a running person's session has had no input from the
    participant (u_h 0) for :data:`NO_INPUT_WARN_S` of session time (pauses do not count):
    a console note and an event in the log once per quiet spell, ``no_input_s`` in the
    state for the console's status while it lasts, and a note when input is back."""

    def __init__(self, conductor: Conductor) -> None:
        self.c = conductor
        self.every_s = 0.5  # how often it looks at the snapshot

    async def watch(self, session: Session) -> None:
        """Run for the life of ``session`` (cancelled at its end)."""
        c = self.c
        last_input_t: float | None = None
        warned = False
        while True:
            await asyncio.sleep(self.every_s)
            snap = session.snapshot
            if snap.state != "running":
                continue
            if last_input_t is None:
                last_input_t = snap.t
            if snap.u_h != 0.0:
                last_input_t = snap.t
                if warned:
                    warned = False
                    c.note("participant input again")
                    c.update(no_input_s=0.0)
                continue
            quiet, limit = snap.t - last_input_t, NO_INPUT_WARN_S
            if quiet >= limit:
                if not warned:
                    warned = True
                    c.note(
                        f"no input from the participant for {limit:g} s"
                        f" (device {c.state.device}): check the device and the participant",
                        level="warning",
                    )
                c.update(no_input_s=quiet)


class Conductor:
    """One session at a time (see the module docstring); every method runs on the loop.

    Parameters
    ----------
    host : SessionHost
    presence : PresenceLike
    sessions_dir : Path
        Where ad-hoc sessions are logged.
    make_config : callable (SessionSettings) -> SessionConfig
    default_settings : callable () -> SessionSettings
        The session a connecting participant's page autostarts.
    autostart, one_session : bool
        A connecting page starts the next session; only the first (:func:`autostart_next`).
    instructions : bool
        Show them before a person's first session (and a reopened page's next).
    """

    def __init__(
        self,
        host: SessionHost,
        presence: PresenceLike,
        *,
        sessions_dir: Path,
        make_config: Callable[[SessionSettings], SessionConfig],
        default_settings: Callable[[], SessionSettings],
        autostart: bool = False,
        instructions: bool = True,
        one_session: bool = False,
    ) -> None:
        self.host, self.presence, self.sessions_dir = host, presence, Path(sessions_dir)
        self.make_config, self.default_settings = make_config, default_settings
        self.autostart, self.one_session, self.instructions = autostart, one_session, instructions
        self.state = ServeState()
        self.watchers: list[Callable[[ServeState, ServeState], None]] = []
        self.results: list[SessionResult] = []
        self.on_result: Callable[[SessionResult], None] | None = None  # serve prints it
        self.session: Session | None = None
        # what the study steps add: their own busy (an assignment, a break) and their step's end
        self.busy_elsewhere: Callable[[], bool] = lambda: False
        self.step_ended: Callable[[bool, str], None] = lambda completed, what: None
        # a questionnaire step takes the page's answers: on_answer(step, item id, value)
        self.on_answer: Callable[[int, str, Any], None] | None = None
        self.instructed = not instructions  # the participant has read them
        self.on_ready: Callable[[], None] | None = None  # what the page's Start does
        self.stop_reason: str | None = None
        self._said = 0
        self._opening = False
        self._opening_task: asyncio.Task | None = None
        self._session_task: asyncio.Task | None = None
        self.away = AwayRule(self)  # the presence tells it: away.changed(away, reasons)
        self.no_input = NoInputRule(self)

    # ------------------------------------------------------------------ state
    def update(self, **changes: Any) -> None:
        """Replace the state with ``changes``; the watchers see old and new (on the loop)."""
        old = self.state
        self.state = dataclasses.replace(old, **changes)
        for watch in self.watchers:
            watch(old, self.state)

    def said(self, text: str) -> Said:
        """A new console line (the same words twice are two lines)."""
        self._said += 1
        return Said(text, self._said)

    def note(self, text: str, *, level: str = "info", log: bool = True) -> None:
        """A line for the console's notes, and (``log``) an event in the running session's log."""
        line = time.strftime("%H:%M:%S ") + text
        self.update(notes=(*self.state.notes, line)[-NOTES_KEPT:])
        s = self.session
        if log and s is not None and s.snapshot.state in ("running", "paused"):
            s.event(text, level=level)

    @property
    def active(self) -> bool:
        return self._session_task is not None and not self._session_task.done()

    @property
    def busy(self) -> bool:
        """A session is being created or running, or a study step holds the day."""
        return self._opening or self.active or self.busy_elsewhere()

    # ------------------------------------------------------------------ a session
    def start(self, st: SessionSettings) -> None:
        """Create an ad-hoc session and start its countdown (the console's Start). A person's
        first session waits for the instructions to be read (Start on the page)."""
        if self.busy:
            self.update(console=self.said("A session or break is running: abort it first."))
            return
        if not st.participant:
            self.update(console=self.said("Cannot start: the participant id is empty."))
            return
        if (why := st.too_long()) is not None:
            self.update(console=self.said(f"Cannot start: {why}."))
            return
        try:
            cfg = self.make_config(st)
        except (HitlError, ValueError, OSError) as err:
            self.update(console=self.said(f"Cannot start: {err}"))
            return
        if not st.simulated and self.instruct(
            lambda: self.start(st), None, device=st.device, spring=cfg.input.slider_spring
        ):
            self.update(
                console=self.said(
                    "Instructions on the participant's page: waiting"
                    " for the participant to press Start (Start again skips them)."
                )
            )
            return
        self.open_then(
            lambda session: self.launch(session, st),
            lambda err: self.update(console=self.said(f"Cannot start: {err}")),
            cfg,
            person=not st.simulated,
            ids=SessionIds(st.study, st.participant, st.session_id, st.condition),
            sessions_dir=self.sessions_dir,
            duration_s=st.duration_s,
            extra_metadata=st.metadata() | {"served_by": "hitl-app serve"},
        )

    def open_then(
        self,
        then: Callable[[Session], None],
        fail: Callable[[Exception], None],
        cfg: SessionConfig,
        **kwargs: Any,
    ) -> None:
        """Create the session off the loop (a session process that restarts takes a second,
        one that hangs up to its timeout: the pages and the console stay live meanwhile),
        then ``then(session)`` on the loop, or ``fail(err)``. Busy until then."""

        async def go() -> None:
            try:
                session = await asyncio.to_thread(self.host.open, cfg, **kwargs)
            except (HitlError, ValueError, OSError) as err:
                fail(err)
                return
            finally:
                self._opening = False
            if self.stop_reason is not None:  # the server stopped meanwhile: log why
                session.stop(self.stop_reason)
            then(session)

        self._opening = True
        self._opening_task = asyncio.create_task(go())

    def launch(self, session: Session, st: SessionSettings) -> None:
        """Show ``session`` (its track, device, label) and run it: countdown, run, end."""
        self.session = session
        self.presence.set_needs_websocket(session.person)  # every device is on the page
        if session.person:
            session.set_away(self.presence.away)
        self.update(
            session=session,
            settings=st,
            device=st.device if session.person else "simulated",
            away_paused=False,
            label=st.label,
        )
        self._session_task = asyncio.create_task(self._run_session(session, st))

    async def _run_session(self, session: Session, st: SessionSettings) -> None:
        self.update(phase=Phase.COUNTDOWN)
        for i in range(int(math.ceil(session.config.live.countdown_s)), 0, -1):
            if session.reason != "completed":
                break
            self.update(screen=("countdown", str(i), f"{st.label} starts in"))
            await asyncio.sleep(1.0)
        self.update(phase=Phase.RUNNING, screen=None)
        run = asyncio.create_task(session.run(), name="hitl-session")
        quiet = asyncio.create_task(self.no_input.watch(session)) if session.person else None
        await asyncio.sleep(0)
        if session.person and self.presence.away:
            self.away.changed(True, self.presence.reasons())
        try:
            result = await run
        except Exception as err:  # the log is finished with the error as its reason
            why = str(err) if isinstance(err, HitlError) else f"{type(err).__name__}: {err}"
            text, completed, what = f"Session failed: {why}", False, ""
        else:
            self.results.append(result)
            if self.on_result is not None:
                self.on_result(result)
            text = (
                f"**Ended** ({result.reason}) after {result.ticks} ticks.\n\nLog: `{result.path}`"
            )
            completed, what = result.reason == "completed", f"{st.label}: {result.reason}"
        finally:
            self.away.cancel()
            if quiet is not None:
                quiet.cancel()
        self.update(
            phase=Phase.ENDED,
            no_input_s=0.0,
            screen=("end", "", None),
            device="none",
            ended=self.state.ended + 1,
            console=self.said(text),
        )
        self.step_ended(completed, what)

    def pause(self) -> None:
        if self.session is not None and self.active:
            self.session.pause("paused by the experimenter")
            self.update(away_paused=False)

    def resume(self) -> None:
        if self.session is not None and self.active:
            if self.presence.away and self.session.person:
                self.update(console=self.said("The participant is away: resume when back."))
                return
            self.session.resume("resumed by the experimenter")

    def abort(self) -> None:
        if self.session is not None and self.active:
            self.session.stop("aborted by the experimenter")

    def show_break(self) -> None:
        """The console's Break screen (until the next session)."""
        if self.busy:
            self.update(console=self.said("A session is running: no break screen now."))
            return
        self.update(phase=Phase.BREAK, screen=("break", "", None))

    # ------------------------------------------------------------------ the participant
    def instruct(
        self, then: Callable[[], None], text: str | None, *, device: str, spring: bool = True
    ) -> bool:
        """Show the instructions (naming ``device``, whose control the page shows) first,
        unless read: True if ``then`` waits for the page's Start (:meth:`page_ready` runs it
        once). Asked again while they are shown: the experimenter skips them."""
        if self.instructed:
            return False
        if self.on_ready is not None:
            self.instructed, self.on_ready = True, None
            self.note("instructions skipped by the experimenter")
            return False

        def go() -> None:
            self.instructed, self.on_ready = True, None
            # the countdown's card at once (no "Please wait" between Start and the countdown)
            self.update(screen=GET_READY_SCREEN)
            then()

        self.on_ready = go
        self.update(
            screen=("instructions", "", instructions_text(device, text, spring=spring)),
            device=device,
        )
        return True

    def page_answer(self, step: object, item: object, value: Any) -> None:
        """The participant answered a questionnaire item (ignored when none is shown)."""
        if self.on_answer is None or not isinstance(step, int) or not isinstance(item, str):
            return
        try:
            self.on_answer(step, item, value)
        except (HitlError, ValueError, OverflowError, UnicodeError) as err:  # a note, not 1011
            self.note(f"questionnaire answer to {item[:40]!r} ignored: {err}", level="warning")

    def page_ready(self) -> None:
        """The participant pressed Start on the instructions."""
        if self.on_ready is not None:
            self.note("the participant read the instructions and pressed Start")
            self.on_ready()

    def participant_connected(self) -> None:
        """The participant's view connected: with nothing running, the next session
        (autostart) or the waiting screen."""
        if self.busy or self.on_ready is not None:
            return
        if self.autostart:
            autostart_next(self)
        elif self.state.phase != Phase.BREAK:
            self.update(screen=WAITING_SCREEN, label=None)

    # ------------------------------------------------------------------ stopping
    def request_stop(self, reason: str) -> None:
        """End the running session with ``reason`` in its log (the first reason given wins)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        if self.session is not None and self.active:
            self.session.stop(reason)

    async def wind_down(self) -> None:
        """After :meth:`request_stop`: wait for a session being opened, then for the
        running one's log to be finished."""
        if self.session is not None and self.active:
            self.session.stop(self.stop_reason or "stopped")
        if self._opening_task is not None and not self._opening_task.done():
            await asyncio.wait([self._opening_task], timeout=15.0)  # then it is stopped
        if self._session_task is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._session_task), 10.0)
            except (TimeoutError, asyncio.CancelledError, Exception):
                pass
