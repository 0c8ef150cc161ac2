"""``rt``: the loop beside a CPU load as a normal user, with and without what such a user
can do (BLAS on one thread, niced workers, a CPU split), and at SCHED_FIFO as root.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from hitl_app.bench.timing import Timing
from hitl_app.config import load_preset

# The loop beside a CPU load, as a normal user (no SCHED_FIFO), without and with what such a
# user can do (hitl_app.session.cpu). Each arm runs two fresh processes: the load (2 worker
# processes running headless 120 s simulations back to back, as `study simulate --jobs 2`
# does) and the live session's loop (the simulated participant, logging on), both as uid
# nobody when the bench runs as root.
RT_ARMS = (
    # (label, loop's blas_threads, loop's cpu_split, load's nice, load's BLAS, spare CPU)
    ("none (BLAS threads, nice 0)", None, False, 0, None, False),
    ("BLAS 1 thread", 1, False, 0, 1, False),
    ("BLAS 1 + workers nice 10", 1, False, 10, 1, False),
    ("BLAS 1 + nice 10 + workers off the last CPU", 1, False, 10, 1, True),
    ("BLAS 1 + nice 10 + CPU split (loop pinned)", 1, True, 10, 1, True),
)


def _as_normal_user(argv: list[str]) -> tuple[list[str], str]:
    """``argv`` run as uid nobody when this is root (setpriv; CAP_DAC_READ_SEARCH kept so
    that an interpreter under /root stays readable: it grants no scheduling privilege)."""
    import shutil

    if os.geteuid() != 0:
        return argv, f"uid {os.geteuid()}"
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        raise RuntimeError("bench rt runs as root and needs setpriv to drop to a normal user")
    wrap = [
        setpriv, "--reuid=nobody", "--regid=nogroup", "--clear-groups",
        "--inh-caps=+dac_read_search", "--ambient-caps=+dac_read_search",
    ]
    return wrap + argv, "uid nobody (setpriv)"


def _rt_python(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def rt_load_child(nice: int, blas, spare: bool) -> None:
    """The load of one arm: 2 background workers simulating until killed."""
    import signal

    from hitl_app.session.cpu import background_pool, stop_pool
    from hitl_app.sim.run import run_headless

    cfg = load_preset("paper")
    pool = background_pool(2, nice=nice, spare_loop_cpu=spare, blas_threads=blas)

    me = os.getpid()

    def end(*_):  # forked after this was set, the workers have it too: they just end
        if os.getpid() == me:
            stop_pool(pool)
        os._exit(0)

    signal.signal(signal.SIGTERM, end)
    while True:
        futs = [pool.submit(run_headless, cfg, "adaptive") for _ in range(2)]
        for f in futs:
            f.result()


def rt_loop_child(duration_s: float, blas, split: bool, fifo: bool) -> None:
    """One arm's live session: prints its timing report and its CPU events as JSON."""
    import asyncio
    import json
    import tempfile

    from hitl_app.config import apply_overrides
    from hitl_app.session.runtime import LiveSession

    sets = [
        f"live.blas_threads={'null' if blas is None else blas}",
        f"live.cpu_split={'true' if split else 'false'}",
        f"live.realtime_priority={10 if fifo else 'null'}",
    ]
    cfg = apply_overrides(load_preset("paper"), sets)
    with tempfile.TemporaryDirectory() as tmp:
        session = LiveSession(cfg, source="sim", sessions_dir=tmp, duration_s=duration_s)
        result = asyncio.run(session.run())
    print(json.dumps(result.timing | {"blas": session._blas}))


def _rt_arm(duration_s: float, arm: tuple, *, as_root_fifo: bool = False) -> dict:
    import json
    import subprocess

    _, blas, split, nice, load_blas, spare = arm
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    load_cmd = _rt_python(
        f"from hitl_app.bench.rt import rt_load_child; rt_load_child({nice}, {load_blas}, {spare})"
    )
    loop_cmd = _rt_python(
        "from hitl_app.bench.rt import rt_loop_child;"
        f" rt_loop_child({duration_s}, {blas}, {split}, {as_root_fifo})"
    )
    if not as_root_fifo:
        load_cmd, _ = _as_normal_user(load_cmd)
        loop_cmd, _ = _as_normal_user(loop_cmd)
    load = subprocess.Popen(
        load_cmd, env=env, cwd="/", stdout=subprocess.DEVNULL, start_new_session=True
    )
    try:
        time.sleep(3.0)  # the load's imports and first runs: busy before the loop starts
        out = subprocess.run(  # a session of its own, as serve's session process
            loop_cmd, env=env, cwd="/", capture_output=True, text=True, check=False,
            start_new_session=True,
        )  # fmt: skip
    finally:
        os.killpg(load.pid, 15)
        load.wait()
    if out.returncode != 0:
        raise RuntimeError(f"bench rt: the loop's process failed: {out.stderr.strip()[-400:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _rt_fig(reps: list[dict], key: str, name: str, *, unit="ms", goal="", ok=None) -> Timing:
    """One figure over the rounds: median (p50 column) and worst (p99 column)."""
    vals = [float(rep[key]) for rep in reps]
    t = Timing(name, float(np.median(vals)), max(vals), len(vals), target=goal, unit=unit)
    t.met = ok(max(vals)) if ok is not None else None
    return t


def bench_rt(*, quick: bool = False) -> list[Timing]:
    """A 30 s real-time session beside a 2-process CPU load, as a normal user (no SCHED_FIFO):
    jitter p99, overruns and missed deadlines without and with the unprivileged measures.
    The arms alternate over rounds (2; ``--quick``: 1 round of 10 s) in a rotated order, so a
    change of the machine's other load is shared out; each figure is the median over the
    rounds (p50 column) and the worst (p99 column). As root, one more arm with SCHED_FIFO
    for reference."""
    duration, rounds = (10.0, 1) if quick else (30.0, 2)
    _, who = _as_normal_user([])
    arms = [(a, False) for a in RT_ARMS]
    if os.geteuid() == 0:
        arms.append((("root, SCHED_FIFO 10 + BLAS 1 + nice 10", *RT_ARMS[2][1:]), True))
    reps: dict[int, list[dict]] = {i: [] for i in range(len(arms))}
    for r in range(rounds):
        order = list(range(len(arms)))
        order = order[r % len(order) :] + order[: r % len(order)]
        for i in order:
            arm, fifo = arms[i]
            reps[i].append(_rt_arm(duration, arm, as_root_fifo=fifo))
    out: list[Timing] = []
    for i, (arm, fifo) in enumerate(arms):
        label = arm[0] + ("" if fifo else f", {who}")
        target = i == 2  # BLAS 1 + nice 10: the defaults a normal user gets

        vals = reps[i]
        lim = {"goal": "<= 5 ms", "ok": lambda v: v <= 5.0} if target else {}
        out.append(_rt_fig(vals, "jitter_p99_ms", f"rt {duration:g} s beside load, {label}:"
                           " jitter p99", **lim))  # fmt: skip
        out.append(_rt_fig(vals, "jitter_p50_ms", f"rt, {label}: jitter p50"))
        out.append(_rt_fig(vals, "compute_p99_ms", f"rt, {label}: compute p99"))
        out.append(_rt_fig(vals, "overruns", f"rt, {label}: overruns", unit="ticks"))
        lim = {"goal": "0", "ok": lambda v: v == 0} if target else {}
        out.append(_rt_fig(vals, "missed", f"rt, {label}: missed deadlines", unit="ticks", **lim))
    return out
