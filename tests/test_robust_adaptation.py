"""The adaptation with participants that are not ideal LQ players (issue 10).

Headless runs of the paper's 120 s study; every figure is the RMSE of d_m after the
participant's change of cost. The grid and its table: ``hitl-app bench --only robust``.
"""

from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from hitl_app.bench.robust import PAPER_GUARD
from hitl_app.config import apply_overrides, load_preset, with_participant_model
from hitl_app.log.paths import SessionIds
from hitl_app.sim.controller import ADAPTATION_CODES, SharedController
from hitl_app.sim.robustness import CELLS, cell_config, run_cell
from hitl_app.sim.run import incurred_global_cost, run_headless, summarize

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies

PINNED = (
    "ideal",
    "delay 0.3 s",
    "end stop 1.0",
    "coloured remnant",
    "typical",
    "keyboard",
    "Q_g x 0.3",
)


@pytest.fixture(scope="module")
def grid():
    cells = [c for c in CELLS if c.name in PINNED]
    with ProcessPoolExecutor(2) as ex:
        return {r.cell: r for r in ex.map(run_cell, cells, [0] * len(cells))}


@pytest.mark.parametrize("name", PINNED)
def test_adaptation_does_no_harm(grid, name):
    r = grid[name]
    assert r.ratio <= 1.02, r
    assert r.J_g_ratio <= 1.02, r
    assert set(r.reasons) <= set(ADAPTATION_CODES)


@pytest.mark.parametrize("name", ["delay 0.3 s", "end stop 1.0"])
def test_adaptation_helps_an_lq_player_with_a_persons_limits(grid, name):
    # measured (seed 0): 87 %, 87 % of the oracle's improvement over fixed
    assert grid[name].share >= 0.5, grid[name]


def test_the_ideal_participant_keeps_nine_tenths_of_the_oracles_improvement(grid):
    # measured (seed 0): 91 % in RMSE, 103 % in J_g; 86 % in RMSE without the tracking
    # error's test (next test)
    r = grid["ideal"]
    assert r.share >= 0.88 and r.J_g_share >= 0.95, r


def test_the_tracking_error_takes_a_design_that_costs_little_J_g(grid):
    """After the change the design's optimum for x0' P_g x0 is predicted 0.4 % worse in J_g
    on the track than the design in force, and better for the tracking error: the tracking
    error's test takes it (J_g's rise within tracking_tolerance at every vertex), J_g alone
    never would (the ideal participant, seed 0)."""
    cfg = cell_config(next(c for c in CELLS if c.name == "ideal"), 0)
    run = run_headless(cfg, "adaptive")
    tol = cfg.controller.tracking_tolerance
    by_error = [a for a in run.adaptations if a.accepted and "tracking error falls" in a.reason]
    assert any(a.t > 60.0 for a in by_error), [a.t for a in by_error]
    for a in by_error:
        assert a.J_g_gain <= a.J_g_spread  # J_g alone: no improvement
        assert a.J_g_rise <= tol * a.J_g_before
        assert a.J_g_above_offline <= tol
        assert a.error_gain > a.error_spread >= 0.0
        assert a.error_gain >= cfg.controller.tracking_min_fall * a.error_before
    alone = run_headless(apply_overrides(cfg, ["controller.tracking_tolerance=null"]), "adaptive")
    assert not any("tracking error" in a.reason for a in alone.adaptations)
    after = run.t >= 60.0
    rmse = [float(np.sqrt(np.mean(r.x[after, 0] ** 2))) for r in (run, alone)]
    assert rmse[0] < 0.99 * rmse[1], rmse  # measured: 0.0335 m against 0.0342 m


def test_the_offline_bound_measures_against_what_the_fixed_mode_would_incur():
    """The design in force being the offline one, the bound's J_g is the loop in force's:
    the two predictions (the equilibrium against the offline design, and against the
    design in force) agree."""
    cfg = with_participant_model(load_preset("paper"), "ideal")
    c = SharedController(cfg)
    job = c.job(0, 0.0)  # nothing adapted yet: the design in force is the offline design
    q_h = np.asarray(cfg.human.Q_h, float)
    p = c.problem
    _, nash = p.predicted_equilibrium(q_h, job.warm.q_a, warm=job.warm.nash)
    J_before, _ = p.prediction.predicted(nash.K[0], job.K_a, job)
    assert abs(p.prediction.above_offline(job, q_h, J_before)) < 1e-9
    assert p.prediction.above_offline(job, q_h, 1.01 * J_before) == pytest.approx(0.01, abs=1e-9)


def test_coloured_remnant_is_helped_less(grid):
    # half the oracle's improvement, now at seed 0 too (measured 63 % in RMSE, J_g 1.8 %
    # below fixed; 40 % and 0.7 % above before the estimate restarted at a change): the
    # remnant's bias still leaves the identification inconsistent for 28 of 119 adaptations
    r = grid["coloured remnant"]
    assert r.share >= 0.5 and r.J_g_ratio <= 1.0, r


def test_the_guard_keeps_the_gain_where_the_objective_says_redesign_harms(grid):
    """Q_g x 0.3: the oracle's re-design lowers x0' P_g x0 and raises the cost on the track
    (J_g incurred +1 %): the guard's track measure sees it and keeps (nearly) the gain in
    force; the x0 measure adapted and ended 2.2 % above fixed."""
    r = grid["Q_g x 0.3"]
    assert r.J_g["oracle"] > 1.005 * r.J_g["fixed"], r
    assert r.J_g_ratio <= 1.005 and r.ratio <= 1.02, r


def test_the_typical_person_is_helped(grid):
    r = grid["typical"]
    # measured (seed 0): 2 changes accepted, 78 % of the oracle's improvement
    assert r.accepted >= 1 and r.share >= 0.65, r


def test_on_off_keys_are_not_explained_and_left_to_the_offline_design(grid):
    r = grid["keyboard"]
    # the relay is no linear law: the fit stays below min_fit and nothing is ever changed,
    # so the adaptive session is the fixed one, tick for tick
    assert r.accepted == 0
    assert r.reasons.get("poor_fit", 0) >= 0.9 * r.rejected
    assert r.rmse["adaptive"] == r.rmse["fixed"]


def test_the_paper_estimator_fails_a_delayed_participant():
    """The defect the guard answers: without the delay model the adaptation is 3x worse."""
    cfg = apply_overrides(
        load_preset("paper"), ["human.reaction_delay_s=0.2", "seed=5", *PAPER_GUARD]
    )
    fixed = summarize(run_headless(cfg, "fixed"))["rmse_after"]
    adaptive = summarize(run_headless(cfg, "adaptive"))["rmse_after"]
    assert adaptive > 1.5 * fixed  # measured: 3.1x


def test_participant_models_are_data_with_their_settings():
    typical = with_participant_model(load_preset("paper"), "typical").human
    assert (typical.reaction_delay_s, typical.lag_s, typical.u_max) == (0.2, 0.1, 1.0)
    assert typical.noise_corr_s > 0 and typical.model == "typical"
    # the cost and its schedule stay the scenario's
    assert typical.Q_h == load_preset("paper").human.Q_h
    assert typical.schedule == load_preset("paper").human.schedule
    assert with_participant_model(load_preset("paper"), "keyboard").human.device == "keyboard"


def test_a_live_keyboard_session_gives_the_headless_verdict(tmp_path):
    """The typical person on the arrow keys, through the live keyboard input (the hub's ramp,
    sign and end-stop flag), in a real-time session on a fake clock: as headless, the guard
    never changes the gain (the keys' relay-law route, every 10 s, finds no safe step); the
    adaptations due while that route computes (about a second) are skipped, and the log
    says so; the log replays exactly."""
    import asyncio

    from hitl_app.log.reader import read_session
    from hitl_app.session.loop import FakeClock
    from hitl_app.session.replay import replay_session
    from hitl_app.session.runtime import LiveSession

    cfg = apply_overrides(
        with_participant_model(load_preset("paper"), "keyboard"),
        ['input.device="keyboard"', 'human.schedule=[{"t_s": 20.0, "Q_h": [0.5, 0.2, 0.2]}]'],
    )
    session = LiveSession(
        cfg, source="sim", sessions_dir=tmp_path, ids=SessionIds("t", "K01", 1),
        duration_s=40.0, clock=FakeClock(),
    )  # fmt: skip
    result = asyncio.run(session.run())
    assert result.reason == "completed" and result.ticks == 1000
    assert result.adaptations_accepted == 0
    data = read_session(result.path)
    skipped = sum("adaptation skipped" in m["message"] for m in data.messages["/events"])
    assert result.adaptations_rejected + skipped == 39 and result.adaptations_rejected >= 20
    inp = data.arrays("/input/raw")
    assert set(data.messages["/input/raw"][0]) >= {"device", "u_h"}
    assert {m["device"] for m in data.messages["/input/raw"]} == {"keyboard"}
    u = inp["u_h"]
    # the keyboard ramps: no step larger than the faster rate allows, and it reaches full scale
    assert np.max(np.abs(np.diff(u))) <= cfg.input.keyboard_fall_per_s * cfg.dt + 1e-12
    assert np.max(np.abs(u)) == pytest.approx(cfg.input.keyboard_step)
    codes = {m["code"] for m in data.messages["/design"]}
    assert codes <= {"poor_fit", "no_improvement", "inconsistent_gain", "unstable"}
    keys = [m for m in data.messages["/design"] if m.get("route") == "model"]
    assert keys and all("relay law for the keys" in m["reason"] for m in keys)
    assert sum(m.get("end_stop", False) for m in data.messages["/control"]) > 10
    assert replay_session(result.path).max_abs_diff == 0.0


BROKE = [("typical", 9800, 1.021), ("Q_g x 0.3", 9806, 1.025), ("heavy remnant", 9902, 1.070)]


def _J_g_after(name: str, seed: int, mode: str) -> float:
    cfg = cell_config(next(c for c in CELLS if c.name == name), seed)
    return incurred_global_cost(run_headless(cfg, mode), since=60.0)


@pytest.fixture(scope="module")
def broke():
    """J_g after the change, fixed and adaptive, at each seed of BROKE (2 processes)."""
    work = [(name, seed, mode) for name, seed, _ in BROKE for mode in ("fixed", "adaptive")]
    with ProcessPoolExecutor(2) as ex:
        return dict(zip(work, ex.map(_J_g_after, *zip(*work, strict=True)), strict=True))


@pytest.mark.parametrize(("name", "seed", "before"), BROKE)
def test_the_seeds_that_broke_no_harm_keep_it(broke, name, seed, before):
    """Fresh seeds where J_g after the change ended above 1.02 x fixed (``before``): a cost
    design of 57 s for the participant before the change left in force (undone at the
    restart now: 0.967), a design 1.4 s after the restart for a cost identified from the
    mixed estimate (change_hold_s: 1.000), designs against a law that steered the tip away
    from its target (implausible_law: 0.992)."""
    fixed, adaptive = broke[(name, seed, "fixed")], broke[(name, seed, "adaptive")]
    assert adaptive <= 1.005 * fixed, (adaptive / fixed, before)
