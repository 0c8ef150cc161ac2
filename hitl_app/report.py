r"""Figures and tables of headless runs: the paper's section 4, side by side per mode.

:func:`write_paper_figures` draws the five figures the paper shows for its simulation study
from runs of :func:`hitl_app.sim.run.run_headless` keyed by mode (``"adaptive"``,
``"fixed"``, ``"oracle"``; any may be missing) and writes them as PNG files:

=======================  ====================================================================
file                     content
=======================  ====================================================================
``trajectories.png``     ``d_m(t)`` per mode, and a top-down world view after the change with
                         the manipulator reference and the tip paths (paper: "Comparison of
                         the trajectories", non-adaptive solid, adaptive dashed)
``human_gains.png``      ``K_h`` true (solid) and estimated ``K̂_h`` (dashed), and the relative
                         error ``|K̂_h - K_h| / |K_h|`` with the 10 % band
``automation_gains.png`` the entries of ``K_a(t)`` per mode
``automation_cost.png``  ``diag Q_a(t)`` of the adaptive run, and a zoom on the small entries
``eigenvalues.png``      ``Re eig(A - B_h K_h - B_a K_a)`` per mode (true loop), with 0 marked
=======================  ====================================================================

Every figure marks the time of the simulated human's change of cost with a vertical dashed
line. The figures are built with the object-oriented API (:class:`matplotlib.figure.Figure`,
rendered by Agg): no pyplot, no GUI, no global figure registry, so the module is safe to use
from worker threads and leaves nothing to close. Long runs are thinned to at most
``max_points`` samples per line. Margins are fixed and legends sit outside the axes (no
layout engine, no ``loc="best"`` search): all five figures of three 3000-tick runs take
about 1.6 s.

:func:`write_summary_table` formats the per-mode figures of ``summary.json`` (see
:func:`hitl_app.sim.run.summarize`) as a plain-text table.

Units: time s, ``d_m`` m, world coordinates m, gains ``K = [1/m, 1/m, 1/rad]`` (inputs are
dimensionless commands, ``u = -K x``), ``Q_a = diag(1/m^2, 1/m^2, 1/rad^2)``, eigenvalues 1/s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from hitl_app.config import CONTROLLER_MODES, MODE_ORDER
from hitl_app.sim import metrics
from hitl_app.sim.plant import world_pose
from hitl_app.sim.track import Track, build_track

if TYPE_CHECKING:
    from hitl_app.sim.run import Run

__all__ = [
    "FIGURE_NAMES",
    "plot_automation_cost",
    "plot_automation_gains",
    "plot_eigenvalues",
    "plot_human_gains",
    "plot_trajectories",
    "write_paper_figures",
    "write_summary_table",
]

#: Modes in the order they are drawn and tabulated (others follow, sorted).

#: File names written by :func:`write_paper_figures`, in order.
FIGURE_NAMES: tuple[str, ...] = (
    "trajectories.png",
    "human_gains.png",
    "automation_gains.png",
    "automation_cost.png",
    "eigenvalues.png",
)

DPI = 110
MAX_POINTS = 3000
ERROR_BAND = metrics.SETTLE_TOL  # the relative error band of K̂_h (settle criterion)

# the paper's convention: non-adaptive solid, adaptive dashed; the oracle thin and dotted-ish
_STYLE: dict[str, dict[str, Any]] = {
    "fixed": {"color": "tab:red", "linestyle": "-", "linewidth": 1.4, "label": "fixed"},
    "adaptive": {"color": "tab:blue", "linestyle": "--", "linewidth": 1.6, "label": "adaptive"},
    "oracle": {
        "color": "tab:green",
        "linestyle": "-",
        "linewidth": 0.7,
        "alpha": 0.9,
        "label": "oracle",
    },
}
_OTHER_STYLE: dict[str, Any] = {"color": "tab:gray", "linestyle": ":", "linewidth": 1.0}
_ENTRY_COLORS = ("tab:blue", "tab:orange", "tab:green")
_GAIN_UNITS = ("1/m", "1/m", "1/rad")
_COST_UNITS = ("1/m²", "1/m²", "1/rad²")


# --------------------------------------------------------------------------- helpers
def _ordered(runs: Mapping[str, Run]) -> list[str]:
    """Modes of ``runs`` in :data:`MODE_ORDER`, unknown modes after them (sorted)."""
    known = [m for m in MODE_ORDER if m in runs]
    return known + sorted(m for m in runs if m not in MODE_ORDER)


def _style(mode: str, **extra: Any) -> dict[str, Any]:
    """Line style of ``mode`` (a copy), with ``label`` defaulting to the mode name."""
    style = dict(_STYLE.get(mode, {**_OTHER_STYLE, "label": mode}))
    style.update(extra)
    return style


def _stride(n: int, max_points: int) -> slice:
    """A slice keeping at most about ``max_points`` of ``n`` samples (always the last one is
    within one stride of the end)."""
    step = max(1, math.ceil(n / max(2, max_points)))
    return slice(None, None, step)


def _change_time(run: Run) -> float | None:
    """Time of the simulated human's first cost change, s (None if it never changes)."""
    schedule = run.config.human.schedule
    return float(schedule[0].t_s) if schedule else None


def _mark_change(ax: Axes, t_ch: float | None, *, label: bool = False) -> None:
    """Vertical dashed line at the change time ``t_ch`` (nothing if None)."""
    if t_ch is not None:
        ax.axvline(
            t_ch,
            color="0.35",
            linestyle="--",
            linewidth=1.0,
            zorder=0.5,
            label=f"change of Q_h (t = {t_ch:g} s)" if label else None,
        )


def _first(runs: Mapping[str, Run], prefer: Sequence[str]) -> tuple[str, Run]:
    """The first of ``prefer`` present in ``runs``, else the first run in drawing order."""
    for mode in prefer:
        if mode in runs:
            return mode, runs[mode]
    mode = _ordered(runs)[0]
    return mode, runs[mode]


def _new_figure(
    width: float,
    height: float,
    *,
    left: float = 0.09,
    right: float = 0.78,
    bottom: float = 0.08,
    top: float = 0.93,
    hspace: float = 0.22,
) -> Figure:
    """A figure with fixed margins (fractions of the figure), room for legends at the right.

    Fixed margins rather than the constrained layout engine: it costs a layout pass per save
    (about 40 % of the time here) for margins that are known in advance.
    """
    fig = Figure(figsize=(width, height), dpi=DPI)
    fig.subplots_adjust(left=left, right=right, bottom=bottom, top=top, hspace=hspace)
    return fig


def _legend_right(ax: Axes, **kwargs: Any) -> None:
    """Legend outside the axes, to its right, top-aligned (never hides a curve)."""
    ax.legend(
        loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize="small", **kwargs
    )


# --------------------------------------------------------------------------- figures
def plot_trajectories(
    runs: Mapping[str, Run], *, track: Track | None = None, max_points: int = MAX_POINTS
) -> Figure:
    r"""Manipulator deviation over time and the tip paths in the world after the change.

    Top: ``d_m(t)`` [m] of every run (fixed solid, adaptive dashed, oracle thin). Bottom: a
    top-down world view of the part of the run after the human's change (the lap that holds
    it, from the change on; the last lap when there is no change) with the road, the
    manipulator reference ``c(s) + r_m(s) n(s)`` and the tip ``c(s) + (r_m + d_m) n(s)`` per
    run, and an inset zoomed where adaptive and fixed differ most (``d_m`` is centimetres on
    a track of tens of metres).

    Parameters
    ----------
    runs : mapping of str to Run
        Runs keyed by mode, at least one, all of the same scenario and seed.
    track : Track, optional
        The runs' track; default: built from the first run's ``config.scenario`` and seed.
    max_points : int
        Most samples drawn per line.

    Returns
    -------
    matplotlib.figure.Figure
    """
    modes = _ordered(runs)
    _, ref_run = _first(runs, CONTROLLER_MODES)
    cfg = ref_run.config
    if track is None:
        track = build_track(cfg.scenario, cfg.seed)
    t_ch = _change_time(ref_run)

    fig = _new_figure(11.5, 8.6, left=0.075, right=0.80, bottom=0.065, top=0.95, hspace=0.28)
    gs = fig.add_gridspec(2, 1, height_ratios=[1.0, 1.9])
    ax_t = fig.add_subplot(gs[0])
    ax_w = fig.add_subplot(gs[1])

    # --- d_m over time
    for mode in modes:
        r = runs[mode]
        sl = _stride(len(r.t), max_points)
        ax_t.plot(r.t[sl], r.x[sl, 0], **_style(mode))
    ax_t.axhline(0.0, color="0.6", linewidth=0.6, zorder=0.4)
    _mark_change(ax_t, t_ch, label=True)
    ax_t.set_xlabel("time t [s]")
    ax_t.set_ylabel("manipulator deviation d_m [m]")
    ax_t.set_title("Manipulator deviation from its reference")
    ax_t.set_xlim(ref_run.t[0], ref_run.t[-1])
    ax_t.grid(True, alpha=0.3)
    _legend_right(ax_t)

    # --- world view of the lap after the change
    t_end = float(ref_run.t[-1])
    lap_s = track.lap_length / track.speed  # duration of one lap, s
    if t_ch is not None and t_ch < t_end:
        t0 = t_ch
        lap = math.floor(t_ch / lap_s + 1e-9)
        t1 = min(t_end, (lap + 1) * lap_s)
        if t1 - t0 < 0.25 * lap_s:  # the change falls at a lap's end: show the next lap too
            t1 = min(t_end, (lap + 2) * lap_s)
        title = f"World view after the change, t ∈ [{t0:g}, {t1:.4g}] s (lap {lap + 1})"
    else:
        lap = max(0, track.laps - 1)
        t0, t1 = lap * lap_s, t_end
        title = f"World view of the last lap, t ∈ [{t0:.4g}, {t1:.4g}] s"
    smp = track.sample(ds=max(0.05, track.total_length / 4000))
    keep = (smp.s >= track.speed * t0) & (smp.s <= track.speed * t1)
    ax_w.plot(*smp.left_edge[keep].T, color="0.55", linewidth=0.9, label="road edges")
    ax_w.plot(*smp.right_edge[keep].T, color="0.55", linewidth=0.9)
    ax_w.plot(*smp.centre[keep].T, color="0.75", linewidth=0.8, linestyle="-.", label="road centre")
    ax_w.plot(*smp.reference[keep].T, color="black", linewidth=1.0, label="manipulator reference")

    tips: dict[str, np.ndarray] = {}
    for mode in modes:
        r = runs[mode]
        m = np.flatnonzero((r.t >= t0) & (r.t <= t1))
        if len(m) < 2:
            continue
        m = m[_stride(len(m), max_points)]
        pose = world_pose(track, track.speed * r.t[m], r.x[m])
        tips[mode] = pose.tip
        ax_w.plot(*pose.tip.T, **_style(mode, label=f"tip, {mode}"))
    ax_w.set_aspect("equal", adjustable="datalim")
    ax_w.set_xlabel("world x [m]")
    ax_w.set_ylabel("world y [m]")
    ax_w.set_title(title)
    ax_w.grid(True, alpha=0.3)
    _legend_right(ax_w)
    start = smp.centre[keep][0] if keep.any() else None
    if start is not None:
        ax_w.plot(*start, marker="o", color="0.3", markersize=5, linestyle="none")
        ax_w.annotate("start", start, textcoords="offset points", xytext=(6, -12), fontsize=8)

    _zoom_inset(ax_w, runs, tips, t0, t1, max_points)
    return fig


def _zoom_inset(
    ax: Axes,
    runs: Mapping[str, Run],
    tips: Mapping[str, np.ndarray],
    t0: float,
    t1: float,
    max_points: int,
) -> None:
    """Inset of ``ax`` around the point where the adaptive and fixed tips differ most (with
    one of them missing: where the first drawn tip deviates most)."""
    if "adaptive" in runs and "fixed" in runs and "adaptive" in tips and "fixed" in tips:
        ra, rf = runs["adaptive"], runs["fixed"]
        n = min(len(ra.t), len(rf.t))
        m = np.flatnonzero((ra.t[:n] >= t0) & (ra.t[:n] <= t1))
        m = m[_stride(len(m), max_points)]
        diff = np.abs(ra.x[m, 0] - rf.x[m, 0])
        centre = tips["fixed"][int(np.argmax(diff))]
        half = max(0.3, 4.0 * float(np.max(diff)))  # a few times the adaptive-fixed gap
    else:
        mode, tip = next(iter(tips.items()), (None, None))
        if tip is None or mode is None:
            return
        r = runs[mode]
        m = np.flatnonzero((r.t >= t0) & (r.t <= t1))
        m = m[_stride(len(m), max_points)]
        k = int(np.argmax(np.abs(r.x[m, 0])))
        centre = tip[k]
        half = max(0.3, 1.2 * float(abs(r.x[m[k], 0])))  # the largest deviation
    ins = ax.inset_axes(_free_corner(ax, centre))
    for line in ax.get_lines():
        ins.plot(*line.get_data(), **_line_kwargs(line))
    ins.set_xlim(centre[0] - half, centre[0] + half)
    ins.set_ylim(centre[1] - half, centre[1] + half)
    ins.set_aspect("equal", adjustable="box")
    ins.tick_params(labelsize=7)
    ins.set_title(f"zoom ±{half:.2g} m", fontsize=8)
    ins.grid(True, alpha=0.3)
    ax.indicate_inset_zoom(ins, edgecolor="tab:purple", linewidth=0.8)


def _free_corner(ax: Axes, avoid: np.ndarray, *, w: float = 0.36, h: float = 0.38) -> list[float]:
    """Bounds ``[x0, y0, w, h]`` (axes fractions) of the corner of ``ax`` holding the fewest
    points of its lines and not the point ``avoid`` (data coordinates)."""
    ax.apply_aspect()  # settle the equal-aspect limits before mapping to axes fractions
    to_axes = ax.transLimits
    pts = [np.column_stack(line.get_data()) for line in ax.get_lines()]
    xy = to_axes.transform(np.vstack(pts)) if pts else np.empty((0, 2))
    p = to_axes.transform(np.asarray(avoid, dtype=float)[None, :])[0]
    best, best_count = None, np.inf
    for x0, y0 in ((0.62, 0.04), (0.62, 0.58), (0.02, 0.58), (0.02, 0.04)):
        pad = 0.03  # keep clear of the zoomed point by a margin
        if x0 - pad <= p[0] <= x0 + w + pad and y0 - pad <= p[1] <= y0 + h + pad:
            continue
        inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x0 + w) & (xy[:, 1] >= y0) & (xy[:, 1] <= y0 + h)
        count = int(np.count_nonzero(inside))
        if count < best_count:
            best, best_count = [x0, y0, w, h], count
    return best if best is not None else [0.62, 0.04, w, h]


def _line_kwargs(line: Any) -> dict[str, Any]:
    """Style of a drawn line, to repeat it in an inset."""
    return {
        "color": line.get_color(),
        "linestyle": line.get_linestyle(),
        "linewidth": line.get_linewidth(),
        "alpha": line.get_alpha(),
        "marker": line.get_marker(),
        "markersize": line.get_markersize(),
    }


def plot_human_gains(runs: Mapping[str, Run], *, max_points: int = MAX_POINTS) -> Figure:
    r"""The human's gain ``K_h = [k_1, k_2, k_3]`` true and estimated, and the estimate's error.

    Top: the three entries of the true ``K_h(t)`` (solid) and of the RLS estimate
    ``K̂_h(t)`` (dashed) of the adaptive run (another run if it is missing). Bottom, log scale:
    ``e_K(t) = |K̂_h - K_h| / |K_h|`` with the 10 % band and, if the estimate settles, the
    time it enters the band for good after the change.

    Parameters
    ----------
    runs : mapping of str to Run
        Runs keyed by mode, at least one.
    max_points : int
        Most samples drawn per line.

    Returns
    -------
    matplotlib.figure.Figure
    """
    mode, r = _first(runs, ("adaptive", "oracle", "fixed"))
    t_ch = _change_time(r)
    sl = _stride(len(r.t), max_points)
    t = r.t[sl]

    fig = _new_figure(10.0, 7.0)
    ax_k, ax_e = fig.subplots(2, 1, sharex=True, height_ratios=[1.6, 1.0])
    for i, color in enumerate(_ENTRY_COLORS):
        unit = _GAIN_UNITS[i]
        ax_k.plot(t, r.K_h_true[sl, i], color=color, linewidth=1.6, label=f"k_h,{i + 1} [{unit}]")
        ax_k.plot(
            t,
            r.K_h_hat[sl, i],
            color=color,
            linestyle="--",
            linewidth=1.4,
            label=f"k̂_h,{i + 1} (RLS)",
        )
    ax_k.axhline(0.0, color="0.6", linewidth=0.6, zorder=0.4)
    _mark_change(ax_k, t_ch, label=True)
    ax_k.set_ylabel("human gain K_h [1/m, 1/m, 1/rad]")
    ax_k.set_title(
        f"Feedback gains of the human operator ({mode} run): true solid, estimated dashed"
    )
    ax_k.grid(True, alpha=0.3)
    _legend_right(ax_k)

    err_all = metrics.relative_gain_error(r.K_h_hat, r.K_h_true)
    err = err_all[sl]
    floor = 1e-4
    ax_e.semilogy(
        t, np.clip(err, floor, None), color="black", linewidth=1.2, label="|K̂_h − K_h| / |K_h|"
    )
    ax_e.axhspan(floor, ERROR_BAND, color="tab:green", alpha=0.12, label="10 % band")
    ax_e.axhline(ERROR_BAND, color="tab:green", linestyle="--", linewidth=1.0)
    _mark_change(ax_e, t_ch)
    if t_ch is not None:
        settle = metrics.settle_time(r.t, err_all, t_ch, tol=ERROR_BAND)
        if settle is not None:
            ax_e.axvline(
                t_ch + settle,
                color="tab:green",
                linestyle=":",
                linewidth=1.2,
                label=f"within 10 % from t = {t_ch + settle:.3g} s",
            )
    finite = err[np.isfinite(err)]
    top = max(1.0, float(np.max(finite)) * 2.0) if len(finite) else 1.0
    ax_e.set_ylim(floor, top)
    ax_e.set_xlabel("time t [s]")
    ax_e.set_ylabel("relative error e_K [-]")
    ax_e.set_xlim(r.t[0], r.t[-1])
    ax_e.grid(True, which="both", alpha=0.25)
    _legend_right(ax_e)
    return fig


def plot_automation_gains(runs: Mapping[str, Run], *, max_points: int = MAX_POINTS) -> Figure:
    r"""The automation's gain ``K_a(t) = [k_a,1, k_a,2, k_a,3]`` of every run, one panel per
    entry (fixed solid, adaptive dashed, oracle thin).

    Parameters
    ----------
    runs : mapping of str to Run
        Runs keyed by mode, at least one.
    max_points : int
        Most samples drawn per line.

    Returns
    -------
    matplotlib.figure.Figure
    """
    modes = _ordered(runs)
    _, ref_run = _first(runs, CONTROLLER_MODES)
    t_ch = _change_time(ref_run)
    fig = _new_figure(10.0, 7.5)
    axes = fig.subplots(3, 1, sharex=True)
    for i, ax in enumerate(axes):
        for mode in modes:
            r = runs[mode]
            sl = _stride(len(r.t), max_points)
            ax.plot(r.t[sl], r.K_a[sl, i], **_style(mode))
        _mark_change(ax, t_ch, label=i == 0)
        ax.set_ylabel(f"k_a,{i + 1} [{_GAIN_UNITS[i]}]")
        ax.grid(True, alpha=0.3)
        _pad_ylim(ax)
    axes[0].set_title("Feedback gains of the automation K_a")
    _legend_right(axes[0])
    axes[-1].set_xlabel("time t [s]")
    axes[-1].set_xlim(ref_run.t[0], ref_run.t[-1])
    return fig


def _pad_ylim(ax: Axes, *, frac: float = 0.08, min_span: float = 0.05) -> None:
    """Widen a nearly flat y range so a constant line does not sit on the frame."""
    lo, hi = ax.get_ylim()
    if hi - lo < min_span:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.5 * min_span, mid + 0.5 * min_span
    pad = frac * (hi - lo)
    ax.set_ylim(lo - pad, hi + pad)


def plot_automation_cost(runs: Mapping[str, Run], *, max_points: int = MAX_POINTS) -> Figure:
    r"""The diagonal of the automation's state weight ``Q_a(t) = diag(q_1, q_2, q_3)``.

    Top: all three entries of the adaptive run (another run if it is missing). Bottom: a
    zoom on the entries that are small next to the largest one (the paper's lower panel).

    Parameters
    ----------
    runs : mapping of str to Run
        Runs keyed by mode, at least one.
    max_points : int
        Most samples drawn per line.

    Returns
    -------
    matplotlib.figure.Figure
    """
    mode, r = _first(runs, ("adaptive", "oracle", "fixed"))
    t_ch = _change_time(r)
    sl = _stride(len(r.t), max_points)
    t, q = r.t[sl], r.q_a[sl]
    fig = _new_figure(10.0, 7.0)
    ax_all, ax_zoom = fig.subplots(2, 1, sharex=True)
    peak = np.nanmax(np.abs(q), axis=0)
    big = float(np.nanmax(peak)) if np.isfinite(peak).any() else 0.0
    small = [i for i in range(3) if np.isfinite(peak[i]) and peak[i] < 0.25 * big]
    if not small:  # nothing stands out: zoom on the two smallest
        small = sorted(range(3), key=lambda i: peak[i])[:2]
    for i, color in enumerate(_ENTRY_COLORS):
        label = f"q_a,{i + 1} [{_COST_UNITS[i]}]"
        ax_all.plot(t, q[:, i], color=color, linewidth=1.5, label=label)
        if i in small:
            ax_zoom.plot(t, q[:, i], color=color, linewidth=1.5, label=label)
    for ax in (ax_all, ax_zoom):
        _mark_change(ax, t_ch, label=ax is ax_all)
        ax.grid(True, alpha=0.3)
        ax.set_ylabel("diag Q_a")
        _legend_right(ax)
    ax_all.set_ylim(bottom=min(0.0, float(np.nanmin(q)) if np.isfinite(q).any() else 0.0))
    _pad_ylim(ax_zoom)
    ax_all.set_title(f"Diagonal of the automation's cost Q_a ({mode} run)")
    ax_zoom.set_title("detail of the small entries", fontsize="medium")
    ax_zoom.set_xlabel("time t [s]")
    ax_zoom.set_xlim(r.t[0], r.t[-1])
    return fig


def plot_eigenvalues(runs: Mapping[str, Run], *, max_points: int = MAX_POINTS) -> Figure:
    r"""Real parts of the eigenvalues of the true closed loop ``A - B_h K_h - B_a K_a``.

    Top: all three of every run (fixed solid, adaptive dashed, oracle thin), with 0 (the
    stability limit) marked. Bottom: a zoom on the slowest pair (the ones nearest 0), with
    each run's maximum in the legend.

    Parameters
    ----------
    runs : mapping of str to Run
        Runs keyed by mode, at least one.
    max_points : int
        Most samples drawn per line.

    Returns
    -------
    matplotlib.figure.Figure
    """
    modes = _ordered(runs)
    _, ref_run = _first(runs, CONTROLLER_MODES)
    t_ch = _change_time(ref_run)
    fig = _new_figure(10.0, 7.0)
    ax_all, ax_zoom = fig.subplots(2, 1, sharex=True, height_ratios=[1.0, 1.2])
    lo_zoom, hi_zoom = np.inf, -np.inf
    for mode in modes:
        r = runs[mode]
        sl = _stride(len(r.t), max_points)
        eig = np.sort(r.eig_true[sl], axis=1)
        worst = float(np.nanmax(r.eig_true))
        for j in range(eig.shape[1]):
            lab = mode if j == 0 else None
            ax_all.plot(r.t[sl], eig[:, j], **_style(mode, label=lab))
        slow = eig[:, -2:] if eig.shape[1] > 1 else eig
        for j in range(slow.shape[1]):
            lab = f"{mode}, max {worst:.3g} 1/s" if j == 0 else None
            ax_zoom.plot(r.t[sl], slow[:, j], **_style(mode, label=lab))
        lo_zoom = min(lo_zoom, float(np.nanmin(slow)))
        hi_zoom = max(hi_zoom, float(np.nanmax(slow)))
    for ax in (ax_all, ax_zoom):
        ax.axhline(0.0, color="black", linewidth=1.2, label="stability limit Re λ = 0")
        _mark_change(ax, t_ch, label=ax is ax_all)
        ax.set_ylabel("Re λ(A_cl) [1/s]")
        ax.grid(True, alpha=0.3)
        _legend_right(ax)
    if np.isfinite(lo_zoom):
        span = max(hi_zoom, 0.0) - lo_zoom
        ax_zoom.set_ylim(lo_zoom - 0.1 * span, max(hi_zoom, 0.0) + 0.1 * span)
    ax_all.set_title("Real parts of the closed-loop eigenvalues (true human gain)")
    ax_zoom.set_title("detail of the slowest pair", fontsize="medium")
    ax_zoom.set_xlabel("time t [s]")
    ax_zoom.set_xlim(ref_run.t[0], ref_run.t[-1])
    return fig


# --------------------------------------------------------------------------- writing
def write_paper_figures(
    runs: Mapping[str, Run],
    out_dir: str | Path,
    *,
    track: Track | None = None,
    max_points: int = MAX_POINTS,
    dpi: int = DPI,
) -> list[Path]:
    r"""Write the five figures of the paper's section 4 for ``runs`` into ``out_dir``.

    Parameters
    ----------
    runs : mapping of str to Run
        Runs of :func:`~hitl_app.sim.run.run_headless` keyed by mode (``"adaptive"``,
        ``"fixed"``, ``"oracle"``; any may be missing, at least one must be present), all of
        the same scenario and seed.
    out_dir : str or Path
        Directory for the PNG files; created if missing.
    track : Track, optional
        The runs' track (built from the first run's config if not given).
    max_points : int
        Most samples drawn per line (longer runs are thinned).
    dpi : int
        Resolution of the PNG files.

    Returns
    -------
    list of Path
        The files written, in the order of :data:`FIGURE_NAMES`.

    Raises
    ------
    ValueError
        If ``runs`` is empty.
    """
    if not runs:
        raise ValueError("runs must hold at least one run, got none")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = (
        ("trajectories.png", lambda: plot_trajectories(runs, track=track, max_points=max_points)),
        ("human_gains.png", lambda: plot_human_gains(runs, max_points=max_points)),
        ("automation_gains.png", lambda: plot_automation_gains(runs, max_points=max_points)),
        ("automation_cost.png", lambda: plot_automation_cost(runs, max_points=max_points)),
        ("eigenvalues.png", lambda: plot_eigenvalues(runs, max_points=max_points)),
    )
    paths: list[Path] = []
    for name, build in figures:
        fig = build()
        path = out / name
        fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": 3})
        fig.clear()  # drop the artists now; the figure is in no registry, so it is collected
        paths.append(path)
    return paths


_TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("rmse", "rmse [m]"),
    ("rmse_before", "rmse_before [m]"),
    ("rmse_after", "rmse_after [m]"),
    ("J_g", "J_g"),
    ("adaptations", "adaptations"),
    ("settle_s", "settle [s]"),
    ("max_eig_real", "max Re λ [1/s]"),
)


def _fmt(value: Any) -> str:
    """A table cell: None and NaN as ``n/a``, floats to 4 significant digits."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        return f"{value:.4g}"
    return str(value)


def _adaptations_cell(row: Mapping[str, Any]) -> str:
    """``adaptations`` if given, else ``accepted/rejected`` from ``summarize()``'s keys."""
    if "adaptations" in row:
        return _fmt(row["adaptations"])
    acc, rej = row.get("adaptations_accepted"), row.get("adaptations_rejected")
    if acc is None and rej is None:
        return "n/a"
    return f"{_fmt(acc)}/{_fmt(rej)}" if rej is not None else _fmt(acc)


def write_summary_table(summary: Mapping[str, Any]) -> str:
    r"""A plain-text table of the per-mode figures of a run summary, for printing.

    Parameters
    ----------
    summary : mapping
        ``{"scenario": str, "seed": int, "modes": {mode: {"rmse": float, "rmse_before": ...,
        "rmse_after": ..., "J_g": ..., "settle_s": ..., "max_eig_real": ...,
        "adaptations" or "adaptations_accepted" / "adaptations_rejected": int}}}``; any value
        may be None or missing (shown as ``n/a``). The adaptations column shows
        ``accepted/rejected`` when only the two counts are given.

    Returns
    -------
    str
        A header line naming the scenario and seed, then one row per mode (in the order
        fixed, adaptive, oracle, then others), columns aligned, no trailing newline.
    """
    modes_map: Mapping[str, Mapping[str, Any]] = summary.get("modes") or {}
    known = [m for m in MODE_ORDER if m in modes_map]
    modes = known + sorted(m for m in modes_map if m not in MODE_ORDER)
    header = ["mode"] + [title for _, title in _TABLE_COLUMNS]
    rows = []
    for mode in modes:
        row = modes_map[mode] or {}
        cells = [str(mode)]
        for key, _ in _TABLE_COLUMNS:
            cells.append(_adaptations_cell(row) if key == "adaptations" else _fmt(row.get(key)))
        rows.append(cells)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        first = cells[0].ljust(widths[0])
        rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
        return "  ".join([first, *rest]).rstrip()

    title = f"scenario: {_fmt(summary.get('scenario'))}   seed: {_fmt(summary.get('seed'))}"
    out = [title, line(header), line(["-" * w for w in widths])]
    out.extend(line(r) for r in rows)
    if not rows:
        out.append("(no modes)")
    return "\n".join(out)
