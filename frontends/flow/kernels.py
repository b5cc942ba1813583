"""The inner loops of the optical-flow twist in numpy and OpenCV: the KLT prediction and track
selection, the 3-point RANSAC hypotheses, the refit (see frontends.flow.twist). The default
implementation (``frontends.core.backend``); ``frontends.flow.kernels_numba`` has the same
functions compiled, with the same results (to rounding: sums run in another order).

At tens of tracks numpy's per-call overhead, not the arithmetic, is the cost, so every batch
of RANSAC hypotheses is solved and scored at once (the 6x6 systems as one stack, every
hypothesis' residuals as one matrix product), and the refit forms each track's share of the
normal equations once, so that a fit on any inlier set is one product and a 6x6 Cholesky solve.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["motion_rows", "predict_pixels", "klt_found", "ransac_batch", "sq_residuals", "lstsq_masked",
           "refit_twist", "DET_MIN"]

DET_MIN = 1e-12      # |det| of a 3-track system at or below this: the sample is not solved


def motion_rows(xy, rho):
    """The motion field of normalised points xy (N, 2) at inverse depths rho (N,) as rows
    (2N, 6): ``pdot_i = [B(p_i) A(p_i) rho_i] [omega; v]`` (``flow.motion_field_matrix``)."""
    x, y = xy[:, 0], xy[:, 1]
    M = np.empty((len(xy), 2, 6))
    xy_ = x * y
    M[:, 0, 0] = xy_
    M[:, 0, 1] = -1.0 - x * x
    M[:, 0, 2] = y
    M[:, 0, 3] = -rho
    M[:, 0, 4] = 0.0
    M[:, 0, 5] = x * rho
    M[:, 1, 0] = 1.0 + y * y
    M[:, 1, 1] = -xy_
    M[:, 1, 2] = -x
    M[:, 1, 3] = 0.0
    M[:, 1, 4] = -rho
    M[:, 1, 5] = y * rho
    return M.reshape(-1, 6)


def predict_pixels(p0, Kinv, K, T_wc, xi, dt, min_inv_depth):
    """Where pixels p0 (N, 2) of an undistorted camera (K, its inverse Kinv) should land after
    dt under the camera twist xi = [omega; v] (camera frame), the points on the mat plane
    z_world = 0 seen from T_wc (4x4): ``xy1 = xy0 + M(xy0, rho) xi dt`` (``flow.inverse_depth``;
    a point whose depth is unknown, rho <= min_inv_depth, moves with the rotation only).
    A non-finite coordinate stays as in p0. Returns float32 (N, 2).

    With h = [x, y, 1] the rotational flow is a quadratic form of h and rho a linear one, so
    the whole map is a few (N, 3) products."""
    h = np.ones((len(p0), 3))
    h[:, :2] = p0
    h = h @ Kinv.T                                         # [x, y, 1]
    rho = h @ (-T_wc[2, :3] / T_wc[2, 3])
    rho = np.where(rho > min_inv_depth, rho, 0.0)
    w0, w1, w2, v0, v1, v2 = np.asarray(xi, dtype=float).tolist()
    # x' = h^T Qx h + rho (a_x . h), y' likewise: the motion field (``motion_rows``)
    # x' = w0 x y - w1 (1 + x^2) + w2 y - rho v0 + rho x v2
    # y' = w0 (1 + y^2) - w1 x y - w2 x - rho v1 + rho y v2
    Q = np.array([[-w1, 0.0, 0.0, 0.0, -w1, -w2],
                  [w0, 0.0, w2, 0.0, w0, 0.0],
                  [0.0, 0.0, -w1, 0.0, 0.0, w0]])         # [Qx | Qy]
    a = np.array([[v2, 0.0], [0.0, v2], [-v0, -v1]])      # [a_x a_y]
    hq = (h @ Q).reshape(-1, 2, 3)
    hq *= h[:, None, :]
    d = hq.sum(axis=2) + rho[:, None] * (h @ a)            # (N, 2) flow
    d *= dt
    d += h[:, :2]                                          # [x1, y1]
    px = d @ K[:2, :2].T + K[:2, 2]
    return np.where(np.isfinite(px), px, p0).astype(np.float32)


def klt_found(p1, status, err, w, h):
    """The tracks KLT found (status 1) that end inside the w x h image, and the median of their
    patch differences err (in double precision; inf when none): ``(ok (N,) bool, median)``."""
    x, y = p1[:, 0], p1[:, 1]
    ok = (status == 1) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    vals = err[ok].astype(float)
    m = len(vals)
    if m == 0:
        return ok, np.inf
    vals.sort()
    return ok, float(vals[m // 2] if m % 2 else 0.5 * (vals[m // 2 - 1] + vals[m // 2]))


def sq_residuals(A, b, x):
    """|A_i x - b_i|^2 of every track (N,) (rows 2i, 2i + 1)."""
    r = A @ x - b
    r *= r
    return r[0::2] + r[1::2]


def ransac_batch(A, b, idx, th2, best_cost, best_x, best_e2=None):
    """Score the hypotheses of the samples idx (k, 3) (track indices) by MSAC,
    ``sum_i min(|A_i x - b_i|^2, th2)``. Samples with a repeated track or |det| <= DET_MIN are
    skipped. The first hypothesis whose cost is below ``best_cost`` and below every later one
    replaces best_x (in place), and its squared residuals (N,) fill best_e2 when given (the
    caller's inlier count, without another pass). Returns ``(best cost, improved, samples
    solved)``.

    All at once: the 6x6 systems of the samples as one stack, one batched determinant (a repeated
    track makes a singular matrix, which ``np.linalg.det`` takes and ``np.linalg.solve`` would
    raise on for the whole stack: the gate and the repeated tracks are masked together before
    the solve), every hypothesis' residuals as one (2N, 6) x (6, k) product."""
    n = len(A) // 2
    i0, i1, i2 = idx.T
    flat = idx.ravel()
    H = A.reshape(n, 2, 6).take(flat, 0).reshape(-1, 6, 6)
    g = b.reshape(n, 2).take(flat, 0).reshape(-1, 6, 1)
    good = np.abs(np.linalg.det(H)) > DET_MIN             # NaN: False
    good &= i0 != i1
    good &= i0 != i2
    good &= i1 != i2
    solved = int(np.count_nonzero(good))
    if solved < len(good):
        H, g = H[good], g[good]
    if solved == 0:
        return best_cost, False, 0
    X = np.linalg.solve(H, g)                              # (k, 6, 1)
    E = A @ X[..., 0].T                                    # (2N, k)
    E -= b[:, None]
    E *= E
    e2 = E[0::2]
    e2 += E[1::2]                                          # (N, k)
    cost = np.add.reduce(np.minimum(e2, th2), axis=0)
    j = int(cost.argmin())                                 # the first of the least
    if not cost[j] < best_cost:
        return best_cost, False, solved
    best_x[:] = X[j, :, 0]
    if best_e2 is not None:
        best_e2[:] = e2[:, j]
    return float(cost[j]), True, solved


def _normal_shares(A, b):
    """Each track's share of the normal equations, ``A_i^T [A_i b_i]`` (N, 42): a fit on the
    tracks of a mask m is then ``(m @ G).reshape(6, 7) = [A_m^T A_m | A_m^T b_m]``."""
    n = len(A) // 2
    A3 = A.reshape(n, 2, 6)
    Ab = np.concatenate((A3, b.reshape(n, 2, 1)), axis=2)             # (N, 2, 7)
    return np.matmul(A3.transpose(0, 2, 1), Ab).reshape(n, 42)


def lstsq_masked(A, b, mask, x):
    """``min |A_m x - b_m|`` over the tracks with mask[i], into x (6,), through the 6x6 normal
    equations (Cholesky). Returns False when they are not positive definite -- the masked
    system is rank deficient to working precision (x then undefined)."""
    rows = np.repeat(mask, 2)
    Am, bm = A[rows], b[rows]
    ok, sol = cv2.solve(Am.T @ Am, (Am.T @ bm).reshape(6, 1), flags=cv2.DECOMP_CHOLESKY)
    if ok:
        x[:] = sol.ravel()
    return bool(ok)


def refit_twist(A, b, inl, s2_min, chi2, max_rounds):
    """The refit of ``flow.twist_from_tracks``: least squares on the inliers, residual scale
    ``s2 = max(sum_inl e2 / max(2 n - 8, 1), s2_min)``, re-gate at ``e2 < chi2 s2``; repeated
    until the inlier set stops changing, fewer than 3 pass, or ``max_rounds`` fits.

    inl (N,) bool: the starting inliers (overwritten with the final ones, those of the last fit).
    Returns ``(status, x (6,), s2, Ninv (6, 6))``: status 0 ok, 1 a fit was rank deficient
    ("inliers do not fix the twist"), 2 the final normal matrix is not positive definite
    ("not observable"); Ninv = (A_inl^T A_inl)^-1 of the final inliers, symmetric.
    """
    G = _normal_shares(A, b)
    cur = inl.copy()
    n_w = int(np.count_nonzero(cur))
    x, s2, Ninv = np.full(6, np.nan), 0.0, np.zeros((6, 6))
    for it in range(max_rounds):
        Gm = (cur @ G).reshape(6, 7)
        N = Gm[:, :6]
        ok, sol = cv2.solve(N, Gm[:, 6:], flags=cv2.DECOMP_CHOLESKY)
        if not ok:
            inl[:] = cur
            return 1, x, s2, Ninv
        x = sol.ravel()
        e2 = sq_residuals(A, b, x)
        # dof 2n - 6, minus 2 so that E[s_true^2 / s^2] = 1 (the mean of 1/chi^2_nu is 1/(nu-2))
        s2 = max(float(e2 @ cur) / max(2 * n_w - 8, 1), s2_min)
        new = e2 < chi2 * s2
        n_new = int(np.count_nonzero(new))
        if it == max_rounds - 1 or n_new < 3 or (n_new == n_w and not np.count_nonzero(new ^ cur)):
            break
        cur, n_w = new, n_new
    inl[:] = cur
    ok, Ni = cv2.invert(np.ascontiguousarray(N), flags=cv2.DECOMP_CHOLESKY)
    if not ok:
        return 2, x, s2, Ninv
    Ni += Ni.T
    Ni *= 0.5
    return 0, x, s2, Ni
