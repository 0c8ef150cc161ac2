"""The cost route's rival models: when no cost explains the model of the participant in force,
a rival model (another delay and lag that explains u_h almost as well) that a cost does
explain takes its place, and the model in force becomes one of the guard's rivals."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset
from hitl_app.games import (
    DelayedGainEstimator,
    member_covariance,
    rival_members,
    rivals,
    solve_nash,
)
from hitl_app.sim.controller import AdaptationJob, SharedController
from hitl_app.sim.rival_identification import rival_job
from hitl_app.sim.robustness import CELLS, cell_config
from hitl_app.sim.run import run_headless, summarize

DT = 0.04
# the Nash gain for Q_h = (0.5, 0.2, 0.2) against the paper's offline design, scaled as a
# lag of 0.2 s leaves the estimate (K_1 higher, K_3 lower): it is the Nash gain of no cost
WRONG_LAG = np.array([1.15, 1.0, 0.85])
# the same as a heavy remnant left it (K_1 twice, K_3 half): no cost identifiable
FAR_OFF = np.array([2.2, 0.75, 0.6])


def _job(cfg, ctrl, **kw):
    g = cfg.game.matrices()
    K_true = solve_nash(
        g["A"], g["B"], [np.diag([0.5, 0.2, 0.2]), ctrl.design.Q_a], [np.eye(1)] * 2
    ).K[0]
    job = AdaptationJob(
        1500, 60.0, K_true * WRONG_LAG, ctrl.K_a.copy(), ctrl.design, delay_ticks=5,
        lag=float(np.exp(-DT / 0.2)), covariance=1e-4 * np.eye(3), offline=ctrl.initial,
        rivals=((K_true, 5, float(np.exp(-DT / 0.1))),), rival_covariances=(1e-4 * np.eye(3),),
    )  # fmt: skip
    return replace(job, **kw), K_true


def test_a_rival_that_a_cost_explains_takes_the_place_of_the_model_in_force():
    cfg = load_preset("paper")
    ctrl = SharedController(cfg)
    job, K_true = _job(cfg, ctrl)
    r = ctrl.problem.run(job)
    assert r.accepted and r.route == "cost" and r.route_why == "inconsistent_gain: a rival model"
    assert "for the rival model (delay 0.20 s, lag 0.10 s)" in r.reason
    # the design is for the rival's own cost: Q_h,1 identified near 0.5
    assert r.estimate.q[0] == pytest.approx(0.5, rel=0.1)
    assert r.J_g_gain > 0.1
    # the same job with the rival as the model in force (and the wrong model as its rival)
    # gives the same design
    direct = ctrl.problem.run(
        replace(
            job, K_h_hat=K_true, lag=float(np.exp(-DT / 0.1)),
            rivals=((job.K_h_hat, 5, job.lag),), rival_covariances=(job.covariance,),
        )
    )  # fmt: skip
    assert direct.accepted
    np.testing.assert_array_equal(direct.design.K_a, r.design.K_a)
    # the switch off, or no covariance for the rival: the model in force alone, no cost
    off = SharedController(apply_overrides(cfg, ["controller.rival_identification=false"]))
    assert off.problem.run(job).code == "inconsistent_gain"
    assert ctrl.problem.run(replace(job, rival_covariances=())).code == "inconsistent_gain"
    # a rival that no cost explains either: the model in force's verdict
    unexplained = replace(job, rivals=((K_true * np.array([[1.5, 1.0, 0.6]]), 6, 0.0),))
    assert ctrl.problem.run(unexplained).code == "inconsistent_gain"


def test_the_model_in_force_is_one_of_the_rivals_the_design_must_not_harm():
    cfg = load_preset("paper")
    ctrl = SharedController(cfg)
    job, K_true = _job(cfg, ctrl)
    swapped, estimate = rival_job(ctrl.problem, job, ("inconsistent_gain", ""))
    assert swapped.rivals[0][1:] == (job.delay_ticks, job.lag)
    np.testing.assert_array_equal(swapped.rivals[0][0], job.K_h_hat)
    np.testing.assert_array_equal(swapped.rival_covariances[0], job.covariance)
    np.testing.assert_array_equal(swapped.K_h_hat, K_true)
    assert swapped.swapped_for == "inconsistent_gain" and estimate.identifiability > 1e-4
    # a model in force far off (as a heavy remnant left it): the design for the rival's cost
    # would raise J_g by 13 % if the participant were that model held: vetoed, and the
    # verdict on the model in force stands (the law and model routes go on from it)
    far = replace(job, K_h_hat=K_true * FAR_OFF)
    vetoed = ctrl.problem.run(rival_job(ctrl.problem, far, ("not_identifiable", ""))[0])
    assert not vetoed.accepted and vetoed.code == "no_improvement" and vetoed.J_g_gain > 0.5
    assert "J_g would rise by 13." in vetoed.reason
    r = ctrl.problem.run(far)
    assert not r.accepted and r.code == "not_identifiable" and r.route_why == ""


def test_rival_members_give_each_rival_its_own_covariance():
    rng = np.random.default_rng(3)
    K = np.array([[3.0, -0.7, -1.9]])
    X = np.zeros((1500, 3))
    for k in range(1, len(X)):
        X[k] = 0.95 * X[k - 1] + 0.3 * rng.standard_normal(3)
    U = np.array([-float(K[0] @ X[max(k - 3, 0)]) for k in range(len(X))])
    U += 0.05 * rng.standard_normal(len(U))
    bank = DelayedGainEstimator(3, 1, max_delay=6, forgetting=0.995)
    for x, u in zip(X, U, strict=True):
        bank.update(x, u)
    members = rival_members(bank, 1e12)
    assert [(d, lag, r) for _, d, lag, r in members] == [
        (d, lag, r) for _, d, lag, r in rivals(bank, 1e12)
    ]
    m, d, _, _ = members[0]
    np.testing.assert_array_equal(member_covariance(bank, bank.member), bank.covariance())
    cov = member_covariance(bank, m)
    # a wrong delay's innovations are larger: its covariance is wider than the true one's
    assert d != 3 and np.trace(cov) > 10 * np.trace(bank.covariance())


@pytest.mark.slow
def test_the_heavy_remnant_adapts_through_the_rival_model_and_replays_exactly(tmp_path):
    from hitl_app.session.logged_run import log_run
    from hitl_app.session.replay import replay_session

    # a tuning seed: the lag of 0.2 s is selected, no cost explains it, the true 0.1 s does
    cfg = cell_config(next(c for c in CELLS if c.name == "heavy remnant"), 101)
    run, path = log_run(cfg, "adaptive", tmp_path, study="t")
    on = summarize(run)
    off = summarize(
        run_headless(apply_overrides(cfg, ["controller.rival_identification=false"]), "adaptive")
    )
    assert on["J_g_after"] < 0.97 * off["J_g_after"]
    swaps = [a for a in run.adaptations if a.accepted and a.route_why.endswith("a rival model")]
    assert swaps
    replay = replay_session(path)
    assert replay.max_abs_diff == 0.0
    assert sum(a.accepted for a in replay.adaptations) == sum(a.accepted for a in run.adaptations)


def test_the_estimate_follows_a_drift_about_its_memory_late():
    # a gain drifting linearly over 60 s (a ramp_s schedule entry): the exponentially
    # weighted estimate is the gain about its mean age lambda / (1 - lambda) samples ago
    # (0.985: 66 samples, 2.6 s), not a step behind; its error over the ramp stays small
    rng = np.random.default_rng(5)
    n, k0, k1 = 3000, 750, 2250
    K_at = np.zeros((n, 3))
    ramp = np.clip((np.arange(n) - k0) / (k1 - k0), 0.0, 1.0)[:, None]
    K_at[:] = np.array([3.1, -0.66, -1.83]) + ramp * (
        np.array([0.72, -0.38, -1.14]) - [3.1, -0.66, -1.83]
    )
    X = np.zeros((n, 3))
    for k in range(1, n):
        X[k] = 0.95 * X[k - 1] + 0.3 * rng.standard_normal(3)
    U = np.array([-float(K_at[k] @ X[max(k - 5, 0)]) for k in range(n)])
    U += 0.05 * rng.standard_normal(n)
    bank = DelayedGainEstimator(3, 1, max_delay=8, forgetting=0.985)
    est = np.zeros((n, 3))
    for k in range(n):
        bank.update(X[k], U[k])
        est[k] = bank.K_at(5)[0]
    on = slice(k0 + 250, k1)  # the ramp, after the first 10 s of it

    def err(shift):
        d = est[on] - K_at[on.start - shift : on.stop - shift]
        return float(np.median(np.linalg.norm(d, axis=1) / np.linalg.norm(K_at[on], axis=1)))

    lags = {s: err(s) for s in range(0, 151, 10)}
    best = min(lags, key=lags.get)
    assert bank.delay == 5
    assert 50 <= best <= 100  # 2-4 s behind the gain (measured: 70-80 samples): the memory
    # the error is the lag: 6 % at the time, under 2 % against the gain 3 s before
    assert err(0) < 0.08 and lags[best] < 0.4 * err(0)
