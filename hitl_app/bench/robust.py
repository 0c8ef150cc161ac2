"""``hitl-app bench --only robust``: one adaptation with the robust estimator and guard
beside the paper's, and the robustness grid of participant models
(``hitl_app.sim.robustness``).
"""

from __future__ import annotations

import time

import numpy as np

from hitl_app.bench.timing import Timing
from hitl_app.bench.timing import single as _single
from hitl_app.bench.timing import summarize as _timing
from hitl_app.config import load_preset


def robustness_results(
    seeds: list[int], *, jobs: int = 2, cells: list[str] | None = None, on_result=None
) -> list:
    """Every cell of :data:`hitl_app.sim.robustness.CELLS` (or those named in ``cells``) for
    every seed, in ``jobs`` worker processes; ``on_result(result)`` sees each as it comes."""
    from concurrent.futures import ProcessPoolExecutor

    from hitl_app.sim.robustness import CELLS, run_cell

    chosen = [c for c in CELLS if cells is None or c.name in cells]
    work = [(c, s) for c in chosen for s in seeds]
    out = []
    if jobs <= 1:
        for c, s in work:
            out.append(run_cell(c, s))
            if on_result is not None:
                on_result(out[-1])
        return out
    with ProcessPoolExecutor(jobs) as ex:
        for r in ex.map(run_cell, *zip(*work, strict=True)):
            out.append(r)
            if on_result is not None:
                on_result(r)
    return out


#: The grid's seeds: ten a cell (``--quick``: two). No test uses 0-9 beyond seed 0.
GRID_SEEDS = list(range(10))
QUICK_SEEDS = [0, 1]


PAPER_GUARD = [
    "controller.law_route=false",
    "controller.follow_response=false",
    "controller.max_delay_s=0",
    "controller.lag_candidates_s=[0]",
    "controller.remnant_corr_candidates_s=[0]",
    "controller.min_fit=-1e9",
    "controller.confidence_sigma=0",
    "controller.max_log_step=null",
    "controller.require_improvement=false",
    "controller.max_identification_residual=1e9",
    "controller.fallback_after_s=1e9",
    "controller.change_threshold=null",
    "controller.tracking_tolerance=null",
    # the paper's design converges (an unconverged one in force, with no guard against it,
    # makes the next designs start cold)
    "controller.design_max_iterations=30",
]


def adaptation_times_ms(cfg, duration_s: float) -> np.ndarray:
    """Wall time of every adaptation of a headless run of ``cfg``, each timed on its own."""
    from hitl_app.sim.controller import SharedController
    from hitl_app.sim.human import SimulatedHuman
    from hitl_app.sim.plant import VehicleManipulator
    from hitl_app.sim.track import build_track

    g = cfg.game.matrices()
    ctl = SharedController(cfg)
    human = SimulatedHuman(
        cfg.human, g["A"], g["B"][0], g["B"][1], dt=cfg.dt, seed=cfg.seed, keys=cfg.input
    )
    plant, track = VehicleManipulator.from_config(cfg), build_track(cfg.scenario, cfg.seed)
    x, w = plant.reset(seed=cfg.seed), np.zeros(2)
    times = []
    for k in range(int(round(duration_s / cfg.dt))):
        t = k * cfg.dt
        human.respond_to(t, ctl.q_a)
        u = human.act(x)
        step = ctl.step(k, t, x, u, end_stop=human.saturated, adapt=False, eig=False)
        if ctl.due(k):
            job = ctl.job(k, t)
            t0 = time.perf_counter()
            result = ctl.problem.run(job)
            times.append((time.perf_counter() - t0) * 1e3)
            ctl.apply(result, k + 1)
        track.disturbance(t, t + cfg.dt, out=w)
        x = plant.step(u, step.u_a, w)
    return np.array(times)


def bench_robust(
    *, quick: bool = False, seeds: list[int] | None = None, jobs: int = 2
) -> list[Timing]:
    """One adaptation with the robust estimator and guard against the paper's (plain RLS,
    identify, design, stability at the point estimate), p99 <= 20 ms, both on the typical
    participant, the law route's on the tracker and the model route's on the typical
    participant with a dead band; then the robustness grid
    (hitl_app.sim.robustness) over ``seeds`` (default ten a cell; --quick: two) in ``jobs``
    processes: J_g and RMSE after the change, adaptive / fixed and the share of the oracle
    per cell, median, worst seed and bootstrap interval.
    The table is printed (markdown, to stderr beside the report)."""
    from hitl_app.config import apply_overrides, with_participant_model
    from hitl_app.sim.robustness import format_table, summarize_cells

    cfg = with_participant_model(load_preset("paper"), "typical")
    duration = 30.0 if quick else 120.0
    base = _timing(
        "one adaptation, paper's guard (typical)",
        adaptation_times_ms(apply_overrides(cfg, PAPER_GUARD), duration),
    )
    out = [
        base,
        _timing(
            "one adaptation, robust guard (typical)",
            adaptation_times_ms(cfg, duration),
            target_p99_ms=20.0,
            baseline=base,
        ),
        # a participant no cost explains: the law route's design and guard
        _timing(
            "one adaptation, law route (tracker)",
            adaptation_times_ms(with_participant_model(load_preset("paper"), "tracker"), duration),
            target_p99_ms=20.0,
        ),
        # a participant with a dead band (no linear law fits): the model route's estimate,
        # simulated passes and guard
        _timing(
            "one adaptation, model route (dead band 0.05 m)",
            adaptation_times_ms(apply_overrides(cfg, ["human.dead_band_m=0.05"]), duration),
            target_p99_ms=20.0,
        ),
    ]
    seeds = seeds if seeds is not None else (QUICK_SEEDS if quick else GRID_SEEDS)
    rows = summarize_cells(robustness_results(seeds, jobs=jobs))
    for r in rows:
        out.append(
            _single(
                f"robust: {r['cell']}, J_g adaptive / fixed, worst of {r['seeds']} seeds",
                r["J_g_adaptive_over_fixed_worst"],
                unit="x",
                target="<= 1.02",
                met=r["no_harm_J_g"],
            )
        )
        for key, need, what in (
            ("ninety_percent", 0.9, "share_of_oracle"),
            ("half_of_oracle", 0.5, "share_of_oracle"),
            ("half_of_oracle_J_g", 0.5, "J_g_share_of_oracle"),
        ):
            if key in r:
                out.append(
                    _single(
                        f"robust: {r['cell']}, {what.replace('_', ' ')} (median)",
                        r[what],
                        unit="1",
                        target=f">= {need:g}",
                        met=bool(r[what] >= need),
                    )
                )
    print(format_table(rows))
    return out
