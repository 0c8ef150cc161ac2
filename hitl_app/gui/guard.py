"""Who may talk to serve's three servers: the origin, the Host header and a secret token.

viser checks no ``Origin`` and has no credential, so any page open in the same browser (or any
local process) could drive the console. Every websocket handshake and every HTTP request to
the console, the participant view and the page server passes :class:`Guard` first:

- ``Host`` must be one of the names serve bound (:func:`allowed_hosts`) with the server's own
  port: a DNS-rebinding page (``Host: evil.example:8081``) is refused;
- a websocket's ``Origin`` must be the server's own (``http://`` + that ``Host``): a page of
  another origin cannot even open the socket;
- a secret token must come with it, either as the first path segment (``/<token>/``: the
  viser client opens its websocket at the page's path, so the printed URL carries it into
  the socket) or, on the page server, as a cookie that the wrapper page's URL sets (the page
  then fetches ``/config.json`` and opens ``/ws`` with it). Each token names a role:
  the console's, the participant's, a watcher's (view only).

Refusals are HTTP 403 with a one-line reason and counted; nothing else is read from the
request. viser has no hook for any of this, so :func:`guard_viser` wraps the
``process_request`` of the :class:`websockets.asyncio.server.Server` viser runs (found by
its listening port) and then drops any connection made before the guard was in place;
if viser's internals ever change so that the server cannot be found, serve refuses to start
rather than run unguarded.

Past the handshake, :func:`guard_viser` also takes viser's share-URL handlers off (no role can
make serve open viser's outbound share tunnel), caps the watchers of the participant view
(:data:`MAX_WATCHERS`, 503 beyond), closes a socket whose frame exceeds
:data:`VISER_MAX_MESSAGE` before reading it, closes a client whose sends do not drain within
:data:`VISER_SEND_TIMEOUT_S`, and folds the traceback websockets logs for each malformed
frame into one line every :data:`HANDLER_ERROR_EVERY_S` seconds.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import hmac
import http
import ipaddress
import logging
import secrets
import socket
import threading
import time
import weakref
from collections.abc import Callable

from websockets.asyncio.server import Server, ServerConnection
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosedError
from websockets.http11 import Request, Response

from hitl_app.errors import HitlError

__all__ = [
    "Guard",
    "MAX_WATCHERS",
    "RecvLimit",
    "ShareRefused",
    "check_address",
    "Verdict",
    "allowed_hosts",
    "guard_viser",
    "is_local",
    "new_token",
    "refuse_share_url",
]

LOCAL_NAMES = frozenset({"localhost", "127.0.0.1", "[::1]"})
_WILDCARD = frozenset({"", "0.0.0.0", "::"})


def new_token() -> str:
    """A fresh secret: 32 URL-safe characters (192 bits)."""
    return secrets.token_urlsafe(24)


def is_local(host: str) -> bool:
    """Whether binding ``host`` keeps a server on this machine (loopback only)."""
    if host in ("localhost", "127.0.0.1", "::1"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_address(host: str, port: int, *, host_flag: str, port_flag: str) -> None:
    """:class:`HitlError` (one line) unless ``host:port`` can be served: a port in 0..65535
    (0: any free one) and a host name that resolves to an address of this machine."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise HitlError(f"{port_flag} {port!r} is not a port: use 1 to 65535 (0: any free one)")
    try:
        infos = socket.getaddrinfo(
            host or None, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )
    except (socket.gaierror, UnicodeError, ValueError) as err:
        why = err.strerror if isinstance(err, socket.gaierror) and err.strerror else err
        raise HitlError(f"{host_flag} {host!r} does not resolve: {why}") from None
    last: OSError | None = None
    for family, kind, proto, _, addr in infos:
        try:
            with socket.socket(family, kind, proto) as probe:
                probe.bind((addr[0], 0, *addr[2:]))
            return
        except OSError as err:
            last = err
    reason = last.strerror if last is not None and last.strerror else last
    raise HitlError(f"{host_flag} {host!r} is not an address of this machine: {reason}")


def _is_ip_literal(name: str) -> bool:
    name = name[1:-1] if name.startswith("[") and name.endswith("]") else name
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def allowed_hosts(bind: str) -> Callable[[str], bool]:
    """The test a ``Host`` name (without port, lower case) must pass for a server bound to
    ``bind``: the loopback names for a loopback bind; the bound name itself; for a wildcard
    bind (``0.0.0.0``) also this machine's names and any IP literal (DNS rebinding needs a
    domain name, an address cannot be rebound)."""
    names = set(LOCAL_NAMES) if is_local(bind) or bind in _WILDCARD else set()
    b = bind.lower()
    if b not in _WILDCARD:
        names.add(f"[{b}]" if ":" in b else b)
    wildcard = bind in _WILDCARD
    if wildcard:
        for n in (socket.gethostname(), socket.getfqdn()):
            if n:
                names.update({n.lower(), n.lower() + ".local"})

    def ok(name: str) -> bool:
        return name in names or (wildcard and _is_ip_literal(name))

    return ok


def _split_host(host: str) -> tuple[str, str] | None:
    """``name:port`` (``[v6]:port``) -> (name, port); None when malformed."""
    name, sep, port = host.rpartition(":")
    if not sep or not name or not port.isdigit():
        return None
    if name.startswith("[") != name.endswith("]"):
        return None
    return name.lower(), port


@dataclasses.dataclass(frozen=True)
class Verdict:
    """What :meth:`Guard.check` found: a ``role`` (allowed) or a ``reason`` (refused)."""

    role: str | None = None
    reason: str = ""
    rest: str = "/"  # the path after the token (what the server itself should see)
    set_cookie: bool = False  # the token came in the path of a page: give it as a cookie
    token: str = ""  # the token, when it came in the path

    @property
    def ok(self) -> bool:
        return self.role is not None


class Guard:
    """Host, Origin and token check for one server (see the module docstring).

    Parameters
    ----------
    name : str
        The server's name, for refusals ("console", "participant view", "page server").
    bind : str
        The address the server was bound to (what Host may name, :func:`allowed_hosts`).
    tokens : dict of str to str
        Each token's role.
    port : callable () -> int
        The server's port (known once it is bound).
    cookie : bool, optional
        Accept the token as a cookie too (the page server: the wrapper page's requests).
    public : callable (path) -> bool, optional
        Paths served without a token (static code, a health check); Host is still checked.
    page_ports : callable () -> list of int, optional
        Other ports of this host whose pages may open this server's websocket (the side
        server's ``/view`` frame opens the participant view's): their origin, with a name
        that Host may name, counts as this server's own.
    hint : str, optional
        Where the links are, for a refusal of the token (default: the ones serve printed).
    """

    def __init__(
        self,
        name: str,
        *,
        bind: str,
        tokens: dict[str, str],
        port: Callable[[], int | None],
        cookie: bool = False,
        public: Callable[[str], bool] | None = None,
        page_ports: Callable[[], list[int]] | None = None,
        hint: str = "use the link serve printed",
    ) -> None:
        self.name = name
        self.hint = hint
        self._page_ports = page_ports or (lambda: [])
        self._host_ok = allowed_hosts(bind)
        self.tokens = dict(tokens)
        self._port = port
        self.cookie = cookie
        self._public = public or (lambda path: False)
        self.refused = 0
        self.watchers_refused = 0
        self.last_refusal = ""
        self._lock = threading.Lock()

    @property
    def cookie_name(self) -> str:
        return f"hitl-{self._port()}"

    def _role_of(self, token: str) -> str | None:
        for t, role in self.tokens.items():
            if hmac.compare_digest(t.encode(), token.encode()):
                return role
        return None

    def _cookie_token(self, headers: Headers) -> str:
        want = self.cookie_name + "="
        for line in headers.get_all("Cookie"):
            for part in line.split(";"):
                part = part.strip()
                if part.startswith(want):
                    return part[len(want) :]
        return ""

    def _refuse(self, reason: str) -> Verdict:
        with self._lock:
            self.refused += 1
            self.last_refusal = reason
        return Verdict(reason=reason)

    def check(self, request: Request) -> Verdict:
        """The verdict on one request (HTTP or a websocket upgrade)."""
        headers = request.headers
        hosts = headers.get_all("Host")
        if len(hosts) != 1:
            return self._refuse("exactly one Host header is needed")
        split = _split_host(hosts[0])
        if split is None or split[1] != str(self._port()) or not self._host_ok(split[0]):
            return self._refuse(f"Host {hosts[0][:80]!r} is not this server")
        upgrade = "websocket" in headers.get("Upgrade", "").lower()
        if upgrade:
            origins = headers.get_all("Origin")
            if len(origins) != 1 or not self._origin_ok(origins[0], hosts[0]):
                shown = origins[0][:80] if origins else "none"
                return self._refuse(f"Origin {shown!r} is not this server's")
        path = request.path.split("?", 1)[0]
        first, _, rest = path.lstrip("/").partition("/")
        role = self._role_of(first) if first else None
        if role is not None:
            return Verdict(
                role=role, rest="/" + rest, set_cookie=self.cookie and not upgrade, token=first
            )
        if self.cookie:
            role = self._role_of(c) if (c := self._cookie_token(headers)) else None
            if role is not None:
                return Verdict(role=role, rest=path)
        if not upgrade and self._public(path):
            return Verdict(role="public", rest=path)
        return self._refuse(f"the token is missing or wrong: {self.hint}")

    def _origin_ok(self, origin: str, host: str) -> bool:
        """The server's own origin, or a page port's of this host (``page_ports``)."""
        origin = origin.lower()
        if origin == "http://" + host.lower():
            return True
        if not origin.startswith("http://"):
            return False
        split = _split_host(origin[len("http://") :])
        ports = {str(p) for p in self._page_ports() if p}
        return split is not None and split[1] in ports and self._host_ok(split[0])

    def refusal(self, verdict: Verdict) -> Response:
        body = f"hitl_app {self.name}: refused: {verdict.reason}\n".encode()
        headers = Headers(
            [
                ("Content-Type", "text/plain; charset=utf-8"),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("Connection", "close"),
            ]
        )
        status = http.HTTPStatus.FORBIDDEN
        return Response(status.value, status.phrase, headers, body)

    def busy(self, reason: str) -> Response:
        """HTTP 503 with a one-line reason (a limit, not a refusal of the credential)."""
        body = f"hitl_app {self.name}: busy: {reason}\n".encode()
        headers = Headers(
            [
                ("Content-Type", "text/plain; charset=utf-8"),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("Connection", "close"),
            ]
        )
        status = http.HTTPStatus.SERVICE_UNAVAILABLE
        return Response(status.value, status.phrase, headers, body)

    def cookie_header(self, token: str) -> tuple[str, str]:
        """The ``Set-Cookie`` that carries ``token`` for this server's later requests."""
        return ("Set-Cookie", f"{self.cookie_name}={token}; Path=/; HttpOnly; SameSite=Strict")


def _find_websockets_server(port: int) -> Server:
    found = []
    for obj in gc.get_objects():
        if isinstance(obj, Server):
            try:
                ports = {s.getsockname()[1] for s in obj.server.sockets}
            except (AttributeError, OSError, RuntimeError):
                continue
            if port in ports:
                found.append(obj)
    if len(found) != 1:
        raise HitlError(
            f"cannot guard the viser server on port {port} ({len(found)} websockets servers"
            " found): this viser version is not supported; serve does not run unguarded"
        )
    return found[0]


#: Messages a viser client may send per second: a browser sends camera updates at its frame
#: rate (<= 60/s while dragging) and a GUI update per change; beyond this they are dropped
#: unread (viser's own messages carry no "latest value" to keep, and only a flooding socket
#: loses any). A socket that sends more than :data:`VISER_CLOSE_PER_S` in a second is closed.
VISER_RATE_PER_S = 200.0
VISER_BURST = 100
VISER_CLOSE_PER_S = 2000
#: The largest viser message a browser may send, in bytes. A camera update or a GUI value is
#: well under 1 kB; viser accepts 50 MB (for renders a script asks for, which serve never
#: does). A bigger frame is dropped before viser deserialises it (counted in the flood note).
VISER_MAX_MESSAGE = 64 * 1024
#: The most watchers (view-only links) one serve admits at once on the participant view;
#: each costs a scene serialisation per tick on the participant's server (default of
#: ``serve --max-watchers``).
MAX_WATCHERS = 4


class RecvLimit:
    """A token bucket in front of one viser connection's ``recv``: a message beyond
    :data:`VISER_RATE_PER_S` (after a burst of :data:`VISER_BURST`) is dropped before viser
    deserialises it, so a flood costs a counter, not a parse and a handler on viser's loop.
    ``on_flood(role, dropped, received)`` is called once a second while it drops."""

    def __init__(self, conn: ServerConnection, role: str,
                 on_flood: Callable[[str, int, int], None] | None = None) -> None:  # fmt: skip
        self.conn, self.role, self.on_flood = conn, role, on_flood
        self.inner = conn.recv
        self.tokens = float(VISER_BURST)
        self.t_fill = self.window_start = time.perf_counter()
        self.received = self.dropped = 0
        self.delivered = self.dropped_total = 0
        self.oversize = 0
        self.closed_for_flood = False

    def _account(self, now: float) -> None:
        if now - self.window_start >= 1.0:
            if self.dropped and self.on_flood is not None:
                try:
                    self.on_flood(self.role, self.dropped, self.received)
                except Exception:  # a report must not end the socket
                    pass
            self.window_start, self.received, self.dropped = now, 0, 0

    async def __call__(self, *args, **kwargs):
        while True:
            raw = await self.inner(*args, **kwargs)
            now = time.perf_counter()
            self._account(now)
            self.received += 1
            self.tokens = min(float(VISER_BURST),
                              self.tokens + (now - self.t_fill) * VISER_RATE_PER_S)  # fmt: skip
            self.t_fill = now
            if len(raw) > VISER_MAX_MESSAGE:  # dropped unparsed, whatever the bucket holds
                self.oversize += 1
                self.dropped += 1
                self.dropped_total += 1
                continue
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                self.delivered += 1
                return raw
            self.dropped += 1
            self.dropped_total += 1
            if self.received > VISER_CLOSE_PER_S and not self.closed_for_flood:
                self.closed_for_flood = True
                await self.conn.close(1008, "too many messages")  # the next recv raises


class ShareRefused(HitlError):
    """viser's share tunnel was asked for: serve never opens an outbound connection."""


def refuse_share_url(server) -> None:
    """Take viser's share-URL handlers off ``server``: a ``ShareUrlRequest`` from any client
    (viser answers it whatever ``show_share_button`` says) would build a
    ``ViserTunnel("share.viser.studio", port)``, an outbound connection relaying the internet
    to this port. Without a handler viser drops the message; ``request_share_url`` itself is
    replaced by one that raises, so no code path of this process opens the tunnel."""
    from viser import _messages

    try:
        handlers = server._websock_server._incoming_handlers
        kinds = (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect)
    except AttributeError:
        raise HitlError(
            "cannot take viser's share-URL handler off: this viser version is not supported;"
            " serve does not run with it"
        ) from None
    for cls in kinds:
        handlers.pop(cls, None)

    def request_share_url(*_args, **_kwargs):
        raise ShareRefused("serve never opens viser's share tunnel")

    server.request_share_url = request_share_url
    server.disconnect_share_url = lambda *_a, **_k: None


#: A viser send (one window of scene updates to one client) that has not drained within
#: this many seconds closes that client (a frozen tab, a watcher that never reads): viser's
#: updates are increments, none can be dropped without breaking the client's scene, and a
#: reconnect replays the whole state. The others never wait on it (viser sends to each
#: client from its own task); the bound is on the memory a stalled client holds.
VISER_SEND_TIMEOUT_S = 5.0


def _bounded_send(conn: ServerConnection, role: str, on_slow: Callable[[], None] | None):
    inner = conn.send
    yields = role == "watcher"

    async def send(message, *args, **kwargs):
        if yields:  # a watcher's window waits one turn: the participant's, ready too, goes first
            await asyncio.sleep(0)
        # websockets' send returns once the socket's buffer has drained below its
        # low-water mark: a send that waits longer is a client that does not read.
        # asyncio.timeout, not wait_for: Python 3.11's wait_for returns the inner result
        # when a cancel meets a send that has just finished, so the cancel is lost; viser's
        # handler, which cancels the producers when a client's frame is malformed, then
        # waited on a broadcast producer parked for the next scene update (seconds, or for
        # ever on a quiet server). It also runs the send in this task, with no task a send.
        try:
            async with asyncio.timeout(VISER_SEND_TIMEOUT_S):
                return await inner(message, *args, **kwargs)
        except TimeoutError:
            pass
        transport = conn.transport
        if on_slow is not None:  # too slow: this client is closed, nobody else waited
            try:
                on_slow()
            except Exception:  # a report must not keep the socket
                pass
        if transport is not None:
            transport.abort()
        raise ConnectionClosedError(None, None)

    return send


#: At most one line per this many seconds about viser connections that ended on an error.
HANDLER_ERROR_EVERY_S = 10.0


class _HandlerErrors(logging.Filter):
    """websockets logs "connection handler failed" with a full traceback whenever viser's
    handler raises, as it does on every malformed frame from a browser (a frame that is not
    msgpack, a message of no known type): a page reconnecting in a loop wrote thousands of
    lines. This filter turns them into one line (the error's type and start) at most every
    :data:`HANDLER_ERROR_EVERY_S` seconds, with how many were folded in."""

    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()
        self.last = -float("inf")
        self.folded = 0
        self.seen = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if record.msg != "connection handler failed":
            return True
        err = record.exc_info[1] if record.exc_info else None
        now = time.monotonic()
        with self.lock:
            self.seen += 1
            if now - self.last < HANDLER_ERROR_EVERY_S:
                self.folded += 1
                return False
            folded, self.folded, self.last = self.folded, 0, now
        what = f"{type(err).__name__}: {str(err)[:120]!r}" if err is not None else "an error"
        more = f" ({folded} more since the last line)" if folded else ""
        record.msg = f"hitl_app: a viser connection was closed on {what}{more}"
        record.args = ()
        record.exc_info = record.exc_text = None
        record.stack_info = None
        return True


HANDLER_ERRORS = _HandlerErrors()


def _throttle_handler_errors() -> None:
    log = logging.getLogger("websockets.server")
    if HANDLER_ERRORS not in log.filters:
        log.addFilter(HANDLER_ERRORS)


def guard_viser(
    server,
    guard: Guard,
    *,
    on_flood: Callable[[str, int, int], None] | None = None,
    max_watchers: int | None = None,
    on_slow: Callable[[str], None] | None = None,
) -> weakref.WeakKeyDictionary:
    """Put ``guard`` in front of a running :class:`viser.ViserServer`.

    Returns a mapping from each accepted websocket connection to its role; look a viser
    client up with :func:`role_of_client`. Requests with the token in their path reach
    viser with the path after it (``/<token>/`` serves viser's page). Each accepted
    websocket reads through a :class:`RecvLimit` (``on_flood`` reports its drops), refuses
    frames over :data:`VISER_MAX_MESSAGE` before reading them (closed, 1009) and sends
    within :data:`VISER_SEND_TIMEOUT_S` (else it is closed; ``on_slow(role)`` says so).
    ``max_watchers``: a websocket of the ``watcher`` role beyond that many open ones is
    refused (503). viser's share-URL request is refused (:func:`refuse_share_url`).
    """
    refuse_share_url(server)
    _throttle_handler_errors()
    ws = _find_websockets_server(server.get_port())
    inner = ws.process_request
    roles: weakref.WeakKeyDictionary[ServerConnection, str] = weakref.WeakKeyDictionary()
    live: weakref.WeakSet[ServerConnection] = weakref.WeakSet()

    def watchers_open() -> int:
        return sum(1 for c in list(live) if roles.get(c) == "watcher" and c.state.name != "CLOSED")

    def process_request(connection: ServerConnection, request: Request):
        verdict = guard.check(request)
        if not verdict.ok:
            return guard.refusal(verdict)
        upgrade = "websocket" in request.headers.get("Upgrade", "").lower()
        if upgrade and verdict.role == "watcher" and max_watchers is not None:
            if watchers_open() >= max_watchers:
                guard.watchers_refused += 1
                return guard.busy(f"{max_watchers} watchers are open already (the limit)")
        roles[connection] = verdict.role
        if upgrade:
            live.add(connection)
            protocol = getattr(connection, "protocol", None)
            if protocol is not None and hasattr(protocol, "max_message_size"):
                protocol.max_message_size = VISER_MAX_MESSAGE
            connection.recv = RecvLimit(connection, verdict.role, on_flood)
            role = verdict.role
            connection.send = _bounded_send(
                connection, role, (lambda: on_slow(role)) if on_slow is not None else None
            )
            return None
        if inner is None:
            return None
        return inner(connection, dataclasses.replace(request, path=verdict.rest))

    ws.process_request = process_request
    # a connection accepted before the guard was in place: closed (it reconnects, guarded)
    server._websock_server.disconnect_all_clients()
    return roles


def role_of_client(server, roles: weakref.WeakKeyDictionary, client_id: int) -> str | None:
    """The role the guard gave the websocket of viser client ``client_id`` (None: unknown)."""
    conn = server._websock_server._live_connections.get(client_id)
    return roles.get(conn) if conn is not None else None
