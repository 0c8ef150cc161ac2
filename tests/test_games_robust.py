"""The estimator bank for delayed, lagging, coloured-noisy players and the delayed-loop check.

Tested by their defining equations: the stacked map against a direct simulation, each member
of the bank against a plain RLS on its own regressor, and recovery of a synthetic player's
delay and gain where the paper's estimator is biased.
"""

import numpy as np
import pytest

from hitl_app.config import load_preset
from hitl_app.games import (
    DelayedGainEstimator,
    DelayedLoop,
    RecursiveLeastSquares,
    closed_loop_eigenvalues,
    delayed_loop_abscissa,
    zoh,
)
from hitl_app.games.delayed import delayed_closed_loop
from hitl_app.sim.controller import SharedController

DT = 0.04


@pytest.fixture(scope="module")
def paper_pair():
    c = SharedController(load_preset("paper"))
    p = c.problem
    return p.A, p.B, c.initial.K_h, c.initial.K_a


def test_stacked_map_is_the_delayed_lagged_loop(paper_pair):
    A, B, K_h, K_a = paper_pair
    Phi, (G_h, G_a) = zoh(A, B, DT)
    d, a = 5, np.exp(-DT / 0.1)
    F = delayed_closed_loop(Phi, [G_h, G_a], [K_h, K_a], [d, 0], [a, 0.0])
    assert F.shape == (3 + d + 1,) * 2  # x, the participant's d outputs K_h x, the lag
    x0 = np.array([0.5, 1.0, 0.1])
    hist = [x0.copy()] * (d + 1)
    x, v = x0.copy(), 0.0
    z = np.concatenate([x0, np.full(d, float(K_h[0] @ x0)), np.zeros(1)])
    for _ in range(40):
        hist.append(x.copy())
        v = a * v - (1 - a) * float(K_h[0] @ hist[-1 - d])
        x = Phi @ x + G_h[:, 0] * v - G_a[:, 0] * float(K_a[0] @ x)
        z = F @ z
    assert np.max(np.abs(z[:3] - x)) < 1e-12


def test_both_players_delayed_and_lagging(paper_pair):
    """Both delay lines and both lags in one map, against the loop run directly; its
    spectral radius is that of the loop stacked on the delayed *state* (the textbook form,
    n (D + 1) + lags entries), which only adds zero eigenvalues."""
    A, B, K_h, K_a = paper_pair
    Phi, (G_h, G_a) = zoh(A, B, DT)
    d, a = [4, 2], [np.exp(-DT / 0.1), np.exp(-DT / 0.05)]
    K = [K_h, K_a]
    F = delayed_closed_loop(Phi, [G_h, G_a], K, d, a)
    assert F.shape == (3 + 4 + 2 + 2,) * 2
    x0 = np.array([0.5, 1.0, 0.1])
    hist = [x0.copy()] * 5
    x, v = x0.copy(), [0.0, 0.0]
    z = np.concatenate([x0, np.full(4, K_h[0] @ x0), np.full(2, K_a[0] @ x0), np.zeros(2)])
    for _ in range(40):
        hist.append(x.copy())
        v = [a[i] * v[i] - (1 - a[i]) * float(K[i][0] @ hist[-1 - d[i]]) for i in range(2)]
        x = Phi @ x + G_h[:, 0] * v[0] + G_a[:, 0] * v[1]
        z = F @ z
    assert np.max(np.abs(z[:3] - x)) < 1e-12
    # the state-stacked map: z = [x_k .. x_{k-4}, u_h,k-1, u_a,k-1]
    S = np.zeros((17, 17))
    S[:3, :3] = Phi
    S[3:15, :12] = np.eye(12)
    for i, (G, row) in enumerate(((G_h, 15), (G_a, 16))):
        U = np.zeros(17)
        U[3 * d[i] : 3 * d[i] + 3] = -(1 - a[i]) * K[i][0]
        U[row] = a[i]
        S[row] = U
        S[:3] += np.outer(G[:, 0], U)
    rho = lambda M: np.max(np.abs(np.linalg.eigvals(M)))  # noqa: E731
    assert rho(F) == pytest.approx(rho(S), rel=1e-12)
    # every eigenvalue of the compact map is one of the state-stacked map (S - λ I singular)
    for lam in np.linalg.eigvals(F):
        sv = np.linalg.svd(S - lam * np.eye(17), compute_uv=False)
        assert sv[-1] < 1e-9 * sv[0]


@pytest.mark.parametrize(
    "delays, lags", [([5, 0], [0.67, 0.0]), ([0, 0], [0.0, 0.5]), ([3, 2], [0.0, 0.3])]
)
def test_the_loop_built_once_is_the_map_for_every_gain(paper_pair, delays, lags):
    # the structure built once and the gains written in: the same map to the bit, for gains
    # that change from call to call (the guard checks a dozen per adaptation)
    A, B, K_h, K_a = paper_pair
    Phi, Gamma = zoh(A, B, DT)
    loop = DelayedLoop(Phi, Gamma, [1, 1], delays, DT, lags)
    rng = np.random.default_rng(3)
    for _ in range(5):
        K = [K_h * (1 + 0.3 * rng.normal(size=3)), K_a * (1 + 0.3 * rng.normal(size=3))]
        F = delayed_closed_loop(Phi, Gamma, K, delays, lags)
        np.testing.assert_array_equal(loop.closed_loop(K), F)
        assert loop.abscissa(K) == delayed_loop_abscissa(Phi, Gamma, K, delays, DT, lags)


def test_abscissa_without_delay_is_the_sampled_continuous_loop(paper_pair):
    A, B, K_h, K_a = paper_pair
    Phi, G = zoh(A, B, DT)
    s = delayed_loop_abscissa(Phi, G, [K_h, K_a], [0, 0], DT)
    direct = np.log(np.max(np.abs(np.linalg.eigvals(Phi - G[0] @ K_h - G[1] @ K_a)))) / DT
    assert s == pytest.approx(direct, abs=1e-12)
    cont = closed_loop_eigenvalues(A, B, [K_h, K_a]).real.max()
    assert s == pytest.approx(cont, abs=0.02)  # measured: -0.618 against -0.608


def test_a_delay_the_design_ignores_can_destabilise(paper_pair):
    A, B, K_h, K_a = paper_pair
    Phi, G = zoh(A, B, DT)
    # a stiff participant (10x the gain) is stable without delay and unstable 0.3 s late
    s0 = delayed_loop_abscissa(Phi, G, [10 * K_h, K_a], [0, 0], DT)
    s3 = delayed_loop_abscissa(Phi, G, [10 * K_h, K_a], [8, 0], DT)
    assert s0 < -0.3 and s3 > 0.0


def _open_loop_data(n_samples, *, delay, lag_pole, noise_pole, noise_std, seed=1):
    """A player u = lag(-K x_{k-delay} + AR(1) noise) on an exciting state sequence."""
    rng = np.random.default_rng(seed)
    K = np.array([[3.0, -0.7, -1.9]])
    X = np.zeros((n_samples, 3))
    for k in range(1, n_samples):  # a slowly varying, exciting state (AR(1) per entry)
        X[k] = 0.95 * X[k - 1] + 0.3 * rng.standard_normal(3)
    U = np.zeros(n_samples)
    n = v = 0.0
    for k in range(n_samples):
        n = noise_pole * n + noise_std * rng.standard_normal()
        c = -float(K[0] @ X[max(k - delay, 0)]) + n
        v = lag_pole * v + (1 - lag_pole) * c
        U[k] = v
    return K, X, U


def test_each_member_is_a_plain_rls_on_its_regressor():
    K, X, U = _open_loop_data(400, delay=3, lag_pole=0.0, noise_pole=0.0, noise_std=0.05)
    bank = DelayedGainEstimator(3, 1, max_delay=5, forgetting=0.985)
    plain = {d: RecursiveLeastSquares(3, 1, forgetting=0.985) for d in (0, 3, 5)}
    for k in range(len(U)):
        bank.update(X[k], U[k])
        for d, rls in plain.items():
            if k >= d + 1:  # a member starts once its delay line (plus one) is full
                rls.update(X[k - d], U[k])
    for d, rls in plain.items():
        assert np.max(np.abs(bank.K_at(d) - rls.K)) < 1e-10


@pytest.mark.parametrize(
    ("delay", "lag_pole", "noise_pole"),
    [(0, 0.0, 0.0), (5, 0.0, 0.0), (5, np.exp(-DT / 0.1), 0.0), (5, 0.0, np.exp(-DT / 0.2))],
)
def test_the_bank_recovers_delay_and_gain(delay, lag_pole, noise_pole):
    K, X, U = _open_loop_data(
        3000, delay=delay, lag_pole=lag_pole, noise_pole=noise_pole, noise_std=0.05
    )
    bank = DelayedGainEstimator(
        3,
        1,
        max_delay=10,
        lags=[0.0, np.exp(-DT / 0.05), np.exp(-DT / 0.1)],
        remnant_poles=[0.0, np.exp(-DT / 0.2)],
        forgetting=0.995,
    )
    paper = RecursiveLeastSquares(3, 1, forgetting=0.995)
    for k in range(len(U)):
        bank.update(X[k], U[k])
        paper.update(X[k], U[k])
    assert bank.delay == delay
    assert bank.lag == pytest.approx(lag_pole)
    err = np.linalg.norm(bank.K - K) / np.linalg.norm(K)
    assert err < 0.03
    assert bank.fit > 0.95
    if delay:  # the paper's estimator, blind to the delay, is far off
        assert np.linalg.norm(paper.K - K) / np.linalg.norm(K) > 5 * err


def test_left_out_samples_change_nothing_but_the_delay_line():
    K, X, U = _open_loop_data(300, delay=2, lag_pole=0.0, noise_pole=0.0, noise_std=0.05)
    a = DelayedGainEstimator(3, 1, max_delay=4)
    b = DelayedGainEstimator(3, 1, max_delay=4)
    for k in range(len(U)):
        a.update(X[k], U[k])
        b.update(X[k], 1e6 if k % 7 == 0 else U[k], use=k % 7 != 0)
    assert b.left_out == len(range(0, 300, 7))
    # b saw fewer samples but the same regressors: its estimate is close, never pulled to 1e6
    assert np.linalg.norm(b.K - K) / np.linalg.norm(K) < 0.05


def test_fit_tells_a_relay_from_a_linear_player():
    K, X, U = _open_loop_data(2000, delay=0, lag_pole=0.0, noise_pole=0.0, noise_std=0.02)
    relay = np.sign(U) * (np.abs(U) > 0.5)
    lin, rel = DelayedGainEstimator(3, 1, max_delay=3), DelayedGainEstimator(3, 1, max_delay=3)
    for k in range(len(U)):
        lin.update(X[k], U[k])
        rel.update(X[k], relay[k])
    assert lin.fit > 0.99 and lin.sustained_fit > 0.99
    assert rel.sustained_fit < 0.8


def test_equilibrium_cost_is_solve_nash_then_global_cost():
    from hitl_app.config import load_preset
    from hitl_app.games import EquilibriumCost, global_cost, solve_nash

    g = load_preset("paper").game.matrices()
    cost = EquilibriumCost(g["A"], g["B"], g["Q_g"], g["R_g"], X0=g["X0"])
    for q_h, q_a in (([50.0, 0.2, 0.2], [0.1, 5.0, 90.0]), ([0.5, 0.2, 0.2], [38.9, 0.69, 1.29])):
        nash = solve_nash(g["A"], g["B"], [np.diag(q_h), np.diag(q_a)], [np.eye(1), np.eye(1)])
        J = global_cost(g["A"], g["B"], nash.K, g["Q_g"], g["R_g"], X0=g["X0"])
        J_fast, sol = cost(q_h, q_a)
        assert J_fast == pytest.approx(J, rel=1e-10)
        assert np.max(np.abs(np.concatenate(sol.K) - np.concatenate(nash.K))) < 1e-8
        # warm from another equilibrium: the same answer
        assert cost(q_h, q_a, warm=sol)[0] == pytest.approx(J, rel=1e-10)
    with pytest.raises(ValueError, match="player 1 must be 3 finite values"):
        cost([1.0, 1.0, 1.0], [1.0, float("nan"), 1.0])


def test_an_equilibrium_far_from_every_warm_start_is_refused_without_a_cold_start():
    """The guard's vertices ask for equilibria near the estimate's: one that only the cold
    start reaches (best responses, about a second) is refused with cold=False, after the
    two warm starts' Newton steps alone."""
    from hitl_app.config import load_preset
    from hitl_app.errors import NashError
    from hitl_app.games import EquilibriumCost

    g = load_preset("paper").game.matrices()
    cost = EquilibriumCost(g["A"], g["B"], g["Q_g"], g["R_g"], X0=g["X0"], tol=1e-7)
    q_a = [34.684, 1.107, 3.701]
    _, near = cost([0.5, 0.2, 0.2], q_a)
    far_q_h = [0.0, 0.003, 2.641]  # a vertex's identified cost in a replayed session
    with pytest.raises(NashError, match="no equilibrium near the warm starts") as err:
        cost(far_q_h, q_a, warm=near, fallback=near, cold=False)
    assert err.value.iterations <= 60  # Newton only (2 x 30 steps at most)
    _, sol = cost(far_q_h, q_a, warm=near)  # the cold start finds it: measured 338 steps
    assert sol.method == "best_response+newton" and sol.iterations > 100
    assert sol.K[1][0, 2] > 5.0  # the automation all on the heading (the collapse)


@pytest.mark.parametrize("delay, lag_pole", [(0, 0.0), (5, 0.0), (3, np.exp(-DT / 0.1))])
def test_periodic_loop_cost_is_the_simulated_steady_state(paper_pair, delay, lag_pole):
    """Over one period of a periodic input, the frequency-domain cost equals a direct
    simulation run until the loop forgets its start (to 1e-12)."""
    from hitl_app.games import PeriodicLoopCost

    A, B, K_h, K_a = paper_pair
    E = np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
    Phi, (G_h, G_a, G_w) = zoh(A, [*B, E], DT)
    w = np.random.default_rng(3).standard_normal((250, 2))
    Q, R = np.diag([35.0, 1.0, 3.0]), [1.0, 1.0]
    # a base loop other than the one evaluated: the result must not depend on it
    cost = PeriodicLoopCost(Phi, [G_h, G_a], G_w, w, Q, R, DT, [0.8 * K_h, 1.2 * K_a])
    J = cost([K_h, K_a], [delay, 0], [lag_pole, 0.0])
    hist = [np.zeros(3)] * (delay + 1)
    x, u_h = np.zeros(3), 0.0
    for _ in range(40):  # the slowest pole decays to ~1e-25 in 40 periods of 10 s
        total = 0.0
        for k in range(len(w)):
            u_h = lag_pole * u_h - (1 - lag_pole) * float(K_h[0] @ hist[-1 - delay])
            u_a = -float(K_a[0] @ x)
            total += (x @ Q @ x + R[0] * u_h**2 + R[1] * u_a**2) * DT
            x = Phi @ x + G_h[:, 0] * u_h + G_a[:, 0] * u_a + G_w @ w[k]
            hist = [*hist[1:], x]
    assert J == pytest.approx(total, rel=1e-12)
    assert J > 0


def test_the_track_cost_predicts_what_a_run_incurs():
    """The guard's track measure for the loop of a fixed-mode run (the participant's true
    gain after the change, the offline K_a) against J_g incurred over the run's second lap:
    within 0.5 % (the lap is one half of the period the measure takes); and it tells the
    oracle's re-design at Q_g x 0.3 harmful (+1.3 %), at the paper's weights helpful (-4.3 %),
    as the runs do."""
    from hitl_app.config import apply_overrides
    from hitl_app.sim.run import incurred_global_cost, run_headless

    for q_g, sign in (("[10.5,0.3,0.9]", 1.0), ("[35.0,1.0,3.0]", -1.0)):
        cfg = apply_overrides(load_preset("paper"), [f"game.Q_g={q_g}", "human.noise_std=0"])
        c = SharedController(cfg)
        fixed, oracle = run_headless(cfg, "fixed"), run_headless(cfg, "oracle")
        T_fixed = (
            c.problem.prediction.track_cost(fixed.K_h_true[-1][None], c.initial.K_a, 0, 0.0) / 2
        )
        design = c.problem.design(np.array([0.5, 0.2, 0.2]), None, online=False)
        T_oracle = c.problem.prediction.track_cost(design.K_h, design.K_a, 0, 0.0) / 2
        J_fixed = incurred_global_cost(fixed, since=60.0)
        J_oracle = incurred_global_cost(oracle, since=60.0)
        assert T_fixed == pytest.approx(J_fixed, rel=5e-3)
        assert T_oracle == pytest.approx(J_oracle, rel=5e-3)
        assert sign * (T_oracle / T_fixed - 1) > 0.01
        assert sign * (J_oracle / J_fixed - 1) > 0.01
