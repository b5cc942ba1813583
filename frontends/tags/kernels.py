"""The one-frame path of the tag pose in numpy, OpenCV and LAPACK: DLT, pose from homography,
reprojection with its Jacobian, Gauss-Newton refinement (see frontends.tags.pose). The default
implementation (``frontends.core.backend``); ``frontends.tags.kernels_numba`` has the same
functions compiled, with the same results (to ~1e-13: sums run in another order).

At tens of points numpy's per-call overhead, not arithmetic, is the cost, so the path makes few
calls: a Gauss-Newton evaluation is five array operations (``_evaluate``: residual, Jacobian
and normal equations at once, from one constant (14, 14) map ``_jacobian_map``); 3x3 and 4x4
algebra (DLT denormalisation, pose from H, rigid transforms and Exp in the loop) is on Python
floats, where each numpy call on a 4x4 would cost as much as the arithmetic; 6x6 solves and
3x3 SVDs go through OpenCV and the 9x9 eigenproblem straight to LAPACK (scipy), whose per-call
overheads are a fraction of numpy.linalg's at these sizes.
"""
from __future__ import annotations

import math
import threading

import cv2
import numpy as np
from scipy.linalg import lapack

from frontends.tags.rigid12 import cam_world, compose, increment, inverse, rigid, rigid_array, step

__all__ = ["dlt", "pose_from_h", "so3_exp", "reproject", "gauss_newton", "tag_fit"]

_SQRT2 = math.sqrt(2.0)


# ----------------------------------------------------------------------------------------------
# DLT and pose from H

class _Workspace:
    """The buffers of one fit of n points and the views of them each step reads or writes, made
    once per point count and thread (``_workspace``): a view costs about a third of a small
    array operation, an allocation about one. Nothing a kernel returns is one of them.

    ``buf`` (18, n) rows: ``[X, Y, Z, 1 | -x_meas, -y_meas | x, y, 1, 1/z | x x, x y, x, x/z,
    y x, y y, y, y/z]``: the homogeneous world points, then ``_evaluate``'s 14 (``B``: the last
    12 written by every evaluation); rows 0:2 and 4:6, s and -d of the DLT (s the plane, d the
    image points), are its input. A (9, n) buffer's rows
    ``[1, 0, 0, 1, -dx, -dy, sx, sy, 1]`` (viewed as ``P``, ``L``, ``S``) hold the DLT's
    normalised points."""

    __slots__ = ("buf", "X", "neg_xy", "XhT", "Xh", "xy1z", "xy", "v", "products", "BT", "E", "ET",
                 "src", "neg_dst", "P", "P_x", "P_y", "PT", "hyp", "L", "S", "At4", "At", "AtT", "mean_w",
                 "ones")

    def __init__(self, n: int):
        buf = self.buf = np.empty((18, n))
        buf[3] = 1.0
        self.X, self.neg_xy, self.XhT = buf[0:3], buf[4:6], buf[0:4]
        self.Xh = self.XhT.T
        B = buf[4:]
        self.xy1z, self.xy, self.v = B[2:6], B[2:4, None], B[None, 2:6]
        self.products, self.BT = B[6:].reshape(2, 4, n), B.T
        E = np.empty((2, n, 14))                            # two: the accepted and the trial
        self.E = (E[0].reshape(2 * n, 7), E[1].reshape(2 * n, 7))
        self.ET = (self.E[0].T, self.E[1].T)
        R = np.zeros((9, n))
        R[0] = R[3] = R[8] = 1.0
        self.src, self.neg_dst = buf[0:2], buf[4:6]
        self.P = R[4:8]                                     # [-dx, -dy, sx, sy], normalised
        self.P_x, self.P_y, self.PT = self.P[0::2], self.P[1::2], self.P.T
        self.hyp = np.empty((2, n))
        self.L, self.S = R[:6].reshape(3, 1, 2, n), R[6:].reshape(1, 3, 1, n)
        self.At4 = np.empty((3, 3, 2, n))
        self.At = self.At4.reshape(9, 2 * n)
        self.AtT = self.At.T
        self.mean_w, self.ones = np.full((n, 1), 1.0 / n), np.ones(n)


_TLS = threading.local()


def _workspace(n: int) -> _Workspace:
    """The calling thread's workspace for n points (threads never share one)."""
    try:
        return _TLS.spaces[n]
    except AttributeError:
        _TLS.spaces = {}
    except KeyError:
        if len(_TLS.spaces) >= 64:
            _TLS.spaces.clear()
    ws = _TLS.spaces[n] = _Workspace(n)
    return ws


def _flatness2(sxx: float, sxy: float, syy: float) -> float:
    """Smallest over largest eigenvalue of one 2x2 scatter [[sxx, sxy], [sxy, syy]]."""
    half_tr = 0.5 * (sxx + syy)
    disc = math.sqrt(max(half_tr * half_tr - (sxx * syy - sxy * sxy), 0.0))
    return (half_tr - disc) / max(half_tr + disc, 1e-300)


def _dlt(ws: _Workspace):
    """``dlt`` of the points in ``ws.src`` and ``ws.neg_dst`` (2, N): the source and the NEGATED
    destination points as rows. Returns ``(H as nested lists (3 x 3), or None if LAPACK failed,
    quality)``. ``ws.R`` holds ``L = [[1, 0], [0, 1], [-dx, -dy]]`` and ``s~ = [sx, sy, 1]`` of
    every point (normalised), so the transposed 2N x 9 system, rows ``L[a, r] s~[b]``, is one
    broadcast product (x rows of all points, then y rows)."""
    n = ws.P.shape[1]
    P = ws.P
    P[:2] = ws.neg_dst
    P[2:] = ws.src
    c = P @ ws.mean_w                                       # centroids (-d, s), (4, 1)
    P -= c
    rd, rs = (np.hypot(ws.P_x, ws.P_y, out=ws.hyp) @ ws.ones).tolist()   # sums of distances to them
    ks = _SQRT2 * n / max(rs, 1e-300)
    kd = _SQRT2 * n / max(rd, 1e-300)
    P *= np.array(((kd,), (kd,), (ks,), (ks,)))
    np.multiply(ws.L, ws.S, out=ws.At4)
    AtA = ws.At @ ws.AtT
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
    H = [[ikd * g00 + cd0 * g20, ikd * g01 + cd0 * g21, ikd * g02 + cd0 * g22],
         [ikd * g10 + cd1 * g20, ikd * g11 + cd1 * g21, ikd * g12 + cd1 * g22],
         [g20, g21, g22]]
    (dxx, dxy, _, _), (_, dyy, _, _), (_, _, sxx, sxy), (_, _, _, syy) = (P @ ws.PT).tolist()
    _, w1, _, _, _, _, _, _, w8 = w.tolist()
    return H, min(w1 / max(w8, 1e-300), _flatness2(sxx, sxy, syy), _flatness2(dxx, dxy, dyy))


def dlt(src, dst):
    """DLT homography ``dst ~ H src`` of one point set (N, 2), N >= 4, with Hartley
    normalisation; h is the eigenvector of the smallest eigenvalue of the 9x9 ``A^T A``
    (LAPACK's syevd). Returns ``(H (3, 3), quality)``, quality as ``tags.pose.homography_dlt``:
    the smaller of the eigenvalue ratio w_2 / w_9 and the flatness of either point set."""
    src, dst = np.asarray(src, dtype=float), np.asarray(dst, dtype=float)
    ws = _workspace(len(src))
    ws.src[...] = src.T
    np.negative(dst.T, out=ws.neg_dst)
    H, quality = _dlt(ws)
    return (np.full((3, 3), np.nan) if H is None else np.array(H)), quality


def _pose(H, Xh: np.ndarray):
    """``pose_from_h`` of one homography (nested lists) fitted on the plane points Xh (N, 4) =
    [X, Y, 0, 1], on Python floats, the 3x3 SVD through OpenCV. Returns ``(R_cam_world (3, 3),
    R as nested lists, p_cam_world as a list, ok)``."""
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
    if not det > 0:   # R = UV - (1 - sign(det)) u3 v3^T
        R = R - (1.0 - float(np.sign(det))) * (U[:, 2:3] * Vt[2:3, :])
        Rl = R.tolist()
    return R, Rl, [t0 * scale, t1 * scale, t2 * scale], bool(ok)


def _homogeneous(X: np.ndarray) -> np.ndarray:
    """Points (N, 3) -> (N, 4) with a last coordinate 1."""
    Xh = np.ones((len(X), 4))
    Xh[:, :3] = X
    return Xh


def pose_from_h(H, src):
    """One homography (3, 3) from the mat plane to normalised image coordinates, fitted on the
    plane points src (N, 2) -> ``(R_cam_world, p_cam_world, ok)``: the sign of H puts the
    majority of the points in front of the camera (ok when all are), ``T = T_hat / ||R1_hat||``,
    R from the SVD of ``[R1 R2 R1 x R2]`` with the determinant fix."""
    src = np.asarray(src, dtype=float)
    Xh = np.zeros((len(src), 4))
    Xh[:, :2] = src
    Xh[:, 3] = 1.0
    R, _, p, ok = _pose(np.asarray(H, dtype=float).tolist(), Xh)
    return R, np.array(p), ok


def so3_exp(d0, d1, d2):
    """Exp of a rotation vector (Rodrigues' formula; the identity below DBL_EPSILON)."""
    return np.array(increment(d0, d1, d2, 0.0, 0.0, 0.0)[:9]).reshape(3, 3)


# ----------------------------------------------------------------------------------------------
# Residual, Jacobian and normal equations in one pass

_W_CACHE: dict = {}


def _jacobian_map(R_cb, t_cb, fx: float, fy: float) -> np.ndarray:
    """The constant (14, 14) matrix W of ``_evaluate``: ``[J_x, -r_x, J_y, -r_y] = m @ W``
    for the camera at T_cam_body = (R_cb, t_cb), cached (one per calibration in practice).

    m holds the rows ``B`` of ``_Workspace.buf`` for one point: ``-x_meas, -y_meas``, then
    ``v = [x, y, 1, 1/z]`` (x, y = p_cam / z), then ``[x, y] (x) v``. Every entry of
    ``(1/z) [[1, 0, -x], [0, 1, -y]] [[q]x | -I]`` (``reproject``'s derivation with
    ``dp_cam/dtheta = R_cb [p_body]x = [q]x R_cb``, q = p_cam + c, c = -t_cb) is linear in m:

      row x: [xy + c1 x/z,  -1 - c2/z - x^2 - c0 x/z,  y + c1/z |  -1/z, 0, x/z]
      row y: [1 + c2/z + y^2 + c1 y/z,  -xy - c0 y/z,  -x - c0/z |  0, -1/z, y/z]

    and so is the negated residual ``-f (x - x_meas)``. The right factor ``blockdiag(R_cb,
    R_cb)`` and the focal lengths are folded into W. (-r rather than r: then ``E^T E`` holds
    ``-J^T r``, the right-hand side of the normal equations, as it is.)
    """
    key = (R_cb.tobytes(), t_cb.tobytes(), fx, fy)
    W = _W_CACHE.get(key)
    if W is not None:
        return W
    c0, c1, c2 = (-np.asarray(t_cb, dtype=float)).tolist()
    MX, MY, X, Y, ONE, IZ, XX, XY, _, XZ, _, YY, _, YZ = range(14)    # the rows of B
    Wg = np.zeros((14, 14))
    for col, terms in enumerate((
            {XY: 1.0, XZ: c1}, {ONE: -1.0, IZ: -c2, XX: -1.0, XZ: -c0}, {Y: 1.0, IZ: c1},
            {IZ: -1.0}, {}, {XZ: 1.0}, {X: -1.0, MX: -1.0},
            {ONE: 1.0, IZ: c2, YY: 1.0, YZ: c1}, {XY: -1.0, YZ: -c0}, {X: -1.0, IZ: -c0},
            {}, {IZ: -1.0}, {YZ: 1.0}, {Y: -1.0, MY: -1.0})):
        for row, value in terms.items():
            Wg[row, col] = value
    right = np.zeros((14, 14))
    for k, f in ((0, fx), (3, fx), (7, fy), (10, fy)):
        right[k:k + 3, k:k + 3] = f * R_cb
    right[6, 6], right[13, 13] = fx, fy
    if len(_W_CACHE) >= 16:
        _W_CACHE.clear()
    W = _W_CACHE[key] = Wg @ right
    return W


_CAMERAS: dict = {}


def _camera(R_cb, t_cb, fx: float, fy: float):
    """``(Tcb, Tbc, W)`` of the camera at T_cam_body = (R_cb, t_cb): the 12-tuples of T_cam_body
    and T_body_cam and ``_jacobian_map``. Cached by the identity of the two arrays (the tag pose
    passes the same arrays, its per-calibration constants, every frame; like those constants,
    arrays given here are not to be modified in place): the entry holds them, so their ids are
    not reused while it is cached. Costs a dict look-up instead of ~10 small numpy calls."""
    key = (id(R_cb), id(t_cb), fx, fy)
    entry = _CAMERAS.get(key)
    if entry is None or entry[0] is not R_cb or entry[1] is not t_cb:
        if len(_CAMERAS) >= 16:
            _CAMERAS.clear()
        Tcb = rigid(R_cb, t_cb)
        entry = _CAMERAS[key] = (R_cb, t_cb, (Tcb, inverse(Tcb), _jacobian_map(R_cb, t_cb, fx, fy)))
    return entry[2]


def _frame(X, xy) -> _Workspace:
    """The workspace for the point set X (N, 3), xy (N, 2) (``_Workspace``), its inputs written:
    the world points and the negated measurements, what every evaluation and the DLT read."""
    ws = _workspace(len(X))
    ws.X[...] = X.T
    np.negative(xy.T, out=ws.neg_xy)
    return ws


def _evaluate(T_cam_world, ws: _Workspace, W, k: int = 0):
    """Residual, Jacobian and normal equations at the pose ``T_cam_world`` (4x4) in one pass,
    into the workspace's E buffer k (0 or 1). Returns ``(E (2N, 7) = [J | -r], G = E^T E (7, 7),
    z (N,))``: rows of E alternate x and y of each point; ``G[:6, :6] = J^T J``,
    ``G[:6, 6] = -J^T r``, ``G[6, 6] = r^T r``."""
    Pt = T_cam_world @ ws.XhT                               # [p_cam; 1]
    z = Pt[2]
    np.divide(Pt, z, out=ws.xy1z)                           # x, y, 1, 1/z
    np.multiply(ws.xy, ws.v, out=ws.products)               # [x, y] (x) [x, y, 1, 1/z]
    E = ws.E[k]
    np.matmul(ws.BT, W, out=E.reshape(-1, 14))
    return E, ws.ET[k] @ E, z


def _residual_of(E, delta):
    """The residual (2N,) that ``_gauss_newton`` leaves: ``r`` of E, moved by ``J delta``
    (delta: the last step as a list of 6 floats, or None): ``E @ [delta, -1]``, one product."""
    return -E[:, 6] if delta is None else E @ np.array(delta + [-1.0])


def _gauss_newton(T, Tbc, ws, W, max_iters, tol):
    """Gauss-Newton on ``_evaluate`` from the body pose T (12-tuple), the camera at Tbc
    (T_body_cam, 12-tuple), the points in the workspace ws. A step that would raise the cost (or
    put a point behind the camera) is halved, up to 6 times, else the loop ends; a step below
    tol (rad, m) is the last: applied without a new evaluation (the residual is then moved by
    its linear prediction). Returns ``(T, E, G, delta)``: E and G as evaluated last (J there is
    the covariance's; E is a workspace buffer), the residual at T ``_residual_of(E, delta)``
    (delta: that last step, a list, or None)."""
    k = 0
    E, G, _ = _evaluate(cam_world(T, Tbc), ws, W, k)
    cost = G[6, 6]
    tol2 = tol * tol
    for _ in range(max_iters):
        ok, delta = cv2.solve(G[:6, :6], G[:6, 6:7], flags=cv2.DECOMP_CHOLESKY)
        if not ok:
            break
        (d0,), (d1,), (d2,), (d3,), (d4,), (d5,) = delta.tolist()
        last = d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5 < tol2
        for _ in range(6):
            Tn = step(T, d0, d1, d2, d3, d4, d5)
            if last:
                return Tn, E, G, [d0, d1, d2, d3, d4, d5]
            En, Gn, zn = _evaluate(cam_world(Tn, Tbc), ws, W, 1 - k)   # the trial: the other buffer
            cn = Gn[6, 6]
            if cn <= cost * (1 + 1e-12) + 1e-300 and np.minimum.reduce(zn) > 0:   # NaN: False
                break
            d0, d1, d2, d3, d4, d5 = 0.5 * d0, 0.5 * d1, 0.5 * d2, 0.5 * d3, 0.5 * d4, 0.5 * d5
        else:
            break
        T, E, G, cost, k = Tn, En, Gn, cn, 1 - k
    return T, E, G, None


def reproject(R_wb, p_wb, X, xy, R_cb, t_cb, fx, fy, r, J, z, want_J):
    """Residuals ``r = f (pi(p_cam) - xy)`` (2N,: x, y of each point) of the world points X (N, 3)
    under the body pose (R_wb, p_wb), the camera at T_cam_body = (R_cb, t_cb), and with want_J
    the Jacobian J (2N, 6) for the right perturbation ``R_wb Exp(dtheta), p_wb + R_wb drho``.
    z (N,) receives the depths; returns their minimum."""
    T_cam_world = rigid_array(inverse(compose(rigid(R_wb, p_wb), inverse(rigid(R_cb, t_cb)))))
    if not want_J:
        Pt = T_cam_world[:3] @ _homogeneous(X).T
        z[:] = Pt[2]
        res = (Pt[:2] / Pt[2]).T - xy
        res *= (fx, fy)
        r[:] = res.ravel()
    else:
        E, _, zz = _evaluate(T_cam_world, _frame(X, xy), _jacobian_map(R_cb, t_cb, float(fx), float(fy)))
        z[:] = zz
        r[:] = -E[:, 6]
        J[:] = E[:, :6]
    return float(np.min(z)) if len(z) else np.inf


def gauss_newton(R, p, X, xy, R_cb, t_cb, fx, fy, max_iters, tol, r, J):
    """Gauss-Newton on the reprojection error over the right perturbation of the body pose
    (R, p) (``_gauss_newton``). r and J (2N,), (2N, 6) receive the residual and the Jacobian at
    the solution (J: of the last evaluation, the covariance's). Returns (R, p)."""
    Tcb = rigid(R_cb, t_cb)
    T, E, _, delta = _gauss_newton(rigid(R, p), inverse(Tcb), _frame(X, xy),
                                   _jacobian_map(R_cb, t_cb, float(fx), float(fy)), max_iters, tol)
    r[:] = _residual_of(E, delta)
    J[:] = E[:, :6]
    Tn = rigid_array(T)
    return Tn[:3, :3].copy(), Tn[:3, 3].copy()


def tag_fit(X, xy, R_cb, t_cb, fx, fy, refine, max_iters, tol):
    """Body pose from the world points X (N, 3) on the mat plane and their normalised image
    points xy (N, 2): DLT homography -> camera pose -> body pose (through T_cam_body =
    (R_cb, t_cb)) -> Gauss-Newton on the reprojection error (``refine``).

    Returns ``(status, T_world_body (4, 4), r (2N,), JtJ (6, 6), ssr)``: status 0 ok, 1 the
    points are degenerate (collinear or coincident: quality <= 1e-9 or H not finite), 2 the
    points lie on both sides of the camera, 3 the refinement failed (residual not finite).
    r is the residual at the solution (pixels), JtJ the normal matrix of its Jacobian.
    """
    n = len(X)
    ws = _frame(X, xy)
    H, quality = _dlt(ws)
    if not (quality > 1e-9 and H is not None and all(map(math.isfinite, H[0] + H[1] + H[2]))):
        return 1, np.eye(4), np.empty(2 * n), np.zeros((6, 6)), np.nan
    _, Rl, p, ok = _pose(H, ws.Xh)
    if not ok:
        return 2, np.eye(4), np.empty(2 * n), np.zeros((6, 6)), np.nan
    Tcb, Tbc, W = _camera(R_cb, t_cb, float(fx), float(fy))
    T_cam_world = tuple(Rl[0] + Rl[1] + Rl[2] + p)
    T = compose(inverse(T_cam_world), Tcb)                # T_world_body
    if refine:
        T, E, G, delta = _gauss_newton(T, Tbc, ws, W, max_iters, tol)
    else:
        (E, G, _), delta = _evaluate(rigid_array(T_cam_world), ws, W), None
    r = _residual_of(E, delta)
    ssr = float(r @ r)
    if not math.isfinite(ssr):
        return 3, np.eye(4), r, np.zeros((6, 6)), ssr
    return 0, rigid_array(T), r, np.ascontiguousarray(G[:6, :6]), ssr
