"""Inverse LQ game: the cost of one player from the feedback gains of all (Inga et al. 2019).

With every player's gain ``K_j`` known (estimated), the closed loop ``A_cl = A - Σ_j B_j K_j``
is known, and player i's Nash conditions (paper eq. 10-11)::

    A_cl' P_i + P_i A_cl + Q_i + K_i' R_ii K_i + Σ_{j≠i} K_j' R_ij K_j = 0     (ARE)
    R_ii K_i - B_i' P_i = 0                                                    (gain)

are linear in θ_i = (P_i, Q_i, R_ii). With ``Q_i = diag(q)`` and ``R_ii = r I`` (the cross
weights ``R_ij`` scale with the player's cost, ``R_ij = r R̄_ij``, zero by default), the ARE
gives ``P_i`` as ``Σ_k q_k P_k + r P_0`` with ``P_k`` solving the Lyapunov equation with
right-hand side ``e_k e_k'`` and ``P_0`` the one with ``K_i' K_i + Σ_{j≠i} K_j' R̄_ij K_j``.
Substituted into the gain condition this leaves the homogeneous system ``M θ = 0``,
``M = [vec(B_i' P_1) ... vec(B_i' P_n), vec(B_i' P_0 - K_i)]``, (m_i n) x (n + 1): the paper's
``M_i θ_i = 0`` with ``P_i`` eliminated, which is better conditioned than the stacked form.
The trivial solution is excluded by normalising ``R_ii = I`` (r = 1); with ``q >= 0`` this is
the QP ``min_q |G q - h|^2`` (``G`` the first n columns, ``h = -`` the last), solved by OSQP.

Identifiability: the cost is unique up to scale when ``M`` has a one-dimensional null space.
Each column of ``M`` is scaled by the identified weight it multiplies (θ̂ = [q̂, 1], so the
columns are the weights' contributions to the gain condition, and zero weights are floored at
1e-6 of the largest), and ``identifiability = σ_n / σ_1`` of that matrix: the smallest
singular value that must be non-zero over the largest. It is 0 when a second, different cost
explains the gains as well, and small when some weight barely affects the gains: then a
relative error ε in the gains gives a relative error of roughly ε / identifiability in the
least-determined weight (measured on the paper's game: identifiability 0.0078 and a 60 %
spread of q_3 for 1 % gain noise; 0.27 and 4 % for Q_h = diag(50, 50, 50)).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from hitl_app.errors import ShapeError
from hitl_app.games import _lapack
from hitl_app.games._checks import as_matrix, as_sequence
from hitl_app.games.lyapunov import LyapunovOperator


@dataclass(frozen=True)
class CostEstimate:
    """The identified cost of one player.

    Attributes
    ----------
    Q : (n, n) array, diagonal state weight (NaN when not found)
    R : (m_i, m_i) array, the own input weight (the identity: the normalisation)
    found : bool
    status : str
        ``"solved"`` or why not (``"unstable closed loop"``, ``"osqp: ..."``, ...).
    residual : float
        |G q - h| / |h|: how well the weights reproduce the gains (0 for exact gains).
    identifiability : float
        σ_n / σ_1 of the Nash-condition matrix with columns scaled by the identified
        weights (module docstring); 0 when the cost is not unique.
    singular_values : (k,) array
    """

    Q: np.ndarray
    R: np.ndarray
    found: bool
    status: str
    residual: float
    identifiability: float
    singular_values: np.ndarray

    @property
    def q(self) -> np.ndarray:
        """The diagonal of Q."""
        return np.diag(self.Q).copy()


def _not_found(n: int, m: int, status: str, sv: np.ndarray | None = None) -> CostEstimate:
    return CostEstimate(
        Q=np.full((n, n), np.nan),
        R=np.eye(m),
        found=False,
        status=status,
        residual=float("nan"),
        identifiability=0.0,
        singular_values=np.zeros(0) if sv is None else sv,
    )


def nash_condition_matrix(
    A: np.ndarray, B: list[np.ndarray], K: list[np.ndarray], player: int, R_cross=None
) -> np.ndarray:
    """The homogeneous system ``M θ = 0``, θ = [diag(Q_i), r], with P_i eliminated.

    Shapes: (m_i n) x (n + 1). Requires the closed loop to admit the Lyapunov solves (no two
    eigenvalues of A_cl summing to zero); raises ``numpy.linalg.LinAlgError`` otherwise.
    """
    A_cl = A - sum(Bj @ Kj for Bj, Kj in zip(B, K, strict=True))
    return _condition_matrix(A_cl, B, K, player, R_cross)


def _condition_matrix(A_cl, B, K, player, R_cross) -> np.ndarray:
    """:func:`nash_condition_matrix` for the closed loop ``A_cl`` of the gains K."""
    n = A_cl.shape[0]
    op = LyapunovOperator(A_cl)
    C = np.zeros((n + 1, n, n))
    C[np.arange(n), np.arange(n), np.arange(n)] = 1.0
    Ki = K[player]
    C0 = Ki.T @ Ki
    if R_cross is not None:
        for j, Rij in enumerate(R_cross):
            if j != player and Rij is not None:
                C0 = C0 + K[j].T @ Rij @ K[j]
    C[n] = C0
    Ps = op.solve(C)  # (n + 1, n, n)
    BtP = np.einsum("ak,xkb->xab", B[player].T, Ps)  # (n + 1, m_i, n)
    BtP[n] -= Ki
    return BtP.reshape(n + 1, -1).T


def _osqp_public(H, f, eps, max_iter):
    n = len(f)
    solver = osqp.OSQP()
    solver.setup(
        sp.csc_matrix(np.triu(H)),
        f,
        sp.identity(n, format="csc"),
        np.zeros(n),
        np.full(n, np.inf),
        verbose=False,
        eps_abs=eps,
        eps_rel=eps,
        polishing=False,
        max_iter=max_iter,
    )
    res = solver.solve(raise_error=False)
    return (None if res.x is None else np.array(res.x)), str(res.info.status)


class _CSCArrays:
    """The attributes of a scipy CSC matrix that OSQP's extension reads."""

    __slots__ = ("shape", "nnz", "data", "indices", "indptr")

    def __init__(self, shape, data, indices, indptr) -> None:
        self.shape, self.nnz = shape, len(data)
        self.data, self.indices, self.indptr = data, indices, indptr


class _DirectOSQP:
    """OSQP's compiled solver without the Python wrapper's per-call sparse conversions
    (about 2 ms of the wrapper's setup against 0.2 ms here); same settings, same solver."""

    def __init__(self) -> None:
        from osqp.interface import _ALGEBRA_MODULES

        self.ext = importlib.import_module(_ALGEBRA_MODULES["builtin"])
        self.itype = np.int64 if self.ext.OSQP_USE_LONG == 1 else np.int32
        self.infty = float(self.ext.OSQP_INFTY)
        self._patterns: dict[int, tuple] = {}

    def pattern(self, n: int):
        if n not in self._patterns:
            rows, cols = np.triu_indices(n)
            order = np.lexsort((rows, cols))  # CSC: by column, then row
            r, c = rows[order], cols[order]
            indptr = np.concatenate([[0], np.cumsum(np.bincount(c, minlength=n))])
            eye = sp.csc_matrix(
                (np.ones(n), np.arange(n).astype(self.itype), np.arange(n + 1).astype(self.itype)),
                shape=(n, n),
            )
            self._patterns[n] = (
                r,
                c,
                r.astype(self.itype),
                indptr.astype(self.itype),
                self.ext.CSC(eye),
            )
        return self._patterns[n]

    def __call__(self, H, f, eps, max_iter):
        ext, n = self.ext, len(f)
        r, c, rows, indptr, A = self.pattern(n)
        # the upper triangle in CSC arrays, read by the extension as scipy's matrix would be
        # (scipy's constructor and its format checks cost more than the solve)
        P = _CSCArrays((n, n), np.ascontiguousarray(H[r, c], dtype=float), rows, indptr)
        st = ext.OSQPSettings()
        ext.osqp_set_default_settings(st)
        st.verbose, st.eps_abs, st.eps_rel, st.polishing, st.max_iter = (
            False,
            eps,
            eps,
            False,
            max_iter,
        )
        solver = ext.OSQPSolver(
            ext.CSC(P), np.asarray(f, float), A, np.zeros(n), np.full(n, self.infty), n, n, st
        )
        solver.solve()
        return np.array(solver.solution.x), str(solver.info.status)


try:
    _osqp_direct: _DirectOSQP | None = _DirectOSQP()
except Exception:  # noqa: BLE001 - another osqp layout: the public API serves
    _osqp_direct = None


def solve_nonnegative_qp(H, f, *, eps=1e-10, max_iter=20000, direct=True):
    """min 1/2 q' H q + f' q subject to q >= 0 with OSQP; returns (q or None, status)."""
    if direct and _osqp_direct is not None:
        try:
            return _osqp_direct(H, f, eps, max_iter)
        except (AttributeError, TypeError, ValueError):
            pass
    return _osqp_public(H, f, eps, max_iter)


def identify_cost(
    A,
    B,
    K,
    player: int,
    *,
    R_cross=None,
    eps: float = 1e-10,
    max_iter: int = 20000,
) -> CostEstimate:
    """Identify player ``player``'s diagonal Q (with R_ii = I) from all players' gains.

    Parameters
    ----------
    A : (n, n) array
    B : list of (n, m_j) arrays
    K : list of (m_j, n) arrays, every player's gain (u_j = -K_j x), estimated or known
    player : int, index of the player whose cost is identified
    R_cross : list of (m_j, m_j) arrays or None, optional
        Cross weights ``R_ij`` relative to ``R_ii`` (None: zero, the paper's setting; with
        unknown cross weights the cost is not identifiable).
    eps : float
        OSQP's absolute and relative tolerance.
    max_iter : int
        OSQP iteration bound.

    Returns
    -------
    CostEstimate
        ``found=False`` with the reason in ``status`` when the gains admit no identification
        (unstable closed loop, solver failure); it never raises for numerical reasons.

    Raises
    ------
    ShapeError
        Malformed arguments (programming errors, not data).
    """
    return CostIdentifier(A, B, player, R_cross=R_cross, eps=eps, max_iter=max_iter)(K)


class CostIdentifier:
    """:func:`identify_cost` for one game and player, the arrays checked once (the guard
    of an adaptation identifies a cost at the estimate and at each vertex of its
    confidence set).

    Parameters
    ----------
    A, B, player, R_cross, eps, max_iter
        As :func:`identify_cost`.
    """

    def __init__(self, A, B, player: int, *, R_cross=None, eps=1e-10, max_iter=20000) -> None:
        A = as_matrix(A, "A", (None, None))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ShapeError(f"A must be square, got {A.shape[0]}x{A.shape[1]}")
        B = [as_matrix(b, f"B[{j}]", (n, None)) for j, b in enumerate(as_sequence(B, "B"))]
        if not 0 <= player < len(B):
            raise ShapeError(f"player must be in 0..{len(B) - 1}, got {player}")
        self.A, self.B, self.n, self.player = A, B, n, player
        self.R_cross, self.eps, self.max_iter = R_cross, eps, max_iter

    def __call__(self, K) -> CostEstimate:
        """The identified cost for every player's gain ``K`` (a list of (m_j, n) arrays)."""
        A, B, n, player = self.A, self.B, self.n, self.player
        K_in = as_sequence(K, "K")
        if len(K_in) != len(B):
            raise ShapeError(f"K must have {len(B)} entries (one per player), got {len(K_in)}")
        m = B[player].shape[1]
        try:
            K = [np.asarray(k, float).reshape(B[j].shape[1], n) for j, k in enumerate(K_in)]
        except ValueError:
            raise ShapeError(
                "K[j] must be m_j x n: " + ", ".join(str(np.shape(k)) for k in K_in)
            ) from None
        if not all(np.isfinite(k).all() for k in K):
            return _not_found(n, m, "non-finite gains")
        A_cl = A - sum(Bj @ Kj for Bj, Kj in zip(B, K, strict=True))
        if _lapack.max_real_eig(A_cl) >= 0:
            return _not_found(
                n, m, "unstable closed loop: the gains are no stabilising equilibrium"
            )
        try:
            M = _condition_matrix(A_cl, B, K, player, self.R_cross)
        except np.linalg.LinAlgError:
            return _not_found(n, m, "singular Lyapunov operator")
        col_norm = np.sqrt((M * M).sum(axis=0))  # (np.linalg.norm's sum, without its checks)
        if not (col_norm > 0).all() or not np.isfinite(M).all():
            return _not_found(n, m, "degenerate Nash-condition matrix (a weight has no effect)")

        G, h = M[:, :n], -M[:, n]
        scale = col_norm[:n]  # solve for q~ = q * scale: unit columns, better conditioned
        Gs = G / scale
        H = Gs.T @ Gs
        x, status = solve_nonnegative_qp(H, -(Gs.T @ h), eps=self.eps, max_iter=self.max_iter)
        if x is None or not np.isfinite(x).all() or status not in ("solved", "solved inaccurate"):
            return _not_found(n, m, f"osqp: {status}")
        q = np.maximum(x, 0.0) / scale
        r = G @ q - h
        residual = math.sqrt(float(r @ r)) / max(math.sqrt(float(h @ h)), 1e-300)
        theta = np.ones(n + 1)
        theta[:n] = np.maximum(q, 1e-6 * max(float(q.max()), 1e-300))
        sv = _lapack.singular_values(M * theta)
        identifiability = float(sv[n - 1] / sv[0]) if len(sv) >= n and sv[0] > 0 else 0.0
        return CostEstimate(
            Q=np.diag(q),
            R=np.eye(m),
            found=True,
            status="solved" if status == "solved" else "solved inaccurate",
            residual=residual,
            identifiability=identifiability,
            singular_values=sv,
        )
