"""NEES against a noisy truth: the estimate's covariance plus the truth's own, and its verdict.

Model. The truth gives T_meas = T_true Exp(n), n ~ N(0, R_truth) in the same right (body-frame)
tangent coordinates [rotation, translation] as the estimate's covariance, independent of the
estimator's error. The error the evaluation sees is

    xi_meas = Log(T_est^-1 T_meas) = Log(Exp(xi) Exp(n)) = xi + n + O(|xi| |n|)     (BCH)

so Cov(xi_meas) = P + R_truth and the NEES to test is

    eps_k = xi_meas_k^T (P_k + R_truth)^-1 xi_meas_k  ~  chi2(dof)        (dof 6; 9 with velocity)

with R_truth = diag(sigma_rot^2 I3, sigma_pos^2 I3 [, sigma_vel^2 I3]). An isotropic position
noise is the same in the world and the body frame (R sigma^2 I R^T = sigma^2 I), so a Vicon's
figure applies as it is. A truth velocity differentiated from Vicon positions at rate f has
sigma_v ~ sqrt(2) sigma_pos f for white position noise (7 cm/s at 0.5 mm and 100 Hz).

Verdict: the mean of N values against the two-sided chi2 interval of chi2(N dof) / N
(``graph.evaluation.stats.chi2_interval``). That interval assumes independent frames; a
smoother's errors are correlated over ~1 s, so it is too narrow for the frames of one flight:
the report gives N, and Monte Carlo runs (ANEES over runs) are the real test. A fixed offset of
the truth's frame (the mat-to-Vicon transform) is not noise: align first, then test (the
``aligned`` figures).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graph.evaluation.errors import _mahalanobis

from frontends.core.geometry import make_T, pose_error
from frontends.core.settings import setting
from graph.evaluation.stats import chi2_interval

__all__ = ["TruthSettings", "truth_noise_cov", "nees_with_truth_noise", "nees_verdict"]


@dataclass
class TruthSettings:
    """``[truth]``: what the evaluation assumes of the ground truth (a typical Vicon by default:
    ~0.5 mm and ~0.1 degree of white noise per sample)."""
    position_sigma: float = setting(0.0005, 0, 1, unit="m")          # per-sample position noise (m)
    rotation_sigma: float = setting(0.001745, 0, 1, unit="rad")      # per-sample attitude noise (rad): 0.1 deg
    velocity_sigma: float = setting(0.0, 0, 100, unit="m/s")         # > 0: 9-dof NEES with truth velocity noise too
    time_offset_s: float = setting(0.0, -1.0, 1.0, unit="s")         # d: the truth stamped t is the state at t - d
    estimate_time_offset: bool = setting(True)                       # estimate d by cross-correlation and report it
    max_time_offset_s: float = setting(0.2, 0, 1.0, lo_open=True, unit="s")   # the search: +-this


def truth_noise_cov(rotation_sigma: float, position_sigma: float, velocity_sigma: float | None = None) -> np.ndarray:
    d = [rotation_sigma**2] * 3 + [position_sigma**2] * 3
    if velocity_sigma is not None:
        d += [velocity_sigma**2] * 3
    return np.diag(d)


def nees_with_truth_noise(est, truth_at_t, rotation_sigma: float, position_sigma: float,
                          velocity_sigma: float | None = None) -> dict:
    """Per-frame NEES (N,) of the pose (6 dof) and, when the truth and the estimate have a
    velocity and ``velocity_sigma`` is given, of pose + velocity (9 dof), on P + R_truth. Frames
    without an estimate, a truth or a finite covariance are NaN."""
    n = len(est)
    ok = est.valid & np.all(np.isfinite(truth_at_t.p_world_body), axis=1) & np.all(
        np.isfinite(truth_at_t.R_world_body), axis=(1, 2))
    pose, full = np.full(n, np.nan), np.full(n, np.nan)
    if est.cov is None or not ok.any():
        return {"nees_pose": pose, "nees": full}
    xi = np.full((n, 6), np.nan)
    xi[ok] = pose_error(make_T(est.R_world_body[ok], est.p_world_body[ok]),
                        make_T(truth_at_t.R_world_body[ok], truth_at_t.p_world_body[ok]))
    R6 = truth_noise_cov(rotation_sigma, position_sigma)
    has_v = velocity_sigma is not None and truth_at_t.v_world is not None
    R9 = truth_noise_cov(rotation_sigma, position_sigma, velocity_sigma) if has_v else None
    k6 = ok & np.all(np.isfinite(est.cov[:, :6, :6]), axis=(1, 2))      # all frames at once
    pose[k6] = _mahalanobis(xi[k6], est.cov[k6, :6, :6] + R6)
    if has_v:
        e = np.concatenate([xi, -(est.v_world - truth_at_t.v_world)], axis=1)
        k9 = k6 & np.all(np.isfinite(est.cov), axis=(1, 2)) & np.all(np.isfinite(e), axis=1)
        full[k9] = _mahalanobis(e[k9], est.cov[k9] + R9)
    return {"nees_pose": pose, "nees": full}


def nees_verdict(values, dof: int, p: float = 0.95) -> dict:
    """Mean NEES of the finite values, the chi2 interval of that many independent frames, and
    'consistent' / 'overconfident' (above it) / 'conservative' (below)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": float("nan"), "dof": dof, "frames": 0, "interval": [float("nan")] * 2, "verdict": "no data"}
    lo, hi = chi2_interval(dof, v.size, p)
    m = float(v.mean())
    verdict = "consistent" if lo <= m <= hi else ("overconfident" if m > hi else "conservative")
    return {"mean": m, "dof": dof, "frames": int(v.size), "interval": [lo, hi], "p": p, "verdict": verdict}
