"""The arrow keys as a relay law through the keyboard's ramp: the keys read back from u_h,
the law's fit, its loop simulated, and the keys' model route's guard (hitl_app.games.relay,
hitl_app.sim.key_route)."""

from __future__ import annotations

import numpy as np
import pytest

from hitl_app.config import apply_overrides, load_preset, with_participant_model
from hitl_app.games.relay import Ramp, RelayLoopCost, fit_relay_law, keys_from_input
from hitl_app.sim.controller import AdaptationJob, SharedController
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.plant import VehicleManipulator, continuous_matrices, discretize_zoh
from hitl_app.sim.track import build_track, tick_disturbances

DT = 0.04
RAMP = Ramp(1.0, 2.0, 4.0, DT)  # InputConfig's keyboard


def _keys(*more: str):
    cfg = with_participant_model(load_preset("paper"), "keyboard")
    return apply_overrides(cfg, ["controller.keys_realisations=4", *more])


def _session(cfg, ticks: int, seed: int = 0, K_a=None):
    """The keyboard participant in the loop with the offline design (or ``K_a``), tick by
    tick as the simulation runs it: (states, u_h, remnant, participant, controller)."""
    ctl = SharedController(cfg)
    K = ctl.initial.K_a if K_a is None else K_a
    g = cfg.game.matrices()
    h = SimulatedHuman(cfg.human, g["A"], g["B"][0], g["B"][1], dt=DT, seed=seed, keys=cfg.input)
    h.respond_to(0.0, ctl.initial.q_a)
    track = build_track(cfg.scenario, seed)
    plant = VehicleManipulator.from_config(cfg)
    x = plant.reset(x0=np.zeros(3))
    xs, uh, nz = np.zeros((ticks, 3)), np.zeros(ticks), np.zeros(ticks)
    w = np.zeros(2)
    for k in range(ticks):
        xs[k], uh[k] = x, h.act(x)
        nz[k] = h._noise
        track.disturbance(k * DT, (k + 1) * DT, out=w)
        x = plant.step(uh[k], -float(K[0] @ x), w)
    return xs, uh, nz, h, ctl


def test_the_keys_are_read_back_through_the_ramp():
    """Keys -> u through the ramp -> keys again: every tick's key is known or, where a
    release and a reversal give the same u (u above 0 and falling), an interval holding it."""
    rng = np.random.default_rng(0)
    keys = np.repeat(rng.integers(-1, 2, 40), rng.integers(1, 15, 40))
    u, prev = np.zeros(keys.size), np.zeros(1)
    for k, key in enumerate(keys):
        prev = RAMP.step(prev, np.array([float(key)]))
        u[k] = prev[0]
    lo, hi, ok = keys_from_input(u, RAMP)
    assert ok[1:].all() and not ok[0]
    assert np.all((lo[1:] <= keys[1:]) & (keys[1:] <= hi[1:]))
    known = lo == hi
    assert 0.6 < known[1:].mean() < 1.0  # (the ambiguous ticks: releasing or reversing)
    assert np.all(hi[~known] - lo[~known] == 1)
    # a slider's input is no keyboard's: almost no tick is reproduced by a key
    assert keys_from_input(np.sin(np.arange(200) * 0.05), RAMP)[2].mean() < 0.1


def test_the_relay_loop_is_the_simulated_keyboard_participant():
    """RelayLoopCost with the participant's own law (beta = -K_h / threshold), delay, lag
    and remnant gives J_g of the tick-by-tick simulation to 1e-9."""
    cfg = _keys("scenario.duration_s=20")
    xs, uh, nz, h, ctl = _session(cfg, 500)
    track = build_track(cfg.scenario, 0)
    w = tick_disturbances(track, 500, DT)
    d = discretize_zoh(continuous_matrices(cfg.game), DT)
    g = cfg.game.matrices()
    cost = RelayLoopCost(d.Ad, d.Bd_h, d.Bd_a, d.Ed, w, g["Q_g"], [1.0, 1.0], RAMP)
    th = cfg.human.keyboard_threshold
    K_a = ctl.initial.K_a
    J = cost(-h.K / th, K_a, h.delay_ticks, h._lag_a, nz[None] / th)
    ua = -xs @ K_a[0]
    ref = DT * (np.einsum("kn,nj,kj->", xs, g["Q_g"], xs) + uh @ uh + ua @ ua)
    assert J[0] == pytest.approx(ref, rel=1e-9)
    assert uh.min() < -0.5 and uh.max() > 0.5  # (both keys were held)


def test_the_relay_fit_recovers_a_simulated_key_presser():
    """The keyboard participant (0.2 s delay, 0.1 s lag, threshold 0.15) with a white
    remnant of 0.03, its Q_h = 50 gain: 20 s of its keys give beta = -K_h / 0.15 within 10 %
    (each entry) and three standard deviations, the delay and the lag exactly, the lagged
    remnant per threshold (0.2 sqrt((1 - a) / (1 + a)) = 0.089) within three standard
    deviations, and the relay's keys through the ramp explain 90 % of u_h (measured at seed
    0: beta [-20.4, 4.48, 12.1] against [-21.0, 4.58, 12.5], remnant 0.063 +- 0.012, fit
    0.99). With the keyboard participant's coloured remnant (0.2 s) the gain on d_m comes out
    low (about 0.6 of it: the remnant's colour correlates the state with it, the closed loop's
    old trouble) while the relay still explains 0.9-0.97 of u_h."""
    cfg = _keys("human.noise_corr_s=0", "scenario.duration_s=60")
    xs, uh, _, h, _ = _session(cfg, 1500)
    lags = [0.0, float(np.exp(-DT / 0.1)), float(np.exp(-DT / 0.2))]
    law = fit_relay_law(xs[1000:], uh[1000:], RAMP, delays=range(11), lags=lags)
    beta = -h.K[0] / cfg.human.keyboard_threshold
    err = np.abs(law.beta[0] - beta)
    assert np.all(err <= 0.1 * np.abs(beta)), (law.beta, beta)
    assert np.all(err <= 3 * np.sqrt(np.diag(law.covariance)[:3])), law.covariance
    assert law.delay == 5 and law.lag == pytest.approx(np.exp(-DT / 0.1))
    a = np.exp(-DT / 0.1)
    s_sd = np.sqrt(law.covariance[3, 3])
    assert abs(law.noise - 0.2 * np.sqrt((1 - a) / (1 + a))) <= 3 * s_sd, (law.noise, s_sd)
    assert law.fit >= 0.9 and 0.2 < law.pressed < 0.9


def _job(cfg, K_a, tick: int = 750):
    """An adaptation job of the keys' route: the last 20 s of samples of the participant in
    the loop with ``K_a``."""
    xs, uh, _, _, ctl = _session(cfg, tick, K_a=K_a)
    samples = np.column_stack([xs, uh, np.zeros(tick)])[-ctl.problem.keys.window :]
    job = AdaptationJob(
        tick, tick * DT, np.zeros((1, 3)), K_a, ctl.design, fit=0.5,
        offline=ctl.initial, samples=samples,
    )  # fmt: skip
    return ctl, job


def _outcome(accepted, code, reason, design, eig, **kw):
    return {"accepted": accepted, "code": code, "reason": reason, "design": design, **kw}


def test_the_keys_route_takes_no_step_whose_fall_is_within_the_remnants_spread(monkeypatch):
    """The keyboard participant at the offline gain, 50 s in: the relay law explains its
    keys, and the route's guard refuses the step, its predicted fall of J_g below three of
    its standard deviations over the remnant's realisations (measured: 1.0 % of J_g, worst
    -2.4 at three spreads). With the guard waved through, the step is still not taken while
    the keys' designs are off (the default); with ``keys_design`` on it is, within
    ``model_max_step``."""
    cfg = _keys()
    ctl, job = _job(cfg, SharedController(cfg).initial.K_a, tick=1250)
    route = ctl.problem.keys
    assert route.applies(job) and not ctl.problem.model.applies(job)
    assert route.estimate(job).fit >= 0.85
    out = route.run(job, _outcome, lambda: None, "poor_fit: fit 0.50")
    assert out["route"] == "model" and not out["accepted"] and out["code"] == "no_improvement"
    assert "relay law for the keys" in out["reason"] and "below its spread" in out["reason"]
    assert 0 < out["J_g_gain"] <= out["J_g_spread"], out  # (the fall is within its spread)
    # the guard waved through: off by default, taken with keys_design
    monkeypatch.setattr("hitl_app.sim.key_route.MIN_Z", -100.0)
    monkeypatch.setattr("hitl_app.sim.key_route.MIN_REL_GAIN", -np.inf)
    out = route.run(job, _outcome, lambda: None, "poor_fit")
    assert not out["accepted"] and "designs are off" in out["reason"], out
    on = SharedController(apply_overrides(cfg, ["controller.keys_design=true"])).problem.keys
    out = on.run(job, _outcome, lambda: None, "poor_fit")
    assert out["accepted"] and out["code"] in ("accepted", "trust_region"), out
    step = np.abs(out["design"].K_a - job.K_a)[0]
    assert 0 < step.max() and np.all(step <= 0.3 * np.maximum(np.abs(job.K_a[0]), 0.2) + 1e-12)
    # the route is off for a participant on a slider, and between its periods
    typical = with_participant_model(load_preset("paper"), "typical")
    assert not SharedController(typical).problem.keys.enabled
    assert not route.applies(AdaptationJob(**{**job.__dict__, "tick": job.tick + 25}))


def test_the_keys_route_returns_to_the_offline_design_when_the_gain_in_force_is_worse():
    """A gain in force far below the offline design's (a third of it): the relay law predicts
    the offline design lower J_g by more than three of its spreads, and the route restores it."""
    cfg = _keys()
    off = SharedController(cfg).initial
    ctl, job = _job(cfg, off.K_a / 3.0)
    out = ctl.problem.keys.run(job, _outcome, lambda: None, "poor_fit")
    assert out["accepted"] and out["code"] == "fallback", out
    assert out["design"] is job.offline
    assert out["J_g_gain"] > 0
