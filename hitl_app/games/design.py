"""Design of the automation's cost for a global objective (Flad et al. 2014; paper eq. 12-13).

The pair (human, automation) plays the Nash equilibrium of their costs. The automation's cost
is the designer's choice: :func:`design_automation` picks the diagonal ``Q_a`` (``R_aa = I``;
with ``R_aa`` free the optimum is a ray, since scaling the whole cost leaves the equilibrium
unchanged) whose equilibrium minimises the global objective

    J_g = trace(P_g X0),   A_cl' P_g + P_g A_cl + Q_g + Σ_i K_i' R_g,i K_i = 0,

evaluated on the Nash closed loop ``A_cl = A - B_h K_h - B_a K_a`` (:func:`global_cost`).
With ``X0 = x0 x0'`` this is the cost ``x0' P_g x0`` of one initial state (the paper's
published gains need ``x0 = [0.5, 1, 0.1]``); with ``X0 = I`` the expected cost over
``x0 ~ N(0, I)``.

The search runs over ``z = log q`` (so ``q > 0``) with the exact gradient: the equilibrium's
sensitivity ``dK/dq = -(∂F/∂K)^-1 ∂F/∂q`` comes from the Newton Jacobian of the Nash solver,
and ``∂J_g/∂K_i = 2 (R_g,i K_i - B_i' P_g) Y`` from the adjoint Gramian
``A_cl Y + Y A_cl' + X0 = 0``. A BFGS iteration with backtracking uses them; a warm start
carries the previous design's ``z``, equilibrium and inverse Hessian, so a small change of the
human's cost costs a few Nash solves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from hitl_app.errors import NashError, ShapeError
from hitl_app.games import _lapack
from hitl_app.games._checks import as_matrix, as_sequence, check_game, check_symmetric_psd
from hitl_app.games.lyapunov import LyapunovOperator
from hitl_app.games.nash import NashSolution, _Game, _jacobian, _solve


def _global_terms(A_cl, B_all, K_all, Q_g, Rg_big, X0, op=None):
    """J_g, P_g and the Lyapunov operator of the closed loop (J_g = inf when unstable);
    ``op``, the operator of a loop known to be stable (a Nash solution's), is reused."""
    if op is None:
        if _lapack.max_real_eig(A_cl) >= 0:
            return float("inf"), None, None
        op = LyapunovOperator(A_cl)
    P_g = op.solve(Q_g + K_all.T @ Rg_big @ K_all)
    return float(np.sum(P_g * X0)), P_g, op


def _check_global(n, Bs, Q_g, R_g, X0):
    Q_g = check_symmetric_psd(as_matrix(Q_g, "Q_g", (n, n)), "Q_g")
    R_g = as_sequence(R_g, "R_g")
    if len(R_g) != len(Bs):
        raise ShapeError(f"R_g must have one weight per player ({len(Bs)}), got {len(R_g)}")
    R_g = [
        check_symmetric_psd(as_matrix(r, f"R_g[{i}]", (b.shape[1], b.shape[1])), f"R_g[{i}]")
        for i, (r, b) in enumerate(zip(R_g, Bs, strict=True))
    ]
    X0 = np.eye(n) if X0 is None else as_matrix(X0, "X0", (n, n))
    X0 = check_symmetric_psd(X0, "X0")
    m = [b.shape[1] for b in Bs]
    rows = np.cumsum([0] + m)
    Rg_big = np.zeros((rows[-1], rows[-1]))
    for i, r in enumerate(R_g):
        Rg_big[rows[i] : rows[i + 1], rows[i] : rows[i + 1]] = r
    return Q_g, R_g, X0, Rg_big


def global_cost(A, B, K, Q_g, R_g, *, X0=None) -> float:
    """The global objective J_g = trace(P_g X0) of the closed loop ``A - Σ B_i K_i``.

    Parameters
    ----------
    A : (n, n) array
    B : list of (n, m_i) arrays
    K : list of (m_i, n) arrays (u_i = -K_i x)
    Q_g : (n, n) symmetric PSD array
    R_g : list of (m_i, m_i) arrays, one weight per player
    X0 : (n, n) symmetric PSD array, optional; the identity by default

    Returns
    -------
    float
        ``inf`` when the closed loop is not asymptotically stable.
    """
    A = as_matrix(A, "A", (None, None))
    n = A.shape[0]
    Bs = [as_matrix(b, f"B[{i}]", (n, None)) for i, b in enumerate(as_sequence(B, "B"))]
    Ks = as_sequence(K, "K")
    if len(Ks) != len(Bs):
        raise ShapeError(f"K must have {len(Bs)} entries, got {len(Ks)}")
    Ks = [
        as_matrix(k, f"K[{i}]", (b.shape[1], n))
        for i, (k, b) in enumerate(zip(Ks, Bs, strict=True))
    ]
    Q_g, _, X0, Rg_big = _check_global(n, Bs, Q_g, R_g, X0)
    B_all, K_all = np.hstack(Bs), np.vstack(Ks)
    J, _, _ = _global_terms(A - B_all @ K_all, B_all, K_all, Q_g, Rg_big, X0)
    return J


@dataclass(frozen=True)
class AutomationDesign:
    """The automation's designed cost and the equilibrium it gives.

    Attributes
    ----------
    Q_a : (n, n) diagonal array
    R_aa : (m_a, m_a) array (the identity)
    K_a, K_h : gains of the equilibrium (u = -K x)
    J_g : float, the global objective at the design
    iterations : int, BFGS iterations
    evaluations : int, Nash solves
    converged : bool, the gradient test passed
    gradient : (n,) array, dJ_g/d log q at the design
    nash : NashSolution of the designed pair
    status : str
    """

    Q_a: np.ndarray
    R_aa: np.ndarray
    K_a: np.ndarray
    K_h: np.ndarray
    J_g: float
    iterations: int
    evaluations: int
    converged: bool
    gradient: np.ndarray
    nash: NashSolution
    status: str
    hess_inv: np.ndarray = field(repr=False)

    @property
    def q_a(self) -> np.ndarray:
        """The diagonal of Q_a."""
        return np.diag(self.Q_a).copy()

    @property
    def route(self) -> str:
        """"cost": designed for a cost's equilibrium (:class:`~hitl_app.games.LawDesign`'s
        is "law")."""
        return "cost"


class _Objective:
    """J_g(z) and its gradient for z = log diag(Q_a), with the equilibrium warm-started."""

    def __init__(
        self, game: _Game, Q_g, Rg_big, X0, player: int, K_warm, *, nash_tol: float,
        K_fallback: np.ndarray | None = None,
    ) -> None:  # fmt: skip
        self.game, self.Q_g, self.Rg_big, self.X0 = game, Q_g, Rg_big, X0
        self.player = player
        self.K_warm = K_warm
        self.K_fallback = K_fallback  # the first call's second warm start
        self.nash_tol = nash_tol
        self.evaluations = 0
        self._z_last: np.ndarray | None = None
        self._dK_dz: np.ndarray | None = None  # sensitivity of the equilibrium at _z_last
        n = game.n
        self.E = np.zeros((n, n, n))
        self.E[np.arange(n), np.arange(n), np.arange(n)] = 1.0

    def __call__(self, z: np.ndarray):
        """(J, grad, nash) at z; J = inf and grad = None where no equilibrium is found."""
        g = self.game
        q = np.exp(z)
        g.Qs[self.player] = np.diag(q)
        g.Q[self.player] = g.Qs[self.player]
        self.evaluations += 1
        K_start = self.K_warm
        if K_start is not None and self._dK_dz is not None:
            # first-order prediction of the equilibrium at z: Newton then needs a step or two
            K_start = K_start + (self._dK_dz @ (z - self._z_last)).reshape(K_start.shape)
        try:
            sol = _solve(
                g, K_start, tol=self.nash_tol, max_newton=20, max_sweeps=200, psd_tol=1e-9,
                fallback=self.K_fallback,
            )  # fmt: skip
        except NashError:
            return float("inf"), None, None
        self.K_fallback = None
        K_all = np.concatenate(sol.K)
        A_cl = sol.A_cl
        J, P_g, op = _global_terms(
            A_cl, g.B_all, K_all, self.Q_g, self.Rg_big, self.X0, sol.lyapunov
        )
        if not np.isfinite(J):
            return J, None, None
        P = np.stack(sol.P)
        n, a = g.n, self.player
        # dJ/dK = 2 (R_g K - B' P_g) Y, Y the adjoint Gramian
        Y = op.solve_adjoint(self.X0)
        dJ_dK = 2.0 * (self.Rg_big @ K_all - g.B_all.T @ P_g) @ Y  # (M, n)
        # dK/dq = -J^-1 dF/dq; dF_a/dq_k = -R_aa^-1 B_a' dP_a/dq_k, dP_a/dq_k = lyap(e_k e_k')
        Jac = _jacobian(g, K_all, P, op)
        dPa = op.solve(self.E)  # (n, n, n)
        dF = np.zeros((g.M * n, n))
        rows = slice(g.rows[a] * n, g.rows[a + 1] * n)
        dF[rows] = -np.einsum("ka,xab->kbx", g.Rinv_Bt[a], dPa).reshape(-1, n)
        dK = -_lapack.solve(Jac, dF)  # (M n, n)
        grad_q = dK.T @ dJ_dK.ravel()
        self.K_warm = K_all
        self._z_last, self._dK_dz = z.copy(), dK * q  # dK/dz = dK/dq diag(q)
        return J, grad_q * q, sol


_Z_MIN, _Z_MAX = np.log(1e-8), np.log(1e8)  # the search keeps every weight in [1e-8, 1e8]
_STEP_MAX = 2.0  # at most a factor e^2 per iteration in any weight


class _Point(NamedTuple):
    """An evaluated point of the search: z = log diag(Q_a), J_g there, dJ_g/dz, the
    equilibrium."""

    z: np.ndarray
    J: float
    grad: np.ndarray
    sol: NashSolution


class _Search(NamedTuple):
    """Where the BFGS iteration stopped, and why."""

    point: _Point
    hess_inv: np.ndarray
    iterations: int
    converged: bool
    status: str


def _design_game(A, B, Q_h, R_hh, Q_g, R_g, X0, R_cross):
    """The checked game (the automation's Q at diag(Q_g), floored at 1e-3), the global
    terms and the cold start's Q_a."""
    Bs = as_sequence(B, "B")
    if len(Bs) != 2:
        raise ShapeError(f"B must be [B_h, B_a], got {len(Bs)} entries")
    A_ = as_matrix(A, "A", (None, None))
    n = A_.shape[0]
    m_h = as_matrix(Bs[0], "B[0]", (n, None)).shape[1]
    m_a = as_matrix(Bs[1], "B[1]", (n, None)).shape[1]
    if R_cross is None:
        R = [[R_hh, np.zeros((m_a, m_a))], [np.zeros((m_h, m_h)), np.eye(m_a)]]
    else:
        R = [[R_hh, R_cross[0][1]], [R_cross[1][0], np.eye(m_a)]]
    Q_start = np.diag(np.maximum(np.diag(as_matrix(Q_g, "Q_g", (n, n))), 1e-3))
    A_, Bs, Qs, R = check_game(A_, Bs, [Q_h, Q_start], R)
    Q_g, _, X0, Rg_big = _check_global(n, Bs, Q_g, R_g, X0)
    game = _Game(A_, Bs, Qs, R)
    game.Q = list(game.Q)
    return game, Q_g, Rg_big, X0, Q_start


def _first_point(f: _Objective, z: np.ndarray, Q_start: np.ndarray, *, warm: bool) -> _Point:
    """The search's first point at ``z``; a warm start that has no equilibrium falls back to
    the cold start. Raises NashError when that has none either."""
    J, grad, sol = f(z)
    if grad is None and warm:  # the old design does not fit: start cold
        f.K_warm, f._dK_dz = None, None
        z = np.log(np.diag(Q_start))
        J, grad, sol = f(z)
    if grad is None:
        raise NashError("design_automation: no stabilising equilibrium at the starting point")
    return _Point(z, J, grad, sol)


def _descent_direction(H: np.ndarray, grad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``p = -H grad``, with H reset to a scaled identity if p does not descend, and p
    clipped to :data:`_STEP_MAX` per weight; returns (p, H)."""
    p = -H @ grad
    if grad @ p >= 0:  # not a descent direction: reset the curvature
        H = np.eye(len(grad)) / max(float(np.linalg.norm(grad)), 1e-12)
        p = -H @ grad
    norm_p = float(np.max(np.abs(p)))
    if norm_p > _STEP_MAX:
        p *= _STEP_MAX / norm_p
    return p, H


def _line_search(f: _Objective, x: _Point, p: np.ndarray) -> _Point | None:
    """Backtracking from step 1 by halves to the first point with an equilibrium and the
    Armijo decrease ``J_new <= J + 1e-4 t grad'p``; None below a step of 1e-8."""
    t = 1.0
    while t > 1e-8:
        z_new = np.clip(x.z + t * p, _Z_MIN, _Z_MAX)
        J_new, grad_new, sol_new = f(z_new)
        if grad_new is not None and J_new <= x.J + 1e-4 * t * float(x.grad @ p):
            return _Point(z_new, J_new, grad_new, sol_new)
        t *= 0.5
    return None


def _bfgs_update(H: np.ndarray, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The BFGS update of the inverse Hessian for the step s and gradient change y,
    ``H+ = V H V' + rho s s'``, ``V = I - rho s y'``, ``rho = 1 / s'y``; H unchanged when
    the curvature s'y is not positive."""
    sy = float(s @ y)
    if sy > 1e-12 * float(np.linalg.norm(s) * np.linalg.norm(y)):
        rho = 1.0 / sy
        V = np.eye(len(s)) - rho * np.outer(s, y)
        H = V @ H @ V.T + rho * np.outer(s, s)
    return H


def _bfgs(f: _Objective, x: _Point, H: np.ndarray, *, gtol: float, max_iter: int) -> _Search:
    """BFGS over z from ``x`` until every ``|dJ_g/dz_k| <= gtol J_g``, the line search fails,
    or ``max_iter`` iterations."""
    for it in range(1, max_iter + 1):
        if np.max(np.abs(x.grad)) <= gtol * max(x.J, 1e-300):
            return _Search(x, H, it - 1, True, "converged")
        p, H = _descent_direction(H, x.grad)
        new = _line_search(f, x, p)
        if new is None:
            return _Search(x, H, it, False, "line search failed")
        H = _bfgs_update(H, new.z - x.z, new.grad - x.grad)
        x = new
    return _Search(x, H, max_iter, False, "iteration limit")


def design_automation(
    A,
    B,
    Q_h,
    R_hh,
    Q_g,
    R_g,
    *,
    X0=None,
    warm_start: AutomationDesign | None = None,
    warm_gains: Sequence[np.ndarray] | None = None,
    q0=None,
    R_cross=None,
    gtol: float = 1e-7,
    max_iter: int = 100,
) -> AutomationDesign:
    """The diagonal automation cost Q_a (R_aa = I) whose Nash equilibrium minimises J_g.

    Parameters
    ----------
    A : (n, n) array
    B : [B_h, B_a], (n, m_h) and (n, m_a) arrays
    Q_h : (n, n) symmetric PSD, the human's (identified) state weight
    R_hh : (m_h, m_h) positive definite, the human's input weight
    Q_g : (n, n) symmetric PSD, the global state weight
    R_g : [R_g,h, R_g,a], the global input weights
    X0 : (n, n), optional
        Initial-state weight of J_g = trace(P_g X0); the identity by default.
    warm_start : AutomationDesign, optional
        A previous design (for a nearby Q_h): its Q_a, equilibrium and curvature are reused.
    warm_gains : [K_h, K_a], optional
        With ``warm_start``: the gains the first equilibrium's Newton starts from, before
        the warm start's (the human's estimated gain is nearer the new Q_h's response,
        when the estimate is a Nash gain at all).
    q0 : (n,) array, optional
        Cold start for diag(Q_a); diag(Q_g) (floored at 1e-3) by default.
    R_cross : [[R_hh, R_ha], [R_ah, R_aa]] cross weights, optional; zero by default.
    gtol : float
        Converged when every |dJ_g / d log q_k| <= gtol * J_g.
    max_iter : int
        BFGS iteration bound.

    Returns
    -------
    AutomationDesign
        ``converged=False`` (with the best design reached) when the iteration bound is hit.

    Raises
    ------
    NashError
        When not even the starting point has a stabilising equilibrium.
    """
    return AutomationDesigner(A, B, R_hh, Q_g, R_g, X0=X0, R_cross=R_cross)(
        Q_h, warm_start=warm_start, warm_gains=warm_gains, q0=q0, gtol=gtol, max_iter=max_iter
    )


class AutomationDesigner:
    """:func:`design_automation` for one game and global objective, the arrays checked once:
    an online adaptation designs for a new human cost every second, and checking the game
    again costs as much as a warm design's first Nash solve.

    Parameters
    ----------
    A, B, R_hh, Q_g, R_g, X0, R_cross
        As :func:`design_automation`.
    """

    def __init__(self, A, B, R_hh, Q_g, R_g, *, X0=None, R_cross=None) -> None:
        n = as_matrix(A, "A", (None, None)).shape[0]
        self.n = n
        # the human's weight is set on every call (the identity stands in until then)
        self._game, self.Q_g, self.Rg_big, self.X0, self._Q_start = _design_game(
            A, B, np.eye(n), R_hh, Q_g, R_g, X0, R_cross
        )

    def __call__(
        self,
        Q_h,
        *,
        warm_start: AutomationDesign | None = None,
        warm_gains: Sequence[np.ndarray] | None = None,
        q0=None,
        gtol: float = 1e-7,
        max_iter: int = 100,
    ) -> AutomationDesign:
        """The design for the human's state weight ``Q_h`` ((n, n) symmetric PSD); the
        keywords as :func:`design_automation`'s."""
        Q_h = check_symmetric_psd(as_matrix(Q_h, "Q_h", (self.n, self.n)), "Q_h")
        game, Q_g, Rg_big, X0, Q_start = (
            self._game, self.Q_g, self.Rg_big, self.X0, self._Q_start
        )  # fmt: skip
        game.Qs[0] = Q_h
        game.Q[0] = game.Qs[0]
        if warm_start is not None:
            z = np.log(np.maximum(np.diag(warm_start.Q_a), 1e-12))
            K_warm = np.concatenate(warm_start.nash.K if warm_gains is None else warm_gains)
            K_fallback = None if warm_gains is None else np.concatenate(warm_start.nash.K)
            H = warm_start.hess_inv.copy()
        else:
            z = np.log(np.diag(Q_start) if q0 is None else np.maximum(np.asarray(q0, float), 1e-12))
            K_warm = K_fallback = None
            H = None
        # the equilibrium three digits tighter than the gradient's test (no tighter than 1e-9)
        f = _Objective(
            game, Q_g, Rg_big, X0, 1, K_warm, nash_tol=max(gtol * 1e-3, 1e-9), K_fallback=K_fallback
        )
        x = _first_point(f, z, Q_start, warm=warm_start is not None)
        if H is None:
            H = np.eye(game.n) / max(float(np.linalg.norm(x.grad)), 1e-12) * 0.5
        found = _bfgs(f, x, H, gtol=gtol, max_iter=max_iter)
        # the last accepted equilibrium is sol at z; report the design at z
        z, J, grad, sol = found.point
        m_a = sol.K[1].shape[0]
        return AutomationDesign(
            Q_a=np.diag(np.exp(z)),
            R_aa=np.eye(m_a),
            K_a=sol.K[1].copy(),
            K_h=sol.K[0].copy(),
            J_g=float(J),
            iterations=found.iterations,
            evaluations=f.evaluations,
            converged=found.converged,
            gradient=grad.copy(),
            nash=sol,
            status=found.status,
            hess_inv=found.hess_inv,
        )


class EquilibriumCost:
    """J_g of the Nash equilibrium of diagonal state weights, the game validated once.

    ``cost(q_h, q_a)`` is ``global_cost(A, B, solve_nash(A, B, [diag q_h, diag q_a],
    [R_hh, I]).K, Q_g, R_g, X0=X0)`` without checking the arrays again on every call: the
    guard of an adaptation evaluates it several times (the cost before the change, and the
    improvement at the vertices of the estimate's confidence set).

    Parameters
    ----------
    A, B, Q_g, R_g, X0
        As :func:`design_automation` (``B = [B_h, B_a]``, ``R_aa = I``).
    R_hh : (m_h, m_h) positive definite, optional
        The human's input weight; the identity by default.
    tol : float
        Newton's tolerance on the gains (:func:`solve_nash`); a prediction that compares
        costs to a few digits needs less than the equilibrium a gain is taken from.
    """

    def __init__(self, A, B, Q_g, R_g, *, X0=None, R_hh=None, tol: float = 1e-10) -> None:
        n = as_matrix(A, "A", (None, None)).shape[0]
        self.tol = float(tol)
        Bs = as_sequence(B, "B")
        if R_hh is None and Bs:
            R_hh = np.eye(as_matrix(Bs[0], "B[0]", (n, None)).shape[1])
        # the state weights are set on every call
        self._game, self.Q_g, self.Rg_big, self.X0, _ = _design_game(
            A, B, np.eye(n), R_hh, Q_g, R_g, X0, None
        )
        self.n = n

    def __call__(
        self,
        q_h,
        q_a,
        *,
        warm: NashSolution | Sequence[np.ndarray] | None = None,
        fallback: NashSolution | None = None,
        cold: bool = True,
    ) -> tuple[float, NashSolution]:
        """(J_g, the equilibrium) for diag(q_h), diag(q_a); ``warm`` (an equilibrium, or
        the players' gains) starts Newton, ``fallback`` (an equilibrium) next, before the
        cold start (none with ``cold=False``: NashError instead).

        Raises
        ------
        NashError
            No stabilising equilibrium was found.
        ShapeError
            q_h or q_a is not n nonnegative finite weights.
        """
        g = self._weighted(q_h, q_a)
        K_warm = None if warm is None else np.concatenate(getattr(warm, "K", warm))
        K_fallback = None if fallback is None else np.concatenate(fallback.K)
        sol = _solve(
            g, K_warm, tol=self.tol, max_newton=30, max_sweeps=300, psd_tol=1e-9,
            fallback=K_fallback, cold=cold,
        )  # fmt: skip
        J, _, _ = _global_terms(
            sol.A_cl, g.B_all, np.concatenate(sol.K), self.Q_g, self.Rg_big, self.X0, sol.lyapunov
        )
        return J, sol

    def _weighted(self, q_h, q_a) -> _Game:
        g = self._game
        for i, q in enumerate((q_h, q_a)):
            q = np.asarray(q, float)
            # (NaN fails the first comparison, inf the second)
            if q.shape != (self.n,) or not (q.min() >= 0.0 and q.max() < np.inf):
                raise ShapeError(f"the weights of player {i} must be {self.n} finite values >= 0")
            g.Qs[i].flat[:: self.n + 1] = q  # the diagonal; the rest stays zero
            g.Q[i] = g.Qs[i]
        return g
