"""A live session: plant, controller and participant against the clock, logged as it runs.

:class:`LiveSession` runs the deterministic simulation pieces (``hitl_app.sim``) in a
:class:`~hitl_app.session.loop.FixedRateLoop` at the config's rate. Each tick it

1. takes in a finished adaptation (worker mode), recording the tick it takes effect,
2. reads the participant's latest input as a snapshot (never waits for a device),
3. applies ``u_a = -K_a x``, updates the estimate, starts an adaptation when one is due
   (inline when it fits the tick budget, else in a worker thread),
4. logs the tick through the writer thread, and steps the plant.

Nothing on the tick blocks on disk, the browser or a slow solve. The stability guard applies
to every change of gain. A pause stops the plant (nothing steps, nothing is logged) and is an
event in the log; so are resume, input loss and the end with its reason. The latest state is
kept in :attr:`LiveSession.snapshot` for the GUI, which only reads it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hitl_app.config import SessionConfig
from hitl_app.log.paths import ADHOC_IDS, SessionIds
from hitl_app.log.writer import SessionLogWriter
from hitl_app.session.cpu import ThreadPlacement, limit_blas_threads, pin_thread
from hitl_app.session.display import DISPLAY_METADATA, DisplayLatency
from hitl_app.session.inputs import InputSample, InputSource
from hitl_app.session.loop import Clock, FixedRateLoop, MonotonicClock
from hitl_app.session.recorder import SessionRecorder
from hitl_app.session.simulated_participants import (
    SimulatedKeyboardParticipant,
    SimulatedParticipant,
)
from hitl_app.session.snapshot import Snapshot, drawn_pose
from hitl_app.sim.controller import Adaptation, SharedController
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.plant import VehicleManipulator, world_pose
from hitl_app.sim.track import build_track

_LOST_FLAGS = frozenset({"stale", "no_input"})


@dataclass
class SessionResult:
    """What a finished live session reports."""

    path: Path
    reason: str
    ticks: int
    timing: dict
    adaptations_accepted: int
    adaptations_rejected: int
    adaptation_compute_ms: dict = field(default_factory=dict)


class SessionWatch:
    """The moments of a session worth an event in the log, apart from the controller's: the
    vehicle leaving the road and coming back (:meth:`road`), the participant's input lost
    and back (:meth:`input`)."""

    def __init__(self, recorder: SessionRecorder, road_width: float) -> None:
        self.recorder = recorder
        self.road_width = float(road_width)
        self._off_road = False
        self._had_input = False
        self._input_lost = False

    def road(self, t: float, x: np.ndarray) -> bool:
        """Whether the vehicle is off the road (its centre beyond an edge, ``|d_v| > w / 2``);
        the log gets an event when it leaves the road and when it is back."""
        half = 0.5 * self.road_width
        off = abs(float(x[1])) > half
        if off != self._off_road:
            self._off_road = off
            if off:
                side = "left" if x[1] > 0 else "right"
                self.recorder.event(
                    t,
                    f"off road: the vehicle left the road on the {side}"
                    f" (d_v = {float(x[1]):+.2f} m, road half-width {half:g} m)",
                    level="warning",
                )
            else:
                self.recorder.event(t, "back on the road")
        return off

    def input(self, t: float, sample: InputSample) -> None:
        """Log the moments the participant's input is lost (stale, gone) and comes back."""
        lost = bool(_LOST_FLAGS & set(sample.flags))
        if not lost:
            self._had_input = True
        if lost and self._had_input and not self._input_lost:
            self._input_lost = True
            self.recorder.event(
                t,
                f"input lost: {sample.device} ({', '.join(sorted(sample.flags))})",
                level="warning",
            )
        elif not lost and self._input_lost:
            self._input_lost = False
            self.recorder.event(t, f"input back: {sample.device}")


class AdaptationRunner:
    """Runs a live session's adaptations (identify, design, guard: ``controller.problem``)
    inline on the tick or in a worker thread, and keeps what each cost.

    ``live.adaptation`` chooses: ``"inline"``, ``"worker"``, or ``"auto"``: inline while the
    running estimate of an adaptation's cost (exponential, weight 0.2 on the newest) is at
    most half a tick. The worker runs one adaptation at a time at normal priority on
    ``worker_cpus`` (the CPUs the loop left to the others, empty when there is no split).
    """

    def __init__(self, controller: SharedController, mode: str, dt: float, worker_cpus: set[int]):
        self.controller = controller
        self.mode = mode
        self.dt = dt
        self.worker_cpus = worker_cpus
        self._worker: concurrent.futures.ThreadPoolExecutor | None = None
        self._pending: concurrent.futures.Future | None = None
        self._inline_ms = 0.0  # running estimate of an adaptation's cost
        self._adapt_ms: list[float] = []

    @property
    def inline(self) -> bool:
        """Whether the next adaptation runs on the tick."""
        if self.mode == "auto":
            return self._inline_ms <= 0.5 * self.dt * 1e3
        return self.mode == "inline"

    def _run_timed(self, job):
        t0 = time.perf_counter()
        result = self.controller.problem.run(job)
        return result, time.perf_counter() - t0

    def run_now(self, job) -> tuple[Adaptation, float]:
        """Run ``job`` on this thread: the adaptation and its compute time, s."""
        result, compute_s = self._run_timed(job)
        self._note_cost(compute_s)
        return result, compute_s

    def submit(self, job) -> bool:
        """Hand ``job`` to the worker; False (and nothing done) while the last one runs."""
        if self._pending is not None:
            return False
        if self._worker is None:
            self._worker = concurrent.futures.ThreadPoolExecutor(
                1, "hitl-adapt", initializer=_normal_priority, initargs=(self.worker_cpus,)
            )
        self._pending = self._worker.submit(self._run_timed, job)
        return True

    def finished(self) -> tuple[Adaptation, float] | None:
        """The worker's adaptation and its compute time once it is done, else None."""
        if self._pending is None or not self._pending.done():
            return None
        result, compute_s = self._pending.result()
        self._pending = None
        self._note_cost(compute_s)
        return result, compute_s

    def shutdown(self) -> None:
        """Stop the worker, dropping an adaptation not yet started."""
        if self._worker is not None:
            self._worker.shutdown(wait=False, cancel_futures=True)

    def compute_ms(self) -> dict:
        """The count, median and 99th percentile of the adaptations' compute times, ms."""
        ms = np.array(self._adapt_ms) if self._adapt_ms else np.zeros(0)
        return {
            "count": int(len(ms)),
            "p50": float(np.median(ms)) if len(ms) else None,
            "p99": float(np.percentile(ms, 99)) if len(ms) else None,
        }

    def _note_cost(self, compute_s: float) -> None:
        ms = compute_s * 1e3
        self._adapt_ms.append(ms)
        if len(self._adapt_ms) > 10_000:
            del self._adapt_ms[:5000]
        self._inline_ms = ms if self._inline_ms == 0 else 0.8 * self._inline_ms + 0.2 * ms


class LiveSession:
    """One participant's session in real time.

    Parameters
    ----------
    config : SessionConfig
    source : InputSource or ``"sim"``
        The participant's input; ``"sim"`` plugs in the simulated participant.
    sessions_dir : directory of the session logs
    ids : SessionIds
        In the file name and the metadata; no condition: the controller mode.
    duration_s : float, optional; the scenario's duration by default
    clock : Clock, optional (a :class:`~hitl_app.session.loop.FakeClock` in tests)
    extra_metadata : more key-values for the log's metadata record
    on_tick : callable(Snapshot), optional; called after every tick, on the loop's thread
    """

    def __init__(
        self,
        config: SessionConfig,
        *,
        source: InputSource | str,
        sessions_dir: str | Path,
        ids: SessionIds = ADHOC_IDS,
        duration_s: float | None = None,
        clock: Clock | None = None,
        extra_metadata: dict | None = None,
        on_tick=None,
    ) -> None:
        self.config = config
        self.on_tick = on_tick  # called with the Snapshot after every tick (keep it quick)
        self.dt = config.dt
        self.track = build_track(config.scenario, config.seed)
        self.plant = VehicleManipulator.from_config(config)
        g = config.game.matrices()
        self.human: SimulatedHuman | None = None
        if source == "sim":
            self.human = SimulatedHuman(
                config.human,
                g["A"],
                g["B"][0],
                g["B"][1],
                dt=self.dt,
                seed=config.seed,
                keys=config.input,
            )
        self.controller = SharedController(
            config, true_cost=self.human.cost_at if self.human is not None else None
        )
        self.source: InputSource = source
        #: Called at the start of each tick, before the input is read (a session process
        #: drains its socket there: hitl_app.session.process).
        self.before_input: Callable[[], None] | None = None
        if source == "sim":
            now = lambda: self.k * self.dt  # noqa: E731 - session time, not clock time
            self.source = (
                SimulatedKeyboardParticipant(self.human, self.controller, now, config)
                if config.human.device == "keyboard"
                else SimulatedParticipant(self.human, self.controller, now)
            )
        self.duration_s = float(duration_s or config.scenario.duration_s)
        self.total_ticks = int(round(self.duration_s / self.dt))
        self.ids = ids.with_condition(config.controller.mode)
        meta = {"participant_kind": "simulated" if source == "sim" else "person"}
        meta |= {k: str(v) for k, v in (extra_metadata or {}).items()}
        self.writer = SessionLogWriter.create(
            sessions_dir,
            self.ids,
            config=config,
            seed=config.seed,
            extra_metadata=meta,
        )
        self.path = self.writer.path
        self.recorder = SessionRecorder(self.writer, self.track)
        self.loop = FixedRateLoop(
            self._tick, rate_hz=config.rate_hz, clock=clock or MonotonicClock()
        )
        self.clock = self.loop.clock
        # wall time of a clock reading: the open's wall time plus the clock's time since; log
        # time is wall time (a FakeClock gives a virtual wall clock, deterministic in tests)
        self._wall_ref = (time.time_ns(), self.clock.now())
        self._grid_next: int | None = None  # the loop deadline a tick without a gap has
        self.x = self.plant.reset(seed=config.seed)
        self.k = 0  # session ticks (not counting pauses)
        self.q_h_hat: np.ndarray | None = None
        self.snapshot = Snapshot()
        self.reason = "completed"
        self._lock = threading.Lock()
        self._last_compute = 0.0
        self.watch = SessionWatch(self.recorder, self.track.road_width)
        self.display = DisplayLatency()  # the page's display latency (session/display.py)
        # before the warm-up's first solves; a process-wide limit (threadpoolctl)
        self._blas = limit_blas_threads(config.live.blas_threads)
        self.placement = ThreadPlacement(
            config.live,
            self.writer,
            self.recorder,
            real_clock=isinstance(self.clock, MonotonicClock),
        )
        self.adaptations = AdaptationRunner(
            self.controller, config.live.adaptation, self.dt, self.placement.other_cpus
        )
        self._warm_up()

    def _warm_up(self) -> None:
        """Do every first-call cost (the participant's first equilibrium, the solvers' first
        setup, the first world pose) before the clock starts, not in tick 0."""
        if self.human is not None:
            self.human.respond_to(0.0, self.controller.q_a)
        self.controller.problem.run(self.controller.job(0, 0.0))  # pure: result discarded
        world_pose(self.track, 0.0, self.x)
        self.track.disturbance(0.0, self.dt)

    # ------------------------------------------------------------------ control
    def _wall_ns(self, clock_t: float) -> int:
        """The wall time (ns since the epoch) of the clock reading ``clock_t``."""
        wall0, clock0 = self._wall_ref
        return wall0 + round((clock_t - clock0) * 1e9)

    def _sync_clock_while_idle(self) -> None:
        """While no tick runs (before the first, paused, ended), session time stands still and
        the wall clock does not: an event logged now is at the wall time now. (While ticks
        run, each tick's deadline sets the log time.)"""
        if self.snapshot.state != "running" or self._grid_next is None:
            self.writer.set_clock(self.k * self.dt, self._wall_ns(self.clock.now()))

    def pause(self, why: str = "paused by the experimenter") -> None:
        """Stop the plant and the log until :meth:`resume` (not once a stop is asked)."""
        if self.snapshot.state == "running" and self.reason == "completed":
            self.loop.pause()
            self.snapshot.state = "paused"
            self.recorder.event(self.k * self.dt, f"pause: {why}")

    def resume(self, why: str = "resumed") -> None:
        if self.snapshot.state == "paused" and self.reason == "completed":
            self._sync_clock_while_idle()
            self.loop.resume()
            self.snapshot.state = "running"
            self.recorder.event(self.k * self.dt, f"resume: {why}")

    def stop(self, reason: str = "stopped") -> None:
        """End the session (thread-safe); the log is finished with ``reason``."""
        with self._lock:
            if self.reason == "completed":
                self.reason = reason
        self.loop.stop()

    def abandon(self, reason: str) -> None:
        """Finish the log of a session that was created but never run (no tick)."""
        if self.snapshot.state != "created":
            raise RuntimeError(
                f"abandon() is for a session that never ran; this one is {self.snapshot.state}"
            )
        with self._lock:
            if self.reason == "completed":  # an earlier stop's reason stands
                self.reason = reason
        self.snapshot.state = "ended"
        self._sync_clock_while_idle()
        self.recorder.event(0.0, f"end: {self.reason}")
        self.writer.close(reason=self.reason, ticks=0)

    def display_report(self, samples: list, fps=None, renderer=None, rtt_ms=None) -> None:
        """The page's display latency report: one ``/display`` message a sample, now."""
        if self.snapshot.state != "ended":
            self._sync_clock_while_idle()
            self.display.log(self.writer, self.k * self.dt, samples, fps, renderer, rtt_ms)

    def event(self, message: str, *, level: str = "info") -> None:
        """A session event on the log's ``/events`` channel (thread-safe)."""
        self._sync_clock_while_idle()
        self.recorder.event(self.k * self.dt, message, level=level)

    # ------------------------------------------------------------------ the tick
    def _take_in(self, result: Adaptation, compute_s: float, k_applied: int) -> None:
        applied = self.controller.apply(result, k_applied)
        if applied.accepted and applied.estimate is not None:
            self.q_h_hat = applied.estimate.q
        self.recorder.adaptation(self.k * self.dt, applied, compute_s=compute_s)

    def _tick(self, loop_k: int, t_sched: float) -> None:
        c0 = time.perf_counter()
        k, dt, x = self.k, self.dt, self.x
        t = k * dt
        if loop_k != self._grid_next:
            # the first tick (the countdown before it is not session time), or the first after
            # a pause or skipped deadlines: this tick's log time is its deadline's wall time
            self.writer.set_clock(t, self._wall_ns(t_sched), start=self._grid_next is None)
        self._grid_next = loop_k + 1
        if (done := self.adaptations.finished()) is not None:
            self._take_in(*done, k)
        if self.before_input is not None:  # a session process takes its waiting input in
            self.before_input()
        sample = self.source.read(self.clock.now(), x)
        u_h = sample.u_h
        self.watch.input(t, sample)
        step = self.controller.step(
            k, t, x, u_h, end_stop="clamped" in sample.flags, adapt=False, eig=True
        )
        if self.controller.due(k):
            job = self.controller.job(k, t)
            if self.adaptations.inline:
                # u_a of this tick is out: the gain is in force from the next tick, as in the
                # headless runs
                self._take_in(*self.adaptations.run_now(job), k + 1)
            elif not self.adaptations.submit(job):
                self.recorder.event(t, "adaptation skipped: the previous one is still running")
        w = self.track.disturbance(t, t + dt)
        s = self.track.arc_length(t)
        truth = None
        if self.human is not None:
            truth = (self.human.K, self.human.q)
        self.recorder.tick(
            k,
            t,
            s,
            x,
            w,
            u_h,
            step,
            device=sample.device,
            raw=_num(sample.raw),
            flags=sample.flags,
            age=sample.age_s,
            truth=truth,
            end_stop="clamped" in sample.flags,
        )
        wake = self.loop.wake_time
        self.recorder.timing(k, t, loop_k, t_sched, wake, self._last_compute)
        off_road = self.watch.road(t, x)
        self.x = self.plant.step(u_h, step.u_a, w)
        self.k = k + 1
        self.snapshot = Snapshot(
            k=k,
            t=t,
            s=s,
            x=tuple(x),
            u_h=u_h,
            u_a=step.u_a,
            K_h_hat=tuple(step.K_h_hat[0]),
            K_a=tuple(step.K_a[0]),
            q_a=tuple(self.controller.q_a),
            q_h_hat=() if self.q_h_hat is None else tuple(self.q_h_hat),
            eig_real=tuple(step.eig_real),
            device=sample.device,
            flags=tuple(sample.flags),
            off_road=off_road,
            **drawn_pose(self.track, t + dt, self.x),  # the page draws the state the tick made
            input_seq=self.display.take(self.source, k),
            jitter_ms=(wake - t_sched) * 1e3,
            compute_ms=self._last_compute * 1e3,
            state=self.snapshot.state,
        )
        if self.on_tick is not None:
            self.on_tick(self.snapshot)
        if self.k >= self.total_ticks:
            self.loop.stop()
        self._last_compute = time.perf_counter() - c0

    # ------------------------------------------------------------------ running
    async def run(self) -> SessionResult:
        """Run to the end (duration, stop or error); the log is finished in every case."""
        old_interval = sys.getswitchinterval()
        sys.setswitchinterval(0.0002)  # another thread may hold the GIL for at most 0.2 ms
        self.snapshot.state = "running"
        restore = unpin = None
        try:
            self._sync_clock_while_idle()  # the first tick sets it to its deadline
            self.recorder.event(0.0, f"start: {self.duration_s:g} s at {self.config.rate_hz:g} Hz")
            self.recorder.event(0.0, self._blas)
            unpin = self.placement.split_cpus()
            restore = self.placement.ask_realtime_priority()
            timing = await self.loop.run(max_ticks=None)
        except BaseException as err:
            self.reason = f"error: {type(err).__name__}: {err}"
            raise
        finally:
            sys.setswitchinterval(old_interval)
            if restore is not None:
                restore()
            if unpin is not None:
                unpin()
            self.snapshot.state = "ended"
            self.adaptations.shutdown()
            if self.reason == "completed" and self.k < self.total_ticks:
                self.reason = "stopped"
            self._sync_clock_while_idle()  # the end is now (also after a pause)
            self.recorder.event(self.k * self.dt, f"end: {self.reason}")
            if self.human is None:  # a person's page measured its display latency
                self.writer.add_metadata(DISPLAY_METADATA, self.display.metadata())
            self.writer.close(reason=self.reason, ticks=self.k)
        return SessionResult(
            path=self.path,
            reason=self.reason,
            ticks=self.k,
            timing=timing,
            adaptations_accepted=self.controller.accepted,
            adaptations_rejected=self.controller.rejected,
            adaptation_compute_ms=self.adaptations.compute_ms(),
        )


def _normal_priority(cpus: set[int] = frozenset()) -> None:
    """A worker thread created by the real-time loop thread does not inherit its priority,
    nor its CPU (``cpus``: the others of the split, empty when there is none)."""
    if cpus:
        pin_thread(set(cpus))
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def _num(v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return 0.0
    return f if np.isfinite(f) else 0.0


def run_live(session: LiveSession) -> SessionResult:
    """Run a live session on a fresh event loop, stopping cleanly on Ctrl-C or SIGTERM."""
    import signal

    async def main():
        loop = asyncio.get_running_loop()
        for sig, name in ((signal.SIGINT, "SIGINT"), (signal.SIGTERM, "SIGTERM")):
            try:
                loop.add_signal_handler(sig, session.stop, f"stopped by {name}")
            except (NotImplementedError, RuntimeError):  # not the main thread
                pass
        return await session.run()

    return asyncio.run(main())
