"""Compiled inner loops (numba) of the optical-flow twist: the KLT prediction and track
selection, the 3-point RANSAC hypotheses, and the refit (see frontends.flow.twist).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from frontends.core.kernels_numba import _chol_solve, _cholesky, _normal

__all__ = ["motion_rows", "predict_pixels", "klt_found", "ransac_batch", "sq_residuals", "lstsq_masked",
           "refit_twist", "DET_MIN"]

DET_MIN = 1e-12      # |det| of a 3-track system at or below this: the sample is not solved


@nb.njit(cache=True, nogil=True, error_model="numpy")
def motion_rows(xy, rho):
    """The motion field of normalised points xy (N, 2) at inverse depths rho (N,) as rows
    (2N, 6): ``pdot_i = [B(p_i) A(p_i) rho_i] [omega; v]`` (``flow.motion_field_matrix``)."""
    n = xy.shape[0]
    A = np.empty((2 * n, 6))
    for i in range(n):
        x, y, r = xy[i, 0], xy[i, 1], rho[i]
        A[2 * i, 0] = x * y
        A[2 * i, 1] = -(1.0 + x * x)
        A[2 * i, 2] = y
        A[2 * i, 3] = -r
        A[2 * i, 4] = 0.0
        A[2 * i, 5] = x * r
        A[2 * i + 1, 0] = 1.0 + y * y
        A[2 * i + 1, 1] = -x * y
        A[2 * i + 1, 2] = -x
        A[2 * i + 1, 3] = 0.0
        A[2 * i + 1, 4] = -r
        A[2 * i + 1, 5] = y * r
    return A


@nb.njit(cache=True, nogil=True, error_model="numpy")
def predict_pixels(p0, Kinv, K, T_wc, xi, dt, min_inv_depth):
    """Where pixels p0 (N, 2) of an undistorted camera (K, its inverse Kinv) should land after
    dt under the camera twist xi = [omega; v] (camera frame), the points on the mat plane
    z_world = 0 seen from T_wc (4x4): ``xy1 = xy0 + M(xy0, rho) xi dt`` (``flow.inverse_depth``;
    a point whose depth is unknown, rho <= min_inv_depth, moves with the rotation only).
    A non-finite coordinate stays as in p0. Returns float32 (N, 2)."""
    n = p0.shape[0]
    out = np.empty((n, 2), np.float32)
    r0, r1, r2, pz = T_wc[2, 0], T_wc[2, 1], T_wc[2, 2], T_wc[2, 3]
    for i in range(n):
        u, v = p0[i, 0], p0[i, 1]
        x = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
        y = Kinv[1, 0] * u + Kinv[1, 1] * v + Kinv[1, 2]
        rho = -(x * r0 + y * r1 + r2) / pz
        if not rho > min_inv_depth:
            rho = 0.0
        xd = (x * y * xi[0] - (1.0 + x * x) * xi[1] + y * xi[2] - rho * xi[3] + x * rho * xi[5]) * dt
        yd = ((1.0 + y * y) * xi[0] - x * y * xi[1] - x * xi[2] - rho * xi[4] + y * rho * xi[5]) * dt
        x1, y1 = x + xd, y + yd
        pu = K[0, 0] * x1 + K[0, 1] * y1 + K[0, 2]
        pv = K[1, 0] * x1 + K[1, 1] * y1 + K[1, 2]
        out[i, 0] = pu if np.isfinite(pu) else u
        out[i, 1] = pv if np.isfinite(pv) else v
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy")
def klt_found(p1, status, err, w, h):
    """The tracks KLT found (status 1) that end inside the w x h image, and the median of their
    patch differences err (inf when none): ``(ok (N,) bool, median)``."""
    n = p1.shape[0]
    ok = np.empty(n, np.bool_)
    vals = np.empty(n)
    m = 0
    for i in range(n):
        x, y = p1[i, 0], p1[i, 1]
        good = status[i] == 1 and x >= 0 and x <= w - 1 and y >= 0 and y <= h - 1
        ok[i] = good
        if good:
            vals[m] = err[i]
            m += 1
    if m == 0:
        return ok, np.inf
    return ok, np.median(vals[:m])


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _sq_residual(A, b, x, i):
    """|A_i x - b_i|^2 of track i (rows 2i, 2i + 1)."""
    e0 = -b[2 * i]
    e1 = -b[2 * i + 1]
    for k in range(6):
        e0 += A[2 * i, k] * x[k]
        e1 += A[2 * i + 1, k] * x[k]
    return e0 * e0 + e1 * e1


@nb.njit(cache=True, nogil=True, error_model="numpy")
def sq_residuals(A, b, x):
    """|A_i x - b_i|^2 of every track (N,)."""
    n = A.shape[0] // 2
    out = np.empty(n)
    for i in range(n):
        out[i] = _sq_residual(A, b, x, i)
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy")
def ransac_batch(A, b, idx, th2, best_cost, best_x, best_e2=None):
    """Score the hypotheses of the samples idx (k, 3) (track indices) by MSAC,
    ``sum_i min(|A_i x - b_i|^2, th2)``. Samples with a repeated track or |det| <= DET_MIN are
    skipped. The first hypothesis whose cost is below ``best_cost`` and below every later one
    replaces best_x (in place), and its squared residuals (N,) fill best_e2 when given.
    Returns ``(best cost, improved, samples solved)``."""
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
    if improved and best_e2 is not None:
        for i in range(n):
            best_e2[i] = _sq_residual(A, b, best_x, i)
    return best_cost, improved, solved


@nb.njit(cache=True, nogil=True, error_model="numpy")
def lstsq_masked(A, b, mask, x):
    """``min |A_m x - b_m|`` over the tracks with mask[i], into x (6,), through the 6x6 normal
    equations (Cholesky). Returns False when they are not positive definite -- the masked
    system is rank deficient to working precision (x then undefined)."""
    N = np.empty((6, 6))
    r = np.empty(6)
    L = np.empty((6, 6))
    _normal(A, b, mask, N, r)
    if not _cholesky(N, L):
        return False
    _chol_solve(L, r, x)
    return True


@nb.njit(cache=True, nogil=True, error_model="numpy")
def refit_twist(A, b, inl, s2_min, chi2, max_rounds):
    """The compiled twin of ``frontends.flow.kernels.refit_twist``: the same contract (inputs,
    the inliers overwritten, status codes, outputs), the same results to rounding."""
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
    if not _cholesky(N, L):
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
