"""``--scheduler``: a Dask scheduler's address, checked, and a connection with a deadline.

``distributed.Client(address, timeout="10s")`` bounds only parts of its start: a listener
that accepts and never answers, or an HTTP server, held ``sweep`` and ``study simulate``
for minutes; a garbage reply or one announcing a 1 TiB frame ended in a traceback.
:func:`connect` checks the address (``tcp://host:port`` only), opens a plain TCP connection
first (a refused port is one line at once) and then starts the client on a thread of its own
with a deadline around the whole start: past it, or on any error, one line names the address
and why, and the command exits 2.
"""

from __future__ import annotations

import re
import socket
import threading

from hitl_app.errors import ConfigError

__all__ = ["CONNECT_TIMEOUT_S", "add_scheduler_timeout", "check_address", "connect"]

#: The whole client start (handshake, identity, worker list) must end within this.
CONNECT_TIMEOUT_S = 10.0
_ADDRESS = re.compile(r"^tcp://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252})):(\d{1,5})$")


def add_scheduler_timeout(parser) -> None:
    """The command line's ``--scheduler-timeout SECONDS`` (beside ``--scheduler``)."""
    parser.add_argument(
        "--scheduler-timeout",
        type=float,
        metavar="SECONDS",
        default=CONNECT_TIMEOUT_S,
        help=f"how long the start at --scheduler may take (default {CONNECT_TIMEOUT_S:g} s)",
    )


def check_address(address: str) -> tuple[str, int]:
    """(host, port) of a ``tcp://host:port`` address; :class:`ConfigError` (one line) if it
    is not one (empty, another scheme, no port, a port out of 1..65535)."""
    m = _ADDRESS.match(address)
    port = int(m.group(2)) if m else 0
    if not m or not 1 <= port <= 65535:
        raise ConfigError(
            f"--scheduler {address!r} is not a scheduler address: use tcp://HOST:PORT"
            " (for example tcp://127.0.0.1:8786); leave the option out to run here"
        )
    host = m.group(1)
    return (host[1:-1] if host.startswith("[") else host), port


def connect(address: str, *, timeout_s: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` to the scheduler at ``address``, started within
    ``timeout_s`` seconds; :class:`ConfigError` (one line) otherwise. ``inproc://``
    addresses (a ``LocalCluster(processes=False)`` of this process) skip the address check;
    the command line accepts ``tcp://`` only."""
    if not address.startswith("inproc://"):  # a scheduler of this process (tests) aside
        host, port = check_address(address)
        try:
            socket.create_connection((host, port), timeout=min(timeout_s, 5.0)).close()
        except OSError as err:
            raise ConfigError(
                f"--scheduler {address}: cannot connect: {err.strerror or err}"
            ) from None
    box: dict = {}

    def start() -> None:
        from distributed import Client

        try:
            box["client"] = Client(address, timeout=f"{timeout_s}s")
        except BaseException as err:  # noqa: BLE001 - reported as one line below
            box["error"] = err

    th = threading.Thread(target=start, name="hitl-scheduler-connect", daemon=True)
    th.start()
    th.join(timeout_s + 1.0)  # the deadline holds whatever the client's own timeouts do
    if th.is_alive():
        raise ConfigError(
            f"--scheduler {address}: no answer within {timeout_s:g} s (is it a Dask scheduler?)"
        )
    err = box.get("error")
    if err is not None:
        why = str(err).strip().splitlines()[0][:160] if str(err).strip() else ""
        raise ConfigError(
            f"--scheduler {address}: cannot connect: {type(err).__name__}"
            + (f": {why}" if why else "")
        )
    return box["client"]
