"""Simulated runs logged as a live session is: :func:`log_run` one mode; :func:`simulate_modes`
``hitl-app simulate``, the paper's study, adaptive against fixed against oracle.

Each mode runs the same scenario and seed with the simulated participant, faster than real
time, and is logged exactly like a live session (one MCAP per mode, the same channels), so
replay, the study summary and Foxglove read them alike. The output folder holds
``summary.json``, the paper's figures and the logs; it is made fresh, never overwritten.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from hitl_app.config import CONTROLLER_MODES, SessionConfig
from hitl_app.log.paths import SessionIds, free_path
from hitl_app.log.writer import SessionLogWriter
from hitl_app.session.recorder import SessionRecorder
from hitl_app.sim.run import TickRecord, run_headless, summarize
from hitl_app.sim.track import build_track


class Progress:
    """A one-line progress bar on stderr, only when it is a terminal."""

    def __init__(self, total: int, label: str, *, stream=None) -> None:
        self.total, self.label = total, label
        self.stream = stream or sys.stderr
        self.enabled = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = -1

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        pct = int(100 * done / max(self.total, 1))
        if pct != self._last:
            self._last = pct
            bar = "#" * (pct // 4)
            self.stream.write(f"\r{self.label:<10} [{bar:<25}] {pct:3d}%")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def log_run(
    config: SessionConfig,
    mode: str,
    sessions_dir: Path,
    *,
    study: str,
    participant: str = "sim",
    session: str | int = 1,
    condition: str | None = None,
    extra_metadata: dict | None = None,
    progress: Progress | None = None,
):
    """Run one mode headless and log it like a live session; returns (Run, log path)."""
    cfg = config.model_copy(
        update={"controller": config.controller.model_copy(update={"mode": mode})}
    )
    track = build_track(cfg.scenario, cfg.seed)
    meta = {"participant_kind": "simulated", "headless": "true"} | (extra_metadata or {})
    writer = SessionLogWriter.create(
        sessions_dir,
        SessionIds(study, participant, session, condition or mode),
        config=cfg,
        seed=cfg.seed,
        extra_metadata={k: str(v) for k, v in meta.items()},
        fsync=False,
    )
    recorder = SessionRecorder(writer, track)
    ticks = int(round(cfg.scenario.duration_s / cfg.dt))

    def on_tick(rec: TickRecord) -> None:
        a = rec.control.adaptation
        if a is not None:
            recorder.adaptation(rec.t, a)
        recorder.tick(
            rec.k,
            rec.t,
            rec.s,
            rec.x,
            rec.w,
            rec.u_h,
            rec.control,
            device="simulated",
            raw=rec.u_h,
            flags=("clamped",) if rec.end_stop else (),
            truth=(rec.K_h_true, rec.q_h_true),
            end_stop=rec.end_stop,
        )
        if progress is not None and rec.k % 50 == 0:
            progress.update(rec.k)

    recorder.event(0.0, f"start: headless {mode}, {cfg.scenario.duration_s:g} s")
    reason = "completed"
    try:
        run = run_headless(cfg, track=track, on_tick=on_tick)
    except BaseException as err:
        reason = f"error: {type(err).__name__}: {err}"
        raise
    finally:
        writer.close(reason=reason, ticks=ticks if reason == "completed" else None)
    if progress is not None:
        progress.update(ticks)
    return run, writer.path


def simulate_modes(
    config: SessionConfig,
    out_dir: Path | None = None,
    *,
    modes: tuple[str, ...] = CONTROLLER_MODES,
    sessions_root: Path = Path("sessions"),
    figures: bool = True,
) -> tuple[Path, dict]:
    """Run every mode, write logs, ``summary.json`` and figures; returns (folder, summary)."""
    name = f"simulate-{config.scenario.name}-seed{config.seed}"
    if out_dir is None:
        out_dir = free_path(Path(sessions_root), name, "")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if (out_dir / "summary.json").exists():
        out_dir = free_path(out_dir, name, "")
        out_dir.mkdir(parents=True)
    summary = {"scenario": config.scenario.name, "seed": config.seed, "modes": {}}
    runs = {}
    for mode in modes:
        progress = Progress(int(round(config.scenario.duration_s / config.dt)), mode)
        t0 = time.perf_counter()
        run, path = log_run(
            config, mode, out_dir, study=name, session=config.seed, progress=progress
        )
        wall = time.perf_counter() - t0
        progress.close()
        runs[mode] = run
        s = summarize(run)
        s["wall_s"] = wall
        s["log"] = str(path)
        summary["modes"][mode] = s
    m = summary["modes"]
    if {"adaptive", "fixed", "oracle"} <= set(m) and m["fixed"]["rmse_after"] is not None:
        gain_o = m["fixed"]["rmse_after"] - m["oracle"]["rmse_after"]
        gain_a = m["fixed"]["rmse_after"] - m["adaptive"]["rmse_after"]
        summary["adaptive_share_of_oracle_improvement"] = gain_a / gain_o if gain_o > 0 else None
        summary["rmse_after_ratio_fixed_over_adaptive"] = (
            m["fixed"]["rmse_after"] / m["adaptive"]["rmse_after"]
        )
    if figures:
        from hitl_app.report import write_paper_figures

        summary["figures"] = [str(p) for p in write_paper_figures(runs, out_dir)]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    return out_dir, summary
