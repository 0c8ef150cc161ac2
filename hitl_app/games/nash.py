"""Feedback Nash equilibria of continuous-time, infinite-horizon LQ differential games.

Player i minimises ``J_i = 1/2 ∫ x' Q_i x + Σ_j u_j' R_ij u_j dt`` subject to
``x' = A x + Σ_j B_j u_j`` with linear feedback ``u_i = -K_i x``. The feedback Nash
equilibrium is a solution of the coupled algebraic Riccati equations (paper eq. 5-6)::

    A_cl' P_i + P_i A_cl + Q_i + P_i S_i P_i + Σ_{j≠i} P_j S_ij P_j = 0,
    A_cl = A - Σ_j S_j P_j,  S_j = B_j R_jj^-1 B_j',  S_ij = B_j R_jj^-1 R_ij R_jj^-1 B_j',

with ``K_i = R_ii^-1 B_i' P_i``. Written in the gains, player i's equation is the Lyapunov
equation ``A_cl' P_i + P_i A_cl + Q_i + Σ_j K_j' R_ij K_j = 0`` together with the fixed point
``K_i = R_ii^-1 B_i' P_i``: :func:`solve_nash` runs Newton's method on that fixed point, whose
Jacobian costs one LU factorisation of the Kronecker Lyapunov operator per step, warm-started
from a previous solution; cold, it first runs best-response iterations (one scipy CARE per
player per sweep) from a jointly stabilising gain. Only a stabilising equilibrium with every
``P_i`` positive semidefinite is returned; anything else raises :class:`NashError`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from hitl_app.errors import NashError, ShapeError
from hitl_app.games import _lapack
from hitl_app.games._checks import as_matrix, check_game
from hitl_app.games.lyapunov import LyapunovOperator


@dataclass(frozen=True)
class NashSolution:
    """A feedback Nash equilibrium.

    Attributes
    ----------
    K : list of (m_i, n) arrays
        Feedback gains, ``u_i = -K_i x``.
    P : list of (n, n) arrays
        Value matrices of the coupled AREs (``J_i = 1/2 x0' P_i x0``).
    residual : float
        Largest relative residual of the coupled AREs (Frobenius norm of the residual over the
        sum of the norms of its terms).
    iterations : int
        Newton steps plus best-response sweeps.
    method : str
        ``"newton"`` (warm start) or ``"best_response+newton"`` (cold start).
    A_cl : (n, n) array
        Closed loop ``A - Σ B_i K_i``.
    eigenvalues : (n,) complex array
        Eigenvalues of ``A_cl``.
    stable : bool
        ``A_cl`` is Hurwitz (always true for a returned solution).
    lyapunov : LyapunovOperator
        ``A_cl``'s Lyapunov operator, factorised (for a caller's own Lyapunov solves).
    """

    K: list[np.ndarray]
    P: list[np.ndarray]
    residual: float
    iterations: int
    method: str
    A_cl: np.ndarray
    eigenvalues: np.ndarray
    stable: bool
    lyapunov: LyapunovOperator | None = field(default=None, repr=False, compare=False)


class _Game:
    """The game's arrays, stacked once so that an iteration is a handful of matrix products.

    ``K`` is handled as one (M, n) array, M = Σ m_i, player i's rows ``rows[i]:rows[i+1]``.
    """

    def __init__(self, A, B, Q, R):
        self.A, self.B, self.Q, self.R = A, B, Q, R
        self.N = len(B)
        self.n = A.shape[0]
        self.m = [b.shape[1] for b in B]
        self.rows = np.cumsum([0] + self.m)
        self.M = int(self.rows[-1])
        self.B_all = np.hstack(B)  # (n, M)
        # Rbig[i] = blockdiag(R_i1, ..., R_iN): player i's weights on the stacked input
        self.Rbig = np.zeros((self.N, self.M, self.M))
        for i in range(self.N):
            for j in range(self.N):
                sl = slice(self.rows[j], self.rows[j + 1])
                self.Rbig[i, sl, sl] = R[i][j]
        self.Rinv_Bt = [
            B[i].T / R[i][i][0, 0] if self.m[i] == 1 else np.linalg.solve(R[i][i], B[i].T)
            for i in range(self.N)
        ]
        self.Qs = np.stack(Q)
        self.eye_n = np.eye(self.n)
        self.eye_Mn = np.eye(self.M * self.n)

    def split(self, K_all: np.ndarray) -> list[np.ndarray]:
        return [K_all[self.rows[i] : self.rows[i + 1]].copy() for i in range(self.N)]

    def closed_loop(self, K_all: np.ndarray) -> np.ndarray:
        return self.A - self.B_all @ K_all

    def values(self, K_all: np.ndarray, A_cl: np.ndarray):
        """P_i of every player for the gains K_all, the Lyapunov operator for reuse and the
        right-hand sides ``C_i = Q_i + K' R_i K`` (for the residual)."""
        op = LyapunovOperator(A_cl)
        C = self.Qs + K_all.T @ self.Rbig @ K_all  # (N, n, n)
        return op.solve(C), op, C

    def fixed_point(self, K_all: np.ndarray, P: np.ndarray) -> np.ndarray:
        """F(K) = K - R^-1 B' P(K), stacked like K."""
        return K_all - np.concatenate([self.Rinv_Bt[i] @ P[i] for i in range(self.N)])


def _jacobian(game: _Game, K_all, P, op: LyapunovOperator) -> np.ndarray:
    """d vec(F) / d vec(K) of the fixed-point map F(K) = K - R^-1 B' P(K) (row-major vecs).

    A unit change E = e_r e_c' of entry (r, c) of the stacked gain moves the closed loop by
    dA = -B[:, r] e_c', so player i's Lyapunov right-hand side moves by
    dA' P_i + P_i dA + E' Rbig_i K + K' Rbig_i E = e_c d' + d e_c' with
    d = (Rbig_i K)[r] - P_i B[:, r]. All N * M * n right-hand sides are solved at once.
    """
    N, n, M = game.N, game.n, game.M
    D = game.Rbig @ K_all - np.swapaxes(P @ game.B_all, 1, 2)  # (N, M, n)
    C = game.eye_n[None, None, :, :, None] * D[:, :, None, None, :]  # [i, r, c, a, b] = e_c[a] d[b]
    C = C + np.swapaxes(C, 3, 4)
    dP = op.solve(C.reshape(N * M * n, n, n)).reshape(N, M * n, n, n)
    J = np.empty((M * n, M * n))
    for i in range(N):
        block = np.einsum("ka,xab->kbx", game.Rinv_Bt[i], dP[i])  # (m_i, n, col)
        J[game.rows[i] * n : game.rows[i + 1] * n] = -block.reshape(-1, M * n)
    J += game.eye_Mn
    return J


def _newton(game: _Game, K_all, *, tol: float, max_iter: int):
    """Damped Newton on F(K) = 0; returns (K_all, P, C, A_cl, A_cl's Lyapunov operator,
    iterations, converged, |F|) at the last iterate (C: the Lyapunov right-hand sides).

    The line search only asks for a decrease of |F|; stability and definiteness of the end
    point are checked by the caller, so a step through an unstable iterate cannot pass.
    """
    A_cl = game.closed_loop(K_all)
    P, op, C = game.values(K_all, A_cl)
    F = game.fixed_point(K_all, P)
    norm = _norm(F)
    scale = max(1.0, _norm(K_all))
    if norm <= tol * scale:
        return K_all, P, C, A_cl, op, 0, True, norm
    for it in range(1, max_iter + 1):
        J = _jacobian(game, K_all, P, op)
        try:
            step = _lapack.solve(J, -F.ravel()).reshape(K_all.shape)
        except np.linalg.LinAlgError:
            return K_all, P, C, A_cl, op, it, False, norm
        t = 1.0
        while True:
            K_new = K_all + t * step
            A_new = game.closed_loop(K_new)
            try:
                P_new, op_new, C_new = game.values(K_new, A_new)
            except np.linalg.LinAlgError:
                P_new = None
            if P_new is not None:
                F_new = game.fixed_point(K_new, P_new)
                norm_new = _norm(F_new)
                if norm_new < (1 - 1e-4 * t) * norm or norm_new <= tol * scale:
                    break
            t *= 0.5
            if t < 1e-4:
                return K_all, P, C, A_cl, op, it, False, norm
        K_all, P, C, op, A_cl, F, norm = K_new, P_new, C_new, op_new, A_new, F_new, norm_new
        scale = max(1.0, _norm(K_all))
        if norm <= tol * scale:
            return K_all, P, C, A_cl, op, it, True, norm
    return K_all, P, C, A_cl, op, max_iter, False, norm


def _norm(a: np.ndarray) -> float:
    """The Frobenius norm (np.linalg.norm without its checks: this is the inner loop)."""
    v = a.ravel()
    return math.sqrt(float(v @ v))


def nash_residual(A, B, Q, R, P: Sequence[np.ndarray]) -> float:
    """Largest relative residual of the coupled AREs in standard form for value matrices P.

    For player i the residual is ``A_cl' P_i + P_i A_cl + Q_i + P_i S_i P_i + Σ_{j≠i} P_j S_ij P_j``
    with ``A_cl = A - Σ_j S_j P_j``, divided by the sum of the Frobenius norms of its terms.
    Independent of :func:`solve_nash`'s gain formulation, so tests can check one with the other.
    """
    A, B, Q, R = check_game(A, B, Q, R)
    N = len(B)
    P = [as_matrix(p, f"P[{i}]", A.shape) for i, p in enumerate(P)]
    if len(P) != N:
        raise ShapeError(f"P must have {N} entries, got {len(P)}")
    Rinv = [np.linalg.inv(R[j][j]) for j in range(N)]
    S = [B[j] @ Rinv[j] @ B[j].T for j in range(N)]
    A_cl = A - sum(S[j] @ P[j] for j in range(N))
    worst = 0.0
    for i in range(N):
        terms = [A_cl.T @ P[i], P[i] @ A_cl, Q[i], P[i] @ S[i] @ P[i]]
        for j in range(N):
            if j != i:
                S_ij = B[j] @ Rinv[j] @ R[i][j] @ Rinv[j] @ B[j].T
                terms.append(P[j] @ S_ij @ P[j])
        res = np.linalg.norm(sum(terms))
        scale = sum(np.linalg.norm(t) for t in terms)
        worst = max(worst, res / max(scale, 1e-300))
    return float(worst)


def _relative_residual(game: _Game, K_all, P, A_cl, C=None, F_norm=None) -> float:
    """Largest relative residual over the players, of the Lyapunov form of the coupled AREs
    (over the norms of its terms) plus the gain condition |K_i - R_ii^-1 B_i' P_i| / |K|;
    ``C`` (the right-hand sides ``Q_i + K' R_i K``) and ``F_norm`` (the gain condition's
    norm) as Newton left them, or computed here."""
    T = A_cl.T @ P  # A_cl' P_i, stacked
    if C is None:
        C = game.Qs + K_all.T @ game.Rbig @ K_all
    E = T + T.transpose(0, 2, 1) + C
    worst = 0.0
    for e, t, c in zip(E, T, C, strict=True):
        worst = max(worst, _norm(e) / max(2.0 * _norm(t) + _norm(c), 1e-300))
    if F_norm is None:
        F_norm = _norm(game.fixed_point(K_all, P))
    return worst + F_norm / max(1.0, _norm(K_all))


def _care_gain(A, B, Q, R) -> np.ndarray:
    X = sla.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ X)


def _is_hurwitz(M: np.ndarray) -> bool:
    return _lapack.max_real_eig(M) < 0


def _joint_stabilising_gain(game: _Game) -> np.ndarray:
    """A stabilising start: the LQR of all inputs stacked, Q = Σ Q_i + I, R = blockdiag R_ii."""
    Qs = sum(game.Q) + np.eye(game.n)
    Rs = sla.block_diag(*[game.R[i][i] for i in range(game.N)])
    return _care_gain(game.A, game.B_all, Qs, Rs)


def _best_response(game: _Game, K_all: np.ndarray, *, sweeps: int, tol: float):
    """Gauss-Seidel best responses: player i's CARE against the others' current gains."""
    K_all = K_all.copy()
    for sweep in range(1, sweeps + 1):
        change = 0.0
        for i in range(game.N):
            mine = slice(game.rows[i], game.rows[i + 1])
            others = np.ones(game.M, bool)
            others[mine] = False
            A_i = game.A - game.B_all[:, others] @ K_all[others]
            Q_i = game.Q[i] + K_all.T @ game.Rbig[i] @ K_all
            Q_i -= K_all[mine].T @ game.R[i][i] @ K_all[mine]
            try:
                K_i = _care_gain(A_i, game.B[i], 0.5 * (Q_i + Q_i.T), game.R[i][i])
            except (np.linalg.LinAlgError, ValueError):
                return K_all, sweep, False
            change = max(change, float(np.max(np.abs(K_i - K_all[mine]))))
            K_all[mine] = K_i
        if not np.all(np.isfinite(K_all)):
            return K_all, sweep, False
        if change < tol * max(1.0, float(np.max(np.abs(K_all)))):
            return K_all, sweep, True
    return K_all, sweeps, False


def solve_nash(
    A,
    B,
    Q,
    R,
    *,
    K0: Sequence[np.ndarray] | NashSolution | None = None,
    tol: float = 1e-10,
    max_newton: int = 30,
    max_sweeps: int = 300,
    psd_tol: float = 1e-9,
) -> NashSolution:
    """The stabilising feedback Nash equilibrium of an N-player LQ game.

    Parameters
    ----------
    A : (n, n) array
    B : list of (n, m_i) arrays, one per player
    Q : list of (n, n) symmetric PSD arrays
    R : list of lists, ``R[i][j]`` (m_j, m_j): weight of player j's input in player i's cost;
        ``R[i][i]`` positive definite, cross weights PSD (zero matrices allowed). ``R[i]`` may
        be a single matrix, read as ``R[i][i]`` with zero cross weights.
    K0 : list of (m_i, n) arrays or NashSolution, optional
        Warm start (for example the previous solution when a cost moved a little). If Newton
        from it does not reach a stabilising equilibrium, the cold start runs.
    tol : float
        Newton stops when |K - R^-1 B' P(K)| <= tol * max(1, |K|).
    max_newton, max_sweeps : int
        Bounds on the work: Newton steps per attempt, best-response sweeps.
    psd_tol : float
        Relative tolerance for the positive semidefiniteness of each ``P_i``.

    Returns
    -------
    NashSolution

    Raises
    ------
    NashError
        No stabilising equilibrium with PSD value matrices was reached; carries the residual.
    ShapeError
        A, B, Q, R or K0 are malformed (a ``ValueError``).
    """
    A, B, Q, R = check_game(A, B, Q, R)
    game = _Game(A, B, Q, R)
    warm = None
    if K0 is not None:
        K0 = K0.K if isinstance(K0, NashSolution) else K0
        if len(K0) != game.N:
            raise ShapeError(f"K0 must have {game.N} entries, got {len(K0)}")
        warm = np.concatenate(
            [as_matrix(k, f"K0[{i}]", (game.m[i], game.n)) for i, k in enumerate(K0)]
        )
    return _solve(
        game, warm, tol=tol, max_newton=max_newton, max_sweeps=max_sweeps, psd_tol=psd_tol
    )


def _solve(
    game: _Game, warm, *, tol, max_newton, max_sweeps, psd_tol, fallback=None, cold=True
) -> NashSolution:
    """solve_nash on a validated game (the design's inner loop calls this directly);
    ``fallback``, a second warm start, is tried before the cold start (a guess that may be
    far off first, then a known equilibrium nearby). With ``cold=False`` there is no cold
    start: NashError when Newton reaches no equilibrium from the warm starts (the cold
    start's best responses can take a second)."""
    best_residual = float("inf")
    iterations = 0

    def attempt(K_start, method):
        nonlocal best_residual, iterations
        K, P, C, A_cl, op, its, ok, F_norm = _newton(game, K_start, tol=tol, max_iter=max_newton)
        iterations += its
        sol = _accept(game, K, P, A_cl, ok, method, iterations, tol, psd_tol, op, C, F_norm)
        if sol is None:
            best_residual = min(best_residual, _relative_residual(game, K, P, A_cl, C, F_norm))
        return sol

    for start in (warm, fallback):
        if start is not None and (sol := attempt(start, "newton")) is not None:
            return sol
    if not cold:
        raise NashError(
            f"no equilibrium near the warm starts: best relative residual {best_residual:.3g}",
            residual=best_residual,
            iterations=iterations,
        )
    # cold start: best responses from a jointly stabilising gain, then Newton to polish
    try:
        K = _joint_stabilising_gain(game)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise NashError(
            f"no stabilising start: (A, [B_1..B_N]) is not stabilisable ({err})",
            residual=best_residual,
            iterations=iterations,
        ) from None
    starts = [K]
    K_br, sweeps, _ = _best_response(game, K, sweeps=max_sweeps, tol=1e-6)
    iterations += sweeps
    if np.all(np.isfinite(K_br)) and _is_hurwitz(game.closed_loop(K_br)):
        starts.insert(0, K_br)
    for K_start in starts:
        if (sol := attempt(K_start, "best_response+newton")) is not None:
            return sol
    raise NashError(
        f"no stabilising Nash equilibrium found: best relative residual {best_residual:.3g}"
        f" after {iterations} iterations",
        residual=best_residual,
        iterations=iterations,
    )


def _accept(
    game, K_all, P, A_cl, ok, method, iterations, tol, psd_tol, op=None, C=None, F_norm=None
) -> NashSolution | None:
    """The solution if it is converged, stabilising and every P_i is PSD; else None."""
    if not ok:
        return None
    eig = _lapack.eigvals(A_cl)
    if not eig.real.max() < 0:
        return None
    for p in P:  # each P_i PSD: its least eigenvalue, relative to its largest entry
        if _lapack.eigvalsh(p)[0] < -psd_tol * max(1.0, float(abs(p).max())):
            return None
    residual = _relative_residual(game, K_all, P, A_cl, C, F_norm)
    if not residual < max(tol * 1e3, 1e-9):
        return None
    return NashSolution(
        K=game.split(K_all),
        P=list(P),
        residual=residual,
        iterations=iterations,
        method=method,
        A_cl=A_cl,
        eigenvalues=eig,
        stable=True,
        lyapunov=op,
    )


def closed_loop_eigenvalues(A, B, K) -> np.ndarray:
    """Eigenvalues of ``A - Σ_i B_i K_i`` (no argument checks: for the real-time path)."""
    A_cl = np.array(A, dtype=float)
    for Bi, Ki in zip(B, K, strict=True):
        A_cl -= Bi @ Ki
    return _lapack.eigvals(A_cl)


def lqr_gain(A, B, Q, R) -> np.ndarray:
    """The one-player case: the LQR gain from scipy's CARE (for comparison and baselines)."""
    return _care_gain(
        np.asarray(A, float), np.asarray(B, float), np.asarray(Q, float), np.asarray(R, float)
    )
