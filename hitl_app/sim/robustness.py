"""The robustness grid: fixed, adaptive and oracle for participants that are not ideal.

A simulated participant is a model of a person, not a person. The adaptation is judged on a
grid of participant models (``hitl_app/presets/participants``), single departures from the
ideal LQ player, participants who are no LQ players at all (trackers, McRuer's crossover
operator, a dead band, the arrow keys) and gradual or opposite changes, each cell run for
several seeds::

    share of the oracle = (J_fixed - J_adaptive) / (J_fixed - J_oracle)
                          (J_g incurred, and the same in the RMSE of d_m)
    adaptive / fixed    = J_adaptive / J_fixed     (and the same for the RMSE)

both over the time after the participant's first change. The oracle is the paper's (an
instant re-design with the true cost) for an LQ player with step changes, and the best fixed
automation for the participant's known law otherwise (:mod:`hitl_app.sim.oracle`). Per cell:
the median over the seeds, the worst seed, and a bootstrap confidence interval of the
median share (:func:`summarize_cells`). Targets (issues 10 and 22): adaptive's J_g after the
change at most 1.02 x fixed in every cell and seed; at least half of the oracle's J_g
improvement (median) for the participants of ``target_share`` where the oracle gains at
least 3 %; the ideal paper case 90 %. J_g is the objective, and it can cost the tip's
tracking: after the opposite change (Q_h 0.5 -> 50) the oracle's own RMSE rises. Deterministic:
the same seeds, the same table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hitl_app.config import (
    CONTROLLER_MODES,
    apply_overrides,
    load_preset,
    with_participant_model,
)
from hitl_app.sim.run import run_headless, summarize

__all__ = ["CELLS", "Cell", "CellResult", "format_table", "run_cell", "summarize_cells"]


@dataclass(frozen=True)
class Cell:
    """One participant of the grid: a named model plus settings on top of it."""

    name: str
    model: str
    overrides: tuple[str, ...] = ()
    lq_player: bool = False  # an LQ player with delay, saturation or coloured remnant
    description: str = ""
    target_share: bool = False  # issue 22's target: half of the oracle's J_g improvement


_DRIFT = 'human.schedule=[{"t_s": 60.0, "Q_h": [0.5, 0.2, 0.2], "ramp_s": 60.0}]'
_OPPOSITE = (
    "human.Q_h=[0.5, 0.2, 0.2]",
    'human.schedule=[{"t_s": 60.0, "Q_h": [50.0, 0.2, 0.2]}]',
)

CELLS: tuple[Cell, ...] = (
    Cell("ideal", "ideal", description="the paper's LQ player, white noise"),
    Cell("delay 0.1 s", "ideal", ("human.reaction_delay_s=0.1",), True, "visuo-motor delay"),
    Cell("delay 0.2 s", "ideal", ("human.reaction_delay_s=0.2",), True),
    Cell("delay 0.3 s", "ideal", ("human.reaction_delay_s=0.3",), True),
    Cell("lag 0.1 s", "ideal", ("human.lag_s=0.1",), True, "neuromuscular lag"),
    Cell("end stop 1.0", "ideal", ("human.u_max=1.0",), True, "the slider's full deflection"),
    Cell(
        "coloured remnant",
        "ideal",
        ("human.noise_corr_s=0.2", "human.noise_std=0.02"),
        True,
        "first-order remnant, 0.2 s",
    ),
    Cell("typical", "typical", description="delay 0.2, lag 0.1, end stop, coloured remnant"),
    Cell(
        "keyboard",
        "keyboard",
        description="the typical person on on/off arrow keys",
        target_share=True,
    ),
    Cell(
        "other change",
        "typical",
        ('human.schedule=[{"t_s": 60.0, "Q_h": [5.0, 0.2, 0.2]}]',),
        description="typical; Q_h,1 falls to 5 instead of 0.5",
    ),
    Cell(
        "short 30 s",
        "typical",
        ("scenario.duration_s=30", 'human.schedule=[{"t_s": 10.0, "Q_h": [0.5, 0.2, 0.2]}]'),
        description="typical; a 30 s trial, the change at 10 s",
    ),
    Cell(
        "Q_g x 0.3",
        "typical",
        ("game.Q_g=[10.5,0.3,0.9]",),
        description="typical; the global objective weighs the inputs up (Q_g x 0.3): the"
        " re-design that lowers x0' P_g x0 raises the cost on the track",
    ),
    Cell(
        "tracker k=2",
        "tracker",
        description="watches only the tip: u_h = -2 d_m(t - 0.25 s) + remnant",
        target_share=True,
    ),
    Cell(
        "tracker k=4",
        "tracker",
        ("human.tracker_gain=4.0",),
        description="the same with k = 4",
        target_share=True,
    ),
    Cell(
        "crossover",
        "crossover",
        description="McRuer's crossover operator fitted to the plant (2.4 rad/s, 42 deg)",
        target_share=True,
    ),
    Cell(
        "crossover, end stop",
        "crossover",
        ("human.u_max=1.0",),
        description="the same on the slider with its end stop",
        target_share=True,
    ),
    Cell(
        "dead band 0.05 m",
        "typical",
        ("human.dead_band_m=0.05",),
        description="typical; no input while |d_m| seen < 0.05 m",
        target_share=True,
    ),
    Cell(
        "heavy remnant",
        "typical",
        ("human.noise_std=0.06", "human.noise_corr_s=0.5", "human.reaction_delay_s=0.3"),
        description="typical with a remnant of 0.06, 0.5 s and a 0.3 s delay",
        target_share=True,
    ),
    Cell(
        "drift 50 -> 0.5",
        "typical",
        (_DRIFT,),
        description="typical; Q_h,1 drifts from 50 to 0.5 over 60 s (ramp_s), not a step",
        target_share=True,
    ),
    Cell(
        "opposite 0.5 -> 50",
        "typical",
        _OPPOSITE,
        description="typical; Q_h,1 rises from 0.5 to 50 at 60 s (the design assumes 0.5)",
    ),
)

#: The rows of issue 22 (participants who are no LQ players, gradual and opposite changes).
NEW_CELLS: tuple[str, ...] = tuple(c.name for c in CELLS[12:])


@dataclass(frozen=True)
class CellResult:
    """The three modes of one cell and seed: RMSE of d_m and J_g incurred after the change,
    and how far the vehicle strayed (adaptive mode)."""

    cell: str
    seed: int
    rmse: dict[str, float]
    J_g: dict[str, float]
    accepted: int
    rejected: int
    reasons: dict[str, int]
    max_abs_d_v: dict[str, float] = field(default_factory=dict)
    off_road_s: dict[str, float] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        return self.rmse["adaptive"] / self.rmse["fixed"]

    @property
    def J_g_ratio(self) -> float:
        return self.J_g["adaptive"] / self.J_g["fixed"]

    @property
    def oracle_J_g_gain(self) -> float:
        """The oracle's relative improvement of J_g over fixed."""
        return 1.0 - self.J_g["oracle"] / self.J_g["fixed"]

    @property
    def J_g_share(self) -> float:
        """The same share in J_g incurred (nan when the oracle gains nothing)."""
        gain = self.J_g["fixed"] - self.J_g["oracle"]
        if gain <= 1e-6 * self.J_g["fixed"]:
            return float("nan")
        return (self.J_g["fixed"] - self.J_g["adaptive"]) / gain

    @property
    def share(self) -> float:
        """Share of the oracle's improvement over fixed (nan when the oracle gains nothing)."""
        gain = self.rmse["fixed"] - self.rmse["oracle"]
        if gain <= 1e-6 * self.rmse["fixed"]:
            return float("nan")
        return (self.rmse["fixed"] - self.rmse["adaptive"]) / gain


def cell_config(cell: Cell, seed: int, base: str = "paper"):
    """The session config of one cell and seed."""
    cfg = with_participant_model(load_preset(base), cell.model)
    return apply_overrides(cfg, [*cell.overrides, f"seed={seed}"])


def run_cell(cell: Cell, seed: int) -> CellResult:
    """Fixed, adaptive and oracle for one cell and seed (a few seconds of CPU)."""
    cfg = cell_config(cell, seed)
    rmse, J_g, d_v, off = {}, {}, {}, {}
    accepted = rejected = 0
    reasons: dict[str, int] = {}
    for mode in CONTROLLER_MODES:
        run = run_headless(cfg, mode)
        s = summarize(run)
        rmse[mode] = float(s["rmse_after"] if s["rmse_after"] is not None else s["rmse"])
        J_g[mode] = float(s["J_g_after"] if s["J_g_after"] is not None else s["J_g"])
        d_v[mode], off[mode] = float(s["max_abs_d_v"]), float(s["off_road_s"])
        if mode == "adaptive":
            accepted, rejected = s["adaptations_accepted"], s["adaptations_rejected"]
            reasons = dict(s["rejection_reasons"])
    return CellResult(cell.name, seed, rmse, J_g, accepted, rejected, reasons, d_v, off)


def bootstrap_ci(values, *, level: float = 0.95, resamples: int = 4000, seed: int = 0):
    """(low, high): the percentile bootstrap interval of the median of ``values`` (finite
    ones), resampled over the seeds with a fixed stream; (nan, nan) for fewer than 2."""
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if v.size < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    med = np.median(v[rng.integers(0, v.size, size=(resamples, v.size))], axis=1)
    a = (1.0 - level) / 2.0
    return float(np.quantile(med, a)), float(np.quantile(med, 1.0 - a))


def summarize_cells(results: list[CellResult]) -> list[dict]:
    """One row per cell: medians over the seeds, the worst seed, the bootstrap interval of
    the median share, and the targets' verdicts."""
    by_cell: dict[str, list[CellResult]] = {}
    for r in results:
        by_cell.setdefault(r.cell, []).append(r)
    cells = {c.name: c for c in CELLS}
    rows = []
    nan = float("nan")
    for name, rs in by_cell.items():
        cell = cells.get(name, Cell(name, "?"))
        ratio = float(np.median([r.ratio for r in rs]))
        J_ratio = float(np.median([r.J_g_ratio for r in rs]))
        J_ratio_worst = float(max(r.J_g_ratio for r in rs))
        shares = [r.share for r in rs if np.isfinite(r.share)]
        share = float(np.median(shares)) if shares else nan
        J_shares = [r.J_g_share for r in rs if np.isfinite(r.J_g_share)]
        J_share = float(np.median(J_shares)) if J_shares else nan
        oracle_gain = float(np.median([r.oracle_J_g_gain for r in rs]))
        row = {
            "cell": name,
            "description": cell.description,
            "seeds": len(rs),
            "rmse_fixed": float(np.median([r.rmse["fixed"] for r in rs])),
            "rmse_adaptive": float(np.median([r.rmse["adaptive"] for r in rs])),
            "rmse_oracle": float(np.median([r.rmse["oracle"] for r in rs])),
            "J_g_fixed": float(np.median([r.J_g["fixed"] for r in rs])),
            "J_g_adaptive": float(np.median([r.J_g["adaptive"] for r in rs])),
            "J_g_oracle": float(np.median([r.J_g["oracle"] for r in rs])),
            "oracle_J_g_gain": oracle_gain,
            "oracle_J_g_gain_worst": float(min(r.oracle_J_g_gain for r in rs)),
            "adaptive_over_fixed": ratio,
            "adaptive_over_fixed_worst": float(max(r.ratio for r in rs)),
            "J_g_adaptive_over_fixed": J_ratio,
            "J_g_adaptive_over_fixed_worst": J_ratio_worst,
            "share_of_oracle": share,
            "share_of_oracle_worst": float(min(shares)) if shares else nan,
            "J_g_share_of_oracle": J_share,
            "J_g_share_of_oracle_worst": float(min(J_shares)) if J_shares else nan,
            "J_g_share_ci95": bootstrap_ci(J_shares),
            "share_ci95": bootstrap_ci(shares),
            "max_abs_d_v_adaptive_worst": float(
                max(r.max_abs_d_v.get("adaptive", nan) for r in rs)
            ),
            "off_road_s_adaptive_worst": float(max(r.off_road_s.get("adaptive", nan) for r in rs)),
            "accepted": sum(r.accepted for r in rs),
            "rejected": sum(r.rejected for r in rs),
            "reasons": _add(r.reasons for r in rs),
            # every seed, J_g and RMSE: at most 2 % above fixed
            "no_harm": J_ratio_worst <= 1.02 and max(r.ratio for r in rs) <= 1.02,
            "no_harm_J_g": J_ratio_worst <= 1.02,
        }
        if cell.lq_player:
            row["half_of_oracle"] = bool(np.isfinite(share) and share >= 0.5)
        if cell.target_share and oracle_gain >= 0.03:
            row["half_of_oracle_J_g"] = bool(np.isfinite(J_share) and J_share >= 0.5)
        if name == "ideal":
            row["ninety_percent"] = bool(np.isfinite(share) and share >= 0.9)
        rows.append(row)
    return rows


def _add(dicts) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def format_table(rows: list[dict]) -> str:
    """The markdown table of docs/results-robustness.md: J_g after the change first, RMSE
    beside it; medians over the seeds, (the worst seed), [the bootstrap 95 % interval]."""
    lines = [
        "| participant | seeds | J_g after: fixed / adaptive / oracle | oracle's J_g gain"
        " (worst) | J_g adaptive / fixed (worst) | share of the oracle, J_g (worst) [95 % CI]"
        " | RMSE after (m): fixed / adaptive / oracle | share, RMSE (worst) | adaptive: max"
        " \\|d_v\\| (m), off road (s), worst | accepted / rejected, main reasons |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(v: float) -> str:
        return "—" if not np.isfinite(v) else f"{v:.0%}"

    for r in rows:
        lo, hi = r["J_g_share_ci95"]
        ci = "" if not np.isfinite(lo) else f" [{pct(lo)}, {pct(hi)}]"
        reasons = ", ".join(f"{k} {v}" for k, v in list(r["reasons"].items())[:2])
        lines.append(
            f"| {r['cell']} | {r['seeds']} | {r['J_g_fixed']:.2f} / {r['J_g_adaptive']:.2f} /"
            f" {r['J_g_oracle']:.2f} | {pct(r['oracle_J_g_gain'])}"
            f" ({pct(r['oracle_J_g_gain_worst'])}) | {r['J_g_adaptive_over_fixed']:.3f}"
            f" ({r['J_g_adaptive_over_fixed_worst']:.3f}) | {pct(r['J_g_share_of_oracle'])}"
            f" ({pct(r['J_g_share_of_oracle_worst'])}){ci} | {r['rmse_fixed']:.4f} /"
            f" {r['rmse_adaptive']:.4f} / {r['rmse_oracle']:.4f} | {pct(r['share_of_oracle'])}"
            f" ({pct(r['share_of_oracle_worst'])}) | {r['max_abs_d_v_adaptive_worst']:.2f},"
            f" {r['off_road_s_adaptive_worst']:.1f} | {r['accepted']} / {r['rejected']},"
            f" {reasons} |"
        )
    return "\n".join(lines)
