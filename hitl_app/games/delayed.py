"""Players who react with a delay and a lag: the sampled closed loop and its stability.

A person sees the state ``d`` ticks late and acts through a first-order lag (the
neuromuscular system, pole ``a = e^(-dt/T)``). At a sampling period ``dt`` (zero-order
hold) the loop of players ``i`` with gains ``K_i``, delays ``d_i`` (ticks) and lag poles
``a_i`` is::

    u_i,k   = a_i u_i,k-1 - (1 - a_i) K_i x_{k - d_i}
    x_{k+1} = Φ x_k + Σ_i Γ_i u_i,k,     Φ = e^{A dt},  Γ_i = ∫_0^dt e^{A s} ds B_i

and with the stacked state ``z_k = [x_k, y_{i,k-1}, ..., y_{i,k-d_i} (delayed players),
u_{i,k-1} (lagged players)]``, ``y_{i,j} = K_i x_j`` what player i sees of the state (m_i
entries a tick, not n: the delay line holds the players' outputs, not the state), it is the
linear map ``z_{k+1} = F z_k``. The loop is stable when the spectral radius ``ρ(F) < 1``;
:func:`delayed_loop_abscissa` returns ``ln ρ(F) / dt``, the decay rate in 1/s that compares
with the continuous loop's ``max Re λ`` (equal to it for ``d = 0``, no lag, as ``dt -> 0``).
(Stacking the delayed state itself, ``n (D + 1)`` entries, gives the same nonzero spectrum
and only adds zero eigenvalues: for one delayed player of a 3-state plant 5 ticks late, F is
9 x 9 instead of 19 x 19.) A delay-free design can be unstable once the human's delay is in
the loop; the adaptive controller checks this before it changes its gain.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import expm

from hitl_app.games import _lapack

__all__ = ["DelayedLoop", "delayed_closed_loop", "delayed_loop_abscissa", "zoh"]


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
    """The stacked one-tick map ``F`` (module docstring), the state ``x_k`` first."""
    n = Phi.shape[0]
    delays = [int(d) for d in delays]
    lags = [0.0] * len(delays) if lags is None else [float(a) for a in lags]
    if any(d < 0 for d in delays):
        raise ValueError(f"delays must be >= 0 ticks, got {delays}")
    if not all(0.0 <= a < 1.0 for a in lags):
        raise ValueError(f"lag poles must be in [0, 1), got {lags}")
    Ks = [np.asarray(Ki, float).reshape(-1, n) for Ki in K]
    line, held, size = _layout(n, [Ki.shape[0] for Ki in Ks], delays, lags)
    F = np.zeros((size, size))
    F[:n, :n] = Phi
    for G, Ki, d, a, start, at in zip(Gamma, Ks, delays, lags, line, held, strict=True):
        mi = Ki.shape[0]
        # u_i,k as a row block over z_k: what the player sees (x_k, or the oldest entry of
        # its line, y_{i,k-d}), through the lag
        U = np.zeros((mi, size))
        if d == 0:
            U[:, :n] = (a - 1.0) * Ki
        else:
            old = start + mi * (d - 1)
            U[:, old : old + mi] = (a - 1.0) * np.eye(mi)
            F[start : start + mi, :n] = Ki  # y_{i,k} = K_i x_k enters at the line's head
            shift = np.arange(start + mi, start + mi * d)
            F[shift, shift - mi] = 1.0
        if at >= 0:
            U[:, at : at + mi] += a * np.eye(mi)
            F[at : at + mi] = U
        F[:n] += np.asarray(G, float).reshape(n, mi) @ U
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
    return _decay_rate(delayed_closed_loop(Phi, Gamma, K, delays, lags), dt)


def _layout(n: int, m: Sequence[int], delays: Sequence[int], lags: Sequence[float]):
    """Where the blocks of z start after x: each delayed player's line of outputs (its
    start; the head for a player with no delay is unused), then each lagged player's held
    input (-1: not lagged); and z's size."""
    line, size = [], n
    for mi, d in zip(m, delays, strict=True):
        line.append(size)
        size += mi * d
    held = []
    for mi, a in zip(m, lags, strict=True):
        held.append(size if a > 0 else -1)
        size += mi if a > 0 else 0
    return line, held, size


def _decay_rate(F: np.ndarray, dt: float) -> float:
    """``ln ρ(F) / dt`` (inf when ρ is not finite, -inf when it is 0)."""
    rho = _lapack.spectral_radius(F)
    return float("inf") if not np.isfinite(rho) else (np.log(rho) / dt if rho > 0 else -np.inf)


class DelayedLoop:
    """The loop of :func:`delayed_closed_loop` for fixed delays and lags, its structure
    built once: a call only writes the gains in (the guard of one adaptation checks a dozen
    gain pairs with the same estimated delay and lag, and building the map is most of the
    cost of its spectral radius). The map is affine in the gains: the delayed players' K_i
    head their delay lines, the others' enter x's rows through Γ_i (and their lag rows)."""

    def __init__(
        self,
        Phi: np.ndarray,
        Gamma: Sequence[np.ndarray],
        m: Sequence[int],
        delays: Sequence[int],
        dt: float,
        lags: Sequence[float] | None = None,
    ) -> None:
        Phi = np.asarray(Phi, float)
        self.n = n = Phi.shape[0]
        self.dt = float(dt)
        self.delays = [int(d) for d in delays]
        self.lags = [0.0] * len(self.delays) if lags is None else [float(a) for a in lags]
        self.F0 = delayed_closed_loop(
            Phi, Gamma, [np.zeros((mi, n)) for mi in m], self.delays, self.lags
        )
        self.m = [int(mi) for mi in m]
        self.Gamma = [np.asarray(G, float).reshape(n, mi) for G, mi in zip(Gamma, m, strict=True)]
        # where each player's gain is written: its delay line's head, or its lag row
        self._rows, self._held, _ = _layout(n, self.m, self.delays, self.lags)

    def closed_loop(self, K: Sequence[np.ndarray]) -> np.ndarray:
        """The map F for the gains K (the same as :func:`delayed_closed_loop`'s)."""
        n = self.n
        F = self.F0.copy()
        for Ki, G, mi, d, a, row, at in zip(
            K, self.Gamma, self.m, self.delays, self.lags, self._rows, self._held, strict=True
        ):
            Ki = np.asarray(Ki, float).reshape(mi, n)
            if d > 0:  # (the line's head)
                F[row : row + mi, :n] = Ki
                continue
            V = (a - 1.0) * Ki
            F[:n, :n] += G @ V
            if at >= 0:
                F[at : at + mi, :n] = V
        return F

    def abscissa(self, K: Sequence[np.ndarray]) -> float:
        """``ln ρ(F) / dt`` in 1/s, as :func:`delayed_loop_abscissa`."""
        return _decay_rate(self.closed_loop(K), self.dt)
