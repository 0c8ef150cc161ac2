"""``hitl-app bench --only games``: the maths layer against its baselines.

Nash solve cold and warm against best-response iteration with scipy's CARE; identify_cost;
design_automation cold and warm against Nelder-Mead over diag(Q_a) with a Nash solve inside;
one RLS update.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize as so

from hitl_app.bench.timing import Timing, summarize, time_calls
from hitl_app.config import load_preset
from hitl_app.games import (
    RecursiveLeastSquares,
    design_automation,
    global_cost,
    identify_cost,
    solve_nash,
)
from hitl_app.games._checks import check_game
from hitl_app.games.nash import _best_response, _Game, _joint_stabilising_gain


def _paper_game():
    cfg = load_preset("paper")
    g = cfg.game.matrices()
    Q_h = np.diag(cfg.human.Q_h)
    return cfg, g, Q_h


def _nelder_mead_design(A, B, Q_h, Q_g, R_g, X0, z0):
    """The baseline design: Nelder-Mead over log diag(Q_a) with a cold Nash solve inside."""
    R = [np.eye(1), np.eye(1)]

    def f(z):
        try:
            sol = solve_nash(A, B, [Q_h, np.diag(np.exp(z))], R)
        except Exception:
            return np.inf
        return global_cost(A, B, sol.K, Q_g, R_g, X0=X0)

    return so.minimize(f, z0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-10})


def bench_games(*, quick: bool = False) -> list[Timing]:
    """The maths layer: Nash, identification, design, RLS."""
    cfg, g, Q_h = _paper_game()
    A, B, Q_g, R_g, X0 = g["A"], g["B"], g["Q_g"], g["R_g"], g["X0"]
    R = [np.eye(1), np.eye(1)]
    base = design_automation(A, B, Q_h, np.eye(1), Q_g, R_g, X0=X0)
    Q_a = base.Q_a
    nash0 = base.nash
    rng = np.random.default_rng(0)
    n_fast = 60 if quick else 400
    n_slow = 5 if quick else 30
    out: list[Timing] = []

    # Nash: 1 % change of Q_h, a fresh direction every call
    def perturbed(k):
        return Q_h * (1 + 0.01 * np.sign(np.sin(k + 1)))

    def best_response(Qh, K_start):
        game = _Game(*check_game(A, B, [Qh, Q_a], R))
        K0 = _joint_stabilising_gain(game) if K_start is None else K_start
        return _best_response(game, K0, sweeps=2000, tol=1e-10)

    K_all0 = np.concatenate(nash0.K)
    br_cold = time_calls(lambda k: best_response(perturbed(k), None), n_slow)
    br_warm = time_calls(lambda k: best_response(perturbed(k), K_all0), n_slow * 4)
    t_br_cold = summarize("baseline: best response (scipy CARE), cold", br_cold)
    t_br_warm = summarize("baseline: best response (scipy CARE), warm", br_warm)
    cold = time_calls(lambda k: solve_nash(A, B, [perturbed(k), Q_a], R), n_slow * 4)
    warm = time_calls(lambda k: solve_nash(A, B, [perturbed(k), Q_a], R, K0=nash0), n_fast)
    out += [
        t_br_cold,
        summarize("solve_nash cold", cold, baseline=t_br_cold),
        t_br_warm,
        summarize("solve_nash warm (1 % change of Q_h)", warm, target_ms=1.0, baseline=t_br_warm),
    ]

    K_noisy = [nash0.K[0] * (1 + 0.01 * rng.normal(size=(n_fast + 3, 1, 3))), nash0.K[1]]
    ident = time_calls(lambda k: identify_cost(A, B, [K_noisy[0][k], K_noisy[1]], 0), n_fast)
    out.append(summarize("identify_cost (OSQP)", ident, target_ms=2.0))

    z0 = np.log(np.diag(Q_g))
    nm_cold = time_calls(
        lambda k: _nelder_mead_design(A, B, perturbed(k), Q_g, R_g, X0, z0),
        max(3, n_slow // 5),
        warmup=1,
    )
    nm_warm = time_calls(
        lambda k: _nelder_mead_design(A, B, Q_h * 1.02, Q_g, R_g, X0, np.log(base.q_a)),
        max(3, n_slow // 5),
        warmup=1,
    )
    t_nm_cold = summarize("baseline: Nelder-Mead design, cold", nm_cold)
    t_nm_warm = summarize("baseline: Nelder-Mead design, warm", nm_warm)
    d_cold = time_calls(
        lambda k: design_automation(A, B, perturbed(k), np.eye(1), Q_g, R_g, X0=X0), n_slow
    )

    def warm_design(k):
        scale = 1 + 0.02 * np.sin(0.7 * k + 1)  # a small change of Q_h, as between adaptations
        return design_automation(A, B, Q_h * scale, np.eye(1), Q_g, R_g, X0=X0, warm_start=base)

    d_warm = time_calls(warm_design, n_fast // 2)
    out += [
        t_nm_cold,
        summarize("design_automation cold", d_cold, baseline=t_nm_cold),
        t_nm_warm,
        summarize(
            "design_automation warm (2 % change of Q_h)",
            d_warm,
            target_ms=10.0,
            target_p99_ms=40.0,
            baseline=t_nm_warm,
        ),
    ]
    if out[-1].ratio is not None and out[-1].ratio < 20:
        out[-1].met = False  # the target also asks for 20x over the baseline

    est = RecursiveLeastSquares(3, 1, forgetting=cfg.controller.forgetting)
    xs = rng.normal(size=(n_fast * 10 + 3, 3))
    K_true = nash0.K[0]
    us = -(xs @ K_true.T)
    out.append(
        summarize(
            "RLS update (one sample)",
            time_calls(lambda k: est.update(xs[k], us[k]), n_fast * 10),
            target_ms=0.05,
        )
    )
    return out
