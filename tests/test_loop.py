"""FixedRateLoop on a FakeClock: absolute deadlines, overruns, re-anchoring, pause, stop.

No timing assertions against the real clock here: timing targets are benchmarks
(``measure_loop``); the one real-clock test only counts ticks.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time

import numpy as np
import pytest

from hitl_app.session.loop import (
    Clock,
    FakeClock,
    FixedRateLoop,
    MonotonicClock,
    ReanchorEvent,
    measure_loop,
)

RATE = 25.0
P = 1.0 / RATE


class Recorder:
    """Tick callback that records (k, t_sched) and can burn fake time per tick."""

    def __init__(
        self, clock: FakeClock, compute: dict[int, float] | None = None, default: float = 0.0
    ) -> None:
        self.clock = clock
        self.compute = compute or {}
        self.default = default
        self.calls: list[tuple[int, float]] = []
        self.loop: FixedRateLoop | None = None
        self.actions: dict[int, object] = {}

    def __call__(self, k: int, t_sched: float) -> None:
        self.calls.append((k, t_sched))
        self.clock.advance(self.compute.get(len(self.calls) - 1, self.default))
        action = self.actions.get(len(self.calls) - 1)
        if callable(action):
            action()


def run(loop: FixedRateLoop, **kw: object) -> dict:
    return asyncio.run(loop.run(**kw))


def test_fake_clock_satisfies_the_protocol() -> None:
    assert isinstance(FakeClock(), Clock)
    assert isinstance(MonotonicClock(), Clock)


def test_deadlines_are_absolute_with_variable_compute() -> None:
    clock = FakeClock(t0=100.0)
    rng = np.random.default_rng(0)
    # compute from 0 to 0.9 periods: always on time, never an overrun
    compute = {i: float(c) for i, c in enumerate(rng.uniform(0.0, 0.9 * P, size=500))}
    rec = Recorder(clock, compute)
    loop = FixedRateLoop(rec, rate_hz=RATE, clock=clock)
    rep = run(loop, max_ticks=500)
    ks = [k for k, _ in rec.calls]
    assert ks == list(range(500))
    for k, t in rec.calls:
        assert t == 100.0 + k * P  # exactly, not accumulated "now + period"
    assert rep["ticks"] == 500 and rep["overruns"] == 0 and rep["missed"] == 0
    assert rep["jitter_max_ms"] == 0.0  # the fake clock wakes exactly on time
    assert rep["compute_max_ms"] == pytest.approx(max(compute.values()) * 1e3)
    arr = loop.timing_arrays()
    np.testing.assert_array_equal(arr["t_sched"], 100.0 + np.arange(500) * P)
    np.testing.assert_allclose(arr["compute_s"], list(compute.values()), atol=1e-9)
    assert rep["achieved_rate_hz"] == pytest.approx(RATE)


def test_overrun_counted_when_compute_exceeds_the_period() -> None:
    clock = FakeClock()
    # ticks 3 and 7 take 1.5 periods: overrun, next tick runs late (no skip, no burst)
    rec = Recorder(clock, {3: 1.5 * P, 7: 1.5 * P}, default=0.2 * P)
    loop = FixedRateLoop(rec, rate_hz=RATE, clock=clock)
    rep = run(loop, max_ticks=12)
    assert rep["overruns"] == 2
    assert rep["missed"] == 0 and rep["reanchors"] == 0 and rep["late_wakes"] == 0
    assert [k for k, _ in rec.calls] == list(range(12))
    jit = loop.timing_arrays()["jitter_s"]
    np.testing.assert_allclose(jit[4], 0.5 * P, atol=1e-12)  # tick 4 woke half a period late
    np.testing.assert_allclose(jit[8], 0.5 * P, atol=1e-12)
    assert jit[5] == 0.0  # and tick 5 is back on the grid
    assert rep["jitter_max_ms"] == pytest.approx(0.5 * P * 1e3)
    assert rep["compute_max_ms"] == pytest.approx(1.5 * P * 1e3)


def test_stall_of_3_5_periods_reanchors_and_misses_3_ticks() -> None:
    clock = FakeClock()
    rec = Recorder(clock, {5: 3.5 * P})
    loop = FixedRateLoop(rec, rate_hz=RATE, clock=clock)
    rep = run(loop, max_ticks=10)
    ks = [k for k, _ in rec.calls]
    assert ks == [0, 1, 2, 3, 4, 5, 9, 10, 11, 12]  # deadlines 6, 7, 8 skipped, no burst
    for k, t in rec.calls:
        assert t == k * P
    assert rep["missed"] == 3 and rep["reanchors"] == 1 and rep["overruns"] == 1
    assert list(loop.reanchor_events) == [ReanchorEvent(5 * P + 3.5 * P, 6, 9, 3)]
    assert rep["ticks"] + rep["missed"] + rep["paused"] == rep["k_next"] == 13
    # after the stall, tick 9 waits for its own deadline: no late tick at all
    assert loop.timing_arrays()["jitter_s"].max() == 0.0


def test_stall_during_sleep_runs_one_late_tick_then_reanchors() -> None:
    clock = FakeClock()
    rec = Recorder(clock)
    # the machine stalls from 2.5 to 6.0 periods while the loop sleeps towards deadline 3
    clock.call_at(2.5 * P, lambda: clock.advance(3.5 * P))
    loop = FixedRateLoop(rec, rate_hz=RATE, clock=clock)
    rep = run(loop, max_ticks=6)
    # tick 3 runs 3 periods late (once), deadlines 4 and 5 are skipped, 6 runs on time
    assert [k for k, _ in rec.calls] == [0, 1, 2, 3, 6, 7]
    assert rep["late_wakes"] == 1 and rep["overruns"] == 1
    assert rep["missed"] == 2 and rep["reanchors"] == 1
    assert loop.timing_arrays()["jitter_s"][3] == pytest.approx(3 * P)


def test_stall_of_exactly_two_periods_runs_the_current_deadline() -> None:
    clock = FakeClock()
    rec = Recorder(clock, {0: 2.0 * P})
    rep = run(FixedRateLoop(rec, rate_hz=RATE, clock=clock), max_ticks=3)
    assert [k for k, _ in rec.calls] == [0, 2, 3]  # deadline 1 missed, 2 runs on time
    assert rep["missed"] == 1


def test_pause_resume_keeps_the_grid_without_burst() -> None:
    clock = FakeClock()
    rec = Recorder(clock, default=0.1 * P)
    loop = FixedRateLoop(rec, rate_hz=RATE, clock=clock)
    rec.actions[10] = loop.pause  # pause from inside tick 10 (k = 10)
    t_resume = 10 * P + 5.0 + 0.3 * P  # five seconds later, between two deadlines
    clock.call_at(t_resume, loop.resume)
    rep = run(loop, max_ticks=20)
    ks = [k for k, _ in rec.calls]
    n_paused = rep["paused"]
    assert ks[:11] == list(range(11))
    assert n_paused == round(5.0 / P)  # deadlines 11 .. 135 fall inside the pause
    assert ks[11:] == list(range(11 + n_paused, 11 + n_paused + 9))  # consecutive: no burst
    times = [t for _, t in rec.calls]
    assert times[11] > t_resume and times[11] - t_resume < P
    assert np.all(np.diff(times[11:]) == pytest.approx(P))
    assert rep["missed"] == 0 and rep["overruns"] == 0 and rep["reanchors"] == 0
    assert loop.timing_arrays()["jitter_s"].max() == 0.0
    assert rep["achieved_rate_hz"] == pytest.approx(RATE)


def test_pause_while_behind_counts_paused_not_missed() -> None:
    clock = FakeClock()
    rec = Recorder(clock)
    loop = FixedRateLoop(rec, rate_hz=RATE, clock=clock)

    def pause_and_stall() -> None:
        loop.pause()
        clock.advance(10 * P)

    rec.actions[2] = pause_and_stall
    clock.call_at(20 * P, loop.resume)
    rep = run(loop, max_ticks=5)
    assert rep["missed"] == 0 and rep["reanchors"] == 0
    assert rep["ticks"] + rep["paused"] == rep["k_next"]


def test_duration_limit_uses_grid_deadlines() -> None:
    clock = FakeClock()
    rec = Recorder(clock)
    rep = run(FixedRateLoop(rec, rate_hz=RATE, clock=clock), duration_s=0.5)
    assert rep["ticks"] == 13 and rep["stop_reason"] == "duration"  # t = 0, 0.04, ... 0.48


def test_stop_from_inside_tick_and_before_run() -> None:
    clock = FakeClock()
    rec = Recorder(clock)
    loop = FixedRateLoop(rec, rate_hz=RATE, clock=clock)
    rec.actions[4] = loop.stop
    rep = run(loop, max_ticks=100)
    assert rep["ticks"] == 5 and rep["stop_reason"] == "stopped"
    early = FixedRateLoop(Recorder(clock), clock=clock)
    early.stop()
    assert run(early)["ticks"] == 0
    with pytest.raises(RuntimeError):
        run(loop)  # a loop runs once


def test_stop_from_another_thread() -> None:
    clock = FakeClock()
    started = threading.Event()

    def tick(k: int, t: float) -> None:
        if k == 50:
            started.set()

    loop = FixedRateLoop(tick, rate_hz=RATE, clock=clock)

    def stopper() -> None:
        started.wait(5.0)
        loop.stop()

    th = threading.Thread(target=stopper)
    th.start()
    t_wall = time.perf_counter()
    rep = run(loop, max_ticks=10_000_000)
    th.join(1.0)
    assert rep["stop_reason"] == "stopped"
    assert 50 < rep["ticks"] < 10_000_000
    assert time.perf_counter() - t_wall < 5.0


def test_stop_from_another_thread_wakes_a_sleeping_real_loop() -> None:
    loop = FixedRateLoop(lambda k, t: None, rate_hz=0.5)  # a 2 s period: asleep after tick 0
    th = threading.Timer(0.1, loop.stop)
    th.start()
    t_wall = time.perf_counter()
    rep = run(loop, max_ticks=10)
    th.join()
    assert rep["ticks"] == 1 and rep["stop_reason"] == "stopped"
    assert time.perf_counter() - t_wall < 1.5  # woken, not left to sleep the 2 s


def test_external_cancel_still_cancels() -> None:
    async def main() -> None:
        loop = FixedRateLoop(lambda k, t: None, rate_hz=1.0)
        task = asyncio.ensure_future(loop.run())
        await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())


def test_tick_exception_propagates() -> None:
    clock = FakeClock()

    def tick(k: int, t: float) -> None:
        if k == 3:
            raise ZeroDivisionError("boom")

    loop = FixedRateLoop(tick, clock=clock)
    with pytest.raises(ZeroDivisionError):
        run(loop)
    assert loop.timing_report()["ticks"] == 3
    assert loop.stop_reason == "error: ZeroDivisionError"


def test_memory_is_bounded_over_an_hour_of_ticks() -> None:
    clock = FakeClock()
    loop = FixedRateLoop(
        lambda k, t: clock.advance(0.001), clock=clock, ring_size=1024, max_events=8
    )
    sizes = [a.nbytes for a in loop.timing_arrays().values()]
    assert sum(sizes) == 0
    rep = run(loop, max_ticks=90_000)
    assert rep["ticks"] == 90_000
    arr = loop.timing_arrays()
    assert all(a.shape == (1024,) for a in arr.values())
    assert arr["k"][-1] == 89_999 and arr["k"][0] == 90_000 - 1024
    assert rep["compute_p50_ms"] == pytest.approx(1.0, abs=0.006)
    assert rep["compute_p99_ms"] == pytest.approx(1.0, abs=0.006)


def test_report_percentiles_from_the_histogram() -> None:
    clock = FakeClock()
    comp = {i: (0.001 if i < 90 else 0.010) for i in range(100)}  # 90 x 1 ms, 10 x 10 ms
    rep = run(FixedRateLoop(Recorder(clock, comp), clock=clock), max_ticks=100)
    assert rep["compute_p50_ms"] == pytest.approx(1.0, abs=0.006)
    assert rep["compute_p99_ms"] == pytest.approx(10.0, abs=0.006)
    assert rep["compute_max_ms"] == pytest.approx(10.0)
    assert rep["compute_mean_ms"] == pytest.approx(1.9)
    empty = FixedRateLoop(lambda k, t: None, clock=clock).timing_report()
    assert empty["ticks"] == 0 and empty["jitter_p99_ms"] is None
    assert not any(isinstance(v, float) and math.isnan(v) for v in rep.values())


def test_real_clock_short_run_counts_ticks() -> None:
    loop = FixedRateLoop(lambda k, t: None, rate_hz=RATE)  # MonotonicClock
    rep = run(loop, duration_s=0.5)
    # every grid deadline in [t0, t0 + 0.5 s) is either ticked or (on a stalled machine) missed
    assert rep["ticks"] + rep["missed"] == 13
    assert rep["ticks"] >= 1


def test_measure_loop_reports_the_figures() -> None:
    rep = measure_loop(0.2, 25.0, work=lambda: None)
    for key in ("jitter_p50_ms", "jitter_p99_ms", "overruns", "ticks", "achieved_rate_hz"):
        assert key in rep
    assert rep["ticks"] + rep["missed"] == 5


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        FixedRateLoop(lambda k, t: None, rate_hz=0.0)
    with pytest.raises(ValueError):
        FixedRateLoop(lambda k, t: None, rate_hz=float("nan"))
    with pytest.raises(TypeError):
        FixedRateLoop(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        MonotonicClock(final="nap")
    with pytest.raises(ValueError):
        run(FixedRateLoop(lambda k, t: None, clock=FakeClock()), max_ticks=-1)
