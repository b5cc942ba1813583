"""The body twist from tracked image points: motion field, 3-point RANSAC, refit, adjoint.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from frontends.config import FlowConfig
from frontends.core.geometry import make_T, skew
from frontends.flow import kernels

__all__ = ["motion_field_matrix", "solve_twist", "ransac_twist", "ransac_iterations",
           "inverse_depth", "twist_from_tracks", "adjoint_body_cam", "twist_cam_to_body"]


_CHI2_2_999 = 13.815510557964274   # chi-square, 2 dof, 0.999 quantile: the final inlier gate


RANSAC_BATCH_MIN = 16              # hypotheses per batch at least (one batch is usually all)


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
        return None, None, np.zeros(len(xy0), bool), {**info, "reason": "time did not advance", "detail": f"dt {dt} s"}
    scale = focal_px * dt                       # normalised flow (1/s) -> pixels of displacement
    mid = 0.5 * (xy0 + xy1)
    flow = (xy1 - xy0) / dt
    T_mid = T_world_cam0 if T_world_cam1 is None else _camera_pose_at_mid(T_world_cam0, None, dt, T_world_cam1)
    rho = inverse_depth(mid, T_mid)
    valid = (rho > cfg.min_inv_depth) & np.isfinite(flow).all(axis=1)
    n_valid = int(valid.sum())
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
        return None, None, inliers, {**info, "reason": "fewer inliers than min_inliers", "detail": f"{n_in} < {cfg.min_inliers}"}
    if status == 2:
        return None, None, inliers, {**info, "reason": "twist not observable from the inliers"}
    return xi, s2 * Ninv, inliers, {**info, "reason": "ok"}
