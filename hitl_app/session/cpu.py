"""What a normal (non-root) user can do to keep the 25 Hz loop on time on a busy machine.

SCHED_FIFO (``live.realtime_priority``) needs root or ``CAP_SYS_NICE``; without it the loop
is one more ordinary thread. Four things need no privilege:

- **BLAS pinned to one thread** (:func:`limit_blas_threads`, threadpoolctl). OpenBLAS splits a
  LAPACK call over a thread per core and waits for the slowest; when the other cores are
  busy, a 100 x 100 solve of 0.15 ms waits for a time slice of a thread that is not running
  (up to 274 ms measured at a load of 11, at most 9 ms single-threaded). The matrices here
  are 3 x 3 to 10 x 10: one thread is also the fastest on an idle machine.
- **Background workers at a lower priority** (:func:`background_worker`): each in a session
  of its own whose autogroup is at nice 10 (:func:`own_autogroup`), and at nice 10 itself;
  with autogroups (most desktop kernels) ``os.nice`` alone orders processes only within one
  terminal's session and does nothing against a loop started from another.
- **A CPU split** (:func:`split_cpus`, ``sched_setaffinity``): with two or more CPUs the loop's
  thread runs on the last allowed CPU, and the session's other threads (log writer,
  adaptation worker) and, when asked, background workers on the others. Both sides compute
  the split from their own allowed set, so two processes started apart agree on it.
- **A documented privilege path** for those who may use it: ``setcap cap_sys_nice+ep`` on
  the interpreter, an ``rtprio`` limit in ``/etc/security/limits.conf``, or rtkit (README).

Linux only where the OS call is Linux only (affinity); elsewhere the calls do nothing and
say so.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hitl_app.config import LiveConfig
    from hitl_app.log.writer import SessionLogWriter
    from hitl_app.session.recorder import SessionRecorder

__all__ = [
    "background_pool",
    "autogroup_nice",
    "background_worker",
    "blas_info",
    "limit_blas_threads",
    "own_autogroup",
    "pin_thread",
    "split_cpus",
    "stop_pool",
    "worker_state",
]


def blas_info() -> list[dict]:
    """threadpoolctl's view of the BLAS / OpenMP pools loaded in this process
    (``internal_api``, ``num_threads``, ``filepath``, ...)."""
    from threadpoolctl import threadpool_info

    return threadpool_info()


def limit_blas_threads(n: int | None) -> str:
    """Limit every BLAS pool of this process to ``n`` threads (``None``: leave them);
    returns a one-line account for the session's log, e.g. ``"BLAS: 1 thread (openblas x2)"``.

    The limit stays for the life of the process (threadpoolctl's global form, no context).
    Call it after numpy / scipy are imported: threadpoolctl sets the pools it finds loaded."""
    from threadpoolctl import threadpool_limits

    if n is not None:
        import numpy  # noqa: F401  (load the pools this limits)
        import scipy.linalg  # noqa: F401

        threadpool_limits(limits=int(n), user_api="blas")
    pools = [p for p in blas_info() if p.get("user_api") == "blas"]
    if not pools:
        return "BLAS: no thread pool found"
    threads = sorted({int(p["num_threads"]) for p in pools})
    apis = sorted({str(p["internal_api"]) for p in pools})
    counted = ", ".join(f"{a} x{sum(p['internal_api'] == a for p in pools)}" for a in apis)
    shown = "/".join(str(t) for t in threads)
    word = "thread" if threads == [1] else "threads"
    return f"BLAS: {shown} {word} ({counted})"


def split_cpus(allowed: set[int] | None = None) -> tuple[int | None, set[int]]:
    """``(loop_cpu, others)``: the loop's CPU (the highest allowed) and the rest; ``(None,
    allowed)`` when fewer than two CPUs are allowed (nothing to split) or affinity is not
    available on this OS."""
    if allowed is None:
        if not hasattr(os, "sched_getaffinity"):
            return None, set()
        allowed = set(os.sched_getaffinity(0))
    if len(allowed) < 2:
        return None, set(allowed)
    loop = max(allowed)
    return loop, set(allowed) - {loop}


def pin_thread(cpus: set[int], tid: int = 0) -> bool:
    """Run thread ``tid`` (``0``: the calling thread; Linux takes a thread id here) on
    ``cpus`` only; False when the OS refuses or has no affinity call."""
    if not cpus or not hasattr(os, "sched_setaffinity"):
        return False
    try:
        os.sched_setaffinity(tid, cpus)
    except OSError:
        return False
    return True


def background_worker(
    nice: int = 10, spare_loop_cpu: bool = False, blas_threads: int | None = 1
) -> None:
    """Initializer of a background worker process: a session of its own with its autogroup
    at ``nice`` (:func:`own_autogroup`) and ``os.nice(nice)`` (a normal user may always
    lower its own priority), BLAS limited to ``blas_threads`` (None: left), and with
    ``spare_loop_cpu`` the loop's CPU (:func:`split_cpus`) left out of its affinity."""
    if nice:
        own_autogroup(int(nice))
        try:
            os.nice(int(nice))
        except OSError:
            pass
    if spare_loop_cpu:
        loop, others = split_cpus()
        if loop is not None:
            pin_thread(others)
    limit_blas_threads(blas_threads)


def own_autogroup(nice: int) -> bool:
    """Put this process in a session of its own and give its autogroup ``nice``; False when
    the kernel has no autogroups or this process cannot start a session.

    With ``kernel.sched_autogroup_enabled`` (the default of most desktop distributions),
    the CPU is shared fairly between *sessions* (a terminal, a desktop service) first, and
    ``os.nice`` only orders the processes inside one: workers at nice 10 in a terminal's
    session still take their session's full share from the loop in another. A worker in a
    session of its own, whose autogroup is at nice 10, yields to the loop's session. Any
    user may raise an autogroup's nice value of a process of theirs (sched(7))."""
    import errno
    import random
    import time

    path = "/proc/self/autogroup"
    if not os.path.exists(path):
        return False
    try:
        os.setsid()  # a new session is a new autogroup; not the caller's (its shell's)
    except OSError:  # a session or group leader already: leave the caller's group alone
        return False
    _exit_with_parent()  # out of the parent's session: Ctrl-C and killpg miss it
    # the kernel takes one autogroup nice change every 100 ms from a user without
    # CAP_SYS_ADMIN (EAGAIN otherwise): workers starting together take turns
    deadline = time.monotonic() + 3.0
    while True:
        try:
            with open(path, "w") as f:
                f.write(str(int(nice)))
            return True
        except OSError as err:
            if err.errno != errno.EAGAIN or time.monotonic() > deadline:
                return False
            time.sleep(0.1 + 0.05 * random.random())


def autogroup_nice() -> int | None:
    """This process's autogroup nice value (None without autogroups)."""
    try:
        with open("/proc/self/autogroup") as f:
            return int(f.read().split("nice")[1])
    except (OSError, IndexError, ValueError):
        return None


def _exit_with_parent(period_s: float = 0.5) -> None:
    """A daemon thread that ends this worker once its parent is gone (re-parented)."""
    import threading
    import time

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os._exit(1)

    threading.Thread(target=watch, name="hitl-parent-watch", daemon=True).start()


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers now (on Ctrl-C or an error): workers
    in sessions of their own get no Ctrl-C from the terminal."""
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            proc.terminate()
        except (OSError, AttributeError):
            pass


def background_pool(
    jobs: int, *, nice: int = 10, spare_loop_cpu: bool = False, blas_threads: int | None = 1
) -> ProcessPoolExecutor:
    """A process pool whose workers run :func:`background_worker` first."""
    return ProcessPoolExecutor(
        max_workers=jobs,
        initializer=background_worker,
        initargs=(nice, spare_loop_cpu, blas_threads),
    )


def worker_state() -> dict:
    """This process's niceness, affinity and BLAS threads (for tests and the bench)."""
    import numpy  # noqa: F401  (the pools are those of numpy and scipy)
    import scipy.linalg  # noqa: F401

    affinity = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    pools = [p for p in blas_info() if p.get("user_api") == "blas"]
    return {
        "nice": os.nice(0),
        "autogroup_nice": autogroup_nice(),
        "session_leader": os.getsid(0) == os.getpid(),
        "affinity": affinity,
        "blas_threads": sorted({int(p["num_threads"]) for p in pools}),
    }


class ThreadPlacement:
    """Where and how urgently a live session's threads run, each step undone at the end.

    With ``live.cpu_split`` and two CPUs or more, :meth:`split_cpus` keeps the last CPU for
    the loop's thread and puts the log writer on the others (:attr:`other_cpus`, where the
    adaptation worker goes too). With ``live.realtime_priority``, :meth:`ask_realtime_priority`
    asks SCHED_FIFO for the loop's thread and one level below for the writer. Each says in
    the log what it did (or why not) and returns its undo, or None when it did nothing. A
    fake clock (tests) never sleeps: with one, nothing is moved.
    """

    def __init__(
        self,
        live: LiveConfig,
        writer: SessionLogWriter,
        recorder: SessionRecorder,
        *,
        real_clock: bool,
    ) -> None:
        self.live = live
        self.writer = writer
        self.recorder = recorder
        self.real_clock = real_clock
        self.other_cpus: set[int] = set()
        """The CPUs of the split other than the loop's (empty without a split)."""

    def ask_realtime_priority(self):
        """SCHED_FIFO for this thread (the loop's) and, one level below, for the log's writer
        thread, if the OS grants it; returns the undo.

        The writer shares the GIL with the loop: at normal priority, a browser on the same
        cores can preempt it while it holds the GIL, and the loop then waits for the whole
        time slice (tick compute max 18 ms measured with Chromium rendering beside it)."""
        prio = self.live.realtime_priority
        if (
            prio is None
            or not hasattr(os, "sched_setscheduler")
            or not self.real_clock  # a fake clock never sleeps
        ):
            return None
        try:
            old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (PermissionError, OSError) as err:
            self.recorder.event(
                0.0,
                f"real-time priority {prio} not granted ({err.strerror or err}):"
                " ticks may be late when the CPUs are busy",
                level="warning",
            )
            return None
        writer, also = self.writer.thread_id, ""
        if writer is not None:
            wprio = max(prio - 1, 1)
            try:
                os.sched_setscheduler(writer, os.SCHED_FIFO, os.sched_param(wprio))
                also = f", {wprio} for the log writer"
            except OSError:  # the loop's priority alone still helps
                pass
        self.recorder.event(0.0, f"real-time priority: SCHED_FIFO {prio} for the loop{also}")

        def restore() -> None:
            try:
                os.sched_setscheduler(0, old_policy, old_param)
            except OSError:
                pass

        return restore

    def split_cpus(self):
        """With ``live.cpu_split`` and two or more CPUs: this thread (the loop's) on the last
        CPU, the log writer (and later the adaptation worker) on the others; returns the undo.
        No privilege is needed; a fake clock (tests) is left alone."""
        if not self.live.cpu_split or not self.real_clock:
            return None
        if not hasattr(os, "sched_getaffinity"):
            return None
        before = set(os.sched_getaffinity(0))
        loop_cpu, others = split_cpus(before)
        if loop_cpu is None or not pin_thread({loop_cpu}):
            return None
        self.other_cpus |= others
        writer = self.writer.thread_id
        if writer is not None:
            pin_thread(others, writer)
        self.recorder.event(
            0.0,
            f"CPU split: the loop on CPU {loop_cpu}, the writer and adaptation worker on"
            f" {','.join(map(str, sorted(others)))}",
        )
        return lambda: pin_thread(before)
