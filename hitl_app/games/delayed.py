"""Players who react with a delay and a lag: the sampled closed loop and its stability.

A person sees the state ``d`` ticks late and acts through a first-order lag (the
neuromuscular system, pole ``a = e^(-dt/T)``). At a sampling period ``dt`` (zero-order
hold) the loop of players ``i`` with gains ``K_i``, delays ``d_i`` (ticks) and lag poles
``a_i`` is::

    u_i,k   = a_i u_i,k-1 - (1 - a_i) K_i x_{k - d_i}
    x_{k+1} = Φ x_k + Σ_i Γ_i u_i,k,     Φ = e^{A dt},  Γ_i = ∫_0^dt e^{A s} ds B_i

and with the stacked state ``z_k = [x_k, x_{k-1}, ..., x_{k-D}, u_{i,k-1} (lagged players)]``
(``D = max d_i``) it is the linear map ``z_{k+1} = F z_k``. The loop is stable when the
spectral radius ``ρ(F) < 1``; :func:`delayed_loop_abscissa` returns ``ln ρ(F) / dt``, the
decay rate in 1/s that compares with the continuous loop's ``max Re λ`` (equal to it for
``d = 0``, no lag, as ``dt -> 0``). A delay-free design can be unstable once the human's
delay is in the loop; the adaptive controller checks this before it changes its gain.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import expm

__all__ = ["delayed_closed_loop", "delayed_loop_abscissa", "zoh"]


def zoh(A: np.ndarray, B: Sequence[np.ndarray], dt: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """Exact zero-order-hold discretisation: ``(Φ, [Γ_i])`` for ``x' = A x + Σ B_i u_i``."""
    A = np.asarray(A, float)
    n = A.shape[0]
    Bs = [np.asarray(b, float).reshape(n, -1) for b in B]
    cols = np.cumsum([0] + [b.shape[1] for b in Bs])
    M = np.zeros((n + cols[-1], n + cols[-1]))
    M[:n, :n] = A
    for b, c0, c1 in zip(Bs, cols[:-1], cols[1:], strict=True):
        M[:n, n + c0 : n + c1] = b
    E = expm(M * dt)
    return E[:n, :n], [E[:n, n + c0 : n + c1] for c0, c1 in zip(cols[:-1], cols[1:], strict=True)]


def delayed_closed_loop(
    Phi: np.ndarray,
    Gamma: Sequence[np.ndarray],
    K: Sequence[np.ndarray],
    delays: Sequence[int],
    lags: Sequence[float] | None = None,
) -> np.ndarray:
    """The stacked one-tick map ``F`` (module docstring)."""
    n = Phi.shape[0]
    delays = [int(d) for d in delays]
    lags = [0.0] * len(delays) if lags is None else [float(a) for a in lags]
    if any(d < 0 for d in delays):
        raise ValueError(f"delays must be >= 0 ticks, got {delays}")
    if not all(0.0 <= a < 1.0 for a in lags):
        raise ValueError(f"lag poles must be in [0, 1), got {lags}")
    D = max(delays)
    Ks = [np.asarray(Ki, float).reshape(-1, n) for Ki in K]
    lagged = [i for i, a in enumerate(lags) if a > 0]
    extra = sum(Ks[i].shape[0] for i in lagged)
    N = n * (D + 1)
    F = np.zeros((N + extra, N + extra))
    F[:n, :n] = Phi
    row = N
    for i, (G, Ki, d, a) in enumerate(zip(Gamma, Ks, delays, lags, strict=True)):
        G = np.asarray(G, float)
        # u_i,k as a row block over z_k
        U = np.zeros((Ki.shape[0], N + extra))
        U[:, n * d : n * (d + 1)] = -(1.0 - a) * Ki
        if i in lagged:
            U[:, row : row + Ki.shape[0]] = a * np.eye(Ki.shape[0])
            F[row : row + Ki.shape[0]] = U
            row += Ki.shape[0]
        F[:n] += G @ U
    if D:
        F[n:N, : N - n] = np.eye(n * D)
    return F


def delayed_loop_abscissa(
    Phi: np.ndarray,
    Gamma: Sequence[np.ndarray],
    K: Sequence[np.ndarray],
    delays: Sequence[int],
    dt: float,
    lags: Sequence[float] | None = None,
) -> float:
    """``ln ρ(F) / dt`` in 1/s: negative for a stable sampled loop with these delays."""
    F = delayed_closed_loop(Phi, Gamma, K, delays, lags)
    rho = float(np.max(np.abs(np.linalg.eigvals(F))))
    return float("inf") if not np.isfinite(rho) else (np.log(rho) / dt if rho > 0 else -np.inf)
