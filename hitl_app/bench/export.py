"""``export``: a 120 s live session log to Parquet and CSV, beside reading it."""

from __future__ import annotations

import time

import numpy as np

from hitl_app.bench.timing import Timing, summarize
from hitl_app.config import load_preset


def bench_export(*, quick: bool = False) -> list[Timing]:
    """Export of a 120 s live session log (every channel, 27,000 messages, as the loop writes
    it; FakeClock) to Parquet and to CSV, beside reading it into dicts with
    ``read_session``; target: Parquet p50 <= 1 s. Each repeat writes into a fresh folder."""
    import asyncio
    import tempfile
    from pathlib import Path

    from hitl_app.log.export import export_sessions
    from hitl_app.log.reader import read_session
    from hitl_app.session.loop import FakeClock
    from hitl_app.session.runtime import LiveSession

    with tempfile.TemporaryDirectory() as tmp:
        live = LiveSession(
            load_preset("paper"),
            source="sim",
            sessions_dir=Path(tmp) / "logs",
            duration_s=120.0,
            clock=FakeClock(),
        )
        path = asyncio.run(live.run()).path
        n = 3 if quick else 7
        out = Path(tmp) / "out"
        jobs = {
            "read": lambda k: read_session(path).decode(),
            "parquet": lambda k: export_sessions(path, fmt="parquet", out=out / f"p{k}"),
            "csv": lambda k: export_sessions(path, fmt="csv", out=out / f"c{k}"),
        }
        wall: dict[str, list[float]] = {name: [] for name in jobs}
        cpu: dict[str, list[float]] = {name: [] for name in jobs}
        for k in range(-1, n):  # interleaved, side by side; k = -1 warms up
            for name, job in jobs.items():
                w0, c0 = time.perf_counter(), time.process_time()
                job(k)
                if k >= 0:
                    wall[name].append((time.perf_counter() - w0) * 1e3)
                    cpu[name].append((time.process_time() - c0) * 1e3)
    t_read = summarize("read a 120 s live log into dicts (read_session)", np.array(wall["read"]))
    t_pq = summarize(
        "export a 120 s live log to Parquet",
        np.array(wall["parquet"]),
        target_ms=1000.0,
        baseline=t_read,
    )
    t_csv = summarize("export a 120 s live log to CSV", np.array(wall["csv"]), baseline=t_read)
    # CPU time of the process: what the wall time is on an idle core (a loaded machine
    # stretches the wall time, not this)
    c_read = summarize("  CPU: read_session", np.array(cpu["read"]))
    c_pq = summarize("  CPU: export to Parquet", np.array(cpu["parquet"]), baseline=c_read)
    c_csv = summarize("  CPU: export to CSV", np.array(cpu["csv"]), baseline=c_read)
    return [t_read, t_pq, t_csv, c_read, c_pq, c_csv]
