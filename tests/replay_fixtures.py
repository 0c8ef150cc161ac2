"""A short session log with events for the replay view's tests: the simulated participant on
a narrow road with a slow automation, so that the vehicle leaves the road (the live session's
:class:`~hitl_app.session.runtime.SessionWatch` logs each time, as in a live session)."""

from __future__ import annotations

from pathlib import Path

from hitl_app.config import apply_overrides, load_preset
from hitl_app.log.paths import SessionIds
from hitl_app.log.writer import SessionLogWriter
from hitl_app.session.recorder import SessionRecorder
from hitl_app.session.runtime import SessionWatch
from hitl_app.sim.run import run_headless
from hitl_app.sim.track import build_track

OVERRIDES = [
    "scenario.duration_s=12",
    "scenario.road_width_m=1.0",  # half-width 0.5 m: the vehicle's |d_v| passes it at 2 s
    "game.B_a=[1.95, 0, 0.3]",  # the automation turns the vehicle slowly
    "controller.mode=adaptive",
]


def offroad_log(folder: Path) -> Path:
    """Log a 12 s adaptive run with the off-road events a live session logs; its path."""
    cfg = apply_overrides(load_preset("paper"), OVERRIDES)
    track = build_track(cfg.scenario, cfg.seed)
    writer = SessionLogWriter.create(
        folder, SessionIds("replay", "P07", "1", "adaptive"), config=cfg, seed=cfg.seed,
        extra_metadata={"participant_kind": "simulated", "headless": "true"}, fsync=False,
    )  # fmt: skip
    recorder = SessionRecorder(writer, track)
    watch = SessionWatch(recorder, cfg.scenario.road_width_m)
    recorder.event(0.0, "start: 12 s at 25 Hz")

    def on_tick(rec) -> None:
        if rec.control.adaptation is not None:
            recorder.adaptation(rec.t, rec.control.adaptation)
        recorder.tick(
            rec.k, rec.t, rec.s, rec.x, rec.w, rec.u_h, rec.control, device="simulated",
            raw=rec.u_h, truth=(rec.K_h_true, rec.q_h_true), end_stop=rec.end_stop,
        )  # fmt: skip
        watch.road(rec.t, rec.x)

    run_headless(cfg, track=track, on_tick=on_tick)
    n = int(round(cfg.scenario.duration_s / cfg.dt))
    recorder.event(n * cfg.dt, "end: completed")
    writer.close(reason="completed", ticks=n)
    return writer.path
