"""The simulated participant: an optimal LQ player with a cost schedule and motor noise.

It stands in for a person in pilots, tests and CI. At every moment it plays its feedback Nash
strategy for its *current* cost against the automation's *current* cost::

    u_h = -K_h x(t - delay) + noise,     (K_h, K_a) = Nash(Q_h(t), R_hh; Q_a(t), R_aa = 1)

This is the reading that reproduces the paper's gain after the change (both players
re-equilibrate: ``K_h = [0.72, -0.38, -1.14]`` for ``Q_h,ch`` against the old ``Q_a``; the
human's plain best response to the old ``K_a`` would give ``[0.66, -0.34, -1.03]``, which the
paper does not report). The cost follows ``HumanConfig.schedule``; the motor noise is white or
first-order (``noise_corr_s``) Gaussian from the participant's own seeded stream; an optional
reaction delay (whole ticks) and saturation complete the model. Deterministic: the same seed
gives the same inputs.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from hitl_app.config import HumanConfig
from hitl_app.games import NashSolution, solve_nash


class SimulatedHuman:
    """An optimal LQ participant.

    Parameters
    ----------
    config : HumanConfig
    A, B_h, B_a : the continuous-time game (n x n, n x 1, n x 1)
    dt : float, tick length in s
    seed : int, seed of the motor noise
    """

    def __init__(
        self,
        config: HumanConfig,
        A: np.ndarray,
        B_h: np.ndarray,
        B_a: np.ndarray,
        *,
        dt: float,
        seed: int,
    ) -> None:
        self.config = config
        self.A = np.asarray(A, float)
        self.B = [np.asarray(B_h, float).reshape(-1, 1), np.asarray(B_a, float).reshape(-1, 1)]
        self.n = self.A.shape[0]
        self.dt = float(dt)
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x48554D]))
        self.delay_ticks = int(round(config.reaction_delay_s / self.dt))
        self._history: deque[np.ndarray] = deque(maxlen=self.delay_ticks + 1)
        self._noise = 0.0
        self._alpha = math.exp(-self.dt / config.noise_corr_s) if config.noise_corr_s > 0 else 0.0
        self._Q_h = np.asarray(config.Q_h, float)
        self._Q_a: np.ndarray | None = None
        self._nash: NashSolution | None = None
        self.K = np.zeros((1, self.n))

    def cost_at(self, t: float) -> np.ndarray:
        """diag(Q_h) in force at time t."""
        q = np.asarray(self.config.Q_h, float)
        for change in self.config.schedule:
            if t >= change.t_s:
                q = np.asarray(change.Q_h, float)
        return q

    @property
    def q(self) -> np.ndarray:
        """diag(Q_h) in force now."""
        return self._Q_h.copy()

    @property
    def nash(self) -> NashSolution | None:
        return self._nash

    def respond_to(self, t: float, q_a: np.ndarray) -> bool:
        """Re-equilibrate if the own cost (at t) or the automation's cost changed.

        Returns True when the gain changed.
        """
        q_h = self.cost_at(t)
        q_a = np.asarray(q_a, float)
        if (
            self._nash is not None
            and np.array_equal(q_h, self._Q_h)
            and self._Q_a is not None
            and np.array_equal(q_a, self._Q_a)
        ):
            return False
        self._nash = solve_nash(
            self.A,
            self.B,
            [np.diag(q_h), np.diag(q_a)],
            [np.array([[self.config.R_hh]]), np.eye(1)],
            K0=self._nash,
        )
        self._Q_h, self._Q_a = q_h, q_a.copy()
        self.K = self._nash.K[0]
        return True

    def act(self, x: np.ndarray) -> float:
        """u_h for the state x of this tick (seen with the reaction delay)."""
        self._history.append(np.array(x, float))
        seen = self._history[0]
        u = -float(self.K[0] @ seen)
        std = self.config.noise_std
        if std > 0:
            e = self.rng.standard_normal()
            if self._alpha > 0:
                self._noise = self._alpha * self._noise + math.sqrt(1 - self._alpha**2) * std * e
            else:
                self._noise = std * e
            u += self._noise
        if self.config.u_max is not None:
            u = min(max(u, -self.config.u_max), self.config.u_max)
        return u
