"""One simulated run: plant, track, simulated participant and controller, tick by tick, no clock.

:func:`run_headless` steps one mode over a scenario as fast as the arithmetic allows and
returns every tick's values as arrays (:class:`Run`); an ``on_tick`` callback sees each
:class:`TickRecord` as it happens (the session layer logs them). :func:`summarize` turns a run
into the figures the paper compares: the RMSE of the manipulator deviation over the whole run
and before and after the human's change, the global objective actually incurred (over the
run and after the change), the vehicle's largest deviation and its time off the road, the
adaptations, the time the estimate needs to settle, and the worst closed-loop eigenvalue.
Same config and seed, bit-identical arrays.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hitl_app.config import SessionConfig
from hitl_app.sim import metrics
from hitl_app.sim.controller import Adaptation, ControlStep, SharedController
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.plant import VehicleManipulator
from hitl_app.sim.track import Track, build_track


@dataclass(frozen=True)
class TickRecord:
    """One tick of a run: the state at the tick's start and what everyone did."""

    k: int
    t: float
    s: float  # arc length driven, m
    x: np.ndarray  # state at t
    w: np.ndarray  # disturbance held over the tick
    u_h: float
    u_a: float
    control: ControlStep
    K_h_true: np.ndarray
    q_h_true: np.ndarray
    end_stop: bool = False  # u_h sat at the device's end stop (left out of the estimate)


@dataclass
class Run:
    """Arrays of a whole run, one row per tick (ticks = duration * rate)."""

    mode: str
    config: SessionConfig
    t: np.ndarray
    x: np.ndarray
    u_h: np.ndarray
    u_a: np.ndarray
    K_h_hat: np.ndarray
    K_h_true: np.ndarray
    K_a: np.ndarray
    q_a: np.ndarray
    q_h_true: np.ndarray
    q_h_hat: np.ndarray  # the last identified cost in force (NaN before the first)
    rls_trace: np.ndarray
    eig_est: np.ndarray  # real parts of eig(A - B_h K̂_h - B_a K_a)
    eig_true: np.ndarray  # real parts of eig(A - B_h K_h - B_a K_a)
    adaptations: list[Adaptation] = field(default_factory=list)
    restarts: list[float] = field(default_factory=list)  # times the estimate restarted, s


def closed_loop_eig_real(A, B_h, B_a, K_h, K_a) -> np.ndarray:
    """Sorted real parts of eig(A - B_h K_h - B_a K_a) for stacks K_h, K_a of shape (T, n)."""
    A_cl = A[None] - B_h[None] * K_h[:, None, :] - B_a[None] * K_a[:, None, :]
    return np.sort(np.linalg.eigvals(A_cl).real, axis=1)


def run_headless(
    config: SessionConfig,
    mode: str | None = None,
    *,
    track: Track | None = None,
    on_tick: Callable[[TickRecord], None] | None = None,
) -> Run:
    """Run ``mode`` (default: ``config.controller.mode``) over the scenario with the simulated
    participant; deterministic in ``config.seed``."""
    if mode is not None and mode != config.controller.mode:
        config = config.model_copy(
            update={"controller": config.controller.model_copy(update={"mode": mode})}
        )
    mode = config.controller.mode
    dt = config.dt
    track = track if track is not None else build_track(config.scenario, config.seed)
    plant = VehicleManipulator.from_config(config)
    g = config.game.matrices()
    A, B_h, B_a = g["A"], g["B"][0], g["B"][1]
    human = SimulatedHuman(config.human, A, B_h, B_a, dt=dt, seed=config.seed, keys=config.input)
    controller = SharedController(config, true_cost=human.cost_at)
    ticks = int(round(config.scenario.duration_s / dt))
    n = A.shape[0]

    def arr(*shape):
        return np.full((ticks, *shape), np.nan)

    out = Run(
        mode,
        config,
        np.arange(ticks) * dt,
        arr(n),
        arr(),
        arr(),
        arr(n),
        arr(n),
        arr(n),
        arr(n),
        arr(n),
        arr(n),
        arr(),
        arr(n),
        arr(n),
    )
    x = plant.reset(seed=config.seed)
    q_hat = np.full(n, np.nan)
    w = np.zeros(2)
    for k in range(ticks):
        t = k * dt
        human.respond_to(t, controller.q_a)
        u_h = human.act(x)
        step = controller.step(k, t, x, u_h, end_stop=human.saturated, eig=False)
        a = step.adaptation
        if step.restarted:
            out.restarts.append(t)
        if a is not None:
            out.adaptations.append(a)
            if a.accepted and a.estimate is not None:
                q_hat = a.estimate.q
        track.disturbance(t, t + dt, out=w)
        s = track.arc_length(t)
        if on_tick is not None:
            on_tick(
                TickRecord(
                    k,
                    t,
                    s,
                    x,
                    w.copy(),
                    u_h,
                    step.u_a,
                    step,
                    human.K.copy(),
                    human.q,
                    human.saturated,
                )
            )
        out.x[k] = x
        out.u_h[k] = u_h
        out.u_a[k] = step.u_a
        out.K_h_hat[k] = step.K_h_hat[0]
        out.K_h_true[k] = human.K[0]
        out.K_a[k] = step.K_a[0]
        out.q_a[k] = controller.q_a
        out.q_h_true[k] = human.q
        out.q_h_hat[k] = q_hat
        out.rls_trace[k] = step.rls_trace
        x = plant.step(u_h, step.u_a, w)
    out.eig_est = closed_loop_eig_real(A, B_h, B_a, out.K_h_hat, out.K_a)
    out.eig_true = closed_loop_eig_real(A, B_h, B_a, out.K_h_true, out.K_a)
    return out


def change_time(config: SessionConfig) -> float | None:
    """Time of the first change of the simulated human's cost (None if it never changes)."""
    return config.human.schedule[0].t_s if config.human.schedule else None


def settle_time(run: Run, t0: float, *, tol: float = metrics.SETTLE_TOL) -> float | None:
    """Seconds after t0 until |K̂_h - K_h| / |K_h| stays within ``tol`` to the end
    (:func:`hitl_app.sim.metrics.settle_time` over the run's arrays)."""
    return metrics.settle_time(
        run.t, metrics.relative_gain_error(run.K_h_hat, run.K_h_true), t0, tol=tol
    )


def incurred_global_cost(run: Run, *, since: float = 0.0) -> float:
    """J_g actually incurred from ``since`` (s) on
    (:func:`hitl_app.sim.metrics.incurred_global_cost` over the run's arrays)."""
    cfg = run.config.game
    m = run.t >= since
    return metrics.incurred_global_cost(
        run.x[m], run.u_h[m], run.u_a[m], Q_g=cfg.Q_g, R_g=cfg.R_g, dt=run.config.dt
    )


def summarize(run: Run) -> dict:
    """The per-mode figures of ``summary.json``."""
    t_ch = change_time(run.config)
    d_m = run.x[:, 0]
    before = d_m[run.t < t_ch] if t_ch is not None else d_m
    after = d_m[run.t >= t_ch] if t_ch is not None else d_m[:0]
    reasons: dict[str, int] = {}
    for a in run.adaptations:
        if not a.accepted:
            reasons[a.code] = reasons.get(a.code, 0) + 1
    final_err = float(metrics.relative_gain_error(run.K_h_hat[-1:], run.K_h_true[-1:])[0])
    return {
        "rmse": metrics.rmse(d_m),
        "rmse_before": metrics.rmse(before),
        "rmse_after": metrics.rmse(after),
        "J_g": incurred_global_cost(run),
        "J_g_after": incurred_global_cost(run, since=t_ch) if t_ch is not None else None,
        "max_abs_d_v": metrics.max_abs(run.x[:, 1]),
        "off_road_s": metrics.off_road_s(
            run.x[:, 1], run.config.scenario.road_width_m, run.config.dt
        ),
        "adaptations_accepted": sum(a.accepted for a in run.adaptations),
        "adaptations_rejected": sum(not a.accepted for a in run.adaptations),
        "estimate_restarts": [round(t, 2) for t in run.restarts],
        "rejection_reasons": reasons,
        "settle_s": settle_time(run, t_ch) if t_ch is not None else None,
        "final_K_h_rel_error": final_err,
        "max_eig_real": float(np.max(run.eig_true)),
        "final_K_a": run.K_a[-1].tolist(),
        "final_Q_a": run.q_a[-1].tolist(),
        "final_K_h": run.K_h_true[-1].tolist(),
        "final_K_h_hat": run.K_h_hat[-1].tolist(),
        "ticks": len(run.t),
    }
