"""A linear mixed model per metric: ``metric ~ condition + period + (1 | participant)``.

The paired tests of :mod:`hitl_app.study.summary` compare per-participant means. A
repeated-measures design with counterbalanced orders also has an order effect (participants
get better, or tired, from one condition block to the next) and may have an unequal number of
trials per participant. The model takes every completed, measured trial of the two compared
conditions as an observation:

.. math:: y_{ij} = \\beta_0 + \\beta_c\\,[c_{ij} = A] + \\beta_p\\,p_{ij} + u_i + e_{ij},
          \\qquad u_i \\sim N(0, \\sigma_u^2),\\; e_{ij} \\sim N(0, \\sigma^2),

with ``i`` the participant, ``c`` the condition (reference ``B``, so that :math:`\\beta_c` is
the effect ``A - B``, the sign of the paired difference), ``p`` the period: the condition
block's 0-based position in the participant's order (``order_position``; a linear learning
effect per block). :math:`u_i` is the participant's random intercept. Fitted by REML with
``statsmodels.regression.mixed_linear_model.MixedLM``; reported: each fixed effect with its
standard error, 95 % confidence interval and p (Wald z tests: optimistic for a few
participants, say so in a paper), :math:`\\sigma_u` and :math:`\\sigma`, and the fit's
convergence (statsmodels' flag and any warning it gave).

A term the data cannot inform is left out with a note: the period when every participant had
the same order (it is then confounded with the condition) or every trial is in one period.
Fewer than two participants, or a condition without a trial, gives no model (a note says why).

statsmodels is imported here, when a summary fits a model; never by games/, sim/ or the loop.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

MODEL = "{metric} ~ condition + period + (1 | participant)"


def _period(row: dict[str, Any]) -> float | None:
    try:
        return float(row.get("order_position", ""))
    except (TypeError, ValueError):
        return None


def model_trials(
    rows: list[dict[str, Any]], compare: tuple[str, str], *, include_pilots: bool = False
) -> list[dict[str, Any]]:
    """The observations: completed, measured (not practice) trials of the two compared
    conditions; pilots only if asked for (the paired tests' choice)."""
    a, b = compare
    return [
        r
        for r in rows
        if r["condition"] in (a, b)
        and not r["practice"]
        and (include_pilots or not r["pilot"])
        and not r["crashed"]
        and r["end_reason"] == "completed"
    ]


def _f(v: Any) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _no_model(metric: str, n: int, k: int, note: str) -> dict[str, Any]:
    return {
        "model": MODEL.format(metric=metric),
        "fitted": False,
        "n_trials": n,
        "n_participants": k,
        "notes": [note],
    }


def mixed_model(
    rows: list[dict[str, Any]],
    metric: str,
    *,
    compare: tuple[str, str],
    include_pilots: bool = False,
) -> dict[str, Any]:
    """Fit ``metric ~ condition + period + (1 | participant)`` on the trials of ``compare``
    (module docstring); a JSON-ready dict.

    Returns
    -------
    dict
        ``model``, ``fitted``, ``n_trials``, ``n_participants``, ``condition`` and ``period``
        (``effect``, ``se``, ``ci95``, ``p``; ``period`` None when left out), ``intercept``,
        ``participant_sd``, ``residual_sd``, ``converged``, ``method`` ("REML"),
        ``warnings`` (statsmodels' messages) and ``notes``.
    """
    a, b = compare
    obs = [r for r in model_trials(rows, compare, include_pilots=include_pilots)]
    obs = [r for r in obs if _f(r.get(metric)) is not None]
    pids = sorted({r["participant"] for r in obs})
    n, k = len(obs), len(pids)
    if k < 2:
        return _no_model(metric, n, k, f"{k} participant(s) with trials: the model needs two")
    missing = [c for c in compare if not any(r["condition"] == c for r in obs)]
    if missing:
        return _no_model(metric, n, k, f"no completed trial of {', '.join(missing)}")
    y = np.array([float(r[metric]) for r in obs])
    cond = np.array([1.0 if r["condition"] == a else 0.0 for r in obs])
    periods = [_period(r) for r in obs]
    notes: list[str] = []
    columns = [np.ones(n), cond]
    names = ["intercept", "condition"]
    if any(p is None for p in periods):
        notes.append("the trials' period (order_position) is not logged: period left out")
    else:
        period = np.array(periods, float)
        design = np.column_stack([*columns, period])
        if np.ptp(period) == 0:
            notes.append("every trial is in the same period: period left out")
        elif np.linalg.matrix_rank(design) < 3:
            notes.append(
                "period and condition are confounded (every participant had the same order):"
                " period left out"
            )
        else:
            columns.append(period)
            names.append("period")
    exog = np.column_stack(columns)
    groups = np.array([pids.index(r["participant"]) for r in obs])

    from statsmodels.regression.mixed_linear_model import MixedLM

    # fitted on the standardised metric: statsmodels' boundary warning tests the random
    # effect's variance against 0.01 in the data's units (an RMSE in metres always "is on the
    # boundary"); the estimates are scaled back, the p-values do not change
    centre = float(np.mean(y))
    spread = float(np.std(y)) or 1.0
    caught: list[str] = []
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        try:
            fit = MixedLM((y - centre) / spread, exog, groups, exog_re=np.ones((n, 1))).fit(
                reml=True
            )
        except (np.linalg.LinAlgError, ValueError) as err:
            return _no_model(metric, n, k, f"the fit failed: {err}")
        caught = list(dict.fromkeys(str(w.message).strip() for w in seen))
    params = np.asarray(fit.fe_params, float) * spread
    params[0] += centre
    bse = np.asarray(fit.bse_fe, float) * spread
    from scipy import stats

    z = stats.norm.ppf(0.975)

    def term(i: int) -> dict[str, Any]:
        est, se = float(params[i]), _f(bse[i])
        p = None if se is None or se == 0 else float(2 * stats.norm.sf(abs(est / se)))
        ci = None if se is None else [float(est - z * se), float(est + z * se)]
        return {"effect": est, "se": se, "ci95": ci, "p": p}

    out = {
        "model": MODEL.format(metric=metric),
        "fitted": True,
        "n_trials": n,
        "n_participants": k,
        "condition": term(names.index("condition")) | {"difference": f"{a} - {b}"},
        "period": term(names.index("period")) | {"per": "condition block (order position)"}
        if "period" in names
        else None,
        "intercept": term(0),
        "participant_sd": _f(spread * math.sqrt(max(float(np.asarray(fit.cov_re)[0, 0]), 0))),
        "residual_sd": _f(spread * math.sqrt(max(float(fit.scale), 0.0))),
        "converged": bool(getattr(fit, "converged", False)),
        "method": "REML",
        "tests": "Wald z (normal): optimistic with few participants",
        "warnings": caught,
        "notes": notes,
    }
    if caught:
        notes.append("statsmodels warned: " + "; ".join(caught))
    return out
