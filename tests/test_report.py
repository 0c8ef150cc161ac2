"""Report figures and the summary table: files are real, non-blank PNGs; content is the runs'."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.image import imread
from matplotlib.lines import Line2D

from hitl_app.config import CONTROLLER_MODES, apply_overrides, load_preset
from hitl_app.report import (
    FIGURE_NAMES,
    plot_automation_cost,
    plot_automation_gains,
    plot_eigenvalues,
    plot_human_gains,
    plot_trajectories,
    write_paper_figures,
    write_summary_table,
)
from hitl_app.sim.plant import world_pose
from hitl_app.sim.run import run_headless, settle_time, summarize
from hitl_app.sim.track import build_track

MODES = CONTROLLER_MODES
T_CHANGE = 10.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def short_config():
    # 20 s, two laps of 9 m: the paper track is scaled to fit (c = 1/6), the change mid-run
    return apply_overrides(
        load_preset("paper"),
        [
            "scenario.duration_s=20",
            f'human.schedule=[{{"t_s": {T_CHANGE}, "Q_h": [0.5, 0.2, 0.2]}}]',
        ],
    )


@pytest.fixture(scope="module")
def runs(short_config):
    return {mode: run_headless(short_config, mode) for mode in MODES}


@pytest.fixture(scope="module")
def written(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    t0 = time.perf_counter()
    paths = write_paper_figures(runs, out)
    return paths, time.perf_counter() - t0


def _check_png(path: Path) -> np.ndarray:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert path.stat().st_size > 10_000, f"{path.name} is only {path.stat().st_size} bytes"
    img = imread(path)
    h, w = img.shape[:2]
    assert 500 <= w <= 2500 and 400 <= h <= 2000, f"{path.name}: {w}x{h} px"
    rgb = img[..., :3]
    assert float(rgb.std()) > 0.05, f"{path.name} looks blank"
    non_white = np.mean(np.any(rgb < 0.9, axis=-1))
    assert non_white > 0.02, f"{path.name}: only {non_white:.1%} of the pixels are drawn"
    return img


def _vlines_at(fig: Figure, x: float) -> int:
    """Axes of ``fig`` with a vertical dashed line at ``x``."""
    n = 0
    for ax in fig.axes:
        for line in ax.get_lines():
            xd = np.asarray(line.get_xdata(), dtype=float)
            if len(xd) == 2 and np.allclose(xd, x) and line.get_linestyle() == "--":
                n += 1
                break
    return n


def _line(ax, label: str) -> Line2D:
    for line in ax.get_lines():
        if line.get_label() == label:
            return line
    raise AssertionError(
        f"no line labelled {label!r}; have {[ln.get_label() for ln in ax.get_lines()]}"
    )


# --------------------------------------------------------------------------- the config
def test_short_config_is_valid_and_scaled(short_config):
    assert short_config.scenario.duration_s == 20.0
    assert short_config.human.schedule[0].t_s == T_CHANGE
    track = build_track(short_config.scenario, short_config.seed)
    assert math.isclose(track.lap_length, 9.0)
    assert track.scale < 1.0  # the paper track was scaled down to fit


# --------------------------------------------------------------------------- files
def test_writes_all_five_pngs(written):
    paths, _ = written
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    for p in paths:
        _check_png(p)


def test_figures_are_fast(written):
    _, seconds = written
    # three 500-tick runs here; three 3000-tick runs take about 1.7 s on the dev machine
    assert seconds < 10.0, f"five figures took {seconds:.2f} s"


@pytest.mark.parametrize("subset", [("fixed",), ("adaptive", "oracle")])
def test_missing_modes(runs, tmp_path, subset):
    # no adaptive run: the gain and cost figures fall back to another run; no fixed run: the
    # world view's zoom falls back to the largest deviation; the directory is created
    out = tmp_path / "a" / "_".join(subset)
    paths = write_paper_figures({m: runs[m] for m in subset}, out)
    assert [p.name for p in paths] == list(FIGURE_NAMES)
    for p in paths:
        assert p.parent == out
        _check_png(p)


def test_empty_runs_raise(tmp_path):
    with pytest.raises(ValueError, match="at least one run"):
        write_paper_figures({}, tmp_path)


def test_no_pyplot_import():
    code = "import sys, hitl_app.report; assert 'matplotlib.pyplot' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- content
def test_every_figure_marks_the_change(runs):
    for plot in (
        plot_trajectories,
        plot_human_gains,
        plot_automation_gains,
        plot_automation_cost,
        plot_eigenvalues,
    ):
        fig = plot(runs)
        # every time axis (the world view has none) carries the dashed line at t = 10 s
        time_axes = [ax for ax in fig.axes if ax.get_xlabel() != "world x [m]" and ax.get_lines()]
        time_axes = [ax for ax in time_axes if "zoom" not in ax.get_title()]
        assert _vlines_at(fig, T_CHANGE) == len(time_axes), plot.__name__


def test_trajectories_content(runs, short_config):
    fig = plot_trajectories(runs)
    ax_t, ax_w = fig.axes[0], fig.axes[1]
    assert ax_t.get_ylabel().endswith("[m]") and ax_t.get_xlabel() == "time t [s]"
    # d_m over time, the paper's styles: fixed solid, adaptive dashed
    fixed, adaptive = _line(ax_t, "fixed"), _line(ax_t, "adaptive")
    assert fixed.get_linestyle() == "-" and adaptive.get_linestyle() == "--"
    np.testing.assert_allclose(adaptive.get_ydata(), runs["adaptive"].x[:, 0])
    # world view: the tip drawn from the change on is world_pose's tip
    track = build_track(short_config.scenario, short_config.seed)
    r = runs["adaptive"]
    m = r.t >= T_CHANGE
    tip = world_pose(track, track.speed * r.t[m], r.x[m]).tip
    line = _line(ax_w, "tip, adaptive")
    np.testing.assert_allclose(np.column_stack(line.get_data()), tip)
    _line(ax_w, "manipulator reference")
    assert ax_w.get_xlabel() == "world x [m]" and ax_w.get_ylabel() == "world y [m]"
    assert ax_w.child_axes, "the world view has a zoom inset"


def test_human_gains_content(runs):
    r = runs["adaptive"]
    fig = plot_human_gains(runs)
    ax_k, ax_e = fig.axes[:2]
    for i in range(3):
        true = _line(ax_k, f"k_h,{i + 1} [{('1/m', '1/m', '1/rad')[i]}]")
        est = _line(ax_k, f"k̂_h,{i + 1} (RLS)")
        assert true.get_linestyle() == "-" and est.get_linestyle() == "--"
        np.testing.assert_allclose(true.get_ydata(), r.K_h_true[:, i])
        np.testing.assert_allclose(est.get_ydata(), r.K_h_hat[:, i])
    err = np.linalg.norm(r.K_h_hat - r.K_h_true, axis=1) / np.linalg.norm(r.K_h_true, axis=1)
    line = _line(ax_e, "|K̂_h − K_h| / |K_h|")
    np.testing.assert_allclose(line.get_ydata(), np.clip(err, 1e-4, None))
    assert ax_e.get_yscale() == "log"
    # the 10 % line, and the settle marker where simulate.settle_time puts it
    assert any(np.allclose(ln.get_ydata(), 0.10) for ln in ax_e.get_lines())
    settle = settle_time(r, T_CHANGE)
    assert settle is not None
    marker = _line(ax_e, f"within 10 % from t = {T_CHANGE + settle:.3g} s")
    assert np.allclose(marker.get_xdata(), T_CHANGE + settle)


def test_automation_gains_and_cost_content(runs):
    fig = plot_automation_gains(runs)
    assert len(fig.axes) == 3
    for i, ax in enumerate(fig.axes):
        for mode in MODES:
            np.testing.assert_allclose(_line(ax, mode).get_ydata(), runs[mode].K_a[:, i])
    # the fixed run's gain does not move
    assert np.ptp(runs["fixed"].K_a, axis=0).max() == 0.0

    fig = plot_automation_cost(runs)
    ax_all, ax_zoom = fig.axes[:2]
    q = runs["adaptive"].q_a
    for i in range(3):
        label = f"q_a,{i + 1} [{('1/m²', '1/m²', '1/rad²')[i]}]"
        np.testing.assert_allclose(_line(ax_all, label).get_ydata(), q[:, i])
    zoomed = [ln.get_label() for ln in ax_zoom.get_lines() if ln.get_label().startswith("q_a")]
    # q_a,1 is the large entry (tens) and is left out of the zoom; the small ones fit in it
    assert zoomed and "q_a,1 [1/m²]" not in zoomed
    lo, hi = ax_zoom.get_ylim()
    assert hi < np.nanmax(q[:, 0])


def test_eigenvalues_content(runs):
    fig = plot_eigenvalues(runs)
    ax_all, ax_zoom = fig.axes[:2]
    for ax in (ax_all, ax_zoom):
        assert any(np.allclose(ln.get_ydata(), 0.0) for ln in ax.get_lines()), "0 not marked"
        lo, hi = ax.get_ylim()
        assert lo < 0.0 <= hi, "the stability limit is in view"
    # three eigenvalue lines per mode in the full panel, drawn from the true loop
    for mode in MODES:
        color = _line(ax_all, mode).get_color()
        ys = [
            ln.get_ydata()
            for ln in ax_all.get_lines()
            if ln.get_color() == color and len(ln.get_ydata()) == len(runs[mode].t)
        ]
        assert len(ys) == 3
        np.testing.assert_allclose(
            np.sort(np.column_stack(ys), axis=1), np.sort(runs[mode].eig_true, axis=1)
        )
    label = _line(ax_zoom, f"adaptive, max {np.max(runs['adaptive'].eig_true):.3g} 1/s")
    assert label is not None


def test_downsampling(runs):
    fig = plot_automation_gains(runs, max_points=100)
    for ax in fig.axes:
        for mode in MODES:
            assert len(_line(ax, mode).get_xdata()) <= 101


# --------------------------------------------------------------------------- the table
def test_summary_table_from_summarize(runs, short_config):
    summary = {
        "scenario": short_config.scenario.name,
        "seed": short_config.seed,
        "modes": {m: summarize(r) for m, r in runs.items()},
    }
    text = write_summary_table(summary)
    lines = text.splitlines()
    assert "paper" in lines[0] and "seed: 0" in lines[0]
    for key in ("rmse", "rmse_before", "rmse_after", "J_g", "adaptations", "settle", "max Re"):
        assert key in lines[1]
    rows = {ln.split()[0]: ln for ln in lines[3:]}
    assert set(rows) == set(MODES)
    # fixed first, as the paper's baseline
    assert lines[3].startswith("fixed")
    s = summary["modes"]["adaptive"]
    assert f"{s['rmse']:.4g}" in rows["adaptive"]
    assert f"{s['adaptations_accepted']}/{s['adaptations_rejected']}" in rows["adaptive"]
    assert "0/0" in rows["fixed"]


def test_summary_table_handles_none_and_nan():
    summary = {
        "scenario": "x",
        "seed": 3,
        "modes": {
            "adaptive": {
                "rmse": 0.0123456,
                "rmse_before": None,
                "rmse_after": float("nan"),
                "J_g": 12.0,
                "adaptations": 7,
                "settle_s": None,
                "max_eig_real": -0.5,
            },
            "fixed": {"rmse": None},
            "custom": {},
        },
    }
    text = write_summary_table(summary)
    rows = {ln.split()[0]: ln.split()[1:] for ln in text.splitlines()[3:]}
    assert rows["adaptive"] == ["0.01235", "n/a", "n/a", "12", "7", "n/a", "-0.5"]
    assert rows["fixed"] == ["n/a"] * 7
    assert rows["custom"] == ["n/a"] * 7
    widths = {len(ln) for ln in text.splitlines()[1:3]}
    assert len(widths) == 1, "header and rule align"


def test_summary_table_empty():
    text = write_summary_table({"scenario": None, "seed": None, "modes": {}})
    assert "n/a" in text.splitlines()[0] and "(no modes)" in text
