"""The display latency of a live session: the page's samples become ``/display`` records and
the ``hitl_app.display`` metadata record, read back by the one reader and by the summary."""

from __future__ import annotations

import asyncio

import pytest
from mcap.reader import make_reader

from hitl_app.config import InputConfig, load_preset
from hitl_app.log.paths import SessionIds
from hitl_app.log.reader import read_session
from hitl_app.session.display import DisplayLatency
from hitl_app.session.loop import FakeClock
from hitl_app.session.runtime import LiveSession
from hitl_app.session.steering import InputHub


def test_a_sample_becomes_its_stages_and_input_to_tick_spans_the_two_clocks():
    d = DisplayLatency()
    d.taken(5, 40, 0.012)  # tick 40 took input 5 in, 12 ms after its arrival
    out = d.report(
        [[5, 40, 1.0, 70.0, 95.0], [6, 41, 0.0, 50.0, 40.0], [7, 41, "x", 1, 2], [8, 1, 2]],
        fps=31.5, renderer="ANGLE (SwiftShader)", rtt_ms=4.0,
    )  # fmt: skip
    assert len(out) == 1  # drawn before received, a string, a short list: dropped
    r = out[0]
    assert r["tick"] == 40 and r["tick_drawn"] == 40 and r["seq"] == 5
    # page delay 1 ms + half the round trip 2 ms + arrival to tick 12 ms
    assert r["input_to_tick"] == pytest.approx(15.0)
    assert r["input_to_received"] == 70.0 and r["input_to_drawn"] == 95.0
    # a seq no tick read (made before the start, or superseded within a tick): left out
    assert d.report([[9, 44, 0.0, 60.0, 8000.0]]) == []
    d.taken(10, 50, 0.004)
    d.report([[10, 50, 0.0, 55.0, 80.0]])
    meta = d.metadata()
    assert meta["samples"] == "2" and meta["renderer"] == "ANGLE (SwiftShader)"
    assert meta["input_to_drawn_ms_max"] == "95.0" and meta["frames_per_s"] == "31.5"
    assert float(meta["input_to_drawn_ms_p50"]) == pytest.approx(87.5)
    assert meta["inputs"] == "2" and meta["status"] == "ok"


def test_a_failed_measurement_says_so_in_the_record():
    # no report from the page at all (no page, no probe, its socket down)
    empty = DisplayLatency().metadata()
    assert empty["samples"] == "0" and empty["input_to_drawn_ms_p95"] == "nan"
    assert empty["status"].startswith("failed: the page sent no display report")
    # the page reported, the session took 12 inputs in, none came back drawn
    d = DisplayLatency()
    for i in range(12):
        d.taken(100 + i, 10 * i, 0.01)
    d.report([], fps=8.0, renderer="llvmpipe")
    meta = d.metadata()
    assert meta["samples"] == "0" and meta["inputs"] == "12" and meta["reports"] == "1"
    assert (
        meta["status"] == "failed: none of the 12 inputs the session took in came back"
        " drawn (1 reports from the page)"
    )
    d.report([[100 + i, 10 * i, 0.1, 40.0, 60.0] for i in range(5)])  # 5 of 12
    assert d.metadata()["status"].startswith("partial: 5 of the 12 inputs")
    d.report([[106, 60, 0.1, 40.0, 60.0]])  # 6 of 12: half
    assert d.metadata()["status"] == "ok"
    # a page that reported while the participant made no input: nothing to measure
    idle = DisplayLatency()
    idle.report([], fps=30.0)
    assert idle.metadata()["status"].startswith("no input")


def test_the_input_the_first_tick_finds_waiting_is_carried_not_measured():
    from types import SimpleNamespace

    d = DisplayLatency()
    src = SimpleNamespace(taken=(7, 3.0))  # arrived 3 s before the first read: the countdown
    assert d.take(src, 0) == 7  # the marker carries it: the page learns it was taken in
    assert d.report([[7, 0, 0.1, 3100.0, 3120.0]]) == [] and d.inputs == 0
    src.taken = (8, 0.02)
    assert d.take(src, 1) == 8 and d.take(src, 2) == 8
    assert [r["seq"] for r in d.report([[8, 1, 0.1, 40.0, 60.0]])] == [8] and d.inputs == 1


def test_input_that_arrived_without_its_stamp_is_not_called_no_input():
    """A slider session whose changes all reached the hub without their seq (the page lost
    the numbers) steered: its status says the changes were unstamped, never "no input"."""
    hub = InputHub(InputConfig(device="slider"), clock=lambda: 0.0)
    d = DisplayLatency()
    hub.push(0.0, "slider", 0.0)  # the value there before the start: no change
    hub.push(0.0, "slider", 0.01)  # a repeat: no change
    d.take(hub, 0)
    for i in range(1, 31):  # 30 changes, none numbered, and a pad's polls (not the device)
        hub.push(0.02 * i, "slider", 0.02 * i)
        hub.push(0.5 * (i % 2), "gamepad", 0.02 * i)
        hub.read(0.02 * i + 0.005)
        d.take(hub, i)
    d.report([], fps=30.0)
    meta = d.metadata()
    assert hub.unstamped == 30 and meta["unstamped"] == "30" and meta["inputs"] == "0"
    assert meta["status"] == (
        "failed: the session took in no stamped input change; 30 input changes arrived"
        " without their display stamp (seq), not measured"
    )
    # numbered changes measured, a few without: partial, not ok
    hub.push(0.9, "slider", 0.7, seq=41)
    hub.read(0.71)
    d.take(hub, 40)
    d.report([[41, 40, 0.1, 30.0, 50.0]])
    assert d.metadata()["status"].startswith("partial: 1 of the 1 stamped inputs came back")
    # only numbered changes: ok; a session with no change at all: no input
    hub2, d2 = InputHub(InputConfig(device="slider"), clock=lambda: 0.0), DisplayLatency()
    d2.take(hub2, 0)
    for i in range(1, 4):
        hub2.push(0.1 * i, "slider", 0.02 * i, seq=i)
        hub2.read(0.02 * i + 0.005)
        d2.take(hub2, i)
    d2.report([[i, i, 0.1, 30.0, 50.0] for i in range(1, 4)])
    assert hub2.unstamped == 0 and d2.metadata()["status"] == "ok"


def test_a_session_s_start_never_tells_the_page_the_last_session_s_device():
    """Every page message carries the page's whole state, the device with it. At a session's
    start the display drew the new slider range before the new device, so the page got the
    last session's device ("none") between two "slider"s: the slider, shown and pressed,
    was hidden under the press and the drag was dead for the whole session (no slider input,
    display status "no input"; the robot's slider runs after other sessions)."""
    from types import SimpleNamespace

    import viser

    from hitl_app.gui.participant import ParticipantView
    from hitl_app.serve.display import Display
    from hitl_app.serve.state import Phase, ServeState
    from hitl_app.sim.track import build_track

    cfg = load_preset("paper")
    track = build_track(cfg.scenario, cfg.seed)
    sent: list[dict] = []
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = ParticipantView(server, is_participant=lambda cid: True, on_page=sent.append)
        console = SimpleNamespace(
            history=SimpleNamespace(clear=lambda: None),
            refresh_sessions=lambda: None,
            set_state=lambda t: None,
        )
        disp = Display(
            ServeState, participant=view, console=console, presence=None, sockets={},
            report=lambda t: None,
        )  # fmt: skip

        def session():
            return SimpleNamespace(track=track, duration_s=20.0, config=cfg,
                                   snapshot=SimpleNamespace(state="running"))  # fmt: skip

        runs = [("keyboard", session()), ("slider", session()), ("gamepad", session())]
        for n, (device, s) in enumerate(runs):
            disp._draw_state(ServeState(phase=Phase.ENDED, device="none", ended=n))
            del sent[:]
            disp._draw_state(ServeState(phase=Phase.RUNNING, session=s, device=device,
                                        label=f"Trial {n + 1}", ended=n))  # fmt: skip
            pages = [m for m in sent if m.get("type") == "page"]
            assert pages and [m["device"] for m in pages] == [device] * len(pages), pages
    finally:
        server.stop()


def test_a_live_session_logs_display_records_and_its_summary(tmp_path):
    cfg = load_preset("paper")
    clock = FakeClock()
    hub = InputHub(InputConfig(device="keyboard"), clock=clock.now, dt=cfg.dt)
    session = LiveSession(
        cfg, source=hub, sessions_dir=tmp_path, ids=SessionIds(participant="P03"),
        duration_s=2.0, clock=clock,
    )  # fmt: skip
    snaps = []
    session.on_tick = snaps.append
    # a press and its release (seq 1, 2), each arriving 10 ms before a tick
    clock.call_at(0.51, lambda: hub.push(1, "keyboard", 0.51, seq=1))
    clock.call_at(1.03, lambda: hub.push(0, "keyboard", 1.03, seq=2))
    # the page's report at 1.5 s: both inputs drawn
    clock.call_at(
        1.5,
        lambda: session.display_report(
            [[1, 13, 0.2, 60.0, 75.0], [2, 25, 0.1, 58.0, 90.0]], 30.0, "llvmpipe", 3.0
        ),
    )
    result = asyncio.run(session.run())
    assert result.reason == "completed"
    seqs = [s.input_seq for s in snaps]
    first = {q: seqs.index(q) for q in (1, 2)}
    assert seqs[: first[1]] == [-1] * first[1]  # the marker carries the newest input taken in
    data = read_session(result.path)
    rec = data.messages["/display"]
    assert [r["seq"] for r in rec] == [1, 2]
    assert [r["tick"] for r in rec] == [first[1], first[2]]
    for r in rec:  # 10 ms from arrival to the tick's read
        assert r["arrival_to_tick"] == pytest.approx(10.0, abs=1e-6)
        assert r["input_to_tick"] == pytest.approx(r["input_to_sent"] + 1.5 + 10.0, abs=1e-6)
    meta = data.metadata
    assert meta["display.samples"] == "2" and meta["display.renderer"] == "llvmpipe"
    assert meta["display.inputs"] == "2" and meta["display.status"] == "ok"
    assert meta["display.input_to_drawn_ms_max"] == "90.0"
    assert (
        read_session(result.path, metadata_only=True).metadata["display.input_to_drawn_ms_max"]
        == "90.0"
    )
    # the standard mcap reader: the channel's schema and the record
    with open(result.path, "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        names = [m.name for m in reader.iter_metadata()]
    assert "/display" in topics and "hitl_app.display" in names
    # the drawn state is the one the tick produced: the next tick's own x
    assert snaps[10].drawn_x == pytest.approx(snaps[11].x)


def test_the_page_s_display_messages_are_checked_and_a_full_report_fits():
    import json

    from hitl_app.gui.page_server import MAX_MESSAGE, MalformedMessage, parse_message

    full = {"type": "display", "samples": [[1797907757987, 123456, 12.3, 1234.5, 12345.6]] * 48,
            "fps": 12.3, "renderer": "x" * 200, "rtt_ms": 12.3}  # fmt: skip
    assert len(json.dumps(full)) < MAX_MESSAGE  # the page sends at most 48 a second
    assert parse_message(json.dumps(full))["samples"][0][0] == 1797907757987  # Date.now() on
    assert parse_message('{"type": "keys", "value": 1, "seq": 7}')["seq"] == 7
    for bad, why in (
        ('{"type": "keys", "value": 1, "seq": -1}', "'seq' must be an integer"),
        ('{"type": "gamepad", "axes": [0], "seq": true}', "'seq' must be an integer"),
        ('{"type": "display", "samples": [[1, 2, 3]]}', "5 numbers"),
        ('{"type": "display", "samples": {}}', "'samples' must be a list"),
        ('{"type": "display", "samples": [], "renderer": 3}', "'renderer' must be a string"),
    ):
        with pytest.raises(MalformedMessage, match=why):
            parse_message(bad)


def test_the_console_shows_it_live_and_warns_above_100_ms():
    from types import SimpleNamespace

    from hitl_app.serve.display import display_lines

    quick = SimpleNamespace(display_ms=[40.0 + i for i in range(20)],
                            display_info={"fps": 60.0, "renderer": "NVIDIA"})  # fmt: skip
    lines = display_lines(quick)
    assert len(lines) == 1 and "p50 50 ms" in lines[0] and "60 fps" in lines[0]
    assert "NVIDIA" in lines[0]
    slow = SimpleNamespace(display_ms=[80.0] * 10 + [300.0] * 10, display_info={"fps": 5.0})
    assert "warning" in display_lines(slow)[-1] and "p95 300 ms > 100 ms" in display_lines(slow)[-1]
    assert display_lines(SimpleNamespace()) == []  # nothing from the page: nothing to show


def test_study_summary_reports_it_per_participant():
    from hitl_app.study.summary import participants_csv

    row = {
        "participant": "P01",
        "pilot": False,
        "condition": "adaptive",
        "practice": False,
        "crashed": False,
        "end_reason": "completed",
        "rmse_m": 0.1,
        "display_p95_ms": 80.0,
        "display_max_ms": 120.0,
        "display_samples": 300.0,
        "display_renderer": "Mesa",
        "display_status": "ok",
    }
    rows = [row, {**row, "display_p95_ms": 95.0, "display_max_ms": 110.0},
            {**row, "display_p95_ms": None, "display_max_ms": None, "display_samples": 0.0,
             "display_status": "failed: none of the 40 inputs ..."}]  # fmt: skip
    text = participants_csv(rows, ("rmse_m",), {})
    head, line = text.strip().splitlines()
    cells = dict(zip(head.split(","), line.split(","), strict=True))
    assert cells["display_p95_ms"] == "95.0" and cells["display_max_ms"] == "120.0"  # worst
    assert cells["display_samples"] == "600" and cells["display_renderer"] == "Mesa"
    assert cells["display_failed"] == "1" and cells["trials"] == "3"
