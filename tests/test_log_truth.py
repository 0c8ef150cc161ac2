"""Summary, replay and the console tell the truth about each log: a study in progress, how a
log ended, whole ticks in every chunk."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from hitl_app.cli import main
from hitl_app.config import load_preset
from hitl_app.log.listing import describe_log
from hitl_app.log.meaning import END_KINDS, end_kind
from hitl_app.log.paths import SessionIds
from hitl_app.log.reader import read_session
from hitl_app.log.recover import recover_session
from hitl_app.log.writer import SessionLogWriter
from hitl_app.session.loop import FakeClock
from hitl_app.session.runtime import LiveSession
from hitl_app.study import assign_participant, study_folder
from hitl_app.study.config import validate_study
from hitl_app.study.summary import StudySummaryError, summarize_study


def _live(tmp_path: Path, *, duration: float, stop_at: float | None = None, reason: str = ""):
    clock = FakeClock()
    s = LiveSession(
        load_preset("paper"),
        source="sim",
        sessions_dir=tmp_path,
        ids=SessionIds(participant="P03", condition="adaptive"),
        duration_s=duration,
        clock=clock,
    )
    if stop_at is not None:
        clock.call_at(stop_at, lambda: s.stop(reason))
    return asyncio.run(s.run())


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> Path:
    """A 4 s session stopped by SIGINT after 2 s (50 ticks)."""
    return _live(tmp_path_factory.mktemp("logs"), duration=4.0, stop_at=2.0,
                 reason="stopped by SIGINT").path  # fmt: skip


def _replay_json(path: Path, capsys) -> dict:
    assert main(["replay", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_end_kinds_of_the_reasons_the_app_writes():
    cases = {
        "completed": "completed",
        "aborted by the experimenter": "aborted",
        "stopped by SIGINT": "stopped",
        "stopped by SIGTERM": "stopped",
        "stopped: the server cancelled the session": "stopped",
        "interpreter exit": "stopped",
        "error: RuntimeError: boom": "error",
        "exception: ValueError: x": "error",
        "not started: the server opened another session": "not started",
    }
    for reason, kind in cases.items():
        assert end_kind({"reason": reason}) == kind, reason
    assert end_kind(None) == "crashed"
    assert end_kind({"reason": "recovered (crashed)", "recovered": "true"}) == "recovered"
    assert set(cases.values()) | {"crashed", "recovered"} == set(END_KINDS)


def test_a_crash_loses_whole_ticks_at_any_cut(stopped, tmp_path):
    """The writer flushes between ticks: cut anywhere, every channel of a tick survives or
    none does (the old writer flushed after a tick's /plant/state: 273 states, 272 ticks)."""
    blob = stopped.read_bytes()
    seen = set()
    for frac in np.linspace(0.2, 0.98, 14):
        cut = tmp_path / f"cut-{frac:.2f}.mcap"
        cut.write_bytes(blob[: int(len(blob) * frac)])
        data = read_session(cut)
        n = data.ticks
        seen.add(n)
        for topic in ("/control", "/estimate", "/input/raw", "/timing"):
            assert len(data.messages.get(topic, [])) == n, (frac, topic)
    assert len(seen - {0}) >= 3  # cuts in several chunks


def test_replay_json_says_how_the_log_ended_and_agrees_with_the_end_record(
    stopped, tmp_path, capsys
):
    s = _replay_json(stopped, capsys)
    assert s["ended"] == "stopped" and s["end_reason"] == "stopped by SIGINT"
    assert s["ticks"] == s["ticks_logged"] == 50 and not s["crashed"] and not s["recovered"]

    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(stopped.read_bytes()[: int(stopped.stat().st_size * 0.6)])
    c = _replay_json(crashed, capsys)
    assert c["ended"] == c["end_reason"] == "crashed" and c["crashed"] is True
    assert 10 < c["ticks"] == c["ticks_logged"] < 50

    recovered = recover_session(crashed)
    r = _replay_json(recovered, capsys)
    assert r["ended"] == "recovered" and r["end_reason"] == "recovered (crashed)"
    assert r["recovered"] is True and r["crashed"] is False
    end_ticks = int(read_session(recovered).end["ticks"])
    assert r["ticks"] == r["ticks_logged"] == end_ticks == c["ticks"]
    assert r["partial_ticks"] == []


def test_replay_names_a_partial_last_tick_of_an_old_log(stopped, tmp_path, capsys):
    """A log written before the fix: its last tick's state was flushed, the rest lost."""
    old = tmp_path / "old.mcap"
    with open(stopped, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = list(reader.iter_metadata())
        attachments = list(reader.iter_attachments())
        msgs = list(reader.iter_messages(log_time_order=True))
    last = max(json.loads(m.data)["tick"] for _, c, m in msgs if c.topic == "/plant/state")
    with open(old, "wb") as f:
        w = Writer(f)
        w.start(profile="hitl_app", library="test")
        for m in meta:
            if m.name != "hitl_app.session_end":
                w.add_metadata(m.name, dict(m.metadata))
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        ids = {}
        for cid, c in summary.channels.items():
            sc = summary.schemas[c.schema_id]
            ids[cid] = w.register_channel(
                c.topic, c.message_encoding, w.register_schema(sc.name, sc.encoding, sc.data)
            )
        for _, c, m in msgs:
            payload = json.loads(m.data)
            if payload.get("tick") == last and c.topic != "/plant/state":
                continue  # lost in the crash
            w.add_message(ids[c.id], m.log_time, m.data, m.publish_time)
        w.add_metadata("hitl_app.session_end", {"reason": "recovered (crashed)",
                       "recovered": "true", "ticks": str(last + 1)})  # fmt: skip
        w.finish()
    s = _replay_json(old, capsys)
    assert s["ticks_logged"] == last + 1 and s["ticks"] == last
    assert s["partial_ticks"] == [last]
    assert main(["replay", str(old)]) == 0
    text = capsys.readouterr().out
    assert f"{last + 1} ticks logged, {last} whole ones replayed" in text
    assert f"partial (a value lost): [{last}]" in text and "ended: recovered (crashed)" in text


def test_console_lists_participant_condition_duration_and_end(stopped, tmp_path):
    from hitl_app.gui.experimenter import ExperimenterConsole

    folder = tmp_path / "sessions"
    (folder / "study1").mkdir(parents=True)
    (folder / "study1" / stopped.name).write_bytes(stopped.read_bytes())
    (folder / "cut.mcap").write_bytes(stopped.read_bytes()[: stopped.stat().st_size // 2])
    (folder / "notes.mcap").write_text("not a log")
    info = describe_log(folder / "study1" / stopped.name)
    assert info["participant"] == "P03" and info["condition"] == "adaptive"
    assert info["duration_s"] == pytest.approx(2.0) and info["end_reason"] == "stopped by SIGINT"
    console = SimpleNamespace(sessions_dir=folder, sessions=SimpleNamespace(content=""))
    ExperimenterConsole.refresh_sessions(console)
    lines = {line.split("`")[1].rsplit("/", 1)[-1]: line for line in
             console.sessions.content.splitlines() if line.startswith("- ")}  # fmt: skip
    assert "**P03**, adaptive, 2.0 s, stopped by SIGINT" in lines[stopped.name]
    crashed = describe_log(folder / "cut.mcap")
    assert f"**P03**, adaptive, {crashed['duration_s']:.1f} s, crashed" in lines["cut.mcap"]
    assert 0 < crashed["duration_s"] < 2.0
    assert "not a readable session log (not an MCAP file" in lines["notes.mcap"]


# --------------------------------------------------------------------------- in progress
STUDY = {
    "id": "progress",
    "conditions": [{"mode": "adaptive"}, {"mode": "fixed"}],
    "practice": {"trials": 0},
    "breaks": {"duration_s": 0},
}


def _trial_log(folder: Path, plan, step, d_m: float) -> Path:
    cfg = plan.session_config(step, simulated=True)
    with SessionLogWriter.create(
        folder, plan.log_ids(step), config=cfg, fsync=False, extra_metadata=plan.metadata(step)
    ) as w:
        for k in range(25):
            w.log("/plant/state", k * 0.04, {"tick": k, "x": [d_m, 0.0, 0.0], "s": 0.0})
            w.log("/control", k * 0.04, {"tick": k, "u_h": 0.0, "u_a": 0.0, "K_a": [0, 0, 0]})
        return w.path


def test_summary_of_a_study_in_progress_reports_what_is_there(tmp_path, capsys):
    study = validate_study(STUDY)
    folder = study_folder(study, tmp_path)
    folder.mkdir(parents=True)
    plan = assign_participant(study, folder)
    first = plan.trials[0]
    _trial_log(folder, plan, first, 0.2)
    summary = summarize_study(folder, progress=False, jobs=1)
    st = json.loads((folder / "stats.json").read_text())
    assert st["compare"] is None and "study in progress" in st["note"]
    assert f"only {first.condition} has measured trials" in st["note"]
    assert st["conditions"][first.condition]["trials"] == 1
    assert st["conditions"][first.condition]["mean"]["rmse_m"] == pytest.approx(0.2)
    assert (folder / "trials.csv").read_text().count("\n") == 2  # header and the trial
    assert not (folder / "comparison.png").exists()
    assert [p.name for p in summary.files] == ["trials.csv", "participants.csv", "stats.json"]
    # the CLI: exit 0, the note, what is there
    assert main(["study", "summary", str(folder), "--jobs", "1"]) == 0
    out = capsys.readouterr().out
    assert "note: study in progress" in out and f"{first.condition}: 1 measured trial(s)" in out
    # naming both conditions: the missing one is named; a typo is still an error
    summarize_study(folder, compare=("adaptive", "fixed"), progress=False, jobs=1)
    st = json.loads((folder / "stats.json").read_text())
    other = "fixed" if first.condition == "adaptive" else "adaptive"
    assert st["compare"] is None and f"no measured trial of {other} yet" in st["note"]
    with pytest.raises(StudySummaryError, match="no condition \\['fxied'\\] in the study"):
        summarize_study(folder, compare=("adaptive", "fxied"), progress=False, jobs=1)
    # the second trial: a comparison of one pair, with a note that the tests need two
    _trial_log(folder, plan, plan.trials[1], 0.1)
    summarize_study(folder, progress=False, jobs=1, figure=False)
    st = json.loads((folder / "stats.json").read_text())
    assert st["compare"] == ["adaptive", "fixed"] and st["metrics"]["rmse_m"]["n"] == 1
    assert "1 participant(s) with completed trials of both conditions" in st["note"]
