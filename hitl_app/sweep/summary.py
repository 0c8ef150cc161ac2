"""A markdown table of a simulate sweep: one line per cell, means over its replicates.

Per cell: RMSE of d_m after the change for fixed / adaptive / oracle, J_g incurred after the
change adaptive / fixed, the share of the oracle's improvement, the adaptations accepted and
rejected, and the online designs' Nash solves per adaptation: the adaptation's computational
cost, counted, since wall times on a shared machine are noise (``timing.csv`` has them).
"""

from __future__ import annotations

import math

import numpy as np

from hitl_app.config import MODE_ORDER
from hitl_app.sweep.spec import SweepSpec


def _mean(v) -> float:
    a = np.array([np.nan if x is None else float(x) for x in v], float)
    a = a[np.isfinite(a)]
    return float(np.mean(a)) if len(a) else float("nan")


def _fmt(v: float, spec: str) -> str:
    return "—" if not math.isfinite(v) else format(v, spec)


def cell_rows(table, spec: SweepSpec) -> list[dict]:
    """One dict per cell: its labels and the means over its replicates (see module)."""
    d = table.to_pydict()
    label_cols = [f"{a.key}.label" if f"{a.key}.label" in d else a.key for a in spec.axes]
    out = []
    for cell in sorted(set(d["cell"])):
        idx = [i for i, c in enumerate(d["cell"]) if c == cell]

        def col(name, mode, idx=idx):
            return [d[name][i] for i in idx if d["mode"][i] == mode]

        acc, rej = (
            sum(col("adaptations_accepted", "adaptive")),
            sum(col("adaptations_rejected", "adaptive")),
        )
        solves = sum(col("design_nash_solves", "adaptive"))
        fa, fx = col("J_g_after", "adaptive"), col("J_g_after", "fixed")
        reps = [d["replicate"][i] for i in idx if d["mode"][i] == "adaptive"]
        out.append(
            {
                "cell": cell,
                "labels": [str(d[c][idx[0]]) for c in label_cols],
                "replicates": len(reps),
                "rmse": {m: _mean(col("rmse_after", m)) for m in MODE_ORDER},
                "J_g_ratio": _mean([a / f for a, f in zip(fa, fx, strict=True) if a and f]),
                "share": _mean(col("share_of_oracle", "adaptive")),
                "accepted": acc,
                "rejected": rej,
                "solves_per_adaptation": solves / (acc + rej) if acc + rej else float("nan"),
            }
        )
    return out


def format_cells(table, spec: SweepSpec) -> str:
    """The markdown table (module docstring)."""
    keys = [a.key for a in spec.axes]
    head = (
        "| " + " | ".join(keys) + " | RMSE after, fixed / adaptive / oracle (m)"
        " | J_g after, adaptive / fixed | share of the oracle | accepted / rejected"
        " | Nash solves per adaptation |"
    )
    lines = [head, "|" + "---|" * (len(keys) + 5)]
    for r in cell_rows(table, spec):
        rm = r["rmse"]
        lines.append(
            "| "
            + " | ".join(r["labels"])
            + f" | {_fmt(rm['fixed'], '.4f')} / {_fmt(rm['adaptive'], '.4f')} /"
            f" {_fmt(rm['oracle'], '.4f')} | {_fmt(r['J_g_ratio'], '.3f')}"
            f" | {_fmt(r['share'], '.0%')} | {r['accepted']} / {r['rejected']}"
            f" | {_fmt(r['solves_per_adaptation'], '.1f')} |"
        )
    return "\n".join(lines)
