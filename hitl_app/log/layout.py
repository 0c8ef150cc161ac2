"""The session log's layout: its channels, schemas and record names, defined once.

A session log (one crash-safe MCAP file per session, written by :mod:`hitl_app.log.writer`)
is an MCAP file with JSON messages (``message_encoding="json"``), one
``jsonschema`` schema per channel, zstd-compressed chunks, and this layout
(``LAYOUT_VERSION = "hitl_app.session/1"``):

- metadata ``hitl_app.session``: study, participant, session, condition, seed, package
  versions, start time (ISO and ns), ``layout``; written and flushed at open;
- attachment ``config.json``: the full session config; written and flushed at open, before
  any message, so that a crashed file still has it;
- metadata ``foxglove.layout``: the Foxglove layout the log opens with (key ``""``, the
  layout's JSON; :mod:`hitl_app.log.foxglove`); written at open, after the config;
- messages: one channel per topic of :data:`CHANNELS` (plus
  :meth:`SessionLogWriter.add_channel`); every message has ``t``;
- metadata ``hitl_app.session_start`` (live sessions): ``start_time`` (ISO) and
  ``log_time_origin_ns`` of the first tick, ``waited_s`` since the open (the countdown); written
  at the first tick;
- metadata ``hitl_app.display`` (live sessions with a person): the page's display latency,
  ``input_to_drawn_ms_p50``, ``input_to_drawn_ms_p95``, ``input_to_drawn_ms_max`` (ms, ``nan``
  with no sample), ``samples``, ``frames_per_s`` (the scene's frames a second, median of the
  page's reports), ``renderer`` (the page's WebGL renderer string: a software renderer shows
  as SwiftShader or llvmpipe), ``reports``, ``inputs`` (the input changes the session took in),
  ``unstamped`` (changes of the session's device that arrived without the page's number: not
  measurable) and ``status`` (``ok``, ``no input`` (no change arrived at all), ``partial: ...``
  or ``failed: ...``: a failed measurement, or one with unstamped changes, says so); written
  at the end, before the end record.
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
:func:`hitl_app.log.reader.read_session` reports the first tick's under those names
(the open's as ``open_time`` and ``open_time_ns``).

Non-finite values. JSON has no NaN or Infinity, Python's ``json`` writes them anyway by
default, and Foxglove rejects both the literals and ``"type": ["number", "null"]``. So a field
whose value holds a non-finite float anywhere (a scalar, or any element of a list) is dropped
from that message and its name (dotted for nested objects, e.g. ``"timestamp.sec"``) is added
to the message's ``nonfinite`` string array. Every field keeps a single schema type, Foxglove
plots a gap, and :meth:`hitl_app.log.reader.SessionData.arrays` gives NaN there. The kind
(NaN, +inf, -inf) is not kept. ``t`` and ``nonfinite`` are reserved field names.

Crash safety. The mcap writer buffers a whole chunk (1 MiB, about 40 s here) before it writes
anything; the thread therefore calls ``writer.flush()`` (mcap >= 1.5, which closes the chunk)
and ``os.fsync`` every ``flush_period_s`` of log time or of wall time, whichever comes first,
between two ticks: before the first message with a later ``t`` (or when the queue stays empty
for a period), so that a chunk holds whole ticks. A ``kill -9`` loses the messages of the open
chunk and those still queued, whole ticks: at most about ``flush_period_s`` plus the queue
lag. :func:`hitl_app.log.reader.read_session` reads such a file and
:func:`hitl_app.log.recover.recover_session` writes an indexed copy.

Cost on the loop. :meth:`SessionLogWriter.log` checks the topic and puts a tuple on a queue
(about a microsecond); serialisation, compression, writing and fsync happen on the thread.
The fields dict and its values are handed over: do not mutate them after the call.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hitl_app.errors import SessionLogError

LAYOUT_NAME = "hitl_app.session"
LAYOUT_NUMBER = 1
LAYOUT_VERSION = f"{LAYOUT_NAME}/{LAYOUT_NUMBER}"
SESSION_METADATA = "hitl_app.session"
START_METADATA = "hitl_app.session_start"
END_METADATA = "hitl_app.session_end"
CONFIG_ATTACHMENT = "config.json"
DISPLAY_METADATA = "hitl_app.display"
#: The Foxglove layout the log opens with (:mod:`hitl_app.log.foxglove_layout`).
LAYOUT_METADATA = "foxglove.layout"
PROFILE = "hitl_app"
RESERVED_FIELDS = ("t", "nonfinite")
TICK_TOPIC = "/plant/state"
EVENTS_TOPIC = "/events"
DISPLAY_TOPIC = "/display"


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
                " unstable, no_improvement, gain_step, unsettled, implausible_law"
                " (hitl_app.sim.controller.ADAPTATION_CODES)"
            ),
            "reason": string("why the design was accepted or rejected"),
            "route": string(
                "which design it is: cost (for the identified cost: the participant"
                " re-equilibrates against the new design) or law (against the participant's"
                " estimated law K_h_hat, delay and lag held fixed, taken when no cost has"
                " explained the participant for controller.law_after_s; hitl_app.sim.law_route)"
                " or model (a gain step against the participant's law with a dead band, when no"
                " linear law fits, hitl_app.sim.model_route; or, on the arrow keys, against a"
                " relay law through the keyboard's ramp, hitl_app.sim.key_route)"
            ),
            "route_why": string(
                "for the law and model routes: the cost route's verdict that sent it there (its"
                " code and reason: not_identifiable, inconsistent_gain, ...). For the cost"
                " route: empty; or '<code>: a rival model' when a rival model of the"
                " participant (another delay and lag) that a cost explains took the place of"
                " the model in force, which got <code> (hitl_app.sim.rival_identification); or"
                " '<code>: a rival model that a cost explains, its design not taken' on the"
                " model in force's rejection when such a rival was found but its design was not"
                " taken (the fallback to the offline design does not count these verdicts)"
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
