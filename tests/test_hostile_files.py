"""Hostile files in a study folder: one line each, no hang, the rest goes on.

A FIFO, a link to /dev/zero, a 2 GB sparse file (``truncate``: no disk used) and an answers
file with a line nested 100,000 deep, named as answers files and as session logs. Every
command runs as a subprocess with a timeout (a hang is a failure, not a stuck test run).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hitl_app.files import BadFile, open_regular, read_bytes, shown
from hitl_app.study.answers import scan_answers

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies

STUDY = "quick-study"
TIMEOUT_S = 60


def _hostile(folder: Path, suffix: str) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = {
        "fifo": folder / f"{STUDY}_P90_fifo{suffix}",
        "zero": folder / f"{STUDY}_P91_zero{suffix}",
        "sparse": folder / f"{STUDY}_P92_sparse{suffix}",
    }
    os.mkfifo(out["fifo"])
    out["zero"].symlink_to("/dev/zero")
    with open(out["sparse"], "wb") as f:
        f.truncate(2 * 1024**3 + 1)
    return out


def _good_answers(folder: Path) -> Path:
    p = folder / f"{STUDY}_P01_end-nasa-tlx{'.answers.jsonl'}"
    p.write_text(
        json.dumps({"record": "start", "study": STUDY, "participant": "P01", "format": 1})
        + "\n"
        + "[" * 100_000
        + "\n"  # nested beyond any parser's depth: that line is skipped
        + json.dumps({"record": "end", "reason": "completed"})
        + "\n"
    )
    return p


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    return subprocess.run(
        [sys.executable, "-m", "hitl_app", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env=env,
    )


def test_the_reader_refuses_a_fifo_a_device_a_link_out_and_a_huge_file(tmp_path):
    bad = _hostile(tmp_path / "f", ".mcap")
    outside = tmp_path / "outside.txt"
    outside.write_text("secret")
    (tmp_path / "f" / "out.mcap").symlink_to(outside)
    inside = tmp_path / "f" / "in.txt"
    inside.write_text("fine")
    (tmp_path / "f" / "link-in.txt").symlink_to(inside)
    reasons = {}
    for name, p in {**bad, "out": tmp_path / "f" / "out.mcap"}.items():
        with pytest.raises(BadFile) as err:
            open_regular(p, limit=1 << 20, what="a session log", root=p.parent)
        reasons[name] = str(err.value)
    assert "a FIFO" in reasons["fifo"]
    assert "link out of its folder" in reasons["zero"]
    assert "more than a session log may have" in reasons["sparse"]
    assert "link out of its folder" in reasons["out"]
    assert read_bytes(tmp_path / "f" / "link-in.txt", limit=10, root=tmp_path / "f") == b"fine"
    with pytest.raises(BadFile, match="character device"):  # no root: the device itself
        open_regular(bad["zero"], limit=1 << 20)
    assert shown("a\nb") == "'a\\nb'" and shown("P01.mcap") == "P01.mcap"


def test_hostile_answers_files_are_one_line_each_and_the_good_one_counts(tmp_path):
    folder = tmp_path / STUDY
    bad = _hostile(folder, ".answers.jsonl")
    good = _good_answers(folder)
    entries, foreign = scan_answers(folder, STUDY)
    assert [e.path for e in entries] == [good] and entries[0].completed
    named = {Path(p).name: why for p, why in foreign}
    assert set(named) == {p.name for p in bad.values()}
    assert all("\n" not in why and "not read" in why for why in named.values())


@pytest.mark.parametrize("command", ["status", "plan"])
def test_study_status_and_plan_name_each_bad_file_once_and_go_on(tmp_path, command):
    folder = tmp_path / STUDY
    bad = {**_hostile(folder, ".answers.jsonl"), **_hostile(folder / "x", ".mcap")}
    for p in list(bad.values()):
        if p.parent.name == "x":  # the logs beside the answers files
            p.rename(folder / p.name)
    (folder / "x").rmdir()
    _good_answers(folder)
    r = _run("study", command, STUDY, "--sessions", str(tmp_path))
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 6, r.stderr  # one per bad file, nothing else
    assert all(ln.startswith("warning: skipped") for ln in lines)
    assert "Traceback" not in r.stderr


def test_study_summary_names_each_bad_log_and_does_not_hang(tmp_path):
    folder = tmp_path / STUDY
    _hostile(folder, ".mcap")
    r = _run("study", "summary", str(folder), "--jobs", "1", "--no-figure")
    assert "Traceback" not in r.stderr
    named = [ln for ln in r.stderr.splitlines() if "warning: skipped" in ln]
    assert len(named) == 3, r.stderr
    assert r.returncode == 2  # then: nothing to summarise, one line
    assert r.stderr.strip().splitlines()[-1].startswith("hitl-app study: error:")


@pytest.mark.parametrize("kind", ["fifo", "zero", "sparse"])
@pytest.mark.parametrize("command", ["replay", "recover"])
def test_replay_and_recover_of_a_hostile_log_are_one_line(tmp_path, kind, command):
    bad = _hostile(tmp_path / "logs", ".mcap")
    r = _run(command, str(bad[kind]))
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "not read" in lines[0], r.stderr


def test_a_newline_in_a_file_name_cannot_forge_a_line(tmp_path):
    folder = tmp_path / STUDY
    folder.mkdir()
    forged = folder / f"{STUDY}_P05_x\nwarning: all fine.answers.jsonl"
    os.mkfifo(forged)
    r = _run("study", "status", STUDY, "--sessions", str(tmp_path))
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "\\n" in lines[0], r.stderr
