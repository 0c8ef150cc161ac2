"""The guard against the estimator's rival models of the participant, and the oracle that the
estimate's guard never vetoes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset
from hitl_app.games import DelayedGainEstimator, design_against_law, rivals, solve_nash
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


def test_no_design_while_the_estimate_settles_after_a_restart():
    """For change_hold_s after the estimate restarts (a change of the participant) no route
    designs (code unsettled), and that verdict leaves the routes' timers and starts as they
    were. At fresh seeds 9806 and 9808 of the grid's Q_g x 0.3 designs taken 1.4 s after the
    restart, for a cost identified from the mixed estimate (Q_h,1 5.3 where the participant's
    is 0.5), ended J_g after the change at 1.025 and 1.022 x fixed."""
    cfg = load_preset("paper")
    assert cfg.controller.change_hold_s == 2.0
    ctrl = SharedController(cfg)
    K_new = _nash_K_h(cfg, [0.5, 0.2, 0.2], ctrl)
    job = AdaptationJob(
        1500, 60.0, K_new, ctrl.K_a.copy(), ctrl.design, covariance=1e-4 * np.eye(3),
        offline=ctrl.initial, since_restart_s=1.4,
    )  # fmt: skip
    held = ctrl.problem.run(job)
    assert not held.accepted and held.code == "unsettled" and held.design is None
    assert "restarted 1.4 s ago" in held.reason
    ctrl._no_cost_since, ctrl._unexplained_since = 50.0, 55.0
    ctrl._start = start = ctrl.initial
    ctrl.apply(held, 1501)
    assert (ctrl._no_cost_since, ctrl._unexplained_since, ctrl._start) == (50.0, 55.0, start)
    assert ctrl.reasons == {"unsettled": 1} and ctrl.design is ctrl.initial
    # settled: the same estimate gets its design
    assert ctrl.problem.run(replace(job, since_restart_s=2.0)).accepted


@pytest.mark.slow
def test_a_session_waits_after_each_restart_of_the_estimate():
    """The participant changes at 60 s: the adaptations within change_hold_s (2 s) of a
    restart of the estimate wait (the first may restore the offline design: next test),
    and only they."""
    cfg = load_preset("paper")
    run = run_headless(apply_overrides(cfg, ["scenario.duration_s=70"]), "adaptive")
    assert any(r > 59.0 for r in run.restarts), run.restarts
    for a in run.adaptations:
        held = any(0.0 <= a.t - r < 2.0 - 1e-6 for r in run.restarts)
        waited = a.code == "unsettled" or a.code == "fallback" and "restarted" in a.reason
        assert waited == held, (a.t, a.code, run.restarts)
    assert sum(a.code == "unsettled" for a in run.adaptations) >= 2


def test_a_change_of_the_participant_restores_the_offline_design_over_a_cost_design():
    """The first adaptation after a restart finds a cost design for the participant before
    the change in force: the offline design is restored (code fallback). At fresh seed 9800
    of the grid's typical a design of 57 s stayed in force after the change at 60 s and J_g
    after it ended at 1.021 x fixed (0.999 with the offline design restored)."""
    cfg = load_preset("paper")
    ctrl = SharedController(cfg)
    earlier = ctrl.problem.design(np.array([20.0, 0.2, 0.2]), None, online=False)
    job = AdaptationJob(
        1500, 60.0, _nash_K_h(cfg, [0.5, 0.2, 0.2], ctrl), earlier.K_a.copy(), earlier,
        covariance=1e-4 * np.eye(3), offline=ctrl.initial, since_restart_s=0.5,
    )  # fmt: skip
    r = ctrl.problem.run(job)
    assert r.accepted and r.code == "fallback" and r.design is ctrl.initial
    assert "restarted 0.5 s ago" in r.reason and "offline design" in r.reason
    ctrl.design = earlier
    ctrl.apply(r, 1501)
    assert ctrl.design is ctrl.initial
    np.testing.assert_array_equal(ctrl.K_a, ctrl.initial.K_a)
    # switched off, the cost design stays and waits
    off = SharedController(apply_overrides(cfg, ["controller.change_undoes_cost_designs=false"]))
    assert off.problem.run(job).code == "unsettled"
    # the cost designs came after a law design: that one is restored, not the offline one
    # (the heavy remnant's fresh seed 9900: its law designs before the change served the
    # participant after it too; 0.949 x fixed kept them, 1.032 undid them)
    K_h = ctrl.initial.K_h

    def J(K_a):
        return ctrl.problem.prediction.track_cost(K_h, K_a, 0, 0.0)

    g = cfg.game.matrices()
    law = design_against_law(
        g["A"], g["B"][0], g["B"][1], K_h, J, z0=np.log(ctrl.initial.q_a) + 0.3, max_iter=1
    )
    back = ctrl.problem.run(replace(job, before_cost=law))
    assert back.accepted and back.code == "fallback" and back.design is law
    assert "the law design" in back.reason
    # the controller keeps that design: a law design taken in, then a cost design
    ctrl.apply(replace(back, design=law, code="accepted", route="law"), 1502)
    assert ctrl.job(1525, 61.0).before_cost is law
    ctrl.apply(replace(r, design=earlier, code="accepted"), 1526)
    assert ctrl.design is earlier and ctrl.job(1550, 62.0).before_cost is law
