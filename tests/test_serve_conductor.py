"""The rules of a study day, without a browser: the conductor and the study steps against a
fake session host (real logs, written in milliseconds, so the protocol's folder scan sees
what ran), on one asyncio loop with a 50 ms grace time and no countdown."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import pytest

from hitl_app.config import load_preset
from hitl_app.log.writer import SessionLogWriter
from hitl_app.serve.conductor import Conductor, settings_config
from hitl_app.serve.display import screen_of
from hitl_app.serve.state import WAITING_SCREEN, Phase
from hitl_app.serve.study_steps import StudySteps
from hitl_app.session.runtime import SessionResult
from hitl_app.session.snapshot import Snapshot
from hitl_app.study.runner import SessionSettings, StudyRequest

GRACE_S = 0.05
UNIT_STUDY = f"""
id = "unit"
seed = 1
conditions = [{{ name = "adaptive", mode = "adaptive" }}, {{ name = "fixed", mode = "fixed" }}]
[[blocks]]
name = "paper"
scenario = "paper"
duration_s = 3.0
laps = 1
[practice]
trials = 1
duration_s = 2.0
[breaks]
duration_s = 0.05
[live]
countdown_s = 0
pause_grace_s = {GRACE_S}
"""  # steps: practice, trial (adaptive), break, trial (fixed)

ADHOC = SessionSettings(
    participant="P07",
    study="adhoc",
    preset="paper",
    scenario="paper",
    condition="fixed",
    duration_s=5.0,
    device="gamepad",
    simulated=False,
    block="trial",
    trial=1,
    trials=1,
)


class FakeSession:
    """A served session that runs until the test finishes it (or it is stopped); its log is
    a real file with the ids, metadata and end reason the conductor gave."""

    def __init__(self, host: FakeHost, config, person: bool, kwargs: dict) -> None:
        self.config, self.person, self.kwargs, self.track = config, person, kwargs, None
        self.duration_s = kwargs.get("duration_s") or config.scenario.duration_s
        self.calls = host.calls
        self.snapshot = Snapshot()
        self._reason = "completed"
        self._ended: asyncio.Event | None = None
        self._fail: Exception | None = None
        self.log = SessionLogWriter.create(
            kwargs["sessions_dir"],
            kwargs["ids"],
            config=config,
            extra_metadata=kwargs.get("extra_metadata"),
            fsync=False,
        )
        self.path = self.log.path

    @property
    def reason(self) -> str:
        return self._reason

    def _state(self, state: str) -> None:
        self.snapshot = dataclasses.replace(self.snapshot, state=state)

    def steer(self, event) -> None:
        self.calls.append(("push", event.value, event.device))

    def set_away(self, away: bool) -> None:
        self.calls.append(("away", away))

    def pause(self, why: str) -> None:
        self.calls.append(("pause", why))
        self._state("paused")

    def resume(self, why: str) -> None:
        self.calls.append(("resume", why))
        self._state("running")

    def stop(self, reason: str) -> None:
        self.calls.append(("stop", reason))
        if self._reason == "completed":
            self._reason = reason
        if self._ended is not None:
            self._ended.set()

    def event(self, message: str, *, level: str = "info") -> None:
        self.calls.append(("event", message))

    def finish(self, fail: Exception | None = None) -> None:
        """The session runs to its end (or fails with ``fail``)."""
        self._fail = fail
        assert self._ended is not None, "the session is not running"
        self._ended.set()

    async def run(self) -> SessionResult:
        self.calls.append(("run", self.kwargs["ids"].session))
        if self._reason == "completed":
            self._state("running")
            self._ended = asyncio.Event()
            await self._ended.wait()
        self._state("ended")
        self.log.close(self._reason if self._fail is None else "error: failed", ticks=10)
        if self._fail is not None:
            raise self._fail
        return SessionResult(self.path, self._reason, 10, {}, 0, 0)


class FakeHost:
    def __init__(self) -> None:
        self.opened: list[FakeSession] = []
        self.calls: list[tuple] = []

    def open(self, config, *, person: bool, **kwargs) -> FakeSession:
        s = FakeSession(self, config, person, kwargs)
        self.opened.append(s)
        ids = kwargs["ids"]
        self.calls.append(("open", ids.participant, ids.session, person))
        return s


class FakePresence:
    def __init__(self) -> None:
        self.away, self._reasons, self.needs_websocket = False, [], None
        self.conductor: Conductor | None = None

    def reasons(self) -> list[str]:
        return list(self._reasons)

    def set_needs_websocket(self, needs: bool) -> None:
        self.needs_websocket = needs

    def go(self, away: bool, *reasons: str) -> None:
        """The participant leaves (``reasons``) or comes back, as Presence tells it."""
        self.away, self._reasons = away, list(reasons)
        assert self.conductor is not None
        self.conductor.away.changed(away, list(reasons))


def make(tmp_path: Path, **kwargs) -> tuple[Conductor, FakeHost, FakePresence]:
    base = load_preset("paper")
    base = base.model_copy(
        update={"live": base.live.model_copy(update={"countdown_s": 0, "pause_grace_s": GRACE_S})}
    )
    host, presence = FakeHost(), FakePresence()
    c = Conductor(
        host,
        presence,
        sessions_dir=tmp_path,
        make_config=lambda st: settings_config(st, preset="paper", config=base),
        default_settings=lambda: ADHOC,
        **({"instructions": False} | kwargs),
    )
    presence.conductor = c
    return c, host, presence


async def until(cond, what: str, timeout: float = 2.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.002)


async def running(c: Conductor, n: int, host: FakeHost) -> FakeSession:
    """Wait for the ``n``-th session (1-based) to run."""
    await until(lambda: len(host.opened) >= n and c.session is host.opened[n - 1], f"session {n}")
    s = host.opened[n - 1]
    await until(lambda: s.snapshot.state == "running" and c.state.phase == Phase.RUNNING, "run")
    return s


async def idle(c: Conductor) -> None:
    await until(lambda: not c.busy, "the end of the step")


def study(tmp_path: Path) -> tuple[Conductor, FakeHost, FakePresence, StudySteps, str]:
    path = tmp_path / "unit.toml"
    path.write_text(UNIT_STUDY)
    c, host, presence = make(tmp_path / "sessions")
    return c, host, presence, StudySteps(c, advance_delay_s=0.0), str(path)


# --------------------------------------------------------------------------- away, grace, pause
def test_away_past_the_grace_time_pauses_and_back_resumes(tmp_path):
    async def day() -> None:
        c, host, presence = make(tmp_path)
        c.start(ADHOC)
        s = await running(c, 1, host)
        assert host.calls[0] == ("open", "P07", "trial1", True)
        assert c.state.device == "gamepad" and c.state.label == "Trial 1 of 1"
        assert s.config.controller.mode == "fixed" and s.config.input.device == "gamepad"
        presence.go(True, "page hidden")
        assert ("away", True) in s.calls  # input neutral at once
        assert s.snapshot.state == "running" and not c.state.away_paused  # not yet
        await asyncio.sleep(GRACE_S / 2)
        assert not any(k == "pause" for k, *_ in s.calls)
        await until(lambda: c.state.away_paused, "the pause")
        assert ("pause", "participant away: page hidden") in s.calls
        assert screen_of(c.state, s.snapshot.state) == ("away", "", None)
        c.resume()  # the experimenter cannot resume while the participant is away
        assert s.snapshot.state == "paused" and "away" in c.state.console.text
        presence.go(False)
        assert s.calls[-2:] == [("event", "participant back"), ("resume", "participant back")]
        assert s.snapshot.state == "running" and not c.state.away_paused
        assert screen_of(c.state, s.snapshot.state) is None
        s.finish()
        await idle(c)
        assert c.state.phase == Phase.ENDED and c.state.screen == ("end", "", None)
        assert c.state.device == "none" and c.results[-1].reason == "completed"

    asyncio.run(day())


def test_back_within_the_grace_time_never_pauses(tmp_path):
    async def day() -> None:
        c, host, presence = make(tmp_path)
        c.start(ADHOC)
        s = await running(c, 1, host)
        presence.go(True, "page closed")
        await asyncio.sleep(GRACE_S / 3)
        presence.go(False)
        await asyncio.sleep(2 * GRACE_S)
        assert [k for k, *_ in s.calls if k in ("pause", "resume")] == []
        assert s.snapshot.state == "running" and not c.state.away_paused
        c.pause()  # the experimenter's pause is no away pause: back does not resume it
        presence.go(True, "page closed")
        presence.go(False)
        assert (
            s.snapshot.state == "paused"
            and s.calls.count(("pause", "paused by the experimenter")) == 1
        )
        c.abort()
        await idle(c)
        assert c.results[-1].reason == "aborted by the experimenter"

    asyncio.run(day())


def test_away_when_the_run_starts_counts_from_the_start(tmp_path):
    async def day() -> None:
        c, host, presence = make(tmp_path)
        presence.away, presence._reasons = True, ["page closed"]
        c.start(ADHOC)
        s = await running(c, 1, host)
        assert ("away", True) in s.calls
        await until(lambda: c.state.away_paused, "the pause")
        assert ("pause", "participant away: page closed") in s.calls
        c.request_stop("stopped by SIGTERM")
        await c.wind_down()
        assert c.results[-1].reason == "stopped by SIGTERM"

    asyncio.run(day())


# --------------------------------------------------------------------------- study steps
def test_an_abort_mid_study_is_redone_on_resume(tmp_path):
    async def day() -> None:
        c, host, _, steps, path = study(tmp_path)
        steps.assign(StudyRequest(study=path, pilot=True))
        await until(lambda: steps.runner is not None, "the assignment")
        plan = steps.runner.plan
        assert c.state.study_participant == "P001" and "assigned" in c.state.study.text
        steps.next()
        (await running(c, 1, host)).finish()  # the practice completes
        await idle(c)
        assert steps.step is None and len(host.opened) == 1  # no auto-advance: not asked
        steps.next()
        await running(c, 2, host)
        assert steps.step.kind == "trial" and c.state.label == "Trial 1 of 2"
        steps.abort()
        await idle(c)
        assert host.opened[1].reason == "aborted by the experimenter" and steps.step is None
        assert steps.runner.status(steps.runner.next_step()) == "redo"
        # a restart of serve, then Assign / resume with the same participant id
        steps.assign(StudyRequest(study=path, participant="P001"))
        await until(lambda: steps.runner.plan is not plan, "the resume")
        assert steps.runner.plan.resumed and steps.runner.plan.order == plan.order
        assert "resumed" in c.state.study.text and "Trial 1 of 2" in c.state.study.text
        steps.next()
        redo = await running(c, 3, host)
        assert redo.kwargs["ids"].session == host.opened[1].kwargs["ids"].session == "02"
        assert redo.path != host.opened[1].path  # a new file: the aborted log is kept
        metas = [s.kwargs["extra_metadata"] for s in host.opened[1:3]]
        assert [(m["kind"], m["attempt"]) for m in metas] == [("trial", "1"), ("trial", "2")]
        opens = [h[1:3] for h in host.calls if h[0] == "open"]
        assert opens == [("P001", "01"), ("P001", "02"), ("P001", "02")]

    asyncio.run(day())


def test_auto_advance_goes_on_only_after_a_completed_step(tmp_path):
    async def day() -> None:
        c, host, _, steps, path = study(tmp_path)
        steps.assign(StudyRequest(study=path, pilot=True))
        await until(lambda: steps.runner is not None, "the assignment")
        steps.next(auto=True)
        (await running(c, 1, host)).finish()
        second = await running(c, 2, host)  # the next step started by itself
        assert second.kwargs["ids"].session == "02"
        steps.abort()
        await idle(c)
        await asyncio.sleep(0.05)
        assert len(host.opened) == 2 and not steps.auto and not c.busy
        steps.next(auto=True)  # the aborted trial again; it fails: no advance either
        (await running(c, 3, host)).finish(fail=RuntimeError("the plant blew up"))
        await idle(c)
        await asyncio.sleep(0.05)
        assert len(host.opened) == 3 and "Session failed: RuntimeError" in c.state.console.text
        assert c.state.phase == Phase.ENDED and c.state.screen == ("end", "", None)

    asyncio.run(day())


def test_a_break_counts_down_then_the_day_is_idle(tmp_path):
    async def day() -> None:
        c, host, _, steps, path = study(tmp_path)
        steps.assign(StudyRequest(study=path, pilot=True))
        await until(lambda: steps.runner is not None, "the assignment")
        for n in (1, 2):
            steps.next()
            (await running(c, n, host)).finish()
            await idle(c)
        steps.next()  # the break between the conditions
        await until(lambda: c.state.phase == Phase.BREAK, "the break")
        assert c.state.phase == Phase.BREAK and c.state.label == "Break" and c.busy
        assert c.state.screen == ("break", "0:01", None)
        c.start(ADHOC)  # nothing else while it runs
        assert len(host.opened) == 2 and "break is running" in c.state.console.text
        await idle(c)
        assert c.state.phase == Phase.IDLE and c.state.screen is None and c.state.label is None
        assert any(n.endswith("break over") for n in c.state.notes)
        assert steps.runner.next_step().kind == "trial" and len(host.opened) == 2
        steps.next()
        (await running(c, 3, host)).finish()
        await idle(c)
        assert c.state.screen == ("done", "", None) and steps.runner.next_step() is None
        steps.next()
        assert c.state.label == "Thank you" and "finished the study" in c.state.study.text

    asyncio.run(day())


def test_a_break_ended_early_stops_auto_advance(tmp_path):
    async def day() -> None:
        c, host, _, steps, path = study(tmp_path)
        steps.advance_delay_s = 0.0
        steps.assign(StudyRequest(study=path, pilot=True))
        await until(lambda: steps.runner is not None, "the assignment")
        steps.next(auto=True)
        (await running(c, 1, host)).finish()
        (await running(c, 2, host)).finish()
        await until(lambda: c.state.phase == Phase.BREAK, "the break")
        steps.abort()
        await idle(c)
        await asyncio.sleep(0.05)
        assert len(host.opened) == 2 and c.state.phase == Phase.IDLE and not steps.auto
        assert any(n.endswith("break ended early by the experimenter") for n in c.state.notes)

    asyncio.run(day())


# --------------------------------------------------------------------------- connections
def test_a_later_connection_sees_the_waiting_screen_when_a_study_is_served(tmp_path):
    async def day() -> None:
        c, host, _ = make(tmp_path)  # no autostart (serve --study, or --manual)
        c.participant_connected()
        assert host.opened == [] and c.state.screen == WAITING_SCREEN
        c.start(ADHOC)
        s = await running(c, 1, host)
        c.participant_connected()  # a reload mid-session changes nothing
        assert c.state.screen is None and len(host.opened) == 1
        s.finish()
        await idle(c)
        assert c.state.screen == ("end", "", None)
        c.participant_connected()
        assert c.state.screen == WAITING_SCREEN and c.state.label is None
        assert len(host.opened) == 1
        c.show_break()  # the console's Break screen stays for a later connection
        c.participant_connected()
        assert c.state.phase == Phase.BREAK and c.state.screen == ("break", "", None)

    asyncio.run(day())


def test_a_later_connection_autostarts_the_next_session(tmp_path):
    async def day() -> None:
        c, host, _ = make(tmp_path, autostart=True)
        c.participant_connected()
        first = await running(c, 1, host)
        first.finish()
        await idle(c)
        c.participant_connected()
        second = await running(c, 2, host)
        opens = [h[:3] for h in host.calls if h[0] == "open"]
        assert opens == [("open", "P07", "trial1"), ("open", "P07", "trial2")]
        assert second.path != first.path and c.state.label == "Session 2"
        second.finish()
        await idle(c)

    asyncio.run(day())


def test_a_reopened_page_is_the_next_participant_instructions_again(tmp_path):
    """After a session, a page that connects again gets the instructions (a new person may
    sit there), naming the session's device; its session is "Session 2", logged as such."""

    async def day() -> None:
        c, host, _ = make(tmp_path, autostart=True, instructions=True)
        c.participant_connected()
        kind, _, text = c.state.screen
        assert kind == "instructions" and "hold ← and →" not in text
        assert "left stick of the gamepad" in text and c.state.device == "gamepad"
        c.page_ready()
        first = await running(c, 1, host)
        assert c.state.label == "Session 1"
        first.finish()
        await idle(c)
        c.participant_connected()
        assert c.state.screen[0] == "instructions" and len(host.opened) == 1
        c.page_ready()
        second = await running(c, 2, host)
        assert c.state.label == "Session 2"
        assert second.kwargs["extra_metadata"]["label"] == "Session 2"
        assert second.kwargs["extra_metadata"]["attempt"] == "1"
        second.finish()
        await idle(c)

    asyncio.run(day())


def test_one_session_serve_waits_for_the_experimenter_after_it(tmp_path):
    async def day() -> None:
        c, host, _ = make(tmp_path, autostart=True, one_session=True)
        printed: list = []
        c.on_result = printed.append  # serve prints each session's line at its end
        c.participant_connected()
        (await running(c, 1, host)).finish()
        await idle(c)
        assert [r.reason for r in printed] == ["completed"]
        c.participant_connected()
        assert len(host.opened) == 1 and c.state.screen[0] == "waiting"
        assert "wait for the experimenter" in c.state.screen[1]

    asyncio.run(day())


def test_the_console_warns_after_10_s_without_input(tmp_path, monkeypatch):
    """No input (u_h 0) for 10 s of session time: a console note, an event in the log, the
    console's status; input again: a note, the warning gone. Pauses do not count."""
    import hitl_app.serve.conductor as conductor

    monkeypatch.setattr(conductor, "NO_INPUT_WARN_S", 0.2)

    async def day() -> None:
        c, host, _ = make(tmp_path)
        c.no_input.every_s = 0.01
        c.start(ADHOC)
        s = await running(c, 1, host)
        for k in range(30):  # 40 ms ticks of session time, no input
            s.snapshot = dataclasses.replace(s.snapshot, t=0.04 * k, k=k)
            await asyncio.sleep(0.012)
        events = [m for kind, m, *_ in s.calls if kind == "event"]
        assert sum("no input from the participant for 0.2 s" in m for m in events) == 1
        assert c.state.no_input_s >= 0.2
        from hitl_app.serve.display import session_text

        assert "No input from the participant" in session_text(c.state)
        s.snapshot = dataclasses.replace(s.snapshot, u_h=0.3, t=1.3)
        await until(lambda: c.state.no_input_s == 0.0, "the input again")
        assert "No input" not in session_text(c.state)
        assert any("participant input again" in m for kind, m, *_ in s.calls if kind == "event")
        s.finish()
        await idle(c)

    asyncio.run(day())


def test_the_instructions_wait_for_the_page_then_start(tmp_path):
    async def day() -> None:
        c, host, _ = make(tmp_path, autostart=True, instructions=True)
        c.participant_connected()
        assert host.opened == [] and c.state.screen[0] == "instructions"
        c.participant_connected()  # shown: a reload does not start anything
        assert host.opened == [] and c.on_ready is not None
        c.page_ready()
        (await running(c, 1, host)).finish()
        await idle(c)
        c.start(ADHOC)  # read once: the experimenter's next session starts at once
        (await running(c, 2, host)).finish()
        await idle(c)
        c.participant_connected()  # a reopened page: the next participant reads them again
        assert len(host.opened) == 2 and c.state.screen[0] == "instructions"
        c.page_ready()
        (await running(c, 3, host)).finish()
        await idle(c)
        assert sum("pressed Start" in n for n in c.state.notes) == 2

    asyncio.run(day())


def test_a_bad_start_is_one_line_and_opens_nothing(tmp_path):
    async def day() -> None:
        c, host, _ = make(tmp_path)
        c.start(dataclasses.replace(ADHOC, participant=""))
        assert c.state.console.text == "Cannot start: the participant id is empty."
        c.start(dataclasses.replace(ADHOC, preset="no-such-preset"))
        assert c.state.console.text.startswith("Cannot start:") and "no-such-preset" in (
            c.state.console.text
        )
        first = c.state.console
        c.start(dataclasses.replace(ADHOC, preset="no-such-preset"))
        assert c.state.console != first  # the same words again: a new line for the display
        assert host.opened == [] and not c.busy

    asyncio.run(day())


@pytest.mark.parametrize("simulated", [False, True])
def test_the_session_device_is_the_one_the_pages_see(tmp_path, simulated):
    async def day() -> None:
        c, host, presence = make(tmp_path)
        seen: list[str] = []
        c.watchers.append(
            lambda old, new: seen.append(new.device) if new.device != old.device else None
        )
        c.start(dataclasses.replace(ADHOC, simulated=simulated))
        s = await running(c, 1, host)
        assert presence.needs_websocket is (not simulated)
        assert s.config.input.device == ("simulated" if simulated else "gamepad")
        s.finish()
        await idle(c)
        assert seen == ["simulated" if simulated else "gamepad", "none"]

    asyncio.run(day())


def test_a_fifo_in_the_study_folder_is_one_console_line_and_assign_goes_on(tmp_path):
    """A FIFO named as an answers file used to block Assign for ever (and SIGTERM with it)."""
    import os

    async def day() -> None:
        c, host, _, steps, path = study(tmp_path)
        folder = tmp_path / "sessions" / "unit"
        folder.mkdir(parents=True)
        os.mkfifo(folder / "unit_P009_x.answers.jsonl")
        steps.assign(StudyRequest(study=path, pilot=True))
        await until(lambda: steps.runner is not None, "the assignment")
        skipped = [n for n in c.state.notes if "skipped" in n]
        assert len(skipped) == 1 and "a FIFO" in skipped[0], c.state.notes

    asyncio.run(day())


def test_a_key_on_a_slider_session_shows_a_hint_and_logs_an_event(tmp_path):
    """The arrow keys do nothing on a slider session: the page says which device steers and
    the log gets an event (once per 5 s, not per key repeat); a released key says nothing."""
    from hitl_app.serve.routing import Router

    sent: list[tuple[int, dict]] = []

    class Side:
        async def send(self, cid: int, msg: dict) -> None:
            sent.append((cid, msg))

        async def send_all(self, msg: dict) -> None:
            sent.append((-1, msg))

    async def day() -> None:
        c, host, presence = make(tmp_path)
        presence.is_participant_socket = lambda cid: True
        r = Router(c, presence, ui=lambda *a: None, post=lambda fn: fn(),
                   spawn=lambda coro: asyncio.ensure_future(coro))  # fmt: skip
        r.side = Side()
        c.start(dataclasses.replace(ADHOC, device="slider"))
        s = await running(c, 1, host)
        for i in range(5):  # a held key, repeated every 0.1 s
            r.socket_message(7, {"type": "keys", "value": 1}, 100.0 + 0.1 * i)
        r.socket_message(7, {"type": "keys", "value": 0}, 100.6)
        r.socket_message(7, {"type": "slider", "value": 0.4}, 100.7)  # the right device
        await asyncio.sleep(0.01)
        hints = [m for _, m in sent if m["type"] == "hint"]
        assert hints == [{"type": "hint", "text": "This session uses the slider: drag the bar"
                          " at the bottom of the page."}]  # fmt: skip
        events = [m for kind, m, *_ in s.calls if kind == "event"]
        assert sum("used an arrow key, not the session's slider" in m for m in events) == 1
        r.socket_message(7, {"type": "keys", "value": -1}, 106.0)  # 5 s later: again
        await asyncio.sleep(0.01)
        assert len([m for _, m in sent if m["type"] == "hint"]) == 2
        s.finish()
        await idle(c)

    asyncio.run(day())
