"""Watch a recorded session: the participant's scene and the console's plots, from its log.

``hitl-app replay FILE --view`` (and the console's "Watch" in its Recorded sessions tab)
serves one :class:`ReplayView`:

- a viser server with the participant's scene, the live page's own
  :class:`~hitl_app.gui.participant.TrackScene` (:class:`ReplayScene` adds the what-if's tip,
  hidden without one), driven from the log's states (:class:`~hitl_app.gui.playback.Recording`)
  instead of a session's snapshots, one row at a time by the player's clock
  (:class:`~hitl_app.gui.playback.Player`, at the session's tick rate, at most :data:`FRAME_HZ`
  frames a second: at 8x
  ticks are skipped, never queued);
- a page server (:class:`~hitl_app.gui.page_server.PageServer`, the participant page's): the
  replay page (``static/replay.html``, ``static/replay.js``) holds the scene's frame (``/view``:
  viser's client without its panel, as on the participant's page), the console's plots
  (:data:`hitl_app.gui.experimenter.PLOTS`, its colours) over a window around the tick shown,
  the readout of the tick (d_m, d_v, psi, u_h, u_a, the gains), the timeline (the whole
  session's d_m, the off-road spans, the events, a gap of a damaged log) and the events list;
  the page's data is ``/replay.json`` (:func:`page_data`).

Both servers pass the same :class:`~hitl_app.gui.guard.Guard` rules as ``hitl-app serve``'s
(Host, a websocket's Origin, a token in the path or the cookie the page's URL sets); the one
URL, with its token, is :attr:`ReplayView.url`. The page sends the player's commands on its
socket (:func:`parse_command`); every page open on the view sees the same player.
"""

from __future__ import annotations

import asyncio
import contextlib
import html
import io
import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from hitl_app.errors import HitlError, MalformedMessage
from hitl_app.gui.experimenter import PLOTS, _series
from hitl_app.gui.guard import Guard, check_address, guard_viser, new_token
from hitl_app.gui.page_server import PageServer, typed_message
from hitl_app.gui.participant import _NO_SHADOW, _Z_CAR, TrackScene, _ring
from hitl_app.gui.playback import SPEEDS, Player, Recording, _spans
from hitl_app.session.snapshot import Snapshot

__all__ = [
    "FRAME_HZ",
    "ReplayHost",
    "ReplayScene",
    "ReplayView",
    "page_data",
    "parse_command",
    "watch",
]

FRAME_HZ = 30.0  # the scene's frames a second at most (the session's rate, if lower)
MAX_FRAME_S = 0.2  # the most wall time one frame moves the clock by
MAX_POINTS = 6000  # a plot's points at most (a longer session is thinned for the plots)
MAX_STEP = 10_000
COMMANDS = ("hello", "play", "pause", "toggle", "speed", "seek", "step")
_COL_WHATIF = (200, 0, 170)  # the what-if's tip: magenta (no other body is)
_LEVEL_NAMES = {0: "note", 1: "debug", 2: "info", 3: "warning", 4: "error", 5: "fatal"}


class ReplayScene(TrackScene):
    """The participant's scene, and the tip a what-if would have produced (a magenta ring
    and dot, shown only while there is one)."""

    def build(self) -> None:
        super().build()
        sc = self.server.scene
        self.whatif_ring = sc.add_line_segments(
            "/whatif/tip_ring", _ring(0.26), _COL_WHATIF, thickness=0.08,
            position=(0, 0, _Z_CAR + 0.25), visible=False,
        )  # fmt: skip
        self.whatif_tip = sc.add_icosphere(
            "/whatif/tip", radius=0.1, color=_COL_WHATIF, position=(0, 0, _Z_CAR + 0.25),
            visible=False, **_NO_SHADOW,
        )  # fmt: skip
        self._whatif_shown = False

    def show(self, snap: Snapshot, whatif_tip: tuple[float, float] | None) -> None:
        """Draw a row: the what-if's tip, then the tick as the live page draws one
        (:meth:`TrackScene.move`, which flushes both)."""
        with self.server.atomic():
            if whatif_tip is not None:
                pos = (whatif_tip[0], whatif_tip[1], _Z_CAR + 0.25)
                self.whatif_ring.position = pos
                self.whatif_tip.position = pos
            shown = whatif_tip is not None
            if shown != self._whatif_shown:
                self.whatif_ring.visible = self.whatif_tip.visible = shown
                self._whatif_shown = shown
        self.move(snap)


def frame_hz(rec: Recording) -> float:
    """The scene's frames a second: the session's tick rate, at most :data:`FRAME_HZ`."""
    return min(float(rec.config.rate_hz), FRAME_HZ)


# ---------------------------------------------------------------------- the page's data
def _rounded(a: np.ndarray) -> list:
    """Floats at 5 significant digits, None for NaN (JSON has no NaN)."""
    return [float(f"{v:.5g}") if math.isfinite(v) else None for v in np.asarray(a, float)]


def page_data(rec: Recording, *, max_points: int = MAX_POINTS) -> dict[str, Any]:
    """What the replay page draws besides the scene: the plots' columns (thinned to
    ``max_points``), their series (the console's :data:`PLOTS`, a what-if's beside the
    logged ones, dotted), the timeline's off-road spans, gaps and events, and the labels."""
    n = len(rec)
    stride = max(1, math.ceil(n / max_points))
    cols = rec.columns()
    data = {name: _rounded(v[::stride]) for name, v in cols.items()}
    data["i"] = list(range(0, n, stride))
    wi = rec.whatif is not None
    # the vehicle against the road's edges first (why it left the road), then the console's
    road = {"vehicle to road centre d_v [m]": (["d_v"], ["d_v [m]"])}
    plots = []
    for title, (names, labels) in (road | PLOTS).items():
        series = []
        for name, s in zip(names, _series(labels)[1:], strict=True):
            if not np.any(np.isfinite(cols[name])):
                continue
            series.append({"key": name, **s})
        if wi:
            for s in list(series):
                if s["key"] + "~" in cols:
                    series.append({**s, "key": s["key"] + "~", "label": s["label"] + " what-if",
                                   "dash": [2, 3], "width": 2.5})  # fmt: skip
        plots.append(
            {"title": title, "series": series, "edges": rec.road_half if "d_v" in names else None}
        )
    t = rec.t

    def spans(pairs):
        return [[float(t[a]), float(t[b]) + rec.config.dt] for a, b in pairs]

    jumps = np.flatnonzero(np.diff(rec.ticks) > 1)
    gaps = [[float(t[j]) + rec.config.dt, float(t[j + 1])] for j in jumps.tolist()]
    return {
        "title": rec.title(),
        "file": rec.path.name,
        "end_reason": rec.end_reason,
        "dt": rec.config.dt,
        "ticks": int(n),
        "first_tick": int(rec.ticks[0]),
        "last_tick": int(rec.ticks[-1]),
        "t_end": rec.duration_s,
        "road_half": rec.road_half,
        "speeds": list(SPEEDS),
        "frame_hz": frame_hz(rec),
        "columns": data,
        "plots": plots,
        "off_road": spans(_spans(rec.off_road)),
        "gaps": gaps,
        "events": [
            {**e, "level_name": _LEVEL_NAMES.get(e["level"], str(e["level"]))} for e in rec.events
        ],  # fmt: skip
        "whatif": None if not wi else {"set": rec.whatif["set"], **rec.whatif["summary"]},
    }


def parse_command(text: str | bytes) -> dict[str, Any]:
    """One command from the replay page, or :class:`MalformedMessage` saying why not:
    ``hello``, ``play``, ``pause``, ``toggle``, ``speed {value}``, ``seek {t}`` or ``seek
    {tick}``, ``step {n}`` (logged ticks, ``|n| <=`` :data:`MAX_STEP`)."""
    msg = typed_message(text, COMMANDS)
    kind = msg["type"]

    def number(key: str) -> float:
        v = msg.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise MalformedMessage(f"{kind!r} needs a finite number {key!r}")
        return float(v)

    if kind == "speed":
        number("value")
    elif kind == "seek":
        if ("t" in msg) == ("tick" in msg):
            raise MalformedMessage("'seek' needs one of 't' (s) or 'tick'")
        number("t" if "t" in msg else "tick")
    elif kind == "step":
        if abs(number("n")) > MAX_STEP or number("n") != int(number("n")):
            raise MalformedMessage(f"'step' needs a whole 'n' of at most {MAX_STEP}")
    return msg


# ---------------------------------------------------------------------- the view
class ReplayView:
    """One recording, served (module docstring): :meth:`start` on a running asyncio loop,
    :attr:`url` then, :meth:`stop`. ``host``: the address both servers bind (``port``: the
    scene's viser server, ``page_port``: the page; 0 for any free port)."""

    def __init__(
        self, recording: Recording, *, host: str = "127.0.0.1", port: int = 0,
        page_port: int = 0,
    ) -> None:  # fmt: skip
        check_address(host, port, host_flag="--host", port_flag="--port")
        check_address(host, page_port, host_flag="--host", port_flag="--page-port")
        self.rec = recording
        self.player = Player(recording.t, recording.ticks)
        self.host, self.port, self.page_port = host, port, page_port
        self.token = new_token()
        self.server: viser.ViserServer | None = None
        self.side: PageServer | None = None
        self.scene: ReplayScene | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # the player (the page's commands, the drawing thread)
        self._dirty = threading.Event()  # a command: draw now
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._spawned: set[asyncio.Future] = set()
        self.frames = 0
        self.url = ""
        self.guards: dict[str, Guard] = {}
        self._body = json.dumps(page_data(recording), allow_nan=False).encode()

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> str:
        """Bind both servers, draw the first tick, start the clock; returns :attr:`url`."""
        self._loop = asyncio.get_running_loop()
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner regardless
            server = viser.ViserServer(host=self.host, port=self.port, verbose=False)
        self.server = server
        server.gui.configure_theme(show_share_button=False, show_logo=False, dark_mode=False)
        server.gui.set_panel_label("Replay (the scene; the page has the controls)")
        self.guards["view"] = Guard(
            "replay scene",
            bind=self.host,
            tokens={self.token: "watcher"},
            port=server.get_port,
            page_ports=lambda: [self.side.port] if self.side is not None else [],
            hint="use the link replay --view printed (or the console's Watch showed)",
        )
        try:
            guard_viser(server, self.guards["view"])
            self.scene = ReplayScene(server)
            self.scene.set_track(self.rec.track, self.rec.duration_s)
            server.on_client_connect(self._client)
            self.guards["page"] = Guard(
                "replay view",
                bind=self.host,
                tokens={self.token: "replay"},
                port=lambda: self.side.port if self.side is not None else None,
                cookie=True,
                public=PageServer.is_public,
                hint="use the link replay --view printed (or the console's Watch showed)",
            )
            self.side = PageServer(
                viser_port=server.get_port,
                guard=self.guards["page"],
                on_connect=self._connect,
                on_disconnect=lambda cid: None,
                on_message=self._message,
                on_malformed=lambda cid, why: None,
                view_path=f"/{self.token}/",
                index="replay.html",
                routes={"/replay.json": (self._body, "application/json")},
                parse=parse_command,
            )
            page_port = await self.side.start(self.host, self.page_port)
        except BaseException:
            await self.stop()
            raise
        shown = "localhost" if self.host in ("127.0.0.1", "localhost", "::1") else self.host
        self.url = f"http://{shown}:{page_port}/{self.token}/"
        self._stop.clear()
        self._dirty.set()
        self._thread = threading.Thread(target=self._drive, name="hitl-replay", daemon=True)
        self._thread.start()
        return self.url

    async def stop(self) -> None:
        self._stop.set()
        self._dirty.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None
        if self.side is not None:
            await self.side.stop()
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
            self.server = None

    # ------------------------------------------------------------------ drawing
    def _client(self, client) -> None:  # viser's thread pool: a new browser's camera
        assert self.scene is not None
        self.scene.add_client(client)
        with self._lock:
            i = self.player.i
        self.scene.follow(self.rec.snapshot(i), clients=[client])

    def state(self) -> dict[str, Any]:
        with self._lock:
            st = self.player.state()
        return {"type": "state", **st, "readout": self.rec.readout(st["i"])}

    def _drive(self) -> None:
        """The player's clock and the scene, on a thread of their own (viser's calls can
        wait on a slow browser; the page server's loop never does): at most
        :func:`frame_hz` frames a second, each the row the clock has reached; a frame late
        by more than :data:`MAX_FRAME_S` moves the clock by that much only (a stalled
        machine slows the replay down, it never skips ahead)."""
        period = 1.0 / frame_hz(self.rec)
        last = time.perf_counter()
        assert self.scene is not None and self._loop is not None
        while not self._stop.is_set():
            woken = self._dirty.wait(period)
            now = time.perf_counter()
            with self._lock:
                was = self.player.playing
                moved = self.player.advance(min(now - last, MAX_FRAME_S))
                draw = moved or woken or was != self.player.playing
                self._dirty.clear()
                i = self.player.i
            last = now
            if not draw or self._stop.is_set():
                continue
            self.scene.show(self.rec.snapshot(i), self.rec.whatif_tip(i))
            self.frames += 1
            msg = self.state()
            try:
                self._loop.call_soon_threadsafe(self._send_all, msg)
            except RuntimeError:  # the loop has closed: the view is stopping
                return

    # ------------------------------------------------------------------ pages
    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._spawned.add(task)
        task.add_done_callback(self._spawned.discard)

    def _send_all(self, msg: dict) -> None:  # on the loop
        if self.side is not None:
            self._spawn(self.side.send_all(msg))

    def _connect(self, cid: int, role: str) -> str:
        assert self.side is not None
        self._spawn(self.side.send(cid, self.state()))
        return "watcher"

    def _message(self, cid: int, msg: dict, t_rx: float) -> None:
        self.command(msg)

    def command(self, msg: dict) -> None:
        """Apply one page command (:func:`parse_command`'s); the drawing thread draws the
        row it leaves at once (any thread)."""
        kind = msg["type"]
        if kind == "hello":
            self._dirty.set()
            return
        with self._lock:
            p = self.player
            if kind == "play":
                p.play()
            elif kind == "pause":
                p.pause()
            elif kind == "toggle":
                p.pause() if p.playing else p.play()
            elif kind == "speed":
                p.set_speed(msg["value"])
            elif kind == "seek":
                p.seek_time(msg["t"]) if "t" in msg else p.seek_tick(int(msg["tick"]))
            elif kind == "step":
                p.step(int(msg["n"]))
        self._dirty.set()


class ReplayHost:
    """One replay view at a time for ``hitl-app serve``'s console (its Watch): :meth:`open`
    serves a log's view on ``host`` (a token of its own; the previous view is closed first)
    and ``say(text, url)`` tells the console; :meth:`close` ends it. Call on the app's loop."""

    def __init__(self, host: str, say: Callable[..., None]) -> None:
        self.host, self.say = host, say
        self.view: ReplayView | None = None

    async def open(self, path) -> None:
        await self.close()
        try:
            rec = await asyncio.to_thread(Recording.read, path)
            view = ReplayView(rec, host=self.host)
            url = await view.start()
        except (HitlError, OSError) as err:
            why = html.escape(str(err).strip().replace("\n", "; "))
            self.say(f"Cannot watch it: {why}")
            return
        self.view = view
        self.say(html.escape(f"{rec.title()}: {len(rec)} ticks ({rec.duration_s:.1f} s)"), url)

    async def close(self, *, say: bool = False) -> None:
        view, self.view = self.view, None
        if view is not None:
            await view.stop()
            if say:
                self.say("The replay view is closed.")


def watch(
    path, overrides: list[str] | tuple = (), *, host: str = "127.0.0.1", port: int = 0,
    page_port: int = 0, echo: Callable[[str], None] = print,
) -> int:  # fmt: skip
    """``hitl-app replay FILE --view``: serve the replay view until Ctrl-C or SIGTERM."""
    import signal

    if overrides:
        echo(f"re-running the log with {' '.join(overrides)} (the what-if) ...")
    rec = Recording.read(path, overrides)
    view = ReplayView(rec, host=host, port=port, page_port=page_port)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        url = await view.start()
        wi = rec.whatif
        echo(f"replay view  {url}")
        echo(
            f"  {rec.title()}: {len(rec)} ticks ({rec.duration_s:.1f} s), {len(rec.events)}"
            f" events, ended: {rec.end_reason}"
        )
        if wi is not None:
            s = wi["summary"]
            echo(
                f"  what-if {' '.join(wi['set'])}: RMSE d_m {s['rmse']:.4g} m (logged"
                f" {s['rmse_logged']:.4g} m); its K_a and tip are drawn beside the logged ones"
            )
        echo("  open the link in a browser; Ctrl-C stops")
        try:
            await stop.wait()
        finally:
            await view.stop()

    try:
        asyncio.run(main())
    except OSError as err:
        raise HitlError(f"replay view: {err}") from None
    return 0
