"""A participant on on/off keys: a relay on a linear law, through the keyboard's ramp.

A person on the arrow keys holds a key while the input they want exceeds a threshold, and the
keyboard (the app's own device, its rates known) ramps the input towards the key's full
scale (:mod:`hitl_app.sim.devices`)::

    c_k = -K x_{k-d} + n_k                               (delay d ticks, remnant n)
    v_k = a v_{k-1} + (1 - a) c_k                        (lag pole a)
    key_k = sign(v_k) if |v_k| > th else 0               (the relay with a dead zone)
    u_k = ramp(u_{k-1}, key_k)                           (full scale F, rise, fall)

No linear law explains such a participant (the input is a sequence of ramps), and a gated
law neither. The relay's output does not change when ``K``, ``n`` and ``th`` are scaled
together, so only ``beta = -K / th`` and the remnant's ``s = std(v's noise) / th`` are
identified, and only they matter to the loop: the fit takes ``th = 1``.

:func:`fit_relay_law` estimates ``(beta, s, d, a)`` from a window of samples (x, u_h): the
keys are read back from u_h through the known ramp (a tick where a release and a reversal
give the same u is an interval observation: not the key of u's sign), and for each delay
and lag of a grid the keys are an *ordered probit* in the lagged, delayed state
``z_k`` (``P(key = +1) = Phi(gamma z - c)``, ``P(-1) = Phi(-gamma z - c)``, ``c = 1 / s``,
``gamma = beta / s``; McCullagh, *Regression models for ordinal data*, JRSS B 1980), whose
log-likelihood is concave: a few Newton steps each. The delay and lag with the largest
likelihood win; :attr:`RelayLaw.fit` is the share of the mean square of u that the fitted
relay's keys, through the ramp, explain (the input replayed from the logged states).
:class:`RelayLoopCost` gives J_g incurred by the loop with such a participant and the
automation ``u_a = -K_a x`` over a known input (one pass of the track), for many automation
gains, participants and remnant realisations at once (one numpy step a tick).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter
from scipy.special import ndtr

__all__ = ["RelayLaw", "RelayLoopCost", "Ramp", "fit_relay_law", "keys_from_input"]


@dataclass(frozen=True)
class Ramp:
    """The keyboard's ramp (:func:`hitl_app.sim.devices.keyboard_ramp`): full scale F, the
    pressing and the releasing rates (input units per s), the tick dt (s)."""

    full_scale: float
    rise_per_s: float
    fall_per_s: float
    dt: float

    def step(self, u: np.ndarray, key: np.ndarray) -> np.ndarray:
        """One tick of the ramp for arrays of outputs ``u`` and held keys ``key``."""
        target = key * self.full_scale
        rate = np.where((key != 0) & (u * key >= 0), self.rise_per_s, self.fall_per_s)
        step = rate * self.dt
        return u + np.clip(target - u, -step, step)


@dataclass(frozen=True)
class RelayLaw:
    """A key-presser's relay law (module docstring), estimated from samples.

    Attributes
    ----------
    beta : (1, n) the wanted input per unit threshold, ``-K / th``
    noise : float, s: std of the lagged remnant of v per unit threshold
    delay : int, d (ticks)
    lag : float, a (0: none)
    fit : float, share of the mean square of u the relay's keys through the ramp explain
    covariance : (n + 1, n + 1) of (beta, s) (the probit's inverse information, by the delta
        method)
    loglik : float, per observation
    pressed : float, share of the ticks with a key held
    samples : int, ticks fitted
    """

    beta: np.ndarray
    noise: float
    delay: int
    lag: float
    fit: float
    covariance: np.ndarray
    loglik: float
    pressed: float
    samples: int


def keys_from_input(u: np.ndarray, ramp: Ramp, tol: float = 1e-6) -> tuple[np.ndarray, ...]:
    """The keys held at ticks 1..T-1 read back from the input ``u`` (T,) through ``ramp``:
    ``(lo, hi, known)``, each (T,): the held key is in ``[lo, hi]`` (lo == hi: known) and
    ``known`` False where no key reproduces the step (not a keyboard's input: left out).
    Tick 0 has no previous input: left out."""
    u = np.asarray(u, float)
    T = u.size
    prev = np.concatenate([[0.0], u[:-1]])
    match = np.stack(
        [np.abs(ramp.step(prev, np.full(T, k)) - u) <= tol * max(1.0, ramp.full_scale)
         for k in (-1, 0, 1)]
    )  # fmt: skip
    match[:, 0] = False
    ok = match.any(0)
    keys = np.array([-1.0, 0.0, 1.0])
    lo = np.where(ok, keys[np.argmax(match, 0)], 0.0)
    hi = np.where(ok, keys[2 - np.argmax(match[::-1], 0)], 0.0)
    # a set of keys that is not an interval ({-1, +1}) cannot occur: the ramp moves apart
    return lo, hi, ok


def _probit(Z, lo, hi, theta0=None, iterations: int = 30):
    """The ordered probit with thresholds +-c on gamma z (module docstring), by scoring
    steps (the information as the scores' outer products) from ``theta0``: (theta = [gamma,
    c], log-likelihood, information); None when it fails. A key in [lo, hi]: +1 is
    ``eta > c``, 0 is ``-c <= eta <= c``, -1 is ``eta < -c`` (eta = gamma z + N(0, 1))."""
    S, n = Z.shape
    low_open = lo <= -1  # no lower bound on the latent
    up_open = hi >= 1  # no upper bound
    sl = np.where(low_open, 0.0, np.where(lo >= 1, 1.0, -1.0))  # the lower bound: sl c - eta
    su = np.where(up_open, 0.0, np.where(hi <= -1, -1.0, 1.0))  # the upper bound: su c - eta
    theta = np.zeros(n + 1) if theta0 is None else np.array(theta0, float)
    theta[-1] = max(theta[-1], 1.0 if theta0 is None else 1e-3)
    sc = np.empty((S, n + 1))
    best = None
    for _ in range(iterations):
        eta = Z @ theta[:n]
        c = theta[-1]
        a = np.where(low_open, -np.inf, sl * c - eta)
        b = np.where(up_open, np.inf, su * c - eta)
        # P = Phi(b) - Phi(a), on the side of the smaller tails
        flip = a > 0
        P = np.where(flip, ndtr(-a) - ndtr(-b), ndtr(b) - ndtr(a))
        P = np.maximum(P, 1e-300)
        ll = float(np.sum(np.log(P)))
        if not np.isfinite(ll):
            return None
        if best is not None and ll < best[1] - 1e-9:  # (a step that lost: halve it)
            theta = 0.5 * (theta + best[0])
            continue
        phi_a = np.exp(-0.5 * np.where(low_open, 0.0, a) ** 2) * ~low_open
        phi_b = np.exp(-0.5 * np.where(up_open, 0.0, b) ** 2) * ~up_open
        ga = -phi_a / (P * np.sqrt(2.0 * np.pi))  # d ll / d a
        gb = phi_b / (P * np.sqrt(2.0 * np.pi))  # d ll / d b
        sc[:, :n] = -(ga + gb)[:, None] * Z
        sc[:, n] = ga * sl + gb * su
        grad = sc.sum(0)
        info = sc.T @ sc + 1e-9 * np.eye(n + 1)
        done = best is not None and ll - best[1] < 1e-7 * S
        best = (theta.copy(), ll, info)
        if done:
            break
        theta = theta + np.linalg.solve(info, grad)
        theta[-1] = max(theta[-1], 1e-3)
    return best


def fit_relay_law(
    x: np.ndarray,
    u: np.ndarray,
    ramp: Ramp,
    *,
    delays: range | list[int],
    lags: list[float],
    warmup: int = 10,
) -> RelayLaw | None:
    """The relay law (module docstring) that best explains the keys behind the input ``u``
    (T,) from the states ``x`` (T, n), over the grid of ``delays`` (ticks) and ``lags``
    (poles). None when the keys cannot be read back (not a keyboard's input: under 90 % of
    the ticks), when fewer than 20 ticks a parameter remain, or no key was pressed."""
    x = np.asarray(x, float)
    u = np.asarray(u, float)
    T, n = x.shape
    lo, hi, ok = keys_from_input(u, ramp)
    if ok.mean() < 0.9 or not np.any(lo != 0) and not np.any(hi != 0):
        return None
    best = None
    warm = None

    def probit(a, d, theta0, iterations):
        z = lfilter([1.0 - a], [1.0, -a], x, axis=0) if a > 0 else x
        use = ok[d:].copy()
        use[:warmup] = False
        res = _probit(z[: T - d][use], lo[d:][use], hi[d:][use], theta0, iterations)
        return None if res is None else (res[1], d, a, res[0], res[2], int(use.sum()))

    # the probit of each delay and lag (warm from the last), then the best polished
    for a in lags:
        for d in delays:
            if T - d - warmup < 20 * (n + 1):
                continue
            res = probit(a, d, warm, 30)
            if res is None:
                continue
            warm = res[3]
            if best is None or res[0] > best[0]:
                best = res
    if best is None:
        return None
    best = probit(best[2], best[1], best[3], 40) or best
    ll, d, a, theta, info, S = best
    gamma, c = theta[:n], theta[-1]
    beta, s = gamma / c, 1.0 / c
    # (beta, s) = (gamma / c, 1 / c): the delta method on the probit's covariance
    Jac = np.zeros((n + 1, n + 1))
    Jac[:n, :n] = np.eye(n) / c
    Jac[:n, n] = -gamma / c**2
    Jac[n, n] = -1.0 / c**2
    cov = Jac @ np.linalg.inv(info) @ Jac.T
    # the input the fitted relay gives, from the logged states, through the ramp
    z = lfilter([1.0 - a], [1.0, -a], x, axis=0) if a > 0 else x
    v = np.concatenate([np.zeros(d), z[: T - d] @ beta])
    key = (v > 1.0).astype(float) - (v < -1.0)
    uh = np.empty(T)
    prev = np.zeros(1)
    for k in range(T):
        prev = ramp.step(prev, key[k : k + 1])
        uh[k] = prev[0]
    tail = slice(warmup + d, T)
    ss = float(u[tail] @ u[tail])
    fit = 1.0 - float(np.sum((u[tail] - uh[tail]) ** 2)) / ss if ss > 0 else float("-inf")
    return RelayLaw(
        beta=beta.reshape(1, n),
        noise=float(s),
        delay=int(d),
        lag=float(a),
        fit=float(fit),
        covariance=cov,
        loglik=float(ll) / S,
        pressed=float(np.mean(key != 0)),
        samples=S,
    )


class RelayLoopCost:
    """J_g incurred over a known input by the sampled loop with a key-presser (module
    docstring, ``th = 1``) and the automation ``u_a = -K_a x``, from rest::

        x_{k+1} = Φ x_k + Γ_h u_k + Γ_a u_a,k + Γ_w w_k
        J = dt Σ_k (x_k' Q x_k + r_h u_k^2 + r_a u_a,k^2)

    Parameters
    ----------
    Phi, Gamma_h, Gamma_a, Gamma_w : the sampled plant (n x n, n, n, n x q)
    w : (N, q) the input over the horizon (one pass of the track)
    Q : (n, n); R : (r_h, r_a)
    ramp : Ramp, the keyboard
    """

    def __init__(self, Phi, Gamma_h, Gamma_a, Gamma_w, w, Q, R, ramp: Ramp) -> None:
        self.Phi = np.asarray(Phi, float)
        self.n = self.Phi.shape[0]
        self.bh = np.asarray(Gamma_h, float).reshape(self.n)
        self.ba = np.asarray(Gamma_a, float).reshape(self.n)
        w = np.asarray(w, float)
        self.f = w @ np.asarray(Gamma_w, float).reshape(self.n, -1).T  # (N, n)
        self.N = self.f.shape[0]
        self.Q = np.asarray(Q, float)
        self.r_h, self.r_a = float(R[0]), float(R[1])
        self.ramp = ramp

    def __call__(self, beta, K_a, delay: int, lag: float, noise=None) -> np.ndarray:
        """J for each of M loops: ``beta`` and ``K_a`` (M, n) or (1, n), the participant's
        ``delay`` (ticks) and ``lag`` pole common to all, ``noise`` (M, N) the remnant n_k
        before the lag, per unit threshold (None: none). A loop that diverges gets inf."""
        n, N = self.n, self.N
        beta = np.atleast_2d(np.asarray(beta, float))
        K_a = np.atleast_2d(np.asarray(K_a, float))
        M = max(beta.shape[0], K_a.shape[0], 1 if noise is None else noise.shape[0])
        beta = np.broadcast_to(beta, (M, n))
        K_a = np.broadcast_to(K_a, (M, n))
        nz = None if noise is None else np.broadcast_to(np.asarray(noise, float), (M, N))
        d, a = int(delay), float(lag)
        # the automation's closed loop, per loop: x_{k+1} = x_k Acl' + Γ_h u_k + f_k
        AclT = np.swapaxes(self.Phi[None] - self.ba[None, :, None] * K_a[:, None, :], 1, 2)
        S = np.zeros((N + d, M, n))  # S[k + d] = x_k; x_k = 0 for k < 0 (from rest)
        x = np.zeros((M, n))
        v = np.zeros(M)
        u = np.zeros(M)
        U = np.empty((N, M))
        F, dt = self.ramp.full_scale, self.ramp.dt
        up, down = self.ramp.rise_per_s * dt, self.ramp.fall_per_s * dt
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(N):
                S[k + d] = x
                c = np.einsum("mn,mn->m", S[k], beta)
                if nz is not None:
                    c += nz[:, k]
                v = a * v + (1.0 - a) * c
                key = (v > 1.0).astype(float) - (v < -1.0)
                rate = np.where((key != 0) & (u * key >= 0), up, down)
                u = u + np.clip(key * F - u, -rate, rate)
                U[k] = u
                x = np.einsum("mn,mnj->mj", x, AclT) + u[:, None] * self.bh + self.f[k]
        X = S[d:]  # (N, M, n)
        Ua = np.einsum("kmn,mn->km", X, K_a)
        J = np.einsum("kmn,nj,kmj->m", X, self.Q, X) + self.r_h * (U * U).sum(0)
        J = (J + self.r_a * (Ua * Ua).sum(0)) * dt
        return np.where(np.isfinite(J), J, np.inf)
