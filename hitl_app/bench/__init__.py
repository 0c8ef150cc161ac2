"""``hitl-app bench``: the speed of every operation that has a target, beside its baseline.

One module per group, the shared timing and its report in :mod:`hitl_app.bench.timing`:

- ``games`` (:mod:`~hitl_app.bench.games`): Nash solve cold and warm against best-response
  iteration with scipy's CARE; identify_cost; design_automation cold and warm against
  Nelder-Mead over diag(Q_a) with a Nash solve inside; one RLS update.
- ``sim`` (:mod:`~hitl_app.bench.sim`): headless runs per mode.
- ``replay``, ``session``, ``memory`` (:mod:`~hitl_app.bench.session`): replay, the real-time
  loop, memory over an hour.
- ``gui`` (:mod:`~hitl_app.bench.gui`): the loop with a browser connected.
- ``robust`` (:mod:`~hitl_app.bench.robust`): one adaptation with the robust estimator and
  guard beside the paper's, and the robustness grid of participant models
  (``hitl_app.sim.robustness``).
- ``export`` (:mod:`~hitl_app.bench.export`): a 120 s live log to Parquet and CSV.
- ``rt`` (:mod:`~hitl_app.bench.rt`): the loop beside a load, as a normal user.
- ``sweep`` (:mod:`~hitl_app.bench.sweep`): the Dask engine on 1 and 2 workers, its overhead
  per cell, and the batch replay of a folder.

The package sits just below ``cli.py``: its ``gui`` group drives the whole app.
"""

from __future__ import annotations

from collections.abc import Callable

from hitl_app.bench.export import bench_export
from hitl_app.bench.games import bench_games
from hitl_app.bench.gui import bench_gui
from hitl_app.bench.robust import bench_robust
from hitl_app.bench.rt import bench_rt
from hitl_app.bench.session import bench_memory, bench_replay, bench_session
from hitl_app.bench.sim import bench_sim
from hitl_app.bench.sweep import bench_sweep
from hitl_app.bench.timing import Timing, as_json, format_report

__all__ = ["GROUPS", "Timing", "as_json", "format_report", "run_benchmarks"]

GROUPS: dict[str, Callable[..., list[Timing]]] = {
    "games": bench_games,
    "sim": bench_sim,
    "replay": bench_replay,
    "session": bench_session,
    "memory": bench_memory,
    "gui": bench_gui,
    "robust": bench_robust,
    "export": bench_export,
    "rt": bench_rt,
    "sweep": bench_sweep,
}


def run_benchmarks(
    groups: list[str] | None = None,
    *,
    quick: bool = False,
    renderer: str | None = None,
    robust_seeds: list[int] | None = None,
    jobs: int = 2,
) -> dict[str, list]:
    """Run the named groups (all by default); returns {group: [Timing, ...]}. ``renderer``:
    how the ``gui`` group's browser draws (:data:`hitl_app.bench.gui.RENDERERS`);
    ``robust_seeds`` and ``jobs``: the robustness grid's seeds and worker processes.

    BLAS runs on one thread, as in the live session's process and the simulation workers
    (``live.blas_threads``, :mod:`hitl_app.session.cpu`): for this package's small matrices
    more threads only add their hand-offs, and on a loaded machine their waits.
    ``robust_seeds`` and ``jobs``: the robustness grid's seeds and worker processes."""
    from hitl_app.session.cpu import limit_blas_threads

    names = list(GROUPS) if not groups else groups
    unknown = [g for g in names if g not in GROUPS]
    if unknown:
        raise ValueError(f"unknown benchmark group(s) {unknown}; known: {', '.join(GROUPS)}")
    from hitl_app.bench.gui import renderer_args

    renderer_args(renderer)  # an unknown renderer: one line before anything runs
    limit_blas_threads(1)
    extra = {"gui": {"renderer": renderer}, "robust": {"seeds": robust_seeds, "jobs": jobs}}
    return {
        name: GROUPS[name](quick=quick, **extra.get(name, {}))
        for name in names
    }
