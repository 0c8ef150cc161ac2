"""The messages between a server and its session process (:mod:`hitl_app.session.process`).

Each is a :class:`~typing.NamedTuple`: pickled as small as the plain tuple it replaces, read by
field name on both sides. Commands go from the server to the child over the pipe (input
first: :class:`Push` and :class:`Away` are applied at once, the rest after the tick), replies
come back over it, and each tick's :class:`Tick` goes over the datagram socket.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from hitl_app.config import SessionConfig
from hitl_app.log.paths import SessionIds
from hitl_app.session.snapshot import Snapshot
from hitl_app.session.steering import Steering

__all__ = [
    "Away",
    "Command",
    "Died",
    "Display",
    "Ended",
    "Event",
    "Failed",
    "InputStatus",
    "Open",
    "OpenFailed",
    "Opened",
    "Pause",
    "Push",
    "Quit",
    "Ready",
    "Reply",
    "Resume",
    "Run",
    "Stop",
    "Tick",
]


class InputStatus(NamedTuple):
    """The participant's input at the latest tick, for the console."""

    device: str
    raw: object
    u_h: float
    age_s: float | None
    flags: tuple
    accepted: int
    invalid: int
    nonfinite: int


# --------------------------------------------------------------------------- server -> child
class Open(NamedTuple):
    """Create session ``serial`` (its log file and all) as :func:`build_session` does."""

    serial: int
    config: SessionConfig
    person: bool
    ids: SessionIds
    sessions_dir: str | Path
    duration_s: float | None
    extra_metadata: dict | None


class Run(NamedTuple):
    serial: int


class Push(NamedTuple):
    """The participant's steering for session ``serial``
    (:class:`~hitl_app.session.steering.Steering`: value, device, arrival, seq)."""

    serial: int
    steering: Steering


class Display(NamedTuple):
    """The page's display latency report (:mod:`hitl_app.session.display`), to be logged."""

    serial: int
    samples: list
    fps: float | None
    renderer: str
    rtt_ms: float | None


class Away(NamedTuple):
    serial: int
    away: bool


class Pause(NamedTuple):
    serial: int
    why: str


class Resume(NamedTuple):
    serial: int
    why: str


class Stop(NamedTuple):
    serial: int
    reason: str


class Event(NamedTuple):
    serial: int
    message: str
    level: str


class Quit(NamedTuple):
    """End the child (a running session ends with ``reason``)."""

    reason: str = "stopped"


Command = Open | Run | Push | Away | Display | Pause | Resume | Stop | Event | Quit


# --------------------------------------------------------------------------- child -> server
class Ready(NamedTuple):
    pid: int


class Opened(NamedTuple):
    serial: int
    path: str
    duration_s: float


class OpenFailed(NamedTuple):
    serial: int
    why: str


class Ended(NamedTuple):
    """Session ``serial`` ran to its end: its :class:`SessionResult` fields (path as text)
    plus ``input_latency_s``."""

    serial: int
    fields: dict[str, Any]


class Failed(NamedTuple):
    """Session ``serial`` failed, or never ran: its reason."""

    serial: int
    reason: str


class Died(NamedTuple):
    """The child exited (told by the server's reader thread, not by the child)."""

    code: int | None


Reply = Ready | Opened | OpenFailed | Ended | Failed | Died


class Tick(NamedTuple):
    """A tick's snapshot of session ``serial`` and its input status (with the latency of
    the value it took in), over the datagram socket."""

    serial: int
    snapshot: Snapshot
    status: tuple[InputStatus, float | None] | None
