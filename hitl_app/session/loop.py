"""Fixed-rate asyncio loop with absolute deadlines and bounded timing statistics.

The loop calls a synchronous callback ``tick(k, t_sched)`` on the grid of absolute deadlines

.. math:: t_k = t_0 + k\\,T, \\qquad T = 1 / f,

where :math:`t_0` is the clock time at which :meth:`FixedRateLoop.run` starts and ``k`` is the
*grid index* of the deadline. The next deadline is always the previous one plus one period
(computed as ``t0 + k * period``, so it never drifts), never ``now + period``.

Rules, in the order the loop applies them before each deadline :math:`t_k`:

1. **Re-anchoring.** If the clock already reads ``now >= t_k + T`` (the loop is at least one
   whole period behind, e.g. a tick's compute or another coroutine stalled for longer than a
   period), every deadline before ``now`` is skipped and counted in ``missed``; the next tick
   is the first grid deadline at or after ``now`` (``k = ceil((now - t0) / T)``) and a
   :class:`ReanchorEvent` is recorded. The grid keeps its phase, so ``t_sched`` is always
   exactly ``t0 + k * T`` and a gap in ``k`` shows which ticks were skipped. Example: tick 0
   stalls for 3.5 periods; deadlines 1, 2, 3 are missed (3), the next tick is ``k = 4``.
2. **Late but less than a period.** If ``t_k <= now < t_k + T`` the tick runs at once, late
   (its jitter shows it); nothing is skipped and there is no burst of more than one tick.
3. Otherwise the loop sleeps until :math:`t_k` with the injected :class:`Clock`.

A tick is an **overrun** when its compute ends after its next deadline
(``t_end > t_k + T``, i.e. jitter + compute > T); this includes a wake-up more than one
period late (a **late wake**, also counted in ``late_wakes``), which can happen when the
sleep itself was stalled. A **missed** deadline is one that got no tick (rule 1). These are
the terms of :mod:`hitl_app.sim.metrics`, which counts overruns from a session's log.

**Pause.** While paused the loop does *not* call ``tick``; it keeps sleeping from grid
deadline to grid deadline (so stop and resume are honoured within one period) and counts
those deadlines in ``paused``. The grid advances with the clock, so a pause accumulates no
deadline debt: after :meth:`~FixedRateLoop.resume` the next tick is the next grid deadline,
with no burst, and the jump in ``k`` equals the number of paused deadlines. The caller
decides what a pause means for the plant (usually: nothing steps, nothing is logged).

**Timing storage** is bounded and preallocated, so memory stays flat for any session length:

- running aggregates (counts, sums, exact minimum and maximum);
- a fixed-bin histogram of jitter and one of compute time (10 µs bins, jitter from -5 ms,
  both spanning 200 ms, plus an under- and an overflow bin) from which the session-wide
  percentiles in :meth:`~FixedRateLoop.timing_report` are read (nearest rank, reported as
  the bin centre clipped to the exact min/max; error <= 5 µs inside the range, the exact
  maximum beyond it);
- a ring buffer of the last ``ring_size`` ticks (grid index, scheduled time, wake time,
  jitter, compute time) for plots and exact recent figures (:meth:`timing_arrays`).

Every count obeys ``ticks + missed + paused == k_next`` (grid deadlines consumed).
"""

from __future__ import annotations

import asyncio
import heapq
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Clock",
    "FakeClock",
    "FixedRateLoop",
    "MonotonicClock",
    "ReanchorEvent",
    "TickFn",
    "measure_loop",
]

TickFn = Callable[[int, float], None]
"""``tick(k, t_sched) -> None``: grid index and scheduled time (s) of the tick."""

#: The loop lets the event loop run at least this often, whatever the rate (s).
YIELD_EVERY_S = 0.05


# --------------------------------------------------------------------------- clocks
@runtime_checkable
class Clock(Protocol):
    """Time source of the loop: seconds on a monotonic axis, and a way to wait for a time."""

    def now(self) -> float:
        """Current time, s."""
        ...

    async def sleep_until(self, t: float) -> None:
        """Return as soon as possible at or after time ``t`` (s); immediately if it is past."""
        ...


class MonotonicClock:
    """Real clock: :func:`time.perf_counter`; coarse asyncio sleep, then a fine final wait.

    ``asyncio.sleep`` on Linux wakes up to about 1 ms late (epoll's millisecond timeout is
    rounded up) plus scheduler latency. So the clock sleeps with ``asyncio.sleep`` until
    ``margin_s`` before the deadline and waits out the rest with the ``final`` method:

    - ``"sleep"`` (default): a blocking :func:`time.sleep` (``clock_nanosleep``, a high
      resolution timer; Linux wakes it within its 50 us timer slack). No CPU is burnt and,
      being a sleeper, the thread is woken promptly even when other processes load every
      core. It blocks the event loop for at most ``margin_s`` (about 1.4 ms a tick at the
      default), which only delays other coroutines; threads (viser, the log writer) run on.
    - ``"spin"``: a busy wait on ``perf_counter``; the best p50 on an idle machine, but under
      load the scheduler preempts the spinning thread for a whole slice (about 4 ms seen).
    - ``"yield"``: a spin that yields to the event loop every turn (``asyncio.sleep(0)``).

    Measured on a 2-core Linux VM: see :func:`measure_loop` and the session's report.

    Parameters
    ----------
    margin_s : float, optional
        Length of the final fine wait, s (default 2 ms). 0 uses asyncio alone (jitter then
        about 0.6 ms median, 1.5 ms p99).
    final : {"sleep", "spin", "yield"}, optional
        How the final ``margin_s`` is waited out.
    """

    _FINALS = ("sleep", "spin", "yield")

    def __init__(self, *, margin_s: float = 0.002, final: str = "sleep") -> None:
        if not (math.isfinite(margin_s) and margin_s >= 0.0):
            raise ValueError(f"margin_s must be a finite number >= 0, got {margin_s!r}")
        if final not in self._FINALS:
            raise ValueError(f"final must be one of {self._FINALS}, got {final!r}")
        self.margin_s = float(margin_s)
        self.final = final

    def now(self) -> float:
        """``time.perf_counter()``, s."""
        return time.perf_counter()

    async def sleep_until(self, t: float) -> None:
        """Sleep with asyncio until ``t - margin_s``, then wait out the rest finely."""
        pc = time.perf_counter
        remaining = t - pc()
        if remaining > self.margin_s:
            await asyncio.sleep(remaining - self.margin_s)
        if self.final == "sleep":
            remaining = t - pc()
            if remaining > 0.0:
                time.sleep(remaining)
            while pc() < t:  # time.sleep never returns early; this only guards rounding
                pass
        elif self.final == "spin":
            while pc() < t:
                pass
        else:
            while pc() < t:
                await asyncio.sleep(0)

    def __repr__(self) -> str:
        return f"MonotonicClock(margin_s={self.margin_s}, final={self.final!r})"


class FakeClock:
    """Virtual clock for tests: ``sleep_until`` jumps to the target time at once.

    Time only moves when the loop sleeps or when a test calls :meth:`advance` (for example
    from inside a tick callback to simulate a long compute or a stall). Callbacks registered
    with :meth:`call_at` run when virtual time passes their time, in time order, with the
    clock set to their time; they may call :meth:`advance` themselves (a stall during a
    sleep) or pause/resume/stop a loop. ``sleep_until`` yields to the event loop once, so
    other tasks and ``call_soon_threadsafe`` callbacks still run.

    Parameters
    ----------
    t0 : float, optional
        Initial time, s.
    """

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)
        self._timers: list[tuple[float, int, Callable[[], object]]] = []
        self._seq = 0
        self.sleeps = 0
        """Number of ``sleep_until`` calls so far."""

    def now(self) -> float:
        """Current virtual time, s."""
        return self._t

    def advance(self, dt: float) -> None:
        """Move virtual time forward by ``dt >= 0`` s, running due :meth:`call_at` callbacks."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt!r}")
        self._run_until(self._t + dt)

    def call_at(self, t: float, fn: Callable[[], object]) -> None:
        """Run ``fn()`` when virtual time reaches ``t`` (during a sleep or an advance)."""
        heapq.heappush(self._timers, (float(t), self._seq, fn))
        self._seq += 1

    async def sleep_until(self, t: float) -> None:
        """Jump to ``max(now, t)`` (running due callbacks), then yield once to the loop."""
        self.sleeps += 1
        self._run_until(t)
        await asyncio.sleep(0)

    def _run_until(self, t: float) -> None:
        while self._timers and self._timers[0][0] <= t:
            when, _, fn = heapq.heappop(self._timers)
            self._t = max(self._t, when)
            fn()
        self._t = max(self._t, t)


# --------------------------------------------------------------------------- statistics
class ReanchorEvent(NamedTuple):
    """The loop fell at least one period behind and skipped deadlines.

    Attributes
    ----------
    t : float
        Clock time at which the loop noticed, s.
    k_first_missed : int
        Grid index of the first skipped deadline.
    k_next : int
        Grid index of the next tick (``k_next - k_first_missed`` deadlines were skipped).
    missed : int
        Number of deadlines skipped and counted as missed.
    """

    t: float
    k_first_missed: int
    k_next: int
    missed: int


class _Histogram:
    """Fixed linear bins over ``[lo, lo + bins*width)`` plus under/overflow; exact min/max/sum."""

    __slots__ = ("lo", "width", "inv_width", "bins", "counts", "n", "total", "vmin", "vmax")

    def __init__(self, lo: float, width: float, bins: int) -> None:
        self.lo = lo
        self.width = width
        self.inv_width = 1.0 / width
        self.bins = bins
        self.counts = np.zeros(bins + 2, dtype=np.int64)  # [under, bins..., over]
        self.n = 0
        self.total = 0.0
        self.vmin = math.inf
        self.vmax = -math.inf

    def add(self, v: float) -> None:
        x = (v - self.lo) * self.inv_width
        if x < 0.0:
            i = 0
        elif x >= self.bins:
            i = self.bins + 1
        else:
            i = int(x) + 1
        self.counts[i] += 1
        self.n += 1
        self.total += v
        if v < self.vmin:
            self.vmin = v
        if v > self.vmax:
            self.vmax = v

    def percentile(self, q: float) -> float | None:
        """Nearest-rank percentile ``q`` in [0, 100]; None when empty."""
        if self.n == 0:
            return None
        rank = max(math.ceil(q / 100.0 * self.n), 1)
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        if i == 0:
            return self.vmin
        if i == self.bins + 1:
            return self.vmax
        centre = self.lo + (i - 0.5) * self.width
        return min(max(centre, self.vmin), self.vmax)

    def mean(self) -> float | None:
        return self.total / self.n if self.n else None


def _ms(v: float | None) -> float | None:
    return None if v is None else v * 1e3


class TickStats:
    """The loop's timing record, bounded and preallocated (the module's *Timing storage*).

    What :class:`FixedRateLoop` measures, apart from how it schedules: the counts (ticks,
    overruns, late wakes, missed and paused deadlines, re-anchors), the jitter and compute
    histograms with their exact minimum, maximum and sum, the ring of the last
    ``ring_size`` ticks and the last ``max_events`` :class:`ReanchorEvent`. The loop
    reports each tick to :meth:`record` and each deadline without a tick to :meth:`skip`;
    :meth:`report` and :meth:`arrays` read it back.
    """

    def __init__(self, period: float, *, ring_size: int, max_events: int) -> None:
        self.period = period
        cap = self.cap = ring_size
        self._ring_k = np.zeros(cap, dtype=np.int64)
        self._ring_sched = np.zeros(cap, dtype=np.float64)
        self._ring_wake = np.zeros(cap, dtype=np.float64)
        self._ring_jitter = np.zeros(cap, dtype=np.float64)
        self._ring_compute = np.zeros(cap, dtype=np.float64)
        self.jitter = _Histogram(-0.005, 1e-5, 20_000)
        self.compute = _Histogram(0.0, 1e-5, 20_000)
        self.events: deque[ReanchorEvent] = deque(maxlen=max_events)
        self.ticks = 0
        self.overruns = 0
        self.late_wakes = 0
        self.missed = 0
        self.reanchors = 0
        self.paused = 0
        self.first_wake: float | None = None
        self.last_wake: float | None = None

    def record(self, k: int, d: float, wake: float, compute: float, end: float) -> None:
        """One tick of grid index ``k`` and deadline ``d``: woken at ``wake``, its compute
        ``compute`` long, ended at ``end`` (s)."""
        jitter = wake - d
        i = self.ticks % self.cap
        self._ring_k[i] = k
        self._ring_sched[i] = d
        self._ring_wake[i] = wake
        self._ring_jitter[i] = jitter
        self._ring_compute[i] = compute
        self.jitter.add(jitter)
        self.compute.add(compute)
        if jitter > self.period:
            self.late_wakes += 1
        if end > d + self.period:
            self.overruns += 1
        if self.first_wake is None:
            self.first_wake = wake
        self.last_wake = wake
        self.ticks += 1

    def skip(self, now: float, k: int, k_new: int, *, paused: bool) -> None:
        """Deadlines ``k .. k_new - 1`` got no tick: paused, or missed (a re-anchor at
        ``now``)."""
        skipped = k_new - k
        if paused:
            self.paused += skipped
        else:
            self.missed += skipped
            self.reanchors += 1
            self.events.append(ReanchorEvent(now, k, k_new, skipped))

    def report(
        self,
        *,
        rate_hz: float,
        t0: float | None,
        t_last: float | None,
        k_next: int,
        stop_reason: str | None,
    ) -> dict[str, float | int | str | None]:
        """The figures of :meth:`FixedRateLoop.timing_report` (``t0``: grid deadline 0,
        ``t_last``: the run's end or now, s; None before the run)."""
        achieved: float | None = None
        elapsed = None if t0 is None or t_last is None else t_last - t0
        if self.last_wake is not None and t0 is not None:
            active = self.last_wake - t0 + self.period - self.paused * self.period
            if active > 0:
                achieved = self.ticks / active
        j, c = self.jitter, self.compute
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "late_wakes": self.late_wakes,
            "missed": self.missed,
            "reanchors": self.reanchors,
            "paused": self.paused,
            "k_next": k_next,
            "rate_hz": rate_hz,
            "achieved_rate_hz": achieved,
            "elapsed_s": elapsed,
            "jitter_p50_ms": _ms(j.percentile(50)),
            "jitter_p99_ms": _ms(j.percentile(99)),
            "jitter_max_ms": _ms(j.vmax if j.n else None),
            "jitter_mean_ms": _ms(j.mean()),
            "compute_p50_ms": _ms(c.percentile(50)),
            "compute_p99_ms": _ms(c.percentile(99)),
            "compute_max_ms": _ms(c.vmax if c.n else None),
            "compute_mean_ms": _ms(c.mean()),
            "stop_reason": stop_reason,
            "percentile_method": "session histogram, 10 us bins, nearest rank",
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the ring, oldest first (see :meth:`FixedRateLoop.timing_arrays`)."""
        n = min(self.ticks, self.cap)
        idx = np.arange(self.ticks - n, self.ticks) % self.cap
        return {
            "k": self._ring_k[idx],
            "t_sched": self._ring_sched[idx],
            "t_wake": self._ring_wake[idx],
            "jitter_s": self._ring_jitter[idx],
            "compute_s": self._ring_compute[idx],
        }


# --------------------------------------------------------------------------- the loop
class FixedRateLoop:
    """Call ``tick(k, t_sched)`` at a fixed rate on absolute deadlines; keep timing stats.

    See the module docstring for the deadline, re-anchoring, overrun and pause rules.

    Parameters
    ----------
    tick : callable ``(k: int, t_sched: float) -> None``
        Synchronous and quick (a few ms at most): steps the plant and the controller, reads
        the input snapshot, queues log records. It may call :meth:`stop` or :meth:`pause`.
        An exception raised by it stops the loop and propagates out of :meth:`run`.
        During the call, :attr:`wake_time` and :attr:`jitter_s` describe the current tick
        and :attr:`last_compute_s` the previous one.
    rate_hz : float, optional
        Tick rate, Hz (default 25).
    clock : Clock, optional
        Time source; default a new :class:`MonotonicClock`.
    ring_size : int, optional
        Number of most recent ticks kept in the ring buffer (default 4096, 164 s at 25 Hz).
    max_events : int, optional
        Number of most recent :class:`ReanchorEvent` kept (the count is always exact).

    Notes
    -----
    A loop object runs once. :meth:`stop`, :meth:`pause` and :meth:`resume` may be called
    from any thread or task; from a foreign thread they are handed to the running event loop
    with ``call_soon_threadsafe``. A stop wakes a sleeping loop at once; a tick in progress
    finishes first and no further tick starts.
    """

    def __init__(
        self,
        tick: TickFn,
        *,
        rate_hz: float = 25.0,
        clock: Clock | None = None,
        ring_size: int = 4096,
        max_events: int = 256,
    ) -> None:
        if not callable(tick):
            raise TypeError(f"tick must be callable, got {type(tick).__name__}")
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
        if not (isinstance(ring_size, int) and ring_size >= 1):
            raise ValueError(f"ring_size must be an int >= 1, got {ring_size!r}")
        self._tick = tick
        self._rate = float(rate_hz)
        self._period = 1.0 / self._rate
        self._clock: Clock = clock if clock is not None else MonotonicClock()

        self.stats = TickStats(self._period, ring_size=ring_size, max_events=max_events)
        """The timing record (counts, histograms, the ring of recent ticks)."""
        self.reanchor_events: deque[ReanchorEvent] = self.stats.events
        """The most recent re-anchor events (bounded)."""
        self._k_next = 0
        self._t0: float | None = None
        self._t_end: float | None = None
        self.wake_time = math.nan
        """Wake-up time of the current (or last) tick, s."""
        self.jitter_s = math.nan
        """Jitter ``wake_time - t_sched`` of the current (or last) tick, s."""
        self.last_compute_s = math.nan
        """Compute time of the last finished tick, s."""
        self.stop_reason: str | None = None

        self._paused = False
        self._stop_requested = False
        self._stop_cancel = False
        self._sleeping = False
        self._started = False
        self._running = False
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._thread_id: int | None = None
        self._task: asyncio.Task[object] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def rate_hz(self) -> float:
        """Nominal rate, Hz."""
        return self._rate

    @property
    def period(self) -> float:
        """Nominal period ``1 / rate_hz``, s."""
        return self._period

    @property
    def clock(self) -> Clock:
        """The clock in use."""
        return self._clock

    @property
    def t0(self) -> float | None:
        """Time of grid deadline 0 (None before :meth:`run`), s."""
        return self._t0

    @property
    def ticks(self) -> int:
        """Number of tick calls so far."""
        return self.stats.ticks

    @property
    def paused(self) -> bool:
        """Whether ticks are currently suspended."""
        return self._paused

    @property
    def running(self) -> bool:
        """Whether :meth:`run` is executing."""
        return self._running

    # ------------------------------------------------------------------ control
    def _dispatch(self, fn: Callable[[], None]) -> None:
        aloop = self._aloop
        if aloop is not None and self._running and threading.get_ident() != self._thread_id:
            try:
                aloop.call_soon_threadsafe(fn)
                return
            except RuntimeError:  # event loop already closed: the run is over anyway
                pass
        fn()

    def _apply_stop(self) -> None:
        self._stop_requested = True
        if self._sleeping and self._task is not None and not self._stop_cancel:
            self._stop_cancel = True
            self._task.cancel()

    def _apply_pause(self) -> None:
        self._paused = True

    def _apply_resume(self) -> None:
        self._paused = False

    def stop(self) -> None:
        """Ask the loop to end; safe from any thread or task, and before :meth:`run`."""
        self._dispatch(self._apply_stop)

    def pause(self) -> None:
        """Suspend tick calls from the next deadline on; safe from any thread or task."""
        self._dispatch(self._apply_pause)

    def resume(self) -> None:
        """Resume tick calls at the next grid deadline (no burst); safe from any thread."""
        self._dispatch(self._apply_resume)

    # ------------------------------------------------------------------ the loop
    async def run(
        self, *, max_ticks: int | None = None, duration_s: float | None = None
    ) -> dict[str, float | int | str | None]:
        """Run until :meth:`stop`, ``max_ticks`` tick calls, or ``duration_s`` of grid time.

        Parameters
        ----------
        max_ticks : int, optional
            Stop after this many tick calls (paused and missed deadlines do not count).
        duration_s : float, optional
            Stop before the first deadline with ``t_sched >= t0 + duration_s``: only grid
            deadlines ``k < ceil(duration_s * rate_hz)`` are used (paused time counts).

        Returns
        -------
        dict
            :meth:`timing_report` at the end.
        """
        if self._started:
            raise RuntimeError("a FixedRateLoop runs once; create a new one")
        if max_ticks is not None and not (isinstance(max_ticks, int) and max_ticks >= 0):
            raise ValueError(f"max_ticks must be an int >= 0, got {max_ticks!r}")
        k_end: int | None = None
        if duration_s is not None:
            if not (math.isfinite(duration_s) and duration_s >= 0):
                raise ValueError(f"duration_s must be a finite number >= 0, got {duration_s!r}")
            k_end = math.ceil(duration_s * self._rate - 1e-9)
        self._started = True
        self._aloop = asyncio.get_running_loop()
        self._thread_id = threading.get_ident()
        self._task = asyncio.current_task()
        self._running = True
        try:
            await self._run(max_ticks, k_end)
        except BaseException as err:
            if self.stop_reason is None:
                self.stop_reason = f"error: {type(err).__name__}"
            raise
        finally:
            self._running = False
            self._sleeping = False
            self._t_end = self._clock.now()
        return self.timing_report()

    async def _run(self, max_ticks: int | None, k_end: int | None) -> None:
        clock = self._clock
        now_fn = clock.now
        period = self._period
        tick = self._tick
        stats = self.stats
        t0 = now_fn()
        self._t0 = t0
        k = 0
        if max_ticks == 0:
            self.stop_reason = "max_ticks"
            return
        yielded = t0
        while True:
            if now_fn() - yielded > YIELD_EVERY_S:
                # a rate the loop cannot keep (or a final wait that never sleeps on the event
                # loop) must not starve it: signal handlers and stop() run there
                await asyncio.sleep(0)
                yielded = now_fn()
            self._k_next = k
            if self._stop_requested:
                self.stop_reason = "stopped"
                return
            if k_end is not None and k >= k_end:
                self.stop_reason = "duration"
                return
            d = t0 + k * period
            now = now_fn()
            if now - d >= period:
                # At least one whole period behind: skip to the first grid deadline >= now.
                k_new = max(math.ceil((now - t0) / period), k + 1)
                if k_end is not None:
                    k_new = min(k_new, k_end)
                stats.skip(now, k, k_new, paused=self._paused)
                k = k_new
                continue
            if now < d:
                self._sleeping = True
                try:
                    await clock.sleep_until(d)
                except asyncio.CancelledError:
                    if not self._stop_cancel:
                        raise
                    self._stop_cancel = False
                    task = self._task
                    if task is not None and task.uncancel() > 0:
                        raise  # also cancelled by someone else
                    self.stop_reason = "stopped"
                    return
                finally:
                    self._sleeping = False
                if self._stop_requested:
                    self.stop_reason = "stopped"
                    return
            if self._paused:
                stats.paused += 1
                k += 1
                continue

            wake = now_fn()
            jitter = wake - d
            self.wake_time = wake
            self.jitter_s = jitter
            tick(k, d)
            end = now_fn()
            compute = end - wake
            self.last_compute_s = compute
            stats.record(k, d, wake, compute, end)
            k += 1
            if max_ticks is not None and stats.ticks >= max_ticks:
                self._k_next = k
                self.stop_reason = "max_ticks"
                return

    # ------------------------------------------------------------------ reports
    def timing_report(self) -> dict[str, float | int | str | None]:
        """Session timing summary (JSON-safe: undefined figures are None, never NaN).

        Returns
        -------
        dict
            ``ticks``, ``overruns``, ``late_wakes``, ``missed``, ``reanchors``, ``paused``
            (counts; ``ticks + missed + paused == k_next``), ``k_next``, ``rate_hz``
            (nominal), ``achieved_rate_hz`` (ticks per second of unpaused time,
            ``ticks / (t_wake_last - t0 + T - paused * T)``), ``elapsed_s``,
            ``jitter_{p50,p99,max,mean}_ms``, ``compute_{p50,p99,max,mean}_ms``,
            ``stop_reason`` and ``percentile_method``.
        """
        t_last = None
        if self._t0 is not None:
            t_last = self._t_end if self._t_end is not None else self._clock.now()
        return self.stats.report(
            rate_hz=self._rate,
            t0=self._t0,
            t_last=t_last,
            k_next=self._k_next,
            stop_reason=self.stop_reason,
        )

    def timing_arrays(self) -> dict[str, np.ndarray]:
        """Copies of the ring buffer, oldest first: the last ``min(ticks, ring_size)`` ticks.

        Returns
        -------
        dict of numpy.ndarray, each of shape (n,)
            ``k`` (int64 grid index), ``t_sched``, ``t_wake`` (s), ``jitter_s``, ``compute_s``.
        """
        return self.stats.arrays()


# --------------------------------------------------------------------------- benchmark
def measure_loop(
    duration_s: float,
    rate_hz: float = 25.0,
    work: Callable[[], object] | None = None,
    *,
    clock: Clock | None = None,
) -> dict[str, float | int | str | None]:
    """Run a :class:`FixedRateLoop` for ``duration_s`` on the real clock and report timing.

    Blocking: it runs its own event loop (``asyncio.run``), so call it from synchronous code.

    Parameters
    ----------
    duration_s : float
        Length of the run, s.
    rate_hz : float, optional
        Tick rate, Hz.
    work : callable ``() -> object``, optional
        Called once per tick to stand in for the plant/controller step.
    clock : Clock, optional
        Default a new :class:`MonotonicClock`.

    Returns
    -------
    dict
        :meth:`FixedRateLoop.timing_report` plus ``duration_s``, ``clock`` and exact
        ring-buffer figures ``jitter_p99_exact_ms`` and ``jitter_min_ms``.
    """
    w = work if work is not None else (lambda: None)

    def tick(k: int, t_sched: float) -> None:
        w()

    ring = max(int(math.ceil(duration_s * rate_hz)) + 1, 1)
    loop = FixedRateLoop(tick, rate_hz=rate_hz, clock=clock, ring_size=min(ring, 1 << 20))
    report = asyncio.run(loop.run(duration_s=duration_s))
    jit = loop.timing_arrays()["jitter_s"]
    report["duration_s"] = float(duration_s)
    report["clock"] = repr(loop.clock)
    report["jitter_p99_exact_ms"] = float(np.percentile(jit, 99) * 1e3) if jit.size else None
    report["jitter_min_ms"] = float(jit.min() * 1e3) if jit.size else None
    return report
