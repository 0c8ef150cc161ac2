"""hitl_app.sim.metrics: each figure's definition, on hand-made arrays."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from hitl_app.config import load_preset
from hitl_app.sim import metrics
from hitl_app.sim.run import incurred_global_cost, settle_time


def test_rmse_of_a_deviation() -> None:
    assert metrics.rmse(np.array([3.0, -4.0])) == pytest.approx(math.sqrt(12.5))
    assert metrics.rmse(np.array([0.1, 0.1, 0.1, 0.1])) == pytest.approx(0.1)
    assert metrics.rmse(np.zeros(0)) is None


def test_incurred_global_cost_is_the_rectangle_rule_of_the_global_objective() -> None:
    x = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0]])
    u_h, u_a = np.array([1.0, 0.0]), np.array([0.0, 2.0])
    # tick 0: 35*1 + 3*4 + 1*1 = 48; tick 1: 1*1 + 0.5*4 = 3; (48 + 3) * 0.04 = 2.04
    J = metrics.incurred_global_cost(x, u_h, u_a, Q_g=[35.0, 1.0, 3.0], R_g=[1.0, 0.5], dt=0.04)
    assert J == pytest.approx(2.04)
    with pytest.raises(ValueError, match=r"x must be \(T, 2\)"):
        metrics.incurred_global_cost(x, u_h, u_a, Q_g=[1.0, 1.0], R_g=[1.0, 1.0], dt=0.04)


def test_the_runs_J_g_is_the_metric_over_its_arrays_from_since_on() -> None:
    cfg = load_preset("paper")
    t = np.arange(4) * cfg.dt
    x = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.3], [0.1, 0.1, 0.1]])
    u_h, u_a = np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.5, 0.5, 0.5, 0.5])
    run = SimpleNamespace(config=cfg, t=t, x=x, u_h=u_h, u_a=u_a)
    q, r = np.asarray(cfg.game.Q_g), cfg.game.R_g
    by_hand = (
        sum((x[k] ** 2) @ q + r[0] * u_h[k] ** 2 + r[1] * u_a[k] ** 2 for k in (2, 3)) * cfg.dt
    )
    assert incurred_global_cost(run, since=t[2]) == pytest.approx(by_hand)


def test_relative_gain_error_per_row_nan_where_it_cannot_be_compared() -> None:
    K = np.array([[3.0, 4.0], [1.0, 0.0], [0.0, 0.0]])
    K_hat = np.array([[3.0, 4.5], [np.nan, 0.0], [1.0, 0.0]])
    err = metrics.relative_gain_error(K_hat, K)
    assert err[0] == pytest.approx(0.5 / 5.0)
    assert np.isnan(err[1]) and np.isnan(err[2])


T = np.arange(10.0)


def test_settle_time_from_the_first_sample_that_stays_in_the_band() -> None:
    err = np.array([0.5, 0.5, 0.5, 0.3, 0.2, 0.15, 0.12, 0.09, 0.05, 0.02])
    assert metrics.settle_time(T, err, 2.0) == 5.0  # in the band from t = 7
    assert metrics.settle_time(T, err, 2.0, tol=0.2) == 2.0  # from t = 4
    assert metrics.settle_time(T, np.full(10, 0.01), 2.0) == 0.0  # in it from t0 on
    err_end = err.copy()
    err_end[-1] = 0.11
    assert metrics.settle_time(T, err_end, 2.0) is None  # out of the band at the end
    assert metrics.settle_time(T, err, 10.5) is None  # no sample after t0
    # a sample exactly on the band's edge is within it
    assert metrics.settle_time(T, np.where(T >= 7, 0.10, 0.5), 2.0) == 5.0


def test_a_nan_error_is_not_settled() -> None:
    err = np.array([0.5, 0.5, 0.5, 0.05, 0.05, np.nan, 0.05, 0.05, 0.05, 0.05])
    assert metrics.settle_time(T, err, 2.0) == 4.0  # from t = 6, after the NaN at t = 5
    err[-1] = np.nan
    assert metrics.settle_time(T, err, 2.0) is None


def test_the_runs_settle_time_is_the_metric_and_counts_a_nan_estimate_unsettled() -> None:
    K = np.ones((10, 3))
    K_hat = K * np.where(T < 7, 1.5, 1.0)[:, None]
    K_hat[4] = np.nan  # before t = 7 anyway
    run = SimpleNamespace(t=T, K_h_true=K, K_h_hat=K_hat)
    assert settle_time(run, 2.0) == 5.0
    K_hat[-1] = np.nan  # the old copy in simulate.py counted this as settled
    assert settle_time(run, 2.0) is None


def test_an_overrun_is_a_tick_that_ends_after_its_next_deadline() -> None:
    period = 40.0
    jitter = np.array([0.0, 5.0, 30.0, 0.0, np.nan])
    compute = np.array([39.0, 36.0, 15.0, 41.0, 50.0])
    # ends at 39, 41, 45, 41 after the deadline; the NaN tick is not counted
    assert metrics.count_overruns(jitter, compute, period) == 3
    # compute alone exceeds the period only once: that is not the definition
    assert int(np.sum(compute[:4] > period)) == 1


def test_timing_summary_pairs_each_ticks_compute_from_the_next_record() -> None:
    period = 0.04
    tick = np.array([0, 1, 2, 3, 5, 6])  # tick 4 is lost
    jitter = np.array([0.001, 0.002, 0.030, 0.001, 0.001, 0.002])
    # the record of tick k holds the compute of tick k - 1
    compute_prev = np.array([0.0, 0.010, 0.020, 0.015, 0.030, 0.005])
    s = metrics.timing_summary(tick, jitter, compute_prev, period)
    # tick 0: 1 + 10 ms; tick 1: 2 + 20; tick 2: 30 + 15 = 45 > 40 (overrun); tick 5: 1 + 5;
    # ticks 3 and 6 have no compute logged (3's is in the lost record), record 0's is of none
    assert s["overruns"] == 1
    assert s["compute_p50_ms"] == pytest.approx(np.median([10.0, 20.0, 15.0, 5.0]))
    assert s["compute_p99_ms"] == pytest.approx(np.percentile([10.0, 20.0, 15.0, 5.0], 99))
    assert s["jitter_p50_ms"] == pytest.approx(1.5)
    assert s["jitter_p99_ms"] == pytest.approx(np.percentile(jitter * 1e3, 99))


def test_timing_summary_without_samples_gives_none_not_nan() -> None:
    s = metrics.timing_summary(np.array([0.0]), np.array([np.nan]), np.array([0.0]), 0.04)
    assert s == {
        "jitter_p50_ms": None,
        "jitter_p99_ms": None,
        "compute_p50_ms": None,
        "compute_p99_ms": None,
        "overruns": 0,
    }
