"""Many simulated participants through a study's protocol, faster than real time, on all cores.

:func:`simulate_study` plans ``N`` new participants in the study folder (condition orders
assigned by the protocol's balance rule, as if each completed before the next started, so the
plan does not depend on timing), then runs every practice and trial step as one headless run
(:func:`hitl_app.session.logged_run.log_run`) on a :class:`ProcessPoolExecutor`; each writes the
same session log a live trial would, with the protocol's metadata. Every trial's seed depends
only on the study seed, the participant index and the trial index, so the logs' content (and
the summary's numbers) are the same whatever the number of jobs.

The workers are background work: at ``nice`` 10 by default, BLAS limited to one thread, and
with ``spare_loop_cpu`` off the CPU a live session's loop runs on
(:mod:`hitl_app.session.cpu`), so a study simulated beside a live session does not make its
ticks late.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path

from hitl_app.session.cpu import background_pool, stop_pool
from hitl_app.session.logged_run import Progress, log_run
from hitl_app.study.config import StudyConfig
from hitl_app.study.protocol import (
    ParticipantPlan,
    Step,
    build_steps,
    latin_square,
    order_of,
    scan_study,
    study_folder,
)
from hitl_app.study.scheduler import CONNECT_TIMEOUT_S


@dataclass
class SimulationResult:
    """What :func:`simulate_study` did."""

    folder: Path
    plans: list[ParticipantPlan]
    logs: list[Path] = field(default_factory=list)
    wall_s: float = 0.0
    jobs: int = 1


def plan_simulated(study: StudyConfig, folder: Path, n: int) -> list[ParticipantPlan]:
    """Plans of ``n`` new simulated participants ``SIM###`` (rows balanced as if in turn)."""
    state = scan_study(study, folder)
    done, busy = state.row_counts()
    rows = len(latin_square(len(study.conditions), study.counterbalance))
    assert len(done) == rows
    first = state.next_index()
    taken = set(state.participants())
    plans = []
    for i in range(n):
        row = min(range(rows), key=lambda r: (done[r], busy[r], r))
        done[row] += 1
        index = first + i
        pid, k = f"SIM{index + 1:03d}", index + 1
        while pid in taken:
            k += 1
            pid = f"SIM{k:03d}"
        taken.add(pid)
        order = order_of(study, row)
        steps = build_steps(study, order)
        plans.append(ParticipantPlan(study, pid, index, row, order, False, steps))
    return plans


def run_step(plan: ParticipantPlan, step: Step, folder: Path) -> Path:
    """Run one practice or trial step of a simulated participant and log it; the log's path."""
    cfg = plan.session_config(step, simulated=True)
    ids = plan.log_ids(step)
    _, path = log_run(
        cfg,
        cfg.controller.mode,
        folder,
        study=ids.study,
        participant=ids.participant,
        session=ids.session,
        condition=ids.condition,
        extra_metadata=plan.metadata(step),
    )
    return Path(path)


def simulate_study(
    study: StudyConfig,
    participants: int,
    *,
    sessions_root: str | Path = "sessions",
    jobs: int | None = None,
    progress: bool = True,
    nice: int = 10,
    spare_loop_cpu: bool = False,
    scheduler: str | None = None,
    scheduler_timeout_s: float = CONNECT_TIMEOUT_S,
) -> SimulationResult:
    """Run ``participants`` simulated participants through ``study`` in parallel.

    Parameters
    ----------
    study
        The study (its ``seed`` seeds everything; change it with ``model_copy``).
    participants
        Number of new simulated participants (indices continue after those in the folder).
    sessions_root
        The study's folder is ``sessions_root/<study id>``.
    jobs
        Worker processes; default ``os.cpu_count()``; 1 runs in this process.
    progress
        A progress bar on stderr (only when it is a terminal).
    nice
        Niceness added to each worker process (0 to 19; a higher value yields more; any user
        may raise it). Not applied with ``jobs=1``, which runs in this process.
    spare_loop_cpu
        Keep the workers off the CPU a live session's loop uses (the last one) when there
        are two or more.
    scheduler
        A Dask scheduler's address (``tcp://host:8786``): the steps run on that cluster's
        workers, which write the logs, so the study folder must be on a filesystem they
        share. On one machine the process pool is kept (``jobs``): it is simpler and starts
        faster than a cluster.
    """
    folder = study_folder(study, sessions_root)
    folder.mkdir(parents=True, exist_ok=True)
    jobs = max(1, int(jobs or os.cpu_count() or 1))
    plans = plan_simulated(study, folder, participants)
    tasks = [(plan, step) for plan in plans for step in plan.steps if step.is_trial]
    result = SimulationResult(folder, plans, jobs=jobs)
    bar = Progress(len(tasks), "simulate") if progress else None
    t0 = time.perf_counter()
    if scheduler is not None:
        from distributed import as_completed as dask_completed

        from hitl_app.study.scheduler import connect

        # checked, with a deadline around the whole start
        client = connect(scheduler, timeout_s=scheduler_timeout_s)
        with client:
            result.jobs = len(client.nthreads())
            futures = [
                client.submit(run_step, plan, step, folder, pure=False) for plan, step in tasks
            ]
            for i, fut in enumerate(dask_completed(futures)):
                result.logs.append(fut.result())
                if bar:
                    bar.update(i + 1)
    elif jobs == 1:
        for i, (plan, step) in enumerate(tasks):
            result.logs.append(run_step(plan, step, folder))
            if bar:
                bar.update(i + 1)
    else:
        pool = background_pool(jobs, nice=nice, spare_loop_cpu=spare_loop_cpu)
        try:
            futures = [pool.submit(run_step, plan, step, folder) for plan, step in tasks]
            for i, fut in enumerate(as_completed(futures)):
                result.logs.append(fut.result())
                if bar:
                    bar.update(i + 1)
        except BaseException:  # Ctrl-C or a failed step: the workers end now
            stop_pool(pool)
            raise
        pool.shutdown()
    if bar:
        bar.close()
    result.wall_s = time.perf_counter() - t0
    result.logs.sort()
    return result
