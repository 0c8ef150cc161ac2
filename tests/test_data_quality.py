"""Data quality in ``study summary``: a participant who never steered is flagged, not silent."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hitl_app.log.writer import SessionLogWriter
from hitl_app.study.runner import StudyRequest, StudyRunner
from tests.study_fixtures import TINY_STUDY

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies

TICKS = 50


def _run_participant(study_file: Path, root: Path, pid: str, *, steers: bool, seed: int) -> None:
    """Every logged step of ``pid`` as serve writes it: ``steers`` False is the issue's
    participant who never moved (u_h 0, ``/input/raw`` neutral on every tick)."""
    runner = StudyRunner.assign(StudyRequest(str(study_file), pid), root)
    rng = np.random.default_rng(seed)
    while (step := runner.next_step()) is not None:
        if step.kind != "practice" and step.kind != "trial":
            runner.hold(step)
            continue
        cfg, args = runner.session_args(step)
        with SessionLogWriter.create(
            args["sessions_dir"], args["ids"], config=cfg, fsync=False,
            extra_metadata=args["extra_metadata"],
        ) as w:  # fmt: skip
            for k in range(TICKS):
                t = k * 0.04
                u = float(rng.normal(0, 0.3)) if steers and k % 4 else 0.0
                d_v = 2.0 if (not steers and 10 <= k < 20) else 0.1  # 0.4 s off the road
                w.log("/plant/state", t, {"tick": k, "x": [0.2 * np.sin(k / 7), d_v, 0.0],
                      "s": 0.9 * t, "w": [0.0, 0.0]})  # fmt: skip
                w.log("/control", t, {"tick": k, "u_h": u, "u_a": 0.1, "K_a": [1, 0, 0]})
                flags = [] if u else ["neutral", "no_input"]
                w.log("/input/raw", t, {"tick": k, "device": "slider", "raw": -u, "u_h": u,
                      "flags": flags, "age": 0.01})  # fmt: skip
            if steers and step.condition == "fixed" and step.kind == "trial":
                w.log_event(1.0, "input lost: slider (neutral, stale)", level="warning")
        runner.refresh()


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dq")
    f = root / "tiny.toml"
    f.write_text(TINY_STUDY)
    _run_participant(f, root / "sessions", "P01", steers=False, seed=1)
    _run_participant(f, root / "sessions", "P02", steers=True, seed=2)
    return root / "sessions" / "tiny"


def test_summary_flags_a_participant_who_never_steered(folder):
    out = subprocess.run(
        [sys.executable, "-m", "hitl_app", "study", "summary", str(folder)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = list(csv.DictReader((folder / "trials.csv").open()))
    share = {(r["participant"], r["kind"], r["condition"]): r["input_active_share"] for r in rows}
    assert len(rows) == 6
    for key, value in share.items():
        if key[0] == "P01":
            assert float(value) == 0.0, key
        else:  # 3 ticks of 4 steer
            assert 0.70 <= float(value) <= 0.76, (key, value)
    assert {r["off_road_s"] for r in rows if r["participant"] == "P01"} == {"0.4"}
    st = json.loads((folder / "stats.json").read_text())
    dq = st["data_quality"]
    assert dq["min_input_active_share"] == 0.05 and dq["participants"] == ["P01", "P02"]
    never = [f for f in dq["flagged"] if f["participant"] == "P01"]
    assert len(never) == 3 and len(dq["flagged"]) == 4
    assert all("input active on 0.0 % of ticks" in f["reasons"][0] for f in never)
    assert all("0.4 s off the road" in f["reasons"] for f in never)
    lost = next(f for f in dq["flagged"] if f["participant"] == "P02")
    assert lost["condition"] == "fixed" and lost["reasons"] == ["input lost 1 time(s)"]
    assert {r["input_lost"] for r in rows if r["participant"] == "P02"} == {"0", "1"}
    warned = [x for x in out.stderr.splitlines() if x.startswith("warning: data quality:")]
    assert len(warned) == 4 and sum("P01" in x for x in warned) == 3
    assert (folder / "comparison.png").stat().st_size > 10_000


def test_the_figure_marks_the_flagged_participant(folder, tmp_path):
    """The flagged participant's line is red in ``comparison.png`` (pixels counted)."""
    from hitl_app.study.summary import comparison_figure, summarize_study

    s = summarize_study(folder, progress=False, warn=False, figure=False)
    marked = comparison_figure(s.stats, tmp_path / "marked.png")
    assert s.stats["data_quality"]["participants"] == ["P01", "P02"]
    plain = comparison_figure(
        {**s.stats, "data_quality": {"participants": []}}, tmp_path / "plain.png"
    )
    import matplotlib.image as mpimg

    def red(p: Path) -> int:
        img = mpimg.imread(p)[..., :3]
        return int(np.sum((img[..., 0] > 0.75) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)))

    assert red(marked) > 200 and red(plain) == 0
