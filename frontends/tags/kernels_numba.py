"""Compiled inner loops (numba) of the tag pose: DLT, pose from homography, reprojection
with its Jacobian, Gauss-Newton refinement (see frontends.tags.pose).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from frontends.core.kernels_numba import _chol_solve, _cholesky, _normal

__all__ = ["dlt", "pose_from_h", "so3_exp", "reproject", "gauss_newton", "tag_fit"]


_SQRT2 = np.sqrt(2.0)


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _mm3(A, B):
    """A @ B of 3x3 matrices (by hand: numba's matmul goes through BLAS, with seconds of compile
    time and call overhead, for 27 multiplications)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _mv3(A, v):
    """A @ v of a 3x3 matrix and a 3-vector."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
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


@nb.njit(cache=True, nogil=True, error_model="numpy")
def tag_fit(X, xy, R_cb, t_cb, fx, fy, refine, max_iters, tol):
    """The compiled twin of ``frontends.tags.kernels.tag_fit``: the same contract (status codes,
    outputs), the same results to rounding."""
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
