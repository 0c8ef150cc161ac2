"""The guard against the estimator's rival models of the participant, and the oracle that the
estimate's guard never vetoes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset
from hitl_app.games import DelayedGainEstimator, rivals, solve_nash
from hitl_app.sim.controller import AdaptationJob, SharedController
from hitl_app.sim.robustness import CELLS, cell_config
from hitl_app.sim.run import run_headless

DT = 0.04


def _nash_K_h(cfg, q_h, ctrl):
    g = cfg.game.matrices()
    return solve_nash(g["A"], g["B"], [np.diag(q_h), ctrl.design.Q_a], [np.eye(1)] * 2).K[0]


def test_rivals_are_the_other_delays_and_lags_within_the_tolerance():
    rng = np.random.default_rng(3)
    K = np.array([[3.0, -0.7, -1.9]])
    X = np.zeros((3000, 3))
    for k in range(1, len(X)):
        X[k] = 0.95 * X[k - 1] + 0.3 * rng.standard_normal(3)
    a = np.exp(-DT / 0.1)
    U, v = np.zeros(len(X)), 0.0
    for k in range(len(X)):
        v = a * v + (1 - a) * (-float(K[0] @ X[max(k - 5, 0)]) + 0.05 * rng.standard_normal())
        U[k] = v
    lags = [0.0, np.exp(-DT / 0.05), a]
    bank = DelayedGainEstimator(3, 1, max_delay=10, lags=lags, forgetting=0.995)
    for k in range(len(U)):
        bank.update(X[k], U[k])
    assert (bank.delay, bank.lag) == (5, pytest.approx(a))
    # a clean linear player: no other delay or lag comes within 10 % of its prediction error
    assert rivals(bank, 0.1) == []
    every = rivals(bank, 1e12)
    assert len(every) == 3 * 11 - 1  # every other (lag, delay), the one in force left out
    ratios = [r for *_, r in every]
    assert ratios == sorted(ratios) and ratios[0] > 100.0
    assert all((d, lag) != (5, pytest.approx(a)) for _, d, lag, _ in every)
    K_r, d, lag, _ = every[0]
    li = lags.index(lag)
    np.testing.assert_array_equal(K_r, bank.K_at(d, li))


def test_a_design_that_harms_a_rival_model_is_not_taken():
    cfg = load_preset("paper")
    ctrl = SharedController(cfg)
    # the participant, as estimated, has changed to Q_h,1 = 0.5: the design for that cost is
    # predicted to cut J_g on the track
    K_new = _nash_K_h(cfg, [0.5, 0.2, 0.2], ctrl)
    job = AdaptationJob(
        1500, 60.0, K_new, ctrl.K_a.copy(), ctrl.design, covariance=1e-4 * np.eye(3),
        offline=ctrl.initial,
    )  # fmt: skip
    alone = ctrl.problem.run(job)
    assert alone.accepted and alone.J_g_gain > 0.1
    # another model of the same samples (here: the participant before the change) for which
    # that design raises J_g: not taken
    rival = ctrl.design.K_h.copy()
    vetoed = ctrl.problem.run(replace(job, rivals=((rival, 0, 0.0),)))
    assert not vetoed.accepted and vetoed.code == "no_improvement"
    assert "rival model" in vetoed.reason
    # a rival that agrees with the estimate changes nothing
    agrees = ctrl.problem.run(replace(job, rivals=((K_new * 1.01, 0, 0.0),)))
    assert agrees.accepted
    np.testing.assert_array_equal(agrees.design.K_a, alone.design.K_a)


def test_the_oracle_is_never_vetoed_by_the_estimate():
    cfg = load_preset("paper")
    q_true = np.array([0.5, 0.2, 0.2])
    ctrl = SharedController(
        apply_overrides(cfg, ["controller.mode=oracle"]), true_cost=lambda t: q_true
    )
    # an estimate for which every design looks unstable
    wild = np.array([[-40.0, 0.0, 0.0]])
    known = AdaptationJob(1500, 60.0, wild, ctrl.K_a.copy(), ctrl.design, q_h_known=q_true)
    r = ctrl.problem.run(known)
    assert r.accepted and r.max_eig_real < -cfg.controller.stability_margin
    # its design is the one for the true cost, checked with the participant's answer to it
    g = cfg.game.matrices()
    answer = solve_nash(g["A"], g["B"], [np.diag(q_true), r.design.Q_a], [np.eye(1)] * 2).K[0]
    np.testing.assert_allclose(r.design.K_h, answer, atol=1e-6)
    assert r.design.q_a[0] != pytest.approx(ctrl.design.q_a[0], rel=0.05)
    # the estimate's guard rejects what it sees through that estimate
    guarded = ctrl.problem.run(replace(known, q_h_known=None, covariance=np.eye(3)))
    assert not guarded.accepted


@pytest.mark.slow
def test_the_oracle_redesigns_for_a_heavy_remnant_where_the_estimate_is_off():
    cell = next(c for c in CELLS if c.name == "heavy remnant")
    run = run_headless(cell_config(cell, 1002), "oracle")
    assert [(a.t, a.accepted) for a in run.adaptations] == [(60.0, True)]
