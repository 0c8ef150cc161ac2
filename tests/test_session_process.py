"""Sessions in a process of their own (what ``hitl-app serve`` runs): input, control, faults.

Every test reads the session's log with the standard reader afterwards: what matters is
what reached the participant's data, whichever process wrote it.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from hitl_app.config import apply_overrides, load_preset
from hitl_app.errors import HitlError
from hitl_app.session.logfile import read_session
from hitl_app.session.process import GONE, LocalSession, SessionProcess
from hitl_app.session.replay import replay_session


def person_cfg(device="slider"):
    return apply_overrides(load_preset("paper"), [f'input.device="{device}"'])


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
        s = open_session(sessions_dir=tmp_path, participant="C01")
        assert s.path.parent == tmp_path and s.path.exists()
        run = asyncio.create_task(s.run())
        values = [0.1 * (i % 7) - 0.3 for i in range(30)] + [float("nan"), "oops"]
        for v in values:
            s.push(v, "slider")
            s.push(5.0, "gamepad")  # not the session's device: never reaches the plant
            await asyncio.sleep(0.03)
        s.pause("test pause")
        await asyncio.sleep(0.3)
        paused = s.snapshot.state
        s.resume("test resume")
        s.event("a note from the console")
        await asyncio.sleep(0.3)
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
    seen = [v for i, v in enumerate(raw["u_h"]) if i == 0 or v != raw["u_h"][i - 1]]
    it = iter(values[:30])
    assert all(any(abs(v - p) < 1e-12 for p in it) for v in seen[1:])  # a subsequence
    assert len(seen) >= 15 and abs(raw["u_h"][-1] - values[29]) < 1e-12
    flags = [set(f) for f in raw["flags"]]
    assert any("nonfinite" in f for f in flags) and any("invalid" in f for f in flags)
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
        for who in ("C02", "C03"):
            s = host.open(cfg, person=False, sessions_dir=tmp_path, participant=who,
                          duration_s=1.0)  # fmt: skip
            out.append(await s.run())
        return out

    first, second = asyncio.run(two())
    assert (first.reason, first.ticks, second.reason, second.ticks) == (
        "completed", 25, "completed", 25,
    )  # fmt: skip
    assert first.path != second.path
    # a session opened and never run still gets its log finished, with the reason
    unrun = host.open(cfg, person=False, sessions_dir=tmp_path, participant="C0x")
    host.open(cfg, person=False, sessions_dir=tmp_path, participant="C0y")
    end = read_session(unrun.path).end
    assert end["reason"] == "not started: the server opened another session"
    assert end["ticks"] == "0"
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(HitlError) as err:
        host.open(cfg, person=False, sessions_dir=blocker / "sub", participant="C04")
    assert "\n" not in str(err.value) and "a-file" in str(err.value)
    last = host.open(cfg, person=False, sessions_dir=tmp_path, participant="C0z")
    host.close()  # the server quits before running it: its log is finished all the same
    assert read_session(last.path).end["reason"] == "stopped"


def test_sigterm_to_the_child_ends_the_session_cleanly_and_the_next_open_restarts(host, tmp_path):
    cfg = load_preset("paper")

    async def main():
        s = host.open(cfg, person=False, sessions_dir=tmp_path, participant="C05")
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
    s2 = host.open(cfg, person=False, sessions_dir=tmp_path, participant="C06", duration_s=0.4)
    assert host.pid != old
    assert asyncio.run(s2.run()).ticks == 10


SERVER = textwrap.dedent(
    """
    import asyncio, sys
    from hitl_app.config import load_preset
    from hitl_app.session.process import SessionProcess

    host = SessionProcess()

    async def main():
        s = host.open(load_preset("paper"), person=False, sessions_dir=sys.argv[1],
                      participant="C07")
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
        s = host.open(load_preset("paper"), person=False, sessions_dir=tmp_path, participant="C08")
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
    s2 = host.open(load_preset("paper"), person=False, sessions_dir=tmp_path, participant="C09",
                   duration_s=0.4)  # fmt: skip
    assert asyncio.run(s2.run()).reason == "completed"  # a fresh child took over
