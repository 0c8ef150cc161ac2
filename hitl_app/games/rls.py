"""Recursive least squares with exponential forgetting for feedback gains (paper eq. 7-9).

The gain ``K`` (m x n) of a player with ``u = -K x`` is estimated from pairs (x, u) by
minimising ``Σ_l λ^(L-l) |u[l] + K x[l]|^2``. All m rows of ``K`` share one regressor ``x``
and therefore one covariance ``P`` (n x n)::

    e = -u - K x                    (prediction error, m)
    g = P x / (λ + x' P x)          (gain vector, n)
    K <- K + e g'
    P <- (P - (P x)(P x)' / (λ + x' P x)) / λ

``P`` is updated in this symmetric form, so it stays symmetric to the last bit. Against
windup: an update whose regressor has ``|x|^2`` below ``min_excitation`` is skipped (no
forgetting without information), and ``trace(P)`` is capped at ``max_trace`` (the directions
that are not excited cannot grow without bound). The memory is about ``1 / (1 - λ)`` samples.

:func:`rls_update` is the pure update; :class:`RecursiveLeastSquares` is the thin stateful
wrapper the controller uses.
"""

from __future__ import annotations

import numpy as np

from hitl_app.errors import ShapeError
from hitl_app.games import _lapack


def rls_update(
    K: np.ndarray,
    P: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    *,
    forgetting: float,
    max_trace: float = 1e4,
    min_excitation: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """One RLS step; returns ``(K_new, P_new, updated)``.

    Parameters
    ----------
    K : (m, n) array, current estimate (u = -K x)
    P : (n, n) array, current covariance (symmetric positive definite)
    x : (n,) array, regressor (the state)
    u : (m,) array, the observed input
    forgetting : float, λ in (0, 1]
    max_trace : float, cap on trace(P)
    min_excitation : float, updates with ``x'x`` below this are skipped

    Returns
    -------
    K_new, P_new : new arrays (the inputs are not modified)
    updated : bool, False when the step was skipped (too little excitation, non-finite data)
    """
    xx = float(x @ x)
    if not (xx >= min_excitation) or not np.isfinite(u).all() or xx == np.inf:
        return K, P, False
    Px = P @ x
    denom = forgetting + float(x @ Px)
    e = -u - K @ x
    K_new = K + np.outer(e, Px / denom)
    P_new = (P - np.outer(Px, Px) / denom) / forgetting
    tr = float(P_new.trace())
    if tr > max_trace:
        P_new *= max_trace / tr
    return K_new, P_new, True


class RecursiveLeastSquares:
    """Online estimate of an m x n feedback gain ``K`` (``u = -K x``) with forgetting.

    Parameters
    ----------
    n, m : int
        State and input dimensions.
    forgetting : float
        λ_f in (0, 1]; the paper uses 0.985.
    initial_covariance : float
        ``P0 = initial_covariance * I``.
    max_trace : float
        Cap on ``trace(P)`` (anti-windup).
    min_excitation : float
        Updates with ``|x|^2`` below this are skipped.
    K0 : (m, n) array, optional
        Initial estimate (zeros by default).
    """

    def __init__(
        self,
        n: int,
        m: int,
        *,
        forgetting: float = 0.985,
        initial_covariance: float = 100.0,
        max_trace: float = 1e4,
        min_excitation: float = 1e-12,
        K0: np.ndarray | None = None,
    ) -> None:
        if not (0.0 < forgetting <= 1.0):
            raise ShapeError(f"forgetting must be in (0, 1], got {forgetting}")
        if not (initial_covariance > 0 and max_trace > 0):
            raise ShapeError("initial_covariance and max_trace must be positive")
        self.n, self.m = int(n), int(m)
        self.forgetting = float(forgetting)
        self.max_trace = float(max_trace)
        self.min_excitation = float(min_excitation)
        self.K = np.zeros((self.m, self.n)) if K0 is None else np.array(K0, float).reshape(m, n)
        p0 = min(float(initial_covariance), self.max_trace / self.n)
        self.P = p0 * np.eye(self.n)
        self.updates = 0
        self.skipped = 0

    def update(self, x: np.ndarray, u: np.ndarray | float) -> bool:
        """Fold in one sample; returns False when it was skipped."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float).reshape(-1)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ShapeError(
                f"x must have {self.n} and u {self.m} entries, got {x.shape}, {u.shape}"
            )
        K, P, ok = rls_update(
            self.K,
            self.P,
            x,
            u,
            forgetting=self.forgetting,
            max_trace=self.max_trace,
            min_excitation=self.min_excitation,
        )
        if ok:
            self.K, self.P = K, P
            self.updates += 1
        else:
            self.skipped += 1
        return ok

    @property
    def trace(self) -> float:
        """trace(P): falls as the regressor excites the state, rises as it forgets."""
        return float(self.P.trace())

    @property
    def condition(self) -> float:
        """Condition number of P: large when some state directions are not excited."""
        w = _lapack.eigvalsh(self.P)
        return float(w[-1] / w[0]) if w[0] > 0 else float("inf")
