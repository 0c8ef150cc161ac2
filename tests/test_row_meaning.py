"""Every exported table says what each row is: kind, attempt, ended (a trial and its redo)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest

import hitl_app
import hitl_app.log.paths
import hitl_app.log.writer
from hitl_app.log.export import export_sessions
from hitl_app.log.meaning import row_meaning
from hitl_app.log.writer import SessionLogWriter
from hitl_app.study.runner import StudyRequest, StudyRunner
from tests.study_fixtures import TINY_STUDY


def _log(runner: StudyRunner, step, *, reason: str) -> Path:
    """A 3-tick log of ``step`` as serve writes it (the runner's config, ids, metadata)."""
    cfg, args = runner.session_args(step)
    w = SessionLogWriter.create(
        args["sessions_dir"], args["ids"], config=cfg, fsync=False,
        extra_metadata=args["extra_metadata"],
    )  # fmt: skip
    for k in range(3):
        w.log("/plant/state", k * 0.04, {"tick": k, "x": [0.1, 0.0, 0.0], "s": 0.0, "w": [0, 0]})
    w.close(reason=reason)
    runner.refresh()
    return w.path


@pytest.fixture()
def study_dir(tmp_path) -> tuple[Path, StudyRunner]:
    f = tmp_path / "tiny.toml"
    f.write_text(TINY_STUDY)
    runner = StudyRunner.assign(StudyRequest(str(f), "P01"), tmp_path / "sessions")
    return tmp_path / "sessions" / "tiny", runner


def test_practice_aborted_trial_and_its_redo_are_told_apart(study_dir, tmp_path):
    folder, r = study_dir
    practice = r.next_step()
    _log(r, practice, reason="completed")
    trial = r.next_step()
    assert trial.kind == "trial"
    first = _log(r, trial, reason="aborted by the experimenter")
    redo = _log(r, r.next_step(), reason="completed")
    assert first != redo and r.next_step().index != trial.index
    res = export_sessions(folder, fmt="parquet", out=tmp_path / "out")
    assert res.notes == []  # new logs: nothing inferred
    df = pd.read_parquet(tmp_path / "out" / "plant_state")
    per_log = df.groupby(["session", "attempt"], observed=True)[["kind", "ended"]].first()
    assert per_log.to_dict("index") == {
        ("01", 1): {"kind": "practice", "ended": "completed"},
        ("02", 1): {"kind": "trial", "ended": "aborted"},
        ("02", 2): {"kind": "trial", "ended": "completed"},
    }
    kept = df[(df.kind == "trial") & (df.ended == "completed")]
    assert set(kept["session"]) == {"02"} and set(kept["attempt"]) == {2} and len(kept) == 3
    # the notebook loader and CSV say the same
    one = hitl_app.read_session(first).to_pandas("/plant/state")
    assert list(one[["kind", "attempt", "ended"]].iloc[0]) == ["trial", 1, "aborted"]
    export_sessions(redo, fmt="csv", out=tmp_path / "csv")
    csvs = (tmp_path / "csv" / "plant_state").glob("*.csv")
    text = next(p for p in csvs if ".columns" not in p.name)
    row = pd.read_csv(text).iloc[0]
    assert (row["kind"], row["attempt"], row["ended"]) == ("trial", 2, "completed")


def test_ended_vocabulary():
    p = Path("x_P01_02_fixed.mcap")
    meta = {"kind": "trial", "attempt": "1"}
    ends = {
        None: "crashed",
        "completed": "completed",
        "aborted by the experimenter": "aborted",
        "stopped by SIGINT": "aborted",
        "stopped: the server process is gone": "aborted",
        "error: RuntimeError: x": "crashed",
    }
    for reason, want in ends.items():
        end = None if reason is None else {"reason": reason}
        assert row_meaning(p, meta, end).ended == want, reason


def test_older_logs_fall_back_and_say_so(study_dir, tmp_path):
    """A log from before the kind/attempt keys: kind from its practice flag, attempt from the
    ``-k`` the app gives a redo's file name, and one line saying it was inferred."""
    rm = row_meaning(Path("a_P01_02_fixed-3.mcap"), {"practice": "false"}, {"reason": "completed"})
    assert (rm.kind, rm.attempt, rm.ended) == ("trial", 3, "completed")
    assert "inferred" in rm.notes[0] and "file name" in rm.notes[0]
    rm = row_meaning(Path("a_P01_01_fixed.mcap"), {"practice": "true"}, {"reason": "completed"})
    assert (rm.kind, rm.attempt) == ("practice", 1) and rm.notes
    rm = row_meaning(Path("a.mcap"), {"kind": "trial", "attempt": "2"}, None)
    assert (rm.kind, rm.attempt, rm.ended, rm.notes) == ("trial", 2, "crashed", ())


def test_export_cli_warns_about_an_older_log(tmp_path, capsys, monkeypatch):
    folder = tmp_path / "old"
    folder.mkdir()
    log = hitl_app.log.writer
    older = log.session_metadata  # the writer before kind and attempt were in every log

    def without_meaning(*args, **kw):
        return {k: v for k, v in older(*args, **kw).items() if k not in ("kind", "attempt")}

    monkeypatch.setattr(log, "session_metadata", without_meaning)
    with SessionLogWriter.create(
        folder, hitl_app.log.paths.SessionIds("s", "P01", 2, "fixed"), config={}, fsync=False,
        extra_metadata={"practice": "false"},
    ) as w:  # fmt: skip
        w.log("/plant/state", 0.0, {"tick": 0, "x": [0.0, 0.0, 0.0], "s": 0.0, "w": [0, 0]})
    shutil.copy(w.path, folder / (w.path.stem + "-2.mcap"))
    from hitl_app.cli import main

    assert main(["export", str(folder), "--format", "csv", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert err.count("without kind/attempt metadata") == 2 and "attempt 2 inferred" in err
