"""Sweeps and batch replay on Dask (issue 15): byte-identical tables with 1 and N workers,
resumable folders that never overwrite a part, and sweep files checked with field paths.

Cells are tiny (2 s runs); the engine runs in threads of this process (``processes=False``,
the same Client/submit/as_completed path) except one test that runs the real CLI with two
worker processes and compares its bytes with the in-process run.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from cli_fork import run_many

from hitl_app.config import apply_overrides, load_preset
from hitl_app.errors import ConfigError
from hitl_app.session.logged_run import log_run
from hitl_app.sweep import load_sweep, plan_sweep, run_sweep, validate_sweep
from hitl_app.sweep.batch import replay_folder
from hitl_app.sweep.spec import axis_values
from hitl_app.sweep.store import ResultStore

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies

REPO = Path(__file__).resolve().parents[1]
SHORT = ["scenario.duration_s=1.5", 'human.schedule=[{"t_s": 0.75, "Q_h": [0.5, 0.2, 0.2]}]']
TINY = f"""
name = "tiny"
[base]
preset = "paper"
set = {json.dumps(SHORT)}
[[axes]]
key = "controller.forgetting"
values = [0.98, 0.995]
[[axes]]
key = "game.x0"
values = [[0.5, 1.0, 0.1], "null"]
labels = ["paper x0", "E over N(0, I)"]
[replicates]
seeds = [3]
"""
FILES = ("results.parquet", "results.csv")


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hitl_app", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny sweep run once with one worker thread: (sweep file, its folder)."""
    d = tmp_path_factory.mktemp("sweep")
    f = d / "tiny.toml"
    f.write_text(TINY)
    spec, base = load_sweep(f)
    r = run_sweep(spec, d / "one", base_dir=base, workers=1, processes=False, progress=False)
    assert (r.ran, r.skipped) == (4, 0)
    return f, d / "one"


def _bytes(out: Path) -> dict[str, bytes]:
    return {n: (out / n).read_bytes() for n in FILES}


def test_table_rows_settings_and_metrics(tiny):
    _, out = tiny
    t = pq.read_table(out / "results.parquet").to_pydict()
    # 2 x 2 cells x 1 seed x 3 modes, sorted by cell, replicate, mode
    assert len(t["cell"]) == 12
    assert t["cell"] == sorted(t["cell"])
    assert t["mode"][:3] == ["adaptive", "fixed", "oracle"]
    assert t["replicate"] == ["seed 3"] * 12
    assert set(t["controller.forgetting"]) == {0.98, 0.995}
    assert t["controller.forgetting"][:6] == [0.98] * 6
    assert t["game.x0"][0] == "[0.5, 1.0, 0.1]" and t["game.x0"][3] == "null"
    assert t["game.x0.label"][3] == "E over N(0, I)"
    assert t["seed"] == [3] * 12
    # fixed never adapts; the oracle redesigns at the change (0.75 s) in every replicate
    for i in range(0, 12, 3):
        assert t["adaptations_accepted"][i + 1] + t["adaptations_rejected"][i + 1] == 0
        assert t["design_nash_solves"][i + 1] == 0
        assert t["adaptations_accepted"][i + 2] >= 1 and t["design_nash_solves"][i + 2] > 0
        a, f, o = (t["rmse_after"][i + j] for j in range(3))
        share = (f - a) / (f - o) if f - o > 1e-6 * f else None  # on the adaptive row only
        assert t["share_of_oracle"][i] == pytest.approx(share)
        assert t["share_of_oracle"][i + 1] is None and t["share_of_oracle"][i + 2] is None
    assert all(v > 0 for v in t["J_g_after"])
    assert (out / "fig-controller.forgetting.png").stat().st_size > 5000
    assert (out / "fig-game.x0.png").stat().st_size > 5000
    md = (out / "summary.md").read_text().splitlines()
    assert len(md) == 2 + 4 and md[2].startswith("| 0.98 | paper x0 | ")
    a, f, o = (t["rmse_after"][j] for j in range(3))
    assert f"| {f:.4f} / {a:.4f} / {o:.4f} |" in md[2]
    timing = (out / "timing.csv").read_text().splitlines()
    assert len(timing) == 5 and "task_s" in timing[0]


def test_two_workers_give_the_same_bytes(tiny, tmp_path):
    f, one = tiny
    spec, base = load_sweep(f)
    r = run_sweep(spec, tmp_path / "two", base_dir=base, workers=2, processes=False, progress=False)
    assert r.workers == 2 and r.ran == 4
    assert _bytes(tmp_path / "two") == _bytes(one)


def test_resume_completes_a_partial_folder_and_overwrites_nothing(tiny, tmp_path):
    f, one = tiny
    spec, base = load_sweep(f)
    part = tmp_path / "part"
    shutil.copytree(one, part)
    for n in FILES:  # as if it had stopped before the table
        (part / n).unlink()
    parts = sorted((part / "parts").glob("*.json"))
    assert len(parts) == 4
    gone = parts[1::2]  # two tasks never finished
    for p in gone:
        p.unlink()
    (part / "parts" / f".{gone[0].name}.123.tmp").write_text('{"half": ')  # a crash mid-write
    kept = {p: (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) for p in parts if p.exists()}
    r = run_sweep(spec, part, base_dir=base, workers=2, processes=False, progress=False)
    assert (r.ran, r.skipped) == (2, 2)
    assert all(p.exists() for p in gone)
    for p, (ino, mtime, blob) in kept.items():  # the finished parts untouched
        assert (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) == (ino, mtime, blob)
    assert _bytes(part) == _bytes(one)
    # a finished folder: nothing to run, the same table
    r = run_sweep(spec, part, base_dir=base, workers=1, processes=False, progress=False)
    assert (r.ran, r.skipped) == (0, 4)
    assert _bytes(part) == _bytes(one)
    # a part is written once: a second write leaves the first
    store = ResultStore(part, spec)
    blob = gone[0].read_bytes()
    first = json.loads(blob)
    assert store.write(first | {"rows": []}) is False
    assert gone[0].read_bytes() == blob


def test_a_folder_of_another_sweep_is_refused(tiny, tmp_path):
    f, one = tiny
    spec, _ = load_sweep(f)
    other = spec.model_copy(update={"seed": 7})
    with pytest.raises(ConfigError, match="holds another sweep"):
        ResultStore(one, other)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine\n")
    with pytest.raises(ConfigError, match="not empty and holds no sweep"):
        ResultStore(tmp_path / "x", spec)


def test_the_cli_with_two_worker_processes_matches_one_thread(tiny, tmp_path):
    """The one process-based run: `hitl-app sweep` with a LocalCluster of 2 processes."""
    f, one = tiny
    out = tmp_path / "cli"
    p = cli("sweep", str(f), "--workers", "2", "--out", str(out), "--no-figures")
    assert p.returncode == 0, p.stderr
    assert "4 task(s) run, 0 already done (2 workers" in p.stdout
    assert _bytes(out) == _bytes(one)
    p = cli("sweep", str(f), "--workers", "2", "--out", str(out), "--no-figures")
    assert p.returncode == 0 and "0 task(s) run, 4 already done" in p.stdout


# --------------------------------------------------------------------------- the sweep file
@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ('name = "a b"', "name: String should match pattern"),
        ('name = "a"\nrepeats = 3', "repeats: Extra inputs are not permitted"),
        ('name = "a"\n[[axes]]\nkey = "controller.forgetting"', "axes.0: give exactly one of"),
        (
            'name = "a"\n[[axes]]\nkey = "x"\nrandom = { low = 0, high = 1, n = 0 }',
            "axes.0.random.n: Input should be greater than or equal to 1",
        ),
        (
            'name = "a"\n[[axes]]\nkey = "x"\nrandom = { low = 0, high = 1, n = 2, log = true }',
            "axes.0.random: log sampling needs low > 0",
        ),
        ('name = "a"\n[[axes]]\nkey = "x"\nvalues = [1, 2]\nlabels = ["a"]', "labels has 1"),
        ('name = "a"\nrun = "replay"', "a replay sweep needs logs"),
        ('name = "a"\n[base]\npreset = "paper"\nstudy = "quick-study"', "base: give one of"),
        ('name = "a"\nfigures = ["speed"]', "figures: unknown metric(s) ['speed']"),
        (
            'name = "a"\n[[axes]]\nkey = "participant_model"\nvalues = ["robot"]',
            "unknown participant model(s) ['robot']",
        ),
    ],
)
def test_bad_sweep_files_name_the_field(tmp_path, text, expect):
    f = tmp_path / "s.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_sweep(f)
    msg = str(err.value)
    assert expect in msg and msg.startswith(f"{f}: ")
    assert "Traceback" not in msg


def test_a_bad_cell_value_fails_before_anything_runs(tmp_path):
    spec = validate_sweep(
        {"name": "a", "axes": [{"key": "controller.forgetting", "values": [0.99, 1.5]}]}
    )
    with pytest.raises(ConfigError) as err:
        plan_sweep(spec, source="s.toml")
    msg = str(err.value)
    assert msg.startswith(
        "s.toml: cell 1 (controller.forgetting=1.5): override: controller.forgetting"
    )
    assert "\n" not in msg
    axes = [{"key": f"k{i}", "random": {"low": 0, "high": 1, "n": 1000}} for i in range(4)]
    with pytest.raises(ConfigError, match="1000000000000 cells; at most 50000"):
        plan_sweep(validate_sweep({"name": "a", "axes": axes}))
    spec = validate_sweep({"name": "a", "axes": [{"key": "controller.nope", "values": [1]}]})
    with pytest.raises(ConfigError, match="no setting 'controller.nope'"):
        plan_sweep(spec)


def test_config_check_and_sweep_cli_errors_are_one_line(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(TINY)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\n[[axes]]\nkey = "human.noise_std"\nvalues = [0.01, -1]\n')
    ok, check_bad, sweep_bad, workers = run_many(
        [
            ["config", "check", str(good)],
            ["config", "check", str(bad)],
            ["sweep", str(bad), "--out", str(tmp_path / "o")],
            ["sweep", str(good), "--workers", "0"],
        ],
        cwd=REPO,
    )  # each its own process (tests/cli_fork.py)
    assert ok.returncode == 0, ok.stderr
    assert "OK (sweep tiny: simulate, 4 cell(s)" in ok.stdout and "4 task(s)" in ok.stdout
    p = check_bad
    assert p.returncode == 2 and "cell 1 (human.noise_std=-1)" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    p = sweep_bad
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr
    assert not (tmp_path / "o").exists()  # nothing started, nothing written
    assert workers.returncode == 2 and "--workers 0" in workers.stderr


def test_random_axes_are_seeded_and_in_range():
    data = {
        "name": "r",
        "axes": [
            {
                "key": "controller.stability_margin",
                "random": {"low": 0.01, "high": 1.0, "n": 50, "log": True},
            }
        ],
    }
    a = axis_values(validate_sweep(data), 0)
    assert a == axis_values(validate_sweep(data), 0)
    assert a != axis_values(validate_sweep(data | {"seed": 1}), 0)
    v = np.array(a)
    assert v.min() >= 0.01 and v.max() <= 1.0
    assert 0.2 < np.mean(v < 0.1) < 0.8  # log-uniform: half the samples below the geometric mean


# --------------------------------------------------------------------------- batch replay
@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("study")
    cfg = apply_overrides(load_preset("paper"), SHORT)
    for i, mode in enumerate(("adaptive", "fixed", "adaptive")):
        log_run(
            cfg.model_copy(update={"seed": i}),
            mode,
            d / "P0" if i < 2 else d,
            study="t",
            participant=f"P{i}",
        )
    (d / "junk.mcap").write_bytes(b"not a log")
    return d


def test_batch_replay_of_a_folder(logs, tmp_path):
    before = {p: p.read_bytes() for p in logs.rglob("*") if p.is_file()}
    r1 = replay_folder(logs, out=tmp_path / "one", workers=1, processes=False, progress=False)
    r2 = replay_folder(logs, out=tmp_path / "two", workers=2, processes=False, progress=False)
    assert _bytes(tmp_path / "one") == _bytes(tmp_path / "two")
    t = r1.table.to_pydict()
    assert len(t["replicate"]) == 4 and t["replicate"] == sorted(t["replicate"])
    junk = t["replicate"].index("junk.mcap")
    assert "not a hitl_app" in t["error"][junk] or "junk.mcap" in t["error"][junk]
    ok = [i for i in range(4) if i != junk]
    # no what-if: the replay reproduces what the sessions did
    for i in ok:
        assert t["error"][i] is None and t["max_abs_diff"][i] == 0.0
        assert t["whatif_accepted"][i] == t["logged_accepted"][i]
        assert t["whatif_rejected"][i] == t["logged_rejected"][i]
    assert sorted(t["mode"][i] for i in ok) == ["adaptive", "adaptive", "fixed"]
    assert {p: p.read_bytes() for p in logs.rglob("*") if p.is_file()} == before  # read only
    # a what-if: adapt every tick instead of every second
    w = replay_folder(
        logs,
        ["controller.adaptation_period_s=0.04"],
        out=tmp_path / "w",
        workers=2,
        processes=False,
        progress=False,
    ).table.to_pydict()
    for i in ok:
        if t["mode"][i] == "adaptive":
            assert w["whatif_accepted"][i] + w["whatif_rejected"][i] > (
                t["logged_accepted"][i] + t["logged_rejected"][i]
            )
            assert w["logged_accepted"][i] == t["logged_accepted"][i]
    assert r2.ran == 4


# --------------------------------------------------------------------------- studies
def test_a_study_base_draws_participants_and_runs_its_conditions(tmp_path):
    from study_fixtures import TINY_STUDY

    f = tmp_path / "tiny.toml"
    f.write_text(TINY_STUDY)
    spec = validate_sweep(
        {
            "name": "s",
            "base": {"study": "tiny.toml"},
            "axes": [{"key": "controller.forgetting", "values": [0.98, 0.99]}],
            "replicates": {"n": 3},
        }
    )
    plan = plan_sweep(spec, tmp_path)
    assert len(plan.tasks) == 6 and plan.replicates[2] == "participant 2"
    t0 = plan.tasks[0]
    assert [m for m, _ in t0.configs] == ["adaptive", "fixed"]
    (_, a), (_, b) = t0.configs
    assert a.seed == b.seed and a.human == b.human  # the conditions are paired
    assert (
        a.controller.forgetting == 0.98
        and plan.tasks[3].configs[0][1].controller.forgetting == 0.99
    )
    q = [t.configs[0][1].human.Q_h[0] for t in plan.tasks[:3]]
    assert len(set(q)) == 3  # three participants drawn from the population


def test_study_simulate_on_a_scheduler_matches_the_pool(tmp_path):
    import tomllib

    from distributed import LocalCluster
    from study_fixtures import TINY_STUDY

    from hitl_app.study.config import validate_study
    from hitl_app.study.simulated_study import simulate_study
    from hitl_app.study.summary import summarize_study

    study = validate_study(tomllib.loads(TINY_STUDY))
    a = simulate_study(study, 1, sessions_root=tmp_path / "a", jobs=1, progress=False)
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address="127.0.0.1:0"
    ) as cluster:
        b = simulate_study(
            study,
            1,
            sessions_root=tmp_path / "b",
            progress=False,
            scheduler=cluster.scheduler_address,
        )
    assert b.jobs == 2 and len(b.logs) == len(a.logs) >= 2
    for r in (a, b):
        summarize_study(r.folder, jobs=1, progress=False, figure=False, warn=False)
    assert (a.folder / "trials.csv").read_text() == (b.folder / "trials.csv").read_text()


def test_the_progress_line_shows_the_eta():
    import io

    from hitl_app.sweep.runner import ProgressLine

    bar = ProgressLine(40, "jg", stream=io.StringIO())
    bar.t0 = 100.0
    assert bar.text(10, now=130.0) == "jg 10/40 [#####               ]  25%  0:30 elapsed, ETA 1:30"
    assert bar.text(0, now=100.0).endswith("ETA ?")
    assert bar.text(40, now=4100.0).endswith("100%  1:06:40 elapsed, ETA 0:00")
    assert not bar.enabled  # not a terminal: nothing written
    bar.update(3)
    assert bar.stream.getvalue() == ""
