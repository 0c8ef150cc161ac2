"""The session log: one crash-safe MCAP file per session, written by a background thread.

A session log is an MCAP file with JSON messages (``message_encoding="json"``), one
``jsonschema`` schema per channel, zstd-compressed chunks, and this layout
(``LAYOUT_VERSION = "hitl_app.session/1"``):

- metadata ``hitl_app.session``: study, participant, session, condition, seed, package
  versions, start time (ISO and ns), ``layout``; written and flushed at open;
- attachment ``config.json``: the full session config; written and flushed at open, before
  any message, so that a crashed file still has it;
- metadata ``foxglove.layout``: the Foxglove layout the log opens with (key ``""``, the
  layout's JSON; :mod:`hitl_app.session.foxglove`); written at open, after the config;
- messages: one channel per topic of :data:`CHANNELS` (plus
  :meth:`SessionLogWriter.add_channel`); every message has ``t``;
- metadata ``hitl_app.session_start`` (live sessions): ``start_time`` (ISO) and
  ``log_time_origin_ns`` of the first tick, ``waited_s`` since the open (the countdown); written
  at the first tick;
- metadata ``hitl_app.display`` (live sessions with a person): the page's display latency,
  ``input_to_drawn_ms_p50``, ``input_to_drawn_ms_p95``, ``input_to_drawn_ms_max`` (ms, ``nan``
  with no sample), ``samples``, ``frames_per_s`` (the scene's frames a second, median of the
  page's reports), ``renderer`` (the page's WebGL renderer string: a software renderer shows
  as SwiftShader or llvmpipe) and ``reports``; written at the end, before the end record.
  The per-input records are on ``/display`` (:mod:`hitl_app.session.display`);
- metadata ``hitl_app.session_end``: reason, ticks, messages, ``t_end_s``, end time; at close.

Times. A message's payload has the session time ``t`` in seconds (ticks times ``dt``: pauses
do not count). Its MCAP ``log_time`` is wall time, so that Foxglove's timeline is the wall
clock while offline analysis uses ``t``: ``log_time = offset + round(t * 1e9)``, where the
offset is the wall time of session time 0. It starts as the open time (headless runs keep it:
their log time is the open time plus ``t``). A live session moves it with
:meth:`SessionLogWriter.set_clock`: at its first tick, so that the countdown between the open
and the first tick is not in ``t`` and log time is the tick's scheduled wall time
(``hitl_app.session_start`` records it), and after a pause or skipped deadlines, so that log
time stays on the wall clock (the tick's scheduled time) while ``t`` does not jump. The
``hitl_app.session`` record's ``start_time`` and ``log_time_origin_ns`` are the open time;
:func:`hitl_app.session.logfile.read_session` reports the first tick's under those names
(the open's as ``open_time`` and ``open_time_ns``).

Non-finite values. JSON has no NaN or Infinity, Python's ``json`` writes them anyway by
default, and Foxglove rejects both the literals and ``"type": ["number", "null"]``. So a field
whose value holds a non-finite float anywhere (a scalar, or any element of a list) is dropped
from that message and its name (dotted for nested objects, e.g. ``"timestamp.sec"``) is added
to the message's ``nonfinite`` string array. Every field keeps a single schema type, Foxglove
plots a gap, and :meth:`hitl_app.session.logfile.SessionData.arrays` gives NaN there. The kind
(NaN, +inf, -inf) is not kept. ``t`` and ``nonfinite`` are reserved field names.

Crash safety. The mcap writer buffers a whole chunk (1 MiB, about 40 s here) before it writes
anything; the thread therefore calls ``writer.flush()`` (mcap >= 1.5, which closes the chunk)
and ``os.fsync`` every ``flush_period_s`` of log time or of wall time, whichever comes first,
between two ticks: before the first message with a later ``t`` (or when the queue stays empty
for a period), so that a chunk holds whole ticks. A ``kill -9`` loses the messages of the open
chunk and those still queued, whole ticks: at most about ``flush_period_s`` plus the queue
lag. :func:`hitl_app.session.logfile.read_session` reads such a file and
:func:`hitl_app.session.logfile.recover_session` writes an indexed copy.

Cost on the loop. :meth:`SessionLogWriter.log` checks the topic and puts a tuple on a queue
(about a microsecond); serialisation, compression, writing and fsync happen on the thread.
The fields dict and its values are handed over: do not mutate them after the call.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import json
import math
import os
import platform
import queue
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from hitl_app.errors import SessionLogError
from hitl_app.session.foxglove_layout import LAYOUT_METADATA, layout_json

LAYOUT_NAME = "hitl_app.session"
LAYOUT_NUMBER = 1
LAYOUT_VERSION = f"{LAYOUT_NAME}/{LAYOUT_NUMBER}"
SESSION_METADATA = "hitl_app.session"
START_METADATA = "hitl_app.session_start"
END_METADATA = "hitl_app.session_end"
CONFIG_ATTACHMENT = "config.json"
PROFILE = "hitl_app"
RESERVED_FIELDS = ("t", "nonfinite")
TICK_TOPIC = "/plant/state"
EVENTS_TOPIC = "/events"


# --------------------------------------------------------------------------- schema helpers
def number(unit: str, description: str) -> dict[str, Any]:
    """A JSON-schema number field whose description ends with its unit, ``"... [m]"``."""
    return {"type": "number", "description": f"{description} [{unit}]"}


def integer(unit: str, description: str) -> dict[str, Any]:
    """A JSON-schema integer field whose description ends with its unit."""
    return {"type": "integer", "description": f"{description} [{unit}]"}


def vector(units: str, description: str) -> dict[str, Any]:
    """A JSON-schema array of numbers; ``units`` names each element's unit, ``"d_m m, psi rad"``."""
    return {"type": "array", "items": {"type": "number"}, "description": f"{description} [{units}]"}


def boolean(description: str) -> dict[str, Any]:
    """A JSON-schema boolean field."""
    return {"type": "boolean", "description": description}


def string(description: str) -> dict[str, Any]:
    """A JSON-schema string field."""
    return {"type": "string", "description": description}


def channel_schema(
    title: str, description: str, properties: Mapping[str, dict[str, Any]]
) -> dict[str, Any]:
    """A channel's ``jsonschema``: ``properties`` plus the reserved ``t`` and ``nonfinite``.

    Parameters
    ----------
    title
        Schema name shown by Foxglove, e.g. ``"hitl_app.PlantState"``.
    description
        One line on what a message of the channel is.
    properties
        Field name -> JSON-schema of the field, one ``"type"`` each, unit in the description
        (use :func:`number`, :func:`vector`, ...).
    """
    clash = [name for name in RESERVED_FIELDS if name in properties]
    if clash:
        raise SessionLogError(f"schema {title}: field names {clash} are reserved")
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": {
            "t": number("s", "session time (loop clock) of the message"),
            **properties,
            "nonfinite": {
                "type": "array",
                "items": {"type": "string"},
                "description": "names of fields dropped from this message: non-finite values",
            },
        },
    }


GAIN_UNITS = "input/m, input/m, input/rad"

#: foxglove.Log (https://github.com/foxglove/schemas), plus the reserved ``t`` and ``nonfinite``.
FOXGLOVE_LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "t": number("s", "session time (loop clock) of the message"),
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "Timestamp of log message (wall clock)",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "level": {
            "type": "integer",
            "title": "foxglove.LogLevel",
            "description": "Log level: 0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal",
            "oneOf": [
                {"title": name, "const": value}
                for value, name in enumerate(
                    ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]
                )
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        "nonfinite": {
            "type": "array",
            "items": {"type": "string"},
            "description": "names of fields dropped from this message: non-finite values",
        },
    },
}

LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

#: The hitl_app channels: topic -> jsonschema. Add a field by adding a property here; add a
#: channel with a new entry (or at run time with :meth:`SessionLogWriter.add_channel`).
CHANNELS: dict[str, dict[str, Any]] = {
    "/plant/state": channel_schema(
        "hitl_app.PlantState",
        "state of the vehicle-manipulator at the tick's start (error frame), as the players saw it",
        {
            "tick": integer("1", "session tick index (ticks while paused do not count)"),
            "x": vector("d_m m, d_v m, psi rad", "state x = [d_m, d_v, psi]"),
            "s": number("m", "arc length driven along the road"),
            "w": vector("m/s, rad/s", "disturbance held over the tick: [dr_m/dt, v kappa]"),
        },
    ),
    "/track/reference": channel_schema(
        "hitl_app.TrackReference",
        "the references and the bodies of the tick in world coordinates",
        {
            "vehicle_ref": vector("x m, y m", "vehicle reference point (road centre), world"),
            "manipulator_ref": vector("x m, y m", "manipulator reference point, world"),
            "vehicle": vector("x m, y m", "vehicle position, world"),
            "tip": vector("x m, y m", "manipulator tip position, world"),
            "heading": number("rad", "vehicle heading, world"),
        },
    ),
    "/input/raw": channel_schema(
        "hitl_app.InputRaw",
        "the participant's input device reading and its mapping to u_h",
        {
            "tick": integer("1", "session tick index"),
            "device": string("input device name (slider, gamepad, keyboard, simulated, ...)"),
            "raw": number("device units", "raw value read from the device (0 if unusable)"),
            "u_h": number("input units", "human input after dead zone, scaling and clamping"),
            "flags": {
                "type": "array",
                "items": {"type": "string"},
                "description": "what happened to the value: clamped, nonfinite, invalid, stale,"
                " neutral, deadzone, ...",
            },
            "age": number("s", "age of the device sample when read"),
        },
    ),
    "/control": channel_schema(
        "hitl_app.Control",
        "the inputs applied this tick, u_h and u_a with u_i = -K_i x",
        {
            "tick": integer("1", "session tick index"),
            "u_h": number("input units", "human input applied"),
            "u_a": number("input units", "automation input applied"),
            "K_a": vector(GAIN_UNITS, "automation gain in force"),
            "end_stop": boolean(
                "u_h sat at the device's end stop: left out of the human's estimate"
            ),
        },
    ),
    "/estimate": channel_schema(
        "hitl_app.Estimate",
        "recursive least-squares estimate of the feedback gains after this tick's sample",
        {
            "tick": integer("1", "session tick index"),
            "K_h_hat": vector(GAIN_UNITS, "estimated human gain K_h (u_h = -K_h x)"),
            "K_a_hat": vector(GAIN_UNITS, "estimated automation gain; absent if not estimated"),
            "P_trace": number("1", "trace of the RLS covariance"),
            "updated": boolean("the sample was used (false: too little excitation)"),
            "delay": number("s", "the participant's estimated reaction delay"),
            "lag": number("s", "the participant's estimated neuromuscular lag time constant"),
            "fit": number(
                "1", "share of the mean square of u_h the estimate explains (forgetting window)"
            ),
            "sustained_fit": number(
                "1", "the same over the delay selection's longer window (the guard's fit)"
            ),
            "restarted": boolean(
                "the participant changed (what the estimate leaves unexplained jumped): the"
                " estimate restarted at this sample; absent otherwise"
            ),
        },
    ),
    "/identification": channel_schema(
        "hitl_app.Identification",
        "inverse LQ game: the human's cost identified from the estimated gain",
        {
            "tick": integer("1", "tick the adaptation started at"),
            "Q_h_hat": vector("1", "diagonal of the identified state weight Q_h (R_hh = 1)"),
            "status": string("solver status"),
            "found": boolean("an admissible cost was found"),
            "identifiability": number("1", "sigma_n / sigma_1 of the weighted Nash conditions"),
            "residual": number("1", "relative residual of the gain condition"),
        },
    ),
    "/design": channel_schema(
        "hitl_app.Design",
        "automation design for the global objective and the stability guard's verdict",
        {
            "tick": integer("1", "tick the adaptation started at (its snapshot of K_h_hat)"),
            "tick_applied": integer("1", "tick at which the result was taken in"),
            "Q_a": vector("1", "diagonal of the automation's designed state weight Q_a"),
            "K_a": vector(GAIN_UNITS, "designed automation gain K_a"),
            "K_h_pred": vector(
                GAIN_UNITS,
                "human gain predicted by the Nash equilibrium (law route: the estimated law,"
                " held fixed)",
            ),
            "J_g": number(
                "1",
                "global cost trace(P_g X0) of the design (law route: J_g incurred over one pass"
                " of the track, what its search minimises)",
            ),
            "accepted": boolean("the design passed the guard and is applied"),
            "code": string(
                "accepted, trust_region, fallback, poor_fit, identification_failed,"
                " not_identifiable, inconsistent_gain, implausible_cost, design_failed,"
                " design_not_converged,"
                " unstable, no_improvement, gain_step (hitl_app.sim.controller.ADAPTATION_CODES)"
            ),
            "reason": string("why the design was accepted or rejected"),
            "route": string(
                "which design it is: cost (for the identified cost: the participant"
                " re-equilibrates against the new design) or law (against the participant's"
                " estimated law K_h_hat, delay and lag held fixed, taken when no cost has"
                " explained the participant for controller.law_after_s; hitl_app.sim.law_route)"
                " or model (a gain step against the participant's law with a dead band, when no"
                " linear law fits; hitl_app.sim.model_route)"
            ),
            "route_why": string(
                "for the law route: the cost route's verdict that sent it there (its code and"
                " reason: not_identifiable, inconsistent_gain, ...); empty for the cost route"
            ),
            "max_eig_real": number(
                "1/s",
                "decay rate of the sampled loop with the participant's estimated delay and lag,"
                " worst over the estimate's confidence set (max Re eig for the oracle)",
            ),
            "J_g_before": number(
                "1",
                "predicted J_g with the gain in force, for the identified participant, in the"
                " guard's measure (controller.improvement_measure: J_g incurred over one pass"
                " of the track, or x0' P_g x0)",
            ),
            "J_g_gain": number(
                "1", "predicted improvement of J_g by the design, in the same measure"
            ),
            "J_g_spread": number(
                "1",
                "largest change of the predicted improvement over the confidence set (computed"
                " until it reaches the improvement)",
            ),
            "error_before": number(
                "m^2",
                "the tracking error's test (controller.tracking_tolerance), when it ran: the"
                " mean square of d_m over one pass of the track with the gain in force",
            ),
            "error_gain": number("m^2", "its predicted fall by the design"),
            "error_spread": number(
                "m^2", "largest change of that fall over the confidence set (until it decides)"
            ),
            "J_g_rise": number(
                "1", "largest predicted rise of J_g on the track over the confidence set"
            ),
            "J_g_above_offline": number(
                "1",
                "predicted J_g on the track after the change over the offline design's for"
                " the identified participant, minus 1 (at most tracking_tolerance)",
            ),
            "compute": number("s", "wall time of identification and design (live sessions)"),
        },
    ),
    "/eigenvalues": channel_schema(
        "hitl_app.Eigenvalues",
        "real parts of the eigenvalues of the closed loop A - B_h K_h_hat - B_a K_a",
        {
            "tick": integer("1", "session tick index"),
            "real": vector("1/s", "real parts, ascending"),
        },
    ),
    "/sim/human": channel_schema(
        "hitl_app.SimulatedHuman",
        "ground truth of a simulated participant (absent for people)",
        {
            "tick": integer("1", "session tick index"),
            "K_h": vector(GAIN_UNITS, "the simulated human's true gain"),
            "Q_h": vector("1", "diagonal of the simulated human's true Q_h"),
        },
    ),
    "/timing": channel_schema(
        "hitl_app.Timing",
        "the loop's timing of the tick (monotonic loop clock)",
        {
            "tick": integer("1", "session tick index"),
            "loop_tick": integer("1", "loop deadline index (counts paused deadlines)"),
            "scheduled": number("s", "absolute deadline the tick was scheduled for"),
            "wake": number("s", "time the loop actually woke"),
            "jitter": number("s", "wake - scheduled"),
            "compute": number(
                "s",
                "time spent computing the previous tick; a tick overruns (ends after its next"
                " deadline) when its jitter plus its compute exceed the period",
            ),
        },
    ),
    "/display": channel_schema(
        "hitl_app.Display",
        "one input of the participant, from its change on the page to the frame that drew the"
        " first state that took it in (hitl_app.session.display; live sessions with a person)",
        {
            "seq": integer("1", "the page's number of the input (a change of key, stick, slider)"),
            "tick": integer("1", "session tick that first took the input in"),
            "tick_drawn": integer("1", "tick whose scene update the frame drew (>= tick)"),
            "input_to_tick": number(
                "ms",
                "input to the read of that tick: page delay + half the socket's round trip +"
                " arrival_to_tick (the one part that spans both clocks)",
            ),
            "input_to_received": number(
                "ms", "input to the scene update's arrival in the page (the page's clock)"
            ),
            "input_to_drawn": number(
                "ms", "input to the animation frame that drew it (the page's clock)"
            ),
            "input_to_sent": number("ms", "input to the page's message leaving (the page's clock)"),
            "arrival_to_tick": number(
                "ms", "arrival of the input's message at the server to the tick's read (server)"
            ),
            "rtt": number("ms", "the page's socket round trip (median of its last pings)"),
        },
    ),
    EVENTS_TOPIC: FOXGLOVE_LOG_SCHEMA,
}


# --------------------------------------------------------------------------- file names
_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")
_MAX_ID = 64


def sanitize_id(value: object, *, name: str) -> str:
    """``value`` as a file-name part: runs of characters outside ``[A-Za-z0-9_-]`` become ``-``.

    An id that had to change gets ``-`` and 6 hex digits of a hash of the id as typed, so that
    ids differing only in punctuation (``P 01``, ``P.01``, ``P-01``) keep distinct names;
    an id that is already safe stays as it is. Raises :class:`SessionLogError` naming
    ``name`` when nothing usable is left.
    """
    raw = str(value)
    text = _UNSAFE.sub("-", raw).strip("-")
    if not text:
        raise SessionLogError(f"{name} {value!r} has no character usable in a file name")
    if text == raw and len(text) <= _MAX_ID:
        return text
    digest = hashlib.sha256(raw.encode("utf-8", "surrogatepass")).hexdigest()[:6]
    return f"{text[: _MAX_ID - 7]}-{digest}"


@dataclass(frozen=True)
class SessionIds:
    """The ids that name one session's log: its file name and its ``hitl_app.session``
    metadata. ``condition`` None: the session's controller mode (:meth:`with_condition`)."""

    study: str = "adhoc"
    participant: str = "P00"
    session: str | int = 1
    condition: str | None = None

    def with_condition(self, default: str) -> SessionIds:
        """These ids, with ``default`` as the condition if none is set."""
        if self.condition:
            return self
        return SessionIds(self.study, self.participant, self.session, default)


ADHOC_IDS = SessionIds()  # a session that names nothing: adhoc_P00_1_<its mode>


def session_log_path(sessions_dir: str | Path, ids: SessionIds) -> Path:
    """The first free log path ``STUDY_PARTICIPANT_SESSION_CONDITION[-N].mcap``.

    Ids are sanitised with :func:`sanitize_id`. A name that exists gets the suffix ``-2``,
    ``-3``, ... The file is not created: open it with exclusive creation (mode ``"xb"``), as
    :meth:`SessionLogWriter.create` does, so that a race cannot overwrite either.
    """
    stem = "_".join(
        sanitize_id(v, name=n)
        for n, v in (
            ("study", ids.study),
            ("participant", ids.participant),
            ("session", ids.session),
            ("condition", ids.condition or ""),
        )
    )
    return free_path(Path(sessions_dir), stem, ".mcap")


def free_path(directory: Path, stem: str, suffix: str) -> Path:
    """``directory/stem+suffix``, or with ``-2``, ``-3``, ... appended to ``stem`` if taken."""
    candidate = directory / f"{stem}{suffix}"
    n = 2
    while candidate.exists():
        candidate = directory / f"{stem}-{n}{suffix}"
        n += 1
    return candidate


# --------------------------------------------------------------------------- serialisation
def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (``json`` ``default`` hook)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _finite(value: Any) -> bool:
    """Whether every float inside ``value`` (number or nested list) is finite."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list | tuple):
        return all(_finite(v) for v in value)
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    return True


def sanitize_fields(fields: Mapping[str, Any], nonfinite: list[str], prefix: str = "") -> dict:
    """A copy of ``fields`` without non-finite values; dropped names are appended to ``nonfinite``.

    numpy values become Python ones; a field holding a non-finite float anywhere is dropped
    (nested objects are walked, their names dotted: ``"a.b"``).
    """
    out: dict[str, Any] = {}
    for key, value in fields.items():
        if hasattr(value, "tolist"):
            value = value.tolist()
        if isinstance(value, Mapping):
            out[key] = sanitize_fields(value, nonfinite, f"{prefix}{key}.")
        elif _finite(value):
            out[key] = value
        else:
            nonfinite.append(f"{prefix}{key}")
    return out


def encode_message(t_s: float, fields: Mapping[str, Any]) -> bytes:
    """The JSON bytes of one message: ``{"t": t_s, **fields}``, never a NaN or Infinity literal.

    The fast path serialises directly; a ``ValueError`` from ``allow_nan=False`` sends the
    message through :func:`sanitize_fields`, which drops non-finite fields into ``nonfinite``.
    """
    payload = {"t": t_s, **fields}
    try:
        text = json.dumps(payload, allow_nan=False, default=_plain, separators=(",", ":"))
    except ValueError:
        nonfinite = list(payload.pop("nonfinite", []) or [])
        payload = sanitize_fields(payload, nonfinite)
        payload["nonfinite"] = nonfinite
        text = json.dumps(payload, allow_nan=False, default=_plain, separators=(",", ":"))
    return text.encode()


def _versions() -> dict[str, str]:
    out = {"version.python": platform.python_version()}
    for dist in ("hitl-app", "numpy", "scipy", "mcap", "zstandard", "pydantic", "osqp", "viser"):
        try:
            out[f"version.{dist}"] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            continue
    return out


def _config_bytes(config: Any) -> bytes:
    """The config as JSON bytes: a pydantic model, a JSON string, or a plain mapping."""
    if hasattr(config, "model_dump_json"):
        return config.model_dump_json(indent=2).encode()
    if isinstance(config, bytes):
        text = config.decode()
    elif isinstance(config, str):
        text = config
    else:
        text = json.dumps(config, indent=2, allow_nan=False, default=_plain)
    json.loads(text)  # a config that is not JSON is a programming error: fail at open
    return text.encode()


def _iso(ns: int) -> str:
    """Wall time ``ns`` (since the epoch) as ISO 8601 in UTC, to the millisecond."""
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds")


def session_metadata(
    ids: SessionIds,
    seed: int | None,
    origin_ns: int,
    versions: Mapping[str, str],
    extra: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """The ``hitl_app.session`` record: layout, ids, seed, the open time (``origin_ns``, ns
    since the epoch), package versions and ``extra`` key-values, all strings. ``kind`` and
    ``attempt`` (what every exported row is) are ``trial`` and ``1`` unless ``extra`` says
    otherwise (the study runner and serve do for a practice and a redo)."""
    return {
        "layout": LAYOUT_VERSION,
        "study": str(ids.study),
        "participant": str(ids.participant),
        "session": str(ids.session),
        "condition": str(ids.condition or ""),
        "seed": "" if seed is None else str(seed),
        "kind": "trial",
        "attempt": "1",
        "start_time": _iso(origin_ns),
        "log_time_origin_ns": str(origin_ns),
        **versions,
        **{str(k): str(v) for k, v in (extra or {}).items()},
    }


# --------------------------------------------------------------------------- the file
class SessionLogFile:
    """The MCAP file of one session, on the thread's side of the queue: its channels, its
    messages and its crash-safe flushing (the module's *Crash safety*).

    The constructor creates ``path`` (mode ``"xb"``: it must not exist), writes the header,
    the ``hitl_app.session`` metadata, the config attachment and the channels, and flushes;
    if that fails, a file left empty (a full disk at open) is removed and the error raised.
    Then :meth:`write` adds a message, and first flushes (and fsyncs) if ``flush_period_s``
    of log time or wall time has passed and the message starts a new tick, so that a chunk
    holds whole ticks; :meth:`idle` flushes after a quiet period; :meth:`finish` writes the
    end record. One thread at a time uses it: the opener, then the writer thread.
    """

    def __init__(
        self,
        path: Path,
        *,
        library: str,
        metadata: Mapping[str, str],
        config_data: bytes,
        origin_ns: int,
        channels: Mapping[str, Mapping[str, Any]],
        flush_period_s: float,
        fsync: bool,
        chunk_size: int,
    ) -> None:
        self.path = path
        self.period = flush_period_s
        self._fsync = fsync
        self._channel_ids: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        """Messages written per topic."""
        self.t_end_s = 0.0
        """The latest session time written, s."""
        self._file: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed by close()
        try:
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD
            )
            self._writer.start(profile=PROFILE, library=library)
            self._writer.add_metadata(SESSION_METADATA, dict(metadata))
            self._writer.add_attachment(
                create_time=origin_ns,
                log_time=origin_ns,
                name=CONFIG_ATTACHMENT,
                media_type="application/json",
                data=config_data,
            )
            # after the config, which a cut file must keep: Foxglove opens the log with its
            # panels (hitl_app.session.foxglove)
            self._writer.add_metadata(LAYOUT_METADATA, {"": layout_json()})
            for topic, schema in channels.items():
                self.register(topic, schema)
            self._sync()
        except BaseException as err:
            with contextlib.suppress(OSError):  # a full disk fails this flush too
                self._file.close()
            # the session never started: an empty file (a full disk at open) holds nothing,
            # do not leave it for the folder scans to trip over; a partial one is kept
            with contextlib.suppress(OSError):
                if path.stat().st_size == 0:
                    path.unlink()
            if isinstance(err, OSError) and not err.filename:
                raise OSError(err.errno, err.strerror, str(path)) from None
            raise
        self._dirty = False  # messages written since the last flush
        self._last_wall = time.monotonic()  # of the last flush
        self._last_t = -math.inf  # session time of the last flush (or of the first message)

    def register(self, topic: str, schema: Mapping[str, Any]) -> None:
        """Add the channel ``topic`` with its jsonschema ``schema``."""
        schema_id = self._writer.register_schema(
            name=str(schema["title"]),
            encoding="jsonschema",
            data=json.dumps(schema, separators=(",", ":")).encode(),
        )
        self._channel_ids[topic] = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id
        )
        self.counts[topic] = 0

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, values)

    def write(self, topic: str, t_s: float, data: bytes, offset_ns: int) -> None:
        """Add the encoded message ``data`` of ``topic`` at session time ``t_s`` (s), at log
        time ``offset_ns + round(t_s * 1e9)``, after a flush if one is due."""
        now = time.monotonic()
        if (
            self._dirty
            and t_s > self.t_end_s
            and (now - self._last_wall >= self.period or self.t_end_s - self._last_t >= self.period)
        ):
            # flush before the first message of a new tick, never inside one: a chunk holds
            # whole ticks, so a crash loses whole ticks (flushing after a tick's /plant/state
            # left a recovered log with one more state than controls and estimates: 273 ticks
            # by the end record, 272 replayed)
            self._sync()
            self._dirty = False
            self._last_wall = now
            self._last_t = self.t_end_s
        log_time = max(0, offset_ns + round(t_s * 1e9))
        self._writer.add_message(
            self._channel_ids[topic], log_time, data, log_time, self.counts[topic]
        )
        self.counts[topic] += 1
        self.t_end_s = max(self.t_end_s, t_s)
        self._dirty = True
        if self._last_t == -math.inf:
            self._last_t = t_s

    def idle(self) -> None:
        """The queue stayed empty for a period (paused, or the end): flush if due."""
        if self._dirty and time.monotonic() - self._last_wall >= self.period:
            self._sync()
            self._dirty = False
            self._last_wall = time.monotonic()
            self._last_t = self.t_end_s

    def _sync(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def finish(self, *, reason: str, ticks: int | None) -> None:
        """Write the end record (``ticks`` by default the ``/plant/state`` messages) and
        the summary and index; fsync."""
        messages = sum(self.counts.values())
        end = {
            "reason": reason,
            "ticks": str(self.counts.get(TICK_TOPIC, 0) if ticks is None else ticks),
            "messages": str(messages),
            "t_end_s": repr(self.t_end_s),
            "end_time": datetime.now(UTC).isoformat(timespec="milliseconds"),
        }
        self._writer.flush()
        self._writer.add_metadata(END_METADATA, end)
        self._writer.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Close the file (on a full disk its last flush can fail: OSError)."""
        self._file.close()


# --------------------------------------------------------------------------- the writer
_ADD_CHANNEL = object()
_METADATA = object()
_CLOSE = object()


class SessionLogWriter:
    """Writes one session's MCAP log from a background thread.

    ``log(topic, t_s, fields)`` only queues the message; the thread serialises it (JSON,
    non-finite values dropped into ``nonfinite``), writes it into zstd chunks and flushes and
    fsyncs every ``flush_period_s`` of log or wall time. An error on the thread is raised by
    the next :meth:`log`, :meth:`add_channel` or :meth:`close` as :class:`SessionLogError`.

    Parameters
    ----------
    path
        The file to create; it must not exist (opened with mode ``"xb"``). Use
        :meth:`create` to build a safe, free name inside a sessions directory.
    ids
        The study, participant, session and condition written to the ``hitl_app.session``
        metadata.
    config
        The full session config (pydantic model, JSON string or mapping), attached as
        ``config.json`` at open.
    seed
        Seed of the session's random draws, recorded in the metadata.
    channels
        Topic -> jsonschema registered at open; :data:`CHANNELS` by default.
    extra_metadata
        More string key-values for the ``hitl_app.session`` record.
    flush_period_s
        Largest log time and wall time between two flushes (and fsyncs), s.
    fsync
        Call ``os.fsync`` after each flush (protects against power loss, not only kill).
    chunk_size
        Upper bound of a chunk before the period ends, bytes.

    Examples
    --------
    >>> ids = SessionIds(study="s", participant="P01", session=1, condition="adaptive")
    >>> with SessionLogWriter.create("sessions", ids, config={}) as log:  # doctest: +SKIP
    ...     log.log("/control", 0.04, {"u_h": 0.1, "u_a": -0.2})
    """

    def __init__(
        self,
        path: str | Path,
        *,
        ids: SessionIds,
        config: Any,
        seed: int | None = None,
        channels: Mapping[str, Mapping[str, Any]] = CHANNELS,
        extra_metadata: Mapping[str, str] | None = None,
        flush_period_s: float = 0.5,
        fsync: bool = True,
        chunk_size: int = 1024 * 1024,
    ) -> None:
        if not flush_period_s > 0:
            raise SessionLogError(f"flush_period_s must be > 0, got {flush_period_s}")
        config_data = _config_bytes(config)
        self.path = Path(path)
        self._flush_period_s = float(flush_period_s)
        self._origin_ns = time.time_ns()
        self._offset_ns = self._origin_ns  # wall time of session time 0 (see set_clock)
        self._started = False
        self._topics: set[str] = set(channels)
        self._queue: queue.SimpleQueue[tuple[Any, Any, Any, Any]] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._error_lock = threading.Lock()
        self._closed = False
        versions = _versions()
        self._file = SessionLogFile(
            self.path,
            library=f"hitl_app/{versions.get('version.hitl-app', '?')}",
            metadata=session_metadata(ids, seed, self._origin_ns, versions, extra_metadata),
            config_data=config_data,
            origin_ns=self._origin_ns,
            channels=channels,
            flush_period_s=self._flush_period_s,
            fsync=fsync,
            chunk_size=chunk_size,
        )
        self._thread = threading.Thread(target=self._run, name="session-log", daemon=True)
        self._thread.start()
        atexit.register(self._close_at_exit)

    @property
    def thread_id(self) -> int | None:
        """The writer thread's OS thread id (for its scheduling priority)."""
        return self._thread.native_id

    @classmethod
    def create(cls, sessions_dir: str | Path, ids: SessionIds, **kwargs: Any) -> SessionLogWriter:
        """A writer on a new file in ``sessions_dir`` named by :func:`session_log_path`.

        The directory is created if needed. If another process takes the name between the
        check and the exclusive open, the next suffix is tried. ``kwargs`` go to the
        constructor.
        """
        directory = Path(sessions_dir)
        directory.mkdir(parents=True, exist_ok=True)
        for _ in range(1000):
            path = session_log_path(directory, ids)
            try:
                return cls(path, ids=ids, **kwargs)
            except FileExistsError:
                continue
        raise SessionLogError(f"no free log name in {directory} for {path.name}")

    # ----------------------------------------------------------------- caller side
    def log(self, topic: str, t_s: float, fields: Mapping[str, Any]) -> None:
        """Queue one message of ``topic`` at session time ``t_s`` (s); cheap, never blocks.

        ``fields`` (field -> value; numpy values allowed) is handed over: do not mutate it
        afterwards. Raises :class:`SessionLogError` for an unknown topic, a non-finite
        ``t_s``, a closed writer, or an error the thread met since the last call.
        """
        if self._error is not None:
            self._raise_error()
        if topic not in self._topics or self._closed:
            raise SessionLogError(
                "log() after close()"
                if self._closed
                else f"unknown topic {topic!r}: declare it in CHANNELS or with add_channel()"
            )
        if not math.isfinite(t_s):
            raise SessionLogError(f"{topic}: t_s must be finite, got {t_s}")
        self._queue.put((topic, t_s, fields, self._offset_ns))

    def log_event(
        self, t_s: float, message: str, *, level: str = "info", name: str = "hitl_app"
    ) -> None:
        """Log a ``foxglove.Log`` message on ``/events`` (level: debug, info, warning, ...).

        Its ``timestamp`` is its log time; ``file`` and ``line``, required by the schema, are
        ``""`` and ``0`` (an event of the session, not of a source line)."""
        if level not in LOG_LEVELS:
            raise SessionLogError(f"level must be one of {list(LOG_LEVELS)}, got {level!r}")
        offset = self._offset_ns
        stamp = max(0, offset + round(t_s * 1e9)) if math.isfinite(t_s) else offset
        fields = {
            "timestamp": {"sec": stamp // 1_000_000_000, "nsec": stamp % 1_000_000_000},
            "level": LOG_LEVELS[level],
            "message": str(message),
            "name": str(name),
            "file": "",
            "line": 0,
        }
        self.log(EVENTS_TOPIC, t_s, fields)

    def set_clock(self, t_s: float, wall_ns: int | None = None, *, start: bool = False) -> None:
        """From now on, session time ``t_s`` is at wall time ``wall_ns`` (ns since the epoch;
        now by default): messages logged after the call get
        ``log_time = wall_ns + round((t - t_s) * 1e9)``.

        With ``start`` (a live session's first tick), the first such call also writes the
        ``hitl_app.session_start`` record: the start time, the log-time origin (the wall time
        of ``t = 0``) and the time waited since the open. Other calls (events before the
        first tick, after a pause or skipped deadlines) keep log time on the wall clock.
        Cheap; call it from the thread that logs the tick.
        """
        if not math.isfinite(t_s):
            raise SessionLogError(f"set_clock: t_s must be finite, got {t_s}")
        wall = time.time_ns() if wall_ns is None else int(wall_ns)
        self._offset_ns = wall - round(t_s * 1e9)
        if start and not self._started:
            self._started = True
            origin = self._offset_ns
            self._put_metadata(
                START_METADATA,
                {
                    "start_time": _iso(origin),
                    "log_time_origin_ns": str(origin),
                    "waited_s": f"{(origin - self._origin_ns) / 1e9:.6f}",
                },
            )

    @property
    def log_time_offset_ns(self) -> int:
        """The wall time of session time 0 in force (ns since the epoch): the open time until
        :meth:`set_clock` moves it."""
        return self._offset_ns

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """One more metadata record (string values), written in order with the messages
        (``hitl_app.display`` at a live session's end)."""
        self._put_metadata(name, values)

    def _put_metadata(self, name: str, values: Mapping[str, str]) -> None:
        if self._error is not None:
            self._raise_error()
        if self._closed:
            raise SessionLogError(f"metadata {name!r} after close()")
        self._queue.put((_METADATA, name, {str(k): str(v) for k, v in values.items()}, None))

    def add_channel(self, topic: str, schema: Mapping[str, Any]) -> None:
        """Register one more channel; ``schema`` is a jsonschema with ``title`` and ``properties``.

        Build it with :func:`channel_schema` to get the reserved ``t`` and ``nonfinite``.
        """
        if self._error is not None:
            self._raise_error()
        if self._closed:
            raise SessionLogError("add_channel() after close()")
        if topic in self._topics:
            raise SessionLogError(f"channel {topic!r} is already registered")
        if not isinstance(schema.get("title"), str) or not isinstance(
            schema.get("properties"), Mapping
        ):
            raise SessionLogError(f"schema of {topic!r} needs a 'title' and 'properties'")
        self._topics.add(topic)
        self._queue.put((_ADD_CHANNEL, topic, schema, None))

    def close(self, reason: str = "completed", *, ticks: int | None = None) -> None:
        """Write the end record (reason, ticks, end time), finish the file and stop the thread.

        ``ticks`` defaults to the number of ``/plant/state`` messages. Idempotent. Raises
        :class:`SessionLogError` if the thread met an error that was not reported yet.
        """
        if not self._closed:
            self._closed = True
            atexit.unregister(self._close_at_exit)
            self._queue.put((_CLOSE, str(reason), ticks, None))
            self._thread.join()
        if self._error is not None:
            self._raise_error()

    def __enter__(self) -> SessionLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close("completed")
            return
        try:
            self.close(f"exception: {exc_type.__name__}: {exc}")
        except SessionLogError:
            pass  # the exception in flight is the one to see

    def _raise_error(self) -> None:
        with self._error_lock:
            err, self._error = self._error, None
        if err is not None:
            raise SessionLogError(f"session log {self.path.name}: {err}") from err

    def _close_at_exit(self) -> None:
        try:
            self.close("interpreter exit")
        except SessionLogError:
            pass

    # ----------------------------------------------------------------- thread side
    def _report(self, err: BaseException) -> None:
        with self._error_lock:
            if self._error is None:
                self._error = err

    def _run(self) -> None:
        file, get, period = self._file, self._queue.get, self._flush_period_s
        broken = False  # after an I/O error nothing more is written
        while True:
            try:
                topic, a, b, offset = get(timeout=period)
            except queue.Empty:
                topic = None
            if topic is _CLOSE:
                if not broken:
                    try:
                        file.finish(reason=a, ticks=b)
                    except Exception as err:  # noqa: BLE001 - reported to the caller
                        self._report(err)
                try:
                    file.close()  # on a full disk this flush fails too
                except OSError as err:
                    self._report(err)
                return
            if broken:
                continue
            try:
                if topic is _ADD_CHANNEL:
                    file.register(a, b)
                elif topic is _METADATA:
                    file.add_metadata(a, b)
                elif topic is not None:
                    try:
                        data = encode_message(a, b)
                    except (TypeError, ValueError) as err:
                        self._report(SessionLogError(f"{topic} at t={a}: {err}; message dropped"))
                        continue
                    file.write(topic, a, data, offset)
                else:
                    file.idle()
            except Exception as err:  # noqa: BLE001 - reported to the caller
                broken = True
                self._report(err)
