"""Rotations and rigid transforms.

Conventions (DESIGN.md): ``T_a_b`` maps coordinates in frame b into frame a; Euler angles are
``[roll, pitch, yaw]`` with ``R_world_body = Rz(yaw) Ry(pitch) Rx(roll)`` (ZYX) unless a reader
says otherwise (UPenn logs: ZXY). Euler angles appear only at the edges (readers, writers, plots).
"""
from __future__ import annotations

import math

import cv2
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
    """Rotation matrix (or batch) -> rotation vector (rad). One matrix by the axis-angle formula
    with atan2 (accurate at every angle up to near pi, ~5 us against scipy's ~60; OpenCV's
    Rodrigues returns zero below ~1e-5 rad), near pi and batches through scipy."""
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3):
        v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
        if c > -0.9:
            sn = math.sqrt(float(v @ v))
            th = math.atan2(sn, c)
            return v * (th / sn if sn > 1e-8 else 1.0 + th * th / 6.0)
    return Rotation.from_matrix(R).as_rotvec()


def so3_exp(w) -> np.ndarray:
    """Rotation vector(s) (3,) or (N, 3) -> rotation matrices. One vector goes through OpenCV's
    Rodrigues (a few microseconds: the frontends call it per frame), a batch through scipy."""
    w = np.asarray(w, dtype=float)
    if w.shape == (3,):
        return cv2.Rodrigues(np.ascontiguousarray(w))[0]
    return Rotation.from_rotvec(w).as_matrix()


def so3_left_jacobian(phi) -> np.ndarray:
    """SO(3) left Jacobian ``J_l(phi) = integral_0^1 Exp(u phi) du``, (3,) -> (3, 3) or batched
    (N, 3) -> (N, 3, 3): a held body-frame vector rotating with the body integrates to
    ``R J_l(omega dt) f dt``; the translation of ``se3_exp`` is ``J_l(phi) rho``."""
    phi = np.asarray(phi, float)
    one = phi.ndim == 1
    phi = np.atleast_2d(phi)
    th = np.linalg.norm(phi, axis=-1)[:, None, None]
    K = np.zeros((len(phi), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    b = np.where(small, 1 / 6 - th**2 / 120, (ths - np.sin(ths)) / ths**3)
    J = np.eye(3) + a * K + b * (K @ K)
    return J[0] if one else J


def se3_exp(xi) -> np.ndarray:
    """xi (N, 6) [rotation, translation] -> T (N, 4, 4) (gtsam's Pose3.Expmap, batched)."""
    xi = np.atleast_2d(np.asarray(xi, float))
    R = Rotation.from_rotvec(xi[:, :3]).as_matrix()
    t = np.einsum("nij,nj->ni", so3_left_jacobian(xi[:, :3]), xi[:, 3:])
    return make_T(R, t)


def se3_log(T) -> np.ndarray:
    """T (N, 4, 4) -> xi (N, 6) [rotation, translation] (gtsam's Pose3.Logmap, batched)."""
    T = np.asarray(T, float).reshape(-1, 4, 4)
    phi = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
    rho = np.linalg.solve(so3_left_jacobian(phi), T[:, :3, 3][..., None])[..., 0]
    return np.concatenate([phi, rho], axis=1)


def adjoint(T) -> np.ndarray:
    """6x6 adjoint of T_a_b for twists in the order [omega; v]: ``xi_a = adjoint(T_a_b) @ xi_b``.

    For the camera mount, the map of a camera-frame twist [omega_cam; v_cam] to the body-frame
    twist of the same rigid body: omega_body = R_bc omega_cam; the camera origin moves with
    v_body + omega_body x p_bc, so ``v_body = R_bc v_cam + [p_bc]x R_bc omega_cam``. This is
    gtsam's ``Pose3.AdjointMap`` in its [rotation, translation] order."""
    T = np.asarray(T, float)
    R, p = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(p) @ R
    return Ad


# --- scalar forms for the per-frame hot paths: at 3x3 a product in Python floats costs what one
#     numpy call does. Matrices are row-major 9-tuples. ------------------------------------------

def rodrigues9(a: float, b: float, c: float, with_jl: bool):
    """Exp and (optionally) the left Jacobian J_l of the rotation vector (a, b, c), 9 floats each
    (the scalar form of ``so3_exp`` / ``so3_left_jacobian``; the tests hold them to each other)."""
    th2 = a * a + b * b + c * c
    if th2 < 1e-12:
        s1, c1, s2 = 1.0, 0.5, 1.0 / 6.0  # sin(t)/t, (1-cos t)/t², (t-sin t)/t³
    else:
        th = math.sqrt(th2)
        sn = math.sin(th)
        s1, c1, s2 = sn / th, (1 - math.cos(th)) / th2, (th - sn) / (th2 * th)
    # K = skew(a, b, c); K² = phi phi^T - th² I
    aa, bb, cc, ab, ac, bc = a * a - th2, b * b - th2, c * c - th2, a * b, a * c, b * c
    E = (1 + c1 * aa, -s1 * c + c1 * ab, s1 * b + c1 * ac,
         s1 * c + c1 * ab, 1 + c1 * bb, -s1 * a + c1 * bc,
         -s1 * b + c1 * ac, s1 * a + c1 * bc, 1 + c1 * cc)
    if not with_jl:
        return E, None
    J = (1 + s2 * aa, -c1 * c + s2 * ab, c1 * b + s2 * ac,
         c1 * c + s2 * ab, 1 + s2 * bb, -c1 * a + s2 * bc,
         -c1 * b + s2 * ac, c1 * a + s2 * bc, 1 + s2 * cc)
    return E, J


def mv9(M, x, y, z):
    """M (9-tuple) times the vector (x, y, z)."""
    return (M[0] * x + M[1] * y + M[2] * z, M[3] * x + M[4] * y + M[5] * z, M[6] * x + M[7] * y + M[8] * z)


def mm9(A, B):
    """A B of two 9-tuples."""
    return (A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7], A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
            A[3] * B[0] + A[4] * B[3] + A[5] * B[6], A[3] * B[1] + A[4] * B[4] + A[5] * B[7], A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
            A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7], A[6] * B[2] + A[7] * B[5] + A[8] * B[8])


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


# --- SE(3) with Jacobians, batched over leading axes (self-calibration, issue 14) ----------------
# gtsam's conventions: tangent [rotation, translation], right perturbation ``T Exp(xi)``, Exp =
# Pose3.Expmap (the full SE(3) exponential), ``J_r(xi)`` with ``Exp(xi + d) ~ Exp(xi) Exp(J_r d)``,
# ``Ad(T) xi`` with ``T Exp(xi) T^-1 = Exp(Ad(T) xi)``. Series below SMALL_ANGLE rad keep every
# coefficient to ~1e-12 where the closed forms cancel (checked against gtsam: tests).

SMALL_ANGLE = 0.03


def hat(w) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices (``skew`` batched)."""
    w = np.asarray(w, float)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return K


def _series(th, closed, coeffs):
    """closed(th) where th >= SMALL_ANGLE, else the series sum_k coeffs[k] th^(2k)."""
    small = th < SMALL_ANGLE
    ths = np.where(small, 1.0, th)
    t2 = th * th
    ser = coeffs[0] + t2 * (coeffs[1] + t2 * coeffs[2])
    return np.where(small, ser, closed(ths))


def _so3_parts(phi):
    phi = np.asarray(phi, float)
    th = np.sqrt(np.sum(phi * phi, axis=-1))[..., None, None]
    K = hat(phi)
    return th, K, K @ K


def so3_exp_batch(phi) -> np.ndarray:
    """(..., 3) -> (..., 3, 3): Exp of rotation vectors (Rodrigues)."""
    th, K, K2 = _so3_parts(phi)
    a = _series(th, lambda t: np.sin(t) / t, (1.0, -1 / 6, 1 / 120))
    b = _series(th, lambda t: (1 - np.cos(t)) / t**2, (0.5, -1 / 24, 1 / 720))
    return np.eye(3) + a * K + b * K2


def so3_log_batch(R) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) rotation vectors, accurate near 0 and, through scipy, near pi."""
    R = np.asarray(R, float)
    w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sqrt(np.sum(w * w, axis=-1))
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    th = np.arctan2(s, c)
    scale = np.where(th < SMALL_ANGLE, 1.0 + th * th / 6.0 + 7.0 * th**4 / 360.0, th / np.where(s > 0, s, 1.0))
    out = w * scale[..., None]
    far = th > np.pi - 1e-3                       # sin(th) ~ 0: the axis from the symmetric part
    if np.any(far):
        out[far] = Rotation.from_matrix(R[far]).as_rotvec()
    return out


def so3_jl_batch(phi) -> np.ndarray:
    """(..., 3) -> (..., 3, 3): the SO(3) left Jacobian (``so3_left_jacobian``, any batch shape)."""
    th, K, K2 = _so3_parts(phi)
    a = _series(th, lambda t: (1 - np.cos(t)) / t**2, (0.5, -1 / 24, 1 / 720))
    b = _series(th, lambda t: (t - np.sin(t)) / t**3, (1 / 6, -1 / 120, 1 / 5040))
    return np.eye(3) + a * K + b * K2


def so3_jl_inv_batch(phi) -> np.ndarray:
    """(..., 3) -> (..., 3, 3): inverse of the SO(3) left Jacobian."""
    th, K, K2 = _so3_parts(phi)
    b = _series(th, lambda t: 1 / t**2 - (1 + np.cos(t)) / (2 * t * np.sin(t)), (1 / 12, 1 / 720, 1 / 30240))
    return np.eye(3) - 0.5 * K + b * K2


def _se3_Q(phi, rho) -> np.ndarray:
    """The lower-left block of the SE(3) left Jacobian in [rotation, translation] order
    (Barfoot, State Estimation for Robotics, eq. 7.86)."""
    th, P, PP = _so3_parts(phi)
    Rh = hat(rho)
    c1 = _series(th, lambda t: (t - np.sin(t)) / t**3, (1 / 6, -1 / 120, 1 / 5040))
    c2 = _series(th, lambda t: (t**2 + 2 * np.cos(t) - 2) / (2 * t**4), (1 / 24, -1 / 720, 1 / 40320))
    c3 = _series(th, lambda t: (2 * t - 3 * np.sin(t) + t * np.cos(t)) / (2 * t**5), (1 / 120, -1 / 2520, 1 / 120960))
    PR, RP = P @ Rh, Rh @ P
    PRP = PR @ P
    return 0.5 * Rh + c1 * (PR + RP + PRP) + c2 * (PP @ Rh + RP @ P - 3.0 * PRP) + c3 * (PRP @ P + PP @ RP)


def se3_exp_batch(xi) -> np.ndarray:
    """(..., 6) -> (..., 4, 4): gtsam's Pose3.Expmap, any batch shape."""
    xi = np.asarray(xi, float)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = so3_exp_batch(xi[..., :3])
    T[..., :3, 3] = np.einsum("...ij,...j->...i", so3_jl_batch(xi[..., :3]), xi[..., 3:])
    T[..., 3, 3] = 1.0
    return T


def se3_log_batch(T) -> np.ndarray:
    """(..., 4, 4) -> (..., 6): gtsam's Pose3.Logmap, any batch shape."""
    T = np.asarray(T, float)
    phi = so3_log_batch(T[..., :3, :3])
    rho = np.einsum("...ij,...j->...i", so3_jl_inv_batch(phi), T[..., :3, 3])
    return np.concatenate([phi, rho], axis=-1)


def se3_jl_batch(xi) -> np.ndarray:
    """(..., 6) -> (..., 6, 6): SE(3) left Jacobian, ``Exp(xi + d) ~ Exp(J_l d) Exp(xi)``."""
    xi = np.asarray(xi, float)
    J = np.zeros(xi.shape[:-1] + (6, 6))
    Jp = so3_jl_batch(xi[..., :3])
    J[..., :3, :3] = Jp
    J[..., 3:, 3:] = Jp
    J[..., 3:, :3] = _se3_Q(xi[..., :3], xi[..., 3:])
    return J


def se3_jr_batch(xi) -> np.ndarray:
    """(..., 6) -> (..., 6, 6): SE(3) right Jacobian ``J_r(xi) = J_l(-xi)`` (gtsam's Expmap H)."""
    return se3_jl_batch(-np.asarray(xi, float))


def se3_jr_inv_batch(xi) -> np.ndarray:
    """(..., 6) -> (..., 6, 6): inverse of the SE(3) right Jacobian (gtsam's Logmap H at Exp(xi))."""
    m = -np.asarray(xi, float)
    A = so3_jl_inv_batch(m[..., :3])
    J = np.zeros(m.shape[:-1] + (6, 6))
    J[..., :3, :3] = A
    J[..., 3:, 3:] = A
    J[..., 3:, :3] = -A @ _se3_Q(m[..., :3], m[..., 3:]) @ A
    return J


def adjoint_batch(T) -> np.ndarray:
    """(..., 4, 4) -> (..., 6, 6): ``adjoint`` for any batch shape."""
    T = np.asarray(T, float)
    R = T[..., :3, :3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., 3:, :3] = hat(T[..., :3, 3]) @ R
    return Ad
