"""One slow page never holds another's updates; watchers are capped (loopback only).

- the page server: an older participant-token socket that never reads (a frozen tab) beside
  the real page, which counts its readouts per second while the server sends 50 a second;
- the participant view (viser): watchers beyond ``--max-watchers`` are refused with 503, a
  watcher's share-URL request builds no tunnel, a frame above the size cap closes only that
  socket, malformed frames print one throttled line.

Bounded: each test a few seconds, 127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import threading
import time

import msgspec
import pytest
import viser
import websockets

from hitl_app.gui.guard import VISER_MAX_MESSAGE, Guard
from hitl_app.gui.page_server import PageServer
from hitl_app.gui.sendqueue import MAX_QUEUED, SendQueue
from hitl_app.serve.app import ServeApp, ServeOptions

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies

PROTO = [f"viser-v{viser.__version__}"]


# --------------------------------------------------------------------------- page server
def _side_server(box: dict, ready: threading.Event) -> None:
    async def main():
        side: PageServer
        order: list[int] = []

        def connect(cid, role):
            order.append(cid)
            return "participant"

        guard = Guard(
            "page server", bind="127.0.0.1", tokens={"tok": "participant"},
            port=lambda: side.port, cookie=True,
        )  # fmt: skip
        side = PageServer(
            viser_port=lambda: 1,
            guard=guard,
            on_connect=connect,
            on_disconnect=lambda cid: None,
            on_message=lambda cid, msg, t: None,
            on_malformed=lambda cid, why: None,
            listens=lambda cid: bool(order) and cid == order[-1],  # the newest is the page
        )
        box["port"] = await side.start("127.0.0.1", 0)
        box["side"], box["loop"], box["stop"] = side, asyncio.get_running_loop(), asyncio.Event()
        ready.set()

        async def readouts():  # 50 readouts a second, each about 8 kB, to every page
            k = 0
            while not box["stop"].is_set():
                await side.send_all({"type": "dev", "d_m": k * 1e-3, "pad": "x" * 8000})
                k += 1
                await asyncio.sleep(0.02)

        task = asyncio.create_task(readouts())
        await box["stop"].wait()
        task.cancel()
        await side.stop()

    asyncio.run(main())


def _frozen_socket(port: int, path: str = "/tok/ws", proto: str = "") -> socket.socket:
    """A websocket to ``path`` that completes its handshake and then never reads."""
    import base64
    import os

    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(5)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            + (f"Sec-WebSocket-Protocol: {proto}\r\n" if proto else "")
            + f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\nOrigin: http://127.0.0.1:{port}\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)  # byte by byte: nothing after the handshake is read
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


def test_a_page_that_never_reads_does_not_delay_the_real_page():
    box: dict = {}
    ready = threading.Event()
    th = threading.Thread(target=_side_server, args=(box, ready), daemon=True)
    th.start()
    assert ready.wait(10)
    port = box["port"]
    url, origin = f"ws://127.0.0.1:{port}/tok/ws", f"http://127.0.0.1:{port}"

    async def main():
        frozen = _frozen_socket(port)  # a frozen tab: reads nothing after its handshake
        await asyncio.sleep(0.2)
        side = box["side"]
        for conn in side.connections.values():  # a congested link: a tiny send buffer
            conn.transport.get_extra_info("socket").setsockopt(
                socket.SOL_SOCKET, socket.SO_SNDBUF, 4096
            )
        per_s: list[int] = []
        async with websockets.connect(url, origin=origin) as page:
            for _ in range(4):
                n, end = 0, time.monotonic() + 1.0
                while time.monotonic() < end:
                    try:
                        msg = json.loads(await asyncio.wait_for(page.recv(), 0.2))
                    except TimeoutError:
                        continue
                    n += msg["type"] == "dev"
                per_s.append(n)
        drops = side.send_drops  # the frozen page's readouts, dropped oldest first
        frozen.close()
        return per_s, drops

    try:
        per_s, drops = asyncio.run(main())
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set)
        th.join(10)
    print(f"\nreal page's readouts per second beside a frozen page: {per_s}; {drops} dropped")
    # about 50 a second (25 at least on a loaded 2-core machine), every second, none frozen
    assert min(per_s) >= 25, per_s
    assert drops > 50  # the frozen page's queue stayed bounded: its readouts went


def _through_a_stalled_queue(queued: list[dict]) -> tuple[list[dict], int, int]:
    """Put one message that the socket holds, then ``queued`` while it holds; then let it
    go: (what was sent, in order; the queue's length while held; the drops)."""

    async def main():
        sent: list[str] = []
        stall = asyncio.Event()

        async def send(text):
            await stall.wait()
            sent.append(text)

        q = SendQueue(send)
        await asyncio.sleep(0)  # the sender waits for the first message
        q.put({"type": "other", "n": -1})
        await asyncio.sleep(0)  # ... takes it, and waits on the socket
        for m in queued:
            q.put(m)
        held, dropped = len(q), q.dropped
        stall.set()
        for _ in range(100):
            await asyncio.sleep(0)
        q.close()
        return [json.loads(t) for t in sent], held, dropped

    return asyncio.run(main())


def test_a_full_send_queue_drops_the_oldest_readout_first():
    readouts = [{"type": "dev", "n": k} for k in range(MAX_QUEUED + 5)]
    got, held, dropped = _through_a_stalled_queue([{"type": "answer-ack", "n": 0}, *readouts])
    assert held == MAX_QUEUED and dropped == 6
    assert [m["type"] for m in got[:2]] == ["other", "answer-ack"]  # not replaceable: kept
    assert [m["n"] for m in got[2:]] == list(range(6, MAX_QUEUED + 5))  # the newest readouts


def test_a_full_send_queue_keeps_the_session_s_device_and_screen_over_readouts():
    """A device message with no newer one waiting is never what a full queue drops: once
    dropped nothing sends it again, and the page would keep the last session's controls."""
    got, held, _ = _through_a_stalled_queue(
        [
            {"type": "device", "device": "none"},  # the last session's end
            {"type": "page", "screen": "end"},
            {"type": "device", "device": "slider"},  # the next session's start
            {"type": "page", "screen": None},
            *({"type": "dev", "n": k} for k in range(MAX_QUEUED + 5)),
        ]
    )
    assert held == MAX_QUEUED
    states = [(m["type"], m.get("device", m.get("screen"))) for m in got if m["type"] != "dev"]
    # the superseded device and screen went first, then the oldest readouts
    assert states == [("other", None), ("device", "slider"), ("page", None)], states
    assert [m["n"] for m in got if m["type"] == "dev"] == list(range(7, MAX_QUEUED + 5))


# --------------------------------------------------------------------------- viser
@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = ServeApp(
        ServeOptions(
            port=0, console_port=0, page_port=0, sessions_dir=tmp_path_factory.mktemp("s"),
            autostart=False, in_process=True, max_watchers=2,
        )
    )  # fmt: skip
    th = a.run_in_thread()
    yield a
    a.stop_threadsafe("tests done")
    th.join(15)


def _view(app, role="view"):
    port = app.participant.server.get_port()
    return f"ws://127.0.0.1:{port}/{app.tokens[role]}", f"http://127.0.0.1:{port}"


def _camera() -> bytes:
    return msgspec.msgpack.encode(
        {
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0],
            "position": [0.0, 0.0, 5.0], "fov": 1.0, "near": 0.01, "far": 100.0,
            "image_height": 600, "image_width": 800, "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0],
        }
    )  # fmt: skip


async def _first_frame(ws) -> int:
    return len(await asyncio.wait_for(ws.recv(), 5))


async def _read_until_closed(ws) -> None:
    with contextlib.suppress(websockets.ConnectionClosed):
        async for _ in ws:
            pass


def test_no_role_can_open_the_share_tunnel(app, monkeypatch):
    """A ShareUrlRequest from a watcher, the participant and the console: no tunnel is
    built (a counting stub stands in for viser's ViserTunnel), every socket stays usable."""
    import viser._viser as viser_module

    built: list[tuple] = []

    class Tunnel:
        def __init__(self, *args, **kwargs):
            built.append(args)

        def get_status(self):
            return "failed"

        def __getattr__(self, name):
            return lambda *a, **k: (lambda f: f) if name.startswith("on_") else None

    monkeypatch.setattr(viser_module, "ViserTunnel", Tunnel)
    request = msgspec.msgpack.encode({"type": "ShareUrlRequest"})
    cport = app.console.server.get_port()
    targets = [
        _view(app, "view"),
        _view(app, "participant"),
        (f"ws://127.0.0.1:{cport}/{app.tokens['console']}", f"http://127.0.0.1:{cport}"),
    ]

    async def main():
        sizes = []
        for url, origin in targets:
            async with websockets.connect(url, origin=origin, subprotocols=PROTO) as ws:
                await _first_frame(ws)
                for _ in range(3):
                    await ws.send(request)
                await asyncio.sleep(0.5)
                await ws.send(msgspec.msgpack.encode({"type": "ShareUrlDisconnect"}))
                await ws.ping()  # the socket still answers
                sizes.append(ws.state.name)
        return sizes

    states = asyncio.run(main())
    assert states == ["OPEN"] * 3
    assert built == []
    with pytest.raises(Exception, match="never opens"):
        app.participant.server.request_share_url()
    # the stub does count: a bare viser server (no guard) builds one at the first request
    bare = viser.ViserServer(port=0, verbose=False)
    try:
        bare.request_share_url(verbose=False)
    finally:
        bare.stop()
    assert len(built) == 1 and built[0][0] == "share.viser.studio"


def test_watchers_beyond_the_cap_are_refused_and_the_participant_is_not(app):
    async def main():
        url, origin = _view(app, "view")
        open_ = []
        statuses = []
        for _ in range(4):
            try:
                ws = await websockets.connect(url, origin=origin, subprotocols=PROTO)
                await _first_frame(ws)
                open_.append(ws)
                statuses.append(101)
            except websockets.exceptions.InvalidStatus as err:
                statuses.append(err.response.status_code)
        purl, porigin = _view(app, "participant")
        async with websockets.connect(purl, origin=porigin, subprotocols=PROTO) as ws:
            statuses.append(101 if await _first_frame(ws) else 0)
        await open_[0].close()
        await asyncio.sleep(0.3)
        ws = await websockets.connect(url, origin=origin, subprotocols=PROTO)  # room again
        statuses.append(101 if await _first_frame(ws) else 0)
        open_.append(ws)
        for w in open_[1:]:
            await w.close()
        return statuses

    assert asyncio.run(main()) == [101, 101, 503, 503, 101, 101]
    assert app.guards["view"].watchers_refused == 2


def test_a_frame_over_the_size_cap_closes_only_that_socket(app):
    async def main():
        url, origin = _view(app, "view")
        async with websockets.connect(url, origin=origin, subprotocols=PROTO) as other:
            await _first_frame(other)
            ws = await websockets.connect(url, origin=origin, subprotocols=PROTO, max_size=None)
            await _first_frame(ws)
            t0 = time.perf_counter()
            try:
                await ws.send(b"\x81" + b"\x00" * (5 * VISER_MAX_MESSAGE))
                await asyncio.wait_for(ws.wait_closed(), 5)
            except websockets.exceptions.ConnectionClosed:
                pass
            code = ws.close_code
            took = time.perf_counter() - t0
            await other.ping()
            return code, took, other.state.name

    code, took, other = asyncio.run(main())
    assert code == 1009 and took < 2.0  # "message too big", before viser parses anything
    assert other == "OPEN"


def test_malformed_viser_frames_print_one_line_not_a_traceback_each(app, caplog):
    from hitl_app.gui import guard

    guard.HANDLER_ERRORS.last = -float("inf")
    lines: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            lines.append(record)

    keep = Keep()
    log = logging.getLogger("websockets.server")
    log.addHandler(keep)

    async def main():
        url, origin = _view(app, "participant")
        codes = []
        for _ in range(8):
            async with websockets.connect(url, origin=origin, subprotocols=PROTO) as ws:
                await _first_frame(ws)
                await ws.send(b"\x00not msgpack")
                # read on while waiting for the close: a client that stops reading is closed
                # by the send bound (VISER_SEND_TIMEOUT_S) instead, 5 s later
                try:
                    await asyncio.wait_for(_read_until_closed(ws), 5)
                except TimeoutError:
                    pass
                codes.append(ws.close_code)
        return codes

    t0 = time.monotonic()
    try:
        codes = asyncio.run(main())
        time.sleep(0.3)
    finally:
        log.removeHandler(keep)
    elapsed = time.monotonic() - t0
    failed = [r for r in lines if "viser connection was closed" in r.getMessage()]
    # one line per throttle window, however long the 20 reconnects took (each waits for
    # viser to act on its frame), never a traceback
    windows = 1 + int(elapsed // guard.HANDLER_ERROR_EVERY_S)
    assert 1 <= len(failed) <= windows < 8, ([r.getMessage() for r in lines], elapsed)
    assert all(r.exc_info is None and "DecodeError" in r.getMessage() for r in failed)
    assert guard.HANDLER_ERRORS.seen >= 8
    # each socket was closed by viser's handler on its frame (1011), none left for our 5 s:
    # a producer whose cancel was lost (the send bound's wait_for) held 3 of 20 past it
    assert codes == [1011] * 8, codes


def test_watchers_connecting_make_one_note_and_a_displaced_page_is_told(app):
    from hitl_app.serve.routing import WATCHER_NOTE_EVERY_S

    before = len(app.conductor.state.notes)
    sport = app.side.port
    side_url = f"ws://127.0.0.1:{sport}/{app.tokens['participant']}/ws"
    side_origin = f"http://127.0.0.1:{sport}"

    async def main():
        url, origin = _view(app, "view")
        for _ in range(3):  # two watchers come and go, three times
            a = await websockets.connect(url, origin=origin, subprotocols=PROTO)
            b = await websockets.connect(url, origin=origin, subprotocols=PROTO)
            for ws in (a, b):
                await _first_frame(ws)
                await ws.send(_camera())  # viser counts a client from its first camera on
            await asyncio.sleep(0.3)
            await a.close()
            await b.close()
        await asyncio.sleep(WATCHER_NOTE_EVERY_S + 0.8)
        # a second participant page: the first one's socket is told it only watches
        first = await websockets.connect(side_url, origin=side_origin)
        await asyncio.sleep(0.3)
        second = await websockets.connect(side_url, origin=side_origin)
        told = None
        end = time.monotonic() + 5
        while time.monotonic() < end and told is None:
            msg = json.loads(await asyncio.wait_for(first.recv(), 5))
            told = msg if msg["type"] == "role" else None
        await first.close()
        await second.close()
        return told

    told = asyncio.run(main())
    assert told == {"type": "role", "role": "watcher"}
    notes = app.conductor.state.notes[before:]
    watcher_notes = [n for n in notes if "watchers" in n and "connected" in n]
    assert 1 <= len(watcher_notes) <= 2, notes  # six connects, not six notes (nor twelve)
    assert sum(int(n.split("watchers ")[1].split()[0]) for n in watcher_notes) == 6
    assert any("only watches now" in n for n in notes)


async def _drain(ws) -> None:
    """Read and drop a socket's frames until it closes."""
    try:
        async for _ in ws:
            pass
    except websockets.ConnectionClosed:
        pass


def test_sighup_ends_serve_through_its_shutdown_path(tmp_path):
    """A session runs (a raw viser client with the participant's link, Start from the side
    socket); SIGHUP then ends it as SIGTERM does: the log's end says why, the summary line
    prints, exit 0 (not killed by the signal)."""
    import os
    import re
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from hitl_app.log.reader import read_session

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-m", "hitl_app", "serve", "--port", "0", "--console-port", "0",
         "--page-port", "0", "--duration", "60", "--set", "live.countdown_s=0", "--pilot",
         "--sessions", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        m = re.search(
            r"http://localhost:(\d+)/([^/\s]+)/.*view only: http://localhost:(\d+)/", line
        )
        assert m, line
        page_port, token, view_port = int(m.group(1)), m.group(2), int(m.group(3))

        async def participant():
            vurl = f"ws://127.0.0.1:{view_port}/{token}"
            async with websockets.connect(
                vurl, origin=f"http://127.0.0.1:{view_port}", subprotocols=PROTO
            ) as view:
                await _first_frame(view)
                await view.send(_camera())
                async with websockets.connect(
                    f"ws://127.0.0.1:{page_port}/{token}/ws",
                    origin=f"http://127.0.0.1:{page_port}",
                ) as side:
                    # both sockets read as a page reads them: a client that leaves the
                    # server's frames unread holds up its close handshake (10 s a socket)
                    drains = [asyncio.create_task(_drain(ws)) for ws in (view, side)]
                    await asyncio.sleep(1.0)
                    await side.send(json.dumps({"type": "ready"}))
                    end = time.monotonic() + 30
                    while time.monotonic() < end and not list(tmp_path.glob("*.mcap")):
                        await asyncio.sleep(0.2)
                    await asyncio.sleep(2.0)  # some ticks on disk
                    proc.send_signal(signal.SIGHUP)
                    out = await asyncio.to_thread(proc.communicate, timeout=30)
                    for d in drains:
                        d.cancel()
                    return out

        out, err = asyncio.run(participant())
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, (proc.returncode, err[-2000:])
    assert "session stopped by SIGHUP" in out, out
    (log,) = tmp_path.glob("*.mcap")
    assert read_session(log).end["reason"] == "stopped by SIGHUP"


def test_a_viser_watcher_that_never_reads_is_closed_and_the_others_go_on(app):
    """viser sends to each client from its own task; one that takes nothing (its first
    frame, the scene's backlog, never drains) is closed after VISER_SEND_TIMEOUT_S."""
    import numpy as np

    from hitl_app.gui.guard import VISER_SEND_TIMEOUT_S

    before = set(app.conductor.state.notes)
    port = app.participant.server.get_port()
    frozen = _frozen_socket(port, f"/{app.tokens['view']}", PROTO[0])
    cloud = np.random.default_rng(0).random((100_000, 3), dtype=np.float32)  # 1.2 MB a frame
    scene = app.participant.server.scene

    async def main():
        url, origin = _view(app, "participant")
        per_s = []
        async with websockets.connect(url, origin=origin, subprotocols=PROTO) as ws:
            await _first_frame(ws)
            for _ in range(int(VISER_SEND_TIMEOUT_S) + 3):
                n, end = 0, time.monotonic() + 1.0
                while time.monotonic() < end:
                    await asyncio.to_thread(
                        scene.add_point_cloud, "/hardening/probe", cloud + n, (255, 0, 0)
                    )
                    try:
                        await asyncio.wait_for(ws.recv(), 0.2)
                        n += 1
                    except TimeoutError:
                        pass
                per_s.append(n)
        return per_s

    try:
        per_s = asyncio.run(main())
        time.sleep(0.5)
    finally:
        frozen.close()
    scene.remove_by_name("/hardening/probe")
    notes = [n for n in app.conductor.state.notes if n not in before]
    print(f"\nthe participant's frames per second beside a frozen watcher: {per_s}")
    assert min(per_s) >= 3, per_s  # frames every second, none held up by the frozen one
    assert any("viser socket (watcher) closed" in n for n in notes), notes


def test_a_displaced_viser_view_is_told_it_only_watches(app):
    url, origin = _view(app, "participant")

    async def main():
        first = await websockets.connect(url, origin=origin, subprotocols=PROTO)
        await _first_frame(first)
        await first.send(_camera())
        end = time.monotonic() + 5
        while app.presence.view.participant is None and time.monotonic() < end:
            await asyncio.sleep(0.05)
        was = app.presence.view.participant
        second = await websockets.connect(url, origin=origin, subprotocols=PROTO)
        await _first_frame(second)
        await second.send(_camera())
        end = time.monotonic() + 5
        while time.monotonic() < end and not app.participant._client_gui.get(was):
            await asyncio.sleep(0.05)
        told = list(app.participant._client_gui.get(was, []))
        now = app.presence.view.participant
        await first.close()
        await second.close()
        return was, now, told

    was, now, told = asyncio.run(main())
    assert was is not None and now != was
    assert len(told) == 1 and "watching now" in told[0].content


def test_fifty_frozen_watchers_do_not_starve_the_participants_view(tmp_path):
    """The finding: 50 watcher sockets that never read took the participant's view from 50
    frames a second to 8-20. Now 4 are admitted (the default cap), 46 refused, and those 4
    are closed once their sends stall; the view's frames per second are counted."""
    import numpy as np

    from hitl_app.gui.guard import MAX_WATCHERS

    a = ServeApp(ServeOptions(port=0, console_port=0, page_port=0, sessions_dir=tmp_path,
                              autostart=False, in_process=True))  # fmt: skip
    th = a.run_in_thread()
    port = a.participant.server.get_port()
    scene = a.participant.server.scene
    stop = threading.Event()
    cloud = np.random.default_rng(0).random((20_000, 3), dtype=np.float32)

    def updates():  # the scene changes 50 times a second (240 kB each)
        k = 0
        while not stop.is_set():
            scene.add_point_cloud("/m/cloud", cloud + (k % 7), (255, 0, 0))
            k += 1
            time.sleep(0.02)

    async def frames(seconds: int) -> list[int]:
        url, origin = f"ws://127.0.0.1:{port}/{a.tokens['participant']}", f"http://127.0.0.1:{port}"
        async with websockets.connect(url, origin=origin, subprotocols=PROTO) as ws:
            await _first_frame(ws)
            await ws.send(_camera())
            out = []
            for _ in range(seconds):
                n, end = 0, time.monotonic() + 1
                while time.monotonic() < end:
                    try:
                        await asyncio.wait_for(ws.recv(), 0.2)
                        n += 1
                    except TimeoutError:
                        pass
                out.append(n)
            return out

    held: list[socket.socket] = []
    refused = 0
    updater = threading.Thread(target=updates, daemon=True)
    updater.start()
    try:
        alone = asyncio.run(frames(3))
        for _ in range(50):
            try:
                held.append(_frozen_socket(port, f"/{a.tokens['view']}", PROTO[0]))
            except AssertionError:  # 503: the cap
                refused += 1
        beside = asyncio.run(frames(8))
    finally:
        stop.set()
        updater.join(5)
        for s in held:
            s.close()
        a.stop_threadsafe("test done")
        th.join(15)
    print(f"\nparticipant view frames/s alone {alone}; beside {len(held)} frozen watchers"
          f" ({refused} refused): {beside}")  # fmt: skip
    assert len(held) == MAX_WATCHERS and refused == 50 - MAX_WATCHERS
    assert min(beside) >= 20, (alone, beside)  # never the 0-6 of the finding
