"""``hitl-app bench --only session|replay|memory``: the session layer.

The real-time loop with the simulated participant and logging on (jitter, compute,
overruns), replay of a logged session, and resident memory over a long session.
"""

from __future__ import annotations

import time

from hitl_app.bench.timing import Timing, single, summarize, time_calls
from hitl_app.config import load_preset


def _loop_run(cfg, duration_s: float) -> dict:
    import asyncio
    import tempfile

    from hitl_app.session.runtime import LiveSession

    with tempfile.TemporaryDirectory() as tmp:
        session = LiveSession(cfg, source="sim", sessions_dir=tmp, duration_s=duration_s)
        result = asyncio.run(session.run())
    return result.timing | {"adapt": result.adaptation_compute_ms}


def bench_session(*, quick: bool = False) -> list[Timing]:
    """Real-time sessions with the simulated participant and logging on: jitter and compute
    per tick, overruns; adaptation every second (targets: jitter p99 <= 2 ms, no overrun)
    and every tick (stretch: no overrun)."""
    from hitl_app.config import apply_overrides

    duration = 10.0 if quick else 60.0
    out = []
    base = load_preset("paper")
    for label, overrides in (
        ("every second", []),
        ("every tick", [f"controller.adaptation_period_s={base.dt}"]),
    ):
        rep = _loop_run(apply_overrides(base, overrides), duration)
        out.append(
            single(f"loop {duration:g} s, adapting {label}: jitter p50", rep["jitter_p50_ms"])
        )
        ok = rep["jitter_p99_ms"] <= 2.0
        out.append(
            single(
                f"loop {duration:g} s, adapting {label}: jitter p99",
                rep["jitter_p99_ms"],
                target="<= 2 ms",
                met=ok,
            )
        )
        out.append(single(f"loop, adapting {label}: compute p50", rep["compute_p50_ms"]))
        out.append(single(f"loop, adapting {label}: compute p99", rep["compute_p99_ms"]))
        out.append(
            single(
                f"loop, adapting {label}: overruns",
                float(rep["overruns"]),
                unit="ticks",
                target="0",
                met=rep["overruns"] == 0,
            )
        )
    return out


def bench_replay(*, quick: bool = False) -> list[Timing]:
    """Replay of a logged 120 s adaptive session (estimation, identification and design
    re-run); target: at least 200x real time. Baseline: reading the log alone."""
    import tempfile
    from pathlib import Path

    from hitl_app.log.reader import read_session
    from hitl_app.session.logged_run import log_run
    from hitl_app.session.replay import replay_session
    from hitl_app.study.summary import TOPICS as SUMMARY_TOPICS

    cfg = load_preset("paper")
    with tempfile.TemporaryDirectory() as tmp:
        _, path = log_run(cfg, "adaptive", Path(tmp), study="bench")
        n = 2 if quick else 5
        read = time_calls(lambda k: read_session(path).decode(), n, warmup=1)
        topics = time_calls(lambda k: read_session(path, topics=SUMMARY_TOPICS).decode(), n)
        scan = time_calls(lambda k: read_session(path, metadata_only=True), 10 * n, warmup=1)
        rep = time_calls(lambda k: replay_session(path), n, warmup=1)
    t_read = summarize("read a 120 s session log (all channels)", read)
    t_topics = summarize("read a 120 s log's summary channels (study summary)", topics)
    t_scan = summarize("scan a 120 s log's metadata (study folder, console list)", scan)
    t_rep = summarize("replay a 120 s session (faithful)", rep, target_ms=600.0)
    t_rep.target = "p50 <= 600 ms (200x)"
    t_rep.ratio = 120.0 / (t_rep.p50_ms / 1e3)  # here: times real time
    return [t_read, t_topics, t_scan, t_rep]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def bench_memory(*, quick: bool = False) -> list[Timing]:
    """Resident size over a long simulated session (fake clock, logging on): it stays flat.

    The fake clock runs the session as fast as the machine allows; ``on_tick`` holds the loop
    back whenever the log writer has more than 500 messages queued, as real time does (a
    25 Hz session never builds a backlog), so that the figure is the session's memory and not
    a backlog that only the benchmark creates."""
    import asyncio
    import tempfile
    from pathlib import Path

    from hitl_app.session.loop import FakeClock
    from hitl_app.session.runtime import LiveSession

    duration = 600.0 if quick else 3600.0
    cfg = load_preset("paper")
    samples: list[tuple[float, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        clock = FakeClock()
        holder: dict = {}

        def pace(_snapshot) -> None:
            q = holder["session"].writer._queue
            while q.qsize() > 500:
                time.sleep(0.0005)

        session = LiveSession(
            cfg, source="sim", sessions_dir=tmp, duration_s=duration, clock=clock, on_tick=pace
        )
        holder["session"] = session
        for i in range(1, 13):
            clock.call_at(duration * i / 12, lambda: samples.append((session.k, _rss_mb())))
        asyncio.run(session.run())
        size = sum(p.stat().st_size for p in Path(tmp).glob("*.mcap"))
    (k1, m1), (k2, m2) = samples[1], samples[-1]
    growth_kb_per_min = (m2 - m1) * 1024 / ((k2 - k1) / cfg.rate_hz / 60)
    return [
        single(f"RSS after {duration / 60:g} min simulated session", m2, unit="MiB"),
        single(
            "RSS growth after the first minutes",
            growth_kb_per_min,
            unit="KiB/min",
            target="flat (< 100 KiB/min)",
            met=growth_kb_per_min < 100,
        ),
        single("log on disk", size / 2**20, unit="MiB"),
    ]
