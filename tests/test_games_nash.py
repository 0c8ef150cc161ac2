"""The Nash solver against its defining equations, scipy's CARE and the paper's numbers."""

import numpy as np
import pytest
import scipy.linalg as sla

from hitl_app.errors import NashError, ShapeError
from hitl_app.games import lqr_gain, nash_residual, solve_nash
from hitl_app.games.nash import _best_response, _Game

A = np.array([[-0.1, 0, 0], [0, 0, 0.9], [0, 0, 0]])
B_h = np.array([[0.85], [0], [0]])
B_a = np.array([[1.95], [0], [1.25]])
Q_h = np.diag([50, 0.2, 0.2])
Q_a = np.diag([35.49, 1.044, 3.589])  # gives the paper's gains (docs/results/paper.md)
R = [np.eye(1), np.eye(1)]


def random_game(rng, n, N):
    A = rng.normal(size=(n, n))
    B = [rng.normal(size=(n, rng.integers(1, 3))) for _ in range(N)]
    Q = []
    for _ in range(N):
        L = rng.normal(size=(n, n))
        Q.append(L @ L.T / n + 0.1 * np.eye(n))
    R = [[np.eye(b.shape[1]) * (1.0 if i == j else 0.0) for j, b in enumerate(B)] for i in range(N)]
    for i in range(N):
        R[i][i] = np.eye(B[i].shape[1]) * rng.uniform(0.5, 2)
    return A, B, Q, R


def test_paper_game_equilibrium_is_the_published_one():
    sol = solve_nash(A, [B_h, B_a], [Q_h, Q_a], R)
    np.testing.assert_allclose(sol.K[0].ravel(), [3.16, -0.69, -1.88], atol=0.005)
    np.testing.assert_allclose(sol.K[1].ravel(), [4.39, 0.69, 1.62], atol=0.005)
    assert sol.stable and sol.residual < 1e-9
    assert nash_residual(A, [B_h, B_a], [Q_h, Q_a], R, sol.P) < 1e-9
    assert np.max(sol.eigenvalues.real) < 0
    np.testing.assert_allclose(sol.A_cl, A - B_h @ sol.K[0] - B_a @ sol.K[1])
    for P in sol.P:
        assert np.linalg.eigvalsh(P)[0] > -1e-9
    # the gains are R^-1 B' P
    np.testing.assert_allclose(sol.K[0], B_h.T @ sol.P[0], atol=1e-10)


def test_changed_human_with_the_old_automation():
    sol = solve_nash(A, [B_h, B_a], [np.diag([0.5, 0.2, 0.2]), Q_a], R)
    # published [0.72, -0.38, -1.13]; the consistent reading gives -1.137 (docs/results/paper.md)
    np.testing.assert_allclose(sol.K[0].ravel(), [0.72, -0.38, -1.14], atol=0.005)


def test_one_player_is_scipys_lqr():
    rng = np.random.default_rng(3)
    A1 = rng.normal(size=(4, 4))
    B1 = rng.normal(size=(4, 2))
    Q1 = np.eye(4) * 2
    R1 = np.diag([1.0, 3.0])
    sol = solve_nash(A1, [B1], [Q1], [R1])
    X = sla.solve_continuous_are(A1, B1, Q1, R1)
    np.testing.assert_allclose(sol.K[0], np.linalg.solve(R1, B1.T @ X), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sol.K[0], lqr_gain(A1, B1, Q1, R1), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("N", [2, 3])
@pytest.mark.parametrize("seed", range(6))
def test_random_games_satisfy_the_coupled_ares(N, seed):
    rng = np.random.default_rng(100 * N + seed)
    A_, B, Q, R_ = random_game(rng, 3 + seed % 2, N)
    sol = solve_nash(A_, B, Q, R_)  # these seeded games all have a stabilising equilibrium
    assert sol.residual < 1e-9
    assert nash_residual(A_, B, Q, R_, sol.P) < 1e-9
    assert np.max(np.linalg.eigvals(sol.A_cl).real) < 0
    for P in sol.P:
        assert np.linalg.eigvalsh(P)[0] > -1e-8 * max(1, np.abs(P).max())


def test_two_algorithms_agree():
    """Newton from a warm start and plain best-response iterations reach the same point."""
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(20):
        A_, B, Q, R_ = random_game(rng, 3, 2)
        try:
            sol = solve_nash(A_, B, Q, R_)
        except NashError:
            continue
        from hitl_app.games._checks import check_game

        game = _Game(*check_game(A_, B, Q, R_))
        K_br, _, ok = _best_response(game, np.concatenate(sol.K) + 0.01, sweeps=2000, tol=1e-13)
        if not ok:
            continue
        np.testing.assert_allclose(K_br, np.concatenate(sol.K), atol=1e-7)
        checked += 1
    assert checked >= 5


def test_warm_start_gives_the_same_equilibrium():
    cold = solve_nash(A, [B_h, B_a], [Q_h * 1.01, Q_a], R)
    base = solve_nash(A, [B_h, B_a], [Q_h, Q_a], R)
    warm = solve_nash(A, [B_h, B_a], [Q_h * 1.01, Q_a], R, K0=base)
    assert warm.method == "newton" and warm.iterations <= 4
    np.testing.assert_allclose(warm.K[0], cold.K[0], atol=1e-8)
    np.testing.assert_allclose(warm.K[1], cold.K[1], atol=1e-8)


def test_a_bad_warm_start_falls_back_to_the_stabilising_equilibrium():
    ref = solve_nash(A, [B_h, B_a], [Q_h, Q_a], R)
    bad = [np.array([[-5.0, 3.0, 2.0]]), np.array([[-3.0, 0.0, -1.0]])]  # destabilising
    sol = solve_nash(A, [B_h, B_a], [Q_h, Q_a], R, K0=bad)
    np.testing.assert_allclose(sol.K[0], ref.K[0], atol=1e-8)


def test_no_stabilising_equilibrium_is_a_named_error():
    # the human alone cannot stabilise the vehicle's double integrator
    with pytest.raises(NashError, match="not stabilisable"):
        solve_nash(A, [B_h], [Q_h], [np.eye(1)])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"A": np.zeros((3, 2))}, "A must be square"),
        ({"B": [B_h[:2], B_a]}, r"B\[0\] must be 3xm, got 2x1"),
        ({"Q": [np.diag([1, 1]), Q_a]}, r"Q\[0\] must be 3x3, got 2x2"),
        ({"Q": [np.diag([1, np.nan, 1]), Q_a]}, r"Q\[0\] has non-finite"),
        ({"Q": [np.diag([1, -1, 1]), Q_a]}, r"Q\[0\] must be positive semidefinite"),
        ({"Q": [np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1]]), Q_a]}, r"Q\[0\] must be symmetric"),
        ({"R": [np.zeros((1, 1)), np.eye(1)]}, r"R\[0\]\[0\] must be positive definite"),
        ({"R": [np.eye(2), np.eye(1)]}, r"R\[0\]\[0\] must be 1x1, got 2x2"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    args = {"A": A, "B": [B_h, B_a], "Q": [Q_h, Q_a], "R": R} | kwargs
    with pytest.raises(ShapeError, match=match):
        solve_nash(args["A"], args["B"], args["Q"], args["R"])
    assert issubclass(ShapeError, ValueError)
