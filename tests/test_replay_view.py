"""The replay view without a browser: the player's clock, the recording read from a log, the
what-if overlay, the page's commands, the guard in front of both servers, the CLI's errors."""

from __future__ import annotations

import asyncio
import http.client
import json
import subprocess
import sys

import numpy as np
import pytest
from replay_fixtures import offroad_log

from hitl_app.errors import LogFormatError, MalformedMessage
from hitl_app.gui.playback import Player, Recording
from hitl_app.gui.replay_view import ReplayView, page_data, parse_command
from hitl_app.log.reader import read_session
from hitl_app.session.replay import replay_session
from hitl_app.sim.plant import world_pose


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return offroad_log(tmp_path_factory.mktemp("replay"))


@pytest.fixture(scope="module")
def rec(log):
    return Recording.read(log)


# --------------------------------------------------------------------------- the player
def test_the_player_steps_over_the_logged_ticks_at_its_speed_and_stops_at_the_end():
    ticks = np.array([0, 1, 2, 3, 4, 10, 11, 12])  # a damaged log: ticks 5..9 are lost
    p = Player(ticks * 0.04, ticks)
    assert (p.i, p.playing, p.speed) == (0, False, 1.0)
    assert not p.advance(1.0)  # paused: nothing moves
    p.play()
    assert p.advance(0.04) and p.state()["k"] == 1  # 1x: one tick per 40 ms of wall time
    p.set_speed(2.0)
    p.advance(0.04)
    assert p.state()["k"] == 3  # 2x: two ticks
    p.advance(0.04)  # t = 0.2 s lies in the gap: the last tick before it is shown
    assert p.state()["k"] == 4
    p.advance(0.2)  # t = 0.6: tick 10 (0.4 s) is the last at or before it... and 11 is not
    assert p.state()["k"] == 12 and not p.playing  # (0.6 > 0.48: the end) it stopped there
    p.play()  # at the end, play starts over
    assert p.i == 0 and p.playing
    p.set_speed(0.25)
    moved = [p.advance(0.04) for _ in range(4)]
    assert moved == [False, False, False, True] and p.state()["k"] == 1  # 4 frames a tick
    p.set_speed(100.0)
    assert p.speed == 8.0
    p.set_speed(0.01)
    assert p.speed == 0.25
    with pytest.raises(ValueError):
        p.set_speed(float("nan"))
    p.seek_tick(7)  # in the gap: the tick before it
    assert p.state()["k"] == 4 and p.position == pytest.approx(0.16)
    p.seek_tick(-5)
    assert p.state()["k"] == 0
    p.seek_time(0.45)
    assert p.state()["k"] == 11
    p.play()
    p.step(-2)  # a step pauses
    assert p.state()["k"] == 4 and not p.playing
    p.step(100)
    assert p.state()["k"] == 12


# --------------------------------------------------------------------------- the recording
def test_the_recording_draws_the_logged_poses_and_marks_the_off_road_moments(log, rec):
    data = read_session(log)
    S, R = data.messages["/plant/state"], data.messages["/track/reference"]
    C = data.messages["/control"]
    assert len(rec) == len(S) == 300 and rec.ticks.tolist() == [m["tick"] for m in S]
    for i in (0, 77, 299):  # the scene's pose of a row is the session's /track/reference
        snap = rec.snapshot(i)
        assert snap.k == S[i]["tick"] and list(snap.x) == S[i]["x"]
        assert list(snap.vehicle) == R[i]["vehicle"] and list(snap.tip) == R[i]["tip"]
        assert list(snap.reference) == R[i]["manipulator_ref"]
        r = rec.readout(i)
        assert (r["d_m"], r["u_h"], r["u_a"]) == (S[i]["x"][0], C[i]["u_h"], C[i]["u_a"])
        assert r["input"] == data.messages["/input/raw"][i]["device"] == "simulated"
    off = np.abs(np.array([m["x"][1] for m in S])) > 0.5  # half the 1 m road
    assert rec.off_road.tolist() == off.tolist() and 20 < off.sum() < 60
    first = int(np.argmax(off))
    assert rec.snapshot(first).off_road and not rec.snapshot(first - 1).off_road
    kinds = [(e["kind"], e["tick"]) for e in rec.events]
    assert ("off road", S[first]["tick"]) in kinds  # the logged event, at its tick
    designs = [m for m in data.messages["/design"] if m["accepted"]]
    assert [("design", m["tick_applied"]) for m in designs] == [
        k for k in kinds if k[0] == "design"
    ]
    d = page_data(rec)
    t0, t1 = d["off_road"][0]
    assert t0 == pytest.approx(first * 0.04) and t1 > t0
    assert d["columns"]["d_m"][first] == pytest.approx(S[first]["x"][0], rel=1e-4)
    assert [p["title"] for p in d["plots"]][:3] == [
        "vehicle to road centre d_v [m]",
        "deviation and inputs", "K_h_hat (solid) vs K_a (dashed)",
    ]  # fmt: skip
    # a headless log has no eigenvalues or timing: those plots say so (no series)
    assert {p["title"]: len(p["series"]) for p in d["plots"]}["loop timing [ms]"] == 0


WHATIF = ["game.Q_g=[200, 1, 3]"]  # d_m weighted more in the global objective


def test_the_whatif_overlay_is_replay_sessions_rerun(log, rec):
    wrec = Recording.read(log, WHATIF)
    wi = wrec.whatif
    r = replay_session(log, WHATIF)
    assert r.tick.tolist() == list(range(300))  # every row has its re-run
    np.testing.assert_array_equal(wi["K_a"], r.K_a)
    np.testing.assert_array_equal(wi["K_h_hat"], r.K_h_hat)
    np.testing.assert_array_equal(wi["x"], r.whatif["x"])
    np.testing.assert_array_equal(wi["u_h"], r.whatif["u_h"])
    np.testing.assert_array_equal(wi["u_a"], r.whatif["u_a"])
    assert np.max(np.abs(wi["K_a"] - rec.K_a)) > 1.0  # its automation is another one
    # the tip it would have produced: where the re-run's state puts it on the road
    for i in (0, 200, 299):
        assert wi["tip"][i].tolist() == list(world_pose(rec.track, rec.s[i], r.whatif["x"][i]).tip)
    assert np.max(np.hypot(*(wi["tip"] - [rec.snapshot(i).tip for i in range(300)]).T)) > 0.1
    d = page_data(wrec)
    keys = [s["key"] for p in d["plots"] for s in p["series"]]
    assert {"d_m~", "u_a~", "K_a0~", "K_h_hat0~"} <= set(keys)  # drawn beside the logged
    assert d["whatif"]["rmse"] == pytest.approx(r.summary()["whatif"]["rmse"])


def test_the_page_commands_are_checked():
    assert parse_command('{"type": "seek", "t": 3.5}')["t"] == 3.5
    assert parse_command('{"type": "step", "n": -25}')["n"] == -25
    for bad in (
        "[]", "{}", '{"type": "jump"}', '{"type": "speed"}', '{"type": "speed", "value": "2"}',
        '{"type": "seek"}', '{"type": "seek", "t": 1, "tick": 2}', '{"type": "step", "n": 0.5}',
        '{"type": "step", "n": 1e9}', "x" * 5000, b"{}",
    ):  # fmt: skip
        with pytest.raises(MalformedMessage):
            parse_command(bad)


def _get(port: int, path: str, cookie: str = "", host: str = "127.0.0.1"):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    c.request(
        "GET", path, headers={"Host": f"{host}:{port}", **({"Cookie": cookie} if cookie else {})}
    )
    r = c.getresponse()
    return r.status, r.read(), r.getheader("Set-Cookie") or ""


def test_the_view_serves_behind_the_token_and_its_commands_move_the_scene(rec):
    async def main():
        view = ReplayView(rec)
        url = await view.start()
        try:
            port = view.side.port
            tok = view.token
            assert url == f"http://localhost:{port}/{tok}/"
            out = {
                "no token": await asyncio.to_thread(_get, port, "/"),
                "data, no token": await asyncio.to_thread(_get, port, "/replay.json"),
                "page": await asyncio.to_thread(_get, port, f"/{tok}/"),
                "other host": await asyncio.to_thread(_get, port, f"/{tok}/", "", "evil.example"),
                "scene, no token": await asyncio.to_thread(_get, view.server.get_port(), "/"),
            }
            cookie = out["page"][2].split(";")[0]
            out["data"] = await asyncio.to_thread(_get, port, "/replay.json", cookie)
            frames = view.frames
            view.command({"type": "seek", "tick": 150})
            view.command({"type": "speed", "value": 4})
            view.command({"type": "play"})
            await asyncio.sleep(0.5)  # about 2 s of session time at 4x
            state = view.player.state()
            return out, frames, view.frames, state, view.scene.marker.position
        finally:
            await view.stop()

    out, f0, f1, state, marker = asyncio.run(main())
    assert out["no token"][0] == 403 and out["data, no token"][0] == 403
    assert out["other host"][0] == 403 and out["scene, no token"][0] == 403
    assert out["page"][0] == 200 and b"replay.js" in out["page"][1]
    assert out["data"][0] == 200 and json.loads(out["data"][1])["ticks"] == 300
    assert state["playing"] and state["speed"] == 4.0 and 175 < state["k"] < 230
    assert f1 - f0 >= 5  # frames drawn as it played
    assert abs(marker[0] - state["k"]) <= 8  # the scene's tick marker is the row shown


@pytest.mark.slow  # a subprocess: the interpreter and the package's imports, 2 to 5 s
def test_view_of_a_file_that_is_no_log_is_one_line(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a log")
    with pytest.raises(LogFormatError):
        Recording.read(bad)
    out = subprocess.run(
        [sys.executable, "-m", "hitl_app", "replay", str(bad), "--view"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and "not an MCAP file" in out.stderr


@pytest.mark.slow  # serve's servers start: 2 to 4 s
def test_the_consoles_watch_serves_the_chosen_log(log, tmp_path):
    from conftest import wait_for

    from hitl_app.serve.app import ServeApp, ServeOptions

    folder = tmp_path / "sessions"
    (folder / "replay").mkdir(parents=True)
    (folder / "replay" / log.name).write_bytes(log.read_bytes())
    opts = ServeOptions(port=0, console_port=0, page_port=0, sessions_dir=folder,
                        autostart=False, in_process=True)  # fmt: skip
    app = ServeApp(opts)
    th = app.run_in_thread()
    try:
        w = app.console.watching
        assert w.choice.options == (f"replay/{log.name}",)
        w.choice.value = f"replay/{log.name}"
        w.clicked()
        wait_for(lambda: app.watching.view is not None, what="the replay view")
        view = app.watching.view
        wait_for(lambda: view.url in w.link.content, what="the link in the console")
        assert 'target="_blank"' in w.link.content and "participant P07" in w.link.content
        port, tok = view.side.port, view.token
        assert _get(port, f"/{tok}/")[0] == 200 and _get(port, "/")[0] == 403
        assert tok not in app.tokens.values()  # a token of its own
        app.call(app.console.actions.unwatch)
        wait_for(lambda: app.watching.view is None and "closed" in w.link.content, what="closed")
    finally:
        app.stop_threadsafe("test done")
        th.join(15)
