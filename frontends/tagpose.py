"""Body pose from the AprilTags of one camera frame, with an honest covariance.

The course method (DESIGN.md, course reports 000-002), made robust:

1. every corner p0..p4 of every tag -> normalised image coordinates (``Camera.normalize``, which
   undoes K and any distortion; see Cost) paired with its world point on the mat plane z = 0;
2. DLT homography with Hartley point normalisation (isotropic scaling of both point sets, so
   the 2N x 9 system is well conditioned), ``h = V_9`` (the null vector, taken from the 9x9
   normal matrix), sign so that the tag points are in front of the camera;
3. ``[R1 R2 T] = H`` (the coordinates are already normalised, so K^-1 is already applied),
   ``R`` from the SVD of ``[R1 R2 R1 x R2]`` with the determinant fix, ``T = T_hat / ||R1_hat||``;
   camera pose -> ``T_world_body = T_world_cam @ inv(T_body_cam)``;
4. Gauss-Newton on the reprojection error, parametrised directly as a RIGHT perturbation of
   ``T_world_body`` (Pose3 order [rotation, translation], body frame), so the Jacobian at the
   optimum gives the covariance in the convention of ``frontends.measurements`` without any
   transformation: ``cov = sigma^2 (J^T J)^-1``, sigma^2 pooled from the residual and the
   configured pixel_sigma_px (see the comment where it is computed: mean NEES 6 by design);
5. wrong tag ids: a tag whose own corners miss the fitted pose by more than ``outlier_px`` starts a
   consensus over tags (every pair of tags gives a homography hypothesis, all evaluated at once);
   the largest consensus (a strict majority) is refitted and the others are dropped and counted.

Pixel residuals are ``f * (projection - measurement)`` in the undistorted normalised image (exact
for the rectified course camera; with distortion the noise is stretched by the local distortion
Jacobian, a second-order effect for small distortion).

Cost (tests/bench_tagpose.py, 60 s simulated figure eight, ~5 tags per frame, one core of the
2-core project machine, shared with other jobs): 0.20-0.33 ms median per frame against 0.52-0.87 ms
for the straightforward implementation it replaced, timed interleaved in the same run (2.4-2.6x;
~0.17 ms when not interleaved with other code), with the same poses and covariances (1e-14 rad / m,
1e-11 relative); a frame with a wrong id (the consensus, unchanged) ~1.4 ms, 1.4x less. At tens of
points numpy's per-call overhead, not arithmetic, is the cost, so the per-frame path makes few
calls: the world points of every tag and the constants of the calibration are computed once per
calibration (``_constants``); without distortion K^-1 is applied inside the DLT and folded into the
Jacobian map instead of normalising the pixels first (the same numbers); a Gauss-Newton evaluation
is five array operations (``_evaluate``: residual, Jacobian and normal equations at once); 3x3 and
4x4 algebra (DLT denormalisation, pose from H, rigid transforms and Exp in the Gauss-Newton loop)
is on Python floats; 6x6 solves and 3x3 SVDs go through OpenCV and the 9x9 eigenproblem straight to
LAPACK (scipy), whose per-call overheads are a fraction of numpy.linalg's at these sizes. The
Gauss-Newton schedule (steps, tolerance, halving) is the original one: the result it stops at
differs from the fully converged optimum by ~1e-8 (up to ~5e-7), so fewer or other steps would
change the poses by more than rounding.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.linalg import lapack

from .config import TagPoseConfig
from .geometry import inv_T
from .measurements import TagPose

__all__ = ["estimate_tag_pose", "homography_dlt", "pose_from_homography", "reprojection",
           "refine_pose"]


# ----------------------------------------------------------------------------------------------
# Homography (batched over leading axes: one per pair of tags for the consensus over tags)

_SQRT2 = np.sqrt(2.0)


def homography_dlt(src: np.ndarray, dst: np.ndarray):
    """DLT homography ``dst ~ H src`` for point sets (..., N, 2), N >= 4.

    Both point sets are first moved to their centroid and scaled to a mean distance of sqrt(2)
    (Hartley & Zisserman, alg. 4.2); ``h`` is the right singular vector of the smallest singular
    value of the 2N x 9 system, taken as the eigenvector of the 9 x 9 ``A^T A`` (the same vector;
    with the normalisation its condition stays far from what doubles cannot hold, and it costs
    half of an SVD of A).

    Returns ``(H (..., 3, 3), quality (...,))``: quality is the smaller of ``(s_8 / s_1)^2`` of
    the normalised system (near 0: the homography is not unique) and the flatness of either point
    set (smallest / largest eigenvalue of its 2x2 scatter; 0 when the points are collinear).
    One point set (N, 2) takes a leaner path with the same algebra (``_homography_one``).
    """
    if src.ndim == 2:
        return _homography_one(src, dst)
    n = src.shape[-2]
    cs = src.sum(axis=-2) / n
    cd = dst.sum(axis=-2) / n
    s0 = src - cs[..., None, :]
    d0 = dst - cd[..., None, :]
    ks = _SQRT2 * n / np.maximum(np.sqrt((s0 * s0).sum(axis=-1)).sum(axis=-1), 1e-300)
    kd = _SQRT2 * n / np.maximum(np.sqrt((d0 * d0).sum(axis=-1)).sum(axis=-1), 1e-300)
    s = s0 * ks[..., None, None]
    d = d0 * kd[..., None, None]
    A = np.zeros(src.shape[:-2] + (n, 2, 9))
    A[..., 0, 0:2] = s
    A[..., 0, 2] = 1.0
    A[..., 0, 6:8] = -d[..., 0:1] * s
    A[..., 0, 8] = -d[..., 0]
    A[..., 1, 3:5] = s
    A[..., 1, 5] = 1.0
    A[..., 1, 6:8] = -d[..., 1:2] * s
    A[..., 1, 8] = -d[..., 1]
    A = A.reshape(src.shape[:-2] + (2 * n, 9))
    w, V = np.linalg.eigh(np.swapaxes(A, -1, -2) @ A)
    Hn = V[..., :, 0].reshape(src.shape[:-2] + (3, 3))       # h row-major: h11 h12 h13 h21 ...
    # Undo the normalisation: H = Td^-1 Hn Ts with Ts = [ks I, -ks c_s; 0 1] and
    # Td^-1 = [I / kd, c_d; 0 1] (c: centroids).
    Ts = np.zeros(src.shape[:-2] + (3, 3))
    Ts[..., 0, 0] = ks
    Ts[..., 1, 1] = ks
    Ts[..., :2, 2] = -ks[..., None] * cs
    Ts[..., 2, 2] = 1.0
    Tdi = np.zeros_like(Ts)
    Tdi[..., 0, 0] = 1.0 / kd
    Tdi[..., 1, 1] = Tdi[..., 0, 0]
    Tdi[..., :2, 2] = cd
    Tdi[..., 2, 2] = 1.0
    H = Tdi @ Hn @ Ts
    cond = w[..., 1] / np.maximum(w[..., -1], 1e-300)
    return H, np.minimum(cond, np.minimum(_flatness(s), _flatness(d)))


def _homography_one(src: np.ndarray, dst: np.ndarray):
    """``homography_dlt`` of one point set (N, 2), through ``_dlt`` (H as an array)."""
    H, quality = _dlt(np.asarray(src, dtype=float).T, -np.asarray(dst, dtype=float).T)
    return (np.full((3, 3), np.nan) if H is None else np.array(H)), quality


_DLT_TEMPLATES: dict = {}


def _dlt_buffers(n: int):
    """Per point count n: a fresh (9, n) buffer with the constant rows of ``_dlt`` filled in,
    ``1 / n`` as an (n, 1) column and ones (n,) (sums as products: no reduction wrappers)."""
    entry = _DLT_TEMPLATES.get(n)
    if entry is None:
        if len(_DLT_TEMPLATES) > 64:
            _DLT_TEMPLATES.clear()
        R = np.zeros((9, n))
        R[0] = R[3] = R[8] = 1.0
        entry = _DLT_TEMPLATES[n] = (R, np.full((n, 1), 1.0 / n), np.ones(n))
    return entry[0].copy(), entry[1], entry[2]


def _dlt(srcT: np.ndarray, neg_dstT: np.ndarray, kinv=None):
    """The algebra of ``homography_dlt`` for one point set, in few numpy calls.

    srcT (2, N) the source points, neg_dstT (2, N) the NEGATED destination points, as rows (the
    layout ``estimate_tag_pose`` keeps); or, with ``kinv = (-K^-1[:2, :2], K^-1[0, 2],
    K^-1[1, 2])`` (``_Constants.kinv``), neg_dstT holds pixels and the destination points are
    their normalised coordinates ``K^-1 [u, v, 1]``. Returns ``(H as nested lists (3 x 3), or
    None if LAPACK failed, quality)``. One buffer holds ``L = [[1, 0], [0, 1], [-dx, -dy]]`` and
    ``s~ = [sx, sy, 1]`` of every point (normalised in place), so the transposed 2N x 9 system,
    rows ``L[a, r] s~[b]``, is one broadcast product (x rows of all points, then y rows). The
    9x9 eigenproblem goes straight to LAPACK's dsyevd (the routine numpy.linalg.eigh calls, at
    half its overhead); the 3x3 algebra around it is on Python floats.
    """
    n = srcT.shape[1]
    R, mean_w, ones = _dlt_buffers(n)                      # rows [1, 0, 0, 1, -dx, -dy, sx, sy, 1]
    if kinv is None:
        R[4:6] = neg_dstT
    else:   # -K^-1 without its offset: the centring below removes it (and it is added back)
        np.matmul(kinv[0], neg_dstT, out=R[4:6])
    R[6:8] = srcT
    P = R[4:8]
    c = P @ mean_w                                          # centroids (-d, s), (4, 1)
    P -= c
    rd, rs = (np.hypot(P[0::2], P[1::2]) @ ones).tolist()  # sums of distances to them
    ks = _SQRT2 * n / max(rs, 1e-300)
    kd = _SQRT2 * n / max(rd, 1e-300)
    P *= np.array(((kd,), (kd,), (ks,), (ks,)))
    At = (R[:6].reshape(3, 1, 2, n) * R[6:].reshape(1, 3, 1, n)).reshape(9, 2 * n)
    AtA = At @ At.T
    w, V, info = lapack.dsyevd(AtA.T, lower=0, overwrite_a=1)   # F-order view: in place
    if info != 0:
        return None, 0.0
    h00, h01, h02, h10, h11, h12, h20, h21, h22 = V[:, 0].tolist()   # Hn, row-major
    (ncd0,), (ncd1,), (cs0,), (cs1,) = c.tolist()
    # H = Td^-1 Hn Ts, Ts = [ks I, -ks c_s; 0 1], Td^-1 = [I / kd, c_d; 0 1] (c: centroids)
    t0, t1 = -ks * cs0, -ks * cs1
    g20, g21, g22 = h20 * ks, h21 * ks, h20 * t0 + h21 * t1 + h22       # rows of Hn Ts
    g00, g01, g02 = h00 * ks, h01 * ks, h00 * t0 + h01 * t1 + h02
    g10, g11, g12 = h10 * ks, h11 * ks, h10 * t0 + h11 * t1 + h12
    ikd, cd0, cd1 = 1.0 / kd, -ncd0, -ncd1
    if kinv is not None:
        cd0, cd1 = cd0 + kinv[1], cd1 + kinv[2]
    H = [[ikd * g00 + cd0 * g20, ikd * g01 + cd0 * g21, ikd * g02 + cd0 * g22],
         [ikd * g10 + cd1 * g20, ikd * g11 + cd1 * g21, ikd * g12 + cd1 * g22],
         [g20, g21, g22]]
    (dxx, dxy, _, _), (_, dyy, _, _), (_, _, sxx, sxy), (_, _, _, syy) = (P @ P.T).tolist()
    cond = float(w[1]) / max(float(w[-1]), 1e-300)          # the scatters of d and s, above
    return H, min(cond, _flatness2(sxx, sxy, syy), _flatness2(dxx, dxy, dyy))


def _flatness(pts: np.ndarray) -> np.ndarray:
    """Smallest over largest eigenvalue of the 2x2 scatter of centred points (..., N, 2)."""
    S = np.swapaxes(pts, -1, -2) @ pts                      # [[sxx, sxy], [sxy, syy]]
    half_tr = 0.5 * (S[..., 0, 0] + S[..., 1, 1])
    disc = np.sqrt(np.maximum(half_tr**2 - (S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] ** 2), 0.0))
    return (half_tr - disc) / np.maximum(half_tr + disc, 1e-300)


def _flatness2(sxx: float, sxy: float, syy: float) -> float:
    """``_flatness`` of one scatter matrix [[sxx, sxy], [sxy, syy]] (Python floats)."""
    half_tr = 0.5 * (sxx + syy)
    disc = math.sqrt(max(half_tr * half_tr - (sxx * syy - sxy * sxy), 0.0))
    return (half_tr - disc) / max(half_tr + disc, 1e-300)


def pose_from_homography(H: np.ndarray, src: np.ndarray):
    """Homographies (..., 3, 3) from the mat plane to normalised image coordinates ->
    ``(R_cam_world, p_cam_world, ok)``. ``src`` (..., N, 2) are the plane points the homography
    was fitted on; the sign of H is chosen so that they lie in front of the camera (the course's
    ``sign(V(9,9))`` only checks the mat origin, which need not be in view)."""
    if H.ndim == 2:   # one frame: ``_pose``, on Python floats
        R, _, p, ok = _pose(H.tolist(), _homogeneous(np.column_stack([src, np.zeros(len(src))])))
        return R, np.array(p), ok
    depth = src @ H[..., 2, :2, None]                     # (..., N, 1), up to the scale of H
    depth = depth[..., 0] + H[..., 2, 2, None]
    flip = (depth > 0).sum(axis=-1) * 2 < depth.shape[-1]
    # T = T_hat / ||R1_hat|| (course reports); dividing first keeps R1 x R2 at unit scale too.
    scale = np.where(flip, -1.0, 1.0) / np.sqrt((H[..., :, 0] ** 2).sum(axis=-1))
    H = H * scale[..., None, None]
    M = H.copy()
    a, b = H[..., :, 0], H[..., :, 1]
    M[..., 0, 2] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]     # R1 x R2
    M[..., 1, 2] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    M[..., 2, 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    U, _, Vt = np.linalg.svd(M)
    UV = U @ Vt
    det = (UV[..., 0, 0] * (UV[..., 1, 1] * UV[..., 2, 2] - UV[..., 1, 2] * UV[..., 2, 1])
           - UV[..., 0, 1] * (UV[..., 1, 0] * UV[..., 2, 2] - UV[..., 1, 2] * UV[..., 2, 0])
           + UV[..., 0, 2] * (UV[..., 1, 0] * UV[..., 2, 1] - UV[..., 1, 1] * UV[..., 2, 0]))
    R = UV - (1.0 - np.sign(det))[..., None, None] * (U[..., :, 2:3] * Vt[..., 2:3, :])
    ok = ((depth * np.where(flip, -1.0, 1.0)[..., None]) > 0).all(axis=-1)
    return R, H[..., :, 2], ok


def _pose(H, Xh: np.ndarray):
    """``pose_from_homography`` of one homography (nested lists) fitted on the plane points Xh
    (N, 4) = [X, Y, 0, 1]: the same formulas on Python floats (3-vectors cost more as numpy
    calls than as arithmetic), the 3x3 SVD through OpenCV (a fifth of numpy's call overhead).
    Returns ``(R_cam_world (3, 3), R as nested lists, p_cam_world as a list, ok)``."""
    (a0, b0, t0), (a1, b1, t1), (a2, b2, t2) = H
    depth = Xh @ np.array((a2, b2, 0.0, t2))                # (N,), up to the scale of H
    if np.minimum.reduce(depth) > 0:        # the usual cases: one or two calls (ufunc methods,
        sign, ok = 1.0, True                # not ndarray.min/max and their Python wrappers)
    elif np.maximum.reduce(depth) < 0:
        sign, ok = -1.0, True
    else:
        n = len(depth)
        n_front = np.count_nonzero(depth > 0)
        if n_front * 2 < n:
            sign, ok = -1.0, np.count_nonzero(depth < 0) == n
        else:
            sign, ok = 1.0, n_front == n
    scale = sign / math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)   # T = T_hat / ||R1_hat||
    a0, a1, a2, b0, b1, b2 = a0 * scale, a1 * scale, a2 * scale, b0 * scale, b1 * scale, b2 * scale
    M = np.array((a0, b0, a1 * b2 - a2 * b1,                 # [R1 R2 R1 x R2]
                  a1, b1, a2 * b0 - a0 * b2,
                  a2, b2, a0 * b1 - a1 * b0)).reshape(3, 3)
    _, U, Vt = cv2.SVDecomp(M)
    R = U @ Vt
    Rl = R.tolist()
    (u00, u01, u02), (u10, u11, u12), (u20, u21, u22) = Rl
    det = (u00 * (u11 * u22 - u12 * u21) - u01 * (u10 * u22 - u12 * u20)
           + u02 * (u10 * u21 - u11 * u20))
    if not det > 0:   # determinant fix as in the batched path: R = UV - (1 - sign(det)) u3 v3^T
        R = R - (1.0 - float(np.sign(det))) * (U[:, 2:3] * Vt[2:3, :])
        Rl = R.tolist()
    return R, Rl, [t0 * scale, t1 * scale, t2 * scale], bool(ok)


# ----------------------------------------------------------------------------------------------
# Reprojection residual and its Jacobian w.r.t. a right perturbation of T_world_body

def reprojection(T_world_body: np.ndarray, X_world: np.ndarray, xy_meas: np.ndarray,
                 T_body_cam: np.ndarray, focal: np.ndarray, jacobian: bool = True):
    """Residuals ``r = focal * (pi(p_cam) - xy_meas)`` (N, 2) in (undistorted) pixels and, if asked,
    ``J = dr/dxi`` (N, 2, 6) for ``T_world_body * Exp(xi)``, xi = [dtheta, drho] (body frame).

    Derivation (first order, right perturbation R' = R Exp(dtheta), p' = p + R drho):
    ``p_body' = p_body + [p_body]x dtheta - drho`` and ``p_cam = R_cb (p_body - p_bc)``, so
    ``dp_cam/dtheta = R_cb [p_body]x = [q]x R_cb`` with ``q = R_cb p_body`` and
    ``dp_cam/drho = -R_cb``; ``dpi/dp_cam = (1/z) [[1, 0, -x], [0, 1, -y]]``.
    Returns (r, J, z) with z the depths (m); J is None when not asked. (Evaluated as in
    ``_evaluate``, where J and r come out of one product.)
    """
    Xh = _homogeneous(np.asarray(X_world, dtype=float))
    T_cam_world = _cam_world(T_world_body, T_body_cam)
    if not jacobian:
        Pt = T_cam_world @ Xh.T
        return ((Pt[:2] / Pt[2]).T - xy_meas) * focal, None, Pt[2]
    F = _frame(Xh.T, _frame_buffer(-np.asarray(xy_meas, dtype=float).T),
               _jacobian_map(T_body_cam, focal))
    E, _, z = _evaluate(T_cam_world, F)
    n = len(Xh)
    return -E[:, 6].reshape(n, 2), E[:, :6].reshape(n, 2, 6), z.copy()


def _homogeneous(X: np.ndarray) -> np.ndarray:
    """Points (..., 3) -> (..., 4) with a last coordinate 1."""
    Xh = np.ones(X.shape[:-1] + (4,))
    Xh[..., :3] = X
    return Xh


def _frame_buffer(meas: np.ndarray) -> np.ndarray:
    """The (14, N) buffer of ``_evaluate``, rows ``[m_x, m_y | x, y, 1, 1/z | x x, x y, x, x/z,
    y x, y y, y, y/z]``; meas (2, N) = [m_x, m_y] are the measurements as ``_jacobian_map`` reads
    them (-x_meas, -y_meas or pixels); every evaluation writes the other twelve rows."""
    B = np.empty((14, meas.shape[1]))
    B[:2] = meas
    return B


def _cam_world(T_world_body: np.ndarray, T_body_cam: np.ndarray) -> np.ndarray:
    """``inv(T_world_body @ T_body_cam)`` (4x4 arrays in, array out)."""
    return _cam_world_array(_compose(_rigid(T_world_body), _rigid(T_body_cam)))


# Rigid transforms in the Gauss-Newton loop are 12-tuples of Python floats (R row-major, then p):
# composing two, inverting one or forming Exp costs a few microseconds as Python arithmetic,
# where each numpy or OpenCV call on a 4x4 costs about as much by itself.

def _rigid(T: np.ndarray) -> tuple:
    """4x4 array -> 12-tuple (R row-major, p)."""
    return tuple(T[:3, :3].ravel().tolist() + T[:3, 3].tolist())


def _rigid_array(T: tuple) -> np.ndarray:
    """12-tuple -> 4x4 array (from a flat tuple: a third faster than from nested lists)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22, p0, p1, p2 = T
    return np.array((r00, r01, r02, p0, r10, r11, r12, p1, r20, r21, r22, p2,
                     0.0, 0.0, 0.0, 1.0)).reshape(4, 4)


def _compose(A: tuple, B: tuple) -> tuple:
    """A @ B of 12-tuples."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22, a0, a1, a2 = A
    b00, b01, b02, b10, b11, b12, b20, b21, b22, b0, b1, b2 = B
    return (a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21,
            a00 * b02 + a01 * b12 + a02 * b22,
            a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21,
            a10 * b02 + a11 * b12 + a12 * b22,
            a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21,
            a20 * b02 + a21 * b12 + a22 * b22,
            a00 * b0 + a01 * b1 + a02 * b2 + a0, a10 * b0 + a11 * b1 + a12 * b2 + a1,
            a20 * b0 + a21 * b1 + a22 * b2 + a2)


def _inverse(T: tuple) -> tuple:
    """inv(T) of a rigid 12-tuple: [R^T, -R^T p]."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22, p0, p1, p2 = T
    return (r00, r10, r20, r01, r11, r21, r02, r12, r22,
            -(r00 * p0 + r10 * p1 + r20 * p2), -(r01 * p0 + r11 * p1 + r21 * p2),
            -(r02 * p0 + r12 * p1 + r22 * p2))


def _cam_world_array(T_world_cam: tuple) -> np.ndarray:
    """inv(T_world_cam) of a 12-tuple, as the 4x4 array ``_evaluate`` takes."""
    return _rigid_array(_inverse(T_world_cam))


def _increment(d0, d1, d2, d3, d4, d5) -> tuple:
    """[Exp(dtheta), drho] as a 12-tuple: right-multiplied, R' = R Exp(dtheta), p' = p + R drho.
    Exp is cv2.Rodrigues' formula, term for term (identity below DBL_EPSILON)."""
    theta = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if theta < 2.220446049250313e-16:
        return (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, d3, d4, d5)
    c, s = math.cos(theta), math.sin(theta)
    c1, it = 1.0 - c, 1.0 / theta
    x, y, z = d0 * it, d1 * it, d2 * it
    return (c + c1 * (x * x), c1 * (x * y) - s * z, c1 * (x * z) + s * y,
            c1 * (x * y) + s * z, c + c1 * (y * y), c1 * (y * z) - s * x,
            c1 * (x * z) - s * y, c1 * (y * z) + s * x, c + c1 * (z * z), d3, d4, d5)


def _jacobian_map(T_body_cam: np.ndarray, focal, kinv=None) -> np.ndarray:
    """The constant (14, 14) matrix W of ``_evaluate``: ``[J_x, -r_x, J_y, -r_y] = m @ W``.

    m holds the buffer rows of ``_frame_buffer`` for one point: ``-x_meas, -y_meas`` (or, with
    ``kinv`` = ``Camera.K_inv``, the pixels u, v, with x_meas = ``(K^-1 [u, v, 1])_x`` folded
    into W too), then ``v = [x, y, 1, 1/z]`` (x, y = p_cam / z), then ``[x, y] (x) v``. Every
    entry of
    ``(1/z) [[1, 0, -x], [0, 1, -y]] [[q]x | -I]`` (``reprojection``'s derivation,
    q = p_cam + c, c = R_cb p_bc) is linear in m:

      row x: [xy + c1 x/z,  -1 - c2/z - x^2 - c0 x/z,  y + c1/z |  -1/z, 0, x/z]
      row y: [1 + c2/z + y^2 + c1 y/z,  -xy - c0 y/z,  -x - c0/z |  0, -1/z, y/z]

    and so is the negated residual ``-focal (x - x_meas)``. The right factor
    ``blockdiag(R_cb, R_cb)`` and the focal lengths are folded into W. (-r rather than r: then
    ``E^T E`` holds ``-J^T r``, the right-hand side of the normal equations, as it is.)
    """
    R_cb = T_body_cam[:3, :3].T
    c0, c1, c2 = (R_cb @ T_body_cam[:3, 3]).tolist()
    MX, MY, X, Y, ONE, IZ, XX, XY, _, XZ, _, YY, _, YZ = range(14)
    if kinv is None:            # -r = -(x - x_meas), the measurement in rows MX, MY as -x_meas
        meas_x, meas_y = {MX: -1.0}, {MY: -1.0}
    else:                       # x_meas = k00 u + k01 v + k02 with u, v in rows MX, MY
        (k00, k01, k02), (k10, k11, k12) = np.asarray(kinv, dtype=float)[:2].tolist()
        meas_x, meas_y = {MX: k00, MY: k01, ONE: k02}, {MX: k10, MY: k11, ONE: k12}
    Wg = np.zeros((14, 14))
    for col, terms in enumerate((
            {XY: 1.0, XZ: c1}, {ONE: -1.0, IZ: -c2, XX: -1.0, XZ: -c0}, {Y: 1.0, IZ: c1},
            {IZ: -1.0}, {}, {XZ: 1.0}, {X: -1.0, **meas_x},
            {ONE: 1.0, IZ: c2, YY: 1.0, YZ: c1}, {XY: -1.0, YZ: -c0}, {X: -1.0, IZ: -c0},
            {}, {IZ: -1.0}, {YZ: 1.0}, {Y: -1.0, **meas_y})):
        for row, value in terms.items():
            Wg[row, col] = value
    fx, fy = float(focal[0]), float(focal[1])
    right = np.zeros((14, 14))
    for k, f in ((0, fx), (3, fx), (7, fy), (10, fy)):
        right[k:k + 3, k:k + 3] = f * R_cb
    right[6, 6], right[13, 13] = fx, fy
    return Wg @ right


def _frame(XhT, B, W):
    """What ``_evaluate`` needs of one frame: XhT (4, N) homogeneous world points as columns,
    the ``_frame_buffer`` B and the views of it each evaluation writes or reads (made once per
    frame: a view costs about a third of a small array operation), W (``_jacobian_map``)."""
    return XhT, B[2:6], B[2:4, None], B[None, 2:6], B[6:].reshape(2, 4, -1), B.T, W


def _evaluate(T_cam_world, F):
    """Residual, Jacobian and normal equations at the pose ``T_cam_world`` in one pass.

    F: the frame (``_frame``). Returns ``(E (2N, 7) = [J | -r], G = E^T E (7, 7), z (N,))``:
    rows of E alternate x and y of each point; ``G[:6, :6] = J^T J``, ``G[:6, 6] = -J^T r`` and
    ``G[6, 6] = r^T r``. (The buffer holds points as columns: numpy's loops run along N.)
    """
    XhT, xy1z, xy, v, products, BT, W = F
    Pt = T_cam_world @ XhT                                  # [p_cam; 1]
    z = Pt[2]
    np.divide(Pt, z, out=xy1z)                              # x, y, 1, 1/z
    np.multiply(xy, v, out=products)                        # [x, y] (x) [x, y, 1, 1/z]
    E = (BT @ W).reshape(-1, 7)
    return E, E.T @ E, z


def refine_pose(T_world_body, X_world, xy_meas, T_body_cam, focal, max_iters: int = 10,
                tol: float = 1e-5):
    """Gauss-Newton on the reprojection error over the right perturbation of ``T_world_body``.

    From a DLT start the problem is nearly linear: GN converges in 2-3 steps. A step that would
    raise the cost is halved instead (a cheap guard where Levenberg-Marquardt would only add
    cost). A step below ``tol`` (rad, m) is the last one: it is applied and the residual moved by
    its linear prediction ``r + J delta`` (second-order error ~tol^2, far under any noise), which
    saves one evaluation. Returns (T, r, J) at the solution.
    """
    T = np.asarray(T_world_body, dtype=float)
    Xh = _homogeneous(np.asarray(X_world, dtype=float))
    F = _frame(Xh.T, _frame_buffer(-np.asarray(xy_meas, dtype=float).T),
               _jacobian_map(T_body_cam, focal))
    T, Tbc = _rigid(T), _rigid(np.asarray(T_body_cam, dtype=float))
    T, E, _, delta = _gauss_newton(T, _cam_world_array(_compose(T, Tbc)), F, Tbc, max_iters, tol)
    n = len(Xh)
    return _rigid_array(T), _residual_of(E, delta).reshape(n, 2), E[:, :6].reshape(n, 2, 6)


def _residual_of(E, delta):
    """The flat residual (2N,) that ``_gauss_newton`` leaves: ``r`` of E, moved by ``J delta``."""
    return -E[:, 6] if delta is None else E[:, :6] @ delta[:, 0] - E[:, 6]


def _gauss_newton(T, T_cam_world, F, T_body_cam, max_iters: int = 10, tol: float = 1e-5):
    """``refine_pose`` on ``_evaluate``'s arrays. T, T_body_cam: 12-tuples (``_rigid``);
    T_cam_world: the 4x4 array ``inv(T @ T_body_cam)``.

    Returns ``(T, E, G, delta)``: T a 12-tuple; E and G as evaluated last (J there is the
    covariance's Jacobian); the residual at T is ``_residual_of(E, delta)`` (delta: the last step
    when it was below tol and applied without a new evaluation, else None).
    """
    E, G, _ = _evaluate(T_cam_world, F)
    cost = G[6, 6]
    tol2 = tol * tol
    for _ in range(max_iters):
        ok, delta = cv2.solve(G[:6, :6], G[:6, 6:7], flags=cv2.DECOMP_CHOLESKY)
        if not ok:
            break
        d = delta.ravel().tolist()
        d0, d1, d2, d3, d4, d5 = d
        last = d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5 < tol2
        for _ in range(6):
            Tn = _compose(T, _increment(*d))
            if last:
                return Tn, E, G, delta
            En, Gn, zn = _evaluate(_cam_world_array(_compose(Tn, T_body_cam)), F)
            cn = Gn[6, 6]
            if cn <= cost * (1 + 1e-12) + 1e-300 and np.minimum.reduce(zn) > 0:   # NaN: False
                break
            delta = 0.5 * delta
            d = [0.5 * v for v in d]
        else:
            break
        T, E, G, cost = Tn, En, Gn, cn
    return T, E, G, None


# ----------------------------------------------------------------------------------------------

def _pose_world_body(R_cw, p_cw, T_cam_body):
    """Camera poses (R_cam_world, p_cam_world) (batched) -> T_world_body."""
    T_world_cam = np.zeros(R_cw.shape[:-2] + (4, 4))
    Rt = np.swapaxes(R_cw, -1, -2)
    T_world_cam[..., :3, :3] = Rt
    T_world_cam[..., :3, 3] = -(Rt @ p_cw[..., None])[..., 0]
    T_world_cam[..., 3, 3] = 1.0
    return T_world_cam @ T_cam_body


def _start(Rl, p, T_cam_body):
    """``_pose_world_body`` of one camera pose (R_cam_world, p_cam_world as nested lists), as a
    12-tuple, and that camera pose as the 4x4 T_cam_world (the first evaluation needs no
    inverse)."""
    T_cam_world = tuple(Rl[0] + Rl[1] + Rl[2] + p)
    return _compose(_inverse(T_cam_world), T_cam_body), _rigid_array(T_cam_world)


class _Constants:
    """What every frame of one calibration shares (``_constants``)."""

    __slots__ = ("calib", "Xh_centre", "Xh_corners", "lo", "hi", "distorted", "kinv",
                 "focal", "T_body_cam", "T_cam_body", "Tbc", "Tcb", "W")

    def __init__(self, calib):
        self.calib = calib                        # keeps id(calib) from being reused while cached
        tagmap, cam = calib.tagmap, calib.camera
        self.lo, self.hi = tagmap.first_id, tagmap.first_id + tagmap.n_tags
        Xh = _homogeneous(tagmap.corners_world(np.arange(self.lo, self.hi)))   # (n_tags, 5, 4)
        self.Xh_centre, self.Xh_corners = Xh, np.ascontiguousarray(Xh[:, 1:])
        self.distorted = cam.has_distortion
        # Camera.normalize's affine map (no distortion), negated (-xy is what the frame keeps)
        # without distortion the frame keeps pixels and K^-1 is folded into the DLT and W
        self.kinv = None if self.distorted else (-cam.K_inv[:2, :2], float(cam.K_inv[0, 2]),
                                                 float(cam.K_inv[1, 2]))
        self.focal = np.array([cam.K[0, 0], cam.K[1, 1]])
        self.T_body_cam = calib.T_body_cam
        self.T_cam_body = inv_T(calib.T_body_cam)
        self.Tbc, self.Tcb = _rigid(self.T_body_cam), _rigid(self.T_cam_body)   # 12-tuples
        self.W = _jacobian_map(calib.T_body_cam, self.focal, None if self.distorted else cam.K_inv)


_CONSTANTS: dict = {}


def _constants(calib) -> _Constants:
    """Per-calibration constants, cached by object identity (a Calibration is a frozen dataclass;
    its arrays are not modified in place)."""
    C = _CONSTANTS.get(id(calib))
    if C is None or C.calib is not calib:
        if len(_CONSTANTS) >= 16:
            _CONSTANTS.clear()
        C = _CONSTANTS[id(calib)] = _Constants(calib)
    return C


def _per_tag_rms(r: np.ndarray, tag_of: np.ndarray, n_tags: int) -> np.ndarray:
    """RMS (px) of the 2-D residuals r (..., N, 2) grouped by tag index (N,) -> (..., n_tags)."""
    e2 = np.sum(r * r, axis=-1)
    counts = np.maximum(np.bincount(tag_of, minlength=n_tags), 1)
    if e2.ndim == 1:
        return np.sqrt(np.bincount(tag_of, weights=e2, minlength=n_tags) / counts)
    onehot = np.zeros((len(tag_of), n_tags))
    onehot[np.arange(len(tag_of)), tag_of] = 1.0
    return np.sqrt((e2 @ onehot) / counts)


def estimate_tag_pose(t: float, ids, corners_px, calib, cfg: TagPoseConfig = TagPoseConfig()):
    """Body pose from the tags of one frame.

    t: frame time (s). ids (n,) tag ids; corners_px (n, 5, 2) pixels in the order p0 (centre),
    p1..p4 (DATA.md); non-finite points are ignored. calib: ``frontends.calib.Calibration``.
    Returns ``(TagPose | None, reason)``: reason starts with "ok" (followed by what was dropped)
    or says why there is no pose (no tags, too few points, collinear, disagreeing tags, ...).
    """
    ids = np.asarray(ids).ravel()
    corners = np.asarray(corners_px, dtype=float)
    if ids.size == 0:
        return None, "no tags"
    if corners.size != ids.size * 10:
        return None, f"{ids.size} ids but corners of shape {corners.shape}"
    corners = corners.reshape(ids.size, 5, 2)
    if ids.dtype.kind not in "iu":                      # integer arrays need no check
        try:
            ids_f = ids.astype(float)
        except (TypeError, ValueError):
            return None, "tag ids are not numbers"
        if not np.isfinite(ids_f).all() or (ids_f != np.round(ids_f)).any():
            return None, "tag ids are not integers"
        ids = ids_f.astype(int)
    elif ids.dtype != np.int64:
        ids = ids.astype(np.int64)
    C = _constants(calib)
    table = C.Xh_centre if cfg.use_centre else C.Xh_corners   # world points [X, Y, 0, 1] by id
    notes = []
    n_off = 0
    try:   # all ids on the mat: two calls (an id past the end makes take raise)
        if np.minimum.reduce(ids) < C.lo:
            raise IndexError
        Xh = table.take(ids - C.lo if C.lo else ids, 0)        # (n, m, 4)
    except IndexError:
        off = (ids < C.lo) | (ids >= C.hi)              # ~TagMap.contains(ids)
        n_off = int(np.count_nonzero(off))
        notes.append(f"dropped id(s) {ids[off].tolist()} (not on the mat)")
        ids, corners = ids[~off], corners[~off]
        if ids.size == 0:
            return None, "no tag on the mat"
        Xh = table.take(ids - C.lo, 0)
    first = 0 if cfg.use_centre else 1
    px = corners[:, first:, :]                          # (n, m, 2)
    n_tags, m = px.shape[:2]
    Xh_f, px_f = Xh.reshape(-1, 4), px.reshape(-1, 2)
    tag_of = None                                       # tag index of every used point
    if not math.isfinite(np.add.reduce(px_f, None)):    # some point is not finite
        sel = np.isfinite(px_f).all(axis=1)
        tag_of = np.repeat(np.arange(n_tags), m)[sel]
        Xh_f, px_f = Xh_f[sel], px_f[sel]
    n_pts = len(px_f)
    if n_pts < 4:
        return None, f"only {n_pts} finite points (need 4)"
    if n_tags < cfg.min_tags:
        return None, f"{n_tags} tag(s) < min_tags {cfg.min_tags}"
    # _evaluate's buffer: pixels (K^-1 is in C.W), or -xy (normalised) with distortion
    B = _frame_buffer(-calib.camera.normalize(px_f).T if C.distorted else px_f.T)

    def fit(mask):
        """DLT + refinement on the points of `mask` -> (T_world_body, r (2N,), G) or a reason."""
        Xm, Bm = (Xh_f, B) if mask is None else (Xh_f[mask], B[:, mask])
        if len(Xm) < 4:
            return f"only {len(Xm)} points (need 4)"
        XmT = Xm.T
        H, quality = _dlt(XmT[:2], Bm[:2], C.kinv)
        if not (quality > 1e-9 and H is not None and all(map(math.isfinite, H[0] + H[1] + H[2]))):
            return "degenerate points (collinear or coincident)"
        _, Rl, p, ok = _pose(H, Xm)
        if not ok:
            return "tag points on both sides of the camera"
        T, T_cam_world = _start(Rl, p, C.Tcb)
        F = _frame(XmT, Bm, C.W)
        if cfg.refine:
            T, E, G, delta = _gauss_newton(T, T_cam_world, F, C.Tbc)
        else:
            (E, G, _), delta = _evaluate(T_cam_world, F), None
        T = _rigid_array(T)
        r = _residual_of(E, delta)
        ssr = float(r @ r)
        if not math.isfinite(ssr):                       # r is finite (its sum of squares is)
            return "refinement failed"
        return T, r, G, ssr

    res = fit(None)
    if isinstance(res, str) and n_tags < 3:
        return None, res
    if not isinstance(res, str):
        T, r, G, ssr = res
        if tag_of is None and 0 <= cfg.outlier_px and ssr <= m * cfg.outlier_px**2:
            err_max = 0.0    # no tag's sum of squares (<= ssr) can exceed m outlier_px^2
        elif tag_of is None:   # max over tags of the RMS = sqrt(max sum of squares / m)
            err_max = math.sqrt(max(np.add.reduce((r * r).reshape(n_tags, 2 * m), 1).tolist()) / m)
        else:
            err_max = float(_per_tag_rms(r.reshape(-1, 2), tag_of, n_tags).max())
        if n_tags < 3 and err_max > cfg.outlier_px:
            what = "tag's corners do not fit a square" if n_tags == 1 else "tags disagree"
            return None, (f"{n_tags} {what} (reprojection {err_max:.1f} px > {cfg.outlier_px} px);"
                          " cannot tell which id is wrong")
    keep = None                                         # None: all tags kept
    if isinstance(res, str) or err_max > cfg.outlier_px:
        # Some tag does not fit: a wrong id (or broken corners). Every pair of tags gives a
        # hypothesis, all evaluated at once; a tag agrees with a hypothesis when its points
        # reproject within hypothesis_gate_px (looser than outlier_px: two tags fix the pose less
        # well than all of them, while a wrong id is off by at least a tag pitch, ~100 px at 1 m).
        # The largest agreeing set must be a strict majority.
        if tag_of is None:
            tag_of = np.repeat(np.arange(n_tags), m)
        Xw_f, xy = Xh_f[:, :3], calib.camera.normalize(px_f)
        T_h, valid_h = _tag_hypotheses(Xh[..., :3], px, np.isfinite(px).all(axis=-1), calib,
                                       C.T_cam_body)
        if not valid_h.any():
            return None, "no pair of tags gives a usable pose"
        e_h = _per_tag_rms(_reproject_batch(T_h, Xw_f, xy, C.T_body_cam, C.focal), tag_of, n_tags)
        agree = (e_h < cfg.hypothesis_gate_px) & valid_h[:, None]
        score = agree.sum(axis=1) - 1e-6 * np.minimum(e_h, cfg.hypothesis_gate_px).sum(axis=1)
        keep = agree[int(np.argmax(score))]
        for _ in range(3):  # refit on the consensus, then re-check every tag against the refit
            if keep.sum() * 2 <= n_tags:
                return None, f"no majority of the {n_tags} tags agrees on one pose (wrong ids?)"
            res = fit(keep[tag_of])
            if isinstance(res, str):
                return None, res
            T, r, G, ssr = res
            r_all, _, _ = reprojection(T, Xw_f, xy, C.T_body_cam, C.focal, jacobian=False)
            new_keep = _per_tag_rms(r_all, tag_of, n_tags) <= cfg.outlier_px
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        else:
            return None, "consensus over tags did not settle"
        notes.append(f"rejected id(s) {ids[~keep].tolist()} (reprojection > {cfg.outlier_px} px)")

    # Covariance sigma^2 (J^T J)^-1. sigma^2 pools the residual (dof = 2N - 6) with a prior of
    # nu0 = sigma_prior_dof pseudo-residuals at pixel_sigma_px (a scaled-inverse-chi^2 prior):
    # with one tag the residual has only 4 dof and alone would give wildly varying, often far too
    # small, covariances; with many tags the residual dominates and reveals noise larger than
    # assumed. A hard floor max(s, sigma0) would instead bias the covariance high (NEES < 6).
    # The divisor nu0 + dof - 2 (not nu0 + dof) makes E[sigma_true^2 / sigma^2] = 1 (the mean of
    # 1 / chi^2_nu is 1 / (nu - 2)), i.e. the expected NEES 6 rather than 6 (1 + 2 / nu).
    dof = r.size - 6
    nu = cfg.sigma_prior_dof + dof
    sigma2 = (cfg.sigma_prior_dof * cfg.pixel_sigma_px**2 + ssr) / max(nu - 2.0, 1.0)
    det_ok, info = cv2.invert(G[:6, :6], flags=cv2.DECOMP_CHOLESKY)    # G[:6, :6] = J^T J
    if not det_ok:
        return None, "pose not observable (singular Jacobian)"
    info += info.T                  # exactly symmetric (numpy buffers the overlapping operand)
    info *= sigma2 * 0.5
    cov = info
    used = ids if keep is None else ids[keep]
    try:
        pose = TagPose(float(t), T, cov, tag_ids=tuple(used.tolist()),
                       reproj_rmse_px=math.sqrt(ssr / (r.size // 2)),
                       n_rejected=n_tags - len(used) + n_off)
    except ValueError as e:
        return None, f"invalid pose: {e}"
    return pose, "; ".join(["ok"] + notes) if notes else "ok"


_MAX_PAIRS = 120


def _tag_hypotheses(Xw, px, finite, calib, T_cam_body):
    """Pose hypotheses from pairs of tags (batched DLT): (T_world_body (P, 4, 4), valid (P,)).

    Pairs, not single tags: one 15 cm tag fixes the pose so loosely (0.1-0.2 rad with 0.5 px
    noise) that the other tags miss its prediction by tens of pixels, as much as some wrong ids;
    two tags 30-60 cm apart predict the rest to a few pixels. A pair with a wrong id has no
    consistent homography and finds no support. At most _MAX_PAIRS pairs (the ones of the
    first tags with all others, in order) keep the batch small on crowded frames.
    """
    n, m, _ = px.shape
    # A tag with a missing point reuses one of its own finite points so the batch stays
    # rectangular (a repeated point only re-weights the fit).
    nf = finite.sum(axis=1)
    idx = np.where(finite, np.arange(m)[None, :], np.argmax(finite, axis=1)[:, None])
    src = np.take_along_axis(Xw[..., :2], idx[..., None], axis=1)
    dst = calib.camera.normalize(np.take_along_axis(np.nan_to_num(px), idx[..., None], axis=1)
                                 .reshape(-1, 2)).reshape(n, m, 2)
    I, J = np.triu_indices(n, 1)
    I, J = I[:_MAX_PAIRS], J[:_MAX_PAIRS]
    H, quality = homography_dlt(np.concatenate([src[I], src[J]], axis=1),
                                np.concatenate([dst[I], dst[J]], axis=1))
    valid = (nf[I] >= 2) & (nf[J] >= 2) & (nf[I] + nf[J] >= 4) & (quality > 1e-9) \
        & np.all(np.isfinite(H), axis=(1, 2))
    H = np.where(valid[:, None, None], H, np.eye(3))      # keep the batched SVD finite
    R_cw, p_cw, ok = pose_from_homography(H, np.concatenate([src[I], src[J]], axis=1))
    valid &= ok
    R_cw = np.where(valid[:, None, None], R_cw, np.eye(3))
    p_cw = np.where(valid[:, None], p_cw, np.array([0.0, 0.0, 1.0]))
    return _pose_world_body(R_cw, p_cw, T_cam_body), valid


def _reproject_batch(T_world_body, X_world, xy_meas, T_body_cam, focal):
    """Residuals (n_hyp, N, 2) of N points under n_hyp poses (no Jacobian)."""
    T_cam_world = inv_T(T_world_body @ T_body_cam)
    p_cam = np.einsum("hij,nj->hni", T_cam_world[:, :3, :3], X_world) + T_cam_world[:, None, :3, 3]
    z = p_cam[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (p_cam[..., :2] / z - xy_meas) * focal
    return np.where(z > 0, r, 1e6)  # behind the camera: "very far off", finite so sums stay finite
