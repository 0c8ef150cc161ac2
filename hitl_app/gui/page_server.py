"""The page server: the participant's wrapper page, its static files and the page's websocket.

viser serves no custom routes and runs no ``<script>`` from ``add_html``, and the Gamepad API
needs a page of our own. So a small :mod:`websockets` server on the session's asyncio loop
serves ``static/`` over plain HTTP (``process_request``) and one websocket at ``/ws``:

- ``GET /<token>/`` is ``static/participant.html``: it holds the viser participant view in an
  ``<iframe allow="gamepad">`` and loads ``static/page.js``; the response sets the
  participant's token as a cookie, which the page's later requests carry;
- ``GET /config.json`` tells the page the viser port and the view's path (with the token);
- ``/ws`` is the page's websocket.

Every request passes a :class:`~hitl_app.gui.guard.Guard` first (Host one of the bound
names, a websocket's Origin this server's own, the token in the path or the cookie; only the
static scripts and ``/healthz`` are public); anything else is refused with 403.

Messages from the page, JSON objects of at most :data:`MAX_MESSAGE` bytes
(:func:`parse_message` checks them):

==============  ===========================================================================
``hello``       ``{"type": "hello", "page": str}``, on (re)connect
``gamepad``     ``{"type": "gamepad", "axes": [number...], "buttons": [number...], "id": str}``
``keys``        ``{"type": "keys", "value": -1 | 0 | 1}`` (arrow keys left / none / right,
                sent at each press and release, repeated every 0.1 s while held)
``slider``      ``{"type": "slider", "value": number}`` (the page's slider, right positive,
                device units ``[-full_scale, full_scale]``)
``ready``       ``{"type": "ready"}`` (the participant pressed Start on the instructions)
``visibility``  ``{"type": "visibility", "hidden": bool}`` (the page's visibilitychange)
``answer``      ``{"type": "answer", "step": int, "item": str, "value": ...}`` (a
                questionnaire item answered; the value is checked against the item)
``display``     ``{"type": "display", "samples": [[seq, tick, sent, received, drawn]...],
                "fps": number, "renderer": str, "rtt_ms": number}``: the page's display
                latency, once a second (:mod:`hitl_app.session.display`)
``ping``        ``{"type": "ping", "t": number}``: answered at once with ``{"type": "pong",
                "t": ...}`` (the page's round trip)
==============  ===========================================================================

``gamepad``, ``keys`` and ``slider`` carry ``seq``, the page's number of the input change
(a new one each time the value changes; repeats keep it).

From the server: ``{"type": "device", "device": str}``, the session's input device, on
connect and whenever a session starts or ends; ``{"type": "page", ...}``, what the page
shows (:meth:`hitl_app.gui.participant.ParticipantView.page_state`: label, screen, device,
slider settings); ``{"type": "dev", "d_m": number | null, "off_road": bool}``, the readout;
``{"type": "role", "role": "watcher"}``: a newer page with the link took the participant's
role, this one only watches. Each socket's messages wait in a bounded queue
(:mod:`hitl_app.gui.sendqueue`): a page that does not read loses its oldest readouts and
holds up nobody else.
``{"type": "hint", "text": str}``, another device than the session's was used (shown 4 s).
``GET /view`` is the scene's frame: viser's client without its panel (:mod:`hitl_app.gui.
viewer`); the page holds it with ``pointer-events: none``, so the keys and the pointer stay
with the page.

A value that is not a finite number is not malformed: it goes to the input, which drops and
flags it. A malformed message (not JSON, not an object, an unknown type, a field of the wrong
kind) closes that socket only, with code 1008 and the reason; the server runs on.
"""

from __future__ import annotations

import asyncio
import http
import json
import mimetypes
import re
import time
import weakref
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from hitl_app.errors import HitlError, MalformedMessage
from hitl_app.gui.guard import Guard
from hitl_app.gui.sendqueue import SendQueue
from hitl_app.gui.viewer import viewer_html
from hitl_app.session.steering import STEERING_TYPES, check_message

__all__ = ["MAX_MESSAGE", "MalformedMessage", "PageServer", "parse_message", "static_dir"]

MAX_MESSAGE = 4096
#: Messages a socket may send per second (the page sends about 50: a gamepad poll every
#: 20 ms, plus keys and visibility); beyond it the latest is kept and the rest dropped.
RATE_PER_S = 100.0
BURST = 50
#: A watcher's socket that sends more than this many messages in a second is closed.
WATCHER_CLOSE_PER_S = 10 * RATE_PER_S
YIELD_EVERY = 8
_STATIC_NAME = re.compile(r"^/([A-Za-z0-9_.-]+)$")
TYPES = ("hello", *STEERING_TYPES, "ready", "visibility", "answer", "display", "ping")
_MAX_SAMPLES = 64


def static_dir() -> Path:
    """The participant page's files: ``hitl_app/static`` in an installed wheel, else the
    source checkout's top-level ``static/`` (an editable install, a worktree); a clear error
    if neither holds ``participant.html``."""
    shipped = Path(str(resources.files("hitl_app") / "static"))
    checkout = Path(__file__).resolve().parents[2] / "static"
    for d in (shipped, checkout):
        if (d / "participant.html").is_file():
            return d
    raise HitlError(
        f"static files not found: neither {shipped} nor {checkout} holds participant.html"
        " (reinstall hitl-app, or run from a source checkout)"
    )


def typed_message(text: str | bytes, types) -> dict[str, Any]:
    """A page's message as a dict with a ``type`` of ``types``, or :class:`MalformedMessage`
    saying why not (binary, too long, not JSON, not an object, an unknown type): the
    protocol's frame, for the participant's page and the replay page alike."""
    if isinstance(text, bytes):
        raise MalformedMessage("binary message; the protocol is JSON text")
    if len(text) > MAX_MESSAGE:
        raise MalformedMessage(f"message longer than {MAX_MESSAGE} bytes")
    try:
        msg = json.loads(text)
    except (ValueError, RecursionError):  # ValueError: JSONDecodeError, an integer too long
        raise MalformedMessage("not valid JSON") from None
    if not isinstance(msg, dict):
        raise MalformedMessage(f"a JSON object is expected, got {type(msg).__name__}")
    kind = msg.get("type")
    if kind not in types:
        raise MalformedMessage(f"unknown message type {kind!r}; known: {', '.join(types)}")
    return msg


def parse_message(text: str | bytes) -> dict[str, Any]:
    """One message from the page as a dict, or :class:`MalformedMessage` saying why not."""
    msg = typed_message(text, TYPES)
    kind = msg["type"]
    if kind in STEERING_TYPES:
        check_message(msg)  # the steering's own checks (hitl_app.session.steering)
    elif kind == "answer":
        if not isinstance(msg.get("step"), int) or not isinstance(msg.get("item"), str):
            raise MalformedMessage("'answer' needs an integer 'step' and a string 'item'")
        if isinstance(msg.get("value"), dict | list):
            raise MalformedMessage("an answer's 'value' must be a number, a string or null")
    elif kind == "visibility":
        if not isinstance(msg.get("hidden"), bool):
            raise MalformedMessage("'visibility' needs a boolean 'hidden'")
    elif kind == "display":
        smp = msg.get("samples", [])
        if not isinstance(smp, list) or len(smp) > _MAX_SAMPLES:
            raise MalformedMessage(f"'samples' must be a list of at most {_MAX_SAMPLES}")
        if not all(isinstance(x, list) and len(x) == 5 for x in smp):
            raise MalformedMessage("each display sample must be a list of 5 numbers")
        if not isinstance(msg.get("renderer", ""), str):
            raise MalformedMessage("'renderer' must be a string")
    return msg


class _Inbox:
    """One socket's messages: a token bucket of :data:`RATE_PER_S`; beyond it, the latest
    message waits (unparsed) for the next token and older ones are dropped, so a flood costs
    one parse per token, never a queue. A watcher's messages are counted, not parsed."""

    def __init__(self, side: PageServer, cid: int, conn: ServerConnection) -> None:
        self.side, self.cid, self.conn = side, cid, conn
        self.tokens = float(BURST)
        self.t_fill = time.perf_counter()
        self.pending: tuple[str | bytes, float] | None = None
        self.timer: asyncio.TimerHandle | None = None
        self.window_start = self.t_fill
        self.received = self.dropped = 0
        self.open = True

    def _refill(self, now: float) -> None:
        self.tokens = min(float(BURST), self.tokens + (now - self.t_fill) * RATE_PER_S)
        self.t_fill = now

    def _account(self, now: float) -> None:
        if now - self.window_start >= 1.0:
            if self.dropped:
                self.side.flood_drops += self.dropped
                self.side.on_flood(self.cid, self.dropped, self.received)
            self.window_start, self.received, self.dropped = now, 0, 0

    def receive(self, text: str | bytes, now: float) -> str | None:
        """One message arrived; the reason to close the socket, or None."""
        self._account(now)
        self.received += 1
        if not self.side.listens(self.cid):  # a watcher: nothing it says is read
            self.dropped += 1
            return "too many messages" if self.received > WATCHER_CLOSE_PER_S else None
        self._refill(now)
        if self.tokens >= 1.0 and self.pending is None:
            self.tokens -= 1.0
            return self.side._deliver(self.cid, text, now)
        if self.pending is not None:
            self.dropped += 1  # the one waiting is older: the newest is kept
        self.pending = (text, now)
        if self.timer is None:
            wait = max(0.0, (1.0 - self.tokens) / RATE_PER_S)
            self.timer = asyncio.get_running_loop().call_later(wait, self._flush)
        return None

    def _flush(self) -> None:
        self.timer = None
        if self.pending is None or not self.open:
            return
        now = time.perf_counter()
        self._refill(now)
        text, t_rx = self.pending
        self.pending = None
        self.tokens = max(0.0, self.tokens - 1.0)
        refusal = self.side._deliver(self.cid, text, t_rx)
        if refusal is not None:
            self.side._spawn(self.conn.close(1008, refusal[:100]))

    def close(self) -> None:
        self.open = False
        if self.timer is not None:
            self.timer.cancel()
        self._account(float("inf"))


class PageServer:
    """HTTP for ``static/`` plus the ``/ws`` websocket, on the running asyncio loop.

    Parameters
    ----------
    viser_port : callable () -> int
        Port of the participant's viser server (for ``/config.json``).
    guard : Guard
        Who may connect (:mod:`hitl_app.gui.guard`); its tokens' roles reach ``on_connect``.
    on_connect : callable (cid, token_role) -> str
        A websocket opened with the token of ``token_role``; returns the connection's role
        (``participant`` or ``watcher``).
    on_disconnect : callable (cid) -> None
    on_message : callable (cid, message: dict, t_received: float) -> None
        A valid message; ``t_received`` on :func:`time.perf_counter`'s time base.
    on_malformed : callable (cid, reason: str) -> None
        A malformed message; the socket is closed after this call.
    root : Path, optional
        The static folder (default :func:`static_dir`).
    view_path : str, optional
        The participant view's path (its token), for ``/config.json``.
    listens : callable (cid) -> bool, optional
        Whether the messages of socket ``cid`` are read at all (a watcher's are not: they
        are counted and dropped unparsed).
    on_flood : callable (cid, dropped, received) -> None, optional
        Once a second while socket ``cid`` sends more than :data:`RATE_PER_S` messages a
        second: how many it sent and how many were dropped (the latest is kept).
    index : str, optional
        The page served at ``/`` (another page of the same folder: the replay view's).
    routes : dict of path to (body, content type), optional
        More documents behind the guard (the replay view's ``/replay.json``).
    parse : callable (text) -> dict, optional
        The check of the page's messages (default :func:`parse_message`; it raises
        :class:`MalformedMessage`).
    """

    def __init__(
        self,
        *,
        viser_port: Callable[[], int],
        guard: Guard,
        on_connect: Callable[[int, str], str],
        on_disconnect: Callable[[int], None],
        on_message: Callable[[int, dict, float], None],
        on_malformed: Callable[[int, str], None],
        root: Path | None = None,
        view_path: str = "/",
        listens: Callable[[int], bool] = lambda cid: True,
        on_flood: Callable[[int, int, int], None] = lambda cid, dropped, received: None,
        index: str = "participant.html",
        routes: dict[str, tuple[bytes, str]] | None = None,
        parse: Callable[[str | bytes], dict[str, Any]] | None = None,
    ) -> None:
        self.root = root if root is not None else static_dir()
        self.index = index
        self.routes = dict(routes or {})
        self._parse = parse or parse_message
        self._viser_port = viser_port
        self.guard = guard
        self.view_path = view_path
        self.listens = listens
        self.on_flood = on_flood
        # accepted handshakes -> the role of their token
        self._roles: weakref.WeakKeyDictionary[ServerConnection, str] = weakref.WeakKeyDictionary()
        self.on_connect = on_connect
        self.on_disconnect = on_disconnect
        self.on_message = on_message
        self.on_malformed = on_malformed
        self._server: Server | None = None
        self.port: int | None = None
        self.host: str | None = None
        self._next_id = 1
        self._tasks: set[asyncio.Future] = set()
        self.connections: dict[int, ServerConnection] = {}
        self.queues: dict[int, SendQueue] = {}  # each socket's bounded send queue
        self.refused = 0
        self.malformed = 0
        self.flood_drops = 0

    # ------------------------------------------------------------------ lifecycle
    async def start(self, host: str, port: int, *, tries: int = 20) -> int:
        """Bind ``host:port`` (the next ports if busy, as viser does; 0: any free port)."""
        last: OSError | None = None
        for p in [port] if port == 0 else range(port, port + tries):
            try:
                self._server = await serve(
                    self._handle,
                    host,
                    p,
                    process_request=self._process_request,
                    max_size=MAX_MESSAGE,
                    ping_interval=5,
                    ping_timeout=10,
                )
            except OSError as err:
                last = err
                continue
            self.host = host
            self.port = self._server.sockets[0].getsockname()[1]
            return self.port
        raise HitlError(f"page server: no free port from {port} on {host}: {last}")

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    # ------------------------------------------------------------------ HTTP
    @staticmethod
    def is_public(path: str) -> bool:
        """Paths served without the token: the page's scripts and styles, ``/healthz``."""
        if path == "/healthz":
            return True
        m = _STATIC_NAME.match(path)
        return bool(m) and m.group(1).rsplit(".", 1)[-1] in ("js", "css", "png", "svg", "ico")

    @staticmethod
    def _response(status: http.HTTPStatus, body: bytes, ctype: str) -> Response:
        headers = Headers(
            [
                ("Content-Type", ctype),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("X-Content-Type-Options", "nosniff"),
                ("Connection", "close"),
            ]
        )
        return Response(status.value, status.phrase, headers, body)

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        verdict = self.guard.check(request)
        if not verdict.ok:
            self.refused += 1
            return self.guard.refusal(verdict)
        path = verdict.rest
        if path == "/ws":
            if "websocket" not in request.headers.get("Upgrade", "").lower():
                return self._response(
                    http.HTTPStatus.UPGRADE_REQUIRED, b"a websocket\n", "text/plain"
                )
            self._roles[connection] = verdict.role
            return None
        if path == "/config.json":
            body = json.dumps(
                {"viser_port": self._viser_port(), "ws_path": "/ws", "view_path": self.view_path}
            ).encode()
            return self._response(http.HTTPStatus.OK, body, "application/json")
        if path == "/healthz":
            return self._response(http.HTTPStatus.OK, b"ok\n", "text/plain")
        if path == "/view":  # viser's client without its developer interface (gui/viewer.py)
            css = (self.root / "view.css").read_text(encoding="utf-8")
            probe = (self.root / "view-probe.js").read_text(encoding="utf-8")
            body = viewer_html(css, probe)
            return self._response(http.HTTPStatus.OK, body, "text/html; charset=utf-8")
        if path in self.routes:
            body, ctype = self.routes[path]
            return self._response(http.HTTPStatus.OK, body, ctype)
        name = self.index if path in ("/", "/index.html") else None
        if name is None:
            m = _STATIC_NAME.match(path)
            name = m.group(1) if m and not m.group(1).startswith(".") else None
        file = self.root / name if name else None
        if file is None or not file.is_file():
            return self._response(http.HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        ctype = mimetypes.guess_type(file.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        response = self._response(http.HTTPStatus.OK, file.read_bytes(), ctype)
        if verdict.set_cookie:  # the page's later requests (config.json, /ws) carry it
            name, value = self.guard.cookie_header(verdict.token)
            response.headers[name] = value
        return response

    # ------------------------------------------------------------------ websocket
    async def _handle(self, conn: ServerConnection) -> None:
        cid = self._next_id
        self._next_id += 1
        self.connections[cid] = conn
        self.on_connect(cid, self._roles.pop(conn, ""))
        inbox = _Inbox(self, cid, conn)
        n = 0
        try:
            async for text in conn:
                n += 1
                if n % YIELD_EVERY == 0:
                    # frames already buffered come without a pause: let the other sockets
                    # (the participant's) and the app's loop have their turn
                    await asyncio.sleep(0)
                refusal = inbox.receive(text, time.perf_counter())
                if refusal is not None:
                    await conn.close(1008, refusal[:100])
                    break
        except ConnectionClosed:
            pass
        finally:
            inbox.close()
            self.connections.pop(cid, None)
            q = self.queues.pop(cid, None)
            if q is not None:
                q.close()
            self.on_disconnect(cid)

    def _deliver(self, cid: int, text: str | bytes, t_rx: float) -> str | None:
        """Parse and hand on one message; the reason to close the socket if malformed."""
        try:
            msg = self._parse(text)
        except MalformedMessage as err:
            self.malformed += 1
            self.on_malformed(cid, str(err))
            return str(err)
        self.on_message(cid, msg, t_rx)
        return None

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def send_all(self, message: dict) -> None:
        """Queue a JSON message for every page, the participant's first; never waits on a
        socket (each has a bounded :class:`~hitl_app.gui.sendqueue.SendQueue`)."""
        cids = sorted(self.connections, key=lambda cid: not self.listens(cid))
        for cid in cids:
            await self.send(cid, message)

    async def send(self, cid: int, message: dict) -> None:
        """Queue a JSON message for one page (gone: nothing happens)."""
        conn = self.connections.get(cid)
        if conn is None:
            return
        q = self.queues.get(cid)
        if q is None:
            q = self.queues[cid] = SendQueue(conn.send)
        q.put(message)

    @property
    def send_drops(self) -> int:
        """Messages dropped for the sockets open now (their pages did not read in time)."""
        return sum(q.dropped for q in self.queues.values())
