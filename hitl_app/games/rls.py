"""Recursive least squares with exponential forgetting for feedback gains (paper eq. 7-9).

The gain ``K`` (m x n) of a player with ``u = -K x`` is estimated from pairs (x, u) by
minimising ``Σ_l λ^(L-l) |u[l] + K x[l]|^2``. All m rows of ``K`` share one regressor ``x``
and therefore one covariance ``P`` (n x n)::

    e = -u - K x                    (prediction error, m)
    g = P x / (λ + x' P x)          (gain vector, n)
    K <- K + e g'
    P <- (P - (P x)(P x)' / (λ + x' P x)) / λ

``P`` is updated in this symmetric form (entry (i, j) and (j, i) are the same floating-point
operations), so it stays symmetric to the last bit. Against windup: an update whose
regressor has ``|x|^2`` below ``min_excitation`` is skipped (no forgetting without
information), and ``trace(P)`` is capped at ``max_trace`` (the directions that are not
excited cannot grow without bound). The memory is about ``1 / (1 - λ)`` samples.

The arithmetic runs on plain Python floats: for the 3 x 3 problems of this package that is
several times faster than numpy's per-call overhead (one update costs about 10 µs), and it is
the one code path of both :func:`rls_update` (the pure update) and
:class:`RecursiveLeastSquares` (the thin stateful wrapper the controller uses).
"""

from __future__ import annotations

import math

import numpy as np

from hitl_app.errors import ShapeError
from hitl_app.games import _lapack


def _step(K, P, x, u, lam, max_trace, min_excitation):
    """One update on lists: K (m lists of n), P (n lists of n), x (n), u (m).

    Returns (K, P, updated) with new lists, or the inputs unchanged when skipped. Written
    with plain loops: generator expressions cost more than the arithmetic at this size.
    """
    xx = 0.0
    for v in x:
        xx += v * v
    if not (xx >= min_excitation) or xx == math.inf:
        return K, P, False
    for v in u:
        if not math.isfinite(v):
            return K, P, False
    Px = []
    xPx = 0.0
    for row, xi in zip(P, x, strict=True):
        acc = 0.0
        for pij, xj in zip(row, x, strict=True):
            acc += pij * xj
        Px.append(acc)
        xPx += xi * acc
    denom = lam + xPx
    g = [v / denom for v in Px]
    K_new = []
    for Kr, ur in zip(K, u, strict=True):
        e = -ur
        for kj, xj in zip(Kr, x, strict=True):
            e -= kj * xj
        K_new.append([kj + e * gj for kj, gj in zip(Kr, g, strict=True)])
    P_new = []
    tr = 0.0
    for i, (row, pxi) in enumerate(zip(P, Px, strict=True)):
        new_row = [(pij - pxi * pxj / denom) / lam for pij, pxj in zip(row, Px, strict=True)]
        tr += new_row[i]
        P_new.append(new_row)
    if tr > max_trace:
        s = max_trace / tr
        P_new = [[v * s for v in row] for row in P_new]
    return K_new, P_new, True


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
    x_l = [float(v) for v in np.asarray(x, float).ravel()]
    if not all(math.isfinite(v) for v in x_l):
        return K, P, False
    K_l, P_l, ok = _step(
        np.asarray(K, float).tolist(),
        np.asarray(P, float).tolist(),
        x_l,
        [float(v) for v in np.asarray(u, float).ravel()],
        forgetting,
        max_trace,
        min_excitation,
    )
    if not ok:
        return K, P, False
    return np.array(K_l), np.array(P_l), True


class RecursiveLeastSquares:
    """Online estimate of an m x n feedback gain ``K`` (``u = -K x``) with forgetting.

    Parameters
    ----------
    n, m : int
        State and input dimensions.
    forgetting : float
        λ_f in (0, 1]; the paper uses 0.985.
    initial_covariance : float
        ``P0 = initial_covariance * I`` (capped so that trace(P0) <= max_trace).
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
        K = np.zeros((self.m, self.n)) if K0 is None else np.array(K0, float).reshape(m, n)
        p0 = min(float(initial_covariance), self.max_trace / self.n)
        self._K = K.tolist()
        self._P = (p0 * np.eye(self.n)).tolist()
        self._K_arr: np.ndarray | None = None
        self._P_arr: np.ndarray | None = None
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
        x_l = x.tolist()
        ok = all(math.isfinite(v) for v in x_l)
        if ok:
            K, P, ok = _step(
                self._K,
                self._P,
                x_l,
                u.tolist(),
                self.forgetting,
                self.max_trace,
                self.min_excitation,
            )
        if ok:
            self._K, self._P = K, P
            self._K_arr = self._P_arr = None
            self.updates += 1
        else:
            self.skipped += 1
        return ok

    @property
    def K(self) -> np.ndarray:
        """The estimate (m x n, u = -K x); a fresh array after each update."""
        if self._K_arr is None:
            self._K_arr = np.array(self._K)
        return self._K_arr

    @property
    def P(self) -> np.ndarray:
        """The covariance (n x n)."""
        if self._P_arr is None:
            self._P_arr = np.array(self._P)
        return self._P_arr

    @property
    def trace(self) -> float:
        """trace(P): falls as the regressor excites the state, rises as it forgets."""
        return float(sum(self._P[i][i] for i in range(self.n)))

    @property
    def condition(self) -> float:
        """Condition number of P: large when some state directions are not excited."""
        w = _lapack.eigvalsh(self.P)
        return float(w[-1] / w[0]) if w[0] > 0 else float("inf")
