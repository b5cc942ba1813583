"""Body pose from the AprilTags of one camera frame, with an honest covariance.

The course method (DESIGN.md, course reports 000-002), made robust:

1. every corner p0..p4 of every tag -> normalised image coordinates (``Camera.normalize``, which
   undoes K and any distortion) paired with its world point on the mat plane z = 0;
2. DLT homography with Hartley point normalisation (isotropic scaling of both point sets, so
   the 2N x 9 system is well conditioned), ``h = V_9`` (the null vector, taken from the 9x9
   normal matrix), sign so that the tag points are in front of the camera;
3. ``[R1 R2 T] = H`` (the coordinates are already normalised, so K^-1 is already applied),
   ``R`` from the SVD of ``[R1 R2 R1 x R2]`` with the determinant fix, ``T = T_hat / ||R1_hat||``;
   camera pose -> ``T_world_body = T_world_cam @ inv(T_body_cam)``;
4. Gauss-Newton on the reprojection error, parametrised directly as a RIGHT perturbation of
   ``T_world_body`` (Pose3 order [rotation, translation], body frame), so the Jacobian at the
   optimum gives the covariance in the convention of ``frontends.core.measurements`` without any
   transformation: ``cov = sigma^2 (J^T J)^-1``, sigma^2 pooled from the residual and the
   configured pixel_sigma_px (see the comment where it is computed: mean NEES 6 by design);
5. wrong tag ids: a tag whose own corners miss the fitted pose by more than ``outlier_px`` starts a
   consensus over tags (every pair of tags gives a homography hypothesis, all evaluated at once);
   the largest consensus (a strict majority) is refitted and the others are dropped and counted.

Pixel residuals are ``f * (projection - measurement)`` in the undistorted normalised image (exact
for the rectified course camera; with distortion the noise is stretched by the local distortion
Jacobian, a second-order effect for small distortion).

Cost: at tens of points the per-call overhead of numpy, not the arithmetic, is the cost, so the
one-frame path -- DLT, pose from H, the reprojection residual with its Jacobian and the
Gauss-Newton loop -- is the tag kernels' (``frontends.core.backend.tags``): numpy in few calls
per frame by default (``frontends.tags.kernels``), or compiled (``kernels_numba``, the [fast]
extra: ~2.5x less time a frame, tests/bench/bench_tagpose.py), the same formulas and results to ~1e-13;
the consensus over pairs of tags for wrong ids stays batched numpy (~0.9 ms on such a frame).
The Gauss-Newton schedule (steps, tolerance, halving) is the original one: the result it stops at
differs from the fully converged optimum by ~1e-8 (up to ~5e-7), so fewer or other steps would
change the poses by more than rounding.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from frontends.config import TagPoseConfig
from frontends.core.geometry import inv_T
from frontends.core.measurements import Skip, TagPose
from frontends.core.backend import tags as kernels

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
    One point set (N, 2) goes through the tag kernels' ``dlt`` (the same algebra).
    """
    if src.ndim == 2:
        return kernels.dlt(np.ascontiguousarray(src, dtype=float), np.ascontiguousarray(dst, dtype=float))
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


def _flatness(pts: np.ndarray) -> np.ndarray:
    """Smallest over largest eigenvalue of the 2x2 scatter of centred points (..., N, 2)."""
    S = np.swapaxes(pts, -1, -2) @ pts                      # [[sxx, sxy], [sxy, syy]]
    half_tr = 0.5 * (S[..., 0, 0] + S[..., 1, 1])
    disc = np.sqrt(np.maximum(half_tr**2 - (S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] ** 2), 0.0))
    return (half_tr - disc) / np.maximum(half_tr + disc, 1e-300)


def pose_from_homography(H: np.ndarray, src: np.ndarray):
    """Homographies (..., 3, 3) from the mat plane to normalised image coordinates ->
    ``(R_cam_world, p_cam_world, ok)``. ``src`` (..., N, 2) are the plane points the homography
    was fitted on; the sign of H is chosen so that they lie in front of the camera (the course's
    ``sign(V(9,9))`` only checks the mat origin, which need not be in view)."""
    if H.ndim == 2:   # one frame: the tag kernels' ``pose_from_h``, the same formulas
        return kernels.pose_from_h(np.ascontiguousarray(H, dtype=float), np.ascontiguousarray(src, dtype=float))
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


def reprojection(T_world_body: np.ndarray, X_world: np.ndarray, xy_meas: np.ndarray,
                 T_body_cam: np.ndarray, focal: np.ndarray, jacobian: bool = True):
    """Residuals ``r = focal * (pi(p_cam) - xy_meas)`` (N, 2) in (undistorted) pixels and, if asked,
    ``J = dr/dxi`` (N, 2, 6) for ``T_world_body * Exp(xi)``, xi = [dtheta, drho] (body frame).

    Derivation (first order, right perturbation R' = R Exp(dtheta), p' = p + R drho):
    ``p_body' = p_body + [p_body]x dtheta - drho`` and ``p_cam = R_cb (p_body - p_bc)``, so
    ``dp_cam/dtheta = R_cb [p_body]x`` and ``dp_cam/drho = -R_cb``;
    ``dpi/dp_cam = (1/z) [[1, 0, -x], [0, 1, -y]]``. Returns (r, J, z) with z the depths (m);
    J is None when not asked. (``kernels.reproject``, the evaluation of the Gauss-Newton loop.)
    """
    args, r, J, z = _reprojected(T_world_body, X_world, xy_meas, T_body_cam, focal, jacobian)
    n = len(z)
    return r.reshape(n, 2), (J.reshape(n, 2, 6) if jacobian else None), z


def _reprojected(T_world_body, X_world, xy_meas, T_body_cam, focal, jacobian=True):
    """``kernels.reproject`` at T_world_body: (the kernel's pose and problem arguments, r (2N,),
    J (2N, 6), z (N,))."""
    T = np.asarray(T_world_body, dtype=float)
    X = np.ascontiguousarray(X_world, dtype=float)
    n = len(X)
    R_cb, t_cb = _cam_body(T_body_cam)
    args = (np.ascontiguousarray(T[:3, :3]), T[:3, 3].copy(), X, np.ascontiguousarray(xy_meas, dtype=float),
            R_cb, t_cb, float(focal[0]), float(focal[1]))
    r, J, z = np.empty(2 * n), np.empty((2 * n, 6)), np.empty(n)
    kernels.reproject(*args, r, J, z, bool(jacobian))
    return args, r, J, z


def _cam_body(T_body_cam):
    """(R_cam_body, t_cam_body) of inv(T_body_cam), contiguous."""
    T_cb = inv_T(np.asarray(T_body_cam, dtype=float))
    return np.ascontiguousarray(T_cb[:3, :3]), T_cb[:3, 3].copy()


def refine_pose(T_world_body, X_world, xy_meas, T_body_cam, focal, max_iters: int = 10,
                tol: float = 1e-5):
    """Gauss-Newton on the reprojection error over the right perturbation of ``T_world_body``.

    From a DLT start the problem is nearly linear: GN converges in 2-3 steps. A step that would
    raise the cost is halved instead (a cheap guard where Levenberg-Marquardt would only add
    cost). A step below ``tol`` (rad, m) is the last one: it is applied and the residual moved by
    its linear prediction ``r + J delta`` (second-order error ~tol^2, far under any noise), which
    saves one evaluation (``kernels.gauss_newton``). Returns (T, r (N, 2), J (N, 2, 6)) at the
    solution.
    """
    args, r, J, z = _reprojected(T_world_body, X_world, xy_meas, T_body_cam, focal)
    n = len(z)
    R, p = kernels.gauss_newton(*args, int(max_iters), float(tol), r, J)
    Tn = np.eye(4)
    Tn[:3, :3], Tn[:3, 3] = R, p
    return Tn, r.reshape(n, 2), J.reshape(n, 2, 6)


# ----------------------------------------------------------------------------------------------

def _pose_world_body(R_cw, p_cw, T_cam_body):
    """Camera poses (R_cam_world, p_cam_world) (batched) -> T_world_body."""
    T_world_cam = np.zeros(R_cw.shape[:-2] + (4, 4))
    Rt = np.swapaxes(R_cw, -1, -2)
    T_world_cam[..., :3, :3] = Rt
    T_world_cam[..., :3, 3] = -(Rt @ p_cw[..., None])[..., 0]
    T_world_cam[..., 3, 3] = 1.0
    return T_world_cam @ T_cam_body


class _Constants:
    """What every frame of one calibration shares (``_constants``)."""

    __slots__ = ("calib", "X_centre", "X_corners", "lo", "hi", "holes", "fx", "fy", "focal", "T_body_cam",
                 "T_cam_body", "R_cb", "t_cb", "to_normalized")

    def __init__(self, calib):
        self.calib = calib                        # keeps id(calib) from being reused while cached
        tagmap, cam = calib.tagmap, calib.camera
        ids = tagmap.ids                          # sorted; a board's may have holes (NaN rows here)
        self.lo, self.hi = int(ids[0]), int(ids[-1]) + 1
        self.holes = len(ids) != self.hi - self.lo
        X = np.full((self.hi - self.lo, 5, 3), np.nan)
        X[ids - self.lo] = tagmap.corners                                    # (n_ids, 5, 3) by id - lo
        X = np.ascontiguousarray(X)
        self.X_centre, self.X_corners = X, np.ascontiguousarray(X[:, 1:])
        self.focal = np.array([cam.K[0, 0], cam.K[1, 1]])
        self.fx, self.fy = float(cam.K[0, 0]), float(cam.K[1, 1])
        self.T_body_cam = calib.T_body_cam
        self.T_cam_body = inv_T(calib.T_body_cam)
        self.R_cb, self.t_cb = _cam_body(calib.T_body_cam)
        # pixels -> normalised coordinates without distortion: px @ A + c, Camera.normalize's
        # own arithmetic (K^-1 as it holds it), without its call and checks every frame
        self.to_normalized = None if cam.has_distortion else (
            np.ascontiguousarray(cam.K_inv[:2, :2].T), cam.K_inv[:2, 2].copy())


_CONSTANTS: dict = {}
_GN_MAX_ITERS, _GN_TOL = 10, 1e-5      # refine_pose's defaults
_FIT_FAILED = {1: "degenerate points (collinear or coincident)",      # kernels.tag_fit's status
               2: "tag points on both sides of the camera", 3: "refinement failed"}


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


def _why(reason: str, detail: str = "") -> Skip:
    return Skip("tagpose", reason, detail)


def estimate_tag_pose(t: float, ids, corners_px, calib, cfg: TagPoseConfig = TagPoseConfig()):
    """Body pose from the tags of one frame.

    t: frame time (s). ids (n,) tag ids; corners_px (n, 5, 2) pixels in the order p0 (centre),
    p1..p4 (DATA.md); non-finite points are ignored. calib: ``frontends.core.calib.Calibration``.
    Returns ``(TagPose, notes)`` -- notes: ``Skip`` records of what was dropped (ids off the
    mat, wrong ids), often empty -- or ``(None, Skip)`` saying why there is no pose (no tags, too
    few points, disagreeing tags, ...).
    """
    ids = np.asarray(ids).ravel()
    corners = np.asarray(corners_px, dtype=float)
    if ids.size == 0:
        return None, _why("no tags")
    if corners.size != ids.size * 10:
        return None, _why("ids and corners do not match", f"{ids.size} ids, corners of shape {corners.shape}")
    corners = corners.reshape(ids.size, 5, 2)
    if ids.dtype.kind not in "iu":                      # integer arrays need no check
        try:
            ids_f = ids.astype(float)
        except (TypeError, ValueError):
            return None, _why("tag ids are not numbers")
        if not np.isfinite(ids_f).all() or (ids_f != np.round(ids_f)).any():
            return None, _why("tag ids are not integers")
        ids = ids_f.astype(int)
    elif ids.dtype != np.int64:
        ids = ids.astype(np.int64)
    C = _constants(calib)
    table = C.X_centre if cfg.use_centre else C.X_corners     # world points [X, Y, 0] by id
    notes = []
    n_off = 0
    try:   # all ids on the mat: two calls (an id past the end makes take raise)
        if np.minimum.reduce(ids) < C.lo or C.holes:
            raise IndexError
        Xw = table.take(ids - C.lo if C.lo else ids, 0)        # (n, m, 3)
    except IndexError:
        off = ~np.asarray(calib.tagmap.contains(ids), bool)
        n_off = int(np.count_nonzero(off))
        notes.append(_why("ids not on the mat dropped", f"{ids[off].tolist()}"))
        ids, corners = ids[~off], corners[~off]
        if ids.size == 0:
            return None, _why("no tag on the mat")
        Xw = table.take(ids - C.lo, 0)
    first = 0 if cfg.use_centre else 1
    px = corners[:, first:, :]                          # (n, m, 2)
    n_tags, m = px.shape[:2]
    Xw_f, px_f = Xw.reshape(-1, 3), px.reshape(-1, 2)
    tag_of = None                                       # tag index of every used point
    if not math.isfinite(np.add.reduce(px_f, None)):    # some point is not finite
        sel = np.isfinite(px_f).all(axis=1)
        tag_of = np.repeat(np.arange(n_tags), m)[sel]
        Xw_f, px_f = Xw_f[sel], px_f[sel]
    n_pts = len(px_f)
    if n_pts < 4:
        return None, _why("fewer than 4 finite points", f"{n_pts}")
    if n_tags < cfg.min_tags:
        return None, _why("fewer tags than min_tags", f"{n_tags} < {cfg.min_tags}")
    if C.to_normalized is None:
        xy = calib.camera.normalize(px_f)
    else:
        xy = px_f @ C.to_normalized[0]
        xy += C.to_normalized[1]

    def fit(mask):
        """DLT + refinement on the points of `mask` -> (T_world_body, r (2N,), J^T J, ssr) or a
        reason (``kernels.tag_fit``)."""
        Xm, xym = (Xw_f, xy) if mask is None else (Xw_f[mask], xy[mask])
        if len(Xm) < 4:
            return _why("fewer than 4 points", f"{len(Xm)}")
        status, T, r, JtJ, ssr = kernels.tag_fit(Xm, xym, C.R_cb, C.t_cb, C.fx, C.fy, bool(cfg.refine),
                                                 _GN_MAX_ITERS, _GN_TOL)
        if status:
            return _why(_FIT_FAILED[status])
        return T, r, JtJ, ssr

    res = fit(None)
    if isinstance(res, Skip) and n_tags < 3:
        return None, res
    if not isinstance(res, Skip):
        T, r, G, ssr = res
        if tag_of is None and 0 <= cfg.outlier_px and ssr <= m * cfg.outlier_px**2:
            err_max = 0.0    # no tag's sum of squares (<= ssr) can exceed m outlier_px^2
        elif tag_of is None:   # max over tags of the RMS = sqrt(max sum of squares / m)
            err_max = math.sqrt(max(np.add.reduce((r * r).reshape(n_tags, 2 * m), 1).tolist()) / m)
        else:
            err_max = float(_per_tag_rms(r.reshape(-1, 2), tag_of, n_tags).max())
        if n_tags < 3 and err_max > cfg.outlier_px:
            what = "a tag's corners do not fit a square" if n_tags == 1 else "two tags disagree"
            return None, _why(f"{what}: cannot tell which id is wrong",
                              f"reprojection {err_max:.1f} px > {cfg.outlier_px} px")
    keep = None                                         # None: all tags kept
    if isinstance(res, Skip) or err_max > cfg.outlier_px:
        # Some tag does not fit: a wrong id (or broken corners). Every pair of tags gives a
        # hypothesis, all evaluated at once; a tag agrees with a hypothesis when its points
        # reproject within hypothesis_gate_px (looser than outlier_px: two tags fix the pose less
        # well than all of them, while a wrong id is off by at least a tag pitch, ~100 px at 1 m).
        # The largest agreeing set must be a strict majority.
        if tag_of is None:
            tag_of = np.repeat(np.arange(n_tags), m)
        T_h, valid_h = _tag_hypotheses(Xw, px, np.isfinite(px).all(axis=-1), calib,
                                       C.T_cam_body)
        if not valid_h.any():
            return None, _why("no pair of tags gives a usable pose")
        e_h = _per_tag_rms(_reproject_batch(T_h, Xw_f, xy, C.T_body_cam, C.focal), tag_of, n_tags)
        agree = (e_h < cfg.hypothesis_gate_px) & valid_h[:, None]
        score = agree.sum(axis=1) - 1e-6 * np.minimum(e_h, cfg.hypothesis_gate_px).sum(axis=1)
        keep = agree[int(np.argmax(score))]
        for _ in range(3):  # refit on the consensus, then re-check every tag against the refit
            if keep.sum() * 2 <= n_tags:
                return None, _why("no majority of the tags agrees on one pose (wrong ids?)", f"{n_tags} tags")
            res = fit(keep[tag_of])
            if isinstance(res, Skip):
                return None, res
            T, r, G, ssr = res
            r_all, _, _ = reprojection(T, Xw_f, xy, C.T_body_cam, C.focal, jacobian=False)
            new_keep = _per_tag_rms(r_all, tag_of, n_tags) <= cfg.outlier_px
            if np.array_equal(new_keep, keep):
                break
            keep = new_keep
        else:
            return None, _why("consensus over tags did not settle")
        notes.append(_why("wrong ids rejected", f"{ids[~keep].tolist()}, reprojection > {cfg.outlier_px} px"))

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
    det_ok, info = cv2.invert(G, flags=cv2.DECOMP_CHOLESKY)            # G = J^T J
    if not det_ok:
        return None, _why("pose not observable (singular Jacobian)")
    info += info.T                  # exactly symmetric (numpy buffers the overlapping operand)
    info *= sigma2 * 0.5
    cov = info
    used = ids if keep is None else ids[keep]
    try:
        pose = TagPose(float(t), T, cov, tag_ids=tuple(used.tolist()),
                       reproj_rmse_px=math.sqrt(ssr / (r.size // 2)),
                       n_rejected=n_tags - len(used) + n_off)
    except ValueError as e:
        return None, _why("invalid pose", str(e))
    return pose, tuple(notes)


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
