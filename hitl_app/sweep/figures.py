"""One figure per axis: each plotted metric against the axis's setting, per mode, with 95 % CIs.

A point is the mean over every row with that setting (all replicates and the other axes'
values: a marginal effect); its bar is the 95 % confidence interval of the mean (Student t,
``n - 1`` degrees of freedom). Numeric settings share a numeric x axis; other settings (lists,
names, null) are categories in the sweep's order.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from hitl_app.sweep.spec import SweepSpec

UNITS = {
    "rmse": "m",
    "rmse_before": "m",
    "rmse_after": "m",
    "settle_s": "s",
}


def mean_ci(v: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of its ``level`` confidence interval (nan half-width for n < 2)."""
    from scipy import stats

    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    m = float(np.mean(v))
    if len(v) < 2:
        return m, float("nan")
    h = float(stats.t.ppf(0.5 + level / 2, len(v) - 1) * np.std(v, ddof=1) / math.sqrt(len(v)))
    return m, h


def axis_summary(table, key: str, metric: str) -> dict[str, list[tuple]]:
    """Per mode: (setting, mean, CI half-width, n) for every setting of ``key``, in the table's
    order of first appearance."""
    d = table.select([key, "mode", metric]).to_pydict()
    settings: list = []
    for s in d[key]:
        if s not in settings:
            settings.append(s)
    out: dict[str, list[tuple]] = {}
    modes = [m for i, m in enumerate(d["mode"]) if m not in d["mode"][:i]]
    for mode in modes:
        pts = []
        for s in settings:
            v = np.array(
                [
                    np.nan if y is None else float(y)
                    for k, m, y in zip(d[key], d["mode"], d[metric], strict=True)
                    if k == s and m == mode
                ]
            )
            if np.isfinite(v).any():
                m, h = mean_ci(v)
                pts.append((s, m, h, int(np.isfinite(v).sum())))
        if pts:
            out[str(mode)] = pts
    return out


def _slug(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", key)


def write_figures(table, spec: SweepSpec, out: Path) -> list[Path]:
    """``fig-<axis key>.png`` for every axis (one panel per metric of ``spec.figures``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for a in spec.axes:
        key = f"{a.key}.label" if f"{a.key}.label" in table.column_names else a.key
        metrics = [m for m in spec.plotted if m in table.column_names]
        fig, axs = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
        for ax, metric in zip(axs[0], metrics, strict=True):
            summ = axis_summary(table, key, metric)
            numeric = all(
                isinstance(p[0], int | float) and not isinstance(p[0], bool)
                for pts in summ.values()
                for p in pts
            )
            cats = []
            for pts in summ.values():
                cats += [p[0] for p in pts if p[0] not in cats]
            for i, (mode, pts) in enumerate(summ.items()):
                x = (
                    np.array([p[0] for p in pts], float)
                    if numeric
                    else np.array([cats.index(p[0]) for p in pts], float)
                    + 0.08 * (i - (len(summ) - 1) / 2)
                )
                y = np.array([p[1] for p in pts])
                h = np.nan_to_num(np.array([p[2] for p in pts]))
                ax.errorbar(x, y, yerr=h, marker="o", ms=4, capsize=3, label=mode)
            if not numeric:
                ax.set_xticks(range(len(cats)), [str(c) for c in cats], rotation=20, fontsize=8)
            unit = UNITS.get(metric)
            ax.set_ylabel(metric + (f" ({unit})" if unit else ""))
            ax.set_xlabel(a.key)
            ax.grid(alpha=0.3)
        axs[0][0].legend(fontsize=8)
        fig.suptitle(f"{spec.name}: mean and 95 % CI against {a.key}", fontsize=10)
        fig.tight_layout()
        path = out / f"fig-{_slug(a.key)}.png"
        fig.savefig(path, dpi=110, metadata={"Software": None})
        plt.close(fig)
        files.append(path)
    return files
