"""The robustness grid: fixed, adaptive and oracle for participants that are not ideal.

A simulated participant is a model of a person, not a person. The adaptation is judged on a
grid of participant models (``hitl_app/presets/participants``) and single departures from
the ideal LQ player, each cell run for several seeds::

    share of the oracle = (RMSE_fixed - RMSE_adaptive) / (RMSE_fixed - RMSE_oracle)
                          (and the same in J_g incurred)
    adaptive / fixed    = RMSE_adaptive / RMSE_fixed   (and the same for J_g incurred)

both over the time after the participant's change of cost. Targets (issue 10): adaptive is
never worse than fixed by more than 2 % in any cell (RMSE and J_g); it reaches at least half
of the oracle's improvement for an LQ player with delay up to 0.3 s, saturation or coloured
remnant; the ideal paper case keeps 90 %. Deterministic: the same seeds, the same table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hitl_app.config import (
    CONTROLLER_MODES,
    apply_overrides,
    load_preset,
    with_participant_model,
)
from hitl_app.sim.simulate import change_time, incurred_global_cost, run_headless, summarize

__all__ = ["CELLS", "Cell", "CellResult", "format_table", "run_cell", "summarize_cells"]

MODES = CONTROLLER_MODES


@dataclass(frozen=True)
class Cell:
    """One participant of the grid: a named model plus settings on top of it."""

    name: str
    model: str
    overrides: tuple[str, ...] = ()
    lq_player: bool = False  # an LQ player with delay, saturation or coloured remnant
    description: str = ""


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
    Cell("keyboard", "keyboard", description="the typical person on on/off arrow keys"),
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
)


@dataclass(frozen=True)
class CellResult:
    """The three modes of one cell and seed: RMSE of d_m and J_g incurred after the change."""

    cell: str
    seed: int
    rmse: dict[str, float]
    J_g: dict[str, float]
    accepted: int
    rejected: int
    reasons: dict[str, int]

    @property
    def ratio(self) -> float:
        return self.rmse["adaptive"] / self.rmse["fixed"]

    @property
    def J_g_ratio(self) -> float:
        return self.J_g["adaptive"] / self.J_g["fixed"]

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
    rmse, J_g = {}, {}
    accepted = rejected = 0
    reasons: dict[str, int] = {}
    for mode in MODES:
        run = run_headless(cfg, mode)
        s = summarize(run)
        rmse[mode] = float(s["rmse_after"] if s["rmse_after"] is not None else s["rmse"])
        J_g[mode] = incurred_global_cost(run, since=change_time(cfg) or 0.0)
        if mode == "adaptive":
            accepted, rejected = s["adaptations_accepted"], s["adaptations_rejected"]
            reasons = dict(s["rejection_reasons"])
    return CellResult(cell.name, seed, rmse, J_g, accepted, rejected, reasons)


def summarize_cells(results: list[CellResult]) -> list[dict]:
    """One row per cell: medians over the seeds, the worst seed, and the targets' verdicts."""
    by_cell: dict[str, list[CellResult]] = {}
    for r in results:
        by_cell.setdefault(r.cell, []).append(r)
    cells = {c.name: c for c in CELLS}
    rows = []
    for name, rs in by_cell.items():
        cell = cells.get(name, Cell(name, "?"))
        ratio = float(np.median([r.ratio for r in rs]))
        J_ratio = float(np.median([r.J_g_ratio for r in rs]))
        shares = [r.share for r in rs if np.isfinite(r.share)]
        share = float(np.median(shares)) if shares else float("nan")
        J_shares = [r.J_g_share for r in rs if np.isfinite(r.J_g_share)]
        row = {
            "cell": name,
            "seeds": len(rs),
            "rmse_fixed": float(np.median([r.rmse["fixed"] for r in rs])),
            "rmse_adaptive": float(np.median([r.rmse["adaptive"] for r in rs])),
            "rmse_oracle": float(np.median([r.rmse["oracle"] for r in rs])),
            "adaptive_over_fixed": ratio,
            "adaptive_over_fixed_worst": float(max(r.ratio for r in rs)),
            "J_g_adaptive_over_fixed": J_ratio,
            "J_g_adaptive_over_fixed_worst": float(max(r.J_g_ratio for r in rs)),
            "share_of_oracle": share,
            "J_g_share_of_oracle": float(np.median(J_shares)) if J_shares else float("nan"),
            "accepted": sum(r.accepted for r in rs),
            "rejected": sum(r.rejected for r in rs),
            "reasons": _add(r.reasons for r in rs),
            "no_harm": ratio <= 1.02 and J_ratio <= 1.02,
        }
        if cell.lq_player:
            row["half_of_oracle"] = bool(np.isfinite(share) and share >= 0.5)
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
    """The markdown table the README quotes."""
    lines = [
        "| participant | RMSE fixed / adaptive / oracle (m) | adaptive / fixed (worst seed)"
        " | J_g adaptive / fixed (worst) | share of the oracle, RMSE / J_g | accepted / rejected,"
        " main reasons |",
        "|---|---|---|---|---|---|",
    ]

    def pct(v: float) -> str:
        return "—" if not np.isfinite(v) else f"{v:.0%}"

    for r in rows:
        share = f"{pct(r['share_of_oracle'])} / {pct(r.get('J_g_share_of_oracle', float('nan')))}"
        reasons = ", ".join(f"{k} {v}" for k, v in list(r["reasons"].items())[:2])
        lines.append(
            f"| {r['cell']} | {r['rmse_fixed']:.4f} / {r['rmse_adaptive']:.4f} /"
            f" {r['rmse_oracle']:.4f} | {r['adaptive_over_fixed']:.3f}"
            f" ({r['adaptive_over_fixed_worst']:.3f}) | {r['J_g_adaptive_over_fixed']:.3f}"
            f" ({r['J_g_adaptive_over_fixed_worst']:.3f}) | {share} |"
            f" {r['accepted']} / {r['rejected']}, {reasons} |"
        )
    return "\n".join(lines)
