"""``hitl-app bench``: the speed of every operation that has a target, beside its baseline.

Each benchmark times one operation over many repeats with ``time.perf_counter`` and reports
the median and the 99th percentile; baselines run in the same process, interleaved in the same
run, so the ratio between them is meaningful on a shared, noisy machine. Groups:

- ``games``: Nash solve cold and warm against best-response iteration with scipy's CARE;
  identify_cost; design_automation cold and warm against Nelder-Mead over diag(Q_a) with a
  Nash solve inside; one RLS update.
- ``sim``, ``replay``, ``session``, ``memory``, ``gui``: headless runs, replay, the real-time
  loop, memory over an hour, and the loop with a browser connected.
- ``robust``: one adaptation with the robust estimator and guard beside the paper's, and the
  robustness grid of participant models (``hitl_app.sim.robustness``).
- ``sweep``: the Dask sweep engine on 1 and 2 workers, its overhead per cell, and the batch
  replay of a folder (``hitl_app.sweep``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import scipy.optimize as so

from hitl_app.config import load_preset
from hitl_app.games import (
    RecursiveLeastSquares,
    design_automation,
    global_cost,
    identify_cost,
    solve_nash,
)
from hitl_app.games._checks import check_game
from hitl_app.games.nash import _best_response, _Game, _joint_stabilising_gain


@dataclass
class Timing:
    """Median and p99 of one operation, in milliseconds, with its target if it has one."""

    name: str
    p50_ms: float
    p99_ms: float
    repeats: int
    target: str = ""
    baseline: str = ""
    ratio: float | None = None  # baseline p50 / this p50
    unit: str = "ms"  # of p50 and p99
    met: bool | None = None

    def row(self) -> str:
        ratio = f"{self.ratio:7.1f}x" if self.ratio is not None else " " * 8
        met = {True: "ok", False: "MISSED", None: ""}[self.met]
        name = self.name if self.unit == "ms" else f"{self.name} [{self.unit}]"
        return (
            f"{name:<44} {self.p50_ms:10.3f} {self.p99_ms:10.3f} {ratio}  {self.target:<22} {met}"
        )


def time_calls(fn: Callable[[int], object], repeats: int, *, warmup: int = 3) -> np.ndarray:
    """Wall time in ms of ``fn(k)`` for k = 0..repeats-1, after ``warmup`` calls (first-call
    costs such as a solver's setup do not count)."""
    for k in range(warmup):
        fn(k)
    out = np.empty(repeats)
    for k in range(repeats):
        t0 = time.perf_counter()
        fn(k)
        out[k] = (time.perf_counter() - t0) * 1e3
    return out


def _timing(name, samples, *, target_ms=None, target_p99_ms=None, baseline=None) -> Timing:
    p50, p99 = float(np.median(samples)), float(np.percentile(samples, 99))
    t = Timing(name, p50, p99, len(samples))
    met = None
    if target_ms is not None:
        t.target = f"p50 <= {target_ms:g} ms"
        met = p50 <= target_ms
    if target_p99_ms is not None:
        t.target = ", ".join(filter(None, [t.target, f"p99 <= {target_p99_ms:g} ms"]))
        met = (met is None or met) and p99 <= target_p99_ms
    t.met = met
    if baseline is not None:
        t.baseline = baseline.name
        t.ratio = baseline.p50_ms / p50 if p50 > 0 else None
    return t


def _paper_game():
    cfg = load_preset("paper")
    g = cfg.game.matrices()
    Q_h = np.diag(cfg.human.Q_h)
    return cfg, g, Q_h


def _nelder_mead_design(A, B, Q_h, Q_g, R_g, X0, z0):
    """The baseline design: Nelder-Mead over log diag(Q_a) with a cold Nash solve inside."""
    R = [np.eye(1), np.eye(1)]

    def f(z):
        try:
            sol = solve_nash(A, B, [Q_h, np.diag(np.exp(z))], R)
        except Exception:
            return np.inf
        return global_cost(A, B, sol.K, Q_g, R_g, X0=X0)

    return so.minimize(f, z0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-10})


def bench_games(*, quick: bool = False) -> list[Timing]:
    """The maths layer: Nash, identification, design, RLS."""
    cfg, g, Q_h = _paper_game()
    A, B, Q_g, R_g, X0 = g["A"], g["B"], g["Q_g"], g["R_g"], g["X0"]
    R = [np.eye(1), np.eye(1)]
    base = design_automation(A, B, Q_h, np.eye(1), Q_g, R_g, X0=X0)
    Q_a = base.Q_a
    nash0 = base.nash
    rng = np.random.default_rng(0)
    n_fast = 60 if quick else 400
    n_slow = 5 if quick else 30
    out: list[Timing] = []

    # Nash: 1 % change of Q_h, a fresh direction every call
    def perturbed(k):
        return Q_h * (1 + 0.01 * np.sign(np.sin(k + 1)))

    def best_response(Qh, K_start):
        game = _Game(*check_game(A, B, [Qh, Q_a], R))
        K0 = _joint_stabilising_gain(game) if K_start is None else K_start
        return _best_response(game, K0, sweeps=2000, tol=1e-10)

    K_all0 = np.concatenate(nash0.K)
    br_cold = time_calls(lambda k: best_response(perturbed(k), None), n_slow)
    br_warm = time_calls(lambda k: best_response(perturbed(k), K_all0), n_slow * 4)
    t_br_cold = _timing("baseline: best response (scipy CARE), cold", br_cold)
    t_br_warm = _timing("baseline: best response (scipy CARE), warm", br_warm)
    cold = time_calls(lambda k: solve_nash(A, B, [perturbed(k), Q_a], R), n_slow * 4)
    warm = time_calls(lambda k: solve_nash(A, B, [perturbed(k), Q_a], R, K0=nash0), n_fast)
    out += [
        t_br_cold,
        _timing("solve_nash cold", cold, baseline=t_br_cold),
        t_br_warm,
        _timing("solve_nash warm (1 % change of Q_h)", warm, target_ms=1.0, baseline=t_br_warm),
    ]

    K_noisy = [nash0.K[0] * (1 + 0.01 * rng.normal(size=(n_fast + 3, 1, 3))), nash0.K[1]]
    ident = time_calls(lambda k: identify_cost(A, B, [K_noisy[0][k], K_noisy[1]], 0), n_fast)
    out.append(_timing("identify_cost (OSQP)", ident, target_ms=2.0))

    z0 = np.log(np.diag(Q_g))
    nm_cold = time_calls(
        lambda k: _nelder_mead_design(A, B, perturbed(k), Q_g, R_g, X0, z0),
        max(3, n_slow // 5),
        warmup=1,
    )
    nm_warm = time_calls(
        lambda k: _nelder_mead_design(A, B, Q_h * 1.02, Q_g, R_g, X0, np.log(base.q_a)),
        max(3, n_slow // 5),
        warmup=1,
    )
    t_nm_cold = _timing("baseline: Nelder-Mead design, cold", nm_cold)
    t_nm_warm = _timing("baseline: Nelder-Mead design, warm", nm_warm)
    d_cold = time_calls(
        lambda k: design_automation(A, B, perturbed(k), np.eye(1), Q_g, R_g, X0=X0), n_slow
    )

    def warm_design(k):
        scale = 1 + 0.02 * np.sin(0.7 * k + 1)  # a small change of Q_h, as between adaptations
        return design_automation(A, B, Q_h * scale, np.eye(1), Q_g, R_g, X0=X0, warm_start=base)

    d_warm = time_calls(warm_design, n_fast // 2)
    out += [
        t_nm_cold,
        _timing("design_automation cold", d_cold, baseline=t_nm_cold),
        t_nm_warm,
        _timing(
            "design_automation warm (2 % change of Q_h)",
            d_warm,
            target_ms=10.0,
            target_p99_ms=40.0,
            baseline=t_nm_warm,
        ),
    ]
    if out[-1].ratio is not None and out[-1].ratio < 20:
        out[-1].met = False  # the target also asks for 20x over the baseline

    est = RecursiveLeastSquares(3, 1, forgetting=cfg.controller.forgetting)
    xs = rng.normal(size=(n_fast * 10 + 3, 3))
    K_true = nash0.K[0]
    us = -(xs @ K_true.T)
    out.append(
        _timing(
            "RLS update (one sample)",
            time_calls(lambda k: est.update(xs[k], us[k]), n_fast * 10),
            target_ms=0.05,
        )
    )
    return out


def _single(name: str, value: float, *, unit: str = "ms", target: str = "", met=None) -> Timing:
    """A figure measured once (a whole run): reported in the p50 column."""
    return Timing(name, value, value, 1, target=target, met=met, unit=unit)


def bench_sim(*, quick: bool = False) -> list[Timing]:
    """Headless runs of the 120 s paper scenario per mode, adapting every second and every
    tick; target: <= 2 s per mode (60x real time), <= 10 s adapting every tick."""
    from hitl_app.config import apply_overrides
    from hitl_app.sim.simulate import run_headless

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
            _single(
                f"simulate 120 s paper, {mode}", wall * 1e3, target="<= 2000 ms", met=wall <= 2.0
            )
        )
    every = apply_overrides(cfg, [f"controller.adaptation_period_s={cfg.dt}"])
    t0 = time.perf_counter()
    run_headless(every, "adaptive")
    wall = (time.perf_counter() - t0) * scale
    out.append(
        _single(
            "simulate 120 s paper, adaptive every tick",
            wall * 1e3,
            target="<= 10000 ms",
            met=wall <= 10.0,
        )
    )
    return out


def _loop_run(cfg, duration_s: float) -> dict:
    import asyncio
    import tempfile

    from hitl_app.session.runtime import LiveSession

    with tempfile.TemporaryDirectory() as tmp:
        session = LiveSession(cfg, source="sim", sessions_dir=tmp, duration_s=duration_s)
        result = asyncio.run(session.run())
    return result.timing | {"adapt": result.adaptation_compute_ms}


def bench_session(*, quick: bool = False) -> list[Timing]:
    """Real-time sessions with the simulated participant and logging on: jitter and compute
    per tick, overruns; adaptation every second (targets: jitter p99 <= 2 ms, no overrun)
    and every tick (stretch: no overrun)."""
    from hitl_app.config import apply_overrides

    duration = 10.0 if quick else 60.0
    out = []
    base = load_preset("paper")
    for label, overrides in (
        ("every second", []),
        ("every tick", [f"controller.adaptation_period_s={base.dt}"]),
    ):
        rep = _loop_run(apply_overrides(base, overrides), duration)
        out.append(
            _single(f"loop {duration:g} s, adapting {label}: jitter p50", rep["jitter_p50_ms"])
        )
        ok = rep["jitter_p99_ms"] <= 2.0
        out.append(
            _single(
                f"loop {duration:g} s, adapting {label}: jitter p99",
                rep["jitter_p99_ms"],
                target="<= 2 ms",
                met=ok,
            )
        )
        out.append(_single(f"loop, adapting {label}: compute p50", rep["compute_p50_ms"]))
        out.append(_single(f"loop, adapting {label}: compute p99", rep["compute_p99_ms"]))
        out.append(
            _single(
                f"loop, adapting {label}: overruns",
                float(rep["overruns"]),
                unit="ticks",
                target="0",
                met=rep["overruns"] == 0,
            )
        )
    return out


def bench_replay(*, quick: bool = False) -> list[Timing]:
    """Replay of a logged 120 s adaptive session (estimation, identification and design
    re-run); target: at least 200x real time. Baseline: reading the log alone."""
    import tempfile
    from pathlib import Path

    from hitl_app.session.headless import log_run
    from hitl_app.session.logfile import read_session
    from hitl_app.session.replay import replay_session

    cfg = load_preset("paper")
    with tempfile.TemporaryDirectory() as tmp:
        _, path = log_run(cfg, "adaptive", Path(tmp), study="bench")
        n = 2 if quick else 5
        read = time_calls(lambda k: read_session(path), n, warmup=1)
        rep = time_calls(lambda k: replay_session(path), n, warmup=1)
    t_read = _timing("read a 120 s session log (all channels)", read)
    t_rep = _timing("replay a 120 s session (faithful)", rep, target_ms=600.0)
    t_rep.target = "p50 <= 600 ms (200x)"
    t_rep.ratio = 120.0 / (t_rep.p50_ms / 1e3)  # here: times real time
    return [t_read, t_rep]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def bench_memory(*, quick: bool = False) -> list[Timing]:
    """Resident size over a long simulated session (fake clock, logging on): it stays flat.

    The fake clock runs the session as fast as the machine allows; ``on_tick`` holds the loop
    back whenever the log writer has more than 500 messages queued, as real time does (a
    25 Hz session never builds a backlog), so that the figure is the session's memory and not
    a backlog that only the benchmark creates."""
    import asyncio
    import tempfile
    from pathlib import Path

    from hitl_app.session.loop import FakeClock
    from hitl_app.session.runtime import LiveSession

    duration = 600.0 if quick else 3600.0
    cfg = load_preset("paper")
    samples: list[tuple[float, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        clock = FakeClock()
        holder: dict = {}

        def pace(_snapshot) -> None:
            q = holder["session"].writer._queue
            while q.qsize() > 500:
                time.sleep(0.0005)

        session = LiveSession(
            cfg, source="sim", sessions_dir=tmp, duration_s=duration, clock=clock, on_tick=pace
        )
        holder["session"] = session
        for i in range(1, 13):
            clock.call_at(duration * i / 12, lambda: samples.append((session.k, _rss_mb())))
        asyncio.run(session.run())
        size = sum(p.stat().st_size for p in Path(tmp).glob("*.mcap"))
    (k1, m1), (k2, m2) = samples[1], samples[-1]
    growth_kb_per_min = (m2 - m1) * 1024 / ((k2 - k1) / cfg.rate_hz / 60)
    return [
        _single(f"RSS after {duration / 60:g} min simulated session", m2, unit="MiB"),
        _single(
            "RSS growth after the first minutes",
            growth_kb_per_min,
            unit="KiB/min",
            target="flat (< 100 KiB/min)",
            met=growth_kb_per_min < 100,
        ),
        _single("log on disk", size / 2**20, unit="MiB"),
    ]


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
    "controller.max_delay_s=0",
    "controller.lag_candidates_s=[0]",
    "controller.remnant_corr_candidates_s=[0]",
    "controller.min_fit=-1e9",
    "controller.confidence_sigma=0",
    "controller.max_log_step=null",
    "controller.require_improvement=false",
    "controller.max_identification_residual=1e9",
    "controller.fallback_after_s=1e9",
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
    participant; then the robustness grid (hitl_app.sim.robustness), adaptive / fixed and
    the share of the oracle per cell (3 seeds; --quick: 1)."""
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


def bench_gui(*, quick: bool = False) -> list[Timing]:
    """The loop with a browser connected (hitl_app.gui.bench)."""
    from hitl_app.gui.bench import bench_gui as run

    return run(quick=quick)


def bench_sweep(*, quick: bool = False) -> list[Timing]:
    """The sweep engine (hitl_app.sweep, Dask): a 40-cell sweep of short cells on 1 and on 2
    local workers (target: 2 workers >= 1.8x faster, the same bytes), the engine's overhead
    per cell against one 120 s paper cell (three modes; target < 5 %), and a batch replay of
    a folder of logs on 1 and 2 workers (target >= 1.8x). Wall times exclude the cluster's
    start, reported apart. --quick: 5 s cells, 10 logs of 10 s (else 10 s cells, 100 logs
    of 20 s)."""
    if quick:
        return sweep_timings(cell_s=5.0, n_logs=10, log_s=10.0)
    return sweep_timings(cell_s=10.0, n_logs=100, log_s=20.0)


def sweep_timings(
    *, cell_s: float, n_logs: int, log_s: float, forgetting: int = 8, margins: int = 5
) -> list[Timing]:
    """:func:`bench_sweep` with its sizes: ``forgetting x margins`` cells of ``cell_s``
    seconds, ``n_logs`` logs of ``log_s`` seconds."""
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
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (1, 2):
            r = run_sweep(spec, Path(tmp) / f"w{n}", workers=n, progress=False, figures=False)
            runs[n] = (r, (Path(tmp) / f"w{n}" / "results.parquet").read_bytes())
        r1, r2 = runs[1][0], runs[2][0]
        cells = len(r1.plan.tasks)
        for n, r in ((1, r1), (2, r2)):
            out.append(
                _single(f"sweep {cells} cells ({cell_s:g} s), {n} worker(s)", r.wall_s * 1e3)
            )
            out.append(_single(f"sweep: cluster start, {n} worker(s)", r.startup_s * 1e3))
            # the tasks' own time, summed: it grows with 2 workers when the cores are not free
            out.append(_single(f"sweep: tasks' own time, {n} worker(s)", r.task_s * 1e3))
        speedup = r1.wall_s / r2.wall_s
        out.append(
            _single(
                "sweep: 2 workers over 1", speedup, unit="x", target=">= 1.8", met=speedup >= 1.8
            )
        )
        same = runs[1][1] == runs[2][1]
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
        reps = {}
        for n in (1, 2):
            r = replay_folder(logs, out=Path(tmp) / f"replay{n}", workers=n, progress=False)
            reps[n] = (r, (Path(tmp) / f"replay{n}" / "results.parquet").read_bytes())
        for n in (1, 2):
            out.append(
                _single(
                    f"replay a folder of {n_logs} logs ({log_s:g} s), {n} worker(s)",
                    reps[n][0].wall_s * 1e3,
                )
            )
            out.append(
                _single(f"batch replay: tasks' own time, {n} worker(s)", reps[n][0].task_s * 1e3)
            )
        speedup = reps[1][0].wall_s / reps[2][0].wall_s
        out.append(
            _single(
                "batch replay: 2 workers over 1",
                speedup,
                unit="x",
                target=">= 1.8",
                met=speedup >= 1.8,
            )
        )
        same = reps[1][1] == reps[2][1]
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


def _bench_log(cfg, folder, i: int) -> None:
    from hitl_app.session.headless import log_run

    log_run(cfg, "adaptive", folder, study="bench", participant=f"P{i:03d}")


GROUPS: dict[str, Callable[..., list[Timing]]] = {
    "games": bench_games,
    "sim": bench_sim,
    "replay": bench_replay,
    "session": bench_session,
    "memory": bench_memory,
    "gui": bench_gui,
    "robust": bench_robust,
    "sweep": bench_sweep,
}


def run_benchmarks(groups: list[str] | None = None, *, quick: bool = False) -> dict[str, list]:
    """Run the named groups (all by default); returns {group: [Timing, ...]}."""
    names = list(GROUPS) if not groups else groups
    unknown = [g for g in names if g not in GROUPS]
    if unknown:
        raise ValueError(f"unknown benchmark group(s) {unknown}; known: {', '.join(GROUPS)}")
    return {name: GROUPS[name](quick=quick) for name in names}


def format_report(results: dict[str, list[Timing]]) -> str:
    lines = [
        f"{'operation':<44} {'p50 ms':>10} {'p99 ms':>10} {'speedup':>8}  {'target':<22}",
    ]
    for group, timings in results.items():
        lines.append(f"-- {group}")
        lines += [t.row() for t in timings]
    return "\n".join(lines)


def as_json(results: dict[str, list[Timing]]) -> dict:
    return {g: [asdict(t) for t in ts] for g, ts in results.items()}
