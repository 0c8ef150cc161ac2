"""The GUI's logic without a browser: protocol, presence, input hub, page server, the
console's study runner (assign, steps, labels, resume after an abort or a restart)."""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import websockets
from study_fixtures import TINY_STUDY

from hitl_app.config import InputConfig
from hitl_app.errors import ConfigError
from hitl_app.gui.guard import Guard
from hitl_app.gui.page_server import MalformedMessage, PageServer, parse_message, static_dir
from hitl_app.gui.presence import Presence
from hitl_app.log.reader import read_session
from hitl_app.log.writer import SessionLogWriter
from hitl_app.serve.app import ServeApp, ServeOptions
from hitl_app.session.steering import GAMEPAD_STALE_S, InputHub
from hitl_app.study.runner import FILE_CHOICE, StudyRequest, StudyRunner, format_left, resolve_study
from hitl_app.study.simulated_study import run_step


# --------------------------------------------------------------------------- protocol
@pytest.mark.parametrize(
    "text",
    [
        "not json",
        "[1, 2]",
        '{"type": "nope"}',
        '{"axes": [0.1]}',
        '{"type": "gamepad", "axes": 0.5}',
        '{"type": "gamepad", "axes": [' + ",".join(["0"] * 40) + "]}",
        '{"type": "visibility", "hidden": "yes"}',
        '{"type": "keys"}',
        "x" * 5000,
    ],
)
def test_malformed_messages_are_refused(text):
    with pytest.raises(MalformedMessage):
        parse_message(text)


def test_bad_values_are_not_malformed():
    # a NaN, a string or a huge number is the input's business (dropped and flagged there)
    for axes in ("[NaN]", '["0.5"]', "[1e308]", "[null]"):
        assert parse_message('{"type": "gamepad", "axes": ' + axes + "}")["type"] == "gamepad"


def test_static_files_are_found():
    d = static_dir()
    assert (d / "page.js").is_file()
    assert 'allow="gamepad' in (d / "participant.html").read_text()


# --------------------------------------------------------------------------- presence
def test_the_role_goes_with_the_token_not_with_who_came_first():
    changes = []
    p = Presence(lambda away, why: changes.append((away, tuple(why))))
    assert p.away and p.reasons() == ["page closed"]
    assert p.view_connect(1, claim=False) == "watcher"  # first, but without the token
    assert p.away
    assert p.view_connect(2, claim=True) == "participant"
    assert changes == [(False, ())]
    p.view_disconnect(2)
    assert changes[-1] == (True, ("page closed",))
    assert p.view_connect(3, claim=False) == "watcher"  # an intruder after the drop: no role
    assert p.view.participant is None and p.view.watchers == {1, 3}
    p.socket_connect(5, claim=True)
    p.visibility(5, True)
    assert changes[-1] == (True, ("page closed", "tab hidden"))  # reasons change: reported
    p.visibility(5, False)
    assert p.view_connect(4, claim=True) == "participant"  # the participant's reload
    assert not p.away
    assert p.view_connect(6, claim=True) == "participant"  # a newer tab with the link
    assert p.view.participant == 6 and 4 in p.view.watchers
    p.view_disconnect(6)  # the newer tab closes: the older one with the link steers again
    assert p.view.participant == 4 and p.view.watchers == {1, 3}
    assert p.socket_connect(8, claim=False) == "watcher" and p.socket.participant == 5


def test_hidden_tab_and_lost_controller_page_count_as_away():
    p = Presence(needs_websocket=True)
    p.view_connect(1, claim=True)
    assert p.reasons() == ["controller page closed"]
    p.socket_connect(7, claim=True)
    assert not p.away
    p.visibility(8, True)  # a watcher's tab: ignored
    assert not p.away
    p.visibility(7, True)
    assert p.reasons() == ["tab hidden"]
    p.visibility(7, False)
    p.socket_disconnect(7)
    assert p.reasons() == ["controller page closed"]


# --------------------------------------------------------------------------- input hub
def test_hub_takes_the_active_device_only_and_is_neutral_while_away():
    now = [10.0]
    hub = InputHub(InputConfig(device="gamepad", dead_zone=0.1, gain=2.0), clock=lambda: now[0])
    assert hub.mailbox.stale_after_s == GAMEPAD_STALE_S
    assert not hub.push(0.9, "slider")
    assert hub.push(0.55, "gamepad", 9.99)
    s = hub.read(10.0)
    # right on the stick is u_h < 0 (U_H_PER_RIGHT: the tip moves right on the screen)
    assert s.device == "gamepad" and s.u_h == pytest.approx(-2.0 * (0.55 - 0.1) / 0.9)
    assert list(hub.latency_s) == [pytest.approx(0.01)]
    hub.read(10.04)  # same value: no second latency sample
    assert len(hub.latency_s) == 1
    hub.set_away(True)
    s = hub.read(10.05)
    assert s.u_h == 0.0 and {"away", "neutral"} <= s.flags
    hub.set_away(False)
    assert not hub.push(math.nan, "gamepad", 10.06)
    s = hub.read(10.07)
    assert "nonfinite" in s.flags and s.u_h != 0.0  # the last good value stays in hand


def test_keyboard_ramps_with_the_shared_rule_and_right_is_u_h_negative():
    from hitl_app.sim.devices import keyboard_ramp

    cfg = InputConfig(
        device="keyboard", keyboard_step=1.0, keyboard_rise_per_s=2.0, keyboard_fall_per_s=4.0
    )
    dt = 0.04
    hub = InputHub(cfg, dt=dt, clock=lambda: 0.0)
    got, want, u = [], [], 0.0
    for k in range(40):  # right held 0.8 s (repeated as the page does), released, left tapped
        d = 1 if k < 20 else 0 if k < 30 else -1
        if k % 2 == 0 or k in (20, 30):
            hub.push(d, "keyboard", k * dt)
        got.append(hub.read(k * dt).u_h)
        u = keyboard_ramp(u, d, dt, full_scale=1.0, rise_per_s=2.0, fall_per_s=4.0)
        want.append(-u)  # right on the keyboard is u_h < 0
    assert got == pytest.approx(want, abs=1e-12)
    assert got[0] == pytest.approx(-0.08)  # a tap is a small input, not a jump
    assert got[12] == pytest.approx(-1.0) and got[19] == -1.0  # full scale after 0.5 s
    assert got[26] == 0.0 and min(got[20:30]) >= -1.0  # back to 0 within 0.25 s, no overshoot
    assert got[39] > 0.0  # left: the tip goes left
    assert hub.describe()["keyboard_rise_per_s"] == 2.0


def test_keyboard_is_clamped_and_a_silent_key_is_released():
    now = [0.0]
    cfg = InputConfig(device="keyboard", keyboard_step=7.0, keyboard_rise_per_s=100.0, u_max=5.0)
    hub = InputHub(cfg, dt=0.04, clock=lambda: now[0])
    hub.push(40, "keyboard", 0.0)  # any positive reading is "right"
    s = hub.read(0.04)
    assert s.u_h == -4.0 and "clamped" not in s.flags
    s = hub.read(0.08)
    assert s.u_h == -5.0 and "clamped" in s.flags
    # no repeat for longer than KEYBOARD_STALE_S (a lost keyup): the key counts as released
    s = hub.read(0.7)
    assert "stale" in s.flags and "neutral" not in s.flags  # ramping down, not yet 0
    for k in range(60):  # from 7 at 4 per s
        s = hub.read(0.74 + 0.04 * k)
    assert s.u_h == 0.0 and "neutral" in s.flags


def test_a_key_held_at_full_scale_is_at_the_keyboards_end_stop():
    # the estimator leaves end-stop samples out: a key held at full scale says only "more"
    hub = InputHub(InputConfig(device="keyboard", keyboard_step=1.0), dt=0.04, clock=lambda: 0.0)
    flags = []
    for k in range(1, 20):  # held (the page repeats it)
        hub.push(1, "keyboard", 0.04 * k)
        flags.append(hub.read(0.04 * k).flags)
    assert "clamped" not in flags[0] and "clamped" in flags[-1]


# --------------------------------------------------------------------------- page server
def test_side_server_checks_origin_and_token_and_closes_only_the_malformed_socket():
    got, bad, roles = [], [], []
    side: PageServer

    async def main():
        nonlocal side
        guard = Guard(
            "page server",
            bind="127.0.0.1",
            tokens={"tok": "participant"},
            port=lambda: side.port,
            cookie=True,
            public=PageServer.is_public,
        )
        side = PageServer(
            viser_port=lambda: 1234,
            guard=guard,
            on_connect=lambda cid, role: roles.append(role) or "participant",
            on_disconnect=lambda cid: None,
            on_message=lambda cid, msg, t: got.append((cid, msg)),
            on_malformed=lambda cid, why: bad.append((cid, why)),
            view_path="/tok/",
        )
        port = await side.start("127.0.0.1", 0)
        origin = f"http://127.0.0.1:{port}"
        url = f"ws://127.0.0.1:{port}/tok/ws"
        for u, o in ((url, "http://evil.example"), (f"ws://127.0.0.1:{port}/ws", origin)):
            with pytest.raises(websockets.exceptions.InvalidStatus) as err:
                async with websockets.connect(u, origin=o):
                    pass
            assert err.value.response.status_code == 403
        cookie = {"Cookie": f"hitl-{port}=tok"}  # what the page's URL set
        async with websockets.connect(
            f"ws://127.0.0.1:{port}/ws", origin=origin, additional_headers=cookie
        ) as good:
            async with websockets.connect(url, origin=origin) as rogue:
                await rogue.send("{not json")
                with pytest.raises(websockets.exceptions.ConnectionClosed) as err:
                    await asyncio.wait_for(rogue.recv(), 5)
                assert err.value.rcvd.code == 1008
            await good.send(json.dumps({"type": "gamepad", "axes": [0.25]}))
            await asyncio.sleep(0.1)
            assert len(side.connections) == 1  # the good socket is still open

        async def get(path: str, host: str, cookie: str = "") -> str:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            extra = f"Cookie: {cookie}\r\n" if cookie else ""
            writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n".encode())
            body = (await reader.read()).decode()
            writer.close()
            return body

        here = f"127.0.0.1:{port}"
        out = {
            "config": await get("/config.json", here, f"hitl-{port}=tok"),
            "config_no_token": await get("/config.json", here),
            "page": await get("/tok/", here),
            "page_no_token": await get("/", here),
            "script": await get("/page.js", here),
            "rebound": await get("/tok/", f"evil.example:{port}"),
        }
        await side.stop()
        return out

    out = asyncio.run(main())
    assert '"viser_port": 1234' in out["config"] and '"view_path": "/tok/"' in out["config"]
    assert out["config_no_token"].startswith("HTTP/1.1 403")
    assert out["page"].startswith("HTTP/1.1 200") and "Set-Cookie: hitl-" in out["page"]
    assert "HttpOnly; SameSite=Strict" in out["page"]
    assert out["page_no_token"].startswith("HTTP/1.1 403")
    assert out["script"].startswith("HTTP/1.1 200")
    assert out["rebound"].startswith("HTTP/1.1 403") and "evil.example" in out["rebound"]
    assert roles == ["participant", "participant"]
    assert bad and bad[0][1] == "not valid JSON"
    assert got and got[-1][1]["axes"] == [0.25]


# --------------------------------------------------------------------------- study runner
def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.glob("*.mcap")}


def test_serve_study_option_names_a_study_or_stays_an_id(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_STUDY)
    assert resolve_study("quick-study").id == "quick-study"
    assert resolve_study(str(path)).id == "tiny"
    assert resolve_study("adhoc") is None and resolve_study("") is None
    with pytest.raises(ConfigError, match="no such study file"):
        resolve_study(str(tmp_path / "typo.toml"))
    app = ServeApp(ServeOptions(study=str(path), sessions_dir=tmp_path / "s"))
    assert app.study.id == "tiny" and app.default_settings().study == "adhoc"
    assert app._study_defaults() == {"study_choice": FILE_CHOICE, "study_file": str(path)}
    app = ServeApp(ServeOptions(study="quick-study", sessions_dir=tmp_path / "s"))
    assert app._study_defaults() == {"study_choice": "quick-study"}
    app = ServeApp(ServeOptions(study="my-id", sessions_dir=tmp_path / "s"))
    assert app.study is None and app.default_settings().study == "my-id"
    assert format_left(59.2) == "1:00" and format_left(0.0) == "0:00"


def test_study_runner_assigns_runs_and_resumes_without_overwriting(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_STUDY)
    root = tmp_path / "sessions"
    r = StudyRunner.assign(StudyRequest(str(path), simulated=True), root)
    plan = r.plan
    assert r.folder == root / "tiny" and plan.participant == "P001" and plan.pilot
    assert [r.label(s) for s in plan.steps] == ["Practice", "Trial 1 of 2", "Break", "Trial 2 of 2"]
    practice, first, brk, second = plan.steps
    cfg, args = r.session_args(practice)
    meta = args["extra_metadata"]
    assert args["sessions_dir"] == root / "tiny" and args["ids"].session == "01"
    assert meta["condition_order"] == ",".join(plan.order) and meta["order_row"] == "0"
    assert meta["practice"] == "true" and meta["pilot"] == "true" and meta["label"] == "Practice"
    assert cfg.scenario.duration_s == 2.0 and cfg.live.countdown_s == 0
    assert r.next_step() == practice and "Condition order" in r.markdown()

    # the practice completes; the first trial is aborted by the experimenter
    run_step(plan, practice, r.folder)
    cfg, args = r.session_args(first)
    with SessionLogWriter.create(
        args["sessions_dir"],
        args["ids"],
        config=cfg,
        extra_metadata=args["extra_metadata"],
        fsync=False,
    ) as w:
        w.log("/plant/state", 0.0, {"tick": 0, "x": [0.0, 0.0, 0.0], "s": 0.0})
        aborted = w.path
        w.close(reason="aborted by the experimenter")
    r.refresh()
    assert r.status(practice) == "done" and r.status(first) == "redo" and r.next_step() == first
    assert "(stopped)" in r.markdown() and aborted.name in r.markdown()
    before = _digest(r.folder)

    # serve restarts: the same participant id resumes where they stopped
    r2 = StudyRunner.assign(StudyRequest(str(path), "P001", simulated=True), root)
    assert r2.plan.resumed and r2.plan.order == plan.order and r2.plan.row == plan.row
    assert r2.next_step() == first
    redo = run_step(r2.plan, first, r2.folder)
    assert redo.name == aborted.name.replace(".mcap", "-2.mcap")
    r2.refresh()
    assert r2.next_step() == brk  # the break before a trial never started
    r2.hold(brk)
    assert r2.next_step() == second and r2.status(brk) == "held"
    run_step(r2.plan, second, r2.folder)
    r2.refresh()
    assert r2.next_step() is None and "complete" in r2.markdown()
    after = _digest(r2.folder)
    assert {k: after[k] for k in before} == before and len(after) == 4
    ends = {
        p.name: read_session(p, metadata_only=True).end["reason"] for p in r2.folder.glob("*.mcap")
    }
    assert ends[aborted.name] == "aborted by the experimenter"
    assert sorted(ends.values()).count("completed") == 3
    # the next participant is a person (the pilot left no mark on the balance): once they
    # have a log, the simulated participant cannot resume them
    r3 = StudyRunner.assign(StudyRequest(str(path)), root)
    assert r3.plan.participant == "P002" and not r3.plan.pilot and r3.plan.row == 0
    assert r3.plan.index == 1 and not r3.simulated
    crashed = run_step(r3.plan, r3.plan.steps[0], r3.folder)
    with pytest.raises(ConfigError, match="no pilot"):
        StudyRunner.assign(StudyRequest(str(path), "P002", simulated=True), root)
    # serve killed mid-practice: a log without its end record; resume redoes the practice
    data = crashed.read_bytes()
    crashed.write_bytes(data[: int(len(data) * 0.6)])
    r4 = StudyRunner.assign(StudyRequest(str(path), "P002"), root)
    assert r4.plan.resumed and r4.next_step() == r4.plan.steps[0]
    assert r4.status(r4.plan.steps[0]) == "redo" and "(crashed)" in r4.markdown()


def test_console_shows_any_browser_value_without_failing():
    from hitl_app.serve.display import shown as _shown

    assert [_shown(v) for v in (0.25, -1, 10**400, float("nan"), True, "x", None, [1])] == [
        "+0.25", "-1.00", "bad", "bad", "bad", "bad", "bad", "bad",
    ]  # fmt: skip


def test_a_big_study_plans_in_linear_time_and_absurd_sizes_are_refused(tmp_path):
    import time

    big = TINY_STUDY.replace(
        "duration_s = 3.0\nlaps = 1", "duration_s = 3.0\nlaps = 1\ntrials = 249"
    )
    big = big.replace("[breaks]\n", '[breaks]\nbetween = "trials"\n')
    assert big != TINY_STUDY
    path = tmp_path / "big.toml"
    path.write_text(big)
    t0 = time.perf_counter()
    r = StudyRunner.assign(StudyRequest(str(path), simulated=True), tmp_path / "s")
    text = r.markdown()
    took = time.perf_counter() - t0
    assert len(r.plan.trials) == 499 and len(r.plan.steps) > 990
    assert text.count("\n") > 990 and "Trial 498 of 498" in text
    assert took < 0.5, took  # 30 ms here; it was cubic: 1.9 s for this size, 137 s at 6,005
    path.write_text(big.replace("trials = 249", "trials = 250"))
    with pytest.raises(ConfigError, match="at most 500 per participant"):
        StudyRunner.assign(StudyRequest(str(path), simulated=True), tmp_path / "s")


def test_road_lines_are_bands_of_their_width():
    """The road's lines are thin meshes (gui.participant._band): quads of the line's width
    centred on the polyline, every other one for a dashed line."""
    from hitl_app.gui.participant import _band

    pts = np.stack([np.linspace(0.0, 10.0, 41), np.zeros(41)], axis=1)  # along +x
    v, f = _band(pts, 0.16, 0.01)
    assert v.shape == (40 * 4, 3) and f.shape == (40 * 2, 3)
    assert np.allclose(np.abs(v[:, 1]), 0.08) and np.allclose(v[:, 2], 0.01)
    assert v[:, 0].min() == 0.0 and v[:, 0].max() == 10.0 and f.max() == len(v) - 1
    dashed, _ = _band(pts, 0.07, 0.0, every=3, dash=True)
    assert len(dashed) == 4 * len(range(0, 13, 2))  # 14 points, 13 pieces, every other one
    # a bend: the band stays the line's width across the polyline's direction
    a = np.linspace(0, np.pi / 2, 50)
    arc = np.stack([5 * np.cos(a), 5 * np.sin(a)], axis=1)
    va, _ = _band(arc, 0.2, 0.0)
    r = np.hypot(va[:, 0], va[:, 1])
    assert np.allclose(np.sort(np.unique(np.round(r, 3)))[[0, -1]], [4.9, 5.1], atol=2e-3)


def test_a_released_key_is_not_lost_input_but_a_held_key_that_goes_silent_is():
    """The page sends a key's release at once and repeats only held keys: silence after a
    release is the keys at rest (no ``stale``, no "input lost" event); a held key whose
    repeats stop reads as stale, and the session logs "input lost" once, then "input back"."""
    from hitl_app.session.runtime import SessionWatch

    class Rec:
        def __init__(self):
            self.events = []

        def event(self, t, message, level="info"):
            self.events.append(message)

    dt = 0.04
    hub = InputHub(InputConfig(device="keyboard"), dt=dt, clock=lambda: 0.0)
    rec = Rec()
    watch = SessionWatch(rec, road_width=3.5)
    flags = []
    for k in range(200):  # press at 0, release at 0.4 s, 4 s of silence, press again
        t = k * dt
        if k < 10 and k % 3 == 0:
            hub.push(1, "keyboard", t, seq=1)
        elif k == 10:
            hub.push(0, "keyboard", t, seq=2)
        elif k == 110:
            hub.push(1, "keyboard", t, seq=3)  # held, and its repeats never come
        smp = hub.read(t)
        watch.input(t, smp)
        flags.append(smp.flags)
    assert not any("stale" in f for f in flags[:110])  # 4 s of rest: never stale
    assert "stale" in flags[110 + 13]  # a held key silent for 0.5 s
    assert [e.split(":")[0] for e in rec.events] == ["input lost"]
    assert hub.taken == (3, 0.0)  # the newest change taken in, and after how long
