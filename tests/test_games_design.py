"""Identification, design and RLS against the paper's numbers and their own definitions."""

import numpy as np
import pytest

from hitl_app.errors import ShapeError
from hitl_app.games import (
    AutomationDesigner,
    CostIdentifier,
    RecursiveLeastSquares,
    design_automation,
    global_cost,
    identify_cost,
    rls_update,
    solve_nash,
)

A = np.array([[-0.1, 0, 0], [0, 0, 0.9], [0, 0, 0]])
B_h = np.array([[0.85], [0], [0]])
B_a = np.array([[1.95], [0], [1.25]])
B = [B_h, B_a]
Q_h = np.diag([50, 0.2, 0.2])
Q_h_ch = np.diag([0.5, 0.2, 0.2])
Q_g = np.diag([35.0, 1.0, 3.0])
R_g = [np.eye(1), np.eye(1)]
x0 = np.array([0.5, 1.0, 0.1])
X0 = np.outer(x0, x0)


@pytest.fixture(scope="module")
def paper_design():
    return design_automation(A, B, Q_h, np.eye(1), Q_g, R_g, X0=X0)


def test_offline_design_gives_the_published_gains(paper_design):
    d = paper_design
    assert d.converged
    np.testing.assert_allclose(d.K_h.ravel(), [3.16, -0.69, -1.88], atol=0.005)
    np.testing.assert_allclose(d.K_a.ravel(), [4.39, 0.69, 1.62], atol=0.005)
    np.testing.assert_allclose(d.q_a, [35.49, 1.044, 3.589], rtol=2e-3)
    # the changed human against that same automation (both re-equilibrate)
    sol = solve_nash(A, B, [Q_h_ch, d.Q_a], [np.eye(1), np.eye(1)])
    np.testing.assert_allclose(sol.K[0].ravel(), [0.72, -0.38, -1.14], atol=0.005)


def test_design_is_a_minimum_of_the_global_cost(paper_design):
    d = paper_design
    J = global_cost(A, B, [d.K_h, d.K_a], Q_g, R_g, X0=X0)
    assert J == pytest.approx(d.J_g, rel=1e-10)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = d.q_a * np.exp(0.05 * rng.normal(size=3))
        sol = solve_nash(A, B, [Q_h, np.diag(q)], [np.eye(1), np.eye(1)])
        assert global_cost(A, B, sol.K, Q_g, R_g, X0=X0) >= d.J_g * (1 - 1e-12)


def test_trace_design_and_redesign_after_the_change():
    d = design_automation(A, B, Q_h, np.eye(1), Q_g, R_g)  # X0 = I: expected cost
    np.testing.assert_allclose(d.q_a, [33.91, 1.008, 3.208], rtol=2e-3)
    d2 = design_automation(A, B, Q_h_ch, np.eye(1), Q_g, R_g, warm_start=d)
    assert d2.converged
    np.testing.assert_allclose(d2.q_a, [43.17, 0.349, 3.40], rtol=3e-3)
    np.testing.assert_allclose(d2.K_a.ravel(), [6.05, 0.30, 0.92], atol=0.01)
    assert d2.q_a[0] > d.q_a[0]  # more support for the less attentive human


def test_warm_start_matches_cold_and_is_cheaper(paper_design):
    cold = design_automation(A, B, Q_h * 1.02, np.eye(1), Q_g, R_g, X0=X0)
    warm = design_automation(A, B, Q_h * 1.02, np.eye(1), Q_g, R_g, X0=X0, warm_start=paper_design)
    assert warm.converged and cold.converged
    np.testing.assert_allclose(warm.K_a, cold.K_a, atol=1e-4)
    assert warm.evaluations < cold.evaluations


def test_a_designer_checked_once_designs_as_the_function_for_each_human_cost(paper_design):
    # one designer, two human costs in turn and back: nothing of one design leaks into the
    # next (the game's arrays are reused, the human's weight set on each call)
    designer = AutomationDesigner(A, B, np.eye(1), Q_g, R_g, X0=X0)
    first = designer(Q_h)
    changed = designer(Q_h_ch, warm_start=first)
    again = designer(Q_h)
    for d in (first, again):
        np.testing.assert_array_equal(d.q_a, paper_design.q_a)
        np.testing.assert_array_equal(d.K_a, paper_design.K_a)
    direct = design_automation(A, B, Q_h_ch, np.eye(1), Q_g, R_g, X0=X0, warm_start=first)
    np.testing.assert_array_equal(changed.q_a, direct.q_a)
    assert changed.evaluations == direct.evaluations
    with pytest.raises(ShapeError, match="Q_h must be 3x3"):
        designer(np.eye(2))


def test_an_identifier_checked_once_identifies_as_the_function(paper_design):
    identify = CostIdentifier(A, B, 0)
    K = [paper_design.K_h, paper_design.K_a]
    e, direct = identify(K), identify_cost(A, B, K, 0)
    np.testing.assert_array_equal(e.q, direct.q)
    np.testing.assert_allclose(e.q, np.diag(Q_h), rtol=1e-4)
    assert e.identifiability == direct.identifiability
    assert not identify([K[0] * np.nan, K[1]]).found
    with pytest.raises(ShapeError, match="K must have 2 entries"):
        identify(K[:1])


def test_global_cost_is_infinite_for_an_unstable_loop():
    assert global_cost(A, B, [np.zeros((1, 3)), np.zeros((1, 3))], Q_g, R_g) == np.inf


def test_identify_cost_recovers_human_and_automation(paper_design):
    d = paper_design
    K = [d.K_h, d.K_a]
    est_h = identify_cost(A, B, K, 0)
    assert est_h.found and est_h.status == "solved"
    np.testing.assert_allclose(est_h.q, [50, 0.2, 0.2], rtol=1e-6)
    assert est_h.residual < 1e-8
    est_a = identify_cost(A, B, K, 1)
    np.testing.assert_allclose(est_a.q, d.q_a, rtol=1e-6)
    np.testing.assert_allclose(est_a.R, np.eye(1))


def test_identification_degrades_gracefully_with_noise(paper_design):
    """Relative error grows with the noise, roughly as noise / identifiability, never fails."""
    d = paper_design
    rng = np.random.default_rng(5)
    errors = {}
    for noise in (0.001, 0.01):
        errs = []
        for _ in range(60):
            K_h = d.K_h * (1 + noise * rng.normal(size=(1, 3)))
            est = identify_cost(A, B, [K_h, d.K_a], 0)
            assert est.found
            errs.append(np.abs(est.q - [50, 0.2, 0.2]) / [50, 0.2, 0.2])
        errors[noise] = np.median(errs, axis=0)
    assert np.all(errors[0.01] > errors[0.001])
    assert errors[0.01][0] < 0.05  # q1 is well determined
    exact = identify_cost(A, B, [d.K_h, d.K_a], 0)
    # q3 is the least determined weight: its error is of order noise / identifiability
    assert errors[0.01][2] < 3 * 0.01 / exact.identifiability
    # a human with balanced weights is far better identifiable
    sol = solve_nash(A, B, [np.diag([50, 50, 50]), d.Q_a], [np.eye(1), np.eye(1)])
    assert identify_cost(A, B, sol.K, 0).identifiability > 10 * exact.identifiability


def test_identification_failure_is_a_result_not_an_exception():
    bad = [np.array([[-10.0, 0, 0]]), np.zeros((1, 3))]
    est = identify_cost(A, B, bad, 0)
    assert not est.found and "unstable" in est.status and np.isnan(est.Q).all()
    est = identify_cost(A, B, [np.array([[np.nan, 0, 0]]), np.zeros((1, 3))], 0)
    assert not est.found and "non-finite" in est.status
    with pytest.raises(ShapeError, match="player must be"):
        identify_cost(A, B, bad, 2)


def test_rls_converges_and_tracks_a_step():
    rng = np.random.default_rng(1)
    K1 = np.array([[3.16, -0.69, -1.88]])
    K2 = np.array([[0.72, -0.38, -1.14]])
    est = RecursiveLeastSquares(3, 1, forgetting=0.985)
    for k in range(1500):
        K = K1 if k < 750 else K2
        x = rng.normal(size=3)
        est.update(x, -K @ x + 0.01 * rng.normal(size=1))
        if k == 749:
            assert np.abs(est.K - K1).max() < 0.02
    assert np.abs(est.K - K2).max() < 0.02
    assert est.P.shape == (3, 3) and np.array_equal(est.P, est.P.T)
    assert est.trace > 0 and est.condition >= 1


def test_rls_pure_function_and_class_agree():
    rng = np.random.default_rng(2)
    est = RecursiveLeastSquares(3, 2, forgetting=0.97, initial_covariance=10.0)
    K, P = np.zeros((2, 3)), 10.0 * np.eye(3)
    for _ in range(200):
        x, u = rng.normal(size=3), rng.normal(size=2)
        est.update(x, u)
        K, P, _ = rls_update(K, P, x, u, forgetting=0.97, max_trace=1e4, min_excitation=1e-12)
    assert np.array_equal(est.K, K) and np.array_equal(est.P, P)


def test_rls_does_not_wind_up_without_excitation():
    est = RecursiveLeastSquares(3, 1, forgetting=0.985, max_trace=1e4)
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.normal(size=3)
        est.update(x, -np.array([1.0, 2.0, 3.0]) @ x)
    K_before = est.K.copy()
    for _ in range(10_000):
        est.update(np.zeros(3), np.zeros(1))
    assert np.array_equal(est.K, K_before) and est.skipped == 10_000
    # a regressor exciting one direction only: the covariance of the others is capped
    for _ in range(10_000):
        est.update(np.array([1e-3, 0, 0]), np.zeros(1))
    assert np.isfinite(est.P).all() and est.trace <= 1e4 * (1 + 1e-12)
    assert np.isfinite(est.K).all() and np.abs(est.K).max() < 10


def test_rls_rejects_nonfinite_samples_without_corruption():
    est = RecursiveLeastSquares(3, 1)
    assert not est.update(np.array([np.nan, 0, 0]), [0.0])
    assert not est.update(np.ones(3), [np.inf])
    assert np.isfinite(est.K).all()
    with pytest.raises(ShapeError, match="x must have 3"):
        est.update(np.ones(2), [0.0])


def test_the_direct_osqp_call_matches_osqps_public_api():
    from hitl_app.games.inverse import solve_nonnegative_qp

    rng = np.random.default_rng(4)
    for _ in range(20):
        G = rng.normal(size=(5, 3))
        H, f = G.T @ G, rng.normal(size=3)
        x1, s1 = solve_nonnegative_qp(H, f, direct=True)
        x2, s2 = solve_nonnegative_qp(H, f, direct=False)
        assert s1 == s2 == "solved"
        np.testing.assert_allclose(x1, x2, atol=1e-9)
        assert np.all(x1 >= -1e-9)
        # KKT: the gradient is >= 0 and complementary to x
        g = H @ np.maximum(x1, 0) + f
        assert np.all(g >= -1e-6) and np.all(np.abs(g * np.maximum(x1, 0)) < 1e-6)


def test_the_bfgs_update_meets_the_secant_equation_and_skips_bad_curvature():
    from hitl_app.games.design import _bfgs_update

    rng = np.random.default_rng(3)
    H = np.eye(3) * 0.7
    s, y = rng.normal(size=3), rng.normal(size=3)
    if s @ y <= 0:
        y = -y
    H_new = _bfgs_update(H, s, y)
    np.testing.assert_allclose(H_new @ y, s, rtol=1e-12, atol=1e-12)  # H+ y = s
    np.testing.assert_allclose(H_new, H_new.T, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(H_new) > 0)
    assert _bfgs_update(H, s, -y) is H  # s'y < 0: no update


def test_the_descent_direction_descends_and_is_clipped_per_weight():
    from hitl_app.games.design import _STEP_MAX, _descent_direction

    grad = np.array([4.0, -1.0, 0.5])
    p, H = _descent_direction(np.eye(3) * 10.0, grad)
    assert grad @ p < 0 and np.max(np.abs(p)) == pytest.approx(_STEP_MAX)
    np.testing.assert_allclose(p, -grad * _STEP_MAX / 4.0)
    # an ascent curvature is reset to a scaled identity
    p, H = _descent_direction(-np.eye(3), grad)
    np.testing.assert_allclose(H, np.eye(3) / np.linalg.norm(grad))
    assert grad @ p < 0
