"""Continuous Lyapunov equations ``F' X + X F + C = 0`` for many right-hand sides at once.

For the small systems of this package (n <= 10) a Kronecker form solved with one LU
inverse beats repeated calls of ``scipy.linalg.solve_continuous_lyapunov``: every
Newton step of the Nash solver and every gradient of the design needs a dozen solves with the
same closed-loop matrix.
"""

from __future__ import annotations

import numpy as np

from hitl_app.games import _lapack


class LyapunovOperator:
    """The map ``X -> F' X + X F`` on n x n matrices, factorised once.

    Parameters
    ----------
    F : (n, n) array
        The closed-loop matrix. The operator is invertible when no two eigenvalues of ``F``
        sum to zero (true for a Hurwitz ``F``).
    transpose : bool
        With ``True`` the operator is ``X -> F X + X F'`` (the adjoint, for Gramians).
    """

    def __init__(self, F: np.ndarray, *, transpose: bool = False) -> None:
        n = F.shape[0]
        self.n = n
        G = F if transpose else F.T
        eye = _lapack.eye(n)
        # column-major vec: vec(G X) = (I kron G) vec X,  vec(X G') = (G kron I) vec X;
        # the two Kronecker products written as one broadcast (np.kron is slow at this size)
        L = (
            eye[:, None, :, None] * G[None, :, None, :]
            + G[:, None, :, None] * eye[None, :, None, :]
        )
        L = L.reshape(n * n, n * n)
        # an explicit inverse: n^2 <= 100 here, and every solve is then one matrix product;
        # callers verify their final residuals, so conditioning problems cannot pass unseen
        self._inv = _lapack.inv(L)

    def solve(self, C: np.ndarray) -> np.ndarray:
        """X with ``F' X + X F + C = 0`` for symmetric C of shape (n, n) or a stack (k, n, n)."""
        n = self.n
        C = np.asarray(C)
        single = C.ndim == 2
        Cs = C[None] if single else C
        # column-major vec of each matrix is the row-major vec of its transpose
        # for symmetric C the row- and column-major vecs agree
        X = (Cs.reshape(len(Cs), n * n) @ self._inv.T).reshape(len(Cs), n, n)
        X = -0.5 * (X + X.transpose(0, 2, 1))  # the solutions of symmetric C are symmetric
        return X[0] if single else X

    def solve_adjoint(self, C: np.ndarray) -> np.ndarray:
        """Y with ``F Y + Y F' + C = 0`` (the adjoint equation: the operator's transpose)."""
        n = self.n
        C = np.asarray(C)
        single = C.ndim == 2
        Cs = C[None] if single else C
        Y = (Cs.reshape(len(Cs), n * n) @ self._inv).reshape(len(Cs), n, n)
        Y = -0.5 * (Y + Y.transpose(0, 2, 1))
        return Y[0] if single else Y


def solve_lyapunov(F: np.ndarray, C: np.ndarray) -> np.ndarray:
    """X with ``F' X + X F + C = 0`` (C symmetric)."""
    return LyapunovOperator(F).solve(C)
