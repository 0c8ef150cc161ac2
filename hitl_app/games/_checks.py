"""Argument checks at the public boundary of ``hitl_app.games``: one helper per property,
each naming the argument and the shapes, so a caller reads "Q[1] must be 3x3, got 2x3"."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hitl_app.errors import ShapeError
from hitl_app.games import _lapack


def _shape(a: np.ndarray) -> str:
    return "x".join(str(s) for s in a.shape) or "scalar"


def as_matrix(value: object, name: str, shape: tuple[int | None, int | None]) -> np.ndarray:
    """``value`` as a finite float 2-D array of ``shape`` (``None`` = any length there)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name} must be a numeric matrix, got {type(value).__name__}") from None
    if a.ndim == 1 and shape[1] == 1:
        a = a.reshape(-1, 1)
    elif a.ndim == 0 and shape == (1, 1):
        a = a.reshape(1, 1)
    if a.ndim != 2 or any(s is not None and s != d for s, d in zip(shape, a.shape, strict=True)):
        want = "x".join("m" if s is None else str(s) for s in shape)
        raise ShapeError(f"{name} must be {want}, got {_shape(a)}")
    if not np.isfinite(a).all():
        raise ShapeError(f"{name} has non-finite entries")
    return a


def as_sequence(value: object, name: str) -> list:
    if isinstance(value, np.ndarray) or not isinstance(value, Sequence):
        raise ShapeError(f"{name} must be a list with one entry per player")
    return list(value)


def check_symmetric_psd(a: np.ndarray, name: str, *, definite: bool = False) -> np.ndarray:
    """Check ``a`` is symmetric and positive semidefinite (definite with ``definite=True``).

    Written with few numpy calls: these checks run on every public call, in the real-time loop.
    """
    if a.shape == (1, 1):  # the common scalar weight, without a LAPACK call
        smallest = float(a[0, 0])
        scale = max(1.0, abs(smallest))
    else:
        scale = max(1.0, float(abs(a).max()))
        if float(abs(a - a.T).max()) > 1e-10 * scale:
            raise ShapeError(f"{name} must be symmetric")
        d = a.diagonal()
        if np.count_nonzero(a) == np.count_nonzero(d):  # diagonal: the entries are the spectrum
            smallest = float(d.min())
        else:
            a = 0.5 * (a + a.T)
            smallest = float(_lapack.eigvalsh(a)[0])
    if definite and smallest <= 0:
        raise ShapeError(f"{name} must be positive definite, smallest eigenvalue {smallest:.3g}")
    if not definite and smallest < -1e-10 * scale:
        raise ShapeError(
            f"{name} must be positive semidefinite, smallest eigenvalue {smallest:.3g}"
        )
    return a


def check_game(
    A: object, B: object, Q: object, R: object
) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray], list[list[np.ndarray]]]:
    """Validate an N-player LQ game; return it as float arrays.

    ``A`` n x n; ``B[i]`` n x m_i; ``Q[i]`` n x n symmetric PSD; ``R[i][j]`` m_j x m_j, with
    ``R[i][i]`` symmetric positive definite and the cross weights symmetric PSD. ``R[i]`` may
    also be a single matrix, read as ``R[i][i]`` with zero cross weights.
    """
    A = as_matrix(A, "A", (None, None))
    n = A.shape[0]
    if A.shape != (n, n):
        raise ShapeError(f"A must be square, got {_shape(A)}")
    Bs = [as_matrix(b, f"B[{i}]", (n, None)) for i, b in enumerate(as_sequence(B, "B"))]
    N = len(Bs)
    if N == 0:
        raise ShapeError("B must hold at least one player")
    Qs = as_sequence(Q, "Q")
    Rs = as_sequence(R, "R")
    if len(Qs) != N or len(Rs) != N:
        raise ShapeError(
            f"B, Q and R must have one entry per player: got {N}, {len(Qs)}, {len(Rs)}"
        )
    Qs = [check_symmetric_psd(as_matrix(q, f"Q[{i}]", (n, n)), f"Q[{i}]") for i, q in enumerate(Qs)]
    m = [b.shape[1] for b in Bs]
    R_full: list[list[np.ndarray]] = []
    for i, Ri in enumerate(Rs):
        if isinstance(Ri, np.ndarray) or not isinstance(Ri, Sequence):
            Ri = [Ri if j == i else np.zeros((m[j], m[j])) for j in range(N)]
        Ri = list(Ri)
        if len(Ri) != N:
            raise ShapeError(f"R[{i}] must have {N} entries (one per player), got {len(Ri)}")
        row = []
        for j, Rij in enumerate(Ri):
            M = as_matrix(Rij, f"R[{i}][{j}]", (m[j], m[j]))
            row.append(check_symmetric_psd(M, f"R[{i}][{j}]", definite=(i == j)))
        R_full.append(row)
    return A, Bs, Qs, R_full
