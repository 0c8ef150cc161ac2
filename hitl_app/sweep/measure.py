"""The metrics of one run and of one replay: the sweep's only contact with the metric code.

:func:`measure_run` and :func:`measure_replay` turn a headless run (or a replay) into the flat
row the sweep's table holds. They call the metric functions where they live today
(:func:`hitl_app.sim.run.summarize`, :func:`~hitl_app.sim.run.incurred_global_cost`)
so that pointing the sweep at another metrics module is a change of this file only. Every value
is deterministic (no wall time): the adaptation's computational cost is counted in Nash solves
and BFGS iterations of the online designs; wall times go to the timing table.
"""

from __future__ import annotations

import json
import math

import numpy as np

from hitl_app.config import MODE_ORDER
from hitl_app.sim.run import change_time, incurred_global_cost, summarize

#: Columns of a simulate row after the cell's settings, with their types (the table's schema).
SIM_METRICS: dict[str, str] = {
    "rmse": "float",
    "rmse_before": "float",
    "rmse_after": "float",
    "J_g": "float",
    "J_g_after": "float",
    "settle_s": "float",
    "adaptations_accepted": "int",
    "adaptations_rejected": "int",
    "rejection_reasons": "str",
    "design_nash_solves": "int",
    "design_iterations": "int",
    "max_eig_real": "float",
    "final_K_h_rel_error": "float",
    "share_of_oracle": "float",
}

#: Columns of a replay row (per log) after the cell's settings.
REPLAY_METRICS: dict[str, str] = {
    "participant": "str",
    "session": "str",
    "condition": "str",
    "ticks": "int",
    "crashed": "bool",
    "damaged": "bool",
    "rmse": "float",
    "J_g_incurred": "float",
    "whatif_rmse": "float",
    "whatif_J_g_incurred": "float",
    "logged_accepted": "int",
    "logged_rejected": "int",
    "logged_final_Q_a": "str",
    "logged_final_K_a": "str",
    "logged_final_J_g": "float",
    "whatif_accepted": "int",
    "whatif_rejected": "int",
    "whatif_rejection_reasons": "str",
    "whatif_final_Q_a": "str",
    "whatif_final_K_a": "str",
    "whatif_final_J_g": "float",
    "whatif_nash_solves": "int",
    "max_abs_diff": "float",
    "error": "str",
}


def _f(v) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else float(v)


def _vec(v) -> str | None:
    return None if v is None else json.dumps([float(x) for x in np.ravel(v)])


def measure_run(run) -> dict:
    """The row of one headless run (:class:`hitl_app.sim.run.Run`) without the share of
    the oracle, which needs the three modes (:func:`share_of_oracle`)."""
    s = summarize(run)
    t_ch = change_time(run.config)
    designs = [a.design for a in run.adaptations if a.design is not None]
    return {
        "rmse": _f(s["rmse"]),
        "rmse_before": _f(s["rmse_before"]),
        "rmse_after": _f(s["rmse_after"]),
        "J_g": _f(s["J_g"]),
        "J_g_after": _f(incurred_global_cost(run, since=t_ch or 0.0)),
        "settle_s": _f(s["settle_s"]),
        "adaptations_accepted": int(s["adaptations_accepted"]),
        "adaptations_rejected": int(s["adaptations_rejected"]),
        "rejection_reasons": json.dumps(dict(sorted(s["rejection_reasons"].items()))),
        "design_nash_solves": int(sum(d.evaluations for d in designs)),
        "design_iterations": int(sum(d.iterations for d in designs)),
        "max_eig_real": _f(s["max_eig_real"]),
        "final_K_h_rel_error": _f(s["final_K_h_rel_error"]),
        "share_of_oracle": None,
    }


def share_of_oracle(rows: dict[str, dict]) -> float | None:
    """(RMSE_fixed - RMSE_adaptive) / (RMSE_fixed - RMSE_oracle) after the change (as
    :mod:`hitl_app.sim.robustness`); None without the three modes or when the oracle gains
    nothing."""
    if not {"fixed", "adaptive", "oracle"} <= set(rows):
        return None
    f, a, o = (rows[m]["rmse_after"] or rows[m]["rmse"] for m in MODE_ORDER)
    gain = f - o
    if gain <= 1e-6 * f:
        return None
    return float((f - a) / gain)


def measure_replay(result, logged_designs: list[dict]) -> dict:
    """The row of one replayed log: what the identification and design did (``logged_*``,
    from the log's ``/design`` records) next to what they would have done (``whatif_*``)."""
    s = result.summary()
    acc = [d for d in logged_designs if d.get("accepted")]
    last_logged = acc[-1] if acc else {}
    ad = result.adaptations
    done = [a for a in ad if a.accepted and a.design is not None]
    last = done[-1].design if done else None
    reasons: dict[str, int] = {}
    for a in ad:
        if not a.accepted:
            reasons[a.code] = reasons.get(a.code, 0) + 1
    return {
        "participant": str(s["participant"]) if s["participant"] is not None else None,
        "session": str(s["session"]) if s["session"] is not None else None,
        "condition": str(s["condition"]) if s["condition"] is not None else None,
        "ticks": int(s["ticks"]),
        "crashed": bool(s["crashed"]),
        "damaged": bool(s["damaged"]),
        "rmse": _f(s["rmse"]),
        # the what-if's own trajectory (hitl_app.session.replay.whatif_trajectory); the
        # logged figures again for a replay without overrides
        "J_g_incurred": _f(s.get("J_g")),
        "whatif_rmse": _f(s["whatif"]["rmse"]) if s.get("whatif") else _f(s["rmse"]),
        "whatif_J_g_incurred": _f(s["whatif"]["J_g"]) if s.get("whatif") else _f(s.get("J_g")),
        "logged_accepted": len(acc),
        "logged_rejected": len(logged_designs) - len(acc),
        "logged_final_Q_a": _vec(last_logged.get("Q_a")),
        "logged_final_K_a": _vec(last_logged.get("K_a")),
        "logged_final_J_g": _f(last_logged.get("J_g")),
        "whatif_accepted": int(s["adaptations_accepted"]),
        "whatif_rejected": int(s["adaptations_rejected"]),
        "whatif_rejection_reasons": json.dumps(dict(sorted(reasons.items()))),
        "whatif_final_Q_a": _vec(last.q_a) if last is not None else None,
        "whatif_final_K_a": _vec(last.K_a) if last is not None else None,
        "whatif_final_J_g": _f(last.J_g) if last is not None else None,
        "whatif_nash_solves": int(sum(a.design.evaluations for a in ad if a.design is not None)),
        "max_abs_diff": _f(s["max_abs_diff"]),
        "error": None,
    }
