"""Estimates against ground truth: errors, RMSE, NEES and their chi-square bounds.

No trajectory alignment: the mat fixes the world frame (DESIGN.md's output contract). RMSE is over
the frames where both the estimate and the truth exist; position as the 3-D norm, rotation as the
geodesic angle, velocity as the 3-D norm (world frame).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from frontends.flight import Truth
from frontends.geometry import make_T, pose_error, rotation_angle

from .estimate import TrajectoryEstimate


@dataclass(frozen=True, eq=False)
class Errors:
    """Per-frame errors of one estimate (NaN where the estimate or the truth is missing).

    xi: (N, 6) right pose error [rotation, translation] (body frame), matching the covariance
    convention; dp: (N, 3) world position error (est - true); dtheta: (N,) geodesic angle (rad);
    dv: (N, 3) world velocity error; nees_pose: (N,) 6-dof NEES; nees: (N,) 9-dof NEES (pose + vel).
    """

    t: np.ndarray
    xi: np.ndarray
    dp: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    nees_pose: np.ndarray
    nees: np.ndarray
    both: np.ndarray


def errors(est: TrajectoryEstimate, truth: Truth) -> Errors:
    """``truth`` must be sampled at the estimate's times (``Truth.at(est.t)``)."""
    n = len(est)
    ok_truth = np.all(np.isfinite(truth.p_world_body), axis=1) & np.all(np.isfinite(truth.R_world_body), axis=(1, 2))
    both = est.valid & ok_truth
    xi = np.full((n, 6), np.nan)
    dtheta = np.full(n, np.nan)
    dp = np.full((n, 3), np.nan)
    dv = np.full((n, 3), np.nan)
    if both.any():
        T_est = make_T(est.R_world_body[both], est.p_world_body[both])
        T_true = make_T(truth.R_world_body[both], truth.p_world_body[both])
        xi[both] = pose_error(T_est, T_true)
        dtheta[both] = rotation_angle(est.R_world_body[both], truth.R_world_body[both])
        dp[both] = est.p_world_body[both] - truth.p_world_body[both]
        if truth.v_world is not None:
            dv[both] = est.v_world[both] - truth.v_world[both]
    nees_pose = np.full(n, np.nan)
    nees = np.full(n, np.nan)
    if est.cov is not None:
        for k in np.flatnonzero(both):
            C = est.cov[k]
            if not np.all(np.isfinite(C[:6, :6])):
                continue
            e = xi[k]
            nees_pose[k] = _mahalanobis(e, C[:6, :6])
            e9 = np.concatenate([xi[k], -dv[k]])
            if np.all(np.isfinite(e9)) and np.all(np.isfinite(C)):
                nees[k] = _mahalanobis(e9, C)
    return Errors(est.t, xi, dp, dtheta, dv, nees_pose, nees, both)


def _mahalanobis(e, C) -> float:
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return np.nan
    z = np.linalg.solve(L, e)
    return float(z @ z)


def chi2_interval(dof: int, n: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of the mean of n independent chi2(dof) NEES values (per-dof mean)."""
    lo, hi = chi2.ppf([(1 - p) / 2, (1 + p) / 2], dof * n)
    return float(lo / n), float(hi / n)


def _rmse(x) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def metrics(est: TrajectoryEstimate, truth: Truth, err: Errors | None = None) -> dict:
    """The metrics.json entry of one estimate (keys of the output contract first)."""
    err = errors(est, truth) if err is None else err
    pos_norm = np.linalg.norm(err.dp, axis=1)
    vel_norm = np.linalg.norm(err.dv, axis=1)
    m = {
        "position_rmse_m": _rmse(pos_norm),
        "rotation_rmse_deg": float(np.degrees(_rmse(err.dtheta))),
        "velocity_rmse_mps": _rmse(vel_norm),
        "frames": int(np.sum(err.both)),
        "frames_total": int(len(est)),
        "frames_estimated": int(np.sum(est.valid)),
        "position_rmse_xyz_m": [_rmse(err.dp[:, i]) for i in range(3)],
        "velocity_rmse_xyz_mps": [_rmse(err.dv[:, i]) for i in range(3)],
        "position_max_m": float(np.nanmax(pos_norm)) if np.any(np.isfinite(pos_norm)) else float("nan"),
        "rotation_max_deg": float(np.degrees(np.nanmax(err.dtheta))) if np.any(np.isfinite(err.dtheta)) else float("nan"),
    }
    for key, arr, dof in (("nees_pose", err.nees_pose, 6), ("nees", err.nees, 9)):
        v = arr[np.isfinite(arr)]
        if v.size:
            m[f"{key}_mean"] = float(v.mean())
            m[f"{key}_dof"] = dof
    return m
