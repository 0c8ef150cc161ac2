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


class FilteredDelayLines:
    """The last ``max_delay + 2`` lag-filtered states, one delay line per lag pole.

    For each lag pole ``a`` the line holds ``f_k = a f_{k-1} + (1 - a) x_k``, newest first.
    It is a ring: after :meth:`push` returned ``h``, slot ``h`` holds the newest ``f_k``,
    slot ``h + 1`` the one before, and so on. Each line is stored twice in a row, so every
    window of ``max_delay + 2`` slots from any head is contiguous: :attr:`flat` shows all
    lines as the rows of one ``(lags * 2 (max_delay + 2), n)`` array, and ``f_{k-d}`` of
    lag ``i`` is row ``row(i, d) + h`` (``f_{k-d-1}`` the row after it).
    """

    def __init__(self, lags: np.ndarray, max_delay: int, n: int) -> None:
        self.length = int(max_delay) + 2  # slots per line
        self._F = np.zeros((len(lags), 2 * self.length, int(n)))
        self.flat = self._F.reshape(-1, int(n))  # a view of _F
        self.head = 0
        self.filled = 0  # states pushed so far
        self._keep = np.asarray(lags, float)[:, None].copy()
        self._take = (1.0 - np.asarray(lags, float))[:, None]

    def row(self, lag_index: np.ndarray | int, delay: np.ndarray | int) -> np.ndarray | int:
        """The row of :attr:`flat` of ``f_{k-delay}`` under lag ``lag_index`` at head 0."""
        return lag_index * 2 * self.length + delay

    def push(self, x: np.ndarray) -> int:
        """Filter the state ``x`` (n) into every line as the newest slot; returns the head."""
        n = self.length
        h = self.head = (self.head - 1) % n
        newest = self._keep * self._F[:, h + 1] + self._take * x
        self._F[:, h] = newest
        self._F[:, h + n] = newest
        self.filled += 1
        return h


def _check_bank(
    max_delay, lags, remnant_poles, remnant_margin, forgetting, selection_forgetting, p0, max_trace
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The :class:`DelayedGainEstimator`'s arguments checked; its lags and remnant poles."""
    if max_delay < 0:
        raise ShapeError(f"max_delay must be >= 0 ticks, got {max_delay}")
    if not (0.0 < forgetting <= 1.0 and 0.0 < selection_forgetting <= 1.0):
        raise ShapeError(
            f"forgetting factors must be in (0, 1], got {forgetting}, {selection_forgetting}"
        )
    if not (p0 > 0 and max_trace > 0):
        raise ShapeError("initial_covariance and max_trace must be positive")
    lags = tuple(float(a) for a in lags)
    poles = tuple(float(r) for r in remnant_poles)
    for name, v in (("lags", lags), ("remnant_poles", poles)):
        if not v or not all(0.0 <= a < 1.0 for a in v):
            raise ShapeError(f"{name} must be poles in [0, 1), got {v}")
    if not 0.0 < remnant_margin <= 1.0:
        raise ShapeError(f"remnant_margin must be in (0, 1], got {remnant_margin}")
    return lags, poles


class DelayedGainEstimator:
    """The gain of a player who sees the state late, acts slowly and is coloured-noisy.

    A bank of recursive least-squares estimates (the update of :func:`rls_update`, run for
    all members at once), one for each candidate delay ``d = 0 .. max_delay`` ticks,
    first-order lag pole ``a`` in ``lags`` and remnant pole ``r`` in ``remnant_poles``
    (each ``e^(-dt/T)``, 0 for none), of the player ::

        u_k = -K f_{k-d} + n_k,   f_k = a f_{k-1} + (1 - a) x_k,   n_k = r n_{k-1} + e_k

    which is exact for ``u = lag(-K x(t - d dt) + remnant)`` (the lag commutes with the
    constant gain). Each member regresses the prewhitened input on the prewhitened regressor
    (generalised least squares: a coloured remnant in a closed loop is correlated with the
    state and biases plain least squares)::

        u_k - r u_{k-1} = -K (f_{k-d} - r f_{k-d-1}) + e_k

    The member in force is chosen in two steps, with exponentially weighted sums
    (``μ`` the ``selection_forgetting``, slower than the gain's: a person's delay changes
    less than their gain): the delay and lag whose gain best explains ``u``, the smallest
    ``S = Σ_l μ^(k-l) |u_l + K f_{l-d}|^2`` over their remnant poles; then, of those, the
    remnant pole with the smallest innovation ``Σ_l μ^(k-l) |e_l|^2`` (a coloured one only
    by a margin). (A remnant pole alone
    would also predict a lagged player's input well, and take the lag's place.) Regressing
    on the wrong delay biases the gain (the paper's estimator, d = 0 with no lag and white
    noise, fits a delayed person badly and identifies a cost they do not have).

    Samples can be left out (:meth:`update` with ``use=False``): a device at its end stop
    reports the stop, not the person's intent, so such samples would bias every row. The
    state still enters the delay line.

    Goodness of fit, over the gain's forgetting window ``λ``: :attr:`fit` is
    ``1 - Σ λ^(k-l) |u_l + K f_{l-d}|^2 / Σ λ^(k-l) |u_l|^2`` for the member in force, the
    share of the mean square of ``u`` that the gain accounts for (1 for a perfect linear
    player, 0 or less for one it cannot explain; the remnant model does not count).
    :meth:`covariance` is ``σ^2 P``, the covariance of each row of the estimate, with
    ``σ^2`` the weighted mean squared innovation.

    Parameters
    ----------
    n, m : int
        State and input dimensions.
    max_delay : int
        The largest candidate delay, ticks (0 with ``lags = remnant_poles = (0,)``: the
        plain estimator).
    lags, remnant_poles : sequence of float, optional
        Candidate poles in [0, 1) (default ``(0.0,)``: none).
    forgetting, initial_covariance, max_trace, min_excitation, K0
        As :class:`RecursiveLeastSquares`, for every member.
    selection_forgetting : float
        ``μ`` in (0, 1] for the members' selection (default 0.998: about 20 s at 25 Hz).
    remnant_margin : float
        A coloured remnant is taken only when its innovation is below this share of the
        white remnant's (default 0.7): a change of the player's gain leaves a coloured
        tracking error for a few seconds, which a truly coloured remnant beats by far (an
        AR(1) remnant of pole r has (1 - r^2) of its variance as innovation).
    """

    def __init__(
        self,
        n: int,
        m: int,
        *,
        max_delay: int,
        lags: tuple[float, ...] | list[float] = (0.0,),
        remnant_poles: tuple[float, ...] | list[float] = (0.0,),
        remnant_margin: float = 0.7,
        forgetting: float = 0.985,
        selection_forgetting: float = 0.998,
        initial_covariance: float = 100.0,
        max_trace: float = 1e4,
        min_excitation: float = 1e-12,
        K0: np.ndarray | None = None,
    ) -> None:
        lags, poles = _check_bank(
            max_delay, lags, remnant_poles, remnant_margin, forgetting, selection_forgetting,
            initial_covariance, max_trace,
        )  # fmt: skip
        self.n, self.m = int(n), int(m)
        self.max_delay = D = int(max_delay)
        self.lags = np.array(lags)
        self.remnant_poles = np.array(poles)
        self.remnant_margin = float(remnant_margin)
        L, C = len(lags), len(poles)
        self._shape = (L, D + 1, C)  # member index: (lag, delay, remnant pole)
        M = L * C * (D + 1)
        self.forgetting = float(forgetting)
        self.selection_forgetting = float(selection_forgetting)
        self.max_trace = float(max_trace)
        self.min_excitation = float(min_excitation)
        K = np.zeros((self.m, self.n)) if K0 is None else np.array(K0, float).reshape(m, n)
        p0 = min(float(initial_covariance), self.max_trace / self.n)
        self._K = np.repeat(K[None], M, axis=0)  # (M, m, n)
        self._P = np.repeat((p0 * np.eye(self.n))[None], M, axis=0)  # (M, n, n)
        self._lines = FilteredDelayLines(self.lags, D, self.n)
        self._Z = np.empty((M, 2, self.n))  # the steady state's [φ, f] per member
        self._rho = np.broadcast_to(self.remnant_poles[None, None, :], self._shape).reshape(-1)
        self._rho_col = self._rho[:, None].copy()
        # the innovation a coloured remnant must beat, relative to the white one's
        self._remnant_margins = np.where(self.remnant_poles > 0, self.remnant_margin, 1.0)
        self._all_started = False
        self._delays = np.broadcast_to(np.arange(D + 1)[None, :, None], self._shape).reshape(-1)
        lag_of = np.broadcast_to(np.arange(L)[:, None, None], self._shape).reshape(-1)
        self._row = self._lines.row(lag_of, self._delays)  # member -> row of the lines at head 0
        self._u_prev: np.ndarray | None = None  # the last sample's u, if it was used
        self._long = np.zeros((M, 2))  # [Σ μ^(k-l) |e_l|^2, S]
        self._short = np.zeros((M, 2))  # [Σ λ^(k-l) |e_l|^2, Σ λ^(k-l) |u_l + K f_{l-d}|^2]
        self._es_sign = np.array([-1.0, 1.0])  # e = -y - K φ, s = u + K f
        self._uu = 0.0  # Σ λ^(k-l) |u_l|^2
        self._uu_sel = 0.0  # Σ μ^(k-l) |u_l|^2
        self._w = 0.0  # Σ λ^(k-l)
        self.updates = np.zeros(M, int)
        self.member = 0
        self._where = (0, 0, 0)  # the member in force as (lag, delay, remnant pole) indices
        self._p0 = p0
        self._trace_bound = p0 * self.n  # >= the largest trace(P) of the bank
        self.used = 0
        self.left_out = 0
        self.unexplained = float("nan")  # |u + K f| of the last sample, member in force

    def update(self, x: np.ndarray, u: np.ndarray | float, *, use: bool = True) -> bool:
        """Push the state into the delay lines and, with ``use``, fold in the sample (x, u)
        for every member; returns whether the member in force was updated."""
        x = np.asarray(x, float).reshape(-1)
        u = np.asarray(u, float).reshape(-1)
        if x.shape != (self.n,) or u.shape != (self.m,):
            raise ShapeError(
                f"x must have {self.n} and u {self.m} entries, got {x.shape}, {u.shape}"
            )
        if not math.isfinite(float(x.sum())):
            self.left_out += 1  # a non-finite state never enters the delay lines
            self._u_prev = None
            return False
        lines = self._lines
        h = lines.push(x)
        u_prev, self._u_prev = self._u_prev, None
        if not use or not math.isfinite(float(u.sum())):
            self.left_out += 1
            return False
        self._u_prev = u
        self.used += 1
        lam, mu = self.forgetting, self.selection_forgetting
        # members whose delay line is full, and whose prewhitening has its previous sample
        if lines.filled >= lines.length and u_prev is not None:
            av = None  # the steady state: every member, whole arrays
            rows, r, K, P = self._row + h, self._rho_col, self._K, self._P
        else:
            av = self._delays + 2 <= lines.filled
            if u_prev is None:
                av &= self._rho == 0.0
            if not av.any():
                return False
            rows, r, K, P = self._row[av] + h, self._rho_col[av], self._K[av], self._P[av]
        Ff = lines.flat
        Fd = Ff.take(rows, axis=0)
        Z = self._Z if av is None else np.empty((len(Fd), 2, self.n))
        Z[:, 1] = Fd
        Phi = Z[:, 0]
        np.subtract(Fd, r * Ff.take(rows + 1, axis=0), out=Phi)
        # [e, s]: the innovation (a priori) and what the gain does not explain, (members, m, 2)
        es = np.matmul(K, Z.transpose(0, 2, 1))
        es *= self._es_sign
        es[:, :, 0] -= u if u_prev is None else u - r * u_prev
        es[:, :, 1] += u
        es2 = np.einsum("dmj,dmj->dj", es, es)  # [|e|^2, |s|^2]
        if av is None:  # what the gain in force leaves unexplained, before the sample
            self.unexplained = math.sqrt(float(es2[self.member, 1]))
        long = self._long if av is None else self._long[av]  # [Σ μ |e|^2, S]
        short = self._short if av is None else self._short[av]  # [Σ λ |e|^2, Σ λ |s|^2]
        # the selection clips each error at (3 sigma)^2 of the member's own mean: a change of
        # the player's gain, seconds long, must not decide for the next minute
        long = mu * long + (np.minimum(es2, 9.0 * short / self._w) if self._w > 0 else es2)
        short = lam * short + es2
        if av is None:
            self._long, self._short = long, short
        else:
            self._long[av], self._short[av] = long, short
        uu = float(u @ u)
        self._uu = lam * self._uu + uu
        self._uu_sel = mu * self._uu_sel + uu
        self._w = lam * self._w + 1.0
        Phi3 = Phi[:, :, None]  # (members, n, 1)
        Px = np.matmul(P, Phi3)
        denom = lam + np.matmul(Phi3.transpose(0, 2, 1), Px)  # (members, 1, 1)
        ok = np.einsum("dn,dn->d", Phi, Phi) >= self.min_excitation
        all_ok = bool(ok.all())
        if all_ok or ok.any():
            PxT = Px.transpose(0, 2, 1)
            K_new = K + es[:, :, :1] * (PxT / denom)
            P_new = (P - Px * PxT / denom) / lam
            # a trace grows by at most 1/λ a sample: compute it only when the bound is near
            self._trace_bound /= lam
            if self._trace_bound > self.max_trace:
                tr = np.einsum("dii->d", P_new)
                over = tr > self.max_trace
                if over.any():
                    P_new[over] *= (self.max_trace / tr[over])[:, None, None]
                self._trace_bound = max(float(tr.max()), float(np.einsum("dii->d", self._P).max()))
            if av is None and all_ok:
                self._K, self._P = K_new, P_new
                self.updates += 1
            else:
                idx = (np.arange(len(self._K)) if av is None else np.flatnonzero(av))[ok]
                self._K[idx], self._P[idx] = K_new[ok], P_new[ok]
                self.updates[idx] += 1
        self._select()
        return bool(self.updates[self.member])

    def _select(self) -> None:
        """Pick the member in force (the two steps of the class docstring)."""
        L, D1, C = self._shape
        S = self._long[:, 1]
        inn = self._long[:, 0]
        if not self._all_started:
            started = self.updates > 0
            if not started.any():
                return
            if started.all():
                self._all_started = True
            else:
                S = np.where(started, S, np.inf)
                inn = np.where(started, inn, np.inf)
        # the member with the least S has the least S of its (lag, delay) over the remnant
        # poles; of equal ones the first: no lag, least delay
        lag, delay = divmod(int(np.argmin(S)) // C, D1)
        first = (lag * D1 + delay) * C
        remnant = int(np.argmin(inn[first : first + C] / self._remnant_margins))
        self._where = (lag, delay, remnant)
        self.member = first + remnant

    def shift(self, dK: np.ndarray) -> None:
        """Move every member's gain by a predicted change ``dK`` (m x n; P and fits stay)."""
        self._K += np.where(np.isfinite(dK), dK, 0.0).reshape(1, self.m, self.n)

    def restart(self) -> None:
        """Forget the past (the player changed): P += P0 for all, the fit's window empties."""
        self._P += self._p0 * np.eye(self.n)
        self._trace_bound = float(np.einsum("dii->d", self._P).max())
        self._short[:] = 0.0
        self._uu = self._w = 0.0

    @property
    def delay(self) -> int:
        """The reaction delay in force, ticks."""
        return int(self._where[1])

    @property
    def lag(self) -> float:
        """The lag pole in force (``e^(-dt/T)``; 0: none)."""
        return float(self.lags[self._where[0]])

    @property
    def remnant_pole(self) -> float:
        """The remnant pole in force (``e^(-dt/T)``; 0: white)."""
        return float(self.remnant_poles[self._where[2]])

    @property
    def K(self) -> np.ndarray:
        """The gain estimate of the member in force (m x n, a fresh array)."""
        return self._K[self.member].copy()

    def K_at(self, delay: int, lag_index: int = 0, remnant_index: int = 0) -> np.ndarray:
        """The member's estimate for ``delay``, ``lags[lag_index]``, ``remnant_poles[...]``."""
        return self._K[np.ravel_multi_index((lag_index, delay, remnant_index), self._shape)].copy()

    @property
    def P(self) -> np.ndarray:
        """The RLS covariance of the member in force (n x n)."""
        return self._P[self.member].copy()

    @property
    def trace(self) -> float:
        return float(np.trace(self._P[self.member]))

    @property
    def fit(self) -> float:
        """Share of the weighted mean square of u the gain in force explains (<= 1)."""
        if self._uu <= 0.0:
            return 0.0
        return 1.0 - float(self._short[self.member, 1]) / self._uu

    @property
    def sustained_fit(self) -> float:
        """The same share over the selection's longer window ``μ`` (<= 1): a change of the
        player's gain lowers :attr:`fit` for a few seconds, this one far less."""
        if self._uu_sel <= 0.0:
            return 0.0
        return 1.0 - float(self._long[self.member, 1]) / self._uu_sel

    @property
    def residual_variance(self) -> float:
        """σ^2: the weighted mean squared innovation of the member in force."""
        return float(self._short[self.member, 0]) / self._w if self._w > 0 else float("inf")

    def covariance(self) -> np.ndarray:
        """``σ^2 P`` (n x n): the covariance of each row of :attr:`K` (infinite entries
        before any sample was used)."""
        return member_covariance(self, self.member)


def member_covariance(bank: DelayedGainEstimator, member: int) -> np.ndarray:
    """:meth:`DelayedGainEstimator.covariance` of any member of the bank, with its own
    ``σ^2`` (weighted mean squared innovation) and ``P``."""
    if bank._w <= 0:
        return np.full((bank.n, bank.n), np.inf)
    return float(bank._short[member, 0]) / bank._w * bank._P[member]


def rivals(bank: DelayedGainEstimator, tolerance: float) -> list:
    """The other models of the player that explain ``u`` almost as well as the bank's
    member in force: for each other (delay, lag) whose least ``S`` is within
    ``1 + tolerance`` of the least of all, its member (the remnant pole chosen as the bank
    chooses it), as ``(K, delay, lag pole, S / S_least)``, the closest first. The
    selection takes the least ``S``, but ``S`` is a sum over seconds of correlated
    samples, and two lags a few per cent apart in ``S`` can differ by a factor of two in
    the gain (a lag of 0.1 s or 0.2 s for a participant with an end stop and a coloured
    remnant): both are the participant, as far as the samples tell."""
    return [
        (bank._K[member].copy(), delay, lag, ratio)
        for member, delay, lag, ratio in rival_members(bank, tolerance)
    ]


def rival_members(bank: DelayedGainEstimator, tolerance: float) -> list:
    """:func:`rivals` as ``(member index, delay, lag pole, S / S_least)``: the member's
    covariance is :func:`member_covariance`."""
    L, D1, C = bank._shape
    started = bank.updates > 0
    if not started.any():
        return []
    S = np.where(started, bank._long[:, 1], np.inf).reshape(L * D1, C)
    inn = np.where(started, bank._long[:, 0], np.inf).reshape(L * D1, C)
    group_S = S.min(axis=1)
    least = float(group_S.min())
    if not least > 0.0 or not math.isfinite(least):
        return []
    selected = bank.member // C
    out = []
    for g in np.argsort(group_S, kind="stable"):
        ratio = float(group_S[g]) / least
        if not ratio <= 1.0 + tolerance:
            break
        if g == selected:
            continue
        lag, delay = divmod(int(g), D1)
        member = int(g) * C + int(np.argmin(inn[g] / bank._remnant_margins))
        out.append((member, delay, float(bank.lags[lag]), ratio))
    return out
