"""A recorded session for watching: its ticks as arrays (:class:`Recording`) and the player's
clock over them (:class:`Player`). No viser, no socket: :mod:`hitl_app.gui.replay_view` shows
them with the participant's scene (:class:`~hitl_app.gui.participant.TrackScene`) and a page.

:class:`Recording` reads a session log (:func:`~hitl_app.log.reader.read_session`) alone: the
logged config gives the track, ``/plant/state`` the state and the arc length of every tick
(the scene's pose is :func:`~hitl_app.sim.plant.world_pose` of them, as the session's
``/track/reference`` was), ``/control``, ``/estimate``, ``/identification``, ``/design``,
``/eigenvalues`` and ``/timing`` the console's plots (the same columns as its live
:class:`~hitl_app.gui.experimenter.History`), and ``/events`` the moments to mark, with the
designs the automation took in and the restarts of the estimate. The vehicle is off the road
where ``|d_v|`` exceeds half the road's width (the live session's test,
:class:`~hitl_app.session.runtime.SessionWatch`). With what-ifs (``--set``) it also holds the
re-run's automation gains, estimates and trajectory from
:func:`~hitl_app.session.replay.replay_session`, and the tip that trajectory puts in the
world, tick by tick beside the logged ones.

:class:`Player` is the clock: a position in session time that advances by the wall time
times the speed while playing and stops at the last tick; the tick shown is the last logged
tick at or before it, so a gap in a damaged log is stepped over, never drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hitl_app.config import SessionConfig, validate_config
from hitl_app.errors import ConfigError, LogFormatError
from hitl_app.files import shown
from hitl_app.log.meaning import end_reason
from hitl_app.log.reader import read_session
from hitl_app.session.snapshot import Snapshot, pose_fields
from hitl_app.sim.plant import world_pose
from hitl_app.sim.track import Track, build_track

__all__ = ["MAX_SPEED", "MIN_SPEED", "SPEEDS", "Player", "Recording"]

MIN_SPEED, MAX_SPEED = 0.25, 8.0
SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)  # the page's choices
#: The topics a recording reads (the scene's, the plots', the events').
TOPICS = (
    "/plant/state", "/control", "/estimate", "/identification", "/design", "/eigenvalues",
    "/timing", "/events", "/input/raw",
)  # fmt: skip


def _by_tick(msgs: list[dict], key: str = "tick") -> dict[int, dict]:
    out = {}
    for m in msgs:
        k = m.get(key)
        if isinstance(k, int) and not isinstance(k, bool):
            out[k] = m
    return out


def _vec(m: dict | None, key: str, n: int) -> list[float]:
    v = None if m is None else m.get(key)
    if isinstance(v, list) and len(v) >= 1:
        v = [float(a) if isinstance(a, int | float) and not isinstance(a, bool) else math.nan
             for a in v[:n]]  # fmt: skip
        return v + [math.nan] * (n - len(v))
    return [math.nan] * n


def _num(m: dict | None, key: str) -> float:
    v = None if m is None else m.get(key)
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _input_text(m: dict | None) -> str:
    """The tick's input device and what happened to its value (``/input/raw``): "slider",
    "gamepad: stale, neutral"."""
    if m is None:
        return ""
    flags = m.get("flags")
    flags = [str(f) for f in flags] if isinstance(flags, list) else []
    device = str(m.get("device", "?"))
    return f"{device}: {', '.join(flags)}" if flags else device


def _spans(flags: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges ``(first, last)`` where ``flags`` is true."""
    out, start = [], None
    for i, f in enumerate(flags.tolist()):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(flags) - 1))
    return out


@dataclass
class Recording:
    """A session log's ticks for the replay view (module docstring). Rows are the logged
    ticks with a state (:attr:`ticks`, ascending; a damaged log's gaps are absent)."""

    path: Path
    config: SessionConfig
    track: Track
    metadata: dict
    ticks: np.ndarray  # (n,) int
    t: np.ndarray  # (n,) s
    x: np.ndarray  # (n, 3): d_m, d_v, psi
    s: np.ndarray  # (n,) arc length, m
    u_h: np.ndarray
    u_a: np.ndarray
    K_h_hat: np.ndarray  # (n, 3)
    K_a: np.ndarray  # (n, 3), in force
    q_h_hat: np.ndarray  # (n, 3), the identified cost in force (NaN before the first)
    eig: np.ndarray  # (n, 3)
    jitter_ms: np.ndarray
    compute_ms: np.ndarray
    off_road: np.ndarray  # (n,) bool
    events: list[dict] = field(default_factory=list)  # {i, tick, t, level, kind, text}
    end_reason: str = ""
    whatif: dict | None = None  # {set, K_a, K_h_hat, x, u_h, u_a, tip, summary} (rows as above)
    inputs: list[str] = field(default_factory=list)  # the device and its flags (/input/raw)

    # ------------------------------------------------------------------ reading
    @classmethod
    def read(cls, path: str | Path, overrides: list[str] | tuple = ()) -> Recording:
        """The recording of a session log; with ``overrides`` (``KEY=VALUE``) the what-if
        re-run (:func:`~hitl_app.session.replay.replay_session`) beside it.

        Raises
        ------
        LogFormatError
            Not a session log, no usable config, or no tick with a state.
        ConfigError
            An override names no setting or has a bad value.
        """
        path = Path(path)
        if path.is_dir():
            raise LogFormatError(f"{shown(path)} is a folder: the replay view shows one log")
        data = read_session(path, topics=TOPICS)
        try:
            config = validate_config(data.config, source=f"{shown(path)}: logged config")
        except ConfigError as err:
            raise LogFormatError(str(err)) from None
        n_x = len(config.game.A)
        states = {}
        for k, m in _by_tick(data.messages.get("/plant/state", [])).items():
            x, s = m.get("x"), m.get("s")
            if k >= 0 and isinstance(x, list) and len(x) == n_x and isinstance(s, int | float):
                states[k] = m
        if not states:
            raise LogFormatError(
                f"{shown(path)}: no tick with a state in the log (it ended or was cut within"
                " its first chunk): nothing to watch"
            )
        ticks = np.array(sorted(states), int)
        n = len(ticks)
        dt = config.dt
        control = _by_tick(data.messages.get("/control", []))
        est = _by_tick(data.messages.get("/estimate", []))
        eig = _by_tick(data.messages.get("/eigenvalues", []))
        timing = _by_tick(data.messages.get("/timing", []))
        raw = _by_tick(data.messages.get("/input/raw", []))
        C = [control.get(k) for k in ticks.tolist()]
        E = [est.get(k) for k in ticks.tolist()]
        T = [timing.get(k) for k in ticks.tolist()]
        x = np.array([states[k]["x"] for k in ticks.tolist()], float).reshape(n, n_x)
        road_half = 0.5 * float(config.scenario.road_width_m)
        rec = cls(
            path=path,
            config=config,
            track=build_track(config.scenario, config.seed),
            metadata=dict(data.metadata),
            ticks=ticks,
            t=ticks * dt,
            x=x,
            s=np.array([float(states[k]["s"]) for k in ticks.tolist()]),
            u_h=np.array([_num(c, "u_h") for c in C]),
            u_a=np.array([_num(c, "u_a") for c in C]),
            K_h_hat=np.array([_vec(e, "K_h_hat", n_x) for e in E]).reshape(n, n_x),
            K_a=np.array([_vec(c, "K_a", n_x) for c in C]).reshape(n, n_x),
            q_h_hat=cls._q_h_hat(ticks, data.messages, n_x),
            eig=np.array([_vec(eig.get(k), "real", 3) for k in ticks.tolist()]).reshape(n, 3),
            jitter_ms=np.array([_num(m, "jitter") for m in T]) * 1e3,
            compute_ms=np.array([_num(m, "compute") for m in T]) * 1e3,
            off_road=np.abs(x[:, 1]) > road_half,
            end_reason=end_reason(data.end),
            inputs=[_input_text(raw.get(k)) for k in ticks.tolist()],
        )
        rec.events = recorded_events(rec, data.messages)
        if overrides:
            rec.whatif = whatif_rows(rec, list(overrides))
        return rec

    @staticmethod
    def _q_h_hat(ticks: np.ndarray, messages, n: int) -> np.ndarray:
        """The identified cost in force at each tick: an identification is taken in at its
        design's ``tick_applied`` (its own tick when the log has no design of it)."""
        applied = {
            k: int(m["tick_applied"])
            for k, m in _by_tick(messages.get("/design", [])).items()
            if isinstance(m.get("tick_applied"), int)
        }
        changes = sorted(
            (applied.get(k, k), _vec(m, "Q_h_hat", n))
            for k, m in _by_tick(messages.get("/identification", [])).items()
            if m.get("found") is True
        )
        out = np.full((len(ticks), n), np.nan)
        for k, q in changes:
            out[ticks >= k] = q
        return out

    def index_of(self, tick: int) -> int:
        """The row of the last logged tick at or before ``tick`` (the first row before it)."""
        return max(0, int(np.searchsorted(self.ticks, int(tick), side="right")) - 1)

    @property
    def road_half(self) -> float:
        return 0.5 * float(self.config.scenario.road_width_m)

    # ------------------------------------------------------------------ what the view draws
    def __len__(self) -> int:
        return len(self.ticks)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) + self.config.dt

    def snapshot(self, i: int) -> Snapshot:
        """Row ``i`` as the participant's scene draws a tick: the logged state at its tick's
        start, where the session's ``/track/reference`` put it."""
        x = self.x[i]
        pose = world_pose(self.track, float(self.s[i]), x)
        return Snapshot(
            k=int(self.ticks[i]),
            t=float(self.t[i]),
            s=float(self.s[i]),
            x=tuple(float(v) for v in x),
            u_h=float(self.u_h[i]),
            u_a=float(self.u_a[i]),
            K_h_hat=tuple(self.K_h_hat[i].tolist()),
            K_a=tuple(self.K_a[i].tolist()),
            **pose_fields(pose),
            off_road=bool(self.off_road[i]),
            state="replay",
        )

    def whatif_tip(self, i: int) -> tuple[float, float] | None:
        if self.whatif is None or not np.all(np.isfinite(self.whatif["tip"][i])):
            return None
        return (float(self.whatif["tip"][i][0]), float(self.whatif["tip"][i][1]))

    def readout(self, i: int) -> dict[str, Any]:
        """Row ``i``'s values for the page's readout (None where the log has none)."""

        def f(v) -> float | None:
            v = float(v)
            return v if math.isfinite(v) else None

        out = {
            "i": int(i),
            "k": int(self.ticks[i]),
            "t": float(self.t[i]),
            "d_m": f(self.x[i, 0]),
            "d_v": f(self.x[i, 1]),
            "psi": f(self.x[i, 2]),
            "u_h": f(self.u_h[i]),
            "u_a": f(self.u_a[i]),
            "K_h_hat": [f(v) for v in self.K_h_hat[i]],
            "K_a": [f(v) for v in self.K_a[i]],
            "off_road": bool(self.off_road[i]),
            "input": self.inputs[i] if i < len(self.inputs) else "",
        }
        if self.whatif is not None:
            w = self.whatif
            out["whatif"] = {
                "d_m": f(w["x"][i, 0]),
                "d_v": f(w["x"][i, 1]),
                "psi": f(w["x"][i, 2]),
                "u_h": f(w["u_h"][i]),
                "u_a": f(w["u_a"][i]),
                "K_a": [f(v) for v in w["K_a"][i]],
                "K_h_hat": [f(v) for v in w["K_h_hat"][i]],
            }
        return out

    def columns(self) -> dict[str, np.ndarray]:
        """The console's plot columns (:class:`~hitl_app.gui.experimenter.History`'s names)
        and ``d_v``; with a what-if, its columns as ``NAME~``."""
        cols = {"t": self.t, "d_m": self.x[:, 0], "d_v": self.x[:, 1]}
        cols |= {"u_h": self.u_h, "u_a": self.u_a}
        for j in range(3):
            cols[f"K_h_hat{j}"] = self.K_h_hat[:, j]
            cols[f"K_a{j}"] = self.K_a[:, j]
            cols[f"Q_h_hat{j}"] = self.q_h_hat[:, j]
            cols[f"eig{j}"] = self.eig[:, j]
        cols["jitter_ms"], cols["compute_ms"] = self.jitter_ms, self.compute_ms
        if self.whatif is not None:
            w = self.whatif
            cols["d_m~"], cols["d_v~"] = w["x"][:, 0], w["x"][:, 1]
            cols["u_h~"], cols["u_a~"] = w["u_h"], w["u_a"]
            for j in range(3):
                cols[f"K_a{j}~"] = w["K_a"][:, j]
                cols[f"K_h_hat{j}~"] = w["K_h_hat"][:, j]
        return cols

    def title(self) -> str:
        m = self.metadata
        parts = [
            f"participant {m.get('participant', '?')}",
            f"session {m.get('session', '?')}",
            m.get("condition", ""),
            f"study {m.get('study', '?')}",
        ]
        if m.get("participant_kind") == "simulated":
            parts.append("simulated participant")
        return ", ".join(p for p in parts if p)


def recorded_events(rec: Recording, messages) -> list[dict]:
    """The session's events, the designs taken in, the estimate's restarts and (for a log
    without off-road events: a headless run) the off-road spans, in time order."""
    dt = rec.config.dt
    out = []

    def add(tick: int, level: int, kind: str, text: str) -> None:
        i = rec.index_of(tick)
        out.append({"i": i, "tick": int(tick), "t": tick * dt, "level": level,
                    "kind": kind, "text": text})  # fmt: skip

    for m in messages.get("/events", []):
        t = _num(m, "t")
        if not math.isfinite(t):
            continue
        level = m.get("level") if isinstance(m.get("level"), int) else 2
        text = str(m.get("message", ""))
        kind = "off road" if text.startswith("off road") else "event"
        add(int(round(t / dt)), level, kind, text)
    for m in messages.get("/design", []):
        if m.get("accepted") is True and isinstance(m.get("tick_applied"), int):
            K = ", ".join(f"{v:.3g}" for v in _vec(m, "K_a", len(rec.config.game.A)))
            route = m.get("route", "cost")
            add(m["tick_applied"], 2, "design", f"automation changed: K_a = [{K}] ({route})")
    for m in messages.get("/estimate", []):
        if m.get("restarted") is True and isinstance(m.get("tick"), int):
            add(m["tick"], 3, "estimate", "the estimate restarted: the participant changed")
    if not any(e["kind"] == "off road" for e in out):
        for a, b in _spans(rec.off_road):
            side = "left" if rec.x[a, 1] > 0 else "right"
            dur = (b - a + 1) * dt
            add(int(rec.ticks[a]), 3, "off road",
                f"off road on the {side} for {dur:.2f} s (|d_v| > {rec.road_half:g} m;"
                " from the states: this log has no off-road events)")  # fmt: skip
    out.sort(key=lambda e: (e["tick"], e["kind"] != "event"))
    return out


def whatif_rows(rec: Recording, overrides: list[str]) -> dict:
    """The what-if's re-run on the recording's rows (NaN where it has no tick)."""
    from hitl_app.session.replay import replay_session

    r = replay_session(rec.path, overrides)
    n, n_x = len(rec.ticks), rec.x.shape[1]
    rows = np.searchsorted(rec.ticks, r.tick)
    ok = (rows < n) & (rec.ticks[np.minimum(rows, n - 1)] == r.tick)
    rows, src = rows[ok], np.flatnonzero(ok)

    def put(a: np.ndarray, width: int | None) -> np.ndarray:
        out = np.full((n,) if width is None else (n, width), np.nan)
        out[rows] = a[src]
        return out

    w = r.whatif or {"x": r.x, "u_h": r.u_h, "u_a": r.u_a}
    x = put(w["x"], n_x)
    tip = np.full((n, 2), np.nan)
    for i in rows.tolist():
        tip[i] = world_pose(rec.track, float(rec.s[i]), x[i]).tip
    summary = r.summary()
    return {
        "set": overrides,
        "K_a": put(r.K_a, n_x),
        "K_h_hat": put(r.K_h_hat, n_x),
        "x": x,
        "u_h": put(w["u_h"], None),
        "u_a": put(w["u_a"], None),
        "tip": tip,
        "summary": {
            "rmse": summary.get("whatif", {}).get("rmse", summary["rmse"]),
            "rmse_logged": summary["rmse"],
            "J_g": summary.get("whatif", {}).get("J_g"),
            "J_g_logged": summary.get("J_g"),
            "accepted": summary["adaptations_accepted"],
            "rejected": summary["adaptations_rejected"],
            "model": summary.get("whatif", {}).get("model", ""),
        },
    }


class Player:
    """The replay's clock over a recording's rows (module docstring): :attr:`i` the row
    shown, :attr:`position` the session time, :attr:`playing`, :attr:`speed`."""

    def __init__(self, t: np.ndarray, ticks: np.ndarray) -> None:
        if len(t) == 0 or len(t) != len(ticks):
            raise ValueError("a player needs one time per tick, and at least one tick")
        self.t = np.asarray(t, float)
        self.ticks = np.asarray(ticks, int)
        self.i = 0
        self.position = float(self.t[0])
        self.playing = False
        self.speed = 1.0

    @property
    def last(self) -> int:
        return len(self.t) - 1

    def play(self) -> None:
        """Play on (from the start again when at the end)."""
        if self.i >= self.last:
            self.seek_index(0)
        self.playing = True

    def pause(self) -> None:
        self.playing = False

    def set_speed(self, speed: float) -> None:
        """The speed, clamped to [:data:`MIN_SPEED`, :data:`MAX_SPEED`]; ValueError for a
        value that is no finite number."""
        v = float(speed)
        if not math.isfinite(v):
            raise ValueError(f"speed {speed!r} is not a number")
        self.speed = min(max(v, MIN_SPEED), MAX_SPEED)

    def seek_index(self, i: int) -> None:
        self.i = min(max(int(i), 0), self.last)
        self.position = float(self.t[self.i])

    def seek_tick(self, tick: int) -> None:
        """To the last logged tick at or before ``tick`` (the first one if it is earlier)."""
        self.seek_index(int(np.searchsorted(self.ticks, int(tick), side="right")) - 1)

    def seek_time(self, t: float) -> None:
        """To the last logged tick at or before session time ``t``."""
        self.seek_index(int(np.searchsorted(self.t, float(t) + 1e-9, side="right")) - 1)

    def step(self, n: int) -> None:
        """``n`` logged ticks on (back when negative); pauses."""
        self.playing = False
        self.seek_index(self.i + int(n))

    def advance(self, wall_s: float) -> bool:
        """``wall_s`` of wall time passed: while playing, the position moves on by it times
        the speed and the row follows (at the last tick the player stops). Returns whether
        the row changed."""
        if not self.playing or wall_s <= 0:
            return False
        before = self.i
        self.position += float(wall_s) * self.speed
        i = int(np.searchsorted(self.t, self.position + 1e-9, side="right")) - 1
        if i >= self.last:
            i = self.last
            self.playing = False
            self.position = float(self.t[i])
        self.i = max(i, 0)
        return self.i != before

    def state(self) -> dict[str, Any]:
        return {
            "i": self.i,
            "k": int(self.ticks[self.i]),
            "t": float(self.t[self.i]),
            "playing": self.playing,
            "speed": self.speed,
        }
