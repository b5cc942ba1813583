"""Rotations and rigid transforms.

Conventions (DESIGN.md): ``T_a_b`` maps coordinates in frame b into frame a; Euler angles are
``[roll, pitch, yaw]`` with ``R_world_body = Rz(yaw) Ry(pitch) Rx(roll)`` (ZYX) unless a reader
says otherwise (UPenn logs: ZXY). Euler angles appear only at the edges (readers, writers, plots).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# scipy's intrinsic sequence for each supported convention, and the order in which
# [roll, pitch, yaw] enter it.
_EULER = {
    "ZYX": ("ZYX", [2, 1, 0]),  # R = Rz(yaw) Ry(pitch) Rx(roll)
    "ZXY": ("ZXY", [2, 0, 1]),  # R = Rz(yaw) Rx(roll) Ry(pitch)  (UPenn MEAM 620)
}


def euler_to_R(rpy, convention: str = "ZYX") -> np.ndarray:
    """[roll, pitch, yaw] (rad), shape (3,) or (N, 3) -> rotation matrices (3, 3) or (N, 3, 3)."""
    seq, order = _EULER[convention]
    rpy = np.asarray(rpy, dtype=float)
    return Rotation.from_euler(seq, rpy[..., order]).as_matrix()


def R_to_euler(R, convention: str = "ZYX") -> np.ndarray:
    """Rotation matrices (3, 3) or (N, 3, 3) -> [roll, pitch, yaw] (rad)."""
    seq, order = _EULER[convention]
    angles = Rotation.from_matrix(np.asarray(R, dtype=float)).as_euler(seq)
    out = np.empty_like(angles)
    out[..., order] = angles
    return out


def R_to_quat_wxyz(R) -> np.ndarray:
    """Rotation matrices -> unit quaternions, scalar first, with qw >= 0."""
    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat(scalar_first=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def quat_wxyz_to_R(q) -> np.ndarray:
    return Rotation.from_quat(np.asarray(q, dtype=float), scalar_first=True).as_matrix()


def skew(w) -> np.ndarray:
    """3-vector -> 3x3 cross-product matrix, ``skew(a) @ b == cross(a, b)``."""
    w = np.asarray(w, dtype=float)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def make_T(R, p) -> np.ndarray:
    """Rotation (3, 3) and translation (3,) -> homogeneous 4x4 (batched over leading axes)."""
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def inv_T(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, p))


def so3_log(R) -> np.ndarray:
    """Rotation matrix (or batch) -> rotation vector (rad)."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def so3_exp(w) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(w, dtype=float)).as_matrix()


def rotation_angle(R_a, R_b) -> np.ndarray:
    """Geodesic angle (rad) between rotations, batched."""
    R_rel = np.einsum("...ji,...jk->...ik", np.asarray(R_a, float), np.asarray(R_b, float))
    c = (np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def pose_error(T_est, T_true) -> np.ndarray:
    """Right (body-frame) error in Pose3 tangent order [rotation, translation].

    ``xi = [Log(R_est^T R_true), R_est^T (p_true - p_est)]`` -- to first order the same as
    gtsam's ``Pose3.Logmap(T_est.between(T_true))`` and the error whose covariance a
    marginal of ``X(k)`` describes.
    """
    T_est = np.asarray(T_est, float)
    T_true = np.asarray(T_true, float)
    R_est_T = np.swapaxes(T_est[..., :3, :3], -1, -2)
    dR = R_est_T @ T_true[..., :3, :3]
    dp = np.einsum("...ij,...j->...i", R_est_T, T_true[..., :3, 3] - T_est[..., :3, 3])
    return np.concatenate([so3_log(dR), dp], axis=-1)
