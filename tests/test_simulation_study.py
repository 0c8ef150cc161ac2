"""The paper's simulation study: adaptive against fixed against oracle, with fixed seeds."""

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset
from hitl_app.games import solve_nash
from hitl_app.sim.controller import ADAPTATION_CODES, AdaptationJob, SharedController
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.run import run_headless, settle_time, summarize

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies


@pytest.fixture(scope="module")
def paper_runs():
    cfg = load_preset("paper")
    return {mode: run_headless(cfg, mode) for mode in ("fixed", "adaptive", "oracle")}


@pytest.fixture(scope="module")
def paper_summary(paper_runs):
    return {mode: summarize(run) for mode, run in paper_runs.items()}


def test_adaptation_beats_fixed_after_the_change(paper_summary):
    f, a, o = (paper_summary[m]["rmse_after"] for m in ("fixed", "adaptive", "oracle"))
    # measured (seed 0): fixed 0.0459, adaptive 0.0342, oracle 0.0323: 86 % of the oracle's
    # improvement (seeds 0-2: median 83 %; the paper's estimator without the guard: 91 %)
    assert a < 0.85 * f
    assert o <= a * 1.001
    assert (f - a) / (f - o) >= 0.6
    # before the change the adaptive and fixed automations are alike
    assert paper_summary["adaptive"]["rmse_before"] == pytest.approx(
        paper_summary["fixed"]["rmse_before"], rel=0.1
    )


def test_the_guard_adapts_where_it_helps_and_says_why_not(paper_summary):
    s = paper_summary["adaptive"]
    # one adaptation a second: most find no improvement above its spread (the design in
    # force is as good), a few pass, and each rejection has its code (measured: 4 accepted,
    # 7 before the estimate restarted at a change)
    assert s["adaptations_accepted"] >= 3
    assert s["adaptations_accepted"] + s["adaptations_rejected"] == 119
    assert set(s["rejection_reasons"]) <= set(ADAPTATION_CODES)
    assert s["rejection_reasons"].get("unstable", 0) <= 2
    assert all(m["max_eig_real"] < -0.1 for m in paper_summary.values())


def test_the_estimate_restarts_at_the_change_and_follows_it_within_seconds(paper_runs):
    run = paper_runs["adaptive"]
    # the participant changes at 60 s; the change shows when the reference next steps
    # (63.4 s): the estimate restarts there, and once at the start (the estimate's own
    # start-up from the offline design), nowhere else
    assert [t for t in run.restarts if t > 10.0] == pytest.approx([63.36], abs=0.5)
    assert len(run.restarts) <= 2
    err = np.linalg.norm(run.K_h_hat - run.K_h_true, axis=1)
    err /= np.linalg.norm(run.K_h_true, axis=1)
    # a second after the restart within 5 % (measured 3.4 %; forgetting alone: 13 %, and
    # still 13 % at 69 s). (Later the accepted designs move the participant's gain again.)
    assert err[int(round(64.5 / run.config.dt))] < 0.05


def test_estimate_converges_after_the_change(paper_runs, paper_summary):
    run = paper_runs["adaptive"]
    s = paper_summary["adaptive"]
    # measured 10.5 s (21.1 s before the estimate restarted at a change, 8.5 s before the
    # guard's track measure): the changes it accepts come
    # later, and each moves the participant's gain again (the participant answers the design)
    assert s["settle_s"] is not None and s["settle_s"] <= 30.0
    assert s["final_K_h_rel_error"] < 0.05
    # the human became less attentive: its gain fell, the automation's rose (paper section 4)
    assert run.K_h_true[-1, 0] < 0.3 * run.K_h_true[0, 0]
    assert run.K_a[-1, 0] > run.K_a[0, 0]
    assert run.q_a[-1, 0] > run.q_a[0, 0]


def test_fixed_mode_never_changes_its_gain(paper_runs):
    run = paper_runs["fixed"]
    assert np.all(run.K_a == run.K_a[0])
    np.testing.assert_allclose(run.K_a[0], [4.39, 0.69, 1.62], atol=0.005)


def test_same_seed_same_bits_and_another_seed_differs():
    cfg = apply_overrides(load_preset("paper"), ["scenario.duration_s=20"])
    a, b = run_headless(cfg, "adaptive"), run_headless(cfg, "adaptive")
    for name in ("x", "u_h", "u_a", "K_h_hat", "K_a", "q_a"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    c = run_headless(apply_overrides(cfg, ["seed=1"]), "adaptive")
    assert not np.array_equal(a.u_h, c.u_h)


def test_simulated_human_plays_nash_against_the_current_automation():
    cfg = load_preset("paper")
    g = cfg.game.matrices()
    human = SimulatedHuman(cfg.human, g["A"], g["B"][0], g["B"][1], dt=cfg.dt, seed=0)
    q_a = np.array([35.49, 1.044, 3.589])
    human.respond_to(0.0, q_a)
    np.testing.assert_allclose(human.K.ravel(), [3.16, -0.69, -1.88], atol=0.005)
    assert human.respond_to(59.0, q_a) is False  # nothing changed
    human.respond_to(60.0, q_a)
    np.testing.assert_allclose(human.K.ravel(), [0.72, -0.38, -1.14], atol=0.005)
    sol = solve_nash(g["A"], g["B"], [np.diag([0.5, 0.2, 0.2]), np.diag(q_a)], [np.eye(1)] * 2)
    np.testing.assert_allclose(human.K, sol.K[0], atol=1e-9)


def test_guard_rejects_a_destabilising_gain_and_keeps_the_old_one():
    cfg = load_preset("paper")
    ctrl = SharedController(cfg)
    K_before = ctrl.K_a.copy()
    # an estimate that makes every design look unstable to the guard
    job = AdaptationJob(25, 1.0, np.array([[-40.0, 0.0, 0.0]]), ctrl.K_a.copy(), ctrl.design)
    result = ctrl.apply(ctrl.problem.run(job), 26)
    assert not result.accepted and result.code in {"unstable", "identification_failed"}
    assert np.array_equal(ctrl.K_a, K_before)
    assert ctrl.rejected == 1


def test_settle_time_definition():
    class R:
        t = np.arange(10.0)
        K_h_true = np.ones((10, 3))
        K_h_hat = np.ones((10, 3))

    r = R()
    r.K_h_hat = r.K_h_hat.copy()
    r.K_h_hat[:7] *= 1.5  # bad until t = 6, good from t = 7
    assert settle_time(r, 2.0) == 5.0
    r.K_h_hat[-1] *= 2  # bad at the end: never settles
    assert settle_time(r, 2.0) is None


def test_the_automation_designs_for_its_prior_not_the_true_human():
    cfg = apply_overrides(
        load_preset("paper"), ["human.Q_h=[5.0, 0.2, 0.2]", "controller.design_Q_h=[50, 0.2, 0.2]"]
    )
    ctrl = SharedController(cfg)
    # the prior's design, the paper's K_a, although this participant is someone else
    np.testing.assert_allclose(ctrl.K_a.ravel(), [4.39, 0.69, 1.62], atol=0.005)
    own = SharedController(apply_overrides(cfg, ["controller.design_Q_h=null"]))
    assert np.abs(own.K_a - ctrl.K_a).max() > 0.1
