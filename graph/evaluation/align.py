"""SE(3) alignment of an estimate to the truth (Umeyama 1991, without scale), as ``evo_ape -a``.

Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
IEEE PAMI 13(4), 1991: for points x_i (estimate) and y_i (truth), the (c, R, t) minimising
(1/n) sum ||y_i - (c R x_i + t)||^2 is, with mu_x, mu_y the means, sigma_x^2 = (1/n) sum
||x_i - mu_x||^2 and Sigma_xy = (1/n) sum (y_i - mu_y)(x_i - mu_x)^T = U D V^T (SVD):

    S = I, or diag(1, 1, -1) when det(U) det(V) < 0            (eq. 39 / 43: a rotation, not a reflection)
    R = U S V^T                                                 (eq. 40)
    c = tr(D S) / sigma_x^2   (1 when scale is not estimated)   (eq. 42)
    t = mu_y - c R mu_x                                         (eq. 41)

Only positions enter, as in evo. The transform maps the estimate's frame (the mat) into the
truth's (Vicon): ``T_truth_est``; for a real log it is the mat-to-Vicon offset. Applied to a
trajectory: p' = R p + t, R_world_body' = R R_world_body, v' = R v. A right (body-frame) pose
covariance is unchanged by it; the world velocity block turns with R.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.core.geometry import make_T, so3_log
from graph.estimators.base import TrajectoryEstimate

__all__ = ["umeyama", "Alignment", "align_positions", "aligned_estimate", "alignment_errors", "MIN_ALIGN_FRAMES"]

MIN_ALIGN_FRAMES = 3


def umeyama(x, y, with_scale: bool = False):
    """x, y (N, 3) -> (R (3, 3), t (3,), c) minimising sum ||y - (c R x + t)||^2."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"umeyama: x and y must both be (N, 3), got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < MIN_ALIGN_FRAMES:
        raise ValueError(f"umeyama: {n} points do not fix a rotation (need >= 3 not on a line)")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    U, D, Vt = np.linalg.svd(yc.T @ xc / n)
    if np.sum(D > 1e-12 * max(D[0], 1e-300)) < 2:
        raise ValueError("umeyama: the points are (nearly) collinear: the rotation about their line is not fixed")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    c = float(np.trace(np.diag(D) @ S) / np.mean(np.sum(xc**2, axis=1))) if with_scale else 1.0
    return R, my - c * R @ mx, c


@dataclass(frozen=True)
class Alignment:
    """T_truth_est (4x4; a similarity when scaled) over ``frames`` frames."""

    T_truth_est: np.ndarray
    scale: float
    frames: int

    @property
    def translation_m(self) -> np.ndarray:
        return self.T_truth_est[:3, 3]

    @property
    def rotation(self) -> np.ndarray:
        return self.T_truth_est[:3, :3] / self.scale

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(so3_log(self.rotation))))

    def to_dict(self) -> dict:
        return {"T_truth_est": self.T_truth_est.tolist(), "translation_m": self.translation_m.tolist(),
                "rotation_deg": self.rotation_deg, "rotation_vector_rad": so3_log(self.rotation).tolist(),
                "scale": self.scale, "frames": self.frames}


def align_positions(p_est, p_truth, with_scale: bool = False) -> Alignment:
    """Umeyama over the rows where both are finite."""
    p_est, p_truth = np.asarray(p_est, float), np.asarray(p_truth, float)
    ok = np.all(np.isfinite(p_est), axis=1) & np.all(np.isfinite(p_truth), axis=1)
    R, t, c = umeyama(p_est[ok], p_truth[ok], with_scale)
    T = make_T(c * R, t)
    return Alignment(T, c, int(ok.sum()))


def aligned_estimate(est: TrajectoryEstimate, A: Alignment) -> TrajectoryEstimate:
    """The estimate moved into the truth's frame (see the module docstring)."""
    Rs, R = A.T_truth_est[:3, :3], A.rotation
    cov = None
    if est.cov is not None:
        G = np.eye(9)
        G[6:, 6:] = R                   # the world velocity turns; the right pose perturbation does not
        cov = G @ est.cov @ G.T
    return TrajectoryEstimate(est.name, est.t, est.p_world_body @ Rs.T + A.translation_m,
                              np.einsum("ij,njk->nik", R, est.R_world_body), est.v_world @ Rs.T, cov, est.bias)


def alignment_errors(est: TrajectoryEstimate, truth_at_t) -> tuple[Alignment, TrajectoryEstimate]:
    """The Umeyama alignment of ``est`` to the truth at its frame times, and the aligned estimate."""
    ok = est.valid & np.all(np.isfinite(truth_at_t.p_world_body), axis=1)
    A = align_positions(np.where(ok[:, None], est.p_world_body, np.nan), truth_at_t.p_world_body)
    return A, aligned_estimate(est, A)

