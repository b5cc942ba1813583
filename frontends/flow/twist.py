"""The body twist from tracked image points: motion field, 3-point RANSAC, refit, adjoint.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from frontends.config import FlowConfig
from frontends.core.geometry import make_T, so3_exp
from frontends.core.backend import flow as kernels

__all__ = ["motion_field_matrix", "ransac_iterations", "ransac", "inverse_depth", "twist_from_tracks"]


_CHI2_2_999 = 13.815510557964274   # chi-square, 2 dof, 0.999 quantile: the final inlier gate


RANSAC_BATCH_MIN = 16              # hypotheses per batch at least (one batch is usually all)


def motion_field_matrix(xy: np.ndarray, inv_depth: np.ndarray) -> np.ndarray:
    """Normalised points (N, 2) and inverse depths 1/Z (N,) -> M (N, 2, 6) with
    ``pdot_i = M_i @ [omega_cam; v_cam]`` (columns: B(p), A(p)/Z; ``kernels.motion_rows``)."""
    return _rows(xy, inv_depth).reshape(-1, 2, 6)


def _rows(xy, rho) -> np.ndarray:
    """The motion field as (2N, 6) rows (``kernels.motion_rows``)."""
    return kernels.motion_rows(np.ascontiguousarray(xy, dtype=float), np.ascontiguousarray(rho, dtype=float))


def ransac_iterations(p_success: float, inlier_ratio: float, sample_size: int = 3,
                      max_iters: int = 1000) -> int:
    """k = log(1 - p) / log(1 - eps^M): hypotheses needed to draw one all-inlier sample with
    probability p (course reports, eq. 9)."""
    w = min(max(float(inlier_ratio), 1e-6), 1.0) ** sample_size
    if w >= 1.0:
        return 1
    return int(min(max_iters, math.ceil(math.log(1.0 - p_success) / math.log1p(-w))))


def ransac(A, b, th2, rng, p_success, eps, max_iters, batch_min=RANSAC_BATCH_MIN):
    """3-point RANSAC for the twist on a prepared system (A (2N, 6) the motion-field rows, b (2N,)
    the flow, th2 the squared inlier radius in the units of the flow): every hypothesis is the
    exact solve of the 6x6 system of three tracks, drawn here in batches whose size follows the
    adaptive count ``k = log(1 - p) / log(1 - eps^3)`` (eps updated from the best inlier ratio so
    far), solved and scored by the flow kernels (``ransac_batch``: MSAC, truncated squared
    residuals, a better ranking than the inlier count at the same cost). Returns ``(best xi (6,)
    | None, its squared residuals (N,), hypotheses drawn)``."""
    n = len(A) // 2
    k_needed = ransac_iterations(p_success, eps, 3, max_iters)
    done = 0
    best_cost, best_xi, best_e2, found = np.inf, np.empty(6), np.empty(n), False
    while done < min(k_needed, max_iters):
        k = int(min(max(k_needed - done, batch_min), max_iters - done))
        idx = rng.integers(0, n, size=(k, 3))
        done += k
        best_cost, improved, _ = kernels.ransac_batch(A, b, idx, th2, best_cost, best_xi, best_e2)
        if improved:
            found = True
            k_needed = ransac_iterations(p_success, np.count_nonzero(best_e2 < th2) / n, 3, max_iters)
    return (best_xi, best_e2, done) if found else (None, None, done)


def inverse_depth(xy: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """1/Z of the mat-plane point (z_world = 0) seen at normalised image points xy (N, 2).

    The ray ``p_cam(s) = s [x, y, 1]`` meets the plane where ``p_wc_z + s (R_wc[2] . [x, y, 1]) = 0``;
    Z = s because the ray's third camera coordinate is 1. So
    ``1/Z = -(R_wc[2] . [x, y, 1]) / p_wc_z``: tilt (roll, pitch) enters through R_wc[2]. Rays that
    miss the plane ahead get 1/Z <= 0.
    """
    r = T_world_cam[2, :3]
    return -(xy @ r[:2] + r[2]) / T_world_cam[2, 3]


def _plane_row_at_mid(T_world_cam0, T_world_cam1):
    """What ``inverse_depth`` needs of the camera pose interpolated between the two frames
    (``_camera_pose_at_mid``): the third row of its rotation and its height, ``(r (3,), z)``."""
    w = cv2.Rodrigues(T_world_cam0[:3, :3].T @ T_world_cam1[:3, :3])[0]
    r = T_world_cam0[2, :3] @ cv2.Rodrigues(0.5 * w)[0]
    return r, 0.5 * (T_world_cam0[2, 3] + T_world_cam1[2, 3])


def _camera_pose_at_mid(T_world_cam0, xi_cam, dt, T_world_cam1=None):
    """Camera pose at t0 + dt/2: interpolated between the two poses when both are known, else
    T0 moved by the twist itself (right perturbation in the camera frame, first order)."""
    R0 = T_world_cam0[:3, :3]
    if T_world_cam1 is not None:
        w = cv2.Rodrigues(np.ascontiguousarray(R0.T @ T_world_cam1[:3, :3]))[0].ravel()
        return make_T(R0 @ so3_exp(0.5 * w), 0.5 * (T_world_cam0[:3, 3] + T_world_cam1[:3, 3]))
    h = 0.5 * dt
    return make_T(R0 @ so3_exp(xi_cam[:3] * h), T_world_cam0[:3, 3] + R0 @ (xi_cam[3:] * h))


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
        return None, None, np.zeros(len(xy0), bool), {**info, "reason": "time did not advance", "detail": f"dt {dt} s"}
    scale = focal_px * dt                       # normalised flow (1/s) -> pixels of displacement
    mid = 0.5 * (xy0 + xy1)
    flow = (xy1 - xy0) / dt
    r, z = (T_world_cam0[2, :3], T_world_cam0[2, 3]) if T_world_cam1 is None else _plane_row_at_mid(T_world_cam0, T_world_cam1)
    rho = -(mid @ r[:2] + r[2]) / z              # inverse_depth at the pose of the midpoint time
    fin = np.isfinite(flow)
    valid = rho > cfg.min_inv_depth
    valid &= fin[:, 0]
    valid &= fin[:, 1]
    n_valid = int(np.count_nonzero(valid))
    info["n_depth"] = n_valid
    if n_valid < max(cfg.min_inliers, 3):
        return None, None, np.zeros(len(xy0), bool), {**info, "reason": "too few tracks see the mat", "detail": f"{n_valid}"}
    # RANSAC on the system of the tracks that see the mat (usually all of them: no copies then);
    # its best hypothesis' inliers start the refit below (a refit inside RANSAC first would be
    # the loop's first pass anyway)
    idx = None if n_valid == len(valid) else np.flatnonzero(valid)
    m, f, rho_v = (mid, flow, rho) if idx is None else (mid[idx], flow[idx], rho[idx])
    Aall = _rows(m, rho_v)
    ball = np.ascontiguousarray(f).reshape(-1)
    th2 = (cfg.ransac_threshold_px / scale) ** 2
    xi, e2, n_hyp = ransac(Aall, ball, th2, rng, cfg.ransac_p_success, cfg.ransac_eps,
                                 cfg.ransac_max_iters, RANSAC_BATCH_MIN)
    info["ransac_hypotheses"] = n_hyp
    inl = np.zeros(len(m), bool) if xi is None else e2 < th2
    n_w = int(np.count_nonzero(inl))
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
        return None, None, inliers, {**info, "reason": "fewer inliers than min_inliers", "detail": f"{n_in} < {cfg.min_inliers}"}
    if status == 2:
        return None, None, inliers, {**info, "reason": "twist not observable from the inliers"}
    return xi, s2 * Ninv, inliers, {**info, "reason": "ok"}
