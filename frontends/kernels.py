"""Compiled inner loops (numba) of the frontends: the optical-flow twist's 3-point RANSAC and
refit, and the tag pose's DLT, pose from homography and Gauss-Newton refinement.

At ~100 tracks or ~25 tag corners a frame the algebra is a few thousand floating-point
operations; as numpy it was ~40 calls of 2-10 us each per stage (issue 6: 0.3-0.4 ms a frame for
the twist, 0.16 ms for the tag pose, the largest Python costs of the frontends). Here every loop
runs compiled, on the same formulas and the same decisions as the numpy code it replaced, to
rounding (tests/test_kernels.py, tests/bench_tagpose.py).

Twist (``frontends.flow`` keeps the drawing of the samples and the adaptive hypothesis count, so
the random stream and the hypotheses are unchanged):

- ``ransac_batch``: solve the exact 6x6 system of every 3-track sample (LU with partial pivoting,
  which gives the determinant that drops near-singular samples too) and score it by MSAC,
  keeping the first best;
- ``lstsq_masked``: least squares on a subset of the tracks through the 6x6 normal equations
  (Cholesky; False when they are not positive definite: rank deficient);
- ``refit_twist``: the iterated refit and re-gating of ``flow.twist_from_tracks`` and the
  inverse of the final normal matrix (the covariance's).

Systems are the motion field ``A xi = b`` of N tracks as (2N, 6) rows (x then y of each track,
``flow.motion_field_matrix`` reshaped) and b (2N,).

Tag pose (``frontends.tagpose``, which keeps the id handling, the consensus over tags for wrong
ids and the covariance): ``dlt``, ``pose_from_h``, ``reproject``, ``gauss_newton`` and
``tag_fit``, all of them for one point set.

Measurement checks (``frontends.measurements``): ``all_finite`` and ``covariance_status`` (finite,
symmetric, positive definite), a few microseconds of numpy and LAPACK wrappers each before.

Compiled on first use and cached on disk (``cache=True``: later processes load the machine code).
"""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["motion_rows", "predict_pixels", "klt_found", "ransac_batch", "sq_residuals", "lstsq_masked", "refit_twist", "DET_MIN",
           "dlt", "pose_from_h", "so3_exp", "reproject", "gauss_newton", "tag_fit",
           "all_finite", "covariance_status"]

DET_MIN = 1e-12      # |det| of a 3-track system at or below this: the sample is not solved


@nb.njit(cache=True, nogil=True)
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


@nb.njit(cache=True, nogil=True)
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


@nb.njit(cache=True, nogil=True)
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


@nb.njit(cache=True, nogil=True)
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


# ----------------------------------------------------------------------------------------------
# Tag pose (``frontends.tagpose``): DLT homography of one point set, the pose it gives, the
# reprojection residual with its Jacobian, and the Gauss-Newton refinement.

_SQRT2 = np.sqrt(2.0)


@nb.njit(cache=True, nogil=True)
def _hartley(P, out):
    """Centre the points P (N, 2) and scale them to a mean distance of sqrt(2) into out;
    returns (centroid x, centroid y, scale)."""
    n = P.shape[0]
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += P[i, 0]
        cy += P[i, 1]
    cx /= n
    cy /= n
    dsum = 0.0
    for i in range(n):
        dsum += np.hypot(P[i, 0] - cx, P[i, 1] - cy)
    k = _SQRT2 * n / max(dsum, 1e-300)
    for i in range(n):
        out[i, 0] = (P[i, 0] - cx) * k
        out[i, 1] = (P[i, 1] - cy) * k
    return cx, cy, k


@nb.njit(cache=True, nogil=True)
def _flatness(P):
    """Smallest over largest eigenvalue of the 2x2 scatter of centred points P (N, 2)."""
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    for i in range(P.shape[0]):
        sxx += P[i, 0] * P[i, 0]
        sxy += P[i, 0] * P[i, 1]
        syy += P[i, 1] * P[i, 1]
    half_tr = 0.5 * (sxx + syy)
    disc = np.sqrt(max(half_tr * half_tr - (sxx * syy - sxy * sxy), 0.0))
    return (half_tr - disc) / max(half_tr + disc, 1e-300)


@nb.njit(cache=True, nogil=True)
def _mm3(A, B):
    """A @ B of 3x3 matrices (by hand: numba's matmul goes through BLAS, with seconds of compile
    time and call overhead, for 27 multiplications)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@nb.njit(cache=True, nogil=True)
def _mv3(A, v):
    """A @ v of a 3x3 matrix and a 3-vector."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
    return out


@nb.njit(cache=True, nogil=True)
def dlt(src, dst):
    """DLT homography ``dst ~ H src`` of one point set (N, 2), N >= 4, with Hartley
    normalisation; h is the eigenvector of the smallest eigenvalue of the 9x9 ``A^T A``
    (LAPACK's syevd). Returns ``(H (3, 3), quality)``, quality as ``tagpose.homography_dlt``:
    the smaller of the eigenvalue ratio w_2 / w_9 and the flatness of either point set."""
    n = src.shape[0]
    s = np.empty((n, 2))
    d = np.empty((n, 2))
    cs0, cs1, ks = _hartley(src, s)
    cd0, cd1, kd = _hartley(dst, d)
    AtA = np.zeros((9, 9))
    ax = np.zeros(9)
    ay = np.zeros(9)
    for i in range(n):
        sx, sy, dx, dy = s[i, 0], s[i, 1], d[i, 0], d[i, 1]
        ax[0], ax[1], ax[2] = sx, sy, 1.0
        ax[6], ax[7], ax[8] = -dx * sx, -dx * sy, -dx
        ay[3], ay[4], ay[5] = sx, sy, 1.0
        ay[6], ay[7], ay[8] = -dy * sx, -dy * sy, -dy
        for p in range(9):
            for q in range(p, 9):
                AtA[p, q] += ax[p] * ax[q] + ay[p] * ay[q]
    for p in range(9):
        for q in range(p):
            AtA[p, q] = AtA[q, p]
    w, V = np.linalg.eigh(AtA)
    Hn = np.empty((3, 3))
    for p in range(3):
        for q in range(3):
            Hn[p, q] = V[3 * p + q, 0]
    # H = Td^-1 Hn Ts, Ts = [ks I, -ks c_s; 0 1], Td^-1 = [I / kd, c_d; 0 1] (c: centroids)
    Ts = np.zeros((3, 3))
    Ts[0, 0] = ks
    Ts[1, 1] = ks
    Ts[0, 2] = -ks * cs0
    Ts[1, 2] = -ks * cs1
    Ts[2, 2] = 1.0
    Tdi = np.zeros((3, 3))
    Tdi[0, 0] = 1.0 / kd
    Tdi[1, 1] = 1.0 / kd
    Tdi[0, 2] = cd0
    Tdi[1, 2] = cd1
    Tdi[2, 2] = 1.0
    H = _mm3(Tdi, _mm3(Hn, Ts))
    cond = w[1] / max(w[8], 1e-300)
    return H, min(cond, _flatness(s), _flatness(d))


@nb.njit(cache=True, nogil=True)
def pose_from_h(H, src):
    """One homography (3, 3) from the mat plane to normalised image coordinates, fitted on the
    plane points src (N, 2) -> ``(R_cam_world, p_cam_world, ok)``: the sign of H puts the
    majority of the points in front of the camera (ok when all are), ``T = T_hat / ||R1_hat||``,
    R from the SVD of ``[R1 R2 R1 x R2]`` with the determinant fix (``tagpose.pose_from_homography``)."""
    n = src.shape[0]
    n_front = 0
    n_back = 0
    for i in range(n):
        depth = H[2, 0] * src[i, 0] + H[2, 1] * src[i, 1] + H[2, 2]
        if depth > 0:
            n_front += 1
        elif depth < 0:
            n_back += 1
    if n_front * 2 < n:
        sign, ok = -1.0, n_back == n
    else:
        sign, ok = 1.0, n_front == n
    scale = sign / np.sqrt(H[0, 0] ** 2 + H[1, 0] ** 2 + H[2, 0] ** 2)
    a0, a1, a2 = H[0, 0] * scale, H[1, 0] * scale, H[2, 0] * scale
    b0, b1, b2 = H[0, 1] * scale, H[1, 1] * scale, H[2, 1] * scale
    M = np.empty((3, 3))
    M[0, 0], M[0, 1], M[0, 2] = a0, b0, a1 * b2 - a2 * b1
    M[1, 0], M[1, 1], M[1, 2] = a1, b1, a2 * b0 - a0 * b2
    M[2, 0], M[2, 1], M[2, 2] = a2, b2, a0 * b1 - a1 * b0
    U, _, Vt = np.linalg.svd(M)
    R = _mm3(U, Vt)
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]) - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
    if not det > 0:    # R = UV - (1 - sign(det)) u3 v3^T
        c = 1.0 - np.sign(det)
        for p in range(3):
            for q in range(3):
                R[p, q] -= c * U[p, 2] * Vt[2, q]
    p = np.empty(3)
    for k in range(3):
        p[k] = H[k, 2] * scale
    return R, p, ok


@nb.njit(cache=True, nogil=True)
def so3_exp(d0, d1, d2):
    """Exp of a rotation vector (Rodrigues' formula; the identity below DBL_EPSILON)."""
    R = np.eye(3)
    theta = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if theta < 2.220446049250313e-16:
        return R
    c, s = np.cos(theta), np.sin(theta)
    c1, it = 1.0 - c, 1.0 / theta
    x, y, z = d0 * it, d1 * it, d2 * it
    R[0, 0], R[0, 1], R[0, 2] = c + c1 * x * x, c1 * x * y - s * z, c1 * x * z + s * y
    R[1, 0], R[1, 1], R[1, 2] = c1 * x * y + s * z, c + c1 * y * y, c1 * y * z - s * x
    R[2, 0], R[2, 1], R[2, 2] = c1 * x * z - s * y, c1 * y * z + s * x, c + c1 * z * z
    return R


@nb.njit(cache=True, nogil=True)
def reproject(R_wb, p_wb, X, xy, R_cb, t_cb, fx, fy, r, J, z, want_J):
    """Residuals ``r = f (pi(p_cam) - xy)`` (2N,: x, y of each point) of the world points X (N, 3)
    under the body pose (R_wb, p_wb), the camera at T_cam_body = (R_cb, t_cb), and with want_J
    the Jacobian J (2N, 6) for the right perturbation ``R_wb Exp(dtheta), p_wb + R_wb drho``:
    ``dp_body = [p_body]x dtheta - drho``, ``dp_cam = R_cb dp_body``,
    ``dpi = (1/z) [[1, 0, -x], [0, 1, -y]] dp_cam``. z (N,) receives the depths; returns their
    minimum."""
    zmin = np.inf
    for i in range(X.shape[0]):
        e0, e1, e2 = X[i, 0] - p_wb[0], X[i, 1] - p_wb[1], X[i, 2] - p_wb[2]
        b0 = R_wb[0, 0] * e0 + R_wb[1, 0] * e1 + R_wb[2, 0] * e2        # p_body = R_wb^T (X - p)
        b1 = R_wb[0, 1] * e0 + R_wb[1, 1] * e1 + R_wb[2, 1] * e2
        b2 = R_wb[0, 2] * e0 + R_wb[1, 2] * e1 + R_wb[2, 2] * e2
        c0 = R_cb[0, 0] * b0 + R_cb[0, 1] * b1 + R_cb[0, 2] * b2 + t_cb[0]
        c1 = R_cb[1, 0] * b0 + R_cb[1, 1] * b1 + R_cb[1, 2] * b2 + t_cb[1]
        c2 = R_cb[2, 0] * b0 + R_cb[2, 1] * b1 + R_cb[2, 2] * b2 + t_cb[2]
        z[i] = c2
        zmin = min(zmin, c2)
        iz = 1.0 / c2
        x, y = c0 * iz, c1 * iz
        r[2 * i] = fx * (x - xy[i, 0])
        r[2 * i + 1] = fy * (y - xy[i, 1])
        if want_J:
            for row in range(2):
                f = fx if row == 0 else fy
                u = x if row == 0 else y
                # D R_cb with D = f/z [e_row - u e_z]: one row of dpi/dp_cam times R_cb
                d0 = f * iz * (R_cb[row, 0] - u * R_cb[2, 0])
                d1 = f * iz * (R_cb[row, 1] - u * R_cb[2, 1])
                d2 = f * iz * (R_cb[row, 2] - u * R_cb[2, 2])
                k = 2 * i + row
                J[k, 0] = d1 * b2 - d2 * b1               # (D R_cb) [p_body]x
                J[k, 1] = d2 * b0 - d0 * b2
                J[k, 2] = d0 * b1 - d1 * b0
                J[k, 3] = -d0
                J[k, 4] = -d1
                J[k, 5] = -d2
    return zmin


@nb.njit(cache=True, nogil=True)
def _normal_eq(J, r, all_rows, G, g):
    """G = J^T J (6, 6) and g = -J^T r (``_normal`` over every point: all_rows is all True);
    returns r^T r."""
    _normal(J, r, all_rows, G, g)
    cost = 0.0
    for k in range(r.shape[0]):
        cost += r[k] * r[k]
    for p in range(6):
        g[p] = -g[p]
    return cost


@nb.njit(cache=True, nogil=True)
def gauss_newton(R, p, X, xy, R_cb, t_cb, fx, fy, max_iters, tol, r, J):
    """Gauss-Newton on the reprojection error over the right perturbation of the body pose
    (R, p), from the residual r and Jacobian J (2N,), (2N, 6) already evaluated there. A step
    that would raise the cost (or put a point behind the camera) is halved, up to 6 times, else
    the loop ends; a step below tol (rad, m) is the last: applied, with r moved by its linear
    prediction ``r + J delta`` (second-order error ~tol^2), which saves one evaluation.
    Returns (R, p) at the solution; r and J are left as they are there (J: of the last
    evaluation, the covariance's)."""
    n = X.shape[0]
    rn = np.empty(2 * n)
    Jn = np.empty((2 * n, 6))
    z = np.empty(n)
    G = np.empty((6, 6))
    g = np.empty(6)
    L = np.empty((6, 6))
    delta = np.empty(6)
    all_rows = np.ones(n, np.bool_)
    cost = _normal_eq(J, r, all_rows, G, g)
    tol2 = tol * tol
    for _ in range(max_iters):
        if not _cholesky(G, L):
            break
        _chol_solve(L, g, delta)
        d2 = 0.0
        for q in range(6):
            d2 += delta[q] * delta[q]
        last = d2 < tol2
        accepted = False
        for _h in range(6):
            dR = so3_exp(delta[0], delta[1], delta[2])
            Rn = _mm3(R, dR)
            pn = np.empty(3)
            for k in range(3):
                pn[k] = p[k] + R[k, 0] * delta[3] + R[k, 1] * delta[4] + R[k, 2] * delta[5]
            if last:
                for k in range(2 * n):
                    s = 0.0
                    for q in range(6):
                        s += J[k, q] * delta[q]
                    r[k] += s
                return Rn, pn
            zmin = reproject(Rn, pn, X, xy, R_cb, t_cb, fx, fy, rn, Jn, z, True)
            cn = 0.0
            for k in range(2 * n):
                cn += rn[k] * rn[k]
            if cn <= cost * (1 + 1e-12) + 1e-300 and zmin > 0:      # NaN: False
                accepted = True
                break
            for q in range(6):
                delta[q] *= 0.5
        if not accepted:
            break
        R, p = Rn, pn
        for k in range(2 * n):
            r[k] = rn[k]
            for q in range(6):
                J[k, q] = Jn[k, q]
        cost = _normal_eq(J, r, all_rows, G, g)
    return R, p


@nb.njit(cache=True, nogil=True)
def tag_fit(X, xy, R_cb, t_cb, fx, fy, refine, max_iters, tol):
    """Body pose from the world points X (N, 3) on the mat plane and their normalised image
    points xy (N, 2): DLT homography -> camera pose -> body pose (through T_cam_body =
    (R_cb, t_cb)) -> Gauss-Newton on the reprojection error (``refine``).

    Returns ``(status, T_world_body (4, 4), r (2N,), JtJ (6, 6), ssr)``: status 0 ok, 1 the
    points are degenerate (collinear or coincident: quality <= 1e-9 or H not finite), 2 the
    points lie on both sides of the camera, 3 the refinement failed (residual not finite).
    r is the residual at the solution (pixels), JtJ the normal matrix of its Jacobian.
    """
    n = X.shape[0]
    T = np.eye(4)
    r = np.empty(2 * n)
    J = np.empty((2 * n, 6))
    G = np.zeros((6, 6))
    src = np.ascontiguousarray(X[:, :2])
    H, quality = dlt(src, xy)
    if not (quality > 1e-9 and np.isfinite(H).all()):
        return 1, T, r, G, np.nan
    R_cw, p_cw, ok = pose_from_h(H, src)
    if not ok:
        return 2, T, r, G, np.nan
    R_wc = R_cw.T.copy()
    # T_world_body = inv(T_cam_world) T_cam_body: R = R_wc R_cb, p = R_wc (t_cb - p_cw)
    R = _mm3(R_wc, R_cb)
    p = _mv3(R_wc, t_cb - p_cw)
    z = np.empty(n)
    reproject(R, p, X, xy, R_cb, t_cb, fx, fy, r, J, z, True)
    if refine:
        R, p = gauss_newton(R, p, X, xy, R_cb, t_cb, fx, fy, max_iters, tol, r, J)
    ssr = (r * r).sum()
    if not np.isfinite(ssr):
        return 3, T, r, G, ssr
    _normal(J, r, np.ones(n, np.bool_), G, np.empty(6))
    T[:3, :3] = R
    T[:3, 3] = p
    return 0, T, r, G, ssr


# ----------------------------------------------------------------------------------------------
# Measurement checks (``frontends.measurements``: every measurement is checked when it is built)

@nb.njit(cache=True, nogil=True)
def all_finite(a):
    """True when every entry of the array a is finite."""
    for x in a.flat:
        if not np.isfinite(x):
            return False
    return True


@nb.njit(cache=True, nogil=True)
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
