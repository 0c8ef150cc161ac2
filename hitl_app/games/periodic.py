"""The cost a sampled loop incurs over one period of a known periodic input.

The design minimises the paper's ``J_g = x0' P_g x0``: the cost of the loop's free response
from one initial state. What a trial incurs is the loop driven by the track, the known
exogenous input ``w`` (reference steps and curvature), and the two need not agree: with the
inputs weighted up, a design that lowers ``x0' P_g x0`` can raise the cost incurred on the
track. This module gives the second exactly, for the loop of
:mod:`hitl_app.games.delayed` (players ``i`` with gains ``K_i``, delays ``d_i`` ticks and
lag poles ``a_i``) driven by ``x_{k+1} = Φ x_k + Σ_i Γ_i u_i,k + Γ_w w_k``.

With ``w`` periodic of period ``N`` ticks (one pass over the track) and the loop stable, the
steady state is periodic too, and at the DFT frequencies ``z_f = e^{2π j f / N}``::

    h_i(z) = (1 - a_i) z^{-d_i} / (1 - a_i z^{-1})        (u_i = -h_i(z) K_i x)
    X_f    = (z_f I - Φ + Σ_i h_i(z_f) Γ_i K_i)^{-1} Γ_w W_f
    J      = dt / N Σ_f c_f (X_f^H Q X_f + Σ_i r_i |h_i(z_f) K_i X_f|^2)

(Parseval, ``c_f`` the one-sided weights of a real signal): the sum over one period of
``(x' Q x + Σ_i r_i u_i^2) dt``, the same sum the incurred J_g takes over a trial. The
delay costs nothing extra (no augmented state), and a call needs no n x n solve
(:class:`PeriodicLoopCost`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PeriodicLoopCost"]


class PeriodicLoopCost:
    """The cost over one period of a known periodic input ``w`` (shape ``(N, q)``) of the
    loop with player gains ``K_i``, delays and lags (module docstring), as a function of
    those gains: ``cost(K, delays, lags)``.

    The input's spectrum and everything that does not depend on the gains is computed once.
    Each call is then a rank-p correction (p players, Woodbury) of a fixed *base* loop
    ``z I - Φ + Σ_i Γ_i K0_i``, with ``K0`` any gains that make the base loop stable (the
    controller takes the LQR of both inputs); ``z I - Φ`` itself is singular at z = 1 for a
    plant with an integrator. The cost per call is O(F p^2 n) for the F <= N/2 + 1
    frequencies the input reaches, no n x n solve.

    Parameters
    ----------
    Phi, Gamma : the sampled plant ``x_{k+1} = Φ x_k + Σ_i Γ_i u_i,k + Γ_w w_k`` (Γ_i, n x 1)
    Gamma_w : ndarray (n, q)
    w : ndarray (N, q)
        One period of the input, ``N >= 2`` ticks.
    Q : ndarray (n, n); R : one weight per player
        The stage cost ``(x' Q x + Σ_i R_i u_i^2) dt``.
    dt : float
        The tick, s.
    K0 : one (1, n) gain per player
        A base loop, stable without delays or lags.
    rtol : float
        Frequencies whose input power is below ``rtol`` of the largest are left out.
    """

    def __init__(self, Phi, Gamma, Gamma_w, w, Q, R, dt, K0, *, rtol: float = 1e-15) -> None:
        Phi = np.asarray(Phi, float)
        n = Phi.shape[0]
        w = np.asarray(w, float)
        w = w[:, None] if w.ndim == 1 else w
        Gamma_w = np.asarray(Gamma_w, float).reshape(n, -1)
        if w.ndim != 2 or w.shape[0] < 2 or Gamma_w.shape[1] != w.shape[1]:
            raise ValueError(
                f"w must be (N >= 2, q) for Gamma_w of {Gamma_w.shape[1]} inputs, got {w.shape}"
            )
        if not (np.isfinite(w).all() and np.isfinite(Gamma_w).all()):
            raise ValueError("the periodic input has non-finite values")
        G = np.hstack([np.asarray(g, float).reshape(n, 1) for g in Gamma])  # (n, p)
        K0 = np.vstack([np.asarray(k, float).reshape(1, n) for k in K0])  # (p, n)
        if G.shape[1] != K0.shape[0] or len(R) != K0.shape[0]:
            raise ValueError("Gamma, R and K0 need one entry per player")
        N = w.shape[0]
        self.n, self.p, self.N, self.dt = n, G.shape[1], N, float(dt)
        c = np.full(N // 2 + 1, 2.0)
        c[0] = 1.0
        if N % 2 == 0:
            c[-1] = 1.0
        rhs = np.fft.rfft(w, axis=0) @ Gamma_w.T  # (F, n): Γ_w W_f
        # the frequencies the input reaches (an input that repeats within the period, as two
        # equal laps do, has every other bin empty): the others add exactly nothing
        power = np.sum(np.abs(rhs) ** 2, axis=1)
        keep = power > rtol * float(power.max()) if power.max() > 0 else power > 0
        rhs = rhs[keep]
        self.z = np.exp(2j * np.pi * np.flatnonzero(keep) / N)
        F = self.z.size
        self.weights = c[keep] / N
        self._weights2 = np.repeat(self.weights, 2)  # for interleaved (re, im) pairs
        base = self.z[:, None, None] * np.eye(n) - (Phi - G @ K0)[None]
        self.K0 = K0
        # base^-1 Γ_w W_f and base^-1 G at every frequency, once; stored frequency-last so a
        # call is a few elementwise operations on length-F arrays
        cols = np.concatenate([rhs[:, :, None], np.broadcast_to(G, (F, n, self.p))], axis=2)
        sol = np.linalg.solve(base, cols)  # (F, n, 1 + p)
        self.Y = np.ascontiguousarray(sol[:, :, 0].T)  # (n, F)
        self.Z = np.ascontiguousarray(sol[:, :, 1:].transpose(1, 2, 0))  # (n, p, F)
        self._Z_flat = self.Z.reshape(n, -1)  # (n, p F): K Z as one matrix product
        self.K0Z = (K0 @ self._Z_flat).reshape(self.p, self.p, F)  # (p, p, F)
        self.K0Y = K0 @ self.Y  # (p, F)
        self.Q = np.asarray(Q, float)
        self.R = np.asarray(R, float)
        self._delays: dict[int, np.ndarray] = {}
        self._transfers: dict[tuple, np.ndarray] = {}

    def _delay(self, d: int) -> np.ndarray:
        """z^-d at the frequencies (cached: the delays are a few ticks)."""
        if d not in self._delays:
            self._delays[d] = self.z ** (-d)
        return self._delays[d]

    def __call__(self, K, delays, lags=None) -> float:
        """``sum over one period of (x' Q x + Σ_i R_i u_i^2) dt`` in the periodic steady
        state of the loop with gains ``K`` (one (1, n) per player), ``delays`` (ticks) and
        lag poles ``lags``. The loop must be stable (check it with
        :func:`~hitl_app.games.delayed_loop_abscissa`): an unstable loop has no steady state."""
        return self.costs(K, delays, lags, [(self.Q, self.R)])[0]

    def costs(self, K, delays, lags, weights) -> list[float]:
        """The cost of :meth:`__call__` for each ``(Q, R)`` of ``weights`` (an (n, n)
        symmetric Q and one R per player), from the one periodic response of the loop: its
        second moments ``Σ_f w_f x_f x_f^H`` and ``Σ_f w_f |u_i,f|^2`` once, each cost a
        weighted sum of them."""
        X, U = self._response(K, delays, lags)
        # as real arrays of interleaved (re, im): Re(x_j conj(x_k)) = re_j re_k + im_j im_k
        Xv, Uv = X.view(float), U.view(float)
        Sxx = (Xv * self._weights2) @ Xv.T  # (n, n): the sum's real part (Q is symmetric)
        Suu = (Uv * Uv) @ self._weights2  # (p,)
        return [
            float(self.dt * (np.sum(np.asarray(Q, float) * Sxx) + np.asarray(R, float) @ Suu))
            for Q, R in weights
        ]

    def _response(self, K, delays, lags):
        """The periodic steady state at the frequencies: x (n, F) and u (p, F)."""
        n, p = self.n, self.p
        lags = [0.0] * p if lags is None else lags
        Ks = np.asarray(K, float).reshape(-1, n)
        if Ks.shape[0] != p or len(delays) != p or len(lags) != p:
            raise ValueError(f"K, delays and lags need one entry per player ({p})")
        h = self._transfer(tuple(int(d) for d in delays), tuple(float(a) for a in lags))
        # M = base + G D(z), the rows of D(z) = h_i(z) K_i - K0_i; Woodbury:
        # X = Y - Z (I + D Z)^-1 D Y with S = I + D Z (p x p) and r = D Y per frequency
        # (a real gain times a complex array: one real product on its (re, im) pairs)
        S = h[:, None, :] * _times(Ks, self._Z_flat).reshape(p, p, -1) - self.K0Z
        r = h * _times(Ks, self.Y) - self.K0Y
        if p == 2:  # the shared-control case: the 2 x 2 inverse in closed form
            a, b, c, d = S[0, 0] + 1.0, S[0, 1], S[1, 0], S[1, 1] + 1.0
            inv_det = 1.0 / (a * d - b * c)
            y0 = (d * r[0] - b * r[1]) * inv_det
            y1 = (a * r[1] - c * r[0]) * inv_det
            Z = self.Z
            X = self.Y - Z[:, 0] * y0 - Z[:, 1] * y1
        else:
            S[range(p), range(p)] += 1.0
            y = np.linalg.solve(S.transpose(2, 0, 1), r.T[:, :, None])[:, :, 0].T
            X = self.Y - np.einsum("npf,pf->nf", self.Z, y)
        return X, h * _times(Ks, X)  # (p, F): u_i = -h_i K_i x

    def _transfer(self, delays: tuple, lags: tuple) -> np.ndarray:
        """h_i(z) of every player, z^-d_i through the lag (cached: a few delays and lags)."""
        h = self._transfers.get((delays, lags))
        if h is None:
            z = self.z
            h = np.empty((self.p, z.size), complex)
            for i, (d, a) in enumerate(zip(delays, lags, strict=True)):
                h[i] = self._delay(d)
                if a:
                    h[i] *= (1.0 - a) * z / (z - a)
            h.flags.writeable = False
            self._transfers[(delays, lags)] = h
        return h


def _times(K: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """The real matrix K times the complex matrix Z (C-contiguous), as one real product."""
    return np.ascontiguousarray(K @ Z.view(float)).view(complex)
