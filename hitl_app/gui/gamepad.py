"""The side server: the participant's wrapper page, its static files and the gamepad websocket.

viser serves no custom routes and runs no ``<script>`` from ``add_html``, and the Gamepad API
needs a page of our own. So a small :mod:`websockets` server on the session's asyncio loop
serves ``static/`` over plain HTTP (``process_request``) and one websocket at ``/ws``:

- ``GET /`` is ``static/participant.html``: it holds the viser participant view in an
  ``<iframe allow="gamepad">`` and loads ``static/gamepad.js``;
- ``GET /config.json`` tells the page the viser port;
- ``/ws`` accepts only the server's own origin (``Origin`` must be ``http://`` + the request's
  ``Host``, with this server's port); anything else is refused with 403.

Messages from the page, JSON objects of at most :data:`MAX_MESSAGE` bytes
(:func:`parse_message` checks them):

==============  ===========================================================================
``hello``       ``{"type": "hello", "page": str}``, on (re)connect
``gamepad``     ``{"type": "gamepad", "axes": [number...], "buttons": [number...], "id": str}``
``keys``        ``{"type": "keys", "value": -1 | 0 | 1}`` (arrow keys left / none / right,
                repeated every 0.1 s while held)
``slider``      ``{"type": "slider", "value": number}`` (the page's slider, right positive,
                device units ``[-full_scale, full_scale]``)
``ready``       ``{"type": "ready"}`` (the participant pressed Start on the instructions)
``visibility``  ``{"type": "visibility", "hidden": bool}`` (the page's visibilitychange)
==============  ===========================================================================

From the server: ``{"type": "device", "device": str}``, the session's input device, on
connect and whenever a session starts or ends; ``{"type": "page", ...}``, what the page
shows (:meth:`hitl_app.gui.participant.ParticipantView.page_state`: label, screen, device,
slider settings); ``{"type": "dev", "d_m": number | null, "off_road": bool}``, the readout.
``GET /view`` is the scene's frame: viser's client without its panel (:mod:`hitl_app.gui.
viewer`); the page holds it with ``pointer-events: none``, so the keys and the pointer stay
with the page.

A value that is not a finite number is not malformed: it goes to the input, which drops and
flags it. A malformed message (not JSON, not an object, an unknown type, a field of the wrong
kind) closes that socket only, with code 1008 and the reason; the server runs on.
"""

from __future__ import annotations

import http
import json
import mimetypes
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from hitl_app.errors import HitlError
from hitl_app.gui.viewer import viewer_html

__all__ = ["MAX_MESSAGE", "MalformedMessage", "SideServer", "parse_message", "static_dir"]

MAX_MESSAGE = 4096
_MAX_LIST = 32
_STATIC_NAME = re.compile(r"^/([A-Za-z0-9_.-]+)$")
TYPES = ("hello", "gamepad", "keys", "slider", "ready", "visibility")


class MalformedMessage(ValueError):
    """A websocket message that does not follow the protocol (the message says how)."""


def static_dir() -> Path:
    """The repository's ``static/`` folder (beside the package); a clear error if missing."""
    d = Path(__file__).resolve().parents[2] / "static"
    if not (d / "participant.html").is_file():
        raise HitlError(
            f"static files not found: {d}/participant.html is missing (run from a source"
            " checkout or an install that ships static/)"
        )
    return d


def _numbers(msg: dict, key: str) -> list:
    v = msg.get(key, [])
    if not isinstance(v, list) or len(v) > _MAX_LIST:
        raise MalformedMessage(f"{key!r} must be a list of at most {_MAX_LIST} values")
    return v


def parse_message(text: str | bytes) -> dict[str, Any]:
    """One message from the page as a dict, or :class:`MalformedMessage` saying why not."""
    if isinstance(text, bytes):
        raise MalformedMessage("binary message; the protocol is JSON text")
    if len(text) > MAX_MESSAGE:
        raise MalformedMessage(f"message longer than {MAX_MESSAGE} bytes")
    try:
        msg = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise MalformedMessage("not valid JSON") from None
    if not isinstance(msg, dict):
        raise MalformedMessage(f"a JSON object is expected, got {type(msg).__name__}")
    kind = msg.get("type")
    if kind not in TYPES:
        raise MalformedMessage(f"unknown message type {kind!r}; known: {', '.join(TYPES)}")
    if kind == "gamepad":
        _numbers(msg, "axes")
        _numbers(msg, "buttons")
        if not isinstance(msg.get("id", ""), str):
            raise MalformedMessage("'id' must be a string")
    elif kind in ("keys", "slider"):
        if "value" not in msg:
            raise MalformedMessage(f"{kind!r} needs a 'value'")
    elif kind == "visibility":
        if not isinstance(msg.get("hidden"), bool):
            raise MalformedMessage("'visibility' needs a boolean 'hidden'")
    return msg


class SideServer:
    """HTTP for ``static/`` plus the ``/ws`` websocket, on the running asyncio loop.

    Parameters
    ----------
    viser_port : callable () -> int
        Port of the participant's viser server (for ``/config.json``).
    on_connect : callable (cid) -> str
        A websocket opened; returns its role (``participant`` or ``watcher``).
    on_disconnect : callable (cid) -> None
    on_message : callable (cid, message: dict, t_received: float) -> None
        A valid message; ``t_received`` on :func:`time.perf_counter`'s time base.
    on_malformed : callable (cid, reason: str) -> None
        A malformed message; the socket is closed after this call.
    root : Path, optional
        The static folder (default :func:`static_dir`).
    """

    def __init__(
        self,
        *,
        viser_port: Callable[[], int],
        on_connect: Callable[[int], str],
        on_disconnect: Callable[[int], None],
        on_message: Callable[[int, dict, float], None],
        on_malformed: Callable[[int, str], None],
        root: Path | None = None,
    ) -> None:
        self.root = root if root is not None else static_dir()
        self._viser_port = viser_port
        self.on_connect = on_connect
        self.on_disconnect = on_disconnect
        self.on_message = on_message
        self.on_malformed = on_malformed
        self._server: Server | None = None
        self.port: int | None = None
        self.host: str | None = None
        self._next_id = 1
        self.connections: dict[int, ServerConnection] = {}
        self.refused = 0
        self.malformed = 0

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
        raise HitlError(f"side server: no free port from {port} on {host}: {last}")

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None

    # ------------------------------------------------------------------ HTTP
    def _origin_ok(self, request: Request) -> bool:
        origin = request.headers.get("Origin")
        host = request.headers.get("Host")
        if not origin or not host:
            return False
        if origin != f"http://{host}":
            return False
        return host.rsplit(":", 1)[-1] == str(self.port)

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
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            if not self._origin_ok(request):
                self.refused += 1
                return self._response(
                    http.HTTPStatus.FORBIDDEN, b"origin not allowed\n", "text/plain"
                )
            return None
        if path == "/config.json":
            body = json.dumps({"viser_port": self._viser_port(), "ws_path": "/ws"}).encode()
            return self._response(http.HTTPStatus.OK, body, "application/json")
        if path == "/healthz":
            return self._response(http.HTTPStatus.OK, b"ok\n", "text/plain")
        if path == "/view":  # viser's client without its developer interface (gui/viewer.py)
            css = (self.root / "view.css").read_text(encoding="utf-8")
            body = viewer_html(css)
            return self._response(http.HTTPStatus.OK, body, "text/html; charset=utf-8")
        name = "participant.html" if path in ("/", "/index.html") else None
        if name is None:
            m = _STATIC_NAME.match(path)
            name = m.group(1) if m and not m.group(1).startswith(".") else None
        file = self.root / name if name else None
        if file is None or not file.is_file():
            return self._response(http.HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        ctype = mimetypes.guess_type(file.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        return self._response(http.HTTPStatus.OK, file.read_bytes(), ctype)

    # ------------------------------------------------------------------ websocket
    async def _handle(self, conn: ServerConnection) -> None:
        cid = self._next_id
        self._next_id += 1
        self.connections[cid] = conn
        self.on_connect(cid)
        try:
            async for text in conn:
                t_rx = time.perf_counter()
                try:
                    msg = parse_message(text)
                except MalformedMessage as err:
                    self.malformed += 1
                    self.on_malformed(cid, str(err))
                    await conn.close(1008, str(err)[:100])
                    break
                self.on_message(cid, msg, t_rx)
        except ConnectionClosed:
            pass
        finally:
            self.connections.pop(cid, None)
            self.on_disconnect(cid)

    async def send_all(self, message: dict) -> None:
        """Send a JSON message to every page."""
        for cid in list(self.connections):
            await self.send(cid, message)

    async def send(self, cid: int, message: dict) -> None:
        """Send a JSON message to one page (gone: nothing happens)."""
        conn = self.connections.get(cid)
        if conn is not None:
            try:
                await conn.send(json.dumps(message))
            except ConnectionClosed:
                pass
