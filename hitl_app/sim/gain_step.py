"""A step of the automation's gain on J_g of simulated passes of the track.

The model route (a law with a dead band, :mod:`hitl_app.sim.model_route`) and the keys'
route (a relay law, :mod:`hitl_app.sim.key_route`) have no cost to design for: they move
the gain in force ``K_a`` itself, by one Newton step on J_g of a simulated pass of the track
with the participant's estimated law in the loop. Each entry's derivative and curvature come
from central differences (one batch of 2n + 1 loops), each entry moves at most ``max_step``
of its size (at least 0.2), never more than ``MAX_DEPARTURE`` from the offline design's, and
the best of three lengths along the step is taken (a second batch). What J_g is (one pass,
or the mean over realisations of the remnant) is the route's: ``J_of`` maps a batch of gains
to one J_g each. The guards that follow are the routes' own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hitl_app.sim.plant import continuous_matrices, discretize_zoh
from hitl_app.sim.track import build_track, tick_disturbances

__all__ = ["LENGTHS", "MAX_DEPARTURE", "GainStep", "TrackPass", "newton_step", "track_pass"]

MAX_DEPARTURE = 0.5  # the largest change of a K_a entry from the offline design's (relative)
LENGTHS = np.array([1.0 / 3.0, 2.0 / 3.0, 1.0])  # the lengths tried along the step


@dataclass(frozen=True)
class TrackPass:
    """One pass of the session's track, sampled: the plant at the tick, the disturbance
    of each of its ``N`` ticks and J_g's weights."""

    Ad: np.ndarray
    Bd_h: np.ndarray
    Bd_a: np.ndarray
    Ed: np.ndarray
    w: np.ndarray
    Q_g: np.ndarray
    r: list[float]
    N: int


def track_pass(config) -> TrackPass:
    """One lap of ``config``'s track (its duration over its laps) at ``config.dt``."""
    laps = max(1, int(config.scenario.laps))
    N = max(2, int(round(config.scenario.duration_s / config.dt / laps)))
    w = tick_disturbances(build_track(config.scenario, config.seed), N, config.dt)
    d = discretize_zoh(continuous_matrices(config.game), config.dt)
    g = config.game.matrices()
    r = [float(R[0, 0]) for R in g["R_g"]]
    return TrackPass(d.Ad, d.Bd_h, d.Bd_a, d.Ed, w, g["Q_g"], r, N)


@dataclass(frozen=True)
class GainStep:
    """The step's figures: J_g at the gain in force, its derivative and curvature per
    entry, the gains tried along the step and their J_g, the best of them."""

    J0: float
    gradient: np.ndarray
    curvature: np.ndarray
    steps: np.ndarray  # (len(LENGTHS), n)
    J_steps: np.ndarray  # (len(LENGTHS),)
    best: int
    bounded: bool  # an entry moved by max_step (the trust region)
    evaluations: int  # loops simulated (per realisation)

    @property
    def K_a(self) -> np.ndarray:
        """The best gain tried, (1, n)."""
        return self.steps[self.best : self.best + 1]

    @property
    def improves(self) -> bool:
        return bool(self.J_steps[self.best] < self.J0)


def newton_step(J_of, K0, offline, *, rel_h: float, max_step: float) -> GainStep | None:
    """One Newton step of J_g (``J_of``: a batch of gains (m, n) -> J_g (m,)) from the gain
    in force ``K0`` (1, n), within ``MAX_DEPARTURE`` of ``offline`` (n,); differences of
    ``rel_h`` of each entry's size. None when a simulated loop diverged (J_g not finite)."""
    K0 = np.asarray(K0, float).reshape(1, -1)
    n = K0.shape[1]
    scale = np.maximum(np.abs(K0[0]), 0.2)
    h = rel_h * scale
    J = J_of(np.vstack([K0, K0 + np.diag(h), K0 - np.diag(h)]))
    if not np.isfinite(J).all():
        return None
    J0 = float(J[0])
    g = (J[1 : n + 1] - J[n + 1 :]) / (2 * h)
    curv = (J[1 : n + 1] + J[n + 1 :] - 2 * J0) / h**2
    limit = max_step * scale
    step = np.where(curv > 0, -g / np.where(curv > 0, curv, 1.0), -np.sign(g) * limit)
    step = np.clip(step, -limit, limit)
    span = MAX_DEPARTURE * np.maximum(np.abs(offline), 0.2)
    steps = np.clip(K0 + LENGTHS[:, None] * step[None, :], offline - span, offline + span)
    Js = J_of(steps)
    j = int(np.argmin(Js))
    bounded = bool(np.any(np.abs(steps[j] - K0[0]) >= limit - 1e-12))
    return GainStep(J0, g, curv, steps, Js, j, bounded, 2 * n + 1 + len(steps))
