"""The model route: a participant with a dead band, its gated law estimated and its loop
simulated (hitl_app.games.gated, hitl_app.sim.model_route)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset, with_participant_model
from hitl_app.games.gated import GatedLoopCost, fit_gated_law
from hitl_app.log.paths import SessionIds
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.run import incurred_global_cost, run_headless

DT = 0.04


def _dead_band(duration_s: float, *more: str):
    return apply_overrides(
        with_participant_model(load_preset("paper"), "typical"),
        ["human.dead_band_m=0.05", f"scenario.duration_s={duration_s}", *more],
    )


def _states(T: int, seed: int) -> np.ndarray:
    """A smooth random state sequence (each entry first-order filtered noise)."""
    rng = np.random.default_rng(seed)
    x = np.zeros((T, 3))
    for k in range(1, T):
        x[k] = 0.95 * x[k - 1] + rng.normal(0.0, [0.02, 0.05, 0.01])
    return x


def test_the_gated_law_of_a_simulated_participant_with_a_dead_band_is_recovered():
    """The project's simulated participant (typical: 0.2 s delay, 0.1 s lag, coloured
    remnant) with a 0.05 m dead band, fed 30 s of states: the fit finds the band within
    3 mm, the delay and the lag exactly and the gain within 6 % (norm), and explains 97 % of u_h,
    10 points more than the best linear law (measured: 0.989 against 0.822)."""
    cfg = _dead_band(30.0)
    g = cfg.game.matrices()
    human = SimulatedHuman(cfg.human, g["A"], g["B"][0], g["B"][1], dt=DT, seed=3)
    human.respond_to(0.0, np.array([35.0, 1.0, 3.6]))
    x = _states(750, 1)
    u = np.array([human.act(xk) for xk in x])
    law = fit_gated_law(x, u, delays=range(11), lags=[0.0, np.exp(-DT / 0.1), np.exp(-DT / 0.2)])
    assert abs(law.band - 0.05) <= 0.003, law.band
    assert law.delay == 5 and law.lag == pytest.approx(np.exp(-DT / 0.1))
    assert np.linalg.norm(law.K - human.K) <= 0.06 * np.linalg.norm(human.K), law.K
    assert law.fit >= 0.97 and law.fit - law.fit_linear > 0.1, (law.fit, law.fit_linear)
    assert 0.4 < law.inside < 0.95


def test_a_linear_participant_gets_no_band():
    """u = -K x(t - 0.12 s) through a 0.1 s lag with a little noise: the band is 0."""
    x = _states(600, 2)
    K = np.array([2.0, -0.5, -1.0])
    a = np.exp(-DT / 0.1)
    rng = np.random.default_rng(4)
    u = np.zeros(600)
    for k in range(3, 600):
        u[k] = a * u[k - 1] + (1 - a) * (-K @ x[k - 3] + rng.normal(0, 0.01))
    law = fit_gated_law(x, u, delays=range(6), lags=[0.0, a])
    assert law.delay == 3 and law.lag == pytest.approx(a)
    assert law.fit - law.fit_linear < 0.01  # (a band explains nothing more)
    np.testing.assert_allclose(law.K[0], K, rtol=0.03)


def _reference(cost: GatedLoopCost, K_h, K_a, band, d, a, noise):
    """The same loop, tick by tick."""
    x, v, J = np.zeros(cost.n), 0.0, 0.0
    hist = [np.zeros(cost.n)] * d
    for k in range(cost.N):
        hist.append(x)
        seen = hist.pop(0) if d else x
        c = -K_h @ seen + (0.0 if noise is None else noise[k])
        c = 0.0 if abs(seen[0]) < band else c
        v = a * v + (1 - a) * c
        ua = -K_a @ x
        J += (x @ cost.Q @ x + cost.r_h * v * v + cost.r_a * ua * ua) * cost.dt
        x = cost.Phi @ x + cost.bh * v + cost.ba * ua + cost.f[k]
    return J


def _block_cost(N: int = 300):
    cfg = load_preset("paper")
    from hitl_app.sim.plant import continuous_matrices, discretize_zoh

    m = discretize_zoh(continuous_matrices(cfg.game), DT)
    rng = np.random.default_rng(5)
    w = rng.normal(0.0, [0.1, 0.05], size=(N, 2))
    g = cfg.game.matrices()
    return GatedLoopCost(m.Ad, m.Bd_h, m.Bd_a, m.Ed, w, g["Q_g"], [1.0, 1.0], DT), rng


# (0, 1: blocks of one tick, 300 of them, so the state crosses chunks of 32 blocks; 7: the
# pass is no whole number of blocks, 300 = 42 * 7 + 6)
@pytest.mark.parametrize("delay", [0, 1, 5, 7])
def test_the_block_simulation_is_the_tick_by_tick_loop(delay):
    cost, rng = _block_cost()
    K_h = np.array([[0.8, -0.4, -1.1], [3.0, -0.6, -1.8]])
    K_a = np.array([[4.4, 0.7, 1.6], [4.2, 0.8, 2.1]])
    noise = rng.normal(0.0, 0.03, size=(2, 300))
    J = cost(K_h, K_a, [0.05, 0.02], delay, 0.67, noise)
    for i in range(2):
        ref = _reference(cost, K_h[i], K_a[i], [0.05, 0.02][i], delay, 0.67, noise[i])
        assert J[i] == pytest.approx(ref, rel=1e-10)


def test_loops_that_share_their_gains_are_each_their_own_loop():
    """The guard's batch: runs of loops with the same K_h and K_a (one map for the run)
    that differ in band and remnant, beside a loop of their own, no remnant for some:
    each J is its own loop's, tick by tick, and a loop's J does not depend on the batch
    it is in."""
    cost, rng = _block_cost()
    K_h = np.array([[3.0, -0.6, -1.8]] * 4 + [[2.6, -0.5, -1.5]] * 4)
    K_a = np.array([[4.4, 0.7, 1.6]] * 2 + [[4.0, 0.9, 1.9]] * 2 + [[4.4, 0.7, 1.6]] * 4)
    bands = np.array([0.05, 0.04, 0.05, 0.06, 0.05, 0.05, 0.045, 0.055])
    noise = rng.normal(0.0, 0.03, size=(8, 300))
    noise[1] = 0.0
    J = cost(K_h, K_a, bands, 3, 0.5, noise)
    for i in range(8):
        ref = _reference(cost, K_h[i], K_a[i], bands[i], 3, 0.5, noise[i])
        assert J[i] == pytest.approx(ref, rel=1e-10)
    alone = cost(K_h[5:6], K_a[5:6], bands[5], 3, 0.5, noise[5:6])
    assert alone[0] == pytest.approx(J[5], rel=1e-12)
    # a loop that diverges gets inf, the others their J
    K_bad = K_a.copy()
    K_bad[0] = [-40.0, -20.0, -20.0]
    J_bad = cost(K_h, K_bad, bands, 3, 0.5, noise)
    assert J_bad[0] == np.inf and np.allclose(J_bad[1:], J[1:], rtol=1e-12)


@pytest.mark.slow
def test_the_dead_band_participant_gets_the_model_route_and_beats_the_fixed_design():
    """The grid's dead-band cell at seed 0: the model route designs (the fit of a linear law
    stays poor all through), its gain steps are taken, and J_g after the change falls to
    0.94 of the fixed design's (the oracle: 0.92; measured 2026-12-22)."""
    cfg = apply_overrides(_dead_band(120.0), ["seed=0"])
    adaptive, fixed = run_headless(cfg, "adaptive"), run_headless(cfg, "fixed")
    ratio = incurred_global_cost(adaptive, since=60.0) / incurred_global_cost(fixed, since=60.0)
    assert ratio < 0.97, ratio
    model = [a for a in adaptive.adaptations if a.route == "model"]
    accepted = [a for a in model if a.accepted]
    assert len(model) >= 50 and len(accepted) >= 2
    for a in accepted:  # the guard: the fall of J_g above its spread; the named cost kept
        assert a.J_g_gain > a.J_g_spread >= 0.0 and a.max_eig_real < 0
        np.testing.assert_array_equal(a.design.Q_a, np.diag(fixed.q_a[0]))
    # once a gated law has explained the participant, no cost-route design
    first = min(a.t for a in model)
    assert not any(a.accepted and a.route == "cost" for a in adaptive.adaptations if a.t > first)


def test_keys_and_an_lq_player_never_take_the_model_route():
    """The arrow keys are no gated law (hitl_app.sim.model_route): the gated law's route is
    closed for them (their model route is the relay law's, hitl_app.sim.key_route); the
    typical LQ player is explained by a linear law and never reaches it."""
    keys = with_participant_model(load_preset("paper"), "keyboard")
    from hitl_app.sim.controller import SharedController

    assert SharedController(keys).problem.model.keys
    run = run_headless(apply_overrides(keys, ["scenario.duration_s=24"]), "adaptive")
    model = [a for a in run.adaptations if a.route == "model"]
    assert {a.route for a in run.adaptations} <= {"cost", "model"}
    assert all("relay law for the keys" in a.reason for a in model)
    typical = with_participant_model(load_preset("paper"), "typical")
    run = run_headless(apply_overrides(typical, ["scenario.duration_s=24"]), "adaptive")
    assert {a.route for a in run.adaptations} == {"cost"}


@pytest.mark.slow
def test_a_model_route_log_replays_exactly(tmp_path):
    from hitl_app.log.reader import read_session
    from hitl_app.session.loop import FakeClock
    from hitl_app.session.replay import replay_session
    from hitl_app.session.runtime import LiveSession

    session = LiveSession(
        _dead_band(40.0), source="sim", sessions_dir=tmp_path, ids=SessionIds("t", "M01", 1),
        duration_s=40.0, clock=FakeClock(),
    )  # fmt: skip
    result = asyncio.run(session.run())
    assert result.reason == "completed"
    designs = read_session(result.path).messages["/design"]
    model = [m for m in designs if m["route"] == "model"]
    assert model and all(m["route_why"].startswith("poor_fit") for m in model)
    assert replay_session(result.path).max_abs_diff == 0.0
