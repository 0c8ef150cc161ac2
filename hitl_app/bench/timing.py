"""The bench's measurements: timing one operation and summarizing its samples.

Each benchmark times one operation over many repeats with ``time.perf_counter`` and reports
the median and the 99th percentile; baselines run in the same process, interleaved in the same
run, so the ratio between them is meaningful on a shared, noisy machine.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np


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


def summarize(name, samples, *, target_ms=None, target_p99_ms=None, baseline=None) -> Timing:
    """p50 and p99 of ``samples`` (ms) as a :class:`Timing`, checked against the targets
    given, with the speed-up over ``baseline`` (its p50 over this p50)."""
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


def single(name: str, value: float, *, unit: str = "ms", target: str = "", met=None) -> Timing:
    """A figure measured once (a whole run): reported in the p50 column."""
    return Timing(name, value, value, 1, target=target, met=met, unit=unit)


def format_report(results: dict[str, list[Timing]]) -> str:
    """The console table: one row per Timing, grouped."""
    lines = [
        f"{'operation':<44} {'p50 ms':>10} {'p99 ms':>10} {'speedup':>8}  {'target':<22}",
    ]
    for group, timings in results.items():
        lines.append(f"-- {group}")
        lines += [t.row() for t in timings]
    return "\n".join(lines)


def as_json(results: dict[str, list[Timing]]) -> dict:
    """``{group: [Timing as a dict, ...]}`` for ``--json``."""
    return {g: [asdict(t) for t in ts] for g, ts in results.items()}
