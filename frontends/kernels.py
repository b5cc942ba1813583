"""Compiled inner loops (numba) of the optical-flow twist: the 3-point RANSAC and the refit.

At ~100 tracks a frame the twist's algebra is a few thousand floating-point operations; as numpy
it was ~40 calls of 2-10 us each (issue 6: 0.3-0.4 ms a frame, the largest Python cost of the
frontends). Here every loop runs compiled, on the same formulas and the same decisions as the
numpy code it replaces (``frontends.flow`` keeps the drawing of the samples and the adaptive
hypothesis count, so the random stream and the hypotheses are unchanged):

- ``ransac_batch``: solve the exact 6x6 system of every 3-track sample (LU with partial pivoting,
  which gives the determinant that drops near-singular samples too) and score it by MSAC,
  keeping the first best;
- ``lstsq_masked``: least squares on a subset of the tracks through the 6x6 normal equations
  (Cholesky; SVD least squares when they are not positive definite, None when rank deficient);
- ``refit_twist``: the iterated refit and re-gating of ``flow.twist_from_tracks`` and the
  inverse of the final normal matrix (the covariance's).

Systems are the motion field ``A xi = b`` of N tracks as (2N, 6) rows (x then y of each track,
``flow.motion_field_matrix`` reshaped) and b (2N,). Compiled on first use and cached on disk
(``cache=True``: later processes load the machine code).
"""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["ransac_batch", "sq_residuals", "lstsq_masked", "refit_twist", "DET_MIN"]

DET_MIN = 1e-12      # |det| of a 3-track system at or below this: the sample is not solved


@nb.njit(cache=True, nogil=True)
def _lu_solve6(H, g, x):
    """x = H^-1 g for a 6x6 H by Gaussian elimination with partial pivoting (H and g are
    overwritten); returns |det H| (0 when a pivot vanishes, x then undefined)."""
    det = 1.0
    for c in range(6):
        p = c
        best = abs(H[c, c])
        for r in range(c + 1, 6):
            a = abs(H[r, c])
            if a > best:
                best, p = a, r
        if best == 0.0:
            return 0.0
        if p != c:
            for k in range(6):
                t = H[c, k]
                H[c, k] = H[p, k]
                H[p, k] = t
            t = g[c]
            g[c] = g[p]
            g[p] = t
        det *= H[c, c]
        inv = 1.0 / H[c, c]
        for r in range(c + 1, 6):
            f = H[r, c] * inv
            if f != 0.0:
                for k in range(c + 1, 6):
                    H[r, k] -= f * H[c, k]
                g[r] -= f * g[c]
    for c in range(5, -1, -1):
        s = g[c]
        for k in range(c + 1, 6):
            s -= H[c, k] * x[k]
        x[c] = s / H[c, c]
    return abs(det)


@nb.njit(cache=True, nogil=True)
def _sq_residual(A, b, x, i):
    """|A_i x - b_i|^2 of track i (rows 2i, 2i + 1)."""
    e0 = -b[2 * i]
    e1 = -b[2 * i + 1]
    for k in range(6):
        e0 += A[2 * i, k] * x[k]
        e1 += A[2 * i + 1, k] * x[k]
    return e0 * e0 + e1 * e1


@nb.njit(cache=True, nogil=True)
def sq_residuals(A, b, x):
    """|A_i x - b_i|^2 of every track (N,)."""
    n = A.shape[0] // 2
    out = np.empty(n)
    for i in range(n):
        out[i] = _sq_residual(A, b, x, i)
    return out


@nb.njit(cache=True, nogil=True)
def ransac_batch(A, b, idx, th2, best_cost, best_x):
    """Score the hypotheses of the samples idx (k, 3) (track indices) by MSAC,
    ``sum_i min(|A_i x - b_i|^2, th2)``. Samples with a repeated track or |det| <= DET_MIN are
    skipped. The first hypothesis whose cost is below ``best_cost`` and below every later one
    replaces best_x (in place). Returns ``(best cost, improved, samples solved)``."""
    n = A.shape[0] // 2
    H = np.empty((6, 6))
    g = np.empty(6)
    x = np.empty(6)
    improved = False
    solved = 0
    for h in range(idx.shape[0]):
        i0, i1, i2 = idx[h, 0], idx[h, 1], idx[h, 2]
        if i0 == i1 or i0 == i2 or i1 == i2:
            continue
        for a in range(3):
            ii = i0 if a == 0 else i1 if a == 1 else i2
            for r in range(2):
                for k in range(6):
                    H[2 * a + r, k] = A[2 * ii + r, k]
                g[2 * a + r] = b[2 * ii + r]
        if not _lu_solve6(H, g, x) > DET_MIN:
            continue
        solved += 1
        cost = 0.0
        for i in range(n):
            e = _sq_residual(A, b, x, i)
            cost += e if e < th2 else th2
            if cost >= best_cost:       # the sum only grows: this one cannot win
                break
        if cost < best_cost:
            best_cost = cost
            best_x[:] = x
            improved = True
    return best_cost, improved, solved


@nb.njit(cache=True, nogil=True)
def _normal(A, b, mask, N, r):
    """N = A_m^T A_m, r = A_m^T b_m over the tracks with mask[i]; returns their count."""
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


@nb.njit(cache=True, nogil=True)
def _cholesky6(N, L):
    """Lower Cholesky factor of the 6x6 N into L; False when N is not positive definite."""
    for j in range(6):
        s = N[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, 6):
            t = N[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@nb.njit(cache=True, nogil=True)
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


@nb.njit(cache=True, nogil=True)
def lstsq_masked(A, b, mask, x):
    """``min |A_m x - b_m|`` over the tracks with mask[i], into x (6,): the normal equations by
    Cholesky, or SVD least squares when they are not positive definite. Returns False when
    the masked system is rank deficient (x then undefined)."""
    N = np.empty((6, 6))
    r = np.empty(6)
    L = np.empty((6, 6))
    _normal(A, b, mask, N, r)
    if _cholesky6(N, L):
        _chol_solve(L, r, x)
        return True
    rows = np.flatnonzero(np.repeat(mask, 2))
    Am = np.ascontiguousarray(A[rows])
    sol, _, rank, _ = np.linalg.lstsq(Am, b[rows], -1.0)
    if rank < 6:
        return False
    x[:] = sol
    return True


@nb.njit(cache=True, nogil=True)
def refit_twist(A, b, inl, s2_min, chi2, max_rounds):
    """The refit of ``flow.twist_from_tracks``: least squares on the inliers, residual scale
    ``s2 = max(sum_inl e2 / max(2 n - 8, 1), s2_min)``, re-gate at ``e2 < chi2 s2``; repeated
    until the inlier set stops changing, fewer than 3 pass, or ``max_rounds`` fits.

    inl (N,) bool: the starting inliers (overwritten with the final ones, those of the last fit).
    Returns ``(status, x (6,), s2, Ninv (6, 6))``: status 0 ok, 1 a fit was rank deficient
    ("inliers do not fix the twist"), 2 the final normal matrix is not positive definite
    ("not observable"); Ninv = (A_inl^T A_inl)^-1 of the final inliers, symmetric.
    """
    n = A.shape[0] // 2
    x = np.empty(6)
    Ninv = np.zeros((6, 6))
    s2 = 0.0
    n_w = 0
    for i in range(n):
        n_w += inl[i]
    new = np.empty(n, np.bool_)
    e2 = np.empty(n)
    for it in range(max_rounds):
        if not lstsq_masked(A, b, inl, x):
            return 1, x, s2, Ninv
        tot = 0.0
        for i in range(n):
            e2[i] = _sq_residual(A, b, x, i)
            if inl[i]:
                tot += e2[i]
        # dof 2n - 6, minus 2 so that E[s_true^2 / s^2] = 1 (the mean of 1/chi^2_nu is 1/(nu-2))
        s2 = max(tot / max(2 * n_w - 8, 1), s2_min)
        thr = chi2 * s2
        n_new = 0
        same = True
        for i in range(n):
            new[i] = e2[i] < thr
            n_new += new[i]
            if new[i] != inl[i]:
                same = False
        if it == max_rounds - 1 or n_new < 3 or (n_new == n_w and same):
            break
        inl[:] = new
        n_w = n_new
    N = np.empty((6, 6))
    r = np.empty(6)
    L = np.empty((6, 6))
    _normal(A, b, inl, N, r)
    if not _cholesky6(N, L):
        return 2, x, s2, Ninv
    e = np.empty(6)
    col = np.empty(6)
    for j in range(6):
        e[:] = 0.0
        e[j] = 1.0
        _chol_solve(L, e, col)
        Ninv[:, j] = col
    for p in range(6):
        for q in range(p):
            v = 0.5 * (Ninv[p, q] + Ninv[q, p])
            Ninv[p, q] = v
            Ninv[q, p] = v
    return 0, x, s2, Ninv
