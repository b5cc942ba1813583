"""Compiled (numba) checks and small linear algebra shared by the frontends' kernels:
the measurement checks (finite, symmetric, positive definite) and a Cholesky
solve of normal equations. Compiled on first use and cached on disk.
"""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["all_finite", "covariance_status"]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _normal(A, b, mask, N, r):
    """N = A_m^T A_m, r = A_m^T b_m over the points with mask[i] (rows 2i, 2i + 1: the tracks of
    the twist, the points of the tag pose); returns their count."""
    N[:, :] = 0.0
    r[:] = 0.0
    m = 0
    for i in range(A.shape[0] // 2):
        if not mask[i]:
            continue
        m += 1
        for row in range(2 * i, 2 * i + 2):
            bi = b[row]
            for p in range(6):
                ap = A[row, p]
                r[p] += ap * bi
                for q in range(p, 6):
                    N[p, q] += ap * A[row, q]
    for p in range(6):
        for q in range(p):
            N[p, q] = N[q, p]
    return m


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _cholesky(N, L):
    """Lower Cholesky factor of the square N (its lower triangle) into L; False when N is not
    positive definite (a pivot not above 0, NaN included, as LAPACK's dpotrf)."""
    n = N.shape[0]
    for j in range(n):
        s = N[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = N[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _chol_solve(L, r, x):
    y = np.empty(6)
    for i in range(6):
        s = r[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def all_finite(a):
    """True when every entry of the array a is finite."""
    for x in a.flat:
        if not np.isfinite(x):
            return False
    return True


@nb.njit(cache=True, nogil=True, error_model="numpy")
def covariance_status(a):
    """Of a square matrix: 0 a covariance, 1 not finite, 2 not symmetric (some
    ``|a_ij - a_ji| > 1e-12 + 1e-6 |a_ji|``), 3 not positive definite (Cholesky of its lower
    triangle fails, as LAPACK's dpotrf would)."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            if not np.isfinite(a[i, j]):
                return 1
    for i in range(n):
        for j in range(i):
            if abs(a[i, j] - a[j, i]) > 1e-12 + 1e-6 * abs(a[j, i]):
                return 2
    if not _cholesky(a, np.empty((n, n))):
        return 3
    return 0
