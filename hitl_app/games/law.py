"""Design of the automation against the other player's law, held fixed.

The cost route (:mod:`hitl_app.games.design`) needs the participant to be an LQ player:
their gain the Nash gain of some cost, and that cost re-equilibrating against each new design.
A person who watches the tip (``u_h = -k d_m(t - τ)``), a crossover operator or any linear
law that no cost explains gets no design from it. This module designs against the law
itself: the participant's gain ``K_h`` (with their delay and lag) is held fixed, and the
automation's gain is the one of the family

    K_a(z) = R_aa^-1 B_a' P,   (A - B_h K_h)' P + P (A - B_h K_h) - P B_a R_aa^-1 B_a' P
                               + diag(e^z) = 0

(the automation's best response, for the state weight ``Q_a = diag(e^z)``, to the law
``u_h = -K_h x``: the automation's half of a Nash pair for that law, so a design still names
a ``Q_a``) that minimises a cost of the loop given as a function of ``K_a``, in practice J_g
incurred over one pass of the track with the participant's delay and lag
(:class:`~hitl_app.games.PeriodicLoopCost`). The search runs over ``z`` inside a box (the
caller's trust region), by BFGS with a forward-difference gradient and a backtracking line
search, for a bounded number of iterations; a warm start carries the last design's ``z`` and
inverse Hessian, so a search spread over successive calls converges.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hitl_app.errors import NashError

__all__ = ["LawDesign", "best_response_gain", "design_against_law"]


@dataclass(frozen=True)
class LawDesign:
    """The automation's design against a fixed law of the participant.

    Attributes
    ----------
    Q_a : (n, n) diagonal array, the state weight of the automation's best response
    R_aa : (1, 1) array (the identity)
    K_a : (1, n) the automation's gain, ``u_a = -K_a x``
    K_h : (1, n) the participant's law the design holds fixed
    J_g : float, the cost the search minimised at the design (J_g on the track)
    iterations, evaluations : int, BFGS iterations and cost evaluations
    converged : bool, the projected gradient's test passed
    gradient : (n,) dJ/dz at the design (forward differences)
    status : str
    hess_inv : (n, n) BFGS inverse Hessian, for the next search's warm start
    route : "law"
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
    status: str
    hess_inv: np.ndarray = field(repr=False)
    route: str = "law"

    @property
    def q_a(self) -> np.ndarray:
        """The diagonal of Q_a."""
        return np.diag(self.Q_a).copy()


def best_response_gain(A: np.ndarray, B: np.ndarray, q: np.ndarray, r: float = 1.0) -> np.ndarray:
    """The LQR gain ``K = B' P / r`` of ``x' = A x + B u`` for the cost
    ``∫ x' diag(q) x + r u^2``, from the stable invariant subspace of the Hamiltonian (a
    3-state plant: a tenth of scipy's CARE). Raises NashError when the Hamiltonian has no n
    stable eigenvalues (then ``A - B K`` has the stable ones)."""
    n = A.shape[0]
    b = np.asarray(B, float).reshape(n, 1)
    H = np.block([[A, -(b @ b.T) / r], [-np.diag(q), -A.T]])
    lam, V = np.linalg.eig(H)
    stable = lam.real < 0
    if int(stable.sum()) != n:
        raise NashError("best response: the Hamiltonian has no n stable eigenvalues")
    X = V[:, stable]
    # P = X2 X1^-1, the stabilising solution: A - B K has the n stable eigenvalues
    P = np.linalg.solve(X[:n].T, X[n:].T).T.real
    if not np.isfinite(P).all():
        raise NashError("best response: the stable subspace is not a graph (X1 singular)")
    return (b.T @ (0.5 * (P + P.T))) / r


def design_against_law(
    A: np.ndarray,
    B_h: np.ndarray,
    B_a: np.ndarray,
    K_h: np.ndarray,
    cost: Callable[[np.ndarray], float],
    *,
    z0: np.ndarray,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    hess_inv: np.ndarray | None = None,
    max_iter: int = 4,
    gtol: float = 1e-4,
    step: float = 1e-4,
) -> LawDesign:
    """The gain of the family ``K_a(z)`` (module docstring) that minimises ``cost(K_a)``
    against the fixed law ``u_h = -K_h x``, searched from ``z0`` (ln diag Q_a) within
    ``[lower, upper]`` for at most ``max_iter`` BFGS iterations.

    ``cost`` returns inf where the loop is unstable (the search does not go there). The
    search stops (converged) when the projected gradient's largest entry is below
    ``gtol`` times the cost. Raises NashError when the start has no finite cost.
    """
    A = np.asarray(A, float)
    n = A.shape[0]
    A_law = A - np.asarray(B_h, float).reshape(n, 1) @ np.asarray(K_h, float).reshape(1, n)
    lo = np.full(n, -np.inf) if lower is None else np.asarray(lower, float)
    hi = np.full(n, np.inf) if upper is None else np.asarray(upper, float)
    evaluations = 0

    def f(z):
        nonlocal evaluations
        evaluations += 1
        try:
            K = best_response_gain(A_law, B_a, np.exp(z))
        except (NashError, np.linalg.LinAlgError):
            return float("inf"), None
        J = float(cost(K))
        return (J if np.isfinite(J) else float("inf")), K

    def grad(z, J):
        g = np.empty(n)
        for i in range(n):
            zi = z.copy()
            # (a step into the box: the gradient of a point on its face)
            zi[i] += step if z[i] + step <= hi[i] else -step
            Ji, _ = f(zi)
            g[i] = (Ji - J) / (zi[i] - z[i])
        return g

    def projected(z, g):
        """The gradient without the components that push out of the box."""
        g = g.copy()
        g[(z <= lo) & (g > 0)] = 0.0
        g[(z >= hi) & (g < 0)] = 0.0
        return g

    z = np.clip(np.asarray(z0, float), lo, hi)
    J, K = f(z)
    if K is None or not np.isfinite(J):
        raise NashError("design against the law: no stable loop at the starting point")
    g = grad(z, J)
    if not np.isfinite(g).all():
        g = np.where(np.isfinite(g), g, 0.0)
    # (cold: the first step 0.5 long in z)
    H = (
        np.eye(n) * 0.5 / max(float(np.linalg.norm(g)), 1e-300)
        if hess_inv is None
        else np.array(hess_inv, float)
    )
    status, converged, it = "iteration limit", False, 0
    for it in range(1, max_iter + 1):
        gp = projected(z, g)
        if float(np.max(np.abs(gp))) <= gtol * J:
            status, converged, it = "converged", True, it - 1
            break
        p = -H @ gp
        if not float(p @ gp) < 0:  # not a descent direction: restart along the gradient
            H = np.eye(n) * 0.5 / max(float(np.linalg.norm(gp)), 1e-300)
            p = -H @ gp
        t, found = 1.0, None
        for _ in range(12):
            z_new = np.clip(z + t * p, lo, hi)
            J_new, K_new = f(z_new)
            if J_new <= J + 1e-4 * float(gp @ (z_new - z)):
                found = (z_new, J_new, K_new)
                break
            t *= 0.5
        if found is None:
            status, it = "line search found no descent", it - 1
            converged = True  # (to the resolution of the forward differences)
            break
        z_new, J_new, K_new = found
        g_new = grad(z_new, J_new)
        s, y = z_new - z, g_new - g
        sy = float(s @ y)
        if sy > 1e-12 * float(np.linalg.norm(s) * np.linalg.norm(y)) and sy > 0:
            rho = 1.0 / sy
            V = np.eye(n) - rho * np.outer(s, y)
            H = V @ H @ V.T + rho * np.outer(s, s)
        z, J, K, g = z_new, J_new, K_new, g_new
    return LawDesign(
        Q_a=np.diag(np.exp(z)),
        R_aa=np.eye(1),
        K_a=K.copy(),
        K_h=np.asarray(K_h, float).reshape(1, n).copy(),
        J_g=J,
        iterations=it,
        evaluations=evaluations,
        converged=converged,
        gradient=g.copy(),
        status=status,
        hess_inv=H,
    )
