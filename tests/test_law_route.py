"""The law route: a design against the participant's estimated law when no cost explains it."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset, with_participant_model
from hitl_app.games import best_response_gain, design_against_law, lqr_gain
from hitl_app.log.paths import SessionIds
from hitl_app.sim.run import incurred_global_cost, run_headless, settle_time

A = np.array([[-0.1, 0.0, 0.0], [0.0, 0.0, 0.9], [0.0, 0.0, 0.0]])
B_H = np.array([[0.85], [0.0], [0.0]])
B_A = np.array([[1.95], [0.0], [1.25]])


def _tracker(duration_s: float = 40.0, *more: str):
    return apply_overrides(
        with_participant_model(load_preset("paper"), "tracker"),
        [f"scenario.duration_s={duration_s}", "human.schedule=[]", *more],
    )


def test_the_best_response_is_the_lqr_of_the_law_loop():
    K_h = np.array([[2.0, 0.0, 0.0]])
    q = np.array([30.0, 1.0, 3.0])
    K = best_response_gain(A - B_H @ K_h, B_A, q)
    np.testing.assert_allclose(K, lqr_gain(A - B_H @ K_h, B_A, np.diag(q), np.eye(1)), rtol=1e-9)


def test_the_law_design_finds_the_minimum_of_a_cost_of_the_gain():
    """A cost whose minimum is the family's gain at a known Q_a: the search from elsewhere,
    spread over calls as the controller spreads it, ends there; the box holds it."""
    K_h = np.array([[2.0, 0.0, 0.0]])
    A_law = A - B_H @ K_h
    z_star = np.log([20.0, 2.0, 0.5])
    K_star = best_response_gain(A_law, B_A, np.exp(z_star))

    def cost(K):
        return 1.0 + float(np.sum((K - K_star) ** 2))

    z, H = np.log([35.0, 1.0, 3.6]), None
    for _ in range(20):
        d = design_against_law(A, B_H, B_A, K_h, cost, z0=z, hess_inv=H, max_iter=3, gtol=1e-9)
        z, H = np.log(d.q_a), d.hess_inv
    np.testing.assert_allclose(d.K_a, K_star, atol=2e-3)
    assert d.J_g == pytest.approx(1.0, abs=1e-5) and d.route == "law"
    boxed = design_against_law(
        A, B_H, B_A, K_h, cost, z0=np.log([35.0, 1.0, 3.6]),
        lower=np.log([35.0, 1.0, 3.6]) - 0.5, upper=np.log([35.0, 1.0, 3.6]) + 0.5,
    )  # fmt: skip
    assert np.max(np.abs(np.log(boxed.q_a) - np.log([35.0, 1.0, 3.6]))) <= 0.5 + 1e-12


def test_a_tracker_gets_the_law_route_and_beats_the_fixed_design():
    """A participant who only watches the tip (the tracker preset: u_h = -2 d_m(t - 0.25 s)
    through a 0.1 s lag, coloured remnant): no cost explains it (not_identifiable), the law
    route designs against the estimated law (from 17 s on, once the fit has held for
    law_after_s) and cuts J_g from 20 s on to 0.66 of the fixed design's (measured
    2026-12-22)."""
    cfg = _tracker()
    adaptive, fixed = run_headless(cfg, "adaptive"), run_headless(cfg, "fixed")
    ratio = incurred_global_cost(adaptive, since=20.0) / incurred_global_cost(fixed, since=20.0)
    assert ratio < 0.75, ratio
    law = [a for a in adaptive.adaptations if a.route == "law"]
    accepted = [a for a in law if a.accepted]
    assert len(law) >= 20 and len(accepted) >= 3
    reasons = ("not_identifiable", "inconsistent_gain", "identification_failed")
    assert all(a.route_why.startswith(reasons) for a in law)
    for a in accepted:  # the guard's verdict: improvement above its spread, stable
        assert a.J_g_gain > a.J_g_spread >= 0.0 and a.max_eig_real < 0
        np.testing.assert_array_equal(a.design.K_h, a.K_h_hat)  # the law held fixed
    # before law_after_s without a cost, no law route
    assert min(a.t for a in law) >= cfg.controller.law_after_s


def test_without_the_law_route_the_tracker_is_the_fixed_session():
    cfg = _tracker(20.0, "controller.law_route=false")
    adaptive = run_headless(cfg, "adaptive")
    assert not any(a.accepted for a in adaptive.adaptations)
    assert {a.route for a in adaptive.adaptations} == {"cost"}


def test_the_ideal_participant_never_takes_the_law_route_and_its_estimate_settles_fast():
    """The paper's LQ player is unexplained only in spells shorter than law_after_s. Its
    estimate settles within 10 % of its gain 3.8 s after the change at seed 1 (the change
    shows at the next reference step, 3.4 s later): each taken design moves the estimate by
    the participant's predicted change of gain (controller.follow_response). Without that,
    11.9 s: the estimate relearnt each re-equilibration from the samples (measured
    2026-12-22)."""
    cfg = apply_overrides(load_preset("paper"), ["seed=1"])
    run = run_headless(cfg, "adaptive")
    assert {a.route for a in run.adaptations} == {"cost"}
    assert settle_time(run, 60.0) <= 6.0
    late = run_headless(apply_overrides(cfg, ["controller.follow_response=false"]), "adaptive")
    assert settle_time(late, 60.0) > 10.0


def test_the_estimator_shifts_every_member_and_keeps_its_covariance():
    from hitl_app.games import DelayedGainEstimator

    est = DelayedGainEstimator(3, 1, max_delay=2, lags=[0.0, 0.5], K0=np.ones((1, 3)))
    P = est.P
    est.shift(np.array([[0.1, -0.2, 0.3]]))
    np.testing.assert_allclose(est.K, [[1.1, 0.8, 1.3]])
    np.testing.assert_allclose(est.K_at(2, 1), [[1.1, 0.8, 1.3]])
    np.testing.assert_array_equal(est.P, P)
    est.shift(np.array([[np.nan, 0.0, 0.0]]))  # (a non-finite entry moves nothing)
    np.testing.assert_allclose(est.K, [[1.1, 0.8, 1.3]])


def test_the_design_log_names_the_route_and_replays(tmp_path):
    """/design says which route each design took and why; the log replays exactly."""
    from hitl_app.log.reader import read_session
    from hitl_app.session.loop import FakeClock
    from hitl_app.session.replay import replay_session
    from hitl_app.session.runtime import LiveSession

    session = LiveSession(
        _tracker(20.0), source="sim", sessions_dir=tmp_path, ids=SessionIds("t", "L01", 1),
        duration_s=20.0, clock=FakeClock(),
    )  # fmt: skip
    result = asyncio.run(session.run())
    assert result.reason == "completed" and result.adaptations_accepted >= 1
    designs = read_session(result.path).messages["/design"]
    routes = {m["route"] for m in designs}
    assert routes == {"cost", "law"}
    law = [m for m in designs if m["route"] == "law"]
    reasons = ("not_identifiable", "inconsistent_gain", "identification_failed")
    assert all(m["route_why"].startswith(reasons) for m in law), {m["route_why"] for m in law}
    assert any(m["accepted"] for m in law)
    assert all(m["route_why"] == "" for m in designs if m["route"] == "cost")
    assert replay_session(result.path).max_abs_diff == 0.0


def test_the_cost_route_starts_from_a_law_design_in_force():
    """An LQ player explained again after a law design: the cost route's search starts at
    the law design's Q_a (from the identified cost's equilibrium there) and designs."""
    from hitl_app.sim.controller import AdaptationJob, SharedController

    cfg = load_preset("paper")
    ctl = SharedController(cfg)
    p, initial = ctl.problem, ctl.initial
    K_h = initial.K_h

    def J(K_a):
        return p.prediction.track_cost(K_h, K_a, 0, 0.0)

    law = design_against_law(A, B_H, B_A, K_h, J, z0=np.log(initial.q_a) + 0.3, max_iter=1)
    job = AdaptationJob(
        100, 4.0, K_h.copy(), initial.K_a.copy(), law, covariance=1e-6 * np.eye(3), offline=initial
    )
    result = p.run(job)
    assert result.route == "cost" and result.code not in ("design_failed", "design_not_converged")
    assert result.design is not None and result.design.route == "cost"
    # the identified cost is the paper's: the design heads back to the offline one
    assert np.max(np.abs(np.log(result.design.q_a / initial.q_a))) < np.max(
        np.abs(np.log(law.q_a / initial.q_a))
    )


def test_the_law_route_is_closed_for_a_participant_a_cost_has_explained():
    """With ``law_after_cost`` false, a participant whose cost was identified earlier in the
    session (``last_q_h``) is taken for an LQ player: the law route does not take it,
    however long no cost explains it now. True (the default) opens it for them."""
    from dataclasses import replace

    from hitl_app.sim.controller import AdaptationJob, SharedController

    cfg = apply_overrides(load_preset("paper"), ["controller.law_after_cost=false"])
    ctl = SharedController(cfg)
    initial = ctl.initial
    job = AdaptationJob(
        100, 40.0, initial.K_h.copy(), initial.K_a.copy(), initial, offline=initial,
        covariance=1e-6 * np.eye(3), unexplained_s=30.0,
    )  # fmt: skip
    assert ctl.problem.law.applies(job)
    explained = replace(job, last_q_h=np.asarray(cfg.human.Q_h, float))
    assert not ctl.problem.law.applies(explained)
    opened = SharedController(apply_overrides(cfg, ["controller.law_after_cost=true"]))
    assert opened.problem.law.applies(explained)


def test_a_law_that_steers_the_tip_away_from_its_target_gets_no_design():
    """The law route holds the estimated law; one whose gain on the tip's deviation is not
    positive is the remnant's (the heavy remnant's estimate at fresh seed 9902: K_h,1 -0.4
    to -1.0 where the participant's was 0.5-0.7, J_g after the change 1.070 x fixed with
    designs against it): implausible_law, and no design. The same law with the sign of
    the tip gain put right gets the route's design."""
    from hitl_app.sim.controller import ADAPTATION_CODES, AdaptationJob, SharedController

    ctl = SharedController(load_preset("paper"))
    initial = ctl.initial
    K_h = np.array([[-0.42, -0.56, -1.29]])
    job = AdaptationJob(
        2350, 94.0, K_h, initial.K_a.copy(), initial, offline=initial,
        covariance=1e-6 * np.eye(3), unexplained_s=30.0,
    )  # fmt: skip
    assert ctl.problem.law.applies(job)
    outcome = dict(outcome=lambda *a, **kw: (a, kw), rejected=None, why="not_identifiable")
    (accepted, code, reason, design, _), kw = ctl.problem.law.run(job, **outcome)
    assert not accepted and code == "implausible_law" and design is None
    assert "-0.42" in reason and kw["route"] == "law" and code in ADAPTATION_CODES
    right = AdaptationJob(**{**job.__dict__, "K_h_hat": np.abs(K_h) * [[1, -1, -1]]})
    (_, code, _, design, _), _ = ctl.problem.law.run(right, **outcome)
    assert code != "implausible_law" and design is not None
