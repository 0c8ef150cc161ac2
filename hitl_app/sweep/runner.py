"""Run a sweep's tasks on Dask distributed: a ``LocalCluster`` here, or a real cluster.

:func:`run_sweep` plans the sweep, skips the tasks whose parts are in the folder, submits the
rest to the engine and stores each part as it arrives (in this process: workers need no access
to the output folder). Without ``scheduler`` it starts a ``LocalCluster`` of ``workers``
single-threaded worker processes (default: this machine's cores); with ``scheduler`` (for
example ``tcp://host:8786``) it connects to that cluster's scheduler. The code path is the
same: ``Client.submit`` and ``as_completed``. Completion order does not matter: the table is
built from the parts at the end, sorted (:mod:`hitl_app.sweep.store`).

A replay sweep hands each worker a log's path: on a real cluster the logs must be on a
filesystem the workers share (the usual Dask arrangement).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hitl_app.study.scheduler import CONNECT_TIMEOUT_S
from hitl_app.sweep.spec import SweepPlan, SweepSpec, describe, plan_sweep
from hitl_app.sweep.store import ResultStore, build_table, write_table, write_timing
from hitl_app.sweep.tasks import run_task


@dataclass
class SweepResult:
    """What :func:`run_sweep` did."""

    out: Path
    plan: SweepPlan
    ran: int = 0  # tasks run now
    skipped: int = 0  # tasks found finished in the folder
    workers: int = 0
    startup_s: float = 0.0  # starting (or connecting to) the cluster
    wall_s: float = 0.0  # from the first submit to the last part stored
    task_s: float = 0.0  # sum of the tasks' own time on the workers
    files: list[Path] = field(default_factory=list)
    table: object = None  # pyarrow.Table


class ProgressLine:
    """``sweep  12/40 [#####     ] 30%  0:12 elapsed, ETA 0:28`` on stderr (a terminal only);
    the ETA is the remaining tasks at the mean rate so far."""

    def __init__(self, total: int, label: str = "sweep", *, stream=None, every_s: float = 0.5):
        self.total, self.label = total, label
        self.stream = stream or sys.stderr
        self.enabled = total > 0 and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self.every_s, self._last = every_s, -1e9

    @staticmethod
    def _clock(s: float) -> str:
        s = int(round(s))
        return (
            f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
            if s >= 3600
            else f"{s // 60}:{s % 60:02d}"
        )

    def text(self, done: int, now: float | None = None) -> str:
        el = (now if now is not None else time.perf_counter()) - self.t0
        frac = done / self.total if self.total else 1.0
        eta = el / done * (self.total - done) if done else float("nan")
        bar = "#" * int(20 * frac)
        eta_s = self._clock(eta) if done else "?"
        return (
            f"{self.label} {done:>{len(str(self.total))}}/{self.total} [{bar:<20}]"
            f" {100 * frac:3.0f}%  {self._clock(el)} elapsed, ETA {eta_s}"
        )

    def update(self, done: int) -> None:
        now = time.perf_counter()
        if self.enabled and (now - self._last >= self.every_s or done == self.total):
            self._last = now
            self.stream.write("\r" + self.text(done, now))
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


@contextlib.contextmanager
def dask_client(
    scheduler: str | None = None,
    workers: int | None = None,
    *,
    processes=True,
    timeout_s: float = CONNECT_TIMEOUT_S,
):
    """A distributed ``Client``: to ``scheduler`` (started within ``timeout_s``), or to a
    new ``LocalCluster`` of ``workers`` single-threaded workers (processes unless
    ``processes=False``)."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        from hitl_app.study.scheduler import connect

        # checked, with a deadline around the whole start
        client = connect(scheduler, timeout_s=timeout_s)
        try:
            yield client
        finally:
            client.close()
        return
    n = max(1, int(workers or os.cpu_count() or 1))
    # worker processes start with one-thread BLAS pools (the tasks also pin them themselves)
    one = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with (
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=processes,
            dashboard_address="127.0.0.1:0",  # its HTTP server always starts: a free port
            silence_logs=logging.ERROR,
            **({"env": one, "host": "127.0.0.1"} if processes else {}),
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def run_sweep(
    spec: SweepSpec,
    out: Path | str,
    *,
    base_dir: Path | str = ".",
    scheduler: str | None = None,
    scheduler_timeout_s: float = CONNECT_TIMEOUT_S,
    workers: int | None = None,
    processes: bool = True,
    progress: bool = True,
    figures: bool = True,
    source: str = "sweep",
    echo=None,
) -> SweepResult:
    """Run (or finish) the sweep into ``out``; returns what ran, the table and its files.

    Parameters
    ----------
    spec
        The validated sweep (:func:`hitl_app.sweep.spec.load_sweep`).
    out
        Its folder: new, empty, or one this sweep started (finished tasks are skipped).
    base_dir
        Where the sweep's relative paths (``base.config``, ``logs``) start.
    scheduler
        A Dask scheduler's address; default: a ``LocalCluster`` here.
    scheduler_timeout_s
        How long the client's start at ``scheduler`` may take, s.
    workers
        The ``LocalCluster``'s worker count (default: the cores); ignored with ``scheduler``.
    processes
        Worker processes (default) or threads of this process (tests).
    """
    plan = plan_sweep(spec, base_dir, source=source)
    out = Path(out)
    store = ResultStore(out, spec)
    todo = [t for t in plan.tasks if not store.done(t.cell, t.replicate)]
    result = SweepResult(out, plan, skipped=len(plan.tasks) - len(todo))
    if echo:
        echo(describe(spec, plan) + (f"; {result.skipped} already done" if result.skipped else ""))
    if todo:
        bar = ProgressLine(len(plan.tasks), spec.name) if progress else None
        t0 = time.perf_counter()
        from distributed import as_completed

        with dask_client(
            scheduler, workers, processes=processes, timeout_s=scheduler_timeout_s
        ) as client:
            result.workers = len(client.nthreads())
            result.startup_s = time.perf_counter() - t0
            t1 = time.perf_counter()
            futures = [client.submit(run_task, t, pure=False) for t in todo]
            done = result.skipped
            if bar:
                bar.t0 = t1
                bar.update(done)
            try:
                for fut in as_completed(futures):
                    part = fut.result()
                    store.write(part)
                    result.task_s += part["timing"]["task_s"]
                    result.ran += 1
                    done += 1
                    if bar:
                        bar.update(done)
            finally:
                if bar:
                    bar.close()
                for f in futures:
                    f.cancel()
            result.wall_s = time.perf_counter() - t1
    table = build_table(plan, store)
    result.table = table
    result.files = write_table(table, out)
    result.files.append(write_timing(plan, store, out))
    if spec.run == "simulate":
        from hitl_app.sweep.summary import format_cells

        md = out / "summary.md"
        md.write_text(format_cells(table, spec) + "\n")
        result.files.append(md)
    if figures and spec.axes:
        from hitl_app.sweep.figures import write_figures

        result.files += write_figures(table, spec, out)
    return result
