"""Per-frame errors of an estimate against the truth, and their NEES.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.core.flight import Truth
from frontends.core.geometry import make_T, pose_error, rotation_angle
from graph.estimators.base import TrajectoryEstimate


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
        k6 = both & np.all(np.isfinite(est.cov[:, :6, :6]), axis=(1, 2))
        nees_pose[k6] = _mahalanobis(xi[k6], est.cov[k6, :6, :6])
        e9 = np.concatenate([xi, -dv], axis=1)
        k9 = k6 & np.all(np.isfinite(e9), axis=1) & np.all(np.isfinite(est.cov), axis=(1, 2))
        nees[k9] = _mahalanobis(e9[k9], est.cov[k9])
    return Errors(est.t, xi, dp, dtheta, dv, nees_pose, nees, both)


def _mahalanobis(e: np.ndarray, C: np.ndarray):
    """``e_k^T C_k^-1 e_k`` of the stacks e (n, d), C (n, d, d) through the Cholesky factors, all
    at once (the loop over frames in LAPACK, not Python: 9x faster on a flight); NaN where C_k is
    not positive definite (then one at a time, to find them). One e (d,) and C (d, d): a float."""
    e, C = np.asarray(e, dtype=float), np.asarray(C, dtype=float)
    if e.ndim == 1:
        return float(_mahalanobis(e[None], C[None])[0])
    if len(e) == 0:
        return np.zeros(0)
    try:
        L = np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return np.array([_mahalanobis(e[i:i + 1], C[i:i + 1])[0] if _has_cholesky(C[i]) else np.nan
                         for i in range(len(e))])
    z = np.linalg.solve(L, e[..., None])[..., 0]
    return np.einsum("ij,ij->i", z, z)


def _has_cholesky(C: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        return False
    return True


def truth_misfit(result, first_s: float = 3.0, max_error_m: float = 0.5) -> str | None:
    """Why the truth does not seem to belong to the flight, or None: most frames outside the
    truth's time span, or the raw tag poses metres away from it over the first seconds (a Vicon
    file of another flight: RMSE of metres, silently, otherwise)."""
    truth, frames = result.flight.truth, result.frames
    if truth is None or not frames:
        return None
    t = np.array([f.t for f in frames])
    inside = (t >= truth.t[0]) & (t <= truth.t[-1])
    if inside.mean() < 0.5:
        return (f"only {100 * inside.mean():.0f} % of the frames lie in its span {truth.t[0]:.3f}-{truth.t[-1]:.3f} s "
                f"(the flight: {t[0]:.3f}-{t[-1]:.3f} s)")
    sel = [k for k, f in enumerate(frames) if f.tag_pose is not None and inside[k] and f.t <= t[0] + first_s]
    if len(sel) < 5:
        return None
    tr = truth.at(t[sel])
    d = np.array([frames[k].tag_pose.T_world_body[:3, 3] for k in sel]) - tr.p_world_body
    err = float(np.nanmedian(np.linalg.norm(d, axis=1)))
    if err > max_error_m:
        return f"the tag poses of the first {first_s:g} s are {err:.2f} m from it (median)"
    return None
