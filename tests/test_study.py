"""Studies: config errors, counterbalancing over completed participants, resume without
overwriting, simulate + summary (CLI), crashed and foreign logs, determinism across jobs."""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hitl_app.cli import main
from hitl_app.config import ScenarioConfig
from hitl_app.errors import ConfigError
from hitl_app.log.reader import read_session
from hitl_app.log.writer import SessionLogWriter
from hitl_app.study import (
    assign_participant,
    latin_square,
    load_study,
    scan_study,
    study_folder,
    trial_config,
)
from hitl_app.study.config import study_names, trial_seed, validate_study
from hitl_app.study.simulated_study import run_step, simulate_study
from hitl_app.study.summary import (
    TOPICS,
    n_for_power,
    paired_stats,
    read_trials,
    summarize_study,
)

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies

REPO = Path(__file__).resolve().parents[1]

# 30 s trials on the paper track driven once, an 8 s practice, the cost change at 8-10 s.
TEST_STUDY = """
id = "teststudy"
seed = 3
conditions = [{ name = "adaptive", mode = "adaptive" }, { name = "fixed", mode = "fixed" }]
[[blocks]]
name = "paper"
scenario = "paper"
duration_s = 30.0
laps = 1
[practice]
trials = 1
duration_s = 8.0
[breaks]
duration_s = 30.0
[simulated]
change = { kind = "uniform", min_s = 8.0, max_s = 10.0 }
"""


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hitl_app", *args],
        capture_output=True,
        text=True,
        cwd=cwd or REPO,
        timeout=120,
    )


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.glob("*.mcap")}


@pytest.fixture(scope="module")
def study_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("study") / "teststudy.toml"
    path.write_text(TEST_STUDY)
    return path


@pytest.fixture(scope="module")
def simulated(study_file, tmp_path_factory) -> Path:
    """4 simulated participants through the CLI (2 jobs), then the CLI summary."""
    root = tmp_path_factory.mktemp("sessions")
    out = _run(
        "study", "simulate", str(study_file), "--participants", "4", "--jobs", "2",
        "--sessions", str(root), "--no-summary",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    folder = Path(out.stdout.strip().splitlines()[0])
    assert folder == root / "teststudy"
    out = _run("study", "summary", str(folder))
    assert out.returncode == 0, out.stderr
    assert "adaptive - fixed" in out.stdout and "power: n =" in out.stdout
    return folder


# --------------------------------------------------------------------------- config
def test_study_config_errors_name_their_field_path():
    with pytest.raises(ConfigError) as err:
        validate_study(
            {
                "conditions": [{"mode": "adaptive"}, {"mode": "adaptiv"}],
                "blocks": [{"scenario": "nope", "trials": 0}],
                "simulated": {"Q_h_spread": [-1, 0, 0]},
                "colour": "red",
            },
            source="study.toml",
        )
    lines = str(err.value).splitlines()
    assert "study.toml: conditions.1.mode: Input should be 'adaptive', 'fixed' or 'oracle'" in lines
    assert any(line.startswith("study.toml: blocks.0.scenario: ") for line in lines)
    assert any(line.startswith("study.toml: blocks.0.trials: ") for line in lines)
    assert any(line.startswith("study.toml: simulated.Q_h_spread.0: ") for line in lines)
    assert "study.toml: colour: Extra inputs are not permitted" in lines
    with pytest.raises(ConfigError, match="adaptation_period_s"):
        validate_study({"conditions": [{"mode": "adaptive", "adaptation_period_s": -5}]})
    with pytest.raises(ConfigError, match="unique"):
        validate_study({"conditions": [{"mode": "fixed"}, {"mode": "fixed"}]})


def test_presets_and_trial_config():
    assert {"paper-study", "quick-study"} <= set(study_names())
    paper = load_study("paper-study")
    assert [c.name for c in paper.conditions] == ["adaptive", "fixed"]
    assert paper.blocks[0].resolve().duration_s == 120.0
    study = validate_study(
        {"conditions": [{"name": "slow", "mode": "adaptive", "adaptation_period_s": 5}]}
    )
    sc = study.blocks[0].resolve()
    cfg = trial_config(study, condition="slow", scenario=sc, participant_index=2, trial_index=1)
    assert cfg.controller.mode == "adaptive" and cfg.controller.adaptation_period_s == 5.0
    assert cfg.controller.forgetting == study.controller.forgetting
    assert cfg.seed == trial_seed(study.seed, 2, 1, False)
    # the seed depends on (study seed, participant, trial) only
    assert (
        cfg.seed
        == trial_config(
            study, condition="slow", scenario=sc, participant_index=2, trial_index=1
        ).seed
    )
    assert len({trial_seed(0, p, t, False) for p in range(20) for t in range(5)}) == 100
    # simulated participants: log-normal spread of Q_h[0] only (preset spread 0.3, 0, 0)
    q = np.array(
        [
            trial_config(
                study, condition="slow", scenario=sc, participant_index=p, trial_index=0
            ).human.Q_h
            for p in range(200)
        ]
    )
    assert np.all(q[:, 1:] == 0.2)
    assert abs(np.median(np.log(q[:, 0])) - np.log(50.0)) < 0.1
    assert 0.2 < np.std(np.log(q[:, 0])) < 0.4
    t_change = cfg.human.schedule[0].t_s
    assert 50.0 <= t_change <= 70.0
    live = trial_config(
        study, condition="slow", scenario=sc, participant_index=2, trial_index=1, simulated=False
    )
    assert live.human.Q_h == [50.0, 0.2, 0.2] and live.human.schedule == []
    # the automation's prior is the population's cost, whoever the participant is
    assert q[:, 0].std() > 0
    for p in (0, 7):
        c = trial_config(study, condition="slow", scenario=sc, participant_index=p, trial_index=0)
        assert c.controller.design_Q_h == [50.0, 0.2, 0.2]


def test_config_check_and_schema_cli(tmp_path, study_file, capsys):
    bad = tmp_path / "study.toml"
    bad.write_text(
        'id = "bad id"\nconditions = [{mode = "adaptive"}, {mode = "fixd"}]\n'
        "[practice]\ntrials = -1\n"
    )
    out = _run("config", "check", str(bad))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert f"{bad}: conditions.1.mode: Input should be 'adaptive', 'fixed' or 'oracle'" in lines
    assert any(line.startswith(f"{bad}: id: ") for line in lines)
    assert any(line.startswith(f"{bad}: practice.trials: ") for line in lines)
    assert len(lines) == 3
    session = tmp_path / "session.toml"
    session.write_text("seed = 1\n[controller]\nforgetting = 2.0\n[scenario]\nroad = []\n")
    assert main(["config", "check", str(session)]) == 2
    err = capsys.readouterr().err
    assert f"{session}: controller.forgetting: " in err
    assert f"{session}: scenario.road: " in err  # a track needs a road
    assert main(["config", "check", str(study_file)]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "OK (study teststudy" in out
    assert main(["config", "check", str(REPO / "hitl_app" / "presets" / "paper.toml")]) == 0
    assert "OK (session config" in capsys.readouterr().out
    assert main(["config", "schema", "--study"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert "conditions" in schema["properties"] and schema["additionalProperties"] is False
    assert main(["config", "schema"]) == 0
    assert "scenario" in json.loads(capsys.readouterr().out)["properties"]


# --------------------------------------------------------------------------- protocol
def test_latin_squares():
    assert latin_square(2) == [[0, 1], [1, 0]]
    for n in (3, 4):
        for rows in (latin_square(n), latin_square(n, "williams")):
            assert all(sorted(r) == list(range(n)) for r in rows)
            for pos in range(n):  # each condition once per position
                assert sorted(r[pos] for r in rows) == sorted(list(range(n)) * (len(rows) // n))
    # Williams: every ordered pair (a then b) equally often
    for n in (3, 4):
        rows = latin_square(n, "williams")
        pairs = [(r[i], r[i + 1]) for r in rows for i in range(n - 1)]
        assert len(set(pairs)) == n * (n - 1) and len(pairs) == len(set(pairs)) * (len(rows) // n)


def _write_log(folder: Path, plan, step, *, complete: bool = True) -> Path:
    cfg = plan.session_config(step, simulated=True)
    ids, meta = plan.log_ids(step), plan.metadata(step)
    with SessionLogWriter.create(folder, ids, config=cfg, fsync=False, extra_metadata=meta) as w:
        for k in range(3):
            w.log("/plant/state", k * 0.04, {"tick": k, "x": [0.1, 0.0, 0.0], "s": 0.0})
        path = w.path
        if not complete:
            w.close(reason="stopped")
    return path


def test_counterbalancing_is_balanced_over_completed_participants(tmp_path):
    study = validate_study(
        {
            "id": "cb",
            "conditions": [
                {"mode": "adaptive"},
                {"name": "adaptive-slow", "mode": "adaptive", "adaptation_period_s": 5},
                {"mode": "fixed"},
            ],
            "practice": {"trials": 0},
            "breaks": {"duration_s": 0},
        }
    )
    folder = study_folder(study, tmp_path)
    folder.mkdir(parents=True)
    rows_seen = []
    for k in range(8):
        plan = assign_participant(study, folder, pilot=(k == 5))
        rows_seen.append(plan.row)
        aborted = k in (2, 6)  # leaves after its first trial: its row stays open
        for i, step in enumerate(plan.trials):
            if aborted and i == 1:
                break
            _write_log(folder, plan, step)
        state = scan_study(study, folder)
        done, busy = state.row_counts()
        assert max(done) - min(done) <= 1, (k, done)
        if aborted:
            assert busy[plan.row] == 1 and not plan.complete(state)
        assert plan.complete(state) == (not aborted)
    # aborted participants (k = 2, 6) and the pilot (k = 5) do not fill a row: it is reused
    assert rows_seen[:4] == [0, 1, 2, 2]  # k = 2 aborted: its row, still unfilled, is given again
    done, busy = scan_study(study, folder).row_counts()
    assert sum(done) == 5 and max(done) - min(done) <= 1
    assert sum(scan_study(study, folder).row_counts(include_pilots=True)[0]) == 6
    # the order and position are in every log's metadata
    meta = read_session(next(folder.glob("*.mcap")), metadata_only=True).metadata
    assert meta["condition_order"].count(",") == 2 and meta["order_position"] == "0"


def test_resume_skips_what_is_done_and_never_overwrites(tmp_path, study_file):
    study = load_study(study_file)
    folder = study_folder(study, tmp_path)
    folder.mkdir(parents=True)
    plan = assign_participant(study, folder)
    kinds = [s.kind for s in plan.steps]
    assert kinds == ["practice", "trial", "break", "trial"]
    assert [s.number for s in plan.steps] == [1, 2, 0, 3]
    practice, first, brk, second = plan.steps
    p1 = run_step(plan, practice, folder)
    p2 = run_step(plan, first, folder)
    # the second trial crashes: a log cut at 60 % (no end record)
    p3 = run_step(plan, second, folder)
    data = p3.read_bytes()
    p3.write_bytes(data[: int(len(data) * 0.6)])
    assert read_session(p3).crashed
    before = _digest(folder)

    state = scan_study(study, folder)
    resumed = assign_participant(study, folder, plan.participant, state=state)
    assert resumed.resumed and resumed.row == plan.row and resumed.index == plan.index
    assert resumed.order == plan.order
    pending = resumed.pending(state)
    assert [s.index for s in pending] == [second.index]  # break skipped: trial was started
    new = run_step(resumed, pending[0], folder)
    assert new.name.endswith("-2.mcap") and new != p3
    after = _digest(folder)
    assert {k: after[k] for k in before} == before  # byte-identical earlier files
    state = scan_study(study, folder)
    assert resumed.pending(state) == [] and resumed.complete(state)
    # a participant whose practice is done gets the break before a never-started trial
    plan2 = assign_participant(study, folder)
    assert plan2.index == 1 and plan2.row == 1 and plan2.order == ["fixed", "adaptive"]
    run_step(plan2, plan2.steps[0], folder)
    run_step(plan2, plan2.steps[1], folder)
    pending = plan2.pending(scan_study(study, folder))
    assert [s.kind for s in pending] == ["break", "trial"] and pending[0].duration_s == 30.0
    assert {p1.name, p2.name} <= set(after)


# --------------------------------------------------------------------------- simulate, summary
def _csv(folder: Path) -> list[dict[str, str]]:
    with open(folder / "trials.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_simulate_then_summary(simulated):
    rows = _csv(simulated)
    trials = [r for r in rows if r["practice"] == "false"]
    assert len(trials) == 4 * 2 and len(rows) == 4 * 3
    assert {r["participant"] for r in rows} == {"SIM001", "SIM002", "SIM003", "SIM004"}
    orders = {r["participant"]: r["order"] for r in rows}
    assert sorted(orders.values()) == ["adaptive,fixed"] * 2 + ["fixed,adaptive"] * 2
    for r in trials:
        assert 0.0 < float(r["rmse_m"]) < 0.5 and float(r["J_g"]) > 0
        assert r["crashed"] == "false" and r["pilot"] == "false"
        assert 8.0 <= float(r["change_s"]) <= 10.04
        assert r["jitter_p50_ms"] == ""  # headless: no /timing
        if r["mode"] == "adaptive":
            # one adaptation a second; the typical participant (study simulate's default)
            # gets only those the guard passes
            assert int(r["adaptations_accepted"]) + int(r["adaptations_rejected"]) >= 25
        else:
            assert r["adaptations_accepted"] == "0" and r["adaptations_rejected"] == "0"
    # paired trials share their seed (same noise, same change time)
    for pid in orders:
        pair = [r for r in trials if r["participant"] == pid]
        assert pair[0]["seed"] == pair[1]["seed"] and pair[0]["change_s"] == pair[1]["change_s"]
    st = json.loads((simulated / "stats.json").read_text())
    assert st["compare"] == ["adaptive", "fixed"] and st["excluded"] == []
    rm = st["metrics"]["rmse_m"]
    for key in ("n", "mean_difference", "ci95", "cohens_dz", "t_test_p", "wilcoxon_p",
                "n_for_80pct_power", "sd_difference"):  # fmt: skip
        assert rm[key] is not None, key
    assert rm["n"] == 4
    assert rm["mean_a"] < rm["mean_b"]  # adaptive lower RMSE than fixed after the change
    assert rm["mean_difference"] < 0
    lo, hi = rm["ci95"]
    assert lo < rm["mean_difference"] < hi
    assert abs(rm["cohens_dz"] - rm["mean_difference"] / rm["sd_difference"]) < 1e-12
    by = {r["participant"]: {} for r in trials}
    for r in trials:
        by[r["participant"]][r["condition"]] = float(r["rmse_m"])
    diffs = [v["adaptive"] - v["fixed"] for v in by.values()]
    assert abs(np.mean(diffs) - rm["mean_difference"]) < 1e-12
    assert (simulated / "comparison.png").stat().st_size > 10_000


def test_filtered_and_metadata_only_reads_equal_the_whole_read(simulated, tmp_path):
    path = sorted(simulated.glob("*_02_adaptive.mcap"))[0]
    ref = read_session(path)
    some = read_session(path, topics=TOPICS)
    meta = read_session(path, metadata_only=True)
    for part in (some, meta):
        assert part.metadata == ref.metadata and part.end == ref.end
        assert part.config == ref.config and part.schemas == ref.schemas
    for topic in TOPICS:
        assert some.messages[topic] == ref.messages.get(topic, []), topic
    assert ref.ticks > 500 and some.ticks == ref.ticks
    assert not any(some.payloads[t] for t in some.topics if t not in TOPICS)
    assert meta.ticks == 0 and not any(meta.payloads.values()) and meta.missing_ticks == []
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    ref, some = read_session(cut), read_session(cut, topics=TOPICS)
    meta = read_session(cut, metadata_only=True)
    assert ref.crashed and some.crashed and meta.crashed and meta.truncated
    assert meta.metadata == ref.metadata and meta.config == ref.config
    assert some.messages["/plant/state"] == ref.messages["/plant/state"]
    assert 0 < len(some.messages["/plant/state"]) < 500


def test_crashed_session_is_included_and_flagged(simulated, tmp_path):
    folder = tmp_path / "teststudy"
    shutil.copytree(simulated, folder)
    victim = sorted(folder.glob("*SIM002_02_*.mcap"))[0]
    data = victim.read_bytes()
    victim.write_bytes(data[: int(len(data) * 0.5)])
    (folder / "notes.mcap").write_text("not a log")
    other = load_study("quick-study")
    plan = assign_participant(other, folder)
    _write_log(folder, plan, plan.steps[0])  # a log of another study
    out = _run("study", "summary", str(folder), "--json")
    assert out.returncode == 0, out.stderr
    warnings = [line for line in out.stderr.splitlines() if line.startswith("warning: skipped")]
    assert len(warnings) == 2 and any("notes.mcap" in w for w in warnings)
    rows = _csv(folder)
    crashed = [r for r in rows if r["crashed"] == "true"]
    assert [r["log"] for r in crashed] == [victim.name]
    assert 0 < float(crashed[0]["duration_s"]) < 30.0 and crashed[0]["end_reason"] == ""
    assert float(crashed[0]["rmse_m"]) > 0
    st = json.loads(out.stdout)
    assert st["crashed_logs"] == [victim.name]
    assert {"participant": "SIM002", "reason": st["excluded"][0]["reason"]} in st["excluded"]
    assert "crashed" in st["excluded"][0]["reason"]
    assert st["metrics"]["rmse_m"]["n"] == 3


def test_status_and_summary_agree_on_a_damaged_trial(simulated, study_file, tmp_path):
    """A byte flipped in a completed trial's chunk: the trial stays done in the status and
    in the summary (flagged, the ticks read), and both name the damage."""
    folder = tmp_path / "teststudy"
    shutil.copytree(simulated, folder)
    victim = sorted(folder.glob("*SIM002_02_*.mcap"))[0]
    blob = bytearray(victim.read_bytes())
    pos, chunk = 8, []
    while len(chunk) < 4:  # the 4th chunk record
        op, n = struct.unpack_from("<BQ", blob, pos)
        if op == 6:
            chunk.append((pos, n))
        pos += 9 + n
    pos, n = chunk[-1]
    blob[pos + 9 + n - n // 3] ^= 0x5A
    victim.write_bytes(bytes(blob))
    status = _run("study", "status", str(study_file), "--sessions", str(tmp_path))
    assert status.returncode == 0, status.stderr
    line = next(x for x in status.stdout.splitlines() if x.strip().startswith("SIM002"))
    assert "complete" in line and "1 damaged log(s)" in line and "crashed" not in line
    assert f"damaged: {victim.name}" in status.stdout and "ticks missing" in status.stdout
    out = _run("study", "summary", str(folder), "--json")
    assert out.returncode == 0, out.stderr
    st = json.loads(out.stdout)
    assert st["damaged_logs"] == [victim.name] and st["crashed_logs"] == []
    assert not any(e["participant"] == "SIM002" for e in st["excluded"])
    row = next(r for r in _csv(folder) if r["log"] == victim.name)
    assert row["damaged"] == "true" and row["crashed"] == "false"
    assert 0 < int(row["missing_ticks"]) < 40 and row["end_reason"] == "completed"


def test_status_takes_the_study_folder_and_counts_practice_apart(simulated, study_file):
    """``study status DIR`` (the folder ``summary`` takes) says what ``study status STUDY``
    says; the practice is not counted among the trials."""
    by_folder = _run("study", "status", str(simulated))
    by_file = _run("study", "status", str(study_file), "--sessions", str(simulated.parent))
    assert by_folder.returncode == 0, by_folder.stderr
    assert by_folder.stdout == by_file.stdout
    lines = [x for x in by_folder.stdout.splitlines() if x.strip().startswith("SIM")]
    assert lines and all("2/2 trials, 1/1 practice, complete" in x for x in lines), lines
    gone = _run("study", "status", str(simulated / "nothing"))
    assert gone.returncode != 0 and "no such study file" in gone.stderr


def test_pilots_are_excluded_unless_asked(simulated):
    rows, _ = read_trials(simulated, jobs=1, progress=False)
    for r in rows:
        if r["participant"] == "SIM001":
            r["pilot"] = True
    st = paired_stats(rows)
    assert {"participant": "SIM001", "reason": "pilot"} in st["excluded"]
    assert st["metrics"]["rmse_m"]["n"] == 3
    assert paired_stats(rows, include_pilots=True)["metrics"]["rmse_m"]["n"] == 4


def test_same_seed_same_trials_csv_whatever_jobs(simulated, study_file, tmp_path):
    study = load_study(study_file)
    result = simulate_study(study, 4, sessions_root=tmp_path, jobs=1, progress=False)
    summarize_study(result.folder, jobs=1, progress=False, figure=False, warn=False)
    assert (result.folder / "trials.csv").read_text() == (simulated / "trials.csv").read_text()


def test_power():
    assert n_for_power(0.8) == 15  # G*Power: paired t, d_z = 0.8, alpha 0.05, power 0.8
    assert n_for_power(0.5) == 34
    assert n_for_power(0.0) is None


def test_scenario_inline_block():
    sc = ScenarioConfig(name="line", duration_s=10.0, road=[{"length_m": 9.0}])
    study = validate_study({"blocks": [{"scenario": sc.model_dump(), "trials": 2}]})
    plan = assign_participant(study, Path("/nonexistent-folder"))
    trials = [s for s in plan.steps if s.kind == "trial"]
    assert [s.trial_index for s in trials] == [0, 1, 0, 1]
    assert all(s.scenario.name == "line" for s in trials)
