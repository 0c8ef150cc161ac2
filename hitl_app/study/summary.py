"""Cross-session analysis of a study folder: ``trials.csv``, ``stats.json``, ``comparison.png``.

:func:`summarize_study` reads every session log in a folder (finished and crashed ones; a
crashed trial is kept and flagged; files that are no log of the study are skipped with a
warning line), one row per trial (:data:`COLUMNS`), and compares two conditions paired by
participant (:func:`paired_stats`): the mean difference ``A - B`` with its 95 % confidence
interval from the t distribution, Cohen's ``d_z`` (mean difference over its standard
deviation), a paired t-test and a Wilcoxon signed-rank test (``scipy.stats``), ``n``, the
participants left out and why, and the ``n`` a paired t-test needs for 80 % power at alpha
0.05 if ``d_z`` were the true effect (:func:`n_for_power`). A participant's value in a
condition is the mean over their measured (not practice) trials that completed; pilot
participants are left out unless asked for. When the participants have unequal numbers of
trials, ``notes`` says so; when they were simulated, each metric's ``power_note`` says that the
power estimate describes the simulated participant model. Beside the paired tests, each metric
gets a linear mixed model on every trial, ``metric ~ condition + period + (1 | participant)``
(``mixed_model``: the condition effect with its 95 % CI and p, the period effect (learning),
the convergence; :mod:`hitl_app.study.mixed`). The three files are derived data and are
rewritten on every call; the logs are only read. ``stats.json`` also has ``conditions``: per
condition, its measured trials, the completed ones, their participants and metric means. A
study in progress (measured trials of fewer than two conditions, or none yet of a condition
named in ``compare``) gets that table, ``trials.csv`` and a ``note`` saying why the comparison
(and ``comparison.png``) is skipped (:func:`why_no_comparison`).

Per trial, from the logged channels only (:mod:`hitl_app.log.reader`):

- ``rmse_m``: RMSE of the manipulator deviation ``d_m = x[0]`` over the trial, m;
- ``J_g``: the global objective incurred from ``/plant/state`` and ``/control`` with the
  logged ``Q_g, R_g``;
- ``adaptations_accepted``, ``adaptations_rejected``: ``/design`` verdicts;
- ``settle_s``: for simulated participants, the settle time of ``K_h_hat`` (``/estimate``)
  after the first change of the true ``Q_h`` (``/sim/human``), 10 % band; empty when there
  is no change, no truth, or it never settles;
- ``jitter_p50_ms``, ``jitter_p99_ms``, ``compute_p99_ms``, ``overruns`` (ticks that ended
  after their next deadline): ``/timing`` (live sessions), empty otherwise;
- ``kind``, ``attempt``, ``ended``: what the log is (:func:`~hitl_app.log.reader.
  row_meaning`: practice or trial, 1, 2, ... for a redo, completed / aborted / crashed);
- data quality: ``input_active_share`` (the share of ``/input/raw`` ticks with ``u_h`` not
  0, the device above its dead zone), ``input_lost`` (``input lost`` events), ``off_road_s``
  (time with ``|d_v|`` beyond the road's half-width, s). A trial below
  :data:`MIN_ACTIVE_SHARE` (5 %), with input lost, a damaged log or time off the road is
  flagged in ``stats.json`` under ``data_quality`` (:func:`data_quality`), with a warning
  line each, and its participant is drawn red in ``comparison.png``; flagged trials stay in
  the statistics.

Each figure is defined once, in :mod:`hitl_app.sim.metrics`; :data:`TRIAL_COLUMNS` says
how each column is read.

Questionnaire scores (:mod:`hitl_app.study.answers`, the completed answers files of the
folder) are metrics like ``rmse_m``: a column ``q_<name>`` each (:func:`attach_scores`). A
score asked after each trial goes on that trial's row; one asked after a condition on the
row of the condition's last trial (so a participant's value in a condition is that score);
one asked at the end belongs to no condition and is only in ``participants.csv``. They get
the paired tests, the mixed model, the figure and the per-condition means like RMSE.
``participants.csv`` has one row per participant and condition: the trials averaged and the
mean of every metric, and the end-of-study scores.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from hitl_app.config import GameConfig
from hitl_app.errors import LogFormatError, StudySummaryError
from hitl_app.files import shown
from hitl_app.log.meaning import row_meaning
from hitl_app.log.reader import SessionData, read_session
from hitl_app.session.logged_run import Progress
from hitl_app.sim.metrics import (
    incurred_global_cost,
    relative_gain_error,
    rmse,
    settle_time,
    timing_summary,
)
from hitl_app.study.answers import scan_answers

TOPICS = (
    "/plant/state",
    "/control",
    "/design",
    "/estimate",
    "/sim/human",
    "/timing",
    "/input/raw",
    "/events",
)

#: A trial whose participant's input is above the dead zone on fewer ticks than this share
#: is flagged (``data_quality`` in ``stats.json``): the participant did not steer.
MIN_ACTIVE_SHARE = 0.05

METRICS = {"rmse_m": "RMSE of d_m [m]", "J_g": "J_g incurred [1]"}


# --------------------------------------------------------------------------- one trial
def _by_tick(msgs: list[dict[str, Any]], key: str) -> dict[int, Any]:
    return {int(m["tick"]): m[key] for m in msgs if "tick" in m and key in m}


def _numbers(msgs: list[dict[str, Any]], key: str) -> np.ndarray:
    """``msgs[i][key]`` as floats, NaN where it is missing or not a number."""
    out = np.full(len(msgs), np.nan)
    for i, m in enumerate(msgs):
        v = m.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool):
            out[i] = v
    return out


class _Trial:
    """One scanned trial log as the columns read it: its ids, config and the arrays of the
    ticks that have a state and both inputs."""

    def __init__(self, scan: SessionData) -> None:
        self.scan, self.meta, self.cfg, self.msgs = scan, scan.metadata, scan.config, scan.messages
        self.dt = 1.0 / float(self.cfg.get("rate_hz", 25.0))
        self.game = self.cfg.get("game", {})
        # a key the logged config lacks (an older log): the config's own default
        defaults = GameConfig.model_fields
        self.q_g = np.asarray(self.game.get("Q_g", defaults["Q_g"].default), float)
        self.r_g = np.asarray(self.game.get("R_g", defaults["R_g"].default), float)
        x_by = _by_tick(self.msgs["/plant/state"], "x")
        uh_by = _by_tick(self.msgs["/control"], "u_h")
        ua_by = _by_tick(self.msgs["/control"], "u_a")
        ticks = sorted(k for k in x_by if k in uh_by and k in ua_by)
        n = len(self.game.get("A", [])) or len(self.q_g)
        self.ticks = len(ticks)
        self.x = np.array([x_by[k] for k in ticks], float).reshape(len(ticks), n)
        self.u_h = np.array([uh_by[k] for k in ticks], float)
        self.u_a = np.array([ua_by[k] for k in ticks], float)
        self.accepted = sum(1 for d in self.msgs["/design"] if d.get("accepted") is True)

    @cached_property
    def change_and_settle(self) -> tuple[float | None, float | None]:
        """The first change of the simulated participant's true Q_h (s) and the settle time
        of the estimate after it (:func:`hitl_app.sim.metrics.settle_time`)."""
        human = self.msgs["/sim/human"]
        truth_K, truth_Q = _by_tick(human, "K_h"), _by_tick(human, "Q_h")
        est = _by_tick(self.msgs["/estimate"], "K_h_hat")
        if not truth_Q:
            return None, None
        ks = sorted(truth_Q)
        k_change = next((k for k in ks if truth_Q[k] != truth_Q[ks[0]]), None)
        if k_change is None:
            return None, None
        change = k_change * self.dt
        common = [k for k in ks if k in est and k in truth_K]
        if not common:
            return change, None
        err = relative_gain_error(
            np.array([est[k] for k in common], float), np.array([truth_K[k] for k in common], float)
        )
        return change, settle_time(np.array(common, float) * self.dt, err, change)

    @cached_property
    def timing(self) -> dict[str, Any]:
        """:func:`hitl_app.sim.metrics.timing_summary` of ``/timing``; {} without it."""
        msgs = self.msgs["/timing"]
        if not msgs:
            return {}
        tick, jitter, compute = (_numbers(msgs, key) for key in ("tick", "jitter", "compute"))
        return timing_summary(tick, jitter, compute, self.dt)

    @cached_property
    def input_active_share(self) -> float | None:
        """The share of ``/input/raw`` ticks whose ``u_h`` is not 0 (the device read above
        its dead zone, and usable); None without that channel."""
        msgs = self.msgs.get("/input/raw", [])
        if not msgs:
            return None
        u = _numbers(msgs, "u_h")
        return float(np.mean(np.nan_to_num(np.abs(u)) > 0.0))

    @cached_property
    def input_lost(self) -> int:
        """``input lost`` events in the log (the device's input went stale or away)."""
        return sum(
            1 for m in self.msgs.get("/events", []) if str(m.get("message", "")).startswith(
                "input lost"
            )
        )  # fmt: skip

    @cached_property
    def off_road_s(self) -> float | None:
        """Time the vehicle's centre spent beyond a road edge (``|d_v| > width / 2``), s."""
        if not self.ticks or self.x.shape[1] < 2:
            return None
        width = float(self.cfg.get("scenario", {}).get("road_width_m", 3.5))
        return float(np.sum(np.abs(self.x[:, 1]) > 0.5 * width)) * self.dt

    def J_g(self) -> float | None:
        if not self.ticks or self.x.shape[1] != len(self.q_g):
            return None
        return incurred_global_cost(
            self.x, self.u_h, self.u_a, Q_g=self.q_g, R_g=self.r_g, dt=self.dt
        )


def _meta(key: str, default: str = "") -> Callable[[_Trial], Any]:
    return lambda tr: tr.meta.get(key, default)


def _flag(key: str) -> Callable[[_Trial], bool]:
    return lambda tr: tr.meta.get(key) == "true"


def _integer(key: str) -> Callable[[_Trial], int]:
    return lambda tr: int(tr.meta.get(key, "0") or 0)


def _timed(key: str) -> Callable[[_Trial], Any]:
    return lambda tr: tr.timing.get(key)


def _shown(key: str) -> Callable[[_Trial], Any]:
    """A number of the trial's ``hitl_app.display`` record (the page's display latency,
    :mod:`hitl_app.session.display`); None without one or without samples."""

    def get(tr: _Trial) -> float | None:
        try:
            v = float(tr.meta.get(f"display.{key}", "nan"))
        except ValueError:
            return None
        return v if math.isfinite(v) else None

    return get


#: Each column of ``trials.csv`` and how a trial gives it (units: m, s, ms; flags
#: true/false; None, an empty cell: not applicable).
TRIAL_COLUMNS: dict[str, Callable[[_Trial], Any]] = {
    "study": _meta("study"),
    "participant": _meta("participant"),
    "participant_index": _integer("participant_index"),
    "condition": _meta("condition"),
    "mode": lambda tr: tr.meta.get("mode", tr.cfg.get("controller", {}).get("mode", "")),
    "order": _meta("condition_order"),
    "order_row": _meta("order_row"),
    "order_position": _meta("order_position"),
    "trial": _integer("trial_number"),
    "trial_index": _meta("trial_index"),
    "block": _meta("block"),
    "kind": lambda tr: row_meaning(tr.scan.path, tr.meta, tr.scan.end).kind,
    "attempt": lambda tr: row_meaning(tr.scan.path, tr.meta, tr.scan.end).attempt,
    "ended": lambda tr: row_meaning(tr.scan.path, tr.meta, tr.scan.end).ended,
    "repetition": _meta("repetition"),
    "practice": _flag("practice"),
    "pilot": _flag("pilot"),
    "simulated": lambda tr: tr.scan.metadata.get("participant_kind") == "simulated",
    "scenario": lambda tr: tr.cfg.get("scenario", {}).get("name", ""),
    "seed": _meta("seed"),
    "duration_s": lambda tr: tr.ticks * tr.dt,
    "rmse_m": lambda tr: rmse(tr.x[:, 0]),
    "J_g": _Trial.J_g,
    "adaptations_accepted": lambda tr: tr.accepted,
    "adaptations_rejected": lambda tr: len(tr.msgs["/design"]) - tr.accepted,
    "change_s": lambda tr: tr.change_and_settle[0],
    "settle_s": lambda tr: tr.change_and_settle[1],
    "input_active_share": lambda tr: tr.input_active_share,
    "input_lost": lambda tr: tr.input_lost,
    "off_road_s": lambda tr: tr.off_road_s,
    "jitter_p50_ms": _timed("jitter_p50_ms"),
    "jitter_p99_ms": _timed("jitter_p99_ms"),
    "compute_p99_ms": _timed("compute_p99_ms"),
    "overruns": _timed("overruns"),
    "display_p50_ms": _shown("input_to_drawn_ms_p50"),
    "display_p95_ms": _shown("input_to_drawn_ms_p95"),
    "display_max_ms": _shown("input_to_drawn_ms_max"),
    "display_samples": _shown("samples"),
    "display_fps": _shown("frames_per_s"),
    "display_renderer": lambda tr: tr.meta.get("display.renderer", ""),
    "display_inputs": _shown("inputs"),
    "display_status": lambda tr: tr.meta.get("display.status", ""),
    "crashed": lambda tr: tr.scan.crashed,
    "damaged": lambda tr: tr.scan.damaged,
    "missing_ticks": lambda tr: sum(b - a + 1 for a, b in tr.scan.missing_ticks),
    "end_reason": lambda tr: "" if tr.scan.end is None else tr.scan.end.get("reason", ""),
    "log": lambda tr: tr.scan.path.name,
}

#: Columns of ``trials.csv``, in order.
COLUMNS = tuple(TRIAL_COLUMNS)


def trial_row(scan: SessionData) -> dict[str, Any]:
    """One ``trials.csv`` row (:data:`COLUMNS`) from a log scanned with :data:`TOPICS`."""
    trial = _Trial(scan)
    return {column: value(trial) for column, value in TRIAL_COLUMNS.items()}


def read_trial(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """(row, None) for a log of a study trial, (None, reason) for anything else."""
    try:
        scan = read_session(path, topics=TOPICS)
    except (LogFormatError, OSError) as err:
        return None, str(err)
    if "trial_number" not in scan.metadata or "condition_order" not in scan.metadata:
        return None, f"{shown(path)}: a session log without study protocol metadata"
    if scan.end is not None and scan.end.get("recovered") == "true":
        return None, f"{shown(path)}: a recovered copy (its original is read)"
    return trial_row(scan), None


def _read_chunk(paths: list[Path]) -> list[tuple[dict[str, Any] | None, str | None]]:
    return [read_trial(p) for p in paths]


def read_trials(
    folder: str | Path, *, jobs: int | None = None, progress: bool = True
) -> tuple[list[dict[str, Any]], list[str]]:
    """Rows of every study trial in ``folder`` (sorted by participant, trial) and the reasons
    files were skipped. Reads in ``jobs`` processes (default: all cores) when there are many."""
    folder = Path(folder)
    if not folder.is_dir():
        what = "a file, not a folder" if folder.exists() else "no such folder"
        raise StudySummaryError(f"{folder}: {what}")
    # every *.mcap, whatever it is: a FIFO, a device or a link out is named and skipped
    paths = sorted(p for p in folder.iterdir() if p.suffix == ".mcap" and not p.is_dir())
    jobs = max(1, int(jobs or os.cpu_count() or 1))
    bar = Progress(len(paths), "summary") if progress else None
    results: list[tuple[dict[str, Any] | None, str | None]] = []
    if jobs == 1 or len(paths) < 8:
        for i, p in enumerate(paths):
            results.append(read_trial(p))
            if bar:
                bar.update(i + 1)
    else:
        size = max(1, min(8, len(paths) // (4 * jobs)))
        chunks = [paths[i : i + size] for i in range(0, len(paths), size)]
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for chunk_result in pool.map(_read_chunk, chunks):
                results.extend(chunk_result)
                if bar:
                    bar.update(len(results))
    if bar:
        bar.close()
    rows = [r for r, _ in results if r is not None]
    skipped = [why for r, why in results if r is None and why]
    studies = Counter(r["study"] for r in rows)
    if len(studies) > 1:
        main = folder.name if folder.name in studies else studies.most_common(1)[0][0]
        skipped += [
            f"{folder / r['log']}: a log of study {r['study']!r}, not {main!r}"
            for r in rows
            if r["study"] != main
        ]
        rows = [r for r in rows if r["study"] == main]
    rows.sort(key=lambda r: (r["participant_index"], r["participant"], r["trial"], r["log"]))
    return rows, skipped


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def trials_csv(rows: list[dict[str, Any]], extra: tuple[str, ...] = ()) -> str:
    """The CSV text of the rows (header :data:`COLUMNS`, then ``extra``: the scores)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow((*COLUMNS, *extra))
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in (*COLUMNS, *extra)])
    return out.getvalue()


# --------------------------------------------------------------------------- questionnaires
def attach_scores(
    folder: Path, rows: list[dict[str, Any]]
) -> tuple[dict[str, str], dict[str, dict[str, float]], list[str]]:
    """Put each completed questionnaire's score on its trial's row (see the module).

    Returns the score columns with their labels, the end-of-study scores
    (participant -> metric -> score) and notes (answers without a trial row)."""
    if not rows:
        return {}, {}, []
    study = rows[0]["study"]
    entries, _ = scan_answers(folder, study)
    labels: dict[str, str] = {}
    at_end: dict[str, dict[str, float]] = {}
    notes: list[str] = []
    by_trial: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for r in rows:
        by_trial.setdefault((r["participant"], r["trial"]), []).append(r)
    for e in entries:
        if not e.completed or not isinstance(e.score, int | float):
            continue
        metric = str(e.end.get("metric", ""))
        d = e.start.get("definition", {})
        labels[metric] = str(d.get("score_label") or d.get("title") or metric)
        if e.start.get("after") == "end":
            at_end.setdefault(e.participant, {})[metric] = float(e.score)
            continue
        trial = by_trial.get((e.participant, e.start.get("trial_number")), [])
        done = [r for r in trial if not r["crashed"] and r["end_reason"] == "completed"]
        if not done:
            notes.append(f"{e.path.name}: no completed trial {e.start.get('trial_number')} of"
                         f" {e.participant}: its score is left out")  # fmt: skip
            continue
        done[-1][metric] = float(e.score)
    for r in rows:
        for m in labels:
            r.setdefault(m, None)
    return dict(sorted(labels.items())), at_end, notes


def participants_csv(
    rows: list[dict[str, Any]], metrics: tuple[str, ...], at_end: dict[str, dict[str, float]]
) -> str:
    """One row per participant and condition: measured trials completed, the mean of each
    metric over them, the display latency on the participant's machine (the worst trial's
    input-to-drawn p95 and max, ms; the samples; the renderer; the trials whose measurement
    failed) and the participant's end-of-study scores."""
    end_cols = tuple(sorted({m for v in at_end.values() for m in v}))
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    shown = ("display_p95_ms", "display_max_ms", "display_samples", "display_renderer",
             "display_failed")  # fmt: skip
    w.writerow(("participant", "pilot", "condition", "trials", *metrics, *shown, *end_cols))
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        if not r["practice"] and not r["crashed"] and r["end_reason"] == "completed":
            groups.setdefault((r["participant"], r["condition"]), []).append(r)
    for (pid, cond), ts in groups.items():
        means = []
        for m in metrics:
            v = [t[m] for t in ts if t.get(m) is not None]
            means.append(_cell(float(np.mean(v))) if v else "")
        ends = [_cell(at_end.get(pid, {}).get(m)) for m in end_cols]
        disp = []
        for key, pick in (("display_p95_ms", max), ("display_max_ms", max),
                          ("display_samples", lambda v: int(sum(v)))):  # fmt: skip
            v = [t[key] for t in ts if t.get(key) is not None]
            disp.append(_cell(pick(v)) if v else "")
        disp.append(next((t["display_renderer"] for t in ts if t.get("display_renderer")), ""))
        disp.append(sum(str(t.get("display_status", "")).startswith("failed") for t in ts))
        w.writerow((pid, _cell(ts[0]["pilot"]), cond, len(ts), *means, *disp, *ends))
    return out.getvalue()


# --------------------------------------------------------------------------- statistics
def n_for_power(d_z: float, *, power: float = 0.8, alpha: float = 0.05, n_max: int = 10000):
    """Smallest n for which a two-sided paired t-test at ``alpha`` has ``power`` when the
    true standardised effect is ``d_z`` (non-central t); None if beyond ``n_max``."""
    from scipy import stats

    if not math.isfinite(d_z) or d_z == 0:
        return None
    d = abs(d_z)
    for n in range(2, n_max + 1):
        df = n - 1
        tc = stats.t.ppf(1 - alpha / 2, df)
        nc = d * math.sqrt(n)
        p = 1 - stats.nct.cdf(tc, df, nc) + stats.nct.cdf(-tc, df, nc)
        if p >= power:
            return n
    return None


def _f(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def paired_test(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """Paired statistics of ``a - b`` (see the module docstring)."""
    from scipy import stats

    d = np.asarray(a, float) - np.asarray(b, float)
    n = len(d)
    out: dict[str, Any] = {
        "n": n,
        "mean_a": _f(np.mean(a)) if n else None,
        "mean_b": _f(np.mean(b)) if n else None,
        "mean_difference": _f(np.mean(d)) if n else None,
        "sd_difference": None,
        "ci95": None,
        "cohens_dz": None,
        "t": None,
        "t_test_p": None,
        "wilcoxon_W": None,
        "wilcoxon_p": None,
        "n_for_80pct_power": None,
        "notes": [],
    }
    if n < 2:
        out["notes"].append(f"n = {n}: at least 2 pairs are needed for the tests")
        return out
    sd = float(np.std(d, ddof=1))
    mean = float(np.mean(d))
    half = float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n))
    out["sd_difference"] = sd
    out["ci95"] = [mean - half, mean + half]
    if sd > 0:
        dz = mean / sd
        out["cohens_dz"] = dz
        res = stats.ttest_rel(a, b)
        out["t"], out["t_test_p"] = _f(res.statistic), _f(res.pvalue)
        out["n_for_80pct_power"] = n_for_power(dz)
    else:
        out["notes"].append("every difference is the same: no t-test")
    if np.any(d != 0):
        try:
            w = stats.wilcoxon(a, b)
            out["wilcoxon_W"], out["wilcoxon_p"] = _f(w.statistic), _f(w.pvalue)
        except ValueError as err:
            out["notes"].append(f"wilcoxon: {err}")
    else:
        out["notes"].append("every difference is zero: no Wilcoxon test")
    return out


def condition_table(
    rows: list[dict[str, Any]], *, metrics: tuple[str, ...] = tuple(METRICS)
) -> dict[str, dict[str, Any]]:
    """What the folder holds per condition (in order of appearance): measured (non-practice)
    trials, how many completed, their participants, and each metric's mean over the
    completed ones (None without one). Pilots count here; the comparison leaves them out."""
    out: dict[str, dict[str, Any]] = {}
    for r in rows:
        if r["practice"]:
            continue
        c = out.setdefault(r["condition"], {"trials": 0, "completed": 0, "participants": []})
        c["trials"] += 1
        if not r["crashed"] and r["end_reason"] == "completed":
            c["completed"] += 1
            c.setdefault("_ok", []).append(r)
        if r["participant"] not in c["participants"]:
            c["participants"].append(r["participant"])
    for c in out.values():
        ok = c.pop("_ok", [])
        c["mean"] = {
            m: _f(float(np.mean(v))) if (v := [t[m] for t in ok if t[m] is not None]) else None
            for m in metrics
        }
    return out


def study_conditions(rows: list[dict[str, Any]]) -> list[str]:
    """The study's conditions as its logs name them (each trial logs its participant's
    ``condition_order``), in the order first met."""
    names: dict[str, None] = {}
    for r in rows:
        names.update(dict.fromkeys(c for c in str(r.get("order", "")).split(",") if c))
        names.update(dict.fromkeys([r["condition"]]))
    return list(names)


def why_no_comparison(
    rows: list[dict[str, Any]], compare: tuple[str, str] | None = None
) -> str | None:
    """Why the conditions cannot be compared yet (a study in progress), None if they can.

    Raises :class:`StudySummaryError` for a ``compare`` name the study does not have."""
    measured = list(dict.fromkeys(r["condition"] for r in rows if not r["practice"]))
    known = study_conditions(rows)
    if compare is not None:
        unknown = [c for c in compare if c not in known]
        if unknown:
            raise StudySummaryError(f"no condition {unknown} in the study; it has {known}")
        missing = [c for c in compare if c not in measured]
        if missing:
            return (
                f"no measured trial of {', '.join(missing)} yet: the comparison"
                f" {compare[0]} - {compare[1]} is skipped"
            )
        return None
    if len(measured) < 2:
        have = f"only {measured[0]} has" if measured else "no condition has"
        return (
            f"study in progress: {have} measured trials so far (the study's conditions:"
            f" {', '.join(known)}); the comparison needs two and is skipped"
        )
    return None


def default_pair(rows: list[dict[str, Any]]) -> tuple[str, str]:
    """The conditions compared by default: ``adaptive`` and ``fixed`` (by name, else by
    mode: the first adaptive-mode and the first fixed-mode condition)."""
    names = list(dict.fromkeys(r["condition"] for r in rows))
    modes = {r["condition"]: r["mode"] for r in rows}
    a = (
        "adaptive"
        if "adaptive" in names
        else next((c for c in names if modes[c] == "adaptive"), None)
    )
    b = "fixed" if "fixed" in names else next((c for c in names if modes[c] == "fixed"), None)
    if a is None or b is None:
        if len(names) < 2:
            raise StudySummaryError(f"need two conditions to compare, found {names}")
        a, b = names[0], names[1]
    return a, b


def paired_stats(
    rows: list[dict[str, Any]],
    *,
    compare: tuple[str, str] | None = None,
    include_pilots: bool = False,
    metrics: tuple[str, ...] = tuple(METRICS),
) -> dict[str, Any]:
    """Condition ``A`` against ``B`` paired by participant, per metric; pairs left out, why."""
    a, b = compare or default_pair(rows)
    per: dict[str, dict[str, list[dict[str, Any]]]] = {}
    pilots: set[str] = set()
    for r in rows:
        if r["practice"]:
            continue
        if r["pilot"]:
            pilots.add(r["participant"])
        per.setdefault(r["participant"], {}).setdefault(r["condition"], []).append(r)
    excluded: list[dict[str, str]] = []
    pairs: list[tuple[str, dict[str, float], dict[str, float]]] = []
    counts: dict[str, dict[str, int]] = {}  # participant -> condition -> trials averaged
    simulated: set[str] = set()
    for pid in sorted(per, key=lambda p: (per[p][next(iter(per[p]))][0]["participant_index"], p)):
        if pid in pilots and not include_pilots:
            excluded.append({"participant": pid, "reason": "pilot"})
            continue
        values = {}
        why = None
        for cond in (a, b):
            trials = per[pid].get(cond, [])
            ok = [t for t in trials if not t["crashed"] and t["end_reason"] == "completed"]
            if not trials:
                why = f"no trial of {cond}"
            elif not ok:
                why = f"no completed trial of {cond} ({len(trials)} crashed or stopped)"
            if why:
                break
            values[cond] = {
                m: float(np.mean([t[m] for t in ok if t[m] is not None] or [math.nan]))
                for m in metrics
            }
        if why:
            excluded.append({"participant": pid, "reason": why})
            continue
        pairs.append((pid, values[a], values[b]))
        counts[pid] = {
            c: sum(1 for t in per[pid][c] if not t["crashed"] and t["end_reason"] == "completed")
            for c in (a, b)
        }
        if any(t.get("simulated") for c in (a, b) for t in per[pid][c]):
            simulated.add(pid)
    out: dict[str, Any] = {
        "compare": [a, b],
        "difference": f"{a} - {b}",
        "unit_of_analysis": "participant: mean over their completed, non-practice trials",
        "include_pilots": include_pilots,
        "participants": [p for p, _, _ in pairs],
        "excluded": excluded,
        "trials_per_participant": counts,
        "simulated_participants": len(simulated),
        "notes": [],
        "metrics": {},
    }
    sizes = {n for c in counts.values() for n in c.values()}
    if len(sizes) > 1:
        spread = ", ".join(
            f"{c}: {min(v[c] for v in counts.values())}-{max(v[c] for v in counts.values())}"
            for c in (a, b)
        )
        out["notes"].append(
            f"trials per participant are unequal ({spread}): the paired tests weight each"
            " participant's mean equally, however many trials it averages; the mixed model"
            " takes every trial"
        )
    power_note = None
    if simulated:
        power_note = (
            f"the participants were simulated ({len(simulated)} of {len(pairs)}): d_z and the n"
            " for 80 % power describe the simulated participant model, not people"
        )
    for m in metrics:
        va = np.array([x[m] for _, x, _ in pairs], float)
        vb = np.array([y[m] for _, _, y in pairs], float)
        keep = np.isfinite(va) & np.isfinite(vb)
        res = paired_test(va[keep], vb[keep])
        res["label"] = METRICS.get(m, m)
        res["power_note"] = power_note
        res["values"] = {
            p: [float(x[m]), float(y[m])] for (p, x, y), k in zip(pairs, keep, strict=True) if k
        }
        out["metrics"][m] = res
    return out


# --------------------------------------------------------------------------- data quality
def quality_reasons(r: dict[str, Any]) -> list[str]:
    """Why a trial's data are doubtful (empty: none): input on fewer than
    :data:`MIN_ACTIVE_SHARE` of its ticks, input lost, a damaged log, time off the road."""
    out = []
    share = r.get("input_active_share")
    if share is not None and share < MIN_ACTIVE_SHARE:
        out.append(
            f"input active on {100 * share:.1f} % of ticks (below {100 * MIN_ACTIVE_SHARE:g} %):"
            " the participant hardly steered"
        )
    if r.get("input_lost"):
        out.append(f"input lost {r['input_lost']} time(s)")
    if r.get("damaged"):
        out.append(f"damaged log ({r.get('missing_ticks', 0)} ticks missing)")
    if r.get("off_road_s"):
        out.append(f"{r['off_road_s']:.1f} s off the road")
    return out


def data_quality(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """``stats.json``'s ``data_quality``: the flagged trials with their reasons, and the
    participants with a flagged measured trial (marked in ``comparison.png``). Flagged trials
    stay in the statistics: the experimenter decides, the summary says."""
    flagged = []
    for r in rows:
        why = quality_reasons(r)
        if why:
            flagged.append(
                {
                    "log": r["log"],
                    "participant": r["participant"],
                    "condition": r["condition"],
                    "kind": r["kind"],
                    "attempt": r["attempt"],
                    "ended": r["ended"],
                    "input_active_share": r.get("input_active_share"),
                    "reasons": why,
                }
            )
    return {
        "min_input_active_share": MIN_ACTIVE_SHARE,
        "flagged": flagged,
        "participants": sorted({f["participant"] for f in flagged if f["kind"] == "trial"}),
        "note": "flagged trials are kept in the statistics; exclude them by hand if the"
        " protocol says so",
    }


# --------------------------------------------------------------------------- figure
def comparison_figure(stats_: dict[str, Any], path: Path) -> Path:
    """``comparison.png``: per metric, box plots of the two conditions and one line per
    participant joining their two values."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = stats_["compare"]
    metrics = list(stats_["metrics"])
    doubtful = set(stats_.get("data_quality", {}).get("participants", []))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 4.6), squeeze=False)
    for ax, m in zip(axes[0], metrics, strict=True):
        res = stats_["metrics"][m]
        vals = np.array(list(res["values"].values()), float).reshape(-1, 2)
        if len(vals):
            ax.boxplot([vals[:, 0], vals[:, 1]], positions=[0, 1], widths=0.35, showfliers=False)
            for pid, (va, vb) in zip(res["values"], vals, strict=True):
                if pid in doubtful:  # a flagged trial: red, crosses, named
                    ax.plot([0, 1], [va, vb], "--x", color="tab:red", lw=1.2, ms=7, zorder=3)
                    ax.annotate(pid, (1, vb), xytext=(4, 0), textcoords="offset points",
                                color="tab:red", fontsize=7, va="center")  # fmt: skip
                else:
                    ax.plot([0, 1], [va, vb], "-o", color="0.55", lw=0.8, ms=3, alpha=0.8)
        ax.set_xticks([0, 1], [a, b])
        ax.set_xlim(-0.5, 1.5)
        ax.set_ylabel(res["label"])
        title = f"n = {res['n']}"
        if res["mean_difference"] is not None and res["ci95"] is not None:
            lo, hi = res["ci95"]
            title += f"; {a} - {b} = {res['mean_difference']:.3g} [{lo:.3g}, {hi:.3g}]"
        if res["t_test_p"] is not None:
            title += f"\npaired t p = {res['t_test_p']:.3g}, d_z = {res['cohens_dz']:.2f}"
        mm = res.get("mixed_model") or {}
        if mm.get("fitted") and mm["condition"]["p"] is not None:
            c = mm["condition"]
            title += f"\nmixed model: {c['effect']:.3g}, p = {c['p']:.3g}"
        ax.set_title(title, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Conditions paired by participant", fontsize=10)
    if doubtful:
        fig.text(
            0.5, 0.01,
            f"red, dashed: {len(doubtful)} participant(s) with a flagged trial"
            f" ({', '.join(sorted(doubtful))}; stats.json data_quality)",
            ha="center", color="tab:red", fontsize=8,
        )  # fmt: skip
        fig.tight_layout(rect=(0, 0.04, 1, 1))
    else:
        fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- the folder
@dataclass
class StudySummary:
    """What :func:`summarize_study` read and wrote."""

    folder: Path
    rows: list[dict[str, Any]]
    stats: dict[str, Any]
    skipped: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)


def summarize_study(
    folder: str | Path,
    *,
    include_pilots: bool = False,
    compare: tuple[str, str] | None = None,
    jobs: int | None = None,
    progress: bool = True,
    figure: bool = True,
    warn: bool = True,
) -> StudySummary:
    """Read a study folder, write ``trials.csv``, ``stats.json`` and ``comparison.png``.

    Parameters
    ----------
    folder
        ``sessions/<study id>``.
    include_pilots
        Count pilot participants in the statistics (they are always in ``trials.csv``).
    compare
        The two conditions ``(A, B)`` compared as ``A - B``; default :func:`default_pair`.
    jobs
        Processes that read logs (default: all cores).
    progress
        A progress bar on stderr when it is a terminal.
    figure
        Write ``comparison.png``.
    warn
        Print one ``warning:`` line on stderr per skipped file.
    """
    folder = Path(folder)
    rows, skipped = read_trials(folder, jobs=jobs, progress=progress)
    if warn:
        for why in skipped:
            print(f"warning: skipped {why}", file=sys.stderr)
    if not rows:
        raise StudySummaryError(f"{folder}: no session log of a study trial")
    scores, at_end, score_notes = attach_scores(folder, rows)
    metrics = (*METRICS, *scores)
    note = why_no_comparison(rows, compare)
    if note is None:
        measured = [r for r in rows if not r["practice"]]
        st = paired_stats(
            rows,
            compare=compare or default_pair(measured),
            include_pilots=include_pilots,
            metrics=metrics,
        )
        for m in scores:
            st["metrics"][m]["label"] = scores[m]
        from hitl_app.study.mixed import mixed_model

        for m, res in st["metrics"].items():
            res["mixed_model"] = mixed_model(
                rows, m, compare=tuple(st["compare"]), include_pilots=include_pilots
            )
        if len(st["participants"]) < 2:
            st["note"] = (
                f"{len(st['participants'])} participant(s) with completed trials of both"
                " conditions so far: the paired tests need two"
            )
    else:  # a study in progress: what is there, no comparison
        st = {
            "compare": None,
            "note": note,
            "include_pilots": include_pilots,
            "participants": [],
            "excluded": [],
            "metrics": {},
        }
    st["conditions"] = condition_table(rows, metrics=metrics)
    st["questionnaires"] = {
        "scores": scores,
        "end_of_study": at_end,
        "notes": score_notes,
    }
    st["study"] = rows[0]["study"]
    st["logs"] = len(rows)
    st["crashed_logs"] = [r["log"] for r in rows if r["crashed"]]
    st["damaged_logs"] = [r["log"] for r in rows if r["damaged"]]
    st["skipped_files"] = skipped
    st["data_quality"] = data_quality(rows)
    if warn:
        for f in st["data_quality"]["flagged"]:
            print(
                f"warning: data quality: {f['log']} ({f['participant']}, {f['condition']},"
                f" {f['kind']}): {'; '.join(f['reasons'])}",
                file=sys.stderr,
            )
    summary = StudySummary(folder, rows, st, skipped)
    (folder / "trials.csv").write_text(trials_csv(rows, tuple(scores)))
    (folder / "participants.csv").write_text(participants_csv(rows, metrics, at_end))
    (folder / "stats.json").write_text(json.dumps(st, indent=2, allow_nan=False))
    summary.files = [folder / "trials.csv", folder / "participants.csv", folder / "stats.json"]
    if figure and st["compare"] is not None:
        summary.files.append(comparison_figure(st, folder / "comparison.png"))
    return summary


def _g(v: float | None, spec: str) -> str:
    """A number as ``spec`` formats it, ``n/a`` when the fit gave none (too few trials)."""
    return "n/a" if v is None else format(v, spec)


def _ci(ci: list[float] | None) -> str:
    return "n/a" if not ci else f"[{ci[0]:.4g}, {ci[1]:.4g}]"


def format_stats(st: dict[str, Any]) -> str:
    """The statistics as a few lines of text."""
    if st["compare"] is None:
        lines = [
            f"{st.get('study', '')}: {st.get('logs', 0)} trial logs,"
            f" {len(st.get('crashed_logs', []))} crashed, {len(st.get('damaged_logs', []))}"
            " damaged"
        ]
        for name, c in st.get("conditions", {}).items():
            means = ", ".join(
                f"{METRICS.get(m, m)} {v:.4g}" for m, v in c["mean"].items() if v is not None
            )
            lines.append(
                f"  {name}: {c['trials']} measured trial(s), {c['completed']} completed,"
                f" {len(c['participants'])} participant(s)" + (f"; mean {means}" if means else "")
            )
        lines.append(f"note: {st['note']}")
        return "\n".join(lines)
    a, b = st["compare"]
    lines = [
        f"{st.get('study', '')}: {st.get('logs', 0)} trial logs,"
        f" {len(st.get('crashed_logs', []))} crashed, {len(st.get('damaged_logs', []))} damaged;"
        f" {len(st['participants'])} pairs"
        f" ({a} - {b}), {len(st['excluded'])} excluded"
    ]
    for e in st["excluded"]:
        lines.append(f"  excluded {e['participant']}: {e['reason']}")
    for r in st["metrics"].values():
        if r["mean_difference"] is None:
            lines.append(f"  {r['label']}: n = {r['n']}")
            continue
        text = f"  {r['label']}: n = {r['n']}, mean {a} {r['mean_a']:.4g}, {b} {r['mean_b']:.4g};"
        text += f" difference {r['mean_difference']:.4g}"
        if r["ci95"]:
            text += f" (95 % CI [{r['ci95'][0]:.4g}, {r['ci95'][1]:.4g}])"
        if r["cohens_dz"] is not None:
            text += f"; d_z = {r['cohens_dz']:.3g}; paired t({r['n'] - 1}) = {r['t']:.3g},"
            text += f" p = {r['t_test_p']:.3g}"
        if r["wilcoxon_p"] is not None:
            text += f"; Wilcoxon W = {r['wilcoxon_W']:.3g}, p = {r['wilcoxon_p']:.3g}"
        lines.append(text)
        mm = r.get("mixed_model")
        if mm and mm.get("fitted"):
            c, per = mm["condition"], mm["period"]
            text = (
                f"    mixed model ({mm['n_trials']} trials, {mm['n_participants']} participants):"
                f" condition {c['difference']} = {_g(c['effect'], '.4g')}"
                f" (95 % CI {_ci(c['ci95'])}, p = {_g(c['p'], '.3g')})"
            )
            if per is not None:
                text += (
                    f"; period {_g(per['effect'], '+.4g')} per block"
                    f" ({_ci(per['ci95'])}, p = {_g(per['p'], '.3g')})"
                )
            text += "; converged" if mm["converged"] else "; NOT converged"
            lines.append(text)
            lines.extend(f"      note: {n}" for n in mm["notes"])
        elif mm:
            lines.append(f"    mixed model: not fitted ({'; '.join(mm['notes'])})")
        if r["n_for_80pct_power"] is not None:
            lines.append(
                f"    power: n = {r['n_for_80pct_power']} participants for 80 % power at"
                f" alpha 0.05 (two-sided paired t-test, d_z = {r['cohens_dz']:.3g})"
            )
            if r.get("power_note"):
                lines.append(f"      ({r['power_note']})")
    for n in st.get("notes", []):
        lines.append(f"note: {n}")
    if st.get("note"):
        lines.append(f"note: {st['note']}")
    return "\n".join(lines)
