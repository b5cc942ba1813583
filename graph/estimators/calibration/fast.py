"""Single-frame forms of the SE(3) maths the online estimators run every frame (numpy and Python
floats): at 4x4 and 6x6 the batched helpers of ``frontends.core.geometry`` spend their time in
numpy's per-call overhead, not the arithmetic (tests hold these to them)."""
from __future__ import annotations

import math

import numpy as np

from frontends.core.geometry import rodrigues9

__all__ = ["exp6", "log6", "log6_9", "adj6", "ad6", "inv4", "jr6_small", "shift_state1"]


def exp6(xi) -> np.ndarray:
    """gtsam's Pose3.Expmap of one 6-vector [rotation, translation] -> 4x4."""
    a, b, c, x, y, z = (float(v) for v in xi)
    E, J = rodrigues9(a, b, c, True)
    T = np.empty((4, 4))
    T[0, :3], T[1, :3], T[2, :3] = E[0:3], E[3:6], E[6:9]
    T[0, 3] = J[0] * x + J[1] * y + J[2] * z
    T[1, 3] = J[3] * x + J[4] * y + J[5] * z
    T[2, 3] = J[6] * x + J[7] * y + J[8] * z
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def log6(T) -> np.ndarray:
    """gtsam's Pose3.Logmap of one 4x4 (rotation angle below pi - 1e-3)."""
    R = T[:3, :3].tolist()
    return np.array(log6_9((*R[0], *R[1], *R[2]), (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]))))


def log6_9(R, p) -> tuple:
    """``log6`` of the pose (R: 9 floats row-major, p: 3 floats) as 6 floats."""
    wx, wy, wz = 0.5 * (R[7] - R[5]), 0.5 * (R[2] - R[6]), 0.5 * (R[3] - R[1])
    s = math.sqrt(wx * wx + wy * wy + wz * wz)
    c = 0.5 * (R[0] + R[4] + R[8] - 1.0)
    th = math.atan2(s, c)
    k = 1.0 + th * th / 6.0 + 7.0 * th**4 / 360.0 if th < 0.03 else th / s
    a, b, cc = wx * k, wy * k, wz * k
    # J_l^-1 = I - K/2 + beta K², K = hat(phi), K² = phi phi^T - th² I
    t2 = a * a + b * b + cc * cc
    beta = 1.0 / 12.0 + t2 / 720.0 if th < 0.03 else 1.0 / t2 - (1.0 + math.cos(th)) / (2.0 * th * math.sin(th))
    x, y, z = p
    pd = a * x + b * y + cc * z
    kx, ky, kz = b * z - cc * y, cc * x - a * z, a * y - b * x          # phi x p
    return (a, b, cc, x - 0.5 * kx + beta * (a * pd - t2 * x), y - 0.5 * ky + beta * (b * pd - t2 * y),
            z - 0.5 * kz + beta * (cc * pd - t2 * z))


def inv4(T) -> np.ndarray:
    out = np.empty((4, 4))
    Rt = T[:3, :3].T
    out[:3, :3] = Rt
    out[:3, 3] = -(Rt @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def _hat(x, y, z) -> np.ndarray:
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def adj6(T) -> np.ndarray:
    """Ad(T) in [rotation, translation] order."""
    R = T[:3, :3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = _hat(T[0, 3], T[1, 3], T[2, 3]) @ R
    return A


def ad6(xi) -> np.ndarray:
    """ad(xi) = [[w^, 0], [v^, w^]]: ``Ad(Exp(xi)) = exp(ad(xi))``, ``ad(a) b = -ad(b) a``."""
    W = _hat(xi[0], xi[1], xi[2])
    A = np.zeros((6, 6))
    A[:3, :3] = W
    A[3:, 3:] = W
    A[3:, :3] = _hat(xi[3], xi[4], xi[5])
    return A


def jr6_small(xi) -> np.ndarray:
    """The SE(3) right Jacobian to second order, ``I - ad/2 + ad²/6`` (error |xi|³/24: 2e-6 at
    2 degrees), for the Jacobians of a small calibration error."""
    A = ad6(xi)
    return np.eye(6) - 0.5 * A + (A @ A) / 6.0


def shift_state1(T, v, omega, a_world, delta: float, cov=None, var_d=None, cross=None):
    """``models.shift_state`` for one state (the EKF's every frame; a test holds it to the batched
    form): T' = T Exp(delta [omega; R^T v]), v' = v + delta a_world, and the covariance."""
    R = T[:3, :3]
    xi = np.empty(6)
    xi[:3] = omega
    xi[3:] = R.T @ v
    E = exp6(delta * xi)
    T2 = T @ E
    v2 = v + delta * np.asarray(a_world, float)
    if cov is None:
        return T2, v2, None
    K = delta * jr6_small(delta * xi)
    J = np.zeros((9, 10))
    G = np.zeros((6, 6))
    G[3:, :3] = _hat(*xi[3:])
    J[:6, :6] = adj6(inv4(E)) + K @ G
    J[:6, 6:9] = K[:, 3:] @ R.T
    J[:6, 9] = xi
    J[6:, 6:9] = np.eye(3)
    J[6:, 9] = a_world
    C = np.zeros((10, 10))
    C[:9, :9] = cov
    if var_d is not None:
        C[9, 9] = var_d
    if cross is not None:
        C[:9, 9] = cross
        C[9, :9] = cross
    out = J @ C @ J.T
    return T2, v2, 0.5 * (out + out.T)
