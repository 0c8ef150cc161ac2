"""The vehicle-manipulator plant: exact ZOH, gymnasium contract, world mapping."""

from __future__ import annotations

import timeit

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import cont2discrete

from hitl_app.config import GameConfig, load_preset
from hitl_app.errors import ConfigError, PlantError, ShapeError
from hitl_app.sim.plant import (
    E_MATRIX,
    VehicleManipulator,
    continuous_matrices,
    discretize_zoh,
    step_state,
    world_pose,
)
from hitl_app.sim.track import build_track

DT = 1.0 / 25.0


def test_continuous_matrices_are_the_papers():
    m = continuous_matrices(GameConfig())
    np.testing.assert_array_equal(m.A, [[-0.1, 0, 0], [0, 0, 0.9], [0, 0, 0]])
    np.testing.assert_array_equal(m.B_h, [0.85, 0, 0])
    np.testing.assert_array_equal(m.B_a, [1.95, 0, 1.25])
    np.testing.assert_array_equal(m.E, [[-1, 0], [0, 0], [0, -1]])
    np.testing.assert_array_equal(m.E, E_MATRIX)
    assert not E_MATRIX.flags.writeable
    assert m.speed == 0.9


def test_non_three_state_game_is_rejected():
    game = GameConfig(A=[[0.0, 1.0], [0.0, 0.0]], B_h=[0, 1], B_a=[1, 0], Q_g=[1, 1], x0=None)
    with pytest.raises(ShapeError, match="3 states"):
        continuous_matrices(game)


def test_zoh_matches_cont2discrete():
    m = continuous_matrices(GameConfig())
    d = discretize_zoh(m, DT)
    B = np.column_stack([m.B_h, m.B_a, m.E])
    Ad, Bd, *_ = cont2discrete((m.A, B, np.eye(3), np.zeros((3, 4))), DT, method="zoh")
    np.testing.assert_allclose(d.Ad, Ad, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.Bd_h, Bd[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.Bd_a, Bd[:, 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.Ed, Bd[:, 2:], rtol=0, atol=1e-12)
    # closed form of the decoupled rows: d_m leaks, psi integrates
    a = np.exp(-0.1 * DT)
    assert d.Ad[0, 0] == pytest.approx(a, abs=1e-15)
    assert d.Ed[0, 0] == pytest.approx(-(1 - a) / 0.1, abs=1e-15)
    assert d.Ed[2, 1] == pytest.approx(-DT, abs=1e-15)
    assert d.Ad[1, 2] == pytest.approx(0.9 * DT, abs=1e-15)
    assert d.Bd[1].shape == (3, 1)


def test_free_response_matches_continuous_solution_at_one_second():
    plant = VehicleManipulator(dt=DT)
    x0 = np.array([0.5, 1.0, 0.1])
    x = plant.reset(x0=x0)
    for _ in range(25):
        x = plant.step(0.0, 0.0, np.zeros(2))
    np.testing.assert_allclose(x, expm(plant.continuous.A * 1.0) @ x0, rtol=0, atol=1e-12)
    assert plant.t == pytest.approx(1.0)


def test_held_inputs_match_continuous_solution():
    """Constant inputs and disturbance: the discrete state equals the continuous solution."""
    plant = VehicleManipulator(dt=DT)
    m = plant.continuous
    u_h, u_a, w = 0.3, -0.2, np.array([0.05, 0.02])
    x = plant.reset(x0=[0.1, -0.2, 0.05])
    for _ in range(50):
        x = plant.step(u_h, u_a, w)
    M = np.zeros((7, 7))
    M[:3, :3] = m.A
    M[:3, 3:] = np.column_stack([m.B_h, m.B_a, m.E])
    z = expm(M * 2.0) @ np.r_[0.1, -0.2, 0.05, u_h, u_a, w]
    np.testing.assert_allclose(x, z[:3], rtol=0, atol=1e-12)


def test_step_before_reset_raises():
    plant = VehicleManipulator()
    with pytest.raises(PlantError, match="before reset"):
        plant.step(0.0, 0.0, np.zeros(2))
    with pytest.raises(PlantError):
        _ = plant.state


def test_reset_and_step_contract():
    plant = VehicleManipulator(x_init=[0.1, 0.2, 0.3])
    x = plant.reset(seed=3)
    np.testing.assert_array_equal(x, [0.1, 0.2, 0.3])
    x[0] = 99.0  # the returned array is a copy
    np.testing.assert_array_equal(plant.state, [0.1, 0.2, 0.3])
    x1 = plant.step(np.array([0.2]), 0.1, np.array([0.01, 0.0]))  # size-1 inputs are fine
    x2 = plant.step(0.2, 0.1, np.array([0.01, 0.0]))
    assert x1 is not x2 and plant.k == 2
    np.testing.assert_array_equal(plant.state, x2)
    with pytest.raises(ShapeError):
        plant.reset(x0=[1.0, 2.0])
    with pytest.raises(PlantError, match="non-finite"):
        plant.step(float("nan"), 0.0, np.zeros(2))
    np.testing.assert_array_equal(plant.state, x2)  # left unchanged


def test_stateful_wrapper_equals_pure_step():
    plant = VehicleManipulator()
    rng = np.random.default_rng(0)
    x = plant.reset(x0=rng.standard_normal(3))
    xp = x.copy()
    for _ in range(100):
        u_h, u_a, w = rng.standard_normal(), rng.standard_normal(), rng.standard_normal(2)
        x = plant.step(u_h, u_a, w)
        xp = step_state(plant.discrete, xp, u_h, u_a, w)
        np.testing.assert_allclose(x, xp, rtol=0, atol=1e-13)


def test_from_config_checks_speed():
    cfg = load_preset("paper")
    plant = VehicleManipulator.from_config(cfg)
    assert plant.dt == pytest.approx(1 / 25)
    bad = cfg.model_copy(update={"scenario": cfg.scenario.model_copy(update={"speed_mps": 1.2})})
    with pytest.raises(ConfigError, match="speed_mps"):
        VehicleManipulator.from_config(bad)


def test_step_is_cheap():
    plant = VehicleManipulator()
    plant.reset()
    w = np.zeros(2)
    n = 20000
    per = min(timeit.repeat(lambda: plant.step(0.1, 0.2, w), number=n, repeat=3)) / n
    assert per < 50e-6  # target < 10 us; loose bound for slow CI machines


# --------------------------------------------------------------------------- world mapping
@pytest.fixture(scope="module")
def paper_track():
    cfg = load_preset("paper")
    return build_track(cfg.scenario, cfg.seed)


def test_zero_state_is_on_the_references(paper_track):
    tr = paper_track
    for s in np.linspace(0.0, tr.total_length, 37):
        p = world_pose(tr, float(s), np.zeros(3))
        np.testing.assert_allclose(p.vehicle, tr.centre(s), atol=1e-12)
        np.testing.assert_allclose(p.tip, p.reference, atol=1e-15)
        np.testing.assert_allclose(p.reference, tr.reference_point(s), atol=1e-12)
        assert p.vehicle_heading == pytest.approx(tr.tangent_angle(s), abs=1e-15)
    # the tip lies on the drawn reference polyline (exact at the polyline's vertices)
    smp = tr.sample(ds=0.5)
    pts = world_pose(tr, smp.s, np.zeros((smp.s.size, 3)))
    np.testing.assert_allclose(pts.tip, smp.reference, atol=1e-12)
    np.testing.assert_allclose(pts.vehicle, smp.centre, atol=1e-12)


def test_world_pose_offsets_are_the_state(paper_track):
    tr = paper_track
    x = np.array([0.2, -0.3, 0.05])
    for s in (0.0, 13.0, 40.5, 70.0):
        p = world_pose(tr, s, x)
        n = tr.normal(s)
        assert np.dot(p.tip - p.reference, n) == pytest.approx(0.2, abs=1e-12)
        assert np.dot(p.vehicle - p.centre, n) == pytest.approx(-0.3, abs=1e-12)
        assert np.linalg.norm(p.tip - p.centre - (tr.r_m(s) + 0.2) * n) < 1e-12
        assert p.vehicle_heading - p.road_heading == pytest.approx(0.05, abs=1e-12)
    # vectorised and scalar paths agree
    ss = np.array([0.0, 13.0, 40.5, 70.0])
    pv = world_pose(tr, ss, np.tile(x, (4, 1)))
    for i, s in enumerate(ss):
        p = world_pose(tr, float(s), x)
        np.testing.assert_allclose(pv.tip[i], p.tip, atol=1e-12)
        np.testing.assert_allclose(pv.vehicle[i], p.vehicle, atol=1e-12)


def test_open_loop_run_is_consistent_with_the_world(paper_track):
    """No inputs: the vehicle keeps its world heading (psi = -(theta - theta0)) and
    d_m + r_m changes only by the arm's leak; checked tick by tick over both laps."""
    tr = paper_track
    plant = VehicleManipulator(dt=DT)
    x = plant.reset()
    w = np.empty(2)
    n_tip = tr.r_m(0.0)
    a = np.exp(-0.1 * DT)
    for k in range(int(tr.duration / DT)):
        t0, t1 = k * DT, (k + 1) * DT
        tr.disturbance(t0, t1, w)
        d_m_prev = x[0]
        x = plant.step(0.0, 0.0, w)
        p = world_pose(tr, tr.speed * t1, x)
        assert p.vehicle_heading == pytest.approx(0.0, abs=1e-11)
        # n_tip = r_m + d_m moves by the leak only: d_m[k+1] = a d_m[k] + Ed[0, 0] w[0]
        # and r_m[k+1] = r_m[k] + dt w[0]
        n_tip += (a - 1.0) * d_m_prev + (DT - (1.0 - a) / 0.1) * w[0]
        assert tr.r_m(tr.speed * t1) + x[0] == pytest.approx(n_tip, abs=1e-9)
