"""The figures a run is judged by, each defined once, on plain arrays.

Everything that reports one of these figures calls this module: the headless summary
(:func:`hitl_app.sim.run.summarize`), the replay of a log
(:meth:`hitl_app.session.replay.ReplayResult.summary`), the study's ``trials.csv``
(:mod:`hitl_app.study.summary`), the figures (:mod:`hitl_app.report`) and the console.

Tracking and cost
    - **RMSE** of a deviation ``v`` (shape (T,)): ``sqrt(mean(v^2))``; None for no samples
      (:func:`rmse`). The reports take ``v = d_m = x[:, 0]``, the manipulator deviation, m.
    - **J_g incurred**: the global objective the run actually paid,
      ``sum_k (x_k' Q_g x_k + R_g,h u_h,k^2 + R_g,a u_a,k^2) dt`` with diagonal ``Q_g`` and
      ``R_g`` (the rectangle rule of ``∫ x'Q_g x + u'R_g u dt``, as ``trace(P_g X0)`` without
      the paper's factor 1/2) (:func:`incurred_global_cost`).

Staying on the road
    - **max |d_v|**: the vehicle's largest lateral deviation from the road's centre line, m
      (:func:`max_abs`).
    - **Off-road time**: ``dt`` times the ticks with ``|d_v| > road_width / 2``, s: the
      vehicle's centre beyond a road edge, as the session's off-road flag has it
      (:func:`off_road_s`).

Estimation
    - **Relative gain error** ``e_K = |K̂_h - K_h| / |K_h|`` per tick (:func:`relative_gain_error`).
    - **Settle time** after ``t0``: the seconds from ``t0`` to the first sample from which
      ``e_K <= tol`` (default :data:`SETTLE_TOL`, 10 %) holds at every later sample to the
      end; 0 when it holds from ``t0`` on, None when the last sample is outside the band or
      there is no sample at or after ``t0`` (:func:`settle_time`). A NaN error is not
      settled: an estimate that cannot be compared is not within the band.

Loop timing (the words the loop, the logs and every summary use)
    With the deadline ``t_k`` of tick k, the period ``T``, the tick's wake-up ``wake`` and the
    end of its compute ``end``:

    - **jitter** = ``wake - t_k``; **compute** = ``end - wake``.
    - **overrun**: a tick that ends after the next deadline, ``end > t_k + T``, that is
      ``jitter + compute > T`` (:func:`count_overruns`). A tick whose compute alone fits in
      a period overruns if it woke late enough.
    - **late wake**: a tick that woke more than a period late, ``jitter > T``.
    - **missed deadline**: a deadline that got no tick at all, skipped when the loop
      re-anchored after falling a whole period behind
      (:class:`hitl_app.session.loop.FixedRateLoop`).

    The session's ``/timing`` log records, at tick k, tick k's jitter and the compute of the
    tick before; :func:`timing_summary` pairs them back per tick.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "SETTLE_TOL",
    "count_overruns",
    "incurred_global_cost",
    "max_abs",
    "off_road_s",
    "relative_gain_error",
    "rmse",
    "settle_time",
    "timing_summary",
]

#: The band of the relative gain error within which an estimate counts as settled.
SETTLE_TOL = 0.10


def rmse(v: np.ndarray) -> float | None:
    """``sqrt(mean(v^2))`` of a deviation, shape (T,); None when ``v`` is empty."""
    v = np.asarray(v, float)
    return float(np.sqrt(np.mean(v**2))) if v.size else None


def incurred_global_cost(
    x: np.ndarray,
    u_h: np.ndarray,
    u_a: np.ndarray,
    *,
    Q_g: Sequence[float] | np.ndarray,
    R_g: Sequence[float] | np.ndarray,
    dt: float,
) -> float:
    """J_g incurred: ``sum_k (x_k' diag(Q_g) x_k + R_g[0] u_h,k^2 + R_g[1] u_a,k^2) dt``.

    Parameters
    ----------
    x : ndarray, shape (T, n)
        States.
    u_h, u_a : ndarray, shape (T,)
        The human's and the automation's inputs.
    Q_g : sequence of n floats
        Diagonal of the global state weight.
    R_g : sequence of 2 floats
        Global input weights (human, automation).
    dt : float
        Sample time, s.
    """
    x = np.asarray(x, float)
    q = np.asarray(Q_g, float)
    r = np.asarray(R_g, float)
    if x.ndim != 2 or x.shape[1] != q.size:
        raise ValueError(f"x must be (T, {q.size}) for Q_g of {q.size}, got {x.shape}")
    u_h, u_a = np.asarray(u_h, float), np.asarray(u_a, float)
    integrand = (x**2) @ q + r[0] * u_h**2 + r[1] * u_a**2
    return float(np.sum(integrand) * dt)


def max_abs(v: np.ndarray) -> float | None:
    """``max |v|`` of a deviation, shape (T,); None when ``v`` is empty."""
    v = np.asarray(v, float)
    return float(np.max(np.abs(v))) if v.size else None


def off_road_s(d_v: np.ndarray, road_width: float, dt: float) -> float:
    """Seconds with the vehicle's centre beyond a road edge: ``dt`` times the samples with
    ``|d_v| > road_width / 2`` (d_v shape (T,), m; road_width m; dt s)."""
    d_v = np.asarray(d_v, float)
    return float(np.count_nonzero(np.abs(d_v) > 0.5 * float(road_width)) * dt)


def relative_gain_error(K_hat: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``|K̂_h - K_h| / |K_h|`` per row, shape (T,) for gains of shape (T, n); NaN where a
    row cannot be compared (``|K_h| = 0`` or a NaN entry)."""
    K_hat, K = np.asarray(K_hat, float), np.asarray(K, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(K_hat - K, axis=1) / np.linalg.norm(K, axis=1)
    err[~np.isfinite(err)] = np.nan
    return err


def settle_time(t: np.ndarray, err: np.ndarray, t0: float, *, tol: float = SETTLE_TOL):
    """Seconds after ``t0`` until ``err <= tol`` holds at every later sample (module doc).

    Parameters
    ----------
    t : ndarray, shape (T,)
        Sample times, s, increasing.
    err : ndarray, shape (T,)
        The relative gain error at each time; NaN counts as outside the band.
    t0 : float
        Start of the count, s (the change of the true cost).
    tol : float
        The band.

    Returns
    -------
    float or None
        0.0 if settled from ``t0`` on; None if never settled (the last sample is outside
        the band) or no sample is at or after ``t0``.
    """
    t, err = np.asarray(t, float), np.asarray(err, float)
    idx = np.flatnonzero(t >= t0)
    if len(idx) == 0:
        return None
    bad = idx[~(err[idx] <= tol)]  # NaN <= tol is False: not settled
    if len(bad) == 0:
        return 0.0
    if bad[-1] == idx[-1]:
        return None
    return float(t[bad[-1] + 1] - t0)


def count_overruns(jitter: np.ndarray, compute: np.ndarray, period: float) -> int:
    """Ticks that ended after their next deadline: ``jitter + compute > period`` (all in the
    same unit, per tick, shape (T,)); a tick with a NaN figure is not counted."""
    late = np.asarray(jitter, float) + np.asarray(compute, float)
    return int(np.sum(late > period))


def timing_summary(
    tick: np.ndarray, jitter_s: np.ndarray, compute_prev_s: np.ndarray, period_s: float
) -> dict[str, float | int | None]:
    """The loop-timing figures of a session, from its ``/timing`` log.

    Parameters
    ----------
    tick : ndarray of int, shape (T,)
        The session tick of each record.
    jitter_s : ndarray, shape (T,)
        Each tick's jitter, s.
    compute_prev_s : ndarray, shape (T,)
        The compute of the tick before each record's tick, s, as the log holds it.
    period_s : float
        The loop period, s.

    Returns
    -------
    dict
        ``jitter_p50_ms``, ``jitter_p99_ms`` over every record; ``compute_p50_ms``,
        ``compute_p99_ms`` over the ticks whose compute was logged (each tick but the
        last); ``overruns``: those ticks with ``jitter + compute > period``. NaN figures
        are left out; a figure with no sample is None.
    """
    tick = np.asarray(tick, float)
    jitter = np.asarray(jitter_s, float)
    prev = np.asarray(compute_prev_s, float)
    # the compute of tick j is in the record of tick j + 1
    follows = np.flatnonzero(tick[1:] == tick[:-1] + 1)
    compute = prev[follows + 1]
    ok = np.isfinite(compute)

    def pct(v: np.ndarray, q: float) -> float | None:
        v = v[np.isfinite(v)]
        return float(np.percentile(v, q) * 1e3) if v.size else None

    return {
        "jitter_p50_ms": pct(jitter, 50),
        "jitter_p99_ms": pct(jitter, 99),
        "compute_p50_ms": pct(compute, 50),
        "compute_p99_ms": pct(compute, 99),
        "overruns": count_overruns(jitter[follows][ok], compute[ok], period_s),
    }
