"""Body twist from the optical flow between consecutive camera frames (course Project 2, part 2).

Pipeline of ``FlowTracker.step``: corners (FAST or Shi-Tomasi) spread over the image by a grid
in frame k-1 -> pyramidal KLT into frame k (and back, a forward-backward check, if
``FlowConfig.fb_check``) -> normalised coordinates -> inverse depth of every track from its
ray's intersection with the mat plane z = 0 under the camera pose (roll and pitch included) ->
the motion-field least squares ``[B(p) A(p)/Z] [omega; v] = pdot`` with a 3-point RANSAC
(compiled: ``frontends.kernels``) -> refit on the inliers -> the adjoint that moves the camera
twist into the body frame. The inlier tracks are tracked on into the next frame (fresh corners
only when fewer than ``redetect_fraction`` of them are left), and KLT starts from where the
latest twist predicts them, on fewer pyramid levels (with a full-pyramid retry when the
prediction fails).

Motion field (course reports 000-003; camera moving with velocity v and angular velocity omega,
both of the camera frame w.r.t. the world, expressed in the camera frame; static point at depth Z,
normalised image point p = (x, y)):

    pdot = (1/Z) A(p) v + B(p) omega,
    A(p) = [[-1, 0, x], [0, -1, y]],   B(p) = [[x y, -(1 + x^2), y], [1 + y^2, -x y, -x]].

Unknowns are ordered ``[omega; v]`` throughout this module (rotation first, like Pose3 and the
Twist covariance). The flow is a displacement over dt: it is evaluated at the midpoint of each
track, in position and in time (the camera pose is moved to t0 + dt/2 with the twist itself, or
interpolated when the pose at t1 is known), which makes the finite difference second-order
accurate; the twist is reported for [t0, t1].
"""
from __future__ import annotations

import math
import time

import cv2
import numpy as np

from .config import FlowConfig
from . import kernels
from .geometry import make_T, skew
from .measurements import Twist

__all__ = ["motion_field_matrix", "solve_twist", "ransac_twist", "ransac_iterations",
           "inverse_depth", "twist_from_tracks", "adjoint_body_cam", "twist_cam_to_body",
           "detect_corners", "FlowTracker"]

_CHI2_2_999 = 13.815510557964274   # chi-square, 2 dof, 0.999 quantile: the final inlier gate
RANSAC_BATCH_MIN = 16              # hypotheses per batch at least (one batch is usually all)


# ----------------------------------------------------------------------------------------------
# Pure functions

def motion_field_matrix(xy: np.ndarray, inv_depth: np.ndarray) -> np.ndarray:
    """Normalised points (N, 2) and inverse depths 1/Z (N,) -> M (N, 2, 6) with
    ``pdot_i = M_i @ [omega_cam; v_cam]`` (columns: B(p), A(p)/Z; ``kernels.motion_rows``)."""
    return _rows(xy, inv_depth).reshape(-1, 2, 6)


def _rows(xy, rho) -> np.ndarray:
    """The motion field as (2N, 6) rows (``kernels.motion_rows``)."""
    return kernels.motion_rows(np.ascontiguousarray(xy, dtype=float), np.ascontiguousarray(rho, dtype=float))


def _lstsq6(A: np.ndarray, b: np.ndarray):
    """min |A x - b| for A (2N, 6), b (2N,) through the normal equations (Cholesky,
    ``kernels.lstsq_masked``). Returns x (6,) or None when A is rank deficient."""
    x = np.empty(6)
    ok = kernels.lstsq_masked(np.ascontiguousarray(A, dtype=float), np.ascontiguousarray(b, dtype=float).reshape(-1),
                              np.ones(len(A) // 2, bool), x)
    return x if ok else None


def solve_twist(xy: np.ndarray, flow: np.ndarray, inv_depth: np.ndarray):
    """Least squares ``[omega; v] = argmin sum |M_i xi - pdot_i|^2`` over all given points.

    xy (N, 2) normalised points, flow (N, 2) their velocities (normalised units / s), inv_depth
    (N,). Returns ``(xi (6,), M (N, 2, 6), residual (N, 2))``; xi is NaN when N < 3 or the system
    is rank deficient.
    """
    M = motion_field_matrix(xy, inv_depth)
    xi = _lstsq6(M.reshape(-1, 6), flow) if len(xy) >= 3 else None
    if xi is None:
        return np.full(6, np.nan), M, np.full_like(flow, np.nan)
    return xi, M, (M.reshape(-1, 6) @ xi).reshape(-1, 2) - flow


def ransac_iterations(p_success: float, inlier_ratio: float, sample_size: int = 3,
                      max_iters: int = 1000) -> int:
    """k = log(1 - p) / log(1 - eps^M): hypotheses needed to draw one all-inlier sample with
    probability p (course reports, eq. 9)."""
    w = min(max(float(inlier_ratio), 1e-6), 1.0) ** sample_size
    if w >= 1.0:
        return 1
    return int(min(max_iters, math.ceil(math.log(1.0 - p_success) / math.log1p(-w))))


def _ransac_best(A, b, th2, rng, p_success, eps, max_iters, batch_min):
    """The hypothesis loop of ``ransac_twist`` on a prepared system (A (2N, 6) the motion-field
    rows, b (2N,) the flow): samples drawn here in batches, the batch size from the adaptive
    count; each batch solved and scored compiled (``kernels.ransac_batch``). Returns ``(best xi
    (6,) | None, its squared residuals (N,), hypotheses drawn)``."""
    n = len(A) // 2
    k_needed = ransac_iterations(p_success, eps, 3, max_iters)
    done = 0
    best_cost, best_xi, best_e2 = np.inf, np.empty(6), None
    while done < min(k_needed, max_iters):
        k = int(min(max(k_needed - done, batch_min), max_iters - done))
        idx = rng.integers(0, n, size=(k, 3))
        done += k
        best_cost, improved, _ = kernels.ransac_batch(A, b, idx, th2, best_cost, best_xi)
        if improved:
            best_e2 = kernels.sq_residuals(A, b, best_xi)
            k_needed = ransac_iterations(p_success, np.count_nonzero(best_e2 < th2) / n, 3, max_iters)
    return (None if best_e2 is None else best_xi), best_e2, done


def ransac_twist(xy: np.ndarray, flow: np.ndarray, inv_depth: np.ndarray, threshold: float,
                 rng: np.random.Generator, p_success: float = 0.99, eps: float = 0.7,
                 max_iters: int = 300, batch_min: int = RANSAC_BATCH_MIN):
    """3-point RANSAC for the twist: every hypothesis is the exact solve of the 6x6 system of
    three tracks; hypotheses are drawn in batches and solved and scored compiled
    (``kernels.ransac_batch``), with the batch size set by the adaptive count
    ``k = log(1 - p) / log(1 - eps^3)``, eps updated from the best inlier ratio so far.

    threshold: inlier radius on |M_i xi - pdot_i| (the units of flow). Scoring is MSAC (truncated
    squared residuals), a better ranking than the inlier count at the same cost.
    Returns ``(xi (6,) refitted on the inliers, inliers (N,) bool, n_hypotheses)``; xi is NaN when
    fewer than 3 points or no hypothesis is solvable.
    """
    n = len(xy)
    if n < 3:
        return np.full(6, np.nan), np.zeros(n, bool), 0
    M = motion_field_matrix(xy, inv_depth)
    A = M.reshape(-1, 6)
    b = np.ascontiguousarray(flow, dtype=float).reshape(-1)
    th2 = threshold * threshold
    xi, e2, done = _ransac_best(A, b, th2, rng, p_success, eps, max_iters, batch_min)
    if xi is None:
        return np.full(6, np.nan), np.zeros(n, bool), done
    xr = np.empty(6)
    for _ in range(2):   # refit on the inliers, then re-select them with the refit
        inliers = e2 < th2
        if inliers.sum() < 3 or not kernels.lstsq_masked(A, b, inliers, xr):
            break
        xi = xr.copy()
        e2 = kernels.sq_residuals(A, b, xi)
    return xi, e2 < th2, done


def inverse_depth(xy: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """1/Z of the mat-plane point (z_world = 0) seen at normalised image points xy (N, 2).

    The ray ``p_cam(s) = s [x, y, 1]`` meets the plane where ``p_wc_z + s (R_wc[2] . [x, y, 1]) = 0``;
    Z = s because the ray's third camera coordinate is 1. So
    ``1/Z = -(R_wc[2] . [x, y, 1]) / p_wc_z``: tilt (roll, pitch) enters through R_wc[2]. Rays that
    miss the plane ahead get 1/Z <= 0.
    """
    r = T_world_cam[2, :3]
    return -(xy @ r[:2] + r[2]) / T_world_cam[2, 3]


def adjoint_body_cam(T_body_cam: np.ndarray) -> np.ndarray:
    """6x6 map of a camera-frame twist [omega_cam; v_cam] to the body-frame twist
    [omega_body; v_body] of the same rigid body (camera and body rigidly attached).

    omega_body = R_bc omega_cam; the camera origin moves with v_body + omega_body x p_bc, so
    ``v_body = R_bc v_cam - omega_body x p_bc = R_bc v_cam + [p_bc]x R_bc omega_cam``.
    This is the SE(3) adjoint of T_body_cam in [rotation, translation] order (gtsam's
    ``Pose3.AdjointMap``).
    """
    R, p = T_body_cam[:3, :3], T_body_cam[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(p) @ R
    return Ad


def twist_cam_to_body(omega_cam, v_cam, T_body_cam):
    """Camera-frame twist(s) (3,) or (N, 3) -> (omega_body, v_body), see ``adjoint_body_cam``."""
    R, p = T_body_cam[:3, :3], T_body_cam[:3, 3]
    omega_body = np.asarray(omega_cam, float) @ R.T
    v_body = np.asarray(v_cam, float) @ R.T + np.cross(p, omega_body)
    return omega_body, v_body


def _rodrigues(w) -> np.ndarray:
    return cv2.Rodrigues(np.ascontiguousarray(w, dtype=float))[0]


def _camera_pose_at_mid(T_world_cam0, xi_cam, dt, T_world_cam1=None):
    """Camera pose at t0 + dt/2: interpolated between the two poses when both are known, else
    T0 moved by the twist itself (right perturbation in the camera frame, first order)."""
    R0 = T_world_cam0[:3, :3]
    if T_world_cam1 is not None:
        w = cv2.Rodrigues(np.ascontiguousarray(R0.T @ T_world_cam1[:3, :3]))[0].ravel()
        return make_T(R0 @ _rodrigues(0.5 * w), 0.5 * (T_world_cam0[:3, 3] + T_world_cam1[:3, 3]))
    h = 0.5 * dt
    return make_T(R0 @ _rodrigues(xi_cam[:3] * h), T_world_cam0[:3, 3] + R0 @ (xi_cam[3:] * h))


def twist_from_tracks(xy0: np.ndarray, xy1: np.ndarray, dt: float, T_world_cam0: np.ndarray,
                      focal_px: float, cfg: FlowConfig = FlowConfig(), rng=None,
                      T_world_cam1: np.ndarray | None = None):
    """Camera twist from point tracks on the mat plane.

    xy0, xy1 (N, 2): normalised coordinates of the same points at t0 and t1 = t0 + dt.
    T_world_cam0: camera pose at t0 (T_world_cam1 at t1, optional). focal_px: to express the
    pixel thresholds of cfg in normalised units.
    Returns ``(xi_cam (6,) [omega_cam; v_cam] | None, cov_cam (6, 6) | None, inliers (N,), info)``.

    Inliers: RANSAC at ``ransac_threshold_px``, then re-gated at the 99.9 % chi-square radius of
    the residual scale they show (iterated to a fixed point, at most 5 times): a threshold below ~3.7 sigma would
    cut the residual distribution and make the covariance overconfident, one far above it would
    let outliers in. cov = s^2 (M^T M)^-1 on the final inliers, s^2 = |r|^2 / (2 n - 8), floored
    at ``min_sigma_px``.
    """
    rng = np.random.default_rng(cfg.seed) if rng is None else rng
    info = {"n_tracks": int(len(xy0))}
    if not dt > 0:
        return None, None, np.zeros(len(xy0), bool), {**info, "reason": f"dt {dt} s not positive"}
    scale = focal_px * dt                       # normalised flow (1/s) -> pixels of displacement
    mid = 0.5 * (xy0 + xy1)
    flow = (xy1 - xy0) / dt
    T_mid = T_world_cam0 if T_world_cam1 is None else _camera_pose_at_mid(T_world_cam0, None, dt, T_world_cam1)
    rho = inverse_depth(mid, T_mid)
    valid = (rho > cfg.min_inv_depth) & np.isfinite(flow).all(axis=1)
    n_valid = int(valid.sum())
    info["n_depth"] = n_valid
    if n_valid < max(cfg.min_inliers, 3):
        return None, None, np.zeros(len(xy0), bool), {**info, "reason": f"only {n_valid} tracks see the mat"}
    # RANSAC on the system of the tracks that see the mat (usually all of them: no copies then);
    # its best hypothesis' inliers start the refit below (a refit inside RANSAC first would be
    # the loop's first pass anyway)
    idx = None if n_valid == len(valid) else np.flatnonzero(valid)
    m, f, rho_v = (mid, flow, rho) if idx is None else (mid[idx], flow[idx], rho[idx])
    Aall = _rows(m, rho_v)
    ball = np.ascontiguousarray(f).reshape(-1)
    th2 = (cfg.ransac_threshold_px / scale) ** 2
    xi, e2, n_hyp = _ransac_best(Aall, ball, th2, rng, cfg.ransac_p_success, cfg.ransac_eps,
                                 cfg.ransac_max_iters, RANSAC_BATCH_MIN)
    info["ransac_hypotheses"] = n_hyp
    inl = np.zeros(len(m), bool) if xi is None else e2 < th2
    n_w = int(inl.sum())
    info["n_ransac_inliers"] = n_w
    if n_w < 3:
        return None, None, np.zeros(len(xy0), bool), {**info, "reason": "RANSAC found no consistent twist"}
    if T_world_cam1 is None:
        # Depth at the midpoint time needs the twist (refitted on the inliers); one fixed-point
        # step is enough (the change of depth over dt/2 is a few percent, its own error second order).
        xr = np.empty(6)
        if kernels.lstsq_masked(Aall, ball, inl, xr):
            xi = xr
        rho_mid = inverse_depth(m, _camera_pose_at_mid(T_world_cam0, xi, dt))
        Aall = _rows(m, np.where(rho_mid > cfg.min_inv_depth, rho_mid, rho_v))
    # Refit on the inliers and re-gate them at the 99.9 % radius of their own residual scale,
    # to a fixed point (at most 5 fits); Ninv: the inverse normal matrix of the final fit
    status, xi, s2, Ninv = kernels.refit_twist(Aall, ball, inl, (cfg.min_sigma_px / scale) ** 2, _CHI2_2_999, 5)
    if status == 1:
        return None, None, np.zeros(len(xy0), bool), {**info, "reason": "inliers do not fix the twist"}
    n_in = int(np.count_nonzero(inl))
    info["n_inliers"] = n_in
    info["sigma_px"] = float(np.sqrt(s2) * scale)
    if idx is None:
        inliers = inl
    else:
        inliers = np.zeros(len(xy0), bool)
        inliers[idx[inl]] = True
    if n_in < cfg.min_inliers:
        return None, None, inliers, {**info, "reason": f"{n_in} inliers < min_inliers {cfg.min_inliers}"}
    if status == 2:
        return None, None, inliers, {**info, "reason": "twist not observable from the inliers"}
    return xi, s2 * Ninv, inliers, {**info, "reason": "ok"}


# ----------------------------------------------------------------------------------------------
# Corners

def detect_corners(image: np.ndarray, cfg: FlowConfig = FlowConfig(), detector=None) -> np.ndarray:
    """Corners (N, 2) float32 pixels spread over the image: the strongest ``ceil(max_corners /
    cells)`` per cell of a ``cfg.grid`` (rows, cols) grid, at most ``max_corners`` in all, none
    closer than ``border_px`` to the edge (KLT's window would leave the image)."""
    h, w = image.shape[:2]
    if cfg.detector == "fast":
        det = detector if detector is not None else cv2.FastFeatureDetector_create(cfg.fast_threshold, True)
        kps = det.detect(image, None)
        if not kps:
            return np.zeros((0, 2), np.float32)
        pts = cv2.KeyPoint_convert(kps)
        score = np.fromiter((k.response for k in kps), float, len(kps))
    else:
        g = cv2.goodFeaturesToTrack(image, maxCorners=4 * cfg.max_corners, qualityLevel=0.01,
                                    minDistance=cfg.min_distance_px)
        if g is None:
            return np.zeros((0, 2), np.float32)
        pts = g.reshape(-1, 2)
        score = -np.arange(len(pts), dtype=float)          # returned strongest first
    b = cfg.border_px
    inside = (pts[:, 0] >= b) & (pts[:, 0] <= w - 1 - b) & (pts[:, 1] >= b) & (pts[:, 1] <= h - 1 - b)
    pts, score = pts[inside], score[inside]
    gr, gc = int(cfg.grid[0]), int(cfg.grid[1])
    cell = (np.minimum((pts[:, 1] * gr / h).astype(int), gr - 1) * gc
            + np.minimum((pts[:, 0] * gc / w).astype(int), gc - 1))
    order = np.lexsort((-score, cell))                    # by cell, strongest first in each
    cell_sorted = cell[order]
    start = np.flatnonzero(np.r_[True, cell_sorted[1:] != cell_sorted[:-1]])
    rank = np.arange(len(order)) - np.repeat(start, np.diff(np.r_[start, len(order)]))
    per_cell = int(np.ceil(cfg.max_corners / (gr * gc)))
    keep = order[rank < per_cell]
    if len(keep) > cfg.max_corners:
        keep = keep[np.argsort(-score[keep], kind="stable")[: cfg.max_corners]]
    return np.ascontiguousarray(pts[keep], dtype=np.float32)


# ----------------------------------------------------------------------------------------------

class FlowTracker:
    """Twist between consecutive frames from KLT tracks. State (explicit, see ``reset``): the
    previous image, its time stamp and the corners detected in it.

    ``step(t, image, T_world_body_prev, T_world_body_now=None) -> (Twist | None, info)``:
    T_world_body_prev is the body pose at the previous frame (depth of the tracks); the pose at
    this frame, when known, refines the midpoint pose. info holds counts, the reason when there is
    no twist, and per-stage times (s, by ``clock``): ``t_corners``, ``t_klt``, ``t_ransac``.
    """

    def __init__(self, calib, cfg: FlowConfig = FlowConfig(), rng=None, clock=time.perf_counter):
        self.calib = calib
        self.cfg = cfg
        self._clock = clock           # for the stage times in info (time.process_time: CPU time)
        self.rng = np.random.default_rng(cfg.seed) if rng is None else rng
        self._fast = cv2.FastFeatureDetector_create(cfg.fast_threshold, True)
        K = calib.camera.K
        self._focal = 0.5 * (K[0, 0] + K[1, 1])
        self._Ad = adjoint_body_cam(calib.T_body_cam)
        self._win = (int(cfg.klt_win_px), int(cfg.klt_win_px))
        self._crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(cfg.klt_iters), float(cfg.klt_eps))
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame: the next ``step`` only detects corners."""
        self._prev_img = None
        self._prev_t = None
        self._prev_pts = None
        self._n_detected = 0
        self._last_xi = None          # latest camera twist [omega; v] (KLT prediction)
        self._err_ref = None          # median KLT patch difference of the latest tracks

    @staticmethod
    def _gray(image) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if img.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        return np.ascontiguousarray(img)

    def _remember(self, t, img, info, kept=None):
        """Make img the previous frame. Its corners are the tracks that survived (kept, pixels)
        while they number at least redetect_fraction of the last detection; below that, fresh
        corners are detected (FAST costs about as much as the KLT of 60 tracks on this size)."""
        if kept is not None and len(kept) >= max(self.cfg.redetect_fraction * self._n_detected, self.cfg.min_inliers):
            self._prev_pts = np.ascontiguousarray(kept, dtype=np.float32)
        else:
            t0 = self._clock()
            self._prev_pts = detect_corners(img, self.cfg, self._fast)
            self._n_detected = len(self._prev_pts)
            info["t_corners"] = self._clock() - t0
        info["n_corners_next"] = int(len(self._prev_pts))
        self._prev_img, self._prev_t = img, float(t)

    def _predict(self, p0, dt, T_world_body_prev):
        """Pixels where the previous corners should land, from the latest camera twist
        (constant-velocity motion field with the depth of T_world_body_prev), or None."""
        if self._last_xi is None or T_world_body_prev is None or not 0 < dt <= self.cfg.max_dt:
            return None
        T_wc0 = np.asarray(T_world_body_prev, float) @ self.calib.T_body_cam
        cam = self.calib.camera
        if not cam.has_distortion:
            return kernels.predict_pixels(p0, cam.K_inv, cam.K, T_wc0, self._last_xi, float(dt),
                                          float(self.cfg.min_inv_depth))
        xy0 = cam.normalize(p0)
        rho = inverse_depth(xy0, T_wc0)
        rho = np.where(rho > self.cfg.min_inv_depth, rho, 0.0)    # unknown depth: rotation only
        pred = cam.distort_normalized(xy0 + (motion_field_matrix(xy0, rho) @ self._last_xi) * dt)
        return np.where(np.isfinite(pred), pred, p0).astype(np.float32)

    def _klt(self, img, p0, guess, levels):
        flags = 0 if guess is None else cv2.OPTFLOW_USE_INITIAL_FLOW
        g1 = None if guess is None else guess.reshape(-1, 1, 2).copy()
        p1, st1, err = cv2.calcOpticalFlowPyrLK(self._prev_img, img, p0.reshape(-1, 1, 2), g1,
                                                winSize=self._win, maxLevel=levels, criteria=self._crit, flags=flags)
        p1 = p1.reshape(-1, 2)
        h, w = img.shape[:2]
        # the tracks found inside the image, and their median patch difference (mean absolute
        # grey-level difference over the window): the sign of a prediction that led KLT astray
        # (see ``track``)
        ok, med_err = kernels.klt_found(p1, st1.ravel(), err.ravel(), w, h)
        if not self.cfg.fb_check:
            return p1, ok, med_err
        # backward from p1, started where the same predicted displacement leads back: the check
        # must not be told where p0 is
        g0 = None if guess is None else (p1 - (guess - p0)).reshape(-1, 1, 2).astype(np.float32)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(img, self._prev_img, p1.reshape(-1, 1, 2), g0,
                                               winSize=self._win, maxLevel=levels, criteria=self._crit, flags=flags)
        fb = np.sqrt(np.sum((p0b.reshape(-1, 2) - p0) ** 2, axis=1))
        ok &= (st2.ravel() == 1) & (fb < self.cfg.fb_max_px)
        return p1, ok, med_err

    def track(self, img: np.ndarray, dt: float | None = None, T_world_body_prev=None):
        """KLT of the previous corners into img (and back, with ``fb_check``) -> (p0, p1) pixels of
        the tracks KLT found (that pass the forward-backward check) and that stay in the image.

        With a prediction (the latest twist, dt and the previous pose known) KLT starts at the
        predicted positions and searches only ``klt_levels_predicted`` pyramid levels (none by
        default: ~2.5x cheaper than the full pyramid). The prediction is taken as failed (the
        motion changed), and the full pyramid without prediction is run instead, when fewer than
        half of the tracks survive or when their median patch difference exceeds
        ``klt_err_jump`` times that of the previous frame's tracks: a wrong prediction leads KLT
        to consistent but wrong local minima, which RANSAC alone would accept.
        """
        p0 = self._prev_pts.reshape(-1, 2)
        guess = self._predict(p0, dt, T_world_body_prev) if dt is not None else None
        if guess is not None:
            p1, ok, med = self._klt(img, p0, guess, int(self.cfg.klt_levels_predicted))
            ref = self._err_ref
            if ok.sum() * 2 >= len(p0) and (ref is None or med <= self.cfg.klt_err_jump * ref):
                self._err_ref = med
                return p0[ok].astype(float), p1[ok].astype(float)
        p1, ok, med = self._klt(img, p0, None, int(self.cfg.klt_levels))
        self._err_ref = med if np.isfinite(med) else None
        return p0[ok].astype(float), p1[ok].astype(float)

    def step(self, t: float, image, T_world_body_prev, T_world_body_now=None):
        img = self._gray(image)
        info = {"reason": "", "t_corners": 0.0, "t_klt": 0.0, "t_ransac": 0.0}
        if self._prev_img is None or len(self._prev_pts) == 0:
            info["reason"] = "first frame" if self._prev_img is None else "no corners in the previous frame"
            self._remember(t, img, info)
            return None, info
        if img.shape != self._prev_img.shape:
            self._remember(t, img, info)
            info["reason"] = "image size changed"
            return None, info
        t_prev = self._prev_t
        dt = float(t) - t_prev
        if not dt > 0:
            self._remember(t, img, info)
            info["reason"] = f"time did not advance (dt = {dt} s)"
            return None, info
        t0 = self._clock()
        p0, p1 = self.track(img, dt, T_world_body_prev)
        info["t_klt"] = self._clock() - t0
        info["n_corners"] = int(len(self._prev_pts))
        info["n_tracked"] = int(len(p0))
        twist = None
        kept = p1
        if T_world_body_prev is None:
            info["reason"] = "no pose at the previous frame (depth unknown)"
        elif dt > self.cfg.max_dt:
            info["reason"] = f"frames {dt:.3f} s apart > max_dt {self.cfg.max_dt} s"
        elif len(p0) < self.cfg.min_inliers:
            info["reason"] = f"only {len(p0)} tracks survive KLT"
        else:
            t0 = self._clock()
            T_bc = self.calib.T_body_cam
            T_wc0 = np.asarray(T_world_body_prev, float) @ T_bc
            T_wc1 = None if T_world_body_now is None else np.asarray(T_world_body_now, float) @ T_bc
            xi, cov, inl, tinfo = twist_from_tracks(self.calib.camera.normalize(p0), self.calib.camera.normalize(p1), dt, T_wc0,
                                                    self._focal, self.cfg, self.rng, T_wc1)
            info.update(tinfo)
            kept = p1[inl] if inl.sum() >= self.cfg.min_inliers else p1
            self._last_xi = xi
            if xi is not None:
                Ad = self._Ad
                xb = Ad @ xi
                cov_b = Ad @ cov @ Ad.T
                try:
                    twist = Twist(t_prev, float(t), xb[:3], xb[3:], 0.5 * (cov_b + cov_b.T), int(inl.sum()))
                except ValueError as e:
                    info["reason"] = f"invalid twist: {e}"
            info["t_ransac"] = self._clock() - t0
        self._remember(t, img, info, kept)
        return twist, info
