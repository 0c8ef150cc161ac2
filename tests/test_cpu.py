"""What a normal user can do for the loop (hitl_app.session.cpu): BLAS pinned to one thread in
the session's process and in background workers, workers' niceness and CPU split applied."""

from __future__ import annotations

import asyncio
import os

import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from hitl_app.config import apply_overrides, load_preset
from hitl_app.log.reader import read_session
from hitl_app.session.cpu import autogroup_nice, background_pool, split_cpus, worker_state
from hitl_app.session.runtime import LiveSession

MANY_CPUS = hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) >= 2


def _blas_threads() -> set[int]:
    return {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}


def _events(path) -> list[str]:
    return [m["message"] for m in read_session(path).messages["/events"]]


def test_split_cpus_keeps_the_last_for_the_loop():
    assert split_cpus({0, 1, 2, 3}) == (3, {0, 1, 2})
    assert split_cpus({4, 7}) == (7, {4})
    assert split_cpus({5}) == (None, {5})  # one CPU: nothing to split


# the session process's own BLAS: tests/test_session_process.py (sessions follow one another)


def test_live_session_limits_blas_only_when_configured(tmp_path):
    with threadpool_limits(limits=2, user_api="blas"):  # restored at exit for other tests
        cfg = apply_overrides(load_preset("paper"), ["live.blas_threads=null"])
        LiveSession(cfg, source="sim", sessions_dir=tmp_path, duration_s=0.1).abandon("t")
        assert _blas_threads() == {2}
        s = LiveSession(load_preset("paper"), source="sim", sessions_dir=tmp_path,
                        duration_s=0.1)  # fmt: skip
        assert _blas_threads() == {1} and s._blas.startswith("BLAS: 1 thread")
        s.abandon("t")


@pytest.mark.skipif(not MANY_CPUS, reason="a CPU split needs two CPUs")
@pytest.mark.parametrize("split", [True, False])
def test_cpu_split_pins_the_loop_and_the_writer_apart(tmp_path, split):
    before = os.sched_getaffinity(0)
    loop_cpu, others = split_cpus(before)
    cfg = apply_overrides(
        load_preset("paper"),
        [f"live.cpu_split={str(split).lower()}", "live.realtime_priority=null"],
    )
    s = LiveSession(cfg, source="sim", sessions_dir=tmp_path, duration_s=0.2)
    seen = []
    s.on_tick = lambda snap: seen.append(
        (os.sched_getaffinity(0), os.sched_getaffinity(s.writer.thread_id))
    )
    result = asyncio.run(s.run())
    assert seen and result.reason == "completed"
    if split:
        assert all(loop == {loop_cpu} and writer == others for loop, writer in seen)
        assert any(e.startswith(f"CPU split: the loop on CPU {loop_cpu}") for e in _events(s.path))
    else:
        assert all(loop == before for loop, _ in seen)
    assert os.sched_getaffinity(0) == before  # the thread gets its CPUs back at the end


def test_background_workers_are_niced_pinned_and_single_threaded():
    own = os.nice(0)
    with background_pool(1, nice=3, spare_loop_cpu=True) as pool:
        state = pool.submit(worker_state).result(timeout=60)
    assert state["nice"] == min(own + 3, 19)
    if autogroup_nice() is not None:  # a session of its own, its autogroup at nice 3
        assert state["session_leader"] and state["autogroup_nice"] == 3
    assert state["blas_threads"] == [1]
    loop_cpu, others = split_cpus()
    if loop_cpu is not None:
        assert state["affinity"] == sorted(others) and loop_cpu not in state["affinity"]
    with background_pool(1, nice=0, blas_threads=None) as pool:
        plain = pool.submit(worker_state).result(timeout=60)
    assert plain["nice"] == own and plain["affinity"] == sorted(os.sched_getaffinity(0))
    assert not plain["session_leader"] and plain["autogroup_nice"] == autogroup_nice()


def test_study_simulate_uses_the_background_pool(monkeypatch, tmp_path):
    # the pool simulate_study builds is the niced, single-threaded one, with its options
    import hitl_app.study.simulated_study as sim

    made = {}

    def spy(jobs, **kw):
        made.update(kw, jobs=jobs)
        pool = background_pool(jobs, **kw)
        made["state"] = pool.submit(worker_state).result(timeout=60)
        return pool

    monkeypatch.setattr(sim, "background_pool", spy)
    monkeypatch.setattr(sim, "run_step", _fake_step)
    study = _tiny_study()
    sim.simulate_study(study, 1, sessions_root=tmp_path, jobs=2, progress=False, nice=4,
                       spare_loop_cpu=True)  # fmt: skip
    assert made["jobs"] == 2 and made["nice"] == 4 and made["spare_loop_cpu"] is True
    assert made["state"]["blas_threads"] == [1] and made["state"]["nice"] >= 4


def _fake_step(plan, step, folder):
    return folder / f"{plan.index}-{step.index}.mcap"


def _tiny_study():
    from hitl_app.study.config import load_study

    return load_study("quick-study")


def test_workers_out_of_the_parents_session_end_with_it(tmp_path):
    """A niced worker is in a session of its own (no Ctrl-C, no killpg reaches it): when
    its parent dies, even by SIGKILL, it ends within a second or so."""
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(
        "import os\n"
        "from hitl_app.session.cpu import background_pool, worker_state\n"
        "if __name__ == '__main__':\n"
        "    pool = background_pool(2, nice=1)\n"
        "    [f.result() for f in [pool.submit(worker_state) for _ in range(4)]]\n"
        "    print(*[p.pid for p in pool._processes.values()], flush=True)\n"
        "    os.kill(os.getpid(), 9)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=60, env=env)  # fmt: skip
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2, out.stderr[-500:]
    deadline = time.monotonic() + 5.0
    alive = pids
    while alive and time.monotonic() < deadline:
        time.sleep(0.1)
        alive = [p for p in pids if os.path.exists(f"/proc/{p}") and _not_zombie(p)]
    assert not alive, f"workers {alive} outlived their parent"


def _not_zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
