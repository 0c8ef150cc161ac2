"""``hitl-app serve``: the participant view, the console and the page server on one asyncio loop.

:class:`ServeApp` owns, for the life of the process,

- the participant's viser server (:class:`~hitl_app.gui.participant.ParticipantView`),
- the experimenter's viser server (:class:`~hitl_app.gui.experimenter.ExperimenterConsole`),
  bound to localhost unless told otherwise,
- the page server (:class:`~hitl_app.gui.page_server.PageServer`): the wrapper page and the
  gamepad / keys / visibility websocket,
- the session host: a :class:`~hitl_app.session.process.SessionProcess`, a child process
  that runs the session (plant, controller, loop, log), so that nothing here (viser, the
  display thread, the GIL they hold) can make a tick late; ``--in-process`` keeps sessions
  in this process (:class:`~hitl_app.session.process.InProcessHost`, the benchmark's
  baseline),

and wires them to the parts that decide and draw:

- :mod:`~hitl_app.serve.conductor`: one session at a time, the away rule, the autostart;
- :mod:`~hitl_app.serve.study_steps`: a study's steps, breaks and auto-advance;
- :mod:`~hitl_app.serve.routing`: the pages' events and input, through the presence gate;
- :mod:`~hitl_app.serve.display`: the display thread, which draws the conductor's state.

Everything that touches a session happens on the app's asyncio loop: viser callbacks (thread
pool) hand their events over with ``loop.call_soon_threadsafe``; input values go straight to
the session (:meth:`RemoteSession.push <hitl_app.session.process.RemoteSession.push>`, any
thread), stamped with their arrival. A stop (Ctrl-C, SIGTERM, :meth:`ServeApp.request_stop`)
ends the running session with the reason in its log before the servers shut down.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import sys
import threading
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import viser

from hitl_app.config import SessionConfig, load_preset
from hitl_app.errors import ConfigError, HitlError
from hitl_app.gui.experimenter import ExperimenterConsole
from hitl_app.gui.guard import (
    MAX_WATCHERS,
    Guard,
    check_address,
    guard_viser,
    is_local,
    new_token,
    role_of_client,
)
from hitl_app.gui.page_server import PageServer, static_dir
from hitl_app.gui.participant import ParticipantView
from hitl_app.gui.presence import Presence
from hitl_app.gui.replay_view import ReplayHost
from hitl_app.gui.wording import DEVICE_NAME
from hitl_app.serve.conductor import Conductor, Session, settings_config
from hitl_app.serve.display import Display
from hitl_app.serve.routing import Router
from hitl_app.serve.study_steps import StudySteps
from hitl_app.session.process import InProcessHost, SessionProcess
from hitl_app.session.runtime import SessionResult
from hitl_app.study.config import StudyConfig, study_names
from hitl_app.study.runner import FILE_CHOICE, SessionSettings, resolve_study

__all__ = ["ServeApp", "ServeOptions", "exposure_warnings", "serve"]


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
    # view-only links open at once on the participant view (hitl_app.gui.guard.MAX_WATCHERS)
    max_watchers: int = MAX_WATCHERS
    # autostart one session only: a page reopened after it waits for the experimenter
    one_session: bool = False


class ServeApp:
    """The serve process (see the module docstring).

    Parameters
    ----------
    opts : ServeOptions
    """

    def __init__(self, opts: ServeOptions) -> None:
        static_dir()  # fail early with a clear message
        study = study_of_options(opts)  # --study NAME_OR_PATH
        for host, port, flags in (
            (opts.host, opts.port, ("--host", "--port")),
            (opts.host, opts.page_port, ("--host", "--page-port")),
            (opts.console_host, opts.console_port, ("--console-host", "--console-port")),
        ):  # viser waits forever for a port it cannot bind: refuse at once instead
            check_address(host, port, host_flag=flags[0], port_flag=flags[1])
        self.opts = opts
        self.base = opts.config if opts.config is not None else load_preset(opts.preset)
        self.study: StudyConfig | None = study
        self.sessions_dir = Path(opts.sessions_dir)
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        # another serve on this folder: a warning (printed, and in the console's notes)
        self.shared_folder, self._folder_lock = _hold_folder(self.sessions_dir)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.process: SessionProcess | None = None if opts.in_process else SessionProcess()
        self.presence = Presence(lambda away, why: self.conductor.away.changed(away, why))
        self.conductor = Conductor(
            self.process if self.process is not None else InProcessHost(),
            self.presence,
            sessions_dir=self.sessions_dir,
            make_config=lambda st: settings_config(st, preset=opts.preset, config=opts.config),
            default_settings=self.default_settings,
            autostart=opts.autostart and self.study is None,  # a study starts from the console
            instructions=opts.instructions,
            one_session=opts.one_session,
        )
        if self.shared_folder:
            self.conductor.note("warning: " + self.shared_folder, log=False)
        self.steps = StudySteps(self.conductor)
        c = self.conductor  # the console's session actions (tests and the bench call them)
        self.start, self.pause, self.resume = c.start, c.pause, c.resume
        self.abort, self.show_break = c.abort, c.show_break
        self.display: Display | None = None
        self.router = Router(
            self.conductor, self.presence, ui=self.ui, post=self.post, spawn=self._spawn
        )
        self.urls: dict[str, str] = {}
        # the secrets in the printed URLs (hitl_app.gui.guard): the console's, the
        # participant's (view and wrapper page) and a watcher's (view only)
        self.tokens = {"console": new_token(), "participant": new_token(), "view": new_token()}
        self.guards: dict[str, Guard] = {}
        self.ready = threading.Event()
        self._tasks: set[asyncio.Task] = set()
        self._stopped = asyncio.Event()
        # the console's Watch: one replay view at a time, on the console's address
        self.watching = ReplayHost(
            opts.console_host, lambda *a: self.ui(self.console.watching.say, *a)
        )
        self.participant: ParticipantView
        self.console: ExperimenterConsole
        self.side: PageServer

    # ------------------------------------------------------------------ what tests and bench read
    @property
    def session(self) -> Session | None:
        return self.conductor.session

    @property
    def active(self) -> bool:
        return self.conductor.active

    @property
    def busy(self) -> bool:
        return self.conductor.busy

    @property
    def results(self) -> list[SessionResult]:
        return self.conductor.results

    # ------------------------------------------------------------------ plumbing
    def post(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` on the app's loop (from any thread)."""
        assert self.loop is not None
        self.loop.call_soon_threadsafe(fn)

    def _spawn(self, coro: Coroutine) -> None:
        """Run ``coro`` as a task held until it is done (asyncio keeps only weak references)."""
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def ui(self, fn: Callable[..., object], *args: object) -> None:
        """Queue a viser call for the display thread (from any thread): the loop never
        waits on viser's locks or a slow browser."""
        assert self.display is not None
        self.display.call(fn, *args)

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

    def _study_defaults(self) -> dict:
        text = self.opts.study
        if self.study is None:
            return {}
        if text in study_names() and not Path(text).is_file():
            return {"study_choice": text}
        return {"study_choice": FILE_CHOICE, "study_file": str(Path(text).resolve())}

    # ------------------------------------------------------------------ servers
    def _start_views(self) -> None:
        """Both viser servers, their guards, the participant view and the console."""
        o, tok = self.opts, self.tokens
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner regardless
            pserver = viser.ViserServer(host=o.host, port=o.port, verbose=False)
            cserver = viser.ViserServer(host=o.console_host, port=o.console_port, verbose=False)
        self.guards["view"] = Guard(
            "participant view",
            bind=o.host,
            tokens={tok["participant"]: "participant", tok["view"]: "watcher"},
            port=pserver.get_port,
            # the wrapper page's scene frame (/view on the page server) opens this socket
            page_ports=lambda: [self.side.port] if getattr(self, "side", None) else [],
        )
        self.guards["console"] = Guard(
            "console",
            bind=o.console_host,
            tokens={tok["console"]: "console"},
            port=cserver.get_port,
        )
        view_roles = _guard_views(self, pserver, cserver)
        self.participant = ParticipantView(
            pserver,
            is_participant=self.presence.is_participant_view,
            on_page=self.router.page_send,
            full_scale=self.base.input.full_scale,
            slider_spring=self.base.input.slider_spring,
        )
        self.participant.set_track(_track_of(self.base))
        self.router.participant = self.participant

        def view_connect(c) -> None:  # viser's thread pool: the role its token gave it
            role = role_of_client(pserver, view_roles, c.client_id)
            self.post(lambda: self.router.view_connect(c, role))

        pserver.on_client_connect(view_connect)
        pserver.on_client_disconnect(lambda c: self.post(lambda: self.router.view_disconnect(c)))
        d = self.default_settings()
        self.console = ExperimenterConsole(
            cserver,
            actions=_console_actions(self),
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
        self.display = Display(
            lambda: self.conductor.state,
            participant=self.participant,
            console=self.console,
            presence=self.presence,
            sockets=self.router.sockets,
            report=lambda text: self.post(lambda: self.conductor.note(text, log=False)),
        )

    async def _start_side(self) -> None:
        """The page server (the wrapper page and its socket), then the printed URLs."""
        o, tok, r = self.opts, self.tokens, self.router
        self.guards["side"] = Guard(
            "page server",
            bind=o.host,
            tokens={tok["participant"]: "participant"},
            port=lambda: self.side.port,
            cookie=True,
            public=PageServer.is_public,
        )
        self.side = PageServer(
            viser_port=self.participant.server.get_port,
            guard=self.guards["side"],
            view_path=f"/{tok['participant']}/",
            on_connect=r.socket_connect,
            on_disconnect=r.socket_disconnect,
            on_message=r.socket_message,
            on_malformed=r.socket_malformed,
            listens=self.presence.is_participant_socket,
            on_flood=r.socket_flood,
        )
        page_port = await self.side.start(o.host, o.page_port)
        r.side = self.side
        shown = "localhost" if o.host in ("127.0.0.1", "localhost") else o.host
        self.urls = {
            "participant": f"http://{shown}:{page_port}/{tok['participant']}/",
            "view": f"http://{shown}:{self.participant.server.get_port()}/{tok['view']}/",
            "console": f"http://{o.console_host}:{self.console.server.get_port()}/{tok['console']}/",
        }

    async def _stop_servers(self) -> None:
        await self.watching.close()
        if getattr(self, "side", None) is not None:
            await self.side.stop()
        for name in ("participant", "console"):
            try:
                getattr(self, name).server.stop()
            except Exception:  # a server that failed to start has nothing to stop
                pass

    # ------------------------------------------------------------------ running
    async def run(self) -> None:
        """Serve until :meth:`request_stop`; the running session's log is finished first."""
        self.loop = asyncio.get_running_loop()
        self._stopped = asyncio.Event()
        host = self.process
        if host is not None:
            host.start()  # its imports overlap with the servers' start
        try:
            self._start_views()
            await self._start_side()
            if host is not None:
                await asyncio.to_thread(host.wait_ready)
        except BaseException:
            await self._stop_servers()
            if host is not None:
                await asyncio.to_thread(host.close, 2.0)
            raise
        assert self.display is not None
        self.display.start()
        self.ready.set()
        try:
            await self._stopped.wait()
        finally:
            self.steps.cancel()
            await self.conductor.wind_down()
            await asyncio.to_thread(self.display.stop, 5.0)
            await self._stop_servers()
            if host is not None:
                await asyncio.to_thread(host.close)

    def request_stop(self, reason: str = "stopped") -> None:
        """End the session (reason in its log) and the servers; call on the loop."""
        self.conductor.request_stop(reason)
        self._stopped.set()

    def stop_threadsafe(self, reason: str = "stopped") -> None:
        self.post(lambda: self.request_stop(reason))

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


def study_of_options(opts: ServeOptions) -> StudyConfig | None:
    """The study ``--study`` names (None: an id for ad-hoc sessions). ``--device`` with a
    study is refused, not applied: the study file is the protocol (every participant on the
    same device, as its logs and ``study plan`` say); a serve-wide override would make one
    study file mean two studies."""
    study = resolve_study(opts.study)
    if study is not None and opts.device is not None:
        raise ConfigError(
            f"--device {opts.device} with --study {opts.study}: a study's device is its"
            f" file's [input] device ({study.input.device}); set `device ="
            f' "{opts.device}"` under [input] in the study file, or leave --device out'
        )
    return study


LOCK_NAME = ".hitl-serve.lock"


def _console_actions(app: ServeApp) -> SimpleNamespace:
    """What the console's buttons ask of the app
    (:class:`hitl_app.gui.experimenter.ConsoleActions`)."""
    c, st = app.conductor, app.steps
    return SimpleNamespace(
        start=c.start,
        pause=c.pause,
        resume=c.resume,
        abort=c.abort,
        show_break=c.show_break,
        study_assign=st.assign,
        study_next=st.next,
        study_abort=st.abort,
        study_auto=st.set_auto,
        watch=lambda path: app._spawn(app.watching.open(path)),
        unwatch=lambda: app._spawn(app.watching.close(say=True)),
    )


def _guard_views(app: ServeApp, pserver, cserver):
    """Both viser servers behind their guards (the participant view's watchers capped);
    returns the view's connection roles."""
    r = app.router

    def on_slow(role: str) -> None:
        app.post(lambda: r.viser_slow(role))

    view_roles = guard_viser(
        pserver,
        app.guards["view"],
        on_flood=r.viser_flood,
        max_watchers=app.opts.max_watchers,
        on_slow=on_slow,
    )
    guard_viser(cserver, app.guards["console"], on_flood=r.viser_flood, on_slow=on_slow)
    return view_roles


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


def _echo(text: str) -> None:
    print(text, flush=True)


def serve(opts: ServeOptions, *, echo: Callable[[str], None] = _echo) -> int:
    """Run ``hitl-app serve`` in the foreground until Ctrl-C or SIGTERM."""
    import signal

    app = ServeApp(opts)
    # each session's line at its end, not at Ctrl-C (echo flushes: a redirected stdout too)
    app.conductor.on_result = lambda r: echo(f"session {r.reason}: {r.ticks} ticks -> {r.path}")

    async def main() -> None:
        loop = asyncio.get_running_loop()
        # SIGHUP (the terminal closed, an ssh session dropped) ends serve as SIGTERM does:
        # the running session's log and answers file get their end, the summary prints
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            try:
                loop.add_signal_handler(sig, app.request_stop, f"stopped by {sig.name}")
            except (NotImplementedError, RuntimeError):
                pass
        task = asyncio.create_task(app.run())
        while not app.ready.is_set() and not task.done():
            await asyncio.sleep(0.05)
        if not task.done():
            u = app.urls
            # the participant's device: the study file's, else --device or the config's
            dev = app.study.input.device if app.study else opts.device or app.base.input.device
            how = DEVICE_NAME.get(dev, dev)
            echo(f"participant  {u['participant']}   (steers with {how}; view only: {u['view']})")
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
    return 0
