"""``hitl-app serve``: the participant view, the console and the side server on one asyncio loop.

:class:`ServeApp` owns, for the life of the process,

- the participant's viser server (:class:`~hitl_app.gui.participant.ParticipantView`),
- the experimenter's viser server (:class:`~hitl_app.gui.experimenter.ExperimenterConsole`),
  bound to localhost unless told otherwise,
- the side server (:class:`~hitl_app.gui.gamepad.SideServer`): the wrapper page and the
  gamepad / keys / visibility websocket,

and runs one live session at a time: countdown, run, end screen. The session itself (plant,
controller, loop, log) runs in a :class:`~hitl_app.session.process.SessionProcess`, a child
process of its own, so that nothing here (viser, the display thread, the GIL they hold) can
make a tick late; ``--in-process`` keeps it in this process (the benchmark's baseline).

A session is either ad hoc (the console's Session tab) or a step of a study (the Study tab):
:class:`~hitl_app.gui.study.StudyRunner` says which step is next and what its session is
built from (the protocol's config, ids and metadata, logged under ``sessions/<study id>/``);
breaks count down on the participant page; with auto-advance the next step starts when one
completes. Everything that touches a session happens on the app's asyncio loop: viser
callbacks (thread pool) hand their events over with ``loop.call_soon_threadsafe``; input
values go straight to the session (:meth:`RemoteSession.push
<hitl_app.session.process.RemoteSession.push>`, any thread), stamped with their arrival.

Faults. When the participant is away (:mod:`hitl_app.gui.presence`) the input is neutral at
once and the log gets an event; after ``LiveConfig.pause_grace_s`` the session pauses, and it
resumes when the participant is back. A stop (Ctrl-C, SIGTERM, :meth:`ServeApp.request_stop`)
ends the running session with the reason in its log before the servers shut down.

Every viser call goes through one display thread (:meth:`ServeApp.ui` queues calls from the
loop), which draws each snapshot as it arrives: one atomic scene update a tick, plots about
4 times a second, status twice. viser's calls can wait on its locks and on slow browsers
(up to 170 ms measured on a loaded 2-core machine); on the app's loop they would hold up
console events and input.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import math
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from hitl_app.config import SessionConfig, load_preset
from hitl_app.errors import HitlError
from hitl_app.gui.experimenter import ExperimenterConsole, SessionSettings
from hitl_app.gui.gamepad import SideServer, static_dir
from hitl_app.gui.guard import (
    Guard,
    check_address,
    guard_viser,
    is_local,
    new_token,
    role_of_client,
)
from hitl_app.gui.participant import WAITING, ParticipantView
from hitl_app.gui.presence import Presence
from hitl_app.gui.study import FILE_CHOICE, StudyRequest, StudyRunner, format_left, resolve_study
from hitl_app.session.process import LocalSession, RemoteSession, SessionProcess
from hitl_app.session.runtime import SessionResult
from hitl_app.study.config import StudyConfig, study_names
from hitl_app.study.protocol import Step

__all__ = ["ServeApp", "ServeOptions"]

Served = RemoteSession | LocalSession  # a session as the app holds it

PLOT_PERIOD_S = 0.25  # live plots 4 times a second
STATUS_PERIOD_S = 0.5


@dataclass
class ServeOptions:
    """Settings of ``hitl-app serve`` (see the command's ``--help``)."""

    preset: str = "paper"
    config: SessionConfig | None = None  # a loaded --config/--set config (else the preset)
    host: str = "127.0.0.1"
    port: int = 8080
    console_host: str = "127.0.0.1"
    console_port: int = 8081
    page_port: int = 8090
    sessions_dir: Path = field(default_factory=lambda: Path("sessions"))
    participant: str = "P01"
    # a study id for ad-hoc sessions; or a built-in study name or a study file, preselected in
    # the console's Study tab (then ad-hoc sessions are "adhoc" and nothing autostarts)
    study: str = "adhoc"
    mode: str | None = None
    device: str | None = None
    duration_s: float | None = None
    autostart: bool = True
    simulated: bool = False
    in_process: bool = False  # run sessions in this process (baseline, debugging)
    # the instructions screen before the first practice (a study) or the first session
    instructions: bool = True


class ServeApp:
    """The serve process (see the module docstring).

    Parameters
    ----------
    opts : ServeOptions
    """

    def __init__(self, opts: ServeOptions) -> None:
        static_dir()  # fail early with a clear message
        for host, port, flags in (
            (opts.host, opts.port, ("--host", "--port")),
            (opts.host, opts.page_port, ("--host", "--page-port")),
            (opts.console_host, opts.console_port, ("--console-host", "--console-port")),
        ):  # viser waits forever for a port it cannot bind: refuse at once instead
            check_address(host, port, host_flag=flags[0], port_flag=flags[1])
        self.opts = opts
        self.base = opts.config if opts.config is not None else load_preset(opts.preset)
        self.study: StudyConfig | None = resolve_study(opts.study)  # --study NAME_OR_PATH
        self.sessions_dir = Path(opts.sessions_dir)
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        # another serve on this folder: a warning (printed, and in the console's notes)
        self.shared_folder, self._folder_lock = _hold_folder(self.sessions_dir)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.host: SessionProcess | None = None if opts.in_process else SessionProcess()
        self.session: Served | None = None
        self.settings: SessionSettings | None = None
        self.phase = "idle"  # idle, countdown, running, ended, break
        self.results: list[SessionResult] = []
        self.notes: deque[str] = deque(maxlen=8)
        if self.shared_folder:
            self.notes.append("warning: " + self.shared_folder)
        self.urls: dict[str, str] = {}
        # the secrets in the printed URLs (hitl_app.gui.guard): the console's, the
        # participant's (view and wrapper page) and a watcher's (view only)
        self.tokens = {"console": new_token(), "participant": new_token(), "view": new_token()}
        self.guards: dict[str, Guard] = {}
        self.ready = threading.Event()
        self.presence = Presence(self._presence_changed)
        self.sockets: dict[int, dict] = {}  # side-server connection -> device-test state
        self._session_task: asyncio.Task | None = None
        self.device = "none"  # the running session's input device, as the pages know it
        self._tasks: set[asyncio.Task] = set()
        self._opening = False  # a session is being created (off the loop)
        self._assigning = False  # a study participant is being assigned (off the loop)
        self._opening_task: asyncio.Task | None = None
        self._grace: asyncio.TimerHandle | None = None
        self._paused_for_away = False
        self._stop_reason: str | None = None
        self._stopped = asyncio.Event()
        self._instructed = not opts.instructions  # the participant has read them
        self._on_ready: Callable[[], None] | None = None  # what the Start button does
        self._ignored: set[tuple[str, int]] = set()
        self._ui: queue.SimpleQueue = queue.SimpleQueue()
        self.runner: StudyRunner | None = None  # the assigned participant's plan
        self.step: Step | None = None  # the study step running (trial or break)
        self._break_task: asyncio.Task | None = None
        self._break_cut = False
        self._auto = False
        self._advance: asyncio.TimerHandle | None = None
        self._display_stop = threading.Event()
        self.participant: ParticipantView
        self.console: ExperimenterConsole
        self.side: SideServer

    # ------------------------------------------------------------------ plumbing
    def post(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the app's loop (from any thread)."""
        assert self.loop is not None
        self.loop.call_soon_threadsafe(fn)

    def _spawn(self, coro) -> None:
        """Run ``coro`` as a task held until it is done (asyncio keeps only weak references)."""
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def note(self, text: str, *, level: str = "info") -> None:
        """A line for the console, and an event in the running session's log."""
        self.notes.append(time.strftime("%H:%M:%S ") + text)
        s = self.session
        if s is not None and s.snapshot.state in ("running", "paused"):
            s.event(text, level=level)

    def default_settings(self) -> SessionSettings:
        o = self.opts
        return SessionSettings(
            participant=o.participant,
            study="adhoc" if self.study is not None else o.study,
            preset=o.preset,
            scenario=o.preset,
            condition=o.mode or self.base.controller.mode,
            duration_s=o.duration_s,
            device=o.device or self.base.input.device,
            simulated=o.simulated,
            block="trial",
            trial=1,
            trials=1,
        )

    @property
    def active(self) -> bool:
        return self._session_task is not None and not self._session_task.done()

    @property
    def in_break(self) -> bool:
        return self._break_task is not None and not self._break_task.done()

    @property
    def busy(self) -> bool:
        """A session is being created or running, or a study break is."""
        return self._opening or self._assigning or self.active or self.in_break

    # ------------------------------------------------------------------ servers
    async def _start_servers(self) -> None:
        o = self.opts
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner regardless
            pserver = viser.ViserServer(host=o.host, port=o.port, verbose=False)
            cserver = viser.ViserServer(host=o.console_host, port=o.console_port, verbose=False)
        tok = self.tokens
        self.guards["view"] = Guard(
            "participant view",
            bind=o.host,
            tokens={tok["participant"]: "participant", tok["view"]: "watcher"},
            port=pserver.get_port,
            # the wrapper page's scene frame (/view on the side server) opens this socket
            page_ports=lambda: [self.side.port] if getattr(self, "side", None) else [],
        )
        self.guards["console"] = Guard(
            "console",
            bind=o.console_host,
            tokens={tok["console"]: "console"},
            port=cserver.get_port,
        )
        view_roles = guard_viser(pserver, self.guards["view"], on_flood=self._viser_flood)
        guard_viser(cserver, self.guards["console"], on_flood=self._viser_flood)
        self.participant = ParticipantView(
            pserver,
            is_participant=self.presence.is_participant_view,
            on_page=self._page_send,
            full_scale=self.base.input.full_scale,
            slider_spring=self.base.input.slider_spring,
        )
        self.participant.set_track(_track_of(self.base))

        def view_connect(c) -> None:  # viser's thread pool: the role its token gave it
            role = role_of_client(pserver, view_roles, c.client_id)
            self.post(lambda: self._view_connect(c, role))

        pserver.on_client_connect(view_connect)
        pserver.on_client_disconnect(lambda c: self.post(lambda: self._view_disconnect(c)))
        d = self.default_settings()
        self.console = ExperimenterConsole(
            cserver,
            actions=self,
            post=self.post,
            sessions_dir=self.sessions_dir,
            defaults={
                "participant": d.participant,
                "study": d.study,
                "preset": o.preset,
                "mode": d.condition,
                "duration_s": o.duration_s or self.base.scenario.duration_s,
                "device": d.device,
                **self._study_defaults(),
            },
            rate_hz=self.base.rate_hz,
        )
        self.guards["side"] = Guard(
            "side server",
            bind=o.host,
            tokens={tok["participant"]: "participant"},
            port=lambda: self.side.port,
            cookie=True,
            public=SideServer.is_public,
        )
        self.side = SideServer(
            viser_port=pserver.get_port,
            guard=self.guards["side"],
            view_path=f"/{tok['participant']}/",
            on_connect=self._socket_connect,
            on_disconnect=self._socket_disconnect,
            on_message=self._socket_message,
            on_malformed=self._socket_malformed,
            listens=self.presence.is_participant_socket,
            on_flood=self._socket_flood,
        )
        page_port = await self.side.start(o.host, o.page_port)
        shown = "localhost" if o.host in ("127.0.0.1", "localhost") else o.host
        self.urls = {
            "participant": f"http://{shown}:{page_port}/{tok['participant']}/",
            "view": f"http://{shown}:{pserver.get_port()}/{tok['view']}/",
            "console": f"http://{o.console_host}:{cserver.get_port()}/{tok['console']}/",
        }

    def _study_defaults(self) -> dict:
        text = self.opts.study
        if self.study is None:
            return {}
        if text in study_names() and not Path(text).is_file():
            return {"study_choice": text}
        return {"study_choice": FILE_CHOICE, "study_file": str(Path(text).resolve())}

    async def _stop_servers(self) -> None:
        await self.side.stop()
        for srv in (self.participant.server, self.console.server):
            try:
                srv.stop()
            except Exception:  # a server that failed to start has nothing to stop
                pass

    # ------------------------------------------------------------------ running
    async def run(self) -> None:
        """Serve until :meth:`request_stop`; the running session's log is finished first."""
        self.loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        if self.host is not None:
            self.host.start()  # its imports overlap with the servers' start
        try:
            await self._start_servers()
        except BaseException:
            if self.host is not None:
                await asyncio.to_thread(self.host.close, 2.0)
            raise
        if self.host is not None:
            try:
                await asyncio.to_thread(self.host.wait_ready)
            except HitlError:
                await self._stop_servers()
                await asyncio.to_thread(self.host.close, 2.0)
                raise
        self._display_stop.clear()
        display = threading.Thread(target=self._display, name="hitl-display", daemon=True)
        display.start()
        self.ready.set()
        try:
            await self._stopped.wait()
        finally:
            if self.session is not None and self.active:
                self.session.stop(self._stop_reason or "stopped")
            self._auto = False
            if self.in_break:
                self._break_task.cancel()
            if self._opening_task is not None and not self._opening_task.done():
                await asyncio.wait([self._opening_task], timeout=15.0)  # then it is stopped
            if self._session_task is not None:
                try:
                    await asyncio.wait_for(asyncio.shield(self._session_task), 10.0)
                except (TimeoutError, asyncio.CancelledError, Exception):
                    pass
            self._display_stop.set()
            await asyncio.to_thread(display.join, 5.0)
            await self._stop_servers()
            if self.host is not None:
                await asyncio.to_thread(self.host.close)

    def request_stop(self, reason: str = "stopped") -> None:
        """End the session (reason in its log) and the servers; call on the loop."""
        if self._stop_reason is None:
            self._stop_reason = reason
        if self.session is not None and self.active:
            self.session.stop(reason)
        self._stopped.set()

    def stop_threadsafe(self, reason: str = "stopped") -> None:
        self.post(lambda: self.request_stop(reason))

    # ------------------------------------------------------------------ console actions
    def _config_for(self, st: SessionSettings) -> SessionConfig:
        if st.preset == self.opts.preset and self.opts.config is not None:
            cfg = self.opts.config
        else:
            cfg = load_preset(st.preset)
        if st.scenario != st.preset:
            cfg = cfg.model_copy(update={"scenario": load_preset(st.scenario).scenario})
        cfg = cfg.model_copy(
            update={
                "controller": cfg.controller.model_copy(update={"mode": st.condition}),
                "input": cfg.input.model_copy(
                    update={"device": "simulated" if st.simulated else st.device}
                ),
            }
        )
        return cfg

    def start(self, st: SessionSettings) -> None:
        """Create the session and start its countdown (console Start; on the loop). A
        person's first session waits for the instructions to be read (Start on the page)."""
        if self.busy:
            self.ui(self.console.set_state, "A session or break is running: abort it first.")
            return
        if not st.participant:
            self.ui(self.console.set_state, "Cannot start: the participant id is empty.")
            return
        if (why := st.too_long()) is not None:
            self.ui(self.console.set_state, f"Cannot start: {why}.")
            return
        if not st.simulated and self._instruct(lambda: self.start(st), None):
            self.ui(
                self.console.set_state,
                "Instructions on the participant's page: waiting"
                " for the participant to press Start (Start again skips them).",
            )
            return
        try:
            cfg = self._config_for(st)
        except (HitlError, ValueError, OSError) as err:
            self.ui(self.console.set_state, f"Cannot start: {err}")
            return
        meta = {
            "pilot": "true" if st.simulated else "false",
            "block": st.block,
            "label": st.label,
            "trial": st.trial,
            "trials": st.trials,
            "served_by": "hitl-app serve",
        }

        def launch(session: Served) -> None:
            self.step = None
            self._launch(session, st)

        self._open_then(
            launch,
            lambda err: self.ui(self.console.set_state, f"Cannot start: {err}"),
            cfg,
            person=not st.simulated,
            sessions_dir=self.sessions_dir,
            study=st.study,
            participant=st.participant,
            session=st.session_id,
            condition=st.condition,
            duration_s=st.duration_s,
            extra_metadata=meta,
        )

    def _open(self, cfg: SessionConfig, *, person: bool, **kwargs) -> Served:
        """Create a session (its log file and all) in the session process, or here."""
        if self.host is not None:
            return self.host.open(cfg, person=person, **kwargs)
        return LocalSession(cfg, person=person, **kwargs)

    def _open_then(
        self,
        then: Callable[[Served], None],
        fail: Callable[[Exception], None],
        cfg: SessionConfig,
        **kwargs,
    ) -> None:
        """Create the session off the loop (a session process that restarts takes a second,
        one that hangs up to its timeout: the pages and the console stay live meanwhile),
        then ``then(session)`` on the loop, or ``fail(err)``. Busy until then."""

        async def go() -> None:
            try:
                session = await asyncio.to_thread(self._open, cfg, **kwargs)
            except (HitlError, ValueError, OSError) as err:
                fail(err)
                return
            finally:
                self._opening = False
            if self._stop_reason is not None:  # the server stopped meanwhile: log why
                session.stop(self._stop_reason)
            then(session)

        self._opening = True
        self._opening_task = asyncio.create_task(go())

    def _person(self) -> Served | None:
        """The session, if a person's input drives it."""
        s = self.session
        return s if s is not None and s.person else None

    def _announce_device(self, device: str) -> None:
        """Tell the wrapper pages the session's device (their controls show it)."""
        self.device = device
        self._spawn(self.side.send_all({"type": "device", "device": device}))
        self.ui(self.participant.set_device, device)

    def _instruct(self, then: Callable[[], None], text: str | None) -> bool:
        """Show the instructions first, unless read: True if ``then`` waits for the page's
        Start (it runs once, on the loop, when the participant presses it)."""
        if self._instructed:
            return False
        if self._on_ready is not None:  # asked again while shown: the experimenter skips them
            self._instructed, self._on_ready = True, None
            self.note("instructions skipped by the experimenter")
            return False

        def go() -> None:
            self._instructed = True
            self._on_ready = None
            self.ui(self.participant.show_screen, "waiting")
            then()

        self._on_ready = go
        self.ui(self.participant.show_screen, "instructions", "", text)
        return True

    def _page_send(self, msg: dict) -> None:
        """The participant view's message to the wrapper pages (any thread)."""
        if self.loop is not None:
            self.post(lambda: self._spawn(self.side.send_all(msg)))

    def _launch(self, session: Served, st: SessionSettings) -> None:
        self._announce_device(st.device if session.person else "simulated")
        self.session, self.settings = session, st
        self._paused_for_away = False
        self.presence.set_needs_websocket(session.person)  # every device is on the page
        if session.person:
            session.set_away(self.presence.away)
        self.console.history.clear()
        self.ui(self.participant.set_track, session.track, session.duration_s)
        inp = session.config.input
        self.ui(self.participant.set_slider, inp.full_scale, inp.slider_spring)
        self.ui(self.participant.set_label, st.label)
        self._session_task = asyncio.create_task(self._run_session(session, st))

    def pause(self) -> None:
        if self.session is not None and self.active:
            self.session.pause("paused by the experimenter")
            self._paused_for_away = False

    def resume(self) -> None:
        if self.session is not None and self.active:
            if self.presence.away and self.session.person:
                self.ui(self.console.set_state, "The participant is away: resume when back.")
                return
            self.session.resume("resumed by the experimenter")

    def abort(self) -> None:
        if self.session is not None and self.active:
            self.session.stop("aborted by the experimenter")

    def show_break(self) -> None:
        if self.busy:
            self.ui(self.console.set_state, "A session is running: no break screen now.")
            return
        self.phase = "break"
        self.ui(self.participant.show_screen, "break")

    async def _run_session(self, session: Served, st: SessionSettings) -> None:
        self.phase = "countdown"
        n = int(math.ceil(session.config.live.countdown_s))
        for i in range(n, 0, -1):
            if session.reason != "completed":
                break
            self.ui(self.participant.show_screen, "countdown", str(i), f"{st.label} starts in")
            await asyncio.sleep(1.0)
        self.phase = "running"
        self.ui(self.participant.show_screen, None)
        run = asyncio.create_task(session.run(), name="hitl-session")
        await asyncio.sleep(0)
        if session.person and self.presence.away:
            self._presence_changed(True, self.presence.reasons())
        try:
            result = await run
        except Exception as err:  # the log is finished with the error as its reason
            self.phase = "ended"
            why = str(err) if isinstance(err, HitlError) else f"{type(err).__name__}: {err}"
            self.ui(self.console.set_state, f"Session failed: {why}")
            self.ui(self.participant.show_screen, "end")
            self._step_ended(False)
            return
        finally:
            self._cancel_grace()
            self._announce_device("none")
        self.results.append(result)
        self.phase = "ended"
        self.ui(self.participant.show_screen, "end")
        self.ui(self.participant.set_deviation, None)
        self.ui(
            self.console.set_state,
            f"**Ended** ({result.reason}) after {result.ticks} ticks.\n\nLog: `{result.path}`",
        )
        self.ui(self.console.refresh_sessions)
        self._step_ended(result.reason == "completed", f"{st.label}: {result.reason}")

    # ------------------------------------------------------------------ study
    def _study_says(self, text: str) -> None:
        self.ui(self.console.set_study_state, text)

    def _show_plan(self) -> None:
        r = self.runner
        if r is not None:
            self.ui(self.console.set_study_plan, r.markdown(self.step))

    def study_assign(self, req: StudyRequest) -> None:
        """Open the study, assign or resume the participant and show the plan: the folder's
        scan and the plan run off the loop (a big study must not stall pages and sockets)."""
        if self.busy:
            self._study_says("A session or break is running: abort it first.")
            return
        self._assigning = True
        self._spawn(self._assign(req))

    async def _assign(self, req: StudyRequest) -> None:
        try:
            runner = await asyncio.to_thread(StudyRunner.assign, req, self.sessions_dir)
            text = await asyncio.to_thread(runner.markdown, None)
        except (HitlError, ValueError, OSError) as err:
            self._study_says(f"Cannot assign: {err}")
            return
        finally:
            self._assigning = False
        self.runner, self.step = runner, None
        self._instructed = not self.opts.instructions  # a new participant reads them first
        self._on_ready = None
        plan = runner.plan
        self.ui(self.console.set_study_participant, plan.participant)
        nxt = runner.next_step()
        what = "resumed" if plan.resumed else "assigned"
        self._study_says(
            f"Participant **{plan.participant}** {what}; "
            + (f"next: **{runner.label(nxt)}**." if nxt else "nothing left to run.")
        )
        self.note(f"study {runner.study.id}: participant {plan.participant} {what}")
        self.ui(self.console.set_study_plan, text)

    def study_auto(self, on: bool) -> None:
        """The auto-advance box changed (unchecked: the current step is the last)."""
        self._auto = on
        if not on and self._advance is not None:
            self._advance.cancel()
            self._advance = None

    def study_next(self, *, auto: bool = False) -> None:
        """Run the participant's next pending step (on the loop)."""
        self._advance = None
        r = self.runner
        if r is None:
            self._study_says("Assign a participant first (**Assign / resume**).")
            return
        if self.busy:
            self._study_says("A session or break is running: wait or abort it first.")
            return
        self._auto = auto
        r.refresh()
        step = r.next_step()
        if step is None:
            self.step = None
            self._auto = False
            self._study_says(f"Participant **{r.plan.participant}** has finished the study.")
            self.ui(self.participant.set_label, "Thank you")
            self.ui(self.participant.show_screen, "done")
            self._show_plan()
            return
        label = r.label(step)
        first_practice = next((x for x in r.plan.steps if x.kind == "practice"), None)
        if (
            not r.simulated
            and step is first_practice
            and self._instruct(lambda: self.study_next(auto=auto), r.study.instructions)
        ):
            self._study_says(
                f"Instructions on the participant's page before **{label}**:"
                " waiting for the participant to press Start (again: skip them)."
            )
            return
        if step.kind == "break":
            self.step = step
            self._break_cut = False
            self._break_task = asyncio.create_task(self._run_break(step))
            self._show_plan()
            return

        def fail(err: Exception) -> None:
            self._auto = False
            self._study_says(f"Cannot start {label}: {err}")

        try:
            cfg, args = r.session_args(step)
        except (HitlError, ValueError, OSError) as err:
            fail(err)
            return
        args["extra_metadata"] |= {"served_by": "hitl-app serve"}
        self._open_then(
            lambda session: self._launch_step(r, step, cfg, session),
            fail,
            cfg,
            person=not r.simulated,
            **args,
        )

    def _launch_step(self, r: StudyRunner, step: Step, cfg: SessionConfig, session: Served) -> None:
        label = r.label(step)
        trials = [s for s in r.plan.steps if s.kind == step.kind]
        st = SessionSettings(
            participant=r.plan.participant,
            study=r.study.id,
            preset=r.study.id,
            scenario=r.study.id,
            condition=step.condition or "",
            duration_s=session.duration_s,
            device="simulated" if r.simulated else cfg.input.device,
            simulated=r.simulated,
            block=step.kind,
            trial=next(i for i, s in enumerate(trials) if s.index == step.index) + 1,
            trials=len(trials),
        )
        self.step = step
        self._study_says(f"**{label}** ({step.condition}) running · log `{session.path.name}`")
        self._launch(session, st)
        self._show_plan()

    def study_abort(self) -> None:
        """End the running step: a trial's log ends "aborted by the experimenter" (it is redone
        on resume); a break ends now. Auto-advance stops either way."""
        self._auto = False
        if self._advance is not None:
            self._advance.cancel()
            self._advance = None
        if self.in_break:
            self._break_cut = True
            assert self._break_task is not None
            self._break_task.cancel()
        elif self.step is not None and self.active:
            self.abort()
        else:
            self._study_says("No study step is running.")

    async def _run_break(self, step: Step) -> None:
        assert self.loop is not None and self.runner is not None
        self.phase = "break"
        self.ui(self.participant.set_label, "Break")
        end = self.loop.time() + step.duration_s
        try:
            while (left := end - self.loop.time()) > 0:
                self.ui(self.participant.show_screen, "break", format_left(left))
                self._study_says(f"**Break**: {format_left(left)} left")
                await asyncio.sleep(left - math.ceil(left - 1e-9) + 1.0)  # to the next second
        except asyncio.CancelledError:
            if not self._break_cut:
                raise
        self.runner.hold(step)
        self.phase = "idle"
        self.ui(self.participant.show_screen, None)
        self.ui(self.participant.set_label, WAITING)
        how = "ended early by the experimenter" if self._break_cut else "over"
        self.note(f"break {how}")
        self._step_ended(not self._break_cut, f"Break {how}")

    def _step_ended(self, completed: bool, what: str = "") -> None:
        """After a study step: show the plan; with auto-advance go on after a completed one."""
        if self.step is None or self.runner is None:
            return
        self.step = None
        self.runner.refresh()
        nxt = self.runner.next_step()
        self._show_plan()
        then = f"next: **{self.runner.label(nxt)}**" if nxt else "the participant is through"
        self._study_says(f"{what} · {then}")
        if completed and self._auto and self.loop is not None:
            self._advance = self.loop.call_later(1.0, lambda: self.study_next(auto=self._auto))
        elif nxt is None and completed:
            self.ui(self.participant.show_screen, "done")

    # ------------------------------------------------------------------ presence
    def _cancel_grace(self) -> None:
        if self._grace is not None:
            self._grace.cancel()
            self._grace = None

    def _presence_changed(self, away: bool, reasons: list[str]) -> None:
        s = self._person()
        if s is not None:
            s.set_away(away)
        live = s is not None and self.active
        if not live or s.snapshot.state not in ("running", "paused"):
            self.notes.append(time.strftime("%H:%M:%S ") + ("away" if away else "present"))
            return
        if away:
            self.note(f"participant away: {', '.join(reasons)}; input neutral", level="warning")
            if self._grace is not None or self._paused_for_away:
                return  # still away, for other reasons: the grace time runs on
            assert self.loop is not None
            self._grace = self.loop.call_later(s.config.live.pause_grace_s, self._pause_for_away, s)
        else:
            self._cancel_grace()
            self.note("participant back")
            if self._paused_for_away and s.snapshot.state == "paused":
                s.resume("participant back")
            self._paused_for_away = False

    def _pause_for_away(self, s: Served) -> None:
        self._grace = None
        if s is self.session and self.presence.away and s.snapshot.state == "running":
            s.pause(f"participant away: {', '.join(self.presence.reasons())}")
            self._paused_for_away = True

    # ------------------------------------------------------------------ viser clients
    def _view_connect(self, client, token_role: str | None) -> None:
        was = self.presence.view.participant
        role = self.presence.view_connect(client.client_id, claim=token_role == "participant")
        self.ui(self.participant.add_client, client, role)
        self.note(f"participant view: browser {client.client_id} connected as {role}")
        if role == "participant" and was is not None:
            self.note(
                f"participant view: browser {was} only watches now (a newer page with the link)"
            )
        if role != "participant" or self.busy or self._on_ready is not None:
            return
        if self.opts.autostart and self.study is None:  # a study's start from the console
            self.start(self.default_settings())  # every later connection: the next one
        elif self.phase != "break":
            self.ui(self.participant.show_screen, "waiting")
            self.ui(self.participant.set_label, WAITING)

    def _view_disconnect(self, client) -> None:
        role = self.presence.view_disconnect(client.client_id)
        self.ui(self.participant.remove_client, client.client_id)
        if role is not None:
            self.note(f"participant view: browser {client.client_id} ({role}) disconnected")

    # ------------------------------------------------------------------ side server
    def _socket_connect(self, cid: int, token_role: str) -> str:
        role = self.presence.socket_connect(cid, claim=token_role == "participant")
        self._spawn(self.side.send(cid, {"type": "device", "device": self.device}))
        self._spawn(self.side.send(cid, self.participant.page_state()))
        self.sockets[cid] = {"role": role, "t": time.perf_counter()}
        self.note(f"wrapper page: socket {cid} connected as {role}")
        return role

    def _socket_disconnect(self, cid: int) -> None:
        info = self.sockets.pop(cid, {})
        self.presence.socket_disconnect(cid)
        self.note(f"wrapper page: socket {cid} ({info.get('role', '?')}) disconnected")

    def _socket_message(self, cid: int, msg: dict, t_rx: float) -> None:
        info = self.sockets.setdefault(cid, {"role": "?"})
        kind = msg["type"]
        info["t"] = t_rx
        if kind == "visibility":
            self.presence.visibility(cid, msg["hidden"])
            info["hidden"] = msg["hidden"]
            return
        if kind == "hello":
            info["page"] = str(msg.get("page", ""))[:32]
            return
        if kind == "ready":
            if self.presence.is_participant_socket(cid) and self._on_ready is not None:
                self.note("the participant read the instructions and pressed Start")
                self._on_ready()
            return
        if kind == "gamepad":
            axes = msg.get("axes", [])
            info.update(pad=str(msg.get("id", ""))[:40], axes=axes, buttons=msg.get("buttons"))
            value, device = (axes[0] if axes else None), "gamepad"
        elif kind == "slider":
            value, device = msg.get("value"), "slider"
            info["slider"] = value
        else:  # keys
            value, device = msg.get("value"), "keyboard"
            info["keys"] = value
        s = self._person()
        if self.presence.is_participant_socket(cid):
            if s is not None:
                s.push(value, device, t_rx)
        elif ("socket", cid) not in self._ignored:
            self._ignored.add(("socket", cid))
            self.note(f"{device} input from watcher socket {cid} ignored")

    def _socket_flood(self, cid: int, dropped: int, received: int) -> None:
        role = "participant" if self.presence.is_participant_socket(cid) else "watcher"
        self.note(
            f"wrapper page: socket {cid} ({role}) sent {received} messages in a second:"
            f" {dropped} dropped unread (the latest kept)",
            level="warning",
        )

    def _viser_flood(self, role: str, dropped: int, received: int) -> None:
        self.note(
            f"viser socket ({role}) sent {received} messages in a second: {dropped} dropped"
            " unread",
            level="warning",
        )

    def _socket_malformed(self, cid: int, why: str) -> None:
        self.note(f"wrapper page: socket {cid} closed: malformed message: {why}", level="warning")

    # ------------------------------------------------------------------ display
    def ui(self, fn: Callable[..., object], *args: object) -> None:
        """Queue a viser call for the display thread (from any thread): the loop never
        waits on viser's locks or a slow browser."""
        self._ui.put((fn, args))

    def _drain_ui(self) -> None:
        while True:
            try:
                fn, args = self._ui.get_nowait()
            except queue.Empty:
                return
            try:
                fn(*args)
            except Exception as err:  # a browser gone mid-update must not stop the display
                self.notes.append(f"display: {type(err).__name__}: {err}")

    def _display(self) -> None:
        """The display thread: draw each snapshot as it arrives (a tick's, or a change of
        state), the plots 4 times a second and the status twice."""
        last_k = [-1]
        next_plot = next_status = 0.0
        while not self._display_stop.is_set():
            self._drain_ui()
            s = self.session
            if s is None:
                time.sleep(0.1)
            else:
                s.wait_snapshot(0.1)
            self._drain_ui()
            now = time.monotonic()
            try:
                if self._draw(s, last_k) and now >= next_plot:
                    next_plot = now + PLOT_PERIOD_S
                    self.console.update_plots()
            except Exception as err:  # a bug or a browser gone mid-update: draw on
                self.notes.append(f"display: {type(err).__name__}: {err}")
            if now >= next_status:
                next_status = now + STATUS_PERIOD_S
                self._refresh_status()

    def _draw(self, s: Served | None, last_k: list[int]) -> bool:
        """The session's latest snapshot on the participant page and into the plots'
        history; False when no session is running."""
        snap = s.snapshot if s is not None else None
        if snap is None or snap.state not in ("running", "paused"):
            return False
        if self.phase == "running":
            if snap.state == "paused":
                self.participant.show_screen("away" if self._paused_for_away else "paused")
            else:
                self.participant.show_screen(None)
        if snap.k != last_k[0]:
            last_k[0] = snap.k
            self.participant.update(snap)
            self.console.history.add(snap)
        return True

    def _refresh_status(self) -> None:
        try:
            self._write_status()
        except RuntimeError:  # a set changed on the loop while we read it: next time
            pass
        except Exception as err:  # never the end of the display thread
            self.notes.append(f"status: {type(err).__name__}: {err}")

    def _write_status(self) -> None:
        s, st = self.session, self.settings
        if s is not None and self.active:
            snap = s.snapshot
            state = "countdown" if self.phase == "countdown" else snap.state
            who = "simulated participant (pilot)" if st and st.simulated else "person"
            self.console.set_state(
                f"**{state}** · {st.label if st else ''} · {who} · condition"
                f" {s.config.controller.mode} · device {st.device if st else ''}\n\n"
                f"t = {snap.t:6.1f} / {s.duration_s:g} s · tick {snap.k}\n\nLog: `{s.path}`"
            )
        p = self.presence.describe()
        lines = [
            f"**{'AWAY: ' + ', '.join(p['reasons']) if p['away'] else 'present'}**",
            "",
            f"- view: participant browser {p['view_participant']},"
            f" watchers {p['view_watchers'] or 'none'}",
            f"- wrapper page socket: participant {p['socket_participant']},"
            f" watchers {p['socket_watchers'] or 'none'}, hidden {p['hidden']}",
        ]
        smp = s.input_status if s is not None and s.person else None
        if smp is not None:
            age = f"{smp.age_s * 1e3:.0f} ms" if smp.age_s is not None else "-"
            lines.append(
                f"- input {smp.device}: raw {smp.raw}, u_h {smp.u_h:+.3f}, age {age},"
                f" flags {', '.join(smp.flags) or 'none'}"
            )
            dropped = f", {s.dropped_inputs} dropped (the session process is not reading)"
            lines.append(
                f"- pushes: {smp.accepted} accepted, {smp.invalid} invalid,"
                f" {smp.nonfinite} non-finite{dropped if s.dropped_inputs else ''}"
            )
            lat = s.latency_ms(last=250)
            if len(lat):
                lines.append(
                    f"- input latency (arrival to tick): p50 {np.median(lat):.1f} ms,"
                    f" p99 {np.percentile(lat, 99):.1f} ms"
                )
        if self.notes:
            lines += ["", "Recent:", *[f"- {n}" for n in list(self.notes)[-6:]]]
        self.console.set_status("\n".join(lines))
        dev = []
        now = time.perf_counter()
        for cid, info in sorted(self.sockets.items()):
            axes = info.get("axes")
            ax = ", ".join(_shown(a) for a in axes[:8]) if isinstance(axes, list) and axes else "-"
            dev.append(
                f"- socket {cid} ({info.get('role')}): gamepad {info.get('pad', 'none')};"
                f" axes [{ax}]; keys {_shown(info.get('keys', 0))};"
                f" last message {1e3 * (now - info.get('t', now)):.0f} ms ago"
            )
        self.console.set_device_test("\n".join(dev) or "No wrapper page connected.")

    # ------------------------------------------------------------------ threads (tests, bench)
    def run_in_thread(self, *, timeout: float = 20.0) -> threading.Thread:
        """Serve on a background thread with its own loop; returns once the servers are up."""
        err: list[BaseException] = []

        def main() -> None:
            try:
                asyncio.run(self.run())
            except BaseException as e:  # surfaced to the caller below
                err.append(e)
                self.ready.set()

        th = threading.Thread(target=main, name="hitl-serve", daemon=True)
        th.start()
        if not self.ready.wait(timeout):
            raise HitlError(f"serve did not start within {timeout} s")
        if err:
            raise err[0]
        return th

    def call(self, fn: Callable[[], object], timeout: float = 10.0) -> object:
        """Run ``fn`` on the app's loop from another thread and return its result."""
        assert self.loop is not None

        async def wrap():
            return fn()

        return asyncio.run_coroutine_threadsafe(wrap(), self.loop).result(timeout)


LOCK_NAME = ".hitl-serve.lock"


def _hold_folder(folder: Path):
    """Take ``folder``'s serve lock (an advisory ``flock``, released when the process ends,
    even by kill -9). Returns (warning or None, the open lock file)."""
    import fcntl
    import os

    path = folder / LOCK_NAME
    f = open(path, "a+")  # noqa: SIM115 - held for the life of the app
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip() or "?"
        return (
            f"another hitl-app serve (pid {who}) uses the sessions folder {folder.resolve()}:"
            " two servers can assign the same participant or condition order; stop one",
            f,
        )
    except OSError:
        return None, f
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return None, f


def _shown(v: object) -> str:
    """A device value from a browser, for the console: a finite number, or "bad"."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return "bad"
    try:
        f = float(v)
    except OverflowError:
        return "bad"
    return f"{f:+.2f}" if math.isfinite(f) else "bad"


def _track_of(cfg: SessionConfig):
    from hitl_app.sim.track import build_track

    return build_track(cfg.scenario, cfg.seed)


def exposure_warnings(opts: ServeOptions) -> list[str]:
    """One line for each server bound beyond this machine (the tokens guard it there)."""
    out = []
    if not is_local(opts.host):
        out.append(
            f"the participant's pages listen on {opts.host or '0.0.0.0'}, beyond this machine:"
            " anyone who has the participant link can steer (keep it to the participant);"
            " the Gamepad API needs localhost or https there"
        )
    if not is_local(opts.console_host):
        out.append(
            f"the console listens on {opts.console_host or '0.0.0.0'}, beyond this machine:"
            " its link (with the token) commands every session; do not share it"
        )
    return out


def serve(opts: ServeOptions, *, echo: Callable[[str], None] = print) -> int:
    """Run ``hitl-app serve`` in the foreground until Ctrl-C or SIGTERM."""
    import signal

    app = ServeApp(opts)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, app.request_stop, f"stopped by {sig.name}")
            except (NotImplementedError, RuntimeError):
                pass
        task = asyncio.create_task(app.run())
        while not app.ready.is_set() and not task.done():
            await asyncio.sleep(0.05)
        if not task.done():
            u = app.urls
            echo(f"participant  {u['participant']}   (gamepad, arrow keys; view only: {u['view']})")
            echo(f"console      {u['console']}")
            echo(f"sessions     {app.sessions_dir.resolve()}")
            for w in [
                *exposure_warnings(opts),
                *([app.shared_folder] if app.shared_folder else []),
            ]:
                print(f"warning: {w}", file=sys.stderr, flush=True)
            if app.study is not None:
                folder = app.sessions_dir.resolve() / app.study.id
                echo(f"study        {app.study.id}: run it from the console's Study tab ({folder})")
            elif opts.autostart:
                echo("a session starts when the participant's page connects; Ctrl-C stops")
        await task

    asyncio.run(main())
    for r in app.results:
        echo(f"session {r.reason}: {r.ticks} ticks -> {r.path}")
    return 0
