"""Participants who are not LQ players: the tracker's law, its sign with the automation in the
loop, the dead band, ramps of the schedule, and McRuer's crossover model fitted to the plant.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hitl_app.config import HumanConfig, apply_overrides, load_preset, with_participant_model
from hitl_app.errors import ConfigError
from hitl_app.sim import metrics
from hitl_app.sim.controller import SharedController
from hitl_app.sim.crossover import fit_crossover, loop_margins
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.plant import VehicleManipulator
from hitl_app.sim.run import incurred_global_cost, run_headless, summarize


def _paper(model: str, *overrides: str):
    return apply_overrides(with_participant_model(load_preset("paper"), model), list(overrides))


def _free_response(cfg, x0, seconds: float, *, human: bool = True) -> np.ndarray:
    """d_m of the loop (participant and the automation's offline design) from x0, no track."""
    g = cfg.game.matrices()
    hum = SimulatedHuman(cfg.human, g["A"], g["B"][0], g["B"][1], dt=cfg.dt, seed=0)
    K_a = SharedController(cfg).initial.K_a
    plant = VehicleManipulator.from_config(cfg)
    x = plant.reset(x0=x0)
    out = []
    for k in range(int(round(seconds / cfg.dt))):
        hum.respond_to(k * cfg.dt, np.ones(3))
        u_h = hum.act(x) if human else 0.0
        out.append(x[0])
        x = plant.step(u_h, -float(K_a[0] @ x), np.zeros(2))
    return np.array(out)


@pytest.mark.parametrize("model", ["tracker", "crossover"])
def test_a_tracker_corrects_the_tip_towards_the_target_with_the_automation_in_the_loop(model):
    cfg = _paper(model, "human.noise_std=0")
    alone = _free_response(cfg, [0.5, 0.0, 0.0], 30.0, human=False)
    with_h = _free_response(cfg, [0.5, 0.0, 0.0], 30.0)
    late = slice(int(round(1.0 / cfg.dt)), None)
    rms = float(np.sqrt(np.mean(alone[late] ** 2)))
    # the automation alone takes d_m to 0.1 m at once, then lets it drift back (0.23 m at
    # 10 s: its slow pair, -0.05 1/s): RMS 0.16 m over 1-30 s
    assert rms > 0.12
    # the tracker corrects it (RMS 0.02 m for k = 2, 0.01 m for the crossover operator) ...
    assert float(np.sqrt(np.mean(with_h[late] ** 2))) < 0.25 * rms
    # ... and the loop is stable: the deviation decays to nothing
    assert np.max(np.abs(with_h[-int(5 / cfg.dt) :])) < 2e-3


def test_the_tracker_law_is_a_delayed_gain_through_its_lead_lag():
    """A step of d_m seen 0.2 s late: the first input is -g (dt + T_L) / (dt + T_I), and the
    input tends to -g (backward differences, unit gain at rest)."""
    dt = 0.04
    h = HumanConfig(
        law="tracker",
        tracker_gain=3.0,
        tracker_lead_s=0.1,
        tracker_lag_s=0.5,
        reaction_delay_s=0.2,
        noise_std=0.0,
        schedule=[],
    )
    A, B = np.zeros((3, 3)), np.zeros(3)
    hum = SimulatedHuman(h, A, B, B, dt=dt, seed=0)
    hum.respond_to(0.0, np.ones(3))
    np.testing.assert_array_equal(hum.K, [[3.0, 0.0, 0.0]])
    u = [hum.act(np.zeros(3)) for _ in range(3)]
    u += [hum.act(np.array([0.2, 5.0, 5.0])) for _ in range(400)]  # d_v, psi: not seen
    assert u[:8] == [0.0] * 8  # 3 ticks at rest, then 5 ticks of delay
    assert u[8] == pytest.approx(-3.0 * 0.2 * (dt + 0.1) / (dt + 0.5), rel=1e-12)
    assert u[-1] == pytest.approx(-0.6, rel=1e-9)
    # the pure gain: u = -g d_m exactly, 0.2 s late
    h0 = h.model_copy(update={"tracker_lead_s": 0.0, "tracker_lag_s": 0.0})
    hum = SimulatedHuman(h0, A, B, B, dt=dt, seed=0)
    hum.respond_to(0.0, np.ones(3))
    d = np.sin(np.arange(50) * 0.3)
    u = [hum.act(np.array([v, 0.0, 0.0])) for v in d]
    np.testing.assert_array_equal(u[5:], -3.0 * d[:-5])


def test_the_dead_band_gives_no_input_while_the_seen_deviation_is_inside_it():
    # typical with a dead band and no lag: u_h is exactly 0 at every tick where the d_m it
    # sees (0.2 s late) lies inside the band, remnant included
    cfg = _paper("typical", "human.dead_band_m=0.05", "human.lag_s=0", "scenario.duration_s=30")
    run = run_headless(cfg, "fixed")
    d = int(round(cfg.human.reaction_delay_s * cfg.rate_hz))
    seen = np.concatenate([np.full(d, run.x[0, 0]), run.x[:-d, 0]])
    inside = np.abs(seen) < 0.05
    assert 0.2 < inside.mean() < 0.95  # both sides are visited
    assert np.all(run.u_h[inside] == 0.0)
    assert np.all(run.u_h[~inside] != 0.0)
    # with the typical lag (0.1 s) the input relaxes to 0 at the lag's rate inside the band
    cfg = _paper("typical", "human.dead_band_m=0.05", "scenario.duration_s=30")
    run = run_headless(cfg, "fixed")
    seen = np.concatenate([np.full(d, run.x[0, 0]), run.x[:-d, 0]])
    inside = np.abs(seen) < 0.05
    a = np.exp(-cfg.dt / cfg.human.lag_s)
    k = np.flatnonzero(inside[1:]) + 1
    np.testing.assert_allclose(run.u_h[k], a * run.u_h[k - 1], rtol=0, atol=1e-15)


def test_a_ramp_is_a_linear_change_of_the_cost_or_the_gain():
    sched = '[{"t_s": 10.0, "Q_h": [0.5, 0.2, 0.2], "ramp_s": 8.0}]'
    cfg = _paper("typical", f"human.schedule={sched}", "scenario.duration_s=24")
    g = cfg.game.matrices()
    hum = SimulatedHuman(cfg.human, g["A"], g["B"][0], g["B"][1], dt=cfg.dt, seed=0)
    np.testing.assert_array_equal(hum.cost_at(9.99), [50.0, 0.2, 0.2])
    np.testing.assert_allclose(hum.cost_at(12.0), [50.0 - 0.25 * 49.5, 0.2, 0.2])
    np.testing.assert_allclose(hum.cost_at(16.0), [50.0 - 0.75 * 49.5, 0.2, 0.2])
    np.testing.assert_array_equal(hum.cost_at(18.0), [0.5, 0.2, 0.2])
    run = run_headless(cfg, "fixed")
    q = run.q_h_true[:, 0]
    t = run.t
    ramp = (t >= 10.0) & (t < 18.0)
    np.testing.assert_allclose(q[ramp], 50.0 - (t[ramp] - 10.0) / 8.0 * 49.5, rtol=1e-12)
    assert np.all(q[t < 10] == 50.0) and np.all(q[t >= 18] == 0.5)
    # the participant re-equilibrates along the way: its gain moves every tick of the ramp
    assert np.all(np.diff(run.K_h_true[ramp, 0]) < 0)
    # a tracker's gain, 2 -> 4 over 5 s
    sched = '[{"t_s": 5.0, "tracker_gain": 4.0, "ramp_s": 5.0}]'
    run = run_headless(_paper("tracker", f"human.schedule={sched}", "scenario.duration_s=12"))
    k = run.K_h_true[:, 0]
    t = run.t
    expect = np.interp(t, [5.0, 10.0], [2.0, 4.0])
    np.testing.assert_allclose(k, expect, rtol=1e-12)
    assert np.all(run.K_h_true[:, 1:] == 0.0)


def test_schedule_entries_are_checked():
    with pytest.raises(ConfigError, match="neither"):
        _paper("typical", 'human.schedule=[{"t_s": 5.0}]')
    with pytest.raises(ConfigError, match="not 'tracker'"):
        _paper("typical", 'human.schedule=[{"t_s": 5.0, "tracker_gain": 2.0}]')
    with pytest.raises(ConfigError, match="ramp"):
        _paper(
            "tracker",
            'human.schedule=[{"t_s": 5.0, "tracker_gain": 2.0, "ramp_s": 10},'
            ' {"t_s": 10.0, "tracker_gain": 3.0}]',
        )
    with pytest.raises(ConfigError, match="tracker_gain"):
        _paper("tracker", "human.tracker_gain=-1")


def test_the_crossover_model_is_mcruers_fitted_to_this_plant():
    """The preset's equalisation is the fit of hitl_app.sim.crossover (to 3 digits); with its
    delay and neuromuscular lag the loop crosses over at 2.43 rad/s with 42 degrees of phase
    margin (McRuer & Jex 1967: 2-5 rad/s, some 20-60 degrees)."""
    cfg = _paper("crossover")
    K_a = SharedController(cfg).initial.K_a
    fit = fit_crossover(cfg, K_a, omega_c=2.5)
    h = cfg.human
    assert h.law == "tracker"
    assert h.tracker_gain == pytest.approx(fit.gain, rel=2e-3)
    assert h.tracker_lead_s == pytest.approx(fit.lead_s, rel=2e-2)
    assert h.tracker_lag_s == pytest.approx(fit.lag_s, rel=2e-3)
    w_c, pm = loop_margins(cfg, K_a)
    assert w_c == pytest.approx(2.43, abs=0.01)
    assert pm == pytest.approx(42.2, abs=0.5)
    # the plain tracker (k = 2) crosses over far lower: 0.41 rad/s, 56 degrees
    w_c, pm = loop_margins(_paper("tracker"), K_a)
    assert w_c == pytest.approx(0.41, abs=0.01)
    assert pm == pytest.approx(56.4, abs=0.5)


def test_the_new_participant_models_run_from_the_cli(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hitl_app",
            "simulate",
            "--participant-model",
            "crossover",
            "--modes",
            "fixed",
            "--set",
            "scenario.duration_s=6",
            "--set",
            'human.schedule=[{"t_s": 3.0, "tracker_gain": 10.0, "ramp_s": 2.0}]',
            "--no-figures",
            "--out",
            str(out),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    fixed = s["modes"]["fixed"]
    assert fixed["final_K_h"] == [10.0, 0.0, 0.0]
    assert {"J_g_after", "max_abs_d_v", "off_road_s"} <= set(fixed)
    assert fixed["J_g_after"] < fixed["J_g"] and fixed["off_road_s"] == 0.0


# --------------------------------------------------------------------------- the oracle
_SHORT = ("scenario.duration_s=40", 'human.schedule=[{"t_s": 20.0, "Q_h": [0.5, 0.2, 0.2]}]')


def test_the_oracle_for_a_tracker_is_the_best_fixed_design_for_its_law_and_beats_fixed():
    cfg = _paper("tracker", *_SHORT)
    fixed = summarize(run_headless(cfg, "fixed"))
    run = run_headless(cfg, "oracle")
    oracle = summarize(run)
    # measured: 15.42 against 23.70 (-35 %) over the 20 s after the change
    assert oracle["J_g_after"] <= 0.75 * fixed["J_g_after"]
    (a,) = run.adaptations
    assert a.accepted and a.code == "accepted" and a.reason.startswith("oracle: best fixed")
    assert a.t == pytest.approx(20.0 - cfg.dt) and a.tick_applied == 500  # in force at 20 s
    # the search simulated this very stretch: its figure is what the run incurs
    ctl = SharedController(apply_overrides(cfg, ["controller.mode=oracle"]), true_cost=abs)
    (entry,) = ctl.oracle_plan
    assert entry.variable == "K_a"
    assert entry.J_g == pytest.approx(oracle["J_g_after"], rel=1e-9)
    assert entry.J_g_offline == pytest.approx(fixed["J_g_after"], rel=1e-9)
    np.testing.assert_array_equal(run.K_a[-1], entry.design.K_a[0])


def test_the_oracle_for_a_dead_band_is_never_rejected_by_the_estimates_guard():
    cfg = _paper("typical", "human.dead_band_m=0.05", *_SHORT)
    fixed = summarize(run_headless(cfg, "fixed"))
    run = run_headless(cfg, "oracle")
    s = summarize(run)
    assert s["adaptations_accepted"] == 1 and s["adaptations_rejected"] == 0
    assert s["J_g_after"] < fixed["J_g_after"]


def test_the_oracle_for_an_lq_player_with_steps_is_the_papers():
    for model in ("ideal", "typical"):
        cfg = apply_overrides(_paper(model, *_SHORT), ["controller.mode=oracle"])
        ctl = SharedController(cfg, true_cost=lambda t: np.ones(3))
        assert ctl.oracle_plan == []
    for model, extra in (
        ("keyboard", ()),
        ("tracker", ()),
        ("typical", ("human.dead_band_m=0.01",)),
    ):
        cfg = apply_overrides(_paper(model, *_SHORT, *extra), ["controller.mode=oracle"])
        assert len(SharedController(cfg, true_cost=abs).oracle_plan) == 1


def test_summary_has_J_g_after_the_change_and_the_vehicles_excursion():
    cfg = _paper("typical", *_SHORT)
    run = run_headless(cfg, "fixed")
    s = summarize(run)
    assert s["J_g_after"] == incurred_global_cost(run, since=20.0)
    assert 0 < s["J_g_after"] < s["J_g"]
    assert s["max_abs_d_v"] == float(np.max(np.abs(run.x[:, 1])))
    assert s["off_road_s"] == 0.0  # (max |d_v| 0.4 m on a 3.5 m road)
    # a vehicle 2 m off the centre of a 3.5 m road for 10 ticks: 0.4 s off the road
    d_v = np.concatenate([np.zeros(20), np.full(10, -2.0), np.zeros(5)])
    assert metrics.off_road_s(d_v, 3.5, 0.04) == pytest.approx(0.4)
    assert metrics.max_abs(d_v) == 2.0
