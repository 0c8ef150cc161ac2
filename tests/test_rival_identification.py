"""The cost route's rival models: when no cost explains the model of the participant in force,
a rival model (another delay and lag that explains u_h almost as well) that a cost does
explain takes its place, and the model in force becomes one of the guard's rivals."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset, with_participant_model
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
    assert not r.accepted and r.code == "not_identifiable"
    # the log says a rival that a cost explains was found (the fallback does not count it)
    assert (
        r.route_why == "not_identifiable: a rival model that a cost explains, its design not taken"
    )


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
    # (the law route only for participants no cost has explained: with law_after_cost, the
    # default, the law route takes this seed's spells first and the rival makes no difference)
    cfg = apply_overrides(
        cell_config(next(c for c in CELLS if c.name == "heavy remnant"), 101),
        ["controller.law_after_cost=false"],
    )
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


def test_on_the_keys_no_route_changes_the_gain_while_the_keys_designs_are_off():
    """The cost route through a rival model would take the design above; for a participant
    on the arrow keys it is logged and not taken (``keys_design`` false, the default)."""
    cfg = with_participant_model(load_preset("paper"), "keyboard")
    ctrl = SharedController(cfg)
    job, _ = _job(cfg, ctrl)
    held = ctrl.problem.run(job)
    assert not held.accepted and held.code == "no_improvement"
    assert held.reason.endswith("not taken: the keys' designs are off (controller.keys_design)")
    assert held.route_why == "inconsistent_gain: a rival model" and held.J_g_gain > 0.1
    allowed = SharedController(apply_overrides(cfg, ["controller.keys_design=true"]))
    assert allowed.problem.run(job).accepted
    # the gain in force stays the offline design's
    applied = ctrl.apply(held, job.tick + 1)
    assert not applied.accepted
    np.testing.assert_array_equal(ctrl.K_a, ctrl.initial.K_a)


def test_neither_the_priors_cost_nor_a_rivals_closes_the_law_route():
    """The law route is for participants no cost has explained. A cost identified from an
    estimate of under one memory of samples (the offline design's K_h, the prior) or for a
    rival model says nothing of that: only the model in force's, once it has learnt."""
    cfg = load_preset("paper")
    ctrl = SharedController(cfg)
    job, K_true = _job(cfg, ctrl)
    rival = ctrl.problem.run(job)
    assert rival.accepted and rival.route_why.endswith("a rival model")
    ctrl.apply(rival, job.tick + 1)
    assert ctrl.job(job.tick + 1, job.t).last_q_h is None
    direct = replace(job, K_h_hat=K_true, lag=float(np.exp(-DT / 0.1)), rivals=())
    # the model in force explained, but the estimate has seen no sample yet: the prior's
    assert ctrl.rls.updates[ctrl.rls.member] == 0
    ctrl.apply(ctrl.problem.run(direct), job.tick + 1)
    assert ctrl.job(job.tick + 1, job.t).last_q_h is None
    rng = np.random.default_rng(0)
    memory = 1.0 / (1.0 - cfg.controller.forgetting)  # 67 samples
    for _ in range(2 * int(memory)):
        x = rng.standard_normal(3)
        ctrl.observe(x, -float(K_true[0] @ x), 0.0)
    r = ctrl.apply(ctrl.problem.run(direct), job.tick + 1)
    assert r.estimate is not None and r.code in ("accepted", "trust_region", "no_improvement")
    q = ctrl.job(job.tick + 1, job.t).last_q_h
    assert q is not None and q[0] == pytest.approx(0.5, rel=0.1)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("cell", "seed", "at_most"),
    [
        # the prior's cost at 1 s had closed the law route: 1.000 x fixed (0.88-0.91 elsewhere)
        ("tracker k=4", 9507, 0.92),
        # a rival's cost at 57 s had replaced the law design and closed the route: 0.991
        ("tracker k=2", 9509, 0.82),
    ],
)
def test_the_trackers_law_route_stays_open(cell, seed, at_most):
    cfg = cell_config(next(c for c in CELLS if c.name == cell), seed)
    J = {m: summarize(run_headless(cfg, m))["J_g_after"] for m in ("fixed", "adaptive")}
    assert J["adaptive"] <= at_most * J["fixed"]


@pytest.mark.slow
def test_the_keyboard_participant_keeps_the_fixed_gain():
    # seed 9500: a rival model's design at 30 s, undone at 40 s, left J_g after the change
    # 1.063 x fixed
    cfg = cell_config(next(c for c in CELLS if c.name == "keyboard"), 9500)
    fixed, adaptive = run_headless(cfg, "fixed"), run_headless(cfg, "adaptive")
    assert not [a for a in adaptive.adaptations if a.accepted]
    assert summarize(adaptive)["J_g_after"] == summarize(fixed)["J_g_after"]
