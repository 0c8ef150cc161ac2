"""What a worker runs: one cell x replicate, returned as plain data (a part of the table).

Each task pins the BLAS and OpenMP thread pools to one thread while it runs
(``threadpool_limits(1)``): a worker is one core's worth of work, and OpenBLAS's own threads
on a loaded machine make small solves hundreds of times slower. Tasks are pure functions of
their input: the same task gives the same rows on any worker, in any order.
"""

from __future__ import annotations

import time

from threadpoolctl import threadpool_limits

from hitl_app.sweep.measure import REPLAY_METRICS, measure_replay, measure_run, share_of_oracle
from hitl_app.sweep.spec import ReplayTask, SimTask


def run_task(task: SimTask | ReplayTask) -> dict:
    """The rows and timing of one task: ``{"cell", "replicate", "rows": [...], "timing"}``;
    every row has ``mode`` and the metrics of :mod:`hitl_app.sweep.measure`."""
    with threadpool_limits(1):
        t0 = time.perf_counter()
        if isinstance(task, SimTask):
            rows, timing = _simulate(task)
        else:
            rows, timing = _replay(task)
        timing["task_s"] = time.perf_counter() - t0
    return {"cell": task.cell, "replicate": task.replicate, "rows": rows, "timing": timing}


def _simulate(task: SimTask) -> tuple[list[dict], dict]:
    from hitl_app.sim.run import run_headless

    by_mode: dict[str, dict] = {}
    timing: dict = {}
    for mode, cfg in task.configs:
        t0 = time.perf_counter()
        run = run_headless(cfg)
        timing[f"{mode}_s"] = time.perf_counter() - t0
        by_mode[mode] = {"mode": mode, "seed": cfg.seed} | measure_run(run)
    share = share_of_oracle(by_mode)
    if "adaptive" in by_mode:
        by_mode["adaptive"]["share_of_oracle"] = share
    return list(by_mode.values()), timing


def _replay(task: ReplayTask) -> tuple[list[dict], dict]:
    from hitl_app.errors import HitlError
    from hitl_app.log.reader import read_session
    from hitl_app.session.replay import replay_session

    t0 = time.perf_counter()
    try:
        result = replay_session(task.path, list(task.overrides))
        designs = read_session(task.path, topics=["/design"]).messages.get("/design", [])
        row = {"mode": str(result.metadata.get("condition") or result.config.controller.mode)}
        row |= measure_replay(result, designs)
    except (HitlError, OSError) as err:  # one log that cannot be replayed is one row
        row = {"mode": None} | dict.fromkeys(REPLAY_METRICS)
        row["error"] = str(err).strip().replace("\n", "; ")
    return [row], {"replay_s": time.perf_counter() - t0}
