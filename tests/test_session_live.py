"""Live sessions: logged as they run, replayed exactly, crash-safe, robust to bad input."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_fork import run_many
from mcap.reader import make_reader

from hitl_app.config import apply_overrides, load_preset
from hitl_app.log.paths import SessionIds
from hitl_app.log.reader import read_session
from hitl_app.log.recover import recover_session
from hitl_app.session.loop import FakeClock
from hitl_app.session.replay import replay_session
from hitl_app.session.runtime import LiveSession
from hitl_app.session.steering import LatestValueInput

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies


def short(preset="paper", *extra):
    # 12 s with the human's change at 6 s: both sides of the change in a short run
    return apply_overrides(
        load_preset(preset),
        ['human.schedule=[{"t_s": 6.0, "Q_h": [0.5, 0.2, 0.2]}]', *extra],
    )


def run_session(cfg, tmp_path, *, source="sim", clock=None, duration=12.0, **kw):
    session = LiveSession(
        cfg,
        source=source,
        sessions_dir=tmp_path,
        ids=SessionIds(participant="P07", session=2),
        duration_s=duration,
        clock=clock or FakeClock(),
        **kw,
    )
    result = asyncio.run(session.run())
    return session, result


@pytest.mark.parametrize("adaptation", ["inline", "worker"])
def test_replay_reproduces_the_online_estimates_exactly(tmp_path, adaptation):
    cfg = short("paper", f"live.adaptation={adaptation!r}".replace("'", '"'))
    session, result = run_session(cfg, tmp_path)
    assert result.reason == "completed" and result.ticks == 300
    # inline: one adaptation a second; worker (fake clock: ticks take no time): fewer, each
    # taken in at whatever later tick it finished, as logged
    assert result.adaptations_accepted + result.adaptations_rejected >= (
        11 if adaptation == "inline" else 2
    )
    replay = replay_session(result.path)
    assert replay.ticks == 300 and not replay.crashed
    assert replay.max_abs_diff == 0.0  # same code path, same numbers, bit for bit
    logged_K_a = read_session(result.path).arrays("/control")["K_a"]
    assert np.array_equal(replay.K_a, logged_K_a)
    assert sum(a.accepted for a in replay.adaptations) == result.adaptations_accepted
    # a what-if on the same data: another forgetting factor gives other estimates
    what_if = replay_session(result.path, ["controller.forgetting=0.95"])
    assert not what_if.faithful and what_if.max_abs_diff > 1e-3


def test_session_log_has_metadata_config_events_and_every_tick(tmp_path):
    cfg = short()
    session, result = run_session(cfg, tmp_path)
    data = read_session(result.path)
    assert data.metadata["participant"] == "P07" and data.metadata["session"] == "2"
    assert data.metadata["condition"] == "adaptive"
    assert data.metadata["participant_kind"] == "simulated"
    assert data.config["controller"]["mode"] == "adaptive"
    assert data.config == json.loads(cfg.model_dump_json())
    ticks = data.arrays("/plant/state")["tick"]
    assert np.array_equal(ticks, np.arange(300))
    events = [m["message"] for m in data.messages["/events"]]
    assert events[0].startswith("start") and events[-1] == "end: completed"
    assert data.end["reason"] == "completed"
    # the file name is the app's, from the ids
    assert result.path.name == "adhoc_P07_2_adaptive.mcap"


def test_a_second_session_never_overwrites_the_first(tmp_path):
    cfg = short()
    _, first = run_session(cfg, tmp_path, duration=1.0)
    before = first.path.read_bytes()
    _, second = run_session(cfg, tmp_path, duration=1.0)
    assert second.path != first.path and first.path.read_bytes() == before


def test_bad_device_values_are_clamped_or_dropped_and_flagged(tmp_path):
    cfg = short()
    clock = FakeClock()
    device = LatestValueInput(u_max=cfg.input.u_max, device="gamepad", clock=clock.now)
    pushes = [0.5, float("nan"), 1e9, float("inf"), "left", None, -2.0, -1e12]
    for i, value in enumerate(pushes):
        clock.call_at(0.2 + 0.2 * i, lambda v=value: device.push(v, "gamepad"))
    _, result = run_session(cfg, tmp_path, source=device, clock=clock, duration=2.0)
    data = read_session(result.path)
    raw = data.messages["/input/raw"]
    u_h = np.array([m["u_h"] for m in raw])
    assert np.isfinite(u_h).all() and np.abs(u_h).max() <= cfg.input.u_max
    flags = set().union(*(m["flags"] for m in raw))
    assert {"nonfinite", "invalid", "clamped"} <= flags
    assert np.isfinite(data.arrays("/plant/state")["x"]).all()
    # the file itself holds no NaN or Infinity literal
    assert b"NaN" not in result.path.read_bytes() and b"Infinity" not in result.path.read_bytes()


def test_pause_stops_the_plant_and_is_logged(tmp_path):
    cfg = short()
    clock = FakeClock()
    session = LiveSession(cfg, source="sim", sessions_dir=tmp_path, duration_s=2.0, clock=clock)
    clock.call_at(0.5, lambda: session.pause("participant away"))
    clock.call_at(1.5, lambda: session.resume("participant back"))
    result = asyncio.run(session.run())
    data = read_session(result.path)
    assert result.ticks == 50  # the paused second did not count
    msgs = [m["message"] for m in data.messages["/events"]]
    assert "pause: participant away" in msgs and "resume: participant back" in msgs
    loop_ticks = data.arrays("/timing")["loop_tick"]
    assert np.max(np.diff(loop_ticks)) >= 20  # the loop's deadlines went on while paused


def test_killed_run_loses_at_most_a_second_and_recovers(tmp_path):
    """A real ``hitl-app run`` killed with SIGKILL: every tick but the last second survives."""
    import threading

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hitl_app",
            "run",
            "--participant",
            "sim",
            "--preset",
            "paper",
            "--duration",
            "120",
            "--sessions",
            str(tmp_path),
            "--heartbeat",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        text=True,
    )
    seen = {"tick": -1}

    def follow():
        for line in proc.stdout:
            if line.startswith("tick "):
                seen["tick"] = int(line.split()[1])

    try:
        line = proc.stdout.readline()
        assert line.startswith("logging to "), line + proc.stderr.read()
        reader = threading.Thread(target=follow, daemon=True)
        reader.start()
        time.sleep(3.0)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        reader.join(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
    path = Path(line[len("logging to ") :].strip())
    ran = seen["tick"] + 1  # ticks the child reported done before it died
    assert ran >= 25
    data = read_session(path)
    assert data.crashed and data.metadata["participant"] == "SIM01"
    assert data.config["scenario"]["name"] == "paper"
    replay = replay_session(path)
    assert replay.crashed and replay.max_abs_diff == 0.0
    assert ran - 25 <= replay.ticks <= ran + 2, (replay.ticks, ran)
    recovered = recover_session(path)
    with open(recovered, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n >= replay.ticks * 6
    assert read_session(recovered).end["recovered"] == "true"
    assert path.exists()  # the original stays as it was


def test_replay_cli_json_and_clear_errors(tmp_path):
    _, result = run_session(short(), tmp_path, duration=2.0)
    foreign = tmp_path / "notes.mcap"
    foreign.write_text("not a log")
    errors = ((foreign, "not an MCAP"), (tmp_path / "missing.mcap", "no such file"))
    out, *bad_paths, bad = run_many(
        [
            ["replay", str(result.path), "--json"],
            *(["replay", str(path)] for path, _ in errors),
            ["replay", str(result.path), "--set", "controller.x=1"],
        ],
        cwd=Path(__file__).resolve().parents[1],
    )  # each its own process (tests/cli_fork.py)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["ticks"] == 50 and summary["crashed"] is False
    assert summary["max_abs_diff"] == 0.0
    for (_, words), out in zip(errors, bad_paths, strict=True):
        assert out.returncode == 2 and words in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert bad.returncode == 2 and "controller.x" in bad.stderr


def test_input_loss_and_return_are_events(tmp_path):
    cfg = short()
    clock = FakeClock()
    device = LatestValueInput(device="gamepad", stale_after_s=0.2, clock=clock.now)
    for i in range(10):  # a gamepad streaming for 0.4 s, silent for a second, back again
        clock.call_at(0.04 * i, lambda: device.push(0.3, "gamepad"))
        clock.call_at(1.4 + 0.04 * i, lambda: device.push(-0.3, "gamepad"))
    _, result = run_session(cfg, tmp_path, source=device, clock=clock, duration=2.5)
    data = read_session(result.path)
    events = [(m["t"], m["message"]) for m in data.messages["/events"]]
    lost = [t for t, msg in events if msg.startswith("input lost: gamepad")]
    back = [t for t, msg in events if msg.startswith("input back: gamepad")]
    # lost 0.2 s after each burst ends (0.36 s and 1.76 s), back when the second starts
    assert len(lost) == 2 and len(back) == 1
    assert 0.5 <= lost[0] <= 0.7 and 1.35 <= back[0] <= 1.5 and 1.9 <= lost[1] <= 2.1
    raw = data.messages["/input/raw"]
    stale = [m["u_h"] for m in raw if "stale" in m["flags"]]
    assert stale and all(u == 0.0 for u in stale)  # neutral while lost


def test_simulate_cli_writes_summary_figures_and_logs(tmp_path):
    out = tmp_path / "sim"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hitl_app",
            "simulate",
            "--scenario",
            "paper",
            "--out",
            str(out),
            "--seed",
            "3",
            "--set",
            "scenario.duration_s=20",
            "--set",
            'human.schedule=[{"t_s": 10.0, "Q_h": [0.5, 0.2, 0.2]}]',
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "paper" and summary["seed"] == 3
    assert set(summary["modes"]) == {"adaptive", "fixed", "oracle"}
    keys = {
        "rmse",
        "rmse_before",
        "rmse_after",
        "J_g",
        "adaptations_accepted",
        "adaptations_rejected",
        "settle_s",
        "max_eig_real",
        "wall_s",
        "log",
    }
    for mode, s in summary["modes"].items():
        assert keys <= set(s), mode
        assert Path(s["log"]).is_file() and read_session(s["log"]).end["reason"] == "completed"
        assert s["max_eig_real"] < 0
    assert summary["modes"]["fixed"]["adaptations_accepted"] == 0
    adaptive = summary["modes"]["adaptive"]  # one a second (in 20 s the guard passes none)
    assert adaptive["adaptations_accepted"] + adaptive["adaptations_rejected"] == 19
    for png in (
        "trajectories",
        "human_gains",
        "automation_gains",
        "automation_cost",
        "eigenvalues",
    ):
        data = (out / f"{png}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # the same call again never overwrites: a new folder
    again = subprocess.run(
        [
            sys.executable,
            "-m",
            "hitl_app",
            "simulate",
            "--out",
            str(out),
            "--modes",
            "fixed",
            "--set",
            "scenario.duration_s=5",
            "--no-figures",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "summary.json").read_text())["seed"] == 3


@pytest.mark.parametrize("mode", ["adaptive", "fixed", "oracle"])
def test_headless_logs_replay_exactly_in_every_mode(tmp_path, mode):
    from hitl_app.session.logged_run import log_run

    # 30 s, not the scenario's 120 s: the adaptive run changes its gain (twice, seed 0), the
    # oracle's once (at the change), and the replay must follow each change to the tick
    run, path = log_run(short("paper", "scenario.duration_s=30"), mode, tmp_path, study="t")
    accepted = sum(a.accepted for a in run.adaptations)
    assert accepted >= 1 if mode == "adaptive" else accepted == {"fixed": 0, "oracle": 1}[mode]
    replay = replay_session(path)
    assert replay.ticks == len(run.t) == 750 and replay.max_abs_diff == 0.0
    assert np.array_equal(replay.K_a, run.K_a)  # the gain each tick's u_a was computed with
    assert np.array_equal(replay.K_a, read_session(path).arrays("/control")["K_a"])
    assert sum(a.accepted for a in replay.adaptations) == sum(a.accepted for a in run.adaptations)


def test_leaving_the_road_is_an_event_and_in_the_snapshot(tmp_path):
    # no participant and the automation fixed: the vehicle's slow mode swings it off the road
    # (the issue's +-2.5 m on a road 1.75 m half-wide); a steady push does it sooner
    from hitl_app.session.inputs import ScriptedInput

    cfg = apply_overrides(load_preset("paper"), ['controller.mode="fixed"'])
    flags = []
    session = LiveSession(
        cfg,
        source=ScriptedInput([1.0], dt=cfg.dt),
        sessions_dir=tmp_path,
        duration_s=20.0,
        clock=FakeClock(),
        on_tick=lambda snap: flags.append((snap.off_road, snap.x[1])),
    )
    result = asyncio.run(session.run())
    data = read_session(result.path)
    events = [m["message"] for m in data.messages["/events"]]
    off = [e for e in events if e.startswith("off road")]
    assert off, events
    d_v = np.asarray(data.arrays("/plant/state")["x"])[:, 1]
    assert np.max(np.abs(d_v)) > 1.75
    assert all(o == (abs(v) > 1.75) for o, v in flags)
