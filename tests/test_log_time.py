"""Log time is wall time: the countdown and pauses are in log time, not in session time."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
from mcap.reader import make_reader

from hitl_app.config import load_preset
from hitl_app.log.layout import START_METADATA
from hitl_app.log.reader import read_session
from hitl_app.log.recover import recover_session
from hitl_app.session.loop import FakeClock, MonotonicClock
from hitl_app.session.runtime import LiveSession

TICK_NS = 40_000_000  # 25 Hz


def _read_mcap(path):
    """Messages per topic as (log_time, payload), and metadata records, by mcap's reader."""
    out: dict[str, list[tuple[int, dict]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        f.seek(0)
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    return out, meta


def test_countdown_and_pause_are_in_log_time_not_in_session_time(tmp_path):
    cfg = load_preset("paper")
    clock = FakeClock()
    session = LiveSession(cfg, source="sim", sessions_dir=tmp_path, duration_s=2.0, clock=clock)
    session.event("instructions read")  # before the countdown: at the open
    clock.advance(3.0)  # the countdown: 3 s of wall time before the first tick
    clock.call_at(3.5, lambda: session.pause("participant away"))
    clock.call_at(4.5, lambda: session.resume("participant back"))
    result = asyncio.run(session.run())
    assert result.ticks == 50
    topics, meta = _read_mcap(result.path)
    opened = int(meta["hitl_app.session"]["log_time_origin_ns"])
    start = meta[START_METADATA]
    origin = int(start["log_time_origin_ns"])
    # the first tick is 3 s (the countdown) after the session's clock was read at its open
    assert origin == session._wall_ref[0] + 3_000_000_000
    assert abs(origin - opened - float(start["waited_s"]) * 1e9) <= 1000
    assert 3.0 <= float(start["waited_s"]) < 3.5

    state = topics["/plant/state"]
    log_ns = np.array([lt for lt, _ in state])
    t = np.array([p["t"] for _, p in state])
    assert log_ns[0] == origin  # the first tick is the log's origin
    np.testing.assert_allclose(t, 0.04 * np.arange(50), atol=1e-12)  # session time: no gap
    # log time is the deadline's wall time: the paused second is in it
    sched = np.array([p["scheduled"] for _, p in topics["/timing"]])
    np.testing.assert_allclose(log_ns - log_ns[0], (sched - sched[0]) * 1e9, atol=1e3)
    gaps = np.diff(log_ns)
    assert np.sum(gaps > TICK_NS + 1000) == 1  # one jump, at the resume
    assert abs(gaps.max() - (1.0e9 + TICK_NS)) <= 1000
    assert np.all(np.abs(np.delete(gaps, gaps.argmax()) - TICK_NS) <= 1000)

    events = {p["message"]: (lt, p) for lt, p in topics["/events"]}
    for lt, p in events.values():  # foxglove.Log's required fields, timestamp = log time
        assert p["file"] == "" and p["line"] == 0
        assert p["timestamp"]["sec"] * 10**9 + p["timestamp"]["nsec"] == lt
    assert events["instructions read"][0] == session._wall_ref[0]  # logged at the open
    assert abs(events["resume: participant back"][0] - (origin + 1.5e9)) <= TICK_NS
    assert abs(events["pause: participant away"][0] - (origin + 0.5e9)) <= TICK_NS
    # the end is at most a tick after the last tick
    assert 0 <= events["end: completed"][0] - log_ns[-1] <= TICK_NS

    data = read_session(result.path)  # the reader reports the first tick as the start
    assert data.metadata["log_time_origin_ns"] == str(origin)
    assert data.metadata["start_time"] == start["start_time"]
    assert data.metadata["open_time_ns"] == str(opened)
    assert float(data.end["t_end_s"]) == 50 * 0.04  # the end event: ticks * dt


def test_log_time_matches_the_wall_clock_within_a_tick(tmp_path):
    cfg = load_preset("paper")
    walls: list[int] = []
    session = LiveSession(
        cfg,
        source="sim",
        sessions_dir=tmp_path,
        duration_s=0.4,
        clock=MonotonicClock(),
        on_tick=lambda snap: walls.append(time.time_ns()),
    )
    time.sleep(0.3)  # a countdown
    result = asyncio.run(session.run())
    topics, meta = _read_mcap(result.path)
    log_ns = np.array([lt for lt, _ in topics["/plant/state"]])
    assert len(log_ns) == len(walls) == result.ticks == 10
    lag = np.array(walls) - log_ns  # the tick's end minus its deadline's wall time
    assert lag.min() >= 0 and lag.max() < TICK_NS, lag
    assert float(meta[START_METADATA]["waited_s"]) >= 0.3


def test_recovered_copy_keeps_session_time_of_a_crashed_live_log(tmp_path):
    cfg = load_preset("paper")
    clock = FakeClock()
    session = LiveSession(cfg, source="sim", sessions_dir=tmp_path, duration_s=1.0, clock=clock)
    clock.advance(2.0)
    result = asyncio.run(session.run())
    # cut off the end: the summary and the end record are lost, the chunks are kept
    data = result.path.read_bytes()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(data[: int(len(data) * 0.97)])
    copy = read_session(recover_session(crashed))
    # t_end_s is session time (the last message's t), not log time minus the open (+2 s)
    assert float(copy.end["t_end_s"]) <= 1.0
    assert copy.metadata["start_time"] == read_session(result.path).metadata["start_time"]
