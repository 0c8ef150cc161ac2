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


def robustness_results(seeds: list[int], *, jobs: int = 2) -> list:
    """Every cell of :data:`hitl_app.sim.robustness.CELLS` for every seed, in processes."""
    from concurrent.futures import ProcessPoolExecutor

    from hitl_app.sim.robustness import CELLS, run_cell

    work = [(c, s) for c in CELLS for s in seeds]
    if jobs <= 1:
        return [run_cell(c, s) for c, s in work]
    with ProcessPoolExecutor(jobs) as ex:
        return list(ex.map(run_cell, *zip(*work, strict=True)))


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


def bench_robust(*, quick: bool = False) -> list[Timing]:
    """One adaptation with the robust estimator and guard against the paper's (plain RLS,
    identify, design, stability at the point estimate), p99 <= 20 ms, both on the typical
    participant, and the law route's on the tracker; then the robustness grid
    (hitl_app.sim.robustness), adaptive / fixed and the share of the oracle per cell (3 seeds;
    --quick: 1)."""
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
    ]
    rows = summarize_cells(robustness_results([0] if quick else [0, 1, 2]))
    for r in rows:
        out.append(
            _single(
                f"robust: {r['cell']}, adaptive / fixed",
                r["adaptive_over_fixed"],
                unit="x",
                target="<= 1.02",
                met=r["no_harm"],
            )
        )
        if "half_of_oracle" in r or "ninety_percent" in r:
            need = 0.9 if "ninety_percent" in r else 0.5
            out.append(
                _single(
                    f"robust: {r['cell']}, share of the oracle",
                    r["share_of_oracle"],
                    unit="1",
                    target=f">= {need:g}",
                    met=bool(r["share_of_oracle"] >= need),
                )
            )
    print(format_table(rows))
    return out
