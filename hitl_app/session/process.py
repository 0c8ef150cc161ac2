"""A live session for a server: in a process of its own (the default), or in the server's.

``hitl-app serve`` runs viser's two servers, the page server and a display thread. In one
Python process they share the GIL with the 25 Hz loop, and a scene update holding it for a
few milliseconds makes a tick late (jitter p99 3-14 ms measured with a browser connected).
So the server hands each session to a :class:`SessionProcess`: a child process (a fresh
interpreter, started once and reused session after session) that builds the
:class:`~hitl_app.session.runtime.LiveSession`, runs its loop (SCHED_FIFO when granted) and
writes its log. The server holds a :class:`RemoteSession` with what it needs:

- **commands** (server to child, a Unix stream socket framed by
  :class:`multiprocessing.connection.Connection`): the participant's input
  values with their arrival time, away / back, pause, resume, stop, events. The child reads
  them between ticks *and* at the start of each tick, before it reads the input, so a value
  that arrives before a tick's deadline is in that tick (the latency target: within one
  tick);
- **snapshots** (child to server, a datagram socket, non-blocking on the child's side): the
  :class:`~hitl_app.session.snapshot.Snapshot` of every tick and of every change of state,
  with the input's status (raw value, age, counts, latency). When the server falls behind,
  the socket's queue fills and the child drops snapshots (the display only needs the latest)
  instead of waiting: the loop never waits for the server;
- **results** (child to server, the stream socket): the session's path once it is created,
  and at the end its :class:`~hitl_app.session.runtime.SessionResult` (or the error).

Every message is a named tuple of :mod:`hitl_app.session.wire`.

A participant's data does not depend on the server: the child runs in a session of its own
(a terminal's Ctrl-C or hang-up reaches only the server, which stops the session with the
reason), stops the session cleanly on SIGTERM, and when the server dies (its end of the
socket closes) it ends the session with the reason
``stopped: the server process is gone`` and finishes the log before it exits.

:class:`LocalSession` is the same interface over a LiveSession in the server's own process
(``hitl-app serve --in-process``): the baseline of ``hitl-app bench --only gui``, and a way to
debug the session in one process.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import json
import os
import pickle
import queue
import signal
import socket
import subprocess
import sys
import threading
import traceback
from collections import deque
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from hitl_app.config import SessionConfig
from hitl_app.errors import HitlError
from hitl_app.log.paths import ADHOC_IDS, SessionIds
from hitl_app.session.runtime import LiveSession, SessionResult
from hitl_app.session.snapshot import Snapshot
from hitl_app.session.steering import InputHub, Steering
from hitl_app.session.wire import (
    Away,
    Command,
    Died,
    Display,
    Ended,
    Event,
    Failed,
    InputStatus,
    Open,
    Opened,
    OpenFailed,
    Pause,
    Push,
    Quit,
    Ready,
    Reply,
    Resume,
    Run,
    Stop,
    Tick,
)
from hitl_app.sim.track import build_track

__all__ = [
    "InProcessHost",
    "InputStatus",
    "LocalSession",
    "RemoteSession",
    "SessionProcess",
    "build_session",
]

GONE = "stopped: the server process is gone"
_SNAPSHOT_BYTES = 1 << 16


def build_session(
    config: SessionConfig,
    *,
    person: bool,
    sessions_dir: str | Path,
    ids: SessionIds = ADHOC_IDS,
    duration_s: float | None = None,
    extra_metadata: dict | None = None,
) -> tuple[LiveSession, InputHub | None]:
    """The LiveSession of a served session: a person's input through an
    :class:`~hitl_app.session.steering.InputHub` (``person``) or the simulated participant; the
    input's settings go into the log's metadata. The rest as :class:`LiveSession` takes it."""
    hub = InputHub(config.input, dt=config.dt) if person else None
    meta = dict(extra_metadata or {})
    meta["input"] = json.dumps(hub.describe() if hub is not None else {"kind": "simulated"})
    session = LiveSession(
        config,
        source=hub if hub is not None else "sim",
        sessions_dir=sessions_dir,
        ids=ids,
        duration_s=duration_s,
        extra_metadata=meta,
    )
    return session, hub


def _input_status(hub: InputHub | None) -> tuple[InputStatus, float | None] | None:
    """What the console shows of the input at this tick, and the latency of the value the
    tick took in (None if it took in none)."""
    if hub is None or hub.last_sample is None:
        return None
    smp = hub.last_sample
    raw = smp.raw if isinstance(smp.raw, int | float) or smp.raw is None else repr(smp.raw)[:20]
    c = hub.mailbox.counts()
    status = InputStatus(
        smp.device, raw, smp.u_h, smp.age_s, tuple(sorted(smp.flags)),
        c["accepted"], c["invalid"], c["nonfinite"],
    )  # fmt: skip
    return status, hub.last_latency_s


def _recent(values: deque, last: int | None) -> np.ndarray:
    if last is None or last >= len(values):
        return np.array(values, dtype=float)
    return np.array(list(itertools.islice(reversed(values), last))[::-1], dtype=float)


def _result_fields(result: SessionResult) -> dict:
    d = dataclasses.asdict(result)
    d["path"] = str(result.path)
    return d


# =========================================================================== server side
class _Served:
    """What the server reads of a session, whichever process runs it."""

    config: SessionConfig
    path: Path
    track: Any
    duration_s: float
    person: bool
    snapshot: Snapshot
    input_status: InputStatus | None

    def __init__(self) -> None:
        self.snapshot = Snapshot()
        self.input_status = None
        self._new_snapshot = threading.Event()
        # the page's input-to-drawn latencies (ms) and its last frame rate and renderer, for
        # the console (the session logs them: session/display.py)
        self.display_ms: deque[float] = deque(maxlen=2000)
        self.display_info: dict = {}

    def _note_display(self, samples: list, fps, renderer) -> None:
        for smp in samples:
            if isinstance(smp, list | tuple) and len(smp) == 5:
                v = smp[4]
                if isinstance(v, int | float) and not isinstance(v, bool) and 0 <= v < 60_000:
                    self.display_ms.append(float(v))
        self.display_info = {"fps": fps, "renderer": renderer}

    def wait_snapshot(self, timeout: float) -> bool:
        """Wait for the next snapshot (one reader: the display thread); False on timeout."""
        got = self._new_snapshot.wait(timeout)
        self._new_snapshot.clear()
        return got


class LocalSession(_Served):
    """A served session in this process (see the module docstring)."""

    def __init__(
        self,
        config: SessionConfig,
        *,
        person: bool,
        sessions_dir: str | Path,
        ids: SessionIds = ADHOC_IDS,
        duration_s: float | None = None,
        extra_metadata: dict | None = None,
    ) -> None:
        super().__init__()
        self.live, self.hub = build_session(
            config,
            person=person,
            ids=ids,
            sessions_dir=sessions_dir,
            duration_s=duration_s,
            extra_metadata=extra_metadata,
        )
        self.config, self.person = config, person
        self.path, self.track, self.duration_s = (
            self.live.path,
            self.live.track,
            self.live.duration_s,
        )
        self.live.on_tick = self._ticked

    def _ticked(self, snap: Snapshot) -> None:
        self.snapshot = snap
        st = _input_status(self.hub)
        if st is not None:
            self.input_status = st[0]
        self._new_snapshot.set()

    @property
    def reason(self) -> str:
        return self.live.reason

    def steer(self, event: Steering) -> None:
        """The participant's steering, to the hub in this process (any thread)."""
        if self.hub is not None:
            self.hub.take(event)

    def display_report(self, samples: list, fps=None, renderer="", rtt_ms=None) -> None:
        """The page's display latency report (the loop's thread: the app's loop runs it)."""
        self._note_display(samples, fps, renderer)
        if self.person:
            self.live.display_report(samples, fps, renderer, rtt_ms)

    def set_away(self, away: bool) -> None:
        if self.hub is not None:
            self.hub.set_away(away)

    def pause(self, why: str) -> None:
        self.live.pause(why)
        self.snapshot = dataclasses.replace(self.snapshot, state=self.live.snapshot.state)

    def resume(self, why: str) -> None:
        self.live.resume(why)
        self.snapshot = dataclasses.replace(self.snapshot, state=self.live.snapshot.state)

    def stop(self, reason: str) -> None:
        self.live.stop(reason)

    def event(self, message: str, *, level: str = "info") -> None:
        self.live.event(message, level=level)

    def latency_ms(self, last: int | None = None) -> np.ndarray:
        """Input arrival-to-tick latencies so far (or the ``last`` ones), ms."""
        return _recent(self.hub.latency_s, last) * 1e3 if self.hub is not None else np.zeros(0)

    @property
    def dropped_inputs(self) -> int:
        return 0

    async def run(self) -> SessionResult:
        try:
            return await self.live.run()
        finally:
            self.snapshot = dataclasses.replace(self.live.snapshot)
            self._new_snapshot.set()


class InProcessHost:
    """Opens :class:`LocalSession` s, as :meth:`SessionProcess.open` opens remote ones
    (``serve --in-process``: the benchmark's baseline, debugging)."""

    def open(self, config: SessionConfig, **kwargs: Any) -> LocalSession:
        """A :class:`LocalSession` (the arguments as :meth:`SessionProcess.open` takes them)."""
        return LocalSession(config, **kwargs)


class RemoteSession(_Served):
    """A session that a :class:`SessionProcess` runs; built by :meth:`SessionProcess.open`.

    The server commands every change of state, so this side keeps the state itself
    (created, running, paused, ended, by LiveSession's rules) and lays it over the child's
    snapshots: a pause is seen at once, never undone by a tick's snapshot still on its way,
    and never lost with a dropped datagram."""

    def __init__(self, link: _Link, config: SessionConfig, person: bool, info: Opened) -> None:
        super().__init__()
        self._link, self.serial = link, info.serial
        self.config, self.person = config, person
        self.path = Path(info.path)
        self.duration_s = float(info.duration_s)
        self.track = build_track(config.scenario, config.seed)  # deterministic: the child's
        self.reason = "completed"
        self._state = "created"
        self._latency: deque[float] = deque(maxlen=100_000)
        self._outcome: Ended | Failed | None = None
        self._done: asyncio.Future | None = None
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self._over = threading.Event()  # the child's last word arrived

    @property
    def running(self) -> bool:
        """run() was called and the child has not said its last word."""
        return self._done is not None and self._outcome is None

    # -------------------------------------------------------------- from the server
    def steer(self, event: Steering) -> None:
        """The participant's steering, down the socket to the session's process (any thread;
        the event's value is plain by construction: no browser message can be too deep or
        too big to send)."""
        self._link.send(Push(self.serial, event), push=True)

    def display_report(self, samples: list, fps=None, renderer="", rtt_ms=None) -> None:
        """The page's display latency report, to the child's log (any thread)."""
        self._note_display(samples, fps, renderer)
        if self.person:
            self._link.send(Display(self.serial, samples, fps, str(renderer)[:200], rtt_ms))

    def set_away(self, away: bool) -> None:
        self._link.send(Away(self.serial, bool(away)))

    def _set_state(self, state: str) -> None:
        with self._lock:
            self._state = state
            self.snapshot = dataclasses.replace(self.snapshot, state=state)
        self._new_snapshot.set()

    def pause(self, why: str) -> None:
        """As LiveSession.pause: only while running, and not once a stop is asked."""
        if self._state == "running" and self.reason == "completed":
            self._set_state("paused")
            self._link.send(Pause(self.serial, why))

    def resume(self, why: str) -> None:
        if self._state == "paused" and self.reason == "completed":
            self._set_state("running")
            self._link.send(Resume(self.serial, why))

    def stop(self, reason: str) -> None:
        if self.reason == "completed":
            self.reason = reason
        self._link.send(Stop(self.serial, reason))

    @property
    def dropped_inputs(self) -> int:
        """Input values dropped because the child was not reading (0 unless it hung)."""
        return self._link.dropped

    def event(self, message: str, *, level: str = "info") -> None:
        self._link.send(Event(self.serial, message, level))

    def latency_ms(self, last: int | None = None) -> np.ndarray:
        """Input arrival-to-tick latencies so far (all once the session ended; or the
        ``last`` ones), ms."""
        return _recent(self._latency, last) * 1e3

    async def run(self) -> SessionResult:
        """Run the session in the child to its end; HitlError if it failed there. Cancelled,
        it stops the session in the child (the log says so) and re-raises."""
        self._aloop = asyncio.get_running_loop()
        with self._lock:
            self._done = self._aloop.create_future()
            outcome = self._outcome
        if outcome is None:
            self._link.send(Run(self.serial))
            self._set_state("running")  # as LiveSession.run does before its first tick
        else:
            self._done.set_result(outcome)
        try:
            outcome = await self._done
        except asyncio.CancelledError:
            self.stop("stopped: the server cancelled the session")
            raise
        self._set_state("ended")
        if isinstance(outcome, Ended):
            fields = dict(outcome.fields)
            lat = fields.pop("input_latency_s")
            self._latency = deque(lat, maxlen=max(len(lat), 1))
            fields["path"] = Path(fields["path"])
            result = SessionResult(**fields)
            self.reason = result.reason
            return result
        self.reason = outcome.reason
        raise HitlError(outcome.reason)

    # -------------------------------------------------------------- from the child
    def _on_snapshot(self, snap: Snapshot, status: tuple | None) -> None:
        with self._lock:  # against _set_state: a late snapshot never undoes a state
            if snap.state != self._state:
                snap = dataclasses.replace(snap, state=self._state)
            self.snapshot = snap
        if status is not None:
            self.input_status, latency = status
            if latency is not None:
                self._latency.append(latency)
        self._new_snapshot.set()

    def _finished(self, outcome: Ended | Failed) -> None:
        """The child's last word on this session (its thread): ended or failed (or died)."""
        with self._lock:
            if self._outcome is not None:
                return
            self._outcome = outcome
            done, aloop = self._done, self._aloop
        self._over.set()
        if done is not None and aloop is not None:
            try:
                aloop.call_soon_threadsafe(_settle, done, outcome)
            except RuntimeError:  # that event loop is closed: nobody waits any more
                pass


def _settle(fut: asyncio.Future, value) -> None:
    if not fut.done():
        fut.set_result(value)


_OUTBOX = 2000  # queued messages beyond which input values are dropped


class _Link:
    """One child process and its channels, with the threads that serve them.

    Sends go through an outbox and a writer thread, so no caller (viser's threads pushing
    input, the app's loop) ever blocks on a child that stopped reading; when the outbox is
    full, messages are dropped and counted."""

    def __init__(self, proc: subprocess.Popen, conn: Connection, snaps: socket.socket) -> None:
        self.proc, self.conn, self.snaps = proc, conn, snaps
        self.replies: queue.Queue[Reply] = queue.Queue()  # Ready, Opened, OpenFailed, Died
        self.outbox: queue.Queue = queue.Queue()
        self.ready = False
        self.closed = False
        self.dropped = 0
        self.current: RemoteSession | None = None
        self.writer = threading.Thread(target=self._write, name="hitl-commands", daemon=True)
        self.writer.start()
        for target, name in (
            (self._read_results, "hitl-results"),
            (self._read_snapshots, "hitl-snapshots"),
        ):
            threading.Thread(target=target, name=name, daemon=True).start()

    def send(self, msg: Command, *, push: bool = False) -> None:
        """Queue a message for the child. Input values are dropped (and counted) while
        ``_OUTBOX`` messages wait: the child only needs the latest, and one that leaves
        that many unread is hung. Commands are never dropped."""
        if push and self.outbox.qsize() >= _OUTBOX:
            self.dropped += 1
            return
        self.outbox.put(msg)

    def shut(self) -> None:
        """Close the channels (the threads end with them)."""
        self.closed = True
        self.outbox.put(None)
        self.writer.join(1.0)  # a writer stuck on a hung child is unblocked by the close
        for c in (self.conn, self.snaps):
            try:
                c.close()
            except OSError:
                pass

    def _write(self) -> None:
        while (msg := self.outbox.get()) is not None:
            try:
                data = pickle.dumps(msg, 5)
            except Exception:  # a bug: this message is lost, the others go on
                traceback.print_exc()
                continue
            try:
                self.conn.send_bytes(data)
            except Exception:  # the child is gone (_read_results reports it), or we closed
                return

    def _read_results(self) -> None:
        while True:
            try:
                msg = self.conn.recv()
            except (EOFError, OSError, ValueError):
                break
            except Exception:  # a message we cannot unpickle: skip it, keep reading
                traceback.print_exc()
                continue
            if isinstance(msg, Ended | Failed):
                cur = self.current
                if cur is not None and cur.serial == msg.serial:
                    cur._finished(msg)
            else:
                self.replies.put(msg)
        try:
            code = self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            code = None
        cur = self.current
        if cur is not None:
            cur._finished(Failed(cur.serial, f"error: the session process died (exit code {code})"))
        self.replies.put(Died(code))

    def _read_snapshots(self) -> None:
        snaps = self.snaps
        snaps.settimeout(0.5)
        while not self.closed:
            try:
                data = snaps.recv(_SNAPSHOT_BYTES)
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                tick = pickle.loads(data)
            except Exception:  # empty, truncated or foreign: the next one will do
                continue
            cur = self.current
            if isinstance(tick, Tick) and cur is not None and cur.serial == tick.serial:
                cur._on_snapshot(tick.snapshot, tick.status)


class SessionProcess:
    """The child process that runs a server's sessions, one at a time.

    :meth:`start` spawns it (imports take a second or so, so a server starts it first);
    :meth:`open` creates a session there and returns its :class:`RemoteSession`; a child
    that died is started again by the next :meth:`open`. :meth:`close` ends it.
    """

    def __init__(self, *, start_timeout_s: float = 60.0, open_timeout_s: float = 10.0) -> None:
        self.start_timeout_s = start_timeout_s
        self.open_timeout_s = open_timeout_s
        self._link: _Link | None = None
        self._serial = 0

    @property
    def pid(self) -> int | None:
        return self._link.proc.pid if self._link is not None else None

    def alive(self) -> bool:
        return self._link is not None and self._link.proc.poll() is None

    def start(self) -> None:
        """Start the child (returns at once; :meth:`wait_ready` waits for it).

        A fresh interpreter (``python -c``), not :mod:`multiprocessing`: its spawn re-imports
        the caller's main module, which breaks unguarded scripts and notebooks. The child has
        its own session (no terminal signals: the server tells it why it stops)."""
        if self.alive():
            return
        if self._link is not None:  # a dead child's channels
            self._link.shut()
        conn, child_conn = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        snaps, child_snaps = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        child_snaps.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        fds = (child_conn.fileno(), child_snaps.fileno())
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)  # import what we import
        try:
            proc = subprocess.Popen(
                [sys.executable, "-c", f"{_CHILD_ENTRY}({fds[0]}, {fds[1]})"],
                pass_fds=fds,
                env=env,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
        except OSError as err:
            for s in (conn, snaps):
                s.close()
            raise HitlError(f"cannot start the session process: {err}") from None
        finally:
            child_conn.close()
            child_snaps.close()
        self._link = _Link(proc, Connection(conn.detach()), snaps)

    def wait_ready(self) -> None:
        """Block until the child is up (starting it if needed); HitlError if it is not."""
        if not self.alive():
            self.start()
        link = self._link
        if link.ready:
            return
        try:
            reply = link.replies.get(timeout=self.start_timeout_s)
        except queue.Empty:
            raise HitlError(
                f"the session process did not start within {self.start_timeout_s:g} s"
            ) from None
        if not isinstance(reply, Ready):
            code = reply.code if isinstance(reply, Died) else None
            raise HitlError(
                f"the session process exited (code {code}) before it was ready:"
                " its error is on stderr"
            )
        link.ready = True

    def open(
        self,
        config: SessionConfig,
        *,
        person: bool,
        sessions_dir: str | Path,
        ids: SessionIds = ADHOC_IDS,
        duration_s: float | None = None,
        extra_metadata: dict | None = None,
    ) -> RemoteSession:
        """Create a session in the child (log file and all); HitlError with the child's
        one-line reason if it cannot. The arguments as :func:`build_session` takes them."""
        cur = self._link.current if self._link is not None else None
        if cur is not None and cur.running and cur.reason != "completed":
            cur._over.wait(self.open_timeout_s)  # stopped, finishing its log: wait for it
        if cur is not None and cur.running:
            raise HitlError("a session is running in the session process")
        self.wait_ready()
        link = self._link
        self._serial += 1
        serial = self._serial
        link.send(Open(serial, config, person, ids, sessions_dir, duration_s, extra_metadata))
        while True:
            try:
                reply = link.replies.get(timeout=self.open_timeout_s)
            except queue.Empty:
                raise HitlError(
                    f"the session process did not answer within {self.open_timeout_s:g} s"
                ) from None
            if isinstance(reply, Died):
                raise HitlError(
                    f"the session process died (exit code {reply.code}) creating the session"
                )
            if isinstance(reply, Opened | OpenFailed) and reply.serial == serial:
                break
        if isinstance(reply, OpenFailed):
            raise HitlError(reply.why)
        link.current = RemoteSession(link, config, person, reply)
        return link.current

    def close(self, timeout: float = 10.0, *, grace_s: float = 5.0) -> None:
        """Ask the child to end (a running session ends "stopped") and wait ``timeout``;
        then SIGTERM (the child still finishes the log) and ``grace_s`` more; then SIGKILL."""
        link = self._link
        if link is None:
            return
        self._link = None
        link.send(Quit())
        proc = link.proc
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        link.shut()


# =========================================================================== child side
_CHILD_ENTRY = "from hitl_app.session.process import child_main; child_main"


def child_main(conn_fd: int, snaps_fd: int) -> None:
    """The session process: serve the server's commands until it quits or is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server stops the session with a reason
    conn = Connection(conn_fd)
    snaps = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM, fileno=snaps_fd)
    asyncio.run(_Child(conn, snaps).main())


class _Child:
    def __init__(self, conn, snaps: socket.socket) -> None:
        self.conn, self.snaps = conn, snaps
        snaps.setblocking(False)
        self.session: LiveSession | None = None
        self.hub: InputHub | None = None
        self.serial = 0
        self.task: asyncio.Task | None = None
        self.dropped = 0
        self.quitting = False
        self.gone = False  # the server's end of the pipe is closed

    async def main(self) -> None:
        self.loop = asyncio.get_running_loop()
        self.done = asyncio.Event()
        self.loop.add_reader(self.conn.fileno(), self._drain)
        self.loop.add_signal_handler(signal.SIGTERM, self._quit, "stopped by SIGTERM")
        self._reply(Ready(os.getpid()))
        await self.done.wait()
        if self.task is not None:
            await asyncio.wait([self.task])

    # ------------------------------------------------------------------ commands
    def _drain(self, *, in_tick: bool = False) -> None:
        """Take every command waiting. Input is applied at once; in a tick, the rest runs
        right after it."""
        if self.gone:
            return
        try:
            while self.conn.poll(0):
                msg = self.conn.recv()
                if isinstance(msg, Push | Away):
                    if msg.serial == self.serial and self.hub is not None:
                        if isinstance(msg, Push):
                            self.hub.take(msg.steering)
                        else:
                            self.hub.set_away(msg.away)
                elif in_tick:
                    self.loop.call_soon(self._command, msg)
                else:
                    self._command(msg)
        except (EOFError, OSError):
            self.gone = True
            self.loop.remove_reader(self.conn.fileno())
            self._quit(GONE)

    def _drain_in_tick(self) -> None:
        """The tick's own drain: input applied now, other commands right after the tick."""
        self._drain(in_tick=True)

    def _command(self, msg: Command) -> None:
        try:
            self._apply(msg)
        except Exception:  # a bug must not leave the session or its log unattended
            traceback.print_exc()

    def _apply(self, msg: Command) -> None:
        if isinstance(msg, Quit):
            self._quit(msg.reason)
            return
        if isinstance(msg, Open):
            self._open(msg)
            return
        s = self.session
        if s is None or msg.serial != self.serial:
            return  # a command for a session that is over
        if isinstance(msg, Run):
            if self.task is None:
                self.task = self.loop.create_task(self._run(s, msg.serial))
        elif s.snapshot.state == "ended":
            return  # a command that crossed the end: nothing left to do
        elif isinstance(msg, Pause | Resume) and s.snapshot.state == "created" and self.task:
            self.loop.call_soon(self._command, msg)  # after the run's first step
        elif isinstance(msg, Pause):
            s.pause(msg.why)
            self._publish(s.snapshot)
        elif isinstance(msg, Resume):
            s.resume(msg.why)
            self._publish(s.snapshot)
        elif isinstance(msg, Stop):
            s.stop(msg.reason)
        elif isinstance(msg, Event):
            s.event(msg.message, level=msg.level)
        elif isinstance(msg, Display):
            s.display_report(msg.samples, msg.fps, msg.renderer, msg.rtt_ms)

    def _open(self, msg: Open) -> None:
        if self.task is not None and not self.task.done():
            self._reply(OpenFailed(msg.serial, "a session is running in the session process"))
            return
        if self.session is not None and self.task is None:  # opened, never run
            self.session.abandon("not started: the server opened another session")
            self._reply(Failed(self.serial, self.session.reason))
            self.session = self.hub = None
        try:
            session, hub = build_session(
                msg.config,
                person=msg.person,
                ids=msg.ids,
                sessions_dir=msg.sessions_dir,
                duration_s=msg.duration_s,
                extra_metadata=msg.extra_metadata,
            )
        except Exception as err:  # a bad config or an unwritable folder: say it in one line
            self._reply(OpenFailed(msg.serial, _one_line(err)))
            return
        self.session, self.hub, self.serial, self.task = session, hub, msg.serial, None
        if hub is not None:  # each tick takes the waiting input in before it reads the hub
            session.before_input = self._drain_in_tick
        session.on_tick = self._publish
        self._reply(Opened(msg.serial, str(session.path), session.duration_s))

    def _quit(self, reason: str) -> None:
        if self.quitting:
            return
        self.quitting = True
        try:
            s = self.session
            if s is not None and self.task is not None and not self.task.done():
                s.stop(reason)
            elif s is not None and self.task is None:  # opened, never run: finish its log
                s.abandon(reason)
                self._reply(Failed(self.serial, s.reason))
                self.session = self.hub = None
        finally:
            self.done.set()

    # ------------------------------------------------------------------ the session
    async def _run(self, s: LiveSession, serial: int) -> None:
        try:
            result = await s.run()
        except Exception as err:
            self._reply(Failed(serial, _one_line(s.reason or f"error: {_one_line(err)}")))
        else:
            fields = _result_fields(result)
            hub = self.hub if serial == self.serial else None
            fields["input_latency_s"] = list(hub.latency_s) if hub is not None else []
            self._reply(Ended(serial, fields))
        self._publish(s.snapshot)

    def _publish(self, snap: Snapshot) -> None:
        """Send the tick's snapshot; never waits (a full queue drops it)."""
        try:
            self.snaps.send(pickle.dumps(Tick(self.serial, snap, _input_status(self.hub)), 5))
        except BlockingIOError:
            self.dropped += 1
        except OSError:
            pass

    def _reply(self, msg: Reply) -> None:
        if self.gone:
            return
        try:
            self.conn.send(msg)
        except (OSError, ValueError):
            pass


def _one_line(err: BaseException | str) -> str:
    """An error as one line: the message, with its type unless it is one of ours or a
    ValueError / OSError (whose messages name the problem)."""
    if isinstance(err, BaseException):
        known = isinstance(err, HitlError | ValueError | OSError)
        err = str(err) if known and str(err) else f"{type(err).__name__}: {err}"
    return " ".join(err.split())
