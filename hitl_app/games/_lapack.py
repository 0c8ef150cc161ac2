"""Thin LAPACK calls for the small matrices of this package.

numpy's ``linalg`` wrappers cost 15 to 35 µs a call on this kind of machine for a 3 x 3 or
9 x 9 matrix, almost all of it Python-level checking; the LAPACK routines themselves take a
few µs. Every Nash, design and identification step calls these a dozen times, so they go
straight to ``scipy.linalg.lapack``. Each raises ``numpy.linalg.LinAlgError`` like numpy.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

_gesv = lapack.dgesv
_geev = lapack.dgeev
_syevd = lapack.dsyevd
_gesdd = lapack.dgesdd


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a x = b (LU with partial pivoting)."""
    _, _, x, info = _gesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular matrix (dgesv info {info})")
    return x


_EYES: dict[int, np.ndarray] = {}


def eye(n: int) -> np.ndarray:
    """np.eye(n), made once per size (read only)."""
    e = _EYES.get(n)
    if e is None:
        e = _EYES[n] = np.eye(n)
        e.flags.writeable = False
    return e


def inv(a: np.ndarray) -> np.ndarray:
    """The inverse of a square matrix."""
    return solve(a, eye(a.shape[0]))


def eigvals(a: np.ndarray) -> np.ndarray:
    """Eigenvalues of a real square matrix (complex array, LAPACK's order)."""
    wr, wi, _, _, info = _geev(a, compute_vl=0, compute_vr=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"eigenvalues did not converge (dgeev info {info})")
    return wr + 1j * wi if wi.any() else wr.astype(complex)  # (the method: np.any is slower)


def max_real_eig(a: np.ndarray) -> float:
    """Largest real part of the eigenvalues of a (the stability margin's sign)."""
    wr, _, _, _, info = _geev(a, compute_vl=0, compute_vr=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"eigenvalues did not converge (dgeev info {info})")
    return float(wr.max())


def spectral_radius(a: np.ndarray) -> float:
    """The largest modulus of the eigenvalues of a real square matrix."""
    wr, wi, _, _, info = _geev(a, compute_vl=0, compute_vr=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"eigenvalues did not converge (dgeev info {info})")
    return float(np.sqrt(np.max(wr * wr + wi * wi)))


def eigvalsh(a: np.ndarray) -> np.ndarray:
    """Eigenvalues of a symmetric matrix, ascending."""
    w, _, info = _syevd(a, compute_v=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"eigenvalues did not converge (dsyevd info {info})")
    return w


def singular_values(a: np.ndarray) -> np.ndarray:
    """Singular values of a real matrix, descending (numpy's svd without the vectors)."""
    _, s, _, info = _gesdd(a, compute_uv=0)
    if info != 0:
        raise np.linalg.LinAlgError(f"SVD did not converge (dgesdd info {info})")
    return s
