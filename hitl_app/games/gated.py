"""A participant with a dead band: its law estimated from samples, and its loop simulated.

A person who leaves the tip alone while its deviation looks small acts on a *gated* linear
law, no linear law (Gelb and Vander Velde, *Multiple-input describing functions*, 1968: the
dead zone's equivalent gain depends on the signal's amplitude, so a design that changes the
amplitude changes the participant)::

    c_k = -K x_{k-d} + n_k   if |x_{k-d,0}| >= b,   else 0       (delay d ticks, band b)
    u_k = a u_{k-1} + (1 - a) c_k                                 (lag pole a)

A least-squares linear law fits such a participant poorly (the quasi-linear describing
function: most of the input left unexplained), and a design against it (a rescaled K) points
the wrong way: on this plant the describing function favours a lower automation gain on the
heading, the gated loop a higher one.

:func:`fit_gated_law` estimates ``(K, b, d, a)`` from a window of samples: for each delay,
lag and band of a grid the law is linear in K (the regressor is the gated, delayed state
through the lag), so each is one least-squares fit, and the one that explains most of the
mean square of u wins; the band ``b = 0`` is the plain linear law, so the fit says what the
band explains beyond it. :class:`GatedLoopCost` gives J_g incurred by the loop with such a
participant over a known input (one pass of the track), for many automation gains and
participants at once: the state is advanced a block of ``d`` ticks at a time (the
participant's inputs over a block depend on states before it), so the Python overhead is
per block, not per tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

__all__ = ["GatedLaw", "GatedLoopCost", "fit_gated_law"]


@dataclass(frozen=True)
class GatedLaw:
    """A participant's gated linear law (module docstring), estimated from samples.

    Attributes
    ----------
    K : (1, n) the gain outside the band
    band : float, b (the state's first entry, m); 0: a plain linear law
    delay : int, d (ticks)
    lag : float, a (0: none)
    fit : float, share of the mean square of u the law explains
    fit_linear : float, the same for the best plain linear law (b = 0)
    noise_std : float, std of a white command noise n that would leave the residual
    covariance : (n, n) of K (residual variance times the inverse normal matrix)
    inside : float, share of the samples inside the band
    samples : int, samples fitted
    """

    K: np.ndarray
    band: float
    delay: int
    lag: float
    fit: float
    fit_linear: float
    noise_std: float
    covariance: np.ndarray
    inside: float
    samples: int


def fit_gated_law(
    x: np.ndarray,
    u: np.ndarray,
    use: np.ndarray | None = None,
    *,
    delays: range | list[int],
    lags: list[float],
    band_quantiles: np.ndarray | None = None,
    warmup: int = 10,
) -> GatedLaw | None:
    """The gated law (module docstring) that explains most of ``u`` (shape (T,)) from the
    states ``x`` (shape (T, n)), over the grid of ``delays`` (ticks), ``lags`` (poles) and
    bands (the ``band_quantiles`` of |x[:, 0]| in the window, 0 included: the linear law).
    Samples with ``use`` False (the device's end stop) are left out of the fit, not of the
    filters; the first ``warmup`` ticks of each filter too. None when fewer samples than
    ten times the gain's entries remain or u is all zero."""
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    T, n = x.shape
    use = np.ones(T, bool) if use is None else np.asarray(use, bool)
    qs = np.arange(0.0, 0.81, 0.05) if band_quantiles is None else np.asarray(band_quantiles)
    bands = np.unique(np.concatenate([[0.0], np.quantile(np.abs(x[:, 0]), qs)]))
    B = len(bands)
    gate = np.abs(x[:, 0])[:, None] >= bands[None, :]  # (T, B)
    gx = (gate[:, :, None] * x[:, None, :]).reshape(T, B * n)
    # the gated state through each lag, once: the delay is a shift of it (zero start)
    filtered = [lfilter([1.0 - a], [1.0, -a], gx, axis=0) if a > 0 else gx for a in lags]
    best = None
    lin_best = -np.inf
    eye = 1e-12 * np.eye(n)[None]
    for d in delays:
        if T - d - warmup < 10 * n:
            continue
        ok = use[d:].copy()  # (the target u_k, k = d .. T-1, sees x_{k-d})
        ok[:warmup] = False
        y = u[d:][ok]
        ss = float(y @ y)
        if not ss > 0:
            continue
        for a, z in zip(lags, filtered, strict=True):
            Z = z[: T - d][ok].reshape(-1, B, n).transpose(1, 0, 2)  # (B, S, n)
            Zt = Z.transpose(0, 2, 1)
            G = Zt @ Z
            h = (Zt @ y[None, :, None])[..., 0]
            try:
                theta = np.linalg.solve(G + eye, h[..., None])[..., 0]
            except np.linalg.LinAlgError:
                continue
            rss = ss - (theta * h).sum(1)
            fit = 1.0 - rss / ss
            lin_best = max(lin_best, float(fit[0]))
            i = int(np.argmax(fit))
            if best is None or fit[i] > best[0]:
                best = (float(fit[i]), d, a, float(bands[i]), theta[i], float(rss[i]), G[i], y.size)
    if best is None:
        return None
    fit, d, a, b, theta, rss, G, S = best
    sigma2 = max(rss, 0.0) / max(S - n, 1)
    inside = float(np.mean(np.abs(x[: T - d, 0]) < b)) if b > 0 else 0.0
    # the residual is the command noise through the lag, outside the band only
    outside = max(1.0 - inside, 1e-3)
    noise = float(np.sqrt(sigma2 / outside * ((1.0 + a) / (1.0 - a) if a > 0 else 1.0)))
    return GatedLaw(
        K=-theta.reshape(1, n),  # (u = -K z)
        band=b,
        delay=int(d),
        lag=float(a),
        fit=fit,
        fit_linear=lin_best,
        noise_std=noise,
        covariance=sigma2 * np.linalg.inv(G + 1e-12 * np.eye(n)),
        inside=inside,
        samples=int(S),
    )


class GatedLoopCost:
    """J_g incurred over a known input by the sampled loop with a gated participant
    (module docstring) and the automation ``u_a = -K_a x``, from rest::

        x_{k+1} = Φ x_k + Γ_h u_k + Γ_a u_a,k + Γ_w w_k
        J = dt Σ_k (x_k' Q x_k + r_h u_k^2 + r_a u_a,k^2)

    Parameters
    ----------
    Phi, Gamma_h, Gamma_a, Gamma_w : the sampled plant (n x n, n, n, n x q)
    w : (N, q) the input over the horizon (one pass of the track)
    Q : (n, n); R : (r_h, r_a)
    dt : float
    """

    def __init__(self, Phi, Gamma_h, Gamma_a, Gamma_w, w, Q, R, dt) -> None:
        self.Phi = np.asarray(Phi, float)
        self.n = self.Phi.shape[0]
        self.bh = np.asarray(Gamma_h, float).reshape(self.n)
        self.ba = np.asarray(Gamma_a, float).reshape(self.n)
        w = np.asarray(w, float)
        self.f = w @ np.asarray(Gamma_w, float).reshape(self.n, -1).T  # (N, n)
        self.N = self.f.shape[0]
        self.Q = np.asarray(Q, float)
        self.r_h, self.r_a = float(R[0]), float(R[1])
        self.dt = float(dt)

    def __call__(
        self,
        K_h: np.ndarray,
        K_a: np.ndarray,
        band,
        delay: int,
        lag: float,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """J for each of M loops: ``K_h`` and ``K_a`` (M, n) or (1, n), ``band`` (M,) or a
        float, the participant's ``delay`` (ticks) and ``lag`` pole common to all, ``noise``
        (M, N) the command noise n_k (None: none). A loop that diverges gets inf."""
        n, N, dt = self.n, self.N, self.dt
        K_h = np.atleast_2d(np.asarray(K_h, float))
        K_a = np.atleast_2d(np.asarray(K_a, float))
        M = max(K_h.shape[0], K_a.shape[0], 1 if noise is None else noise.shape[0])
        K_h = np.ascontiguousarray(np.broadcast_to(K_h, (M, n)))
        K_a = np.ascontiguousarray(np.broadcast_to(K_a, (M, n)))
        band = np.broadcast_to(np.asarray(band, float), (M,))
        d = int(delay)
        L = max(d, 1)  # the block: the participant's inputs over it depend on earlier states
        nb = -(-N // L)
        a = float(lag)
        # the automation's closed loop and its powers, per loop
        Acl = self.Phi[None] - self.ba[None, :, None] * K_a[:, None, :]  # (M, n, n)
        P = np.empty((L + 1, M, n, n))
        P[0] = np.eye(n)
        for i in range(1, L + 1):
            P[i] = Acl @ P[i - 1]
        PT = np.swapaxes(P, -1, -2)  # (A^i)' for row vectors
        # x_{k+1+i} = x_k A^{i+1}' + sum_{j<=i} (Γ_h u_{k+j} + f_{k+j}) A^{i-j}'
        Px = np.concatenate([PT[i + 1] for i in range(L)], axis=2)  # (M, n, L n)
        Pf = np.zeros((M, L * n, L * n))
        for i in range(L):
            for j in range(i + 1):
                Pf[:, j * n : (j + 1) * n, i * n : (i + 1) * n] = PT[i - j]
        Pu = _pu(self.bh, Pf, M, L, n)  # (M, L, L n)
        f = np.zeros((nb * L, n))
        f[:N] = self.f
        Ff = np.matmul(f.reshape(nb, L * n)[None], Pf)  # (M, nb, L n)
        lmat = np.zeros((L, L))
        for i in range(L):
            for j in range(i + 1):
                lmat[j, i] = (1.0 - a) * a ** (i - j)
        apow = a ** np.arange(1, L + 1)
        S = np.zeros((M, nb * L + d + 1, n))  # S[:, t + d] = x_t (x_t = 0 for t < 0)
        U = np.zeros((M, nb * L))
        nz = None
        if noise is not None:
            nz = np.zeros((M, nb * L))
            nz[:, :N] = np.broadcast_to(noise, (M, N))
        x = np.zeros((M, n))
        v = np.zeros(M)
        Kb = -K_h[:, None, :]
        # [x_k, u_k .. u_{k+L-1}] -> x_{k+1} .. x_{k+L}: one map per loop
        Pxu = np.concatenate([Px, Pu], axis=1)  # (M, n + L, L n)
        xu = np.zeros((M, n + L, 1))
        with np.errstate(over="ignore", invalid="ignore"):
            for blk in range(nb):
                k = blk * L
                seen = S[:, k : k + L]  # x_{k-d} .. x_{k-d+L-1}
                c = (seen * Kb).sum(2)
                if nz is not None:
                    c += nz[:, k : k + L]
                c *= np.abs(seen[:, :, 0]) >= band[:, None]
                vb = c @ lmat
                vb += v[:, None] * apow
                U[:, k : k + L] = vb
                xu[:, :n, 0] = x
                xu[:, n:, 0] = vb
                xb = (xu * Pxu).sum(1) + Ff[:, blk]
                xb = xb.reshape(M, L, n)
                S[:, k + d + 1 : k + d + 1 + L] = xb
                x, v = xb[:, -1], vb[:, -1]
        X = S[:, d : d + N]
        Ua = X @ K_a[:, :, None]
        Uh = U[:, :N]
        J = ((X @ self.Q) * X).sum((1, 2)) + self.r_h * (Uh * Uh).sum(1)
        J = (J + self.r_a * (Ua * Ua).sum((1, 2))) * dt
        return np.where(np.isfinite(J), J, np.inf)


def _pu(bh, Pf, M, L, n):
    """The input's block map: row j, block i: Γ_h' (A^{i-j})' for j <= i."""
    Pu = np.zeros((M, L, L * n))
    for j in range(L):
        Pu[:, j] = np.einsum("k,mkl->ml", bh, Pf[:, j * n : (j + 1) * n])
    return Pu
