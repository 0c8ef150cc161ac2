"""Offline replay of a logged session: re-run estimation, identification and design.

:func:`replay_session` reads a finished or crashed log (:func:`read_session`), rebuilds the
arrays and feeds the logged ``(x, u_h)`` of every tick through the same controller code the
session ran. With the logged config, adaptations start at the logged ticks and take effect at
the logged ticks (``/design``: ``tick``, ``tick_applied``), so the re-run reproduces the online
estimates exactly (``max_abs_diff == 0``). With overrides (``--set
controller.forgetting=0.99``, another adaptation period, ...) it answers what-if questions on
the same data: the adaptations then run when due and take effect at the next tick. The
estimates are computed on the logged states: a replay re-analyses the session.

A what-if also gets its own trajectory (:func:`whatif_trajectory`), so that its RMSE and
J_g stand beside the logged ones: the plant is stepped from the logged first state with the
logged disturbance ``w``, the automation's what-if gains ``u_a = -K_a x``, and the participant
modelled as their logged input corrected by their logged estimated gain for the change of
state, ``u_h = u_h,logged - K_h_hat,logged (x - x_logged)`` (a person who reacts to the
error with the gain the session estimated; the part of their input the gain does not
explain, remnant and intent, is kept as it was). A what-if that changes nothing gives the
logged trajectory back (to rounding). The participant's answer to a new automation beyond
their estimated gain cannot be known from a log: this is a model, said so in its output.

A damaged log (:attr:`SessionData.damage <hitl_app.log.reader.SessionData.damage>`)
lacks the ticks of its damaged chunks, and a tick whose logged value was dropped as
non-finite lacks that value: the replay goes on after each gap with the ticks that follow
(``missing`` names the gaps; an adaptation due in a gap takes effect at the first tick after
it). The estimator then sees fewer samples than the session did, so the re-run is
exact up to the first gap and ``max_abs_diff`` covers those ticks only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hitl_app.config import SessionConfig, apply_overrides, validate_config
from hitl_app.errors import ConfigError, LogFormatError
from hitl_app.files import shown
from hitl_app.log.meaning import end_kind, end_reason, missing_ranges
from hitl_app.log.reader import SessionData, read_session
from hitl_app.sim import metrics
from hitl_app.sim.controller import Adaptation, SharedController

#: The channels a replay reads (the others are not decoded).
REPLAY_TOPICS = ("/plant/state", "/control", "/estimate", "/design", "/timing")


@dataclass
class ReplayResult:
    """The re-run of one session log."""

    path: Path
    config: SessionConfig
    faithful: bool  # no overrides: adaptations at the logged ticks
    ticks: int
    crashed: bool
    t: np.ndarray
    x: np.ndarray
    u_h: np.ndarray
    u_a: np.ndarray
    K_h_hat: np.ndarray  # re-run
    K_h_hat_logged: np.ndarray
    K_a: np.ndarray  # re-run, in force at each tick
    adaptations: list[Adaptation] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    tick: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # the ticks replayed
    missing: list[tuple[int, int]] = field(default_factory=list)  # gaps (first, last)
    damage: str = ""  # what the reader skipped (one line), "" for an intact log
    end: dict | None = None  # the log's end record (None: crashed)
    ticks_logged: int = 0  # the end record's tick count, else the /plant/state messages read
    partial_ticks: list[int] = field(default_factory=list)  # logged, but a value is missing
    whatif: dict | None = None  # the what-if's own trajectory (x, u_h, u_a), None: faithful

    @property
    def max_abs_diff(self) -> float:
        """Largest |re-run - logged| over the estimates of every tick before the first gap
        (all of them for an intact log)."""
        rows = self.tick < self.missing[0][0] if self.missing else slice(None)
        diff = np.abs(self.K_h_hat[rows] - self.K_h_hat_logged[rows])
        return float(np.max(diff)) if diff.size else 0.0

    def summary(self) -> dict:
        cfg = self.config
        t_change = cfg.human.schedule[0].t_s if cfg.human.schedule else None
        sim = self.metadata.get("participant_kind") == "simulated"
        d_m = self.x[:, 0]
        rmse = metrics.rmse
        out = {
            "path": str(self.path),
            "participant": self.metadata.get("participant"),
            "session": self.metadata.get("session"),
            "condition": self.metadata.get("condition"),
            "ticks": self.ticks,
            "ticks_logged": self.ticks_logged,
            "partial_ticks": self.partial_ticks,
            "duration_s": self.ticks * cfg.dt,
            "ended": end_kind(self.end),
            "end_reason": end_reason(self.end),
            "crashed": self.crashed,
            "recovered": end_kind(self.end) == "recovered",
            "damaged": bool(self.damage),
            "damage": self.damage,
            "missing_ticks": [list(r) for r in self.missing],
            "faithful": self.faithful,
            "max_abs_diff": self.max_abs_diff,
            "rmse": rmse(d_m),
            "adaptations_accepted": sum(a.accepted for a in self.adaptations),
            "adaptations_rejected": sum(not a.accepted for a in self.adaptations),
            "final_K_h_hat": self.K_h_hat[-1].tolist() if self.ticks else None,
            "final_K_a": self.K_a[-1].tolist() if self.ticks else None,
            "timing": self.timing,
        }
        q_g, r_g = np.asarray(cfg.game.Q_g, float), np.asarray(cfg.game.R_g, float)
        out["J_g"] = self._J_g(self.x, self.u_h, self.u_a)
        if sim and t_change is not None:
            out["rmse_before"] = rmse(d_m[self.t < t_change])
            out["rmse_after"] = rmse(d_m[self.t >= t_change])
        if self.whatif is not None:
            w = self.whatif
            out["whatif"] = {
                "rmse": rmse(w["x"][:, 0]),
                "J_g": self._J_g(w["x"], w["u_h"], w["u_a"]),
                "model": "the logged participant input, corrected by their logged estimated"
                " gain for the change of state; the automation's what-if gains",
                "Q_g": q_g.tolist(),
                "R_g": r_g.tolist(),
            }
        return out

    def _J_g(self, x: np.ndarray, u_h: np.ndarray, u_a: np.ndarray) -> float | None:
        """J_g incurred with the replay's config's ``Q_g``, ``R_g`` (logged and what-if alike)."""
        q_g = np.asarray(self.config.game.Q_g, float).ravel()
        if not len(x) or x.shape[1] != len(q_g):
            return None
        return metrics.incurred_global_cost(
            x, u_h, u_a, Q_g=q_g, R_g=self.config.game.R_g, dt=self.config.dt
        )


def whatif_trajectory(
    config: SessionConfig,
    ticks: np.ndarray,
    x: np.ndarray,
    u_h: np.ndarray,
    w: np.ndarray,
    K_h_logged: np.ndarray,
    K_a: np.ndarray,
) -> dict[str, np.ndarray]:
    """The what-if's trajectory (module docstring): ``x`` (T, n), ``u_h``, ``u_a`` (T,).

    ``x_wi[0] = x[0]``; ``u_a = -K_a[i] x_wi[i]``; ``u_h = u_h[i] - K_h_logged[i] (x_wi[i] -
    x[i])``; ``x_wi[i+1] = Ad x_wi[i] + Bd_h u_h + Bd_a u_a + Ed w[i]``. After a gap in the
    ticks (a damaged log) it starts again from the logged state."""
    from hitl_app.sim.plant import continuous_matrices, discretize_zoh, step_state

    model = discretize_zoh(continuous_matrices(config.game), config.dt)
    n = len(ticks)
    xw = np.empty_like(x)
    uh = np.empty(n)
    ua = np.empty(n)
    for i in range(n):
        if i == 0 or ticks[i] != ticks[i - 1] + 1 or not np.all(np.isfinite(w[i - 1])):
            xw[i] = x[i]
        else:
            xw[i] = step_state(model, xw[i - 1], uh[i - 1], ua[i - 1], w[i - 1])
        dx = xw[i] - x[i]
        uh[i] = u_h[i] - float(K_h_logged[i] @ dx)
        ua[i] = -float(K_a[i] @ xw[i])
    return {"x": xw, "u_h": uh, "u_a": ua}


def _ticks_of(msgs: list[dict]) -> dict[int, int]:
    return {
        int(m["tick"]): i
        for i, m in enumerate(msgs)
        if isinstance(m.get("tick"), int) and not isinstance(m.get("tick"), bool)
    }


def _numbers(msgs: list[dict], key: str) -> np.ndarray:
    """``msgs[i][key]`` as floats, NaN where it is missing or not a number."""
    out = np.full(len(msgs), np.nan)
    for i, m in enumerate(msgs):
        v = m.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool):
            out[i] = v
    return out


def _timing_summary(data: SessionData) -> dict:
    """:func:`hitl_app.sim.metrics.timing_summary` of the log's ``/timing`` records."""
    msgs = data.messages.get("/timing", [])
    if not msgs:
        return {}
    tick, jitter, compute = (_numbers(msgs, key) for key in ("tick", "jitter", "compute"))
    period = 1.0 / float(data.config.get("rate_hz", 25.0))
    return metrics.timing_summary(tick, jitter, compute, period)


def replay_session(path: str | Path, overrides: list[str] | tuple = ()) -> ReplayResult:
    """Re-run a session log's estimation, identification and design (module docstring).

    Raises
    ------
    LogFormatError
        Not a hitl_app session log, a newer layout, or a log without a usable config.
    ConfigError
        An override names no setting or has a bad value.
    """
    data = read_session(path, topics=REPLAY_TOPICS)
    try:
        config = validate_config(data.config, source=f"{shown(path)}: logged config")
    except ConfigError as err:
        raise LogFormatError(str(err)) from None
    config = apply_overrides(config, list(overrides))
    faithful = not overrides

    S = data.messages.get("/plant/state", [])
    C = data.messages.get("/control", [])
    E = data.messages.get("/estimate", [])
    state_idx = _ticks_of(S)
    control_idx = _ticks_of(C)
    est_idx = _ticks_of(E)
    n = len(config.game.A)

    def whole(k: int) -> bool:  # every value a tick needs is there (none dropped as non-finite)
        x = S[state_idx[k]].get("x")
        c, e = C[control_idx[k]], E[est_idx[k]]
        return (
            isinstance(x, list)
            and len(x) == n
            and all(isinstance(c.get(f), int | float) for f in ("u_h", "u_a"))
            and isinstance(e.get("K_h_hat"), list)
            and len(e["K_h_hat"]) == n
        )

    ticks = np.array(
        sorted(k for k in state_idx if k >= 0 and k in control_idx and k in est_idx and whole(k)),
        int,
    )
    if not len(ticks):
        raise LogFormatError(
            f"{shown(path)}: no whole tick in the log (it ended or was cut within its first"
            " chunk, or every tick lacks a value): nothing to replay"
        )
    missing = missing_ranges(ticks.tolist(), data.end if data.damaged else None)
    whole_set = set(ticks.tolist())
    partial = sorted(k for k in state_idx if k >= 0 and k not in whole_set)
    ticks_logged = len(S)
    if data.end is not None:
        try:
            ticks_logged = int(data.end.get("ticks", ""))
        except ValueError:
            pass
    n_ticks = len(ticks)
    x = np.array([S[state_idx[k]]["x"] for k in ticks], float).reshape(n_ticks, n)
    u_h = np.array([C[control_idx[k]]["u_h"] for k in ticks], float)
    u_a = np.array([C[control_idx[k]]["u_a"] for k in ticks], float)
    end_stop = [bool(C[control_idx[k]].get("end_stop", False)) for k in ticks]
    K_logged = np.array([E[est_idx[k]]["K_h_hat"] for k in ticks], float)
    K_logged = K_logged.reshape(n_ticks, n)

    true_cost = None
    if config.controller.mode == "oracle":  # the truth it re-designed with: read it too
        H = read_session(path, topics=["/sim/human"]).messages.get("/sim/human", [])
        if not H:
            raise LogFormatError(
                f"{shown(path)}: an oracle session without /sim/human cannot be replayed"
            )
        q_by_tick = {int(m["tick"]): np.array(m["Q_h"], float) for m in H}

        def true_cost(t, _dt=config.dt):
            return q_by_tick.get(int(round(t / _dt)), q_by_tick[max(q_by_tick)])

    controller = SharedController(config, true_cost=true_cost)
    starts: dict[int, int] = {}
    if faithful and config.controller.mode == "adaptive":
        for m in data.messages.get("/design", []):
            if "tick" in m and "tick_applied" in m:
                starts[int(m["tick"])] = int(m["tick_applied"])
    pending: dict[int, list[Adaptation]] = {}
    K_hat = np.empty((n_ticks, n))
    K_a = np.empty((n_ticks, n))
    adaptations: list[Adaptation] = []
    dt = config.dt
    for i, k in enumerate(ticks.tolist()):
        t = k * dt
        for due in sorted(d for d in pending if d <= k):  # due now, or in a gap before
            for result in pending.pop(due):
                adaptations.append(controller.apply(result, k))
        K_a[i] = controller.K_a[0]
        if faithful and controller.mode != "oracle":
            # the estimates the session made, then its adaptations at their logged ticks
            controller.observe(x[i], float(u_h[i]), float(u_a[i]), end_stop=end_stop[i])
            if k in starts:
                result = controller.problem.run(controller.job(k, t))
                pending.setdefault(starts[k], []).append(result)
        else:
            step = controller.step(
                k, t, x[i], float(u_h[i]), end_stop=end_stop[i], adapt=not faithful, eig=False
            )
            if step.adaptation is not None:
                adaptations.append(step.adaptation)
        K_hat[i] = controller.rls.K[0]
    whatif = None
    if not faithful:
        w = np.full((n_ticks, 2), np.nan)
        for i, k in enumerate(ticks.tolist()):
            wk = S[state_idx[k]].get("w")
            if isinstance(wk, list) and len(wk) == 2:
                w[i] = wk
        whatif = whatif_trajectory(config, ticks, x, u_h, w, K_logged, K_a)
    return ReplayResult(
        whatif=whatif,
        path=Path(path),
        config=config,
        faithful=faithful,
        ticks=n_ticks,
        crashed=data.crashed,
        t=ticks * dt,
        x=x,
        u_h=u_h,
        u_a=u_a,
        K_h_hat=K_hat,
        K_h_hat_logged=K_logged,
        K_a=K_a,
        adaptations=adaptations,
        metadata=dict(data.metadata),
        timing=_timing_summary(data),
        tick=ticks,
        missing=missing,
        damage=data.describe_damage(),
        end=None if data.end is None else dict(data.end),
        ticks_logged=ticks_logged,
        partial_ticks=partial,
    )
