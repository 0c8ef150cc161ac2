"""Sessions in a process of their own (what ``hitl-app serve`` runs): input, control, faults.

Every test reads the session's log with the standard reader afterwards: what matters is
what reached the participant's data, whichever process wrote it.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset
from hitl_app.errors import HitlError
from hitl_app.log.paths import SessionIds
from hitl_app.log.reader import read_session
from hitl_app.session.process import GONE, LocalSession, SessionProcess, _Child
from hitl_app.session.replay import replay_session
from hitl_app.session.steering import U_H_PER_RIGHT, InputHub, steering
from hitl_app.session.wire import Away, Push

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies


def person_cfg(device="slider"):
    return apply_overrides(load_preset("paper"), [f'input.device="{device}"'])


def who(participant: str) -> SessionIds:
    """The ids of a test session: its participant id."""
    return SessionIds(participant=participant)


@pytest.fixture
def host():
    h = SessionProcess()
    h.start()
    yield h
    h.close()


@pytest.mark.parametrize("where", ["child", "here"])
def test_a_person_session_runs_with_input_pause_and_stop(host, tmp_path, where):
    # the same interface whichever process runs the session (here: serve --in-process)
    def open_session(**kw):
        if where == "child":
            return host.open(person_cfg(), person=True, **kw)
        return LocalSession(person_cfg(), person=True, **kw)

    async def main():
        s = open_session(sessions_dir=tmp_path, ids=who("C01"))
        assert s.path.parent == tmp_path and s.path.exists()
        run = asyncio.create_task(s.run())
        values = [0.1 * (i % 7) - 0.3 for i in range(30)] + [float("nan"), "oops"]
        for v in values:
            s.steer(steering(v, "slider"))
            s.steer(steering(5.0, "gamepad"))  # not the session's device: never reaches the plant
            await asyncio.sleep(0.03)
        s.pause("test pause")
        await asyncio.sleep(0.3)
        paused = s.snapshot.state
        s.resume("test resume")
        s.event("a note from the console")
        await asyncio.sleep(0.2)
        s.set_away(True)  # the page is gone: the input is neutral, flagged, until back
        await asyncio.sleep(0.3)
        s.set_away(False)
        await asyncio.sleep(0.2)
        s.stop("stopped by the test")
        return s, await run, paused, values

    s, result, paused, values = asyncio.run(main())
    assert paused == "paused" and s.snapshot.state == "ended"
    assert result.reason == "stopped by the test" and result.path == s.path
    assert s.input_status is not None and s.input_status.accepted == 30
    assert (s.input_status.invalid, s.input_status.nonfinite) == (1, 1)
    data = read_session(s.path)
    assert data.end["reason"] == "stopped by the test" and int(data.end["ticks"]) == result.ticks
    raw = data.arrays("/input/raw")
    assert set(raw["device"]) == {"slider"}
    # the values read are the pushed ones in their order (latest value: one pushed twice
    # within a tick is read once), the last one held to the end; the gamepad's 5.0 never
    live = [v for v, f in zip(raw["u_h"], raw["flags"], strict=True) if "away" not in f]
    seen = [v for i, v in enumerate(live) if i == 0 or v != live[i - 1]]
    it = iter(values[:30])
    r = U_H_PER_RIGHT  # the slider's right is u_h < 0
    assert all(any(abs(v - r * p) < 1e-12 for p in it) for v in seen[1:])  # a subsequence
    assert len(seen) >= 15 and abs(raw["u_h"][-1] - r * values[29]) < 1e-12
    flags = [set(f) for f in raw["flags"]]
    assert any("nonfinite" in f for f in flags) and any("invalid" in f for f in flags)
    away = np.array(["away" in f for f in flags])
    assert 4 <= away.sum() <= 12 and np.all(raw["u_h"][away] == 0.0)
    assert not away[-3:].any() and raw["u_h"][-1] != 0.0  # back: the held value again
    events = [m["message"] for m in data.messages["/events"]]
    for text in ("pause: test pause", "resume: test resume", "a note from the console"):
        assert text in events
    # arrival-to-tick latencies came back from the child, one per value taken in
    assert 20 <= len(s.latency_ms()) <= 32
    assert replay_session(s.path).max_abs_diff == 0


def test_sessions_follow_one_another_and_a_bad_folder_is_one_line(host, tmp_path):
    cfg = load_preset("paper")

    async def two():
        out = []
        for pid in ("C02", "C03"):
            s = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who(pid),
                          duration_s=1.0)  # fmt: skip
            out.append(await s.run())
        return out

    first, second = asyncio.run(two())
    assert (first.reason, first.ticks, second.reason, second.ticks) == (
        "completed", 25, "completed", 25,
    )  # fmt: skip
    assert first.path != second.path
    # the child's BLAS pools at one thread (threadpoolctl's count, read there after the limit)
    events = [m["message"] for m in read_session(second.path).messages["/events"]]
    assert any(e.startswith("BLAS: 1 thread (openblas") for e in events), events
    # a session opened and never run still gets its log finished, with the reason
    unrun = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C0x"))
    host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C0y"))
    end = read_session(unrun.path).end
    assert end["reason"] == "not started: the server opened another session"
    assert end["ticks"] == "0"
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(HitlError) as err:
        host.open(cfg, person=False, sessions_dir=blocker / "sub", ids=who("C04"))
    assert "\n" not in str(err.value) and "a-file" in str(err.value)
    last = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C0z"))
    host.close()  # the server quits before running it: its log is finished all the same
    assert read_session(last.path).end["reason"] == "stopped"


def test_sigterm_to_the_child_ends_the_session_cleanly_and_the_next_open_restarts(host, tmp_path):
    cfg = load_preset("paper")

    async def main():
        s = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C05"))
        run = asyncio.create_task(s.run())
        while s.snapshot.k < 10:
            await asyncio.sleep(0.02)
        os.kill(host.pid, signal.SIGTERM)
        return s, await run

    s, result = asyncio.run(main())
    assert result.reason == "stopped by SIGTERM"
    assert read_session(s.path).end["reason"] == "stopped by SIGTERM"
    old = host.pid
    for _ in range(100):  # the child exits once the log is finished
        if not host.alive():
            break
        time.sleep(0.05)
    assert not host.alive()
    s2 = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C06"), duration_s=0.4)
    assert host.pid != old
    assert asyncio.run(s2.run()).ticks == 10


SERVER = textwrap.dedent(
    """
    import asyncio, sys
    from hitl_app.config import load_preset
    from hitl_app.log.paths import SessionIds
    from hitl_app.session.process import SessionProcess
    who = lambda pid: SessionIds(participant=pid)  # noqa: E731

    host = SessionProcess()

    async def main():
        s = host.open(load_preset("paper"), person=False, sessions_dir=sys.argv[1],
                      ids=who("C07"))
        run = asyncio.create_task(s.run())
        while s.snapshot.k < 25:
            await asyncio.sleep(0.02)
        print(host.pid, s.path, flush=True)
        await run

    asyncio.run(main())
    """
)


def test_a_killed_server_still_gets_its_session_log_finished(tmp_path):
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        pid, path = server.stdout.readline().split()
    finally:
        server.kill()  # SIGKILL: the server has no say
        server.wait(10)
    path = Path(path)
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(int(pid), signal.SIGKILL)
        pytest.fail("the session process did not exit after its server died")
    data = read_session(path)
    assert not data.crashed and data.end["reason"] == GONE
    assert int(data.end["ticks"]) >= 25


def test_a_killed_session_process_fails_the_run_in_one_line_and_the_log_recovers(host, tmp_path):
    async def main():
        cfg = load_preset("paper")
        s = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C08"))
        run = asyncio.create_task(s.run())
        while s.snapshot.k < 50:  # two seconds in: the log has flushed at least once
            await asyncio.sleep(0.02)
        os.kill(host.pid, signal.SIGKILL)
        with pytest.raises(HitlError) as err:
            await run
        return s, str(err.value)

    s, why = asyncio.run(main())
    assert why == "error: the session process died (exit code -9)"
    data = read_session(s.path)  # no end record, but readable: at most a second is lost
    assert data.crashed and len(data.arrays("/timing")["tick"]) >= 50 - 25
    s2 = host.open(load_preset("paper"), person=False, sessions_dir=tmp_path, ids=who("C09"),
                   duration_s=0.4)  # fmt: skip
    assert asyncio.run(s2.run()).reason == "completed"  # a fresh child took over


def test_a_value_that_arrived_before_the_tick_is_in_that_tick():
    # the child reads its commands at the start of every tick, before the input: a value
    # waiting on the socket when a tick starts is that tick's, whatever the event loop did
    from multiprocessing import Pipe

    server, child_end = Pipe()
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    child = _Child(child_end, b)
    child.hub, child.serial = InputHub(person_cfg().input), 7

    def tick_read(t: float):  # a tick: its own drain, then the hub's read
        child._drain_in_tick()
        return child.hub.read(t, None)

    assert tick_read(0.0).u_h == 0.0  # nothing yet
    server.send(Push(7, steering(0.4, "slider", 0.0)))
    server.send(Push(6, steering(-0.9, "slider", 0.0)))  # an older session's: ignored
    server.send(Away(7, False))
    assert tick_read(0.01).u_h == U_H_PER_RIGHT * 0.4
    server.send(Push(7, steering(0.25, "slider", 0.02)))
    server.send(Away(7, True))
    sample = tick_read(0.03)
    assert sample.u_h == 0.0 and "away" in sample.flags and sample.raw == 0.25
    for c in (server, child_end, a, b):
        c.close()


def test_stop_before_run_close_while_running_and_one_session_at_a_time(host, tmp_path):
    cfg = load_preset("paper")

    async def main():
        early = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C10"))
        early.stop("aborted in the countdown")
        assert early.reason == "aborted in the countdown"  # at once, before the child says so
        r = await early.run()
        s = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C11"))
        run = asyncio.create_task(s.run())
        while s.snapshot.k < 10:
            await asyncio.sleep(0.02)
        with pytest.raises(HitlError, match="a session is running"):
            host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C12"))
        await asyncio.to_thread(host.close)  # the server quits mid-session
        return r, s, await run

    r, s, result = asyncio.run(main())
    assert (r.reason, r.ticks) == ("aborted in the countdown", 0)
    assert read_session(r.path).end["reason"] == "aborted in the countdown"
    assert result.reason == "stopped" and read_session(s.path).end["reason"] == "stopped"
    assert len(list(tmp_path.glob("*C12*"))) == 0  # the refused open wrote nothing


def test_a_cancelled_run_stops_the_session_in_the_child(host, tmp_path):
    cfg = load_preset("paper")

    async def main():
        s = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C13"))
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(s.run(), 0.5)
        return s

    s = asyncio.run(main())
    for _ in range(100):
        end = read_session(s.path).end
        if end is not None:
            break
        time.sleep(0.05)
    assert end["reason"] == "stopped: the server cancelled the session"
    assert int(end["ticks"]) < 25
    s2 = host.open(cfg, person=False, sessions_dir=tmp_path, ids=who("C14"), duration_s=0.4)
    assert asyncio.run(s2.run()).ticks == 10  # the host still works, on a new event loop


def test_a_hung_child_never_blocks_the_server(host, tmp_path):
    s = host.open(person_cfg(), person=True, sessions_dir=tmp_path, ids=who("C15"))
    os.kill(host.pid, signal.SIGSTOP)  # it stops reading its commands
    try:
        t0 = time.monotonic()
        for i in range(5000):  # far more than a socket buffer holds
            s.steer(steering(0.001 * i, "slider"))
        pushing = time.monotonic() - t0
        t0 = time.monotonic()
        host.close(timeout=0.5, grace_s=0.5)  # quit, then SIGTERM, then SIGKILL
        closing = time.monotonic() - t0
    finally:
        if host.alive():
            os.kill(host.pid, signal.SIGKILL)
    assert pushing < 2.0 and closing < 5.0


def test_a_pause_at_once_after_run_and_a_resume_after_stop_are_as_in_process(host, tmp_path):
    # the app pauses right after run() when the participant is away at the start
    async def main():
        s = host.open(person_cfg(), person=True, sessions_dir=tmp_path, ids=who("C16"))
        run = asyncio.create_task(s.run())
        await asyncio.sleep(0)
        s.pause("participant away: page closed")
        assert s.snapshot.state == "paused"  # the server's view, at once
        await asyncio.sleep(0.5)
        s.stop("aborted by the experimenter")
        s.resume("participant back")  # too late: a stop was asked
        return s, await run

    s, result = asyncio.run(main())
    assert result.ticks <= 3 and result.reason == "aborted by the experimenter"
    events = [m["message"] for m in read_session(s.path).messages["/events"]]
    assert "pause: participant away: page closed" in events
    assert not any(e.startswith("resume:") for e in events), events


def test_no_browser_value_can_break_the_command_channel(host, tmp_path):
    deep: list = []
    for _ in range(600):  # json.loads takes this (the page server's limit is 4 KiB); pickle not
        deep = [deep]

    async def main():
        s = host.open(person_cfg(), person=True, sessions_dir=tmp_path, ids=who("C17"))
        run = asyncio.create_task(s.run())
        s.steer(steering(deep, "slider"))
        s.steer(steering(10**400, "slider"))  # an int too big for a float
        s.steer(steering({"x": 1}, "slider"))
        await asyncio.sleep(0.2)
        s.steer(steering(0.5, "slider"))
        await asyncio.sleep(0.2)
        s.stop("stopped by the test")
        return s, await asyncio.wait_for(run, 10)

    s, result = asyncio.run(main())
    assert result.reason == "stopped by the test"
    assert s.input_status.invalid == 2 and s.input_status.nonfinite == 1
    raw = read_session(s.path).arrays("/input/raw")
    assert raw["u_h"][-1] == U_H_PER_RIGHT * 0.5


def test_commands_are_never_dropped_even_when_input_is(host, tmp_path):
    s = host.open(person_cfg(), person=True, sessions_dir=tmp_path, ids=who("C18"))

    async def main():
        run = asyncio.create_task(s.run())
        while s.snapshot.k < 5:
            await asyncio.sleep(0.02)
        os.kill(host.pid, signal.SIGSTOP)
        for i in range(5000):
            s.steer(steering(0.0001 * i, "slider"))
        s.stop("stopped while the child was frozen")
        os.kill(host.pid, signal.SIGCONT)
        return await asyncio.wait_for(run, 20)

    result = asyncio.run(main())
    assert s.dropped_inputs > 0  # input beyond the outbox's bound
    assert result.reason == "stopped while the child was frozen"
