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

_CHUNK = 32  # blocks a chunk of the simulation (its buffer stays small: no page faults)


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
    # bands that gate the same samples (0 and the smallest |x|, say) are one regressor: it
    # is fitted once, so their fits tie exactly and the first (smallest) band wins (the
    # gates are nested: two are the same when they let as many samples through)
    gate = np.abs(x[:, 0])[:, None] >= bands[None, :]  # (T, bands)
    count = gate.sum(0)
    keep = np.concatenate([[True], count[1:] != count[:-1]])
    inv = np.cumsum(keep) - 1  # each band's regressor
    gate = gate[:, keep]
    B = gate.shape[1]
    gx = x.T[:, :, None] * gate[None, :, :]  # (n, T, B)
    # the gated state through each lag, once: the delay is a shift of it (zero start)
    z = np.stack([lfilter([1.0 - a], [1.0, -a], gx, axis=1) if a > 0 else gx for a in lags])
    # the samples each delay fits: the target u_k, k = d .. T-1, sees x_{k-d} (row j = k - d)
    ds = [d for d in delays if T - d - warmup >= 10 * n]
    if not ds:
        return None
    w = np.zeros((len(ds), T))  # 1 where row j of the regressor is fitted at delay d
    uw = np.zeros((len(ds), T))  # the target there
    for r, d in enumerate(ds):
        ok = use[d:].copy()
        ok[:warmup] = False
        w[r, : T - d] = ok
        uw[r, : T - d] = np.where(ok, u[d:], 0.0)
    ss = (uw * uw).sum(1)
    # the normal equations of every lag, delay and band at once: sums over each delay's
    # samples of the products of the regressor's entries (i <= j) and with u
    iu, ju = np.triu_indices(n)
    G = np.empty((len(lags), len(ds), B, n, n))
    prod = np.empty((len(lags), T, B))
    for i, j in zip(iu, ju, strict=True):
        np.multiply(z[:, i], z[:, j], out=prod)
        G[..., i, j] = G[..., j, i] = np.matmul(w, prod)
    h = np.ascontiguousarray(np.moveaxis(np.matmul(uw, z), 1, -1))  # (lags, delays, B, n)
    theta = _solve(G + 1e-12 * np.eye(n), h)  # (nan where singular: that fit is left out)
    rss = ss[None, :, None] - (theta * h).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        fits = (1.0 - rss / ss[None, :, None])[..., inv]  # (lags, delays, bands)
    top = np.argmax(fits, axis=-1)
    ok = np.isfinite(theta).all((-1, -2))
    best = None
    lin_best = -np.inf
    for r, d in enumerate(ds):
        if not ss[r] > 0:
            continue
        for li, a in enumerate(lags):
            if not ok[li, r]:
                continue
            lin_best = max(lin_best, float(fits[li, r, 0]))
            i = int(top[li, r])
            if best is None or fits[li, r, i] > best[0]:
                c = inv[i]
                best = (
                    float(fits[li, r, i]), d, a, float(bands[i]), theta[li, r, c],
                    float(rss[li, r, c]), G[li, r, c], int(w[r].sum()),
                )  # fmt: skip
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
        self.Gw = np.asarray(Gamma_w, float).reshape(self.n, -1)  # (n, q)
        self.w = w.reshape(w.shape[0], -1)  # (N, q)
        self.f = self.w @ self.Gw.T  # (N, n)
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
        (M, N) the command noise n_k (None: none). A loop that diverges gets inf.

        A block of L = max(d, 1) ticks from tick k is one linear map per loop of
        ``z = [x_k, u_{k-1}, c_k .. c_{k+L-1}]`` (the participant's commands over the block
        depend on states before it), and of the block's input, to everything the next block
        and J need (:meth:`_block_maps`), so a block costs one batched vector-matrix
        product and four small element-wise operations, whatever M: the next block's
        commands are gated from its outputs and written beside its ``x_{k+L}, u_{k+L-1}``,
        which makes the next block's z. Loops with the same K_h and K_a (realisations of
        the remnant, bands) share the maps and the input's part."""
        n, N, dt = self.n, self.N, self.dt
        K_h = np.atleast_2d(np.asarray(K_h, float))
        K_a = np.atleast_2d(np.asarray(K_a, float))
        M = max(K_h.shape[0], K_a.shape[0], 1 if noise is None else noise.shape[0])
        K_h = np.ascontiguousarray(np.broadcast_to(K_h, (M, n)))
        K_a = np.ascontiguousarray(np.broadcast_to(K_a, (M, n)))
        band = np.broadcast_to(np.asarray(band, float), (M,))[:, None]
        d = int(delay)
        L = max(d, 1)
        nb = -(-N // L)
        K = n + 1 + L  # z
        # the layout of a block's outputs (columns): -K_h x and x_0 of the states the next
        # block sees, the block's states (through the root of J's weight), the next block's
        # z (x, u, the commands: gated from the first two), the block's inputs (weighted)
        o_s, o_z = 2 * L, 2 * L + L * n
        o_u = o_z + K
        W = o_u + L
        Wf = o_z + n  # (the input's part is 0 from there on, but for u_{k-1})
        # loops with the same K_h and K_a share the maps and the input's part; runs of r
        # consecutive such loops (r the same for all) are one product a block
        keys = np.concatenate([K_h, K_a], 1)
        groups: dict[bytes, int] = {}
        inv = np.array([groups.setdefault(row.tobytes(), len(groups)) for row in keys])
        lead = np.unique(inv, return_index=True)[1]
        Pg, Fg = self._block_maps(K_h[lead], K_a[lead], d, L, float(lag), W)
        starts = np.flatnonzero(np.concatenate([[True], inv[1:] != inv[:-1], [True]]))
        r = int(np.gcd.reduce(np.diff(starts)))
        P = Pg[inv[::r]]  # (M / r, K, W)
        wb = np.zeros((nb * L, self.w.shape[1]))
        wb[:N] = self.w
        wb = wb.reshape(nb, -1)  # each block's input
        nz = None
        if noise is not None:  # (nb + 1, M, L): each block's command noise
            nz = np.zeros((M, (nb + 1) * L))
            nz[:, :N] = np.broadcast_to(noise, (M, N))
            nz = np.ascontiguousarray(nz.reshape(M, nb + 1, L).transpose(1, 0, 2))
        # a chunk of blocks at a time in a small buffer, reused (its row i + 1 the outputs of
        # the chunk's block i, whose z is in row i): the input's part of each block's
        # outputs, then the blocks, then the sums of squares J is; each row's views made once
        C = min(nb, _CHUNK)
        chunk = np.zeros((C + 1, M, W))
        if nz is not None:  # (the states seen before the start are 0)
            chunk[0, :, o_u - L : o_u] = nz[0] * (0.0 >= band)
        rows = [
            (chunk[i].reshape(M // r, r, W)[:, :, o_z:o_u], chunk[i + 1],
             chunk[i + 1][:, L : 2 * L], chunk[i + 1][:, :L], chunk[i + 1][:, o_u - L : o_u])
            for i in range(C)
        ]  # fmt: skip
        sq = np.zeros((M, W))  # the sums of squares of each output (J: some of them)
        buf = np.empty((M // r, r, W))
        out = buf.reshape(M, W)
        seen = np.empty((M, L))
        gate = np.empty((M, L), bool)
        with np.errstate(over="ignore", invalid="ignore"):
            for b0 in range(0, nb, C):
                m = min(nb, b0 + C) - b0
                Y = chunk[1 : m + 1]
                if len(lead) < M:
                    Y[:, :, :Wf] = np.matmul(wb[b0 : b0 + m][None], Fg).transpose(1, 0, 2)[:, inv]
                else:
                    np.matmul(wb[b0 : b0 + m][None], Fg, out=Y[:, :, :Wf].transpose(1, 0, 2))
                Y[:, :, o_z + n] = 0.0
                Y[:, :, o_u:] = 0.0
                if nz is not None:
                    Y[:, :, :L] += nz[b0 + 1 : b0 + m + 1]  # (the next block's)
                for zi, y, g, lin, c in rows[:m]:
                    np.matmul(zi, P, out=buf)
                    y += out
                    np.abs(g, out=seen)
                    np.greater_equal(seen, band, out=gate)
                    np.multiply(lin, gate, out=c)
                if b0 + m == nb:  # (the ticks past N in the last block left out)
                    rem = N - (nb - 1) * L
                    Y[-1, :, o_s + rem * n : o_z] = 0.0
                    Y[-1, :, o_u + rem :] = 0.0
                sq += np.einsum("bmw,bmw->mw", Y, Y)
                chunk[0, :, o_z:o_u] = chunk[m, :, o_z:o_u]  # (the next chunk's first z)
            J = (sq[:, o_s:o_z].sum(1) + sq[:, o_u:].sum(1)) * dt
        return np.where(np.isfinite(J), J, np.inf)

    def _block_maps(self, K_h, K_a, d: int, L: int, a: float, W: int):
        """The block's map P (M, n + 1 + L, W) of ``z`` and the map F (M, L q, W') of its
        input w_k .. w_{k+L-1} to the outputs (:meth:`__call__`'s layout; W' the columns up
        to u_{k+L-1}, where F is 0 on)::

            u_{k+i} = a^{i+1} u_{k-1} + sum_{j<=i} (1 - a) a^{i-j} c_{k+j}
            x_{k+i} = x_k A^i' + sum_{j<i} (Γ_h u_{k+j} + Γ_w w_{k+j}) A^{i-1-j}'  (row vectors)

        J's terms x' (Q + r_a K_a' K_a) x and r_h u^2 are the squares of the states through
        the root of the weight (V sqrt(λ) of its eigenpairs) and of sqrt(r_h) u."""
        n, M = self.n, K_h.shape[0]
        q = self.Gw.shape[1]
        Acl = self.Phi[None] - self.ba[None, :, None] * K_a[:, None, :]  # (M, n, n)
        PT = np.empty((L + 1, M, n, n))  # (A^i)', i = 0 .. L
        PT[0] = np.eye(n)
        for i in range(1, L + 1):
            PT[i] = PT[i - 1] @ np.swapaxes(Acl, -1, -2)
        # the inputs u_k .. u_{k+L-1} as rows of z: u_{k-1} and the commands c
        K = n + 1 + L
        i, j = np.arange(L + 1)[:, None], np.arange(L)[None, :]  # x_{k+i}, u_{k+j} or c_{k+j}
        Mu = np.zeros((K, L))
        Mu[n] = a ** (j[0] + 1.0)
        Mu[n + 1 :] = np.where(j.T <= j, (1.0 - a) * a ** np.abs(j - j.T), 0.0)
        # the states x_{k+i}, i = 0 .. L, as rows of z and of the input's block: the input
        # of tick k + j < k + i reaches x_{k+i} through (A^{i-1-j})'
        late = np.clip(i - 1 - j, 0, None)
        on = (j < i)[:, :, None, None]
        bhA = np.where(on, np.einsum("k,imkl->iml", self.bh, PT)[late], 0.0)  # (L+1, L, M, n)
        GwA = np.where(on[..., None], np.einsum("kq,imkl->imql", self.Gw, PT)[late], 0.0)
        Xz = np.einsum("zj,ijmn->mzin", Mu, bhA)
        Xz[:, :n] += PT.transpose(1, 2, 0, 3)
        Xw = GwA.transpose(2, 1, 3, 0, 4).reshape(M, L * q, L + 1, n)
        Qm = self.Q[None] + self.r_a * K_a[:, :, None] * K_a[:, None, :]
        lam, V = np.linalg.eigh(0.5 * (Qm + np.swapaxes(Qm, -1, -2)))
        root = V * np.sqrt(np.maximum(lam, 0.0))[:, None, :]  # x' Qm x = |x root|^2
        seen = L - d + np.arange(L)  # the states the next block's commands see
        o_s, o_z = 2 * L, 2 * L + L * n
        P = np.zeros((M, K, W))
        F = np.zeros((M, L * q, o_z + n))
        for out, X in ((P, Xz), (F, Xw)):
            out[:, :, :L] = -np.einsum("mzin,mn->mzi", X[:, :, seen], K_h)
            out[:, :, L:o_s] = X[:, :, seen, 0]
            out[:, :, o_s:o_z] = np.einsum("mzin,mnj->mzij", X[:, :, :L], root).reshape(
                M, -1, L * n
            )
            out[:, :, o_z : o_z + n] = X[:, :, L]
        P[:, :, o_z + n] = Mu[:, L - 1]
        P[:, :, o_z + K :] = np.sqrt(self.r_h) * Mu
        return P, F


def _solve(G, h):
    """theta with G theta = h for each of a stack of systems; nan where G is singular."""
    try:
        return np.linalg.solve(G, h[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.full(h.shape, np.nan)
        for idx in np.ndindex(h.shape[:-1]):
            try:
                out[idx] = np.linalg.solve(G[idx], h[idx])
            except np.linalg.LinAlgError:
                pass
        return out
