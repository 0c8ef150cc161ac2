"""``hitl-app bench --only sim``: headless runs of the paper scenario per mode."""

from __future__ import annotations

import time

from hitl_app.bench.timing import Timing, single
from hitl_app.config import load_preset


def bench_sim(*, quick: bool = False) -> list[Timing]:
    """Headless runs of the 120 s paper scenario per mode, adapting every second and every
    tick; target: <= 2 s per mode (60x real time), <= 10 s adapting every tick."""
    from hitl_app.config import apply_overrides
    from hitl_app.sim.run import run_headless

    cfg = load_preset("paper")
    if quick:
        cfg = apply_overrides(cfg, ["scenario.duration_s=30", "human.schedule=[]"])
    scale = 120.0 / cfg.scenario.duration_s
    out = []
    for mode in ("fixed", "adaptive", "oracle"):
        t0 = time.perf_counter()
        run_headless(cfg, mode)
        wall = (time.perf_counter() - t0) * scale
        out.append(
            single(
                f"simulate 120 s paper, {mode}", wall * 1e3, target="<= 2000 ms", met=wall <= 2.0
            )
        )
    every = apply_overrides(cfg, [f"controller.adaptation_period_s={cfg.dt}"])
    t0 = time.perf_counter()
    run_headless(every, "adaptive")
    wall = (time.perf_counter() - t0) * scale
    out.append(
        single(
            "simulate 120 s paper, adaptive every tick",
            wall * 1e3,
            target="<= 10000 ms",
            met=wall <= 10.0,
        )
    )
    return out
