"""``sweep``: the Dask sweep engine on 1 and 2 workers, its overhead per cell, and the batch
replay of a folder (:mod:`hitl_app.sweep`)."""

from __future__ import annotations

import time

from hitl_app.bench.timing import Timing
from hitl_app.bench.timing import single as _single
from hitl_app.config import load_preset


def bench_sweep(*, quick: bool = False) -> list[Timing]:
    """The sweep engine (hitl_app.sweep, Dask): a 40-cell sweep of short cells on 1 and on 2
    local workers (target: 2 workers >= 1.8x faster, the same bytes), the engine's overhead
    per cell against one 120 s paper cell (three modes; target < 5 %), and a batch replay of
    a folder of logs on 1 and 2 workers (target >= 1.8x). Wall times exclude the cluster's
    start, reported apart. --quick: 5 s cells, 10 logs of 10 s (else 10 s cells, 100 logs
    of 20 s). Each comparison runs ``pairs`` interleaved pairs (1 worker, then 2) and takes
    the median ratio: on a shared machine one pair can be off by 30 % either way."""
    if quick:
        return sweep_timings(cell_s=5.0, n_logs=10, log_s=10.0, pairs=1)
    return sweep_timings(cell_s=10.0, n_logs=100, log_s=20.0, pairs=3)


def sweep_timings(
    *,
    cell_s: float,
    n_logs: int,
    log_s: float,
    forgetting: int = 8,
    margins: int = 5,
    pairs: int = 1,
) -> list[Timing]:
    """:func:`bench_sweep` with its sizes: ``forgetting x margins`` cells of ``cell_s``
    seconds, ``n_logs`` logs of ``log_s`` seconds, ``pairs`` interleaved 1-then-2-worker
    pairs per comparison (the wall times reported are the medians, the speedup the median
    of the pairs' ratios)."""
    import os
    import tempfile
    from concurrent.futures import ProcessPoolExecutor
    from pathlib import Path

    from hitl_app.config import apply_overrides
    from hitl_app.sweep import run_sweep, validate_sweep
    from hitl_app.sweep.batch import replay_folder
    from hitl_app.sweep.spec import SimTask
    from hitl_app.sweep.tasks import run_task

    short = [
        f"scenario.duration_s={cell_s:g}",
        f'human.schedule=[{{"t_s": {cell_s / 2:g}, "Q_h": [0.5, 0.2, 0.2]}}]',
    ]
    spec = validate_sweep(
        {
            "name": "bench",
            "base": {"preset": "paper", "set": short},
            "axes": [
                {
                    "key": "controller.forgetting",
                    "values": [0.97 + 0.004 * i for i in range(forgetting)],
                },
                {
                    "key": "controller.stability_margin",
                    "values": [0.02, 0.05, 0.1, 0.15, 0.2][:margins],
                },
            ],
        }
    )
    out: list[Timing] = []
    with tempfile.TemporaryDirectory() as tmp:
        sweeps = []
        for i in range(pairs):
            pair = {}
            for n in (1, 2):
                folder = Path(tmp) / f"w{n}-{i}"
                r = run_sweep(spec, folder, workers=n, progress=False, figures=False)
                pair[n] = (r, (folder / "results.parquet").read_bytes())
            sweeps.append(pair)
        runs = sweeps[0]
        out += _pair_rows(
            "sweep", f"sweep {len(runs[1][0].plan.tasks)} cells ({cell_s:g} s)", sweeps
        )
        r1 = runs[1][0]
        cells = len(r1.plan.tasks)
        same = all(p[n][1] == runs[1][1] for p in sweeps for n in (1, 2))
        out.append(
            _single(
                "sweep: table 1 vs 2 workers identical",
                float(same),
                unit="1",
                target="1",
                met=same,
            )
        )
        # the engine's own time per cell: the 1-worker wall time not spent inside the tasks
        over_s = (r1.wall_s - r1.task_s) / cells
        paper = load_preset("paper")
        task = SimTask(
            0,
            "seed 0",
            tuple(
                (
                    m,
                    paper.model_copy(
                        update={"controller": (paper.controller.model_copy(update={"mode": m}))}
                    ),
                )
                for m in ("adaptive", "fixed", "oracle")
            ),
        )
        t0 = time.perf_counter()
        run_task(task)
        paper_s = time.perf_counter() - t0
        out.append(_single("sweep: engine overhead per cell", over_s * 1e3))
        out.append(_single("one 120 s paper cell (3 modes), inline", paper_s * 1e3))
        pct = 100 * over_s / paper_s
        out.append(
            _single("sweep: overhead / 120 s paper cell", pct, unit="%", target="< 5", met=pct < 5)
        )

        # a folder of session logs (made in 2 processes), replayed on 1 and 2 workers
        logs = Path(tmp) / "logs"
        cfg = apply_overrides(
            paper,
            [
                f"scenario.duration_s={log_s:g}",
                f'human.schedule=[{{"t_s": {log_s / 2:g}, "Q_h": [0.5, 0.2, 0.2]}}]',
            ],
        )
        with ProcessPoolExecutor(min(2, os.cpu_count() or 1)) as ex:
            list(
                ex.map(
                    _bench_log,
                    [cfg.model_copy(update={"seed": i}) for i in range(n_logs)],
                    [logs] * n_logs,
                    range(n_logs),
                )
            )
        replays = []
        for i in range(pairs):
            pair = {}
            for n in (1, 2):
                folder = Path(tmp) / f"replay{n}-{i}"
                r = replay_folder(logs, out=folder, workers=n, progress=False)
                pair[n] = (r, (folder / "results.parquet").read_bytes())
            replays.append(pair)
        reps = replays[0]
        out += _pair_rows(
            "batch replay", f"replay a folder of {n_logs} logs ({log_s:g} s)", replays
        )
        same = all(p[n][1] == reps[1][1] for p in replays for n in (1, 2))
        out.append(
            _single(
                "batch replay: table 1 vs 2 workers identical",
                float(same),
                unit="1",
                target="1",
                met=same,
            )
        )
    out.append(_single("load average (1 min) at the end", os.getloadavg()[0], unit="1"))
    out.append(_single("load average (15 min) at the end", os.getloadavg()[2], unit="1"))
    return out


def _pair_rows(label: str, what: str, pairs: list[dict]) -> list[Timing]:
    """Median wall times, start-up and tasks' own time of 1 and 2 workers over the pairs, and
    the median of the pairs' speedups against the 1.8x target."""
    import numpy as np

    rows = []
    for n in (1, 2):
        rs = [p[n][0] for p in pairs]
        rows.append(
            _single(f"{what}, {n} worker(s)", float(np.median([r.wall_s for r in rs])) * 1e3)
        )
        rows.append(
            _single(
                f"{label}: cluster start, {n} worker(s)",
                float(np.median([r.startup_s for r in rs])) * 1e3,
            )
        )
        # the tasks' own time, summed: it grows with 2 workers when the cores are not free
        rows.append(
            _single(
                f"{label}: tasks' own time, {n} worker(s)",
                float(np.median([r.task_s for r in rs])) * 1e3,
            )
        )
    ratios = [p[1][0].wall_s / p[2][0].wall_s for p in pairs]
    if len(ratios) > 1:
        rows.append(
            _single(
                f"{label}: 2 over 1, each pair ({', '.join(f'{x:.2f}' for x in ratios)})",
                float(np.median(ratios)),
                unit="x",
            )
        )
    speedup = float(np.median(ratios))
    rows.append(
        _single(
            f"{label}: 2 workers over 1"
            + (f" (median of {len(ratios)})" if len(ratios) > 1 else ""),
            speedup,
            unit="x",
            target=">= 1.8",
            met=speedup >= 1.8,
        )
    )
    return rows


def _bench_log(cfg, folder, i: int) -> None:
    from hitl_app.session.logged_run import log_run

    log_run(cfg, "adaptive", folder, study="bench", participant=f"P{i:03d}")
