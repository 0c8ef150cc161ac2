"""The track: centre-line geometry, reference offset, disturbance, seeding, presets."""

from __future__ import annotations

import timeit

import numpy as np
import pytest
from scipy.special import fresnel

from hitl_app.config import ReferenceEvent, RoadSegment, ScenarioConfig, load_preset
from hitl_app.errors import ConfigError, ShapeError
from hitl_app.sim.track import build_track, tick_disturbances

PRESETS = ["paper", "smooth", "steps", "mixed"]


def scenario(road, reference=(), **kw) -> ScenarioConfig:
    """A one-lap scenario whose lap length is the road's length at 1 m/s."""
    length = sum(seg.length_m for seg in road)
    kw.setdefault("duration_s", length)
    kw.setdefault("laps", 1)
    kw.setdefault("speed_mps", 1.0)
    return ScenarioConfig(name="test", road=list(road), reference=list(reference), **kw)


def test_straight_has_zero_curvature_and_is_a_line():
    tr = build_track(scenario([RoadSegment(length_m=20.0)]), 0)
    s = np.linspace(0, 20, 41)
    np.testing.assert_array_equal(tr.curvature(s), 0.0)
    np.testing.assert_array_equal(tr.tangent_angle(s), 0.0)
    np.testing.assert_allclose(tr.centre(s), np.c_[s, np.zeros_like(s)], atol=1e-13)
    np.testing.assert_allclose(tr.normal(s), np.tile([0.0, 1.0], (41, 1)), atol=0)


@pytest.mark.parametrize("k", [0.05, -0.2, 0.5])
def test_constant_arc_has_radius_one_over_k(k):
    road = [RoadSegment(length_m=5.0), RoadSegment(length_m=6.0, curvature=k)]
    tr = build_track(scenario(road), 0)
    s = np.linspace(5.0, 11.0, 61)
    np.testing.assert_allclose(tr.curvature(s[:-1]), k, rtol=0, atol=1e-15)  # s = L: next lap
    centre_of_arc = tr.centre(5.0) + tr.normal(5.0) / k
    r = np.linalg.norm(tr.centre(s) - centre_of_arc, axis=1)
    np.testing.assert_allclose(r, 1.0 / abs(k), rtol=0, atol=1e-11)
    # the arc starts where the straight ends, tangent to it
    np.testing.assert_allclose(tr.centre(5.0), [5.0, 0.0], atol=1e-13)
    assert tr.tangent_angle(11.0) == pytest.approx(6.0 * k, abs=1e-14)


def test_clothoid_matches_fresnel_integrals():
    length, k1 = 10.0, 0.08
    tr = build_track(scenario([RoadSegment(length_m=length, curvature=0.0, curvature_end=k1)]), 0)
    s = np.linspace(0.0, length, 51)
    a = k1 / length  # kappa = a s, theta = a s^2 / 2
    S, C = fresnel(s * np.sqrt(a / np.pi))
    expected = np.sqrt(np.pi / a) * np.c_[C, S]
    np.testing.assert_allclose(tr.centre(s), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.tangent_angle(s), 0.5 * a * s**2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tr.curvature(s[:-1]), a * s[:-1], rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", PRESETS)
def test_heading_integrates_curvature_and_position_integrates_heading(name):
    cfg = load_preset(name)
    tr = build_track(cfg.scenario, cfg.seed)
    # a grid holding every segment boundary: kappa is linear on each cell, so the midpoint
    # rule integrates it exactly
    bounds = [k * tr.lap_length + g.s0 for k in range(tr.laps) for g in tr.segments]
    s = np.union1d(np.linspace(0.0, tr.total_length, 20001), bounds)
    mid = 0.5 * (s[1:] + s[:-1])
    theta_int = np.concatenate([[0.0], np.cumsum(tr.curvature(mid) * np.diff(s))])
    np.testing.assert_allclose(tr.tangent_angle(s), theta_int, rtol=0, atol=1e-12)
    # the centre line's derivative is its unit tangent
    ds = 1e-5
    si = np.linspace(0.3, tr.total_length - 0.3, 97)
    deriv = (tr.centre(si + ds) - tr.centre(si - ds)) / (2 * ds)
    th = tr.tangent_angle(si)
    # (error ~ jump in kappa * ds where a difference straddles a segment boundary)
    np.testing.assert_allclose(deriv, np.c_[np.cos(th), np.sin(th)], rtol=0, atol=1e-6)


def test_laps_continue_the_road_continuously():
    cfg = load_preset("mixed")  # net heading change != 0 (curvature noise)
    tr = build_track(cfg.scenario, cfg.seed)
    L = tr.lap_length
    assert L == pytest.approx(cfg.scenario.duration_s * cfg.scenario.speed_mps / 2)
    assert abs(tr.lap_heading_change) > 1e-3
    eps = 1e-9
    np.testing.assert_allclose(tr.centre(L - eps), tr.centre(L + eps), atol=1e-8)
    assert tr.tangent_angle(L + 3.0) - tr.tangent_angle(3.0) == pytest.approx(
        tr.lap_heading_change, abs=1e-14
    )
    assert tr.curvature(L + 3.0) == tr.curvature(3.0)
    assert tr.r_m(L + 3.0) == tr.r_m(3.0)
    # lap 1 is lap 0 moved rigidly: distances between points are kept
    a, b = tr.centre(np.array([2.0, 40.0])), tr.centre(np.array([L + 2.0, L + 40.0]))
    assert np.linalg.norm(a[0] - a[1]) == pytest.approx(np.linalg.norm(b[0] - b[1]), abs=1e-11)
    assert tr.lap_of(L + 1.0) == 1 and tr.lap_of(0.0) == 0


def test_reference_steps_and_blends():
    road = [RoadSegment(length_m=30.0)]
    ref = [
        ReferenceEvent(s_m=5.0, offset_m=1.8),
        ReferenceEvent(s_m=10.0, offset_m=1.4, transition_m=4.0),
    ]
    tr = build_track(scenario(road, ref, initial_offset_m=1.5), 0)
    assert tr.r_m(4.999) == 1.5 and tr.r_m(5.0) == pytest.approx(1.8)
    assert tr.r_m(12.0) == pytest.approx(1.6)  # half way through the blend
    assert tr.r_m(14.0) == pytest.approx(1.4) and tr.r_m(29.0) == pytest.approx(1.4)
    # the blend is C1: zero slope at both ends, continuous value
    h = 1e-6
    for s0 in (10.0, 14.0):
        left = (tr.r_m(s0) - tr.r_m(s0 - h)) / h
        right = (tr.r_m(s0 + h) - tr.r_m(s0)) / h
        assert abs(left) < 1e-5 and abs(right) < 1e-5
    slope_mid = (tr.r_m(12.0 + h) - tr.r_m(12.0 - h)) / (2 * h)
    assert slope_mid == pytest.approx(-0.4 * 1.5 / 4.0, rel=1e-6)  # smoothstep: 1.5 delta / T
    # scalar and vectorised paths agree
    s = np.linspace(0.0, 30.0, 3001)
    np.testing.assert_allclose([tr.r_m(float(x)) for x in s], tr.r_m(s), rtol=0, atol=1e-15)
    # the drawn polyline holds the exact step
    smp = tr.sample(ds=1.0)
    i = np.flatnonzero(smp.s == 5.0)[0]
    assert smp.offset[i - 1] == 1.5 and smp.offset[i] == pytest.approx(1.8)


def test_overlapping_blends_superpose():
    road = [RoadSegment(length_m=30.0)]
    ref = [
        ReferenceEvent(s_m=5.0, offset_m=2.0, transition_m=10.0),
        ReferenceEvent(s_m=8.0, offset_m=1.0, transition_m=2.0),
    ]
    tr = build_track(scenario(road, ref, initial_offset_m=1.5), 0)
    assert tr.r_m(20.0) == pytest.approx(1.0)
    s = np.linspace(0.0, 30.0, 601)
    np.testing.assert_allclose([tr.r_m(float(x)) for x in s], tr.r_m(s), rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", PRESETS)
def test_disturbance_integrates_to_the_total_change(name):
    cfg = load_preset(name)
    tr = build_track(cfg.scenario, cfg.seed)
    dt = cfg.dt
    n_lap = round(tr.lap_length / tr.speed / dt)
    W = np.array([tr.disturbance(k * dt, (k + 1) * dt) for k in range(2 * n_lap)])
    lap = W[:n_lap].sum(axis=0) * dt
    L = tr.lap_length
    assert lap[0] == pytest.approx(
        tr.r_m(L - 1e-9) - tr.r_m(0.0) + (tr.r_m(L) - tr.r_m(L - 1e-9)), abs=1e-12
    )
    assert lap[1] == pytest.approx(tr.tangent_angle(L) - tr.tangent_angle(0.0), abs=1e-12)
    assert lap[1] == pytest.approx(tr.lap_heading_change, abs=1e-12)
    # any span telescopes exactly; the second lap repeats the first
    k0, k1 = 37, 1234
    span = W[k0:k1].sum(axis=0) * dt
    s0, s1 = tr.speed * k0 * dt, tr.speed * k1 * dt
    assert span[0] == pytest.approx(tr.r_m(s1) - tr.r_m(s0), abs=1e-12)
    assert span[1] == pytest.approx(tr.tangent_angle(s1) - tr.tangent_angle(s0), abs=1e-12)
    np.testing.assert_allclose(W[n_lap:], W[:n_lap], rtol=0, atol=1e-9)
    # within a constant arc the heading rate is v kappa
    arcs = [g for g in tr.segments if g.kappa0 == g.kappa1 and g.kappa0 != 0.0]
    if arcs:
        g = arcs[0]
        k = int(np.ceil(g.s0 / tr.speed / dt)) + 1
        assert tr.speed * (k + 1) * dt < g.s0 + g.length
        assert W[k, 1] == pytest.approx(tr.speed * g.kappa0, rel=1e-9)


def test_disturbance_contract_and_cost():
    cfg = load_preset("mixed")
    tr = build_track(cfg.scenario, cfg.seed)
    out = np.empty(2)
    assert tr.disturbance(1.0, 1.04, out) is out
    with pytest.raises(ShapeError):
        tr.disturbance(1.0, 1.0)
    n = 20000
    per = min(timeit.repeat(lambda: tr.disturbance(61.3, 61.34, out), number=n, repeat=3)) / n
    assert per < 60e-6  # target < 20 us; loose bound for slow CI machines


def test_same_seed_same_track_and_noise_changes_it():
    cfg = load_preset("mixed")
    assert cfg.scenario.curvature_noise > 0 and cfg.scenario.offset_noise_m > 0
    a, b = build_track(cfg.scenario, 7), build_track(cfg.scenario, 7)
    c = build_track(cfg.scenario, 8)
    s = np.linspace(0.0, a.total_length, 5001)
    for f in ("centre", "tangent_angle", "curvature", "r_m"):
        np.testing.assert_array_equal(getattr(a, f)(s), getattr(b, f)(s))
        assert not np.array_equal(getattr(a, f)(s), getattr(c, f)(s)), f
    sa, sb = a.sample(), b.sample()
    np.testing.assert_array_equal(sa.reference, sb.reference)
    # without noise the seed does not matter
    quiet = cfg.scenario.model_copy(update={"curvature_noise": 0.0, "offset_noise_m": 0.0})
    np.testing.assert_array_equal(build_track(quiet, 1).centre(s), build_track(quiet, 2).centre(s))


def test_segments_are_scaled_to_the_lap():
    road = [RoadSegment(length_m=10.0), RoadSegment(length_m=10.0, curvature=0.1)]
    ref = [ReferenceEvent(s_m=4.0, offset_m=1.0, transition_m=2.0)]
    sc = ScenarioConfig(name="x", duration_s=80.0, laps=2, speed_mps=1.0, road=road, reference=ref)
    tr = build_track(sc, 0)  # lap 40 m for a 20 m design: c = 2
    assert tr.scale == pytest.approx(2.0) and tr.lap_length == pytest.approx(40.0)
    assert tr.curvature(30.0) == pytest.approx(0.05)
    assert tr.lap_heading_change == pytest.approx(1.0)  # the shape is kept
    assert tr.events[0].s0 == pytest.approx(8.0) and tr.events[0].transition == pytest.approx(4.0)


def test_bad_reference_events_are_config_errors():
    road = [RoadSegment(length_m=10.0)]
    with pytest.raises(ConfigError, match="does not fit"):
        build_track(scenario(road, [ReferenceEvent(s_m=9.0, offset_m=1.0, transition_m=2.0)]), 0)
    with pytest.raises(ConfigError, match="sorted"):
        build_track(
            scenario(
                road,
                [ReferenceEvent(s_m=5.0, offset_m=1.0), ReferenceEvent(s_m=2.0, offset_m=1.2)],
            ),
            0,
        )


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load_build_and_excite_both_references(name):
    cfg = load_preset(name)
    tr = build_track(cfg.scenario, cfg.seed)
    assert tr.total_length == pytest.approx(cfg.scenario.duration_s * cfg.scenario.speed_mps)
    assert cfg.game.A[1][2] == cfg.scenario.speed_mps
    # the human's cost change falls on a lap start
    for change in cfg.human.schedule:
        assert (change.t_s * tr.speed / tr.lap_length) % 1.0 == pytest.approx(0.0, abs=1e-12)
    # both the reference and the curvature change in every 10 s window of the run
    dt = cfg.dt
    W = np.array(
        [tr.disturbance(k * dt, (k + 1) * dt) for k in range(round(cfg.scenario.duration_s / dt))]
    )
    win = round(10.0 / dt)
    for i in range(0, len(W) - win + 1, win // 2):
        block = W[i : i + win]
        assert np.abs(block[:, 0]).max() > 0.05, (name, i * dt, "no reference change")
        assert np.ptp(block[:, 1]) > 0.005, (name, i * dt, "no curvature change")
    # realistic offsets: a road-side edge 1-2.1 m left of the centre, steps up to 0.5 m
    smp = tr.sample(ds=0.1)
    assert 1.0 <= smp.offset.min() and smp.offset.max() <= 2.1
    assert np.abs(np.diff(smp.offset)).max() <= 0.55
    assert all(abs(e.delta) >= 0.05 for e in tr.events)


@pytest.mark.parametrize("preset", ["paper", "mixed"])
def test_tick_disturbances_are_the_per_tick_disturbance_at_once(preset):
    cfg = load_preset(preset)
    track, dt = build_track(cfg.scenario, cfg.seed), cfg.dt
    n = int(round(cfg.scenario.duration_s / dt))
    w = tick_disturbances(track, n, dt)
    each = np.array([track.disturbance(k * dt, (k + 1) * dt) for k in range(n)])
    assert w.shape == (n, 2)
    # the same averages; only t = k dt against (k + 1) dt - dt rounds differently
    np.testing.assert_allclose(w, each, rtol=0, atol=1e-10)
    assert np.abs(each[:, 0]).max() > 1.0  # the reference steps are in it
