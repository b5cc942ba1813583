"""The EKF's model as functions: ZYX Euler kinematics, the continuous process model and
its Jacobian, the measurement models, and the scalar-math helpers of the hot path.
"""
from __future__ import annotations

import math

import numpy as np

I3 = np.eye(3)


# State slices.
P_, Q_, V_, BG, BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def euler_R(q) -> np.ndarray:
    """R_world_body = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(q[0]), math.sin(q[0])
    cp, sp = math.cos(q[1]), math.sin(q[1])
    cy, sy = math.cos(q[2]), math.sin(q[2])
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def R_euler(R) -> np.ndarray:
    """Inverse of ``euler_R`` (pitch in [-pi/2, pi/2])."""
    return np.array([math.atan2(R[2, 1], R[2, 2]), -math.asin(max(-1.0, min(1.0, R[2, 0]))),
                     math.atan2(R[1, 0], R[0, 0])])


def euler_dR(q):
    """(dR/droll, dR/dpitch, dR/dyaw), each 3x3."""
    cr, sr = math.cos(q[0]), math.sin(q[0])
    cp, sp = math.cos(q[1]), math.sin(q[1])
    cy, sy = math.cos(q[2]), math.sin(q[2])
    d_roll = np.array([
        [0.0, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr],
        [0.0, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr],
        [0.0, cp * cr, -cp * sr],
    ])
    d_pitch = np.array([
        [-cy * sp, cy * cp * sr, cy * cp * cr],
        [-sy * sp, sy * cp * sr, sy * cp * cr],
        [-cp, -sp * sr, -sp * cr],
    ])
    d_yaw = np.array([
        [-sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr],
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [0.0, 0.0, 0.0],
    ])
    return d_roll, d_pitch, d_yaw


def euler_G(q) -> np.ndarray:
    """Body rate from Euler rates: omega_body = G(q) q_dot; also R(q + dq) = R(q) Exp(G(q) dq)."""
    cr, sr = math.cos(q[0]), math.sin(q[0])
    cp, sp = math.cos(q[1]), math.sin(q[1])
    return np.array([[1.0, 0.0, -sp], [0.0, cr, sr * cp], [0.0, -sr, cr * cp]])


def euler_G_inv(q) -> np.ndarray:
    cr, sr = math.cos(q[0]), math.sin(q[0])
    cp, tp = math.cos(q[1]), math.tan(q[1])
    return np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])


def euler_G_inv_dq(q, w) -> np.ndarray:
    """d(G(q)^-1 w)/dq (3x3, columns roll, pitch, yaw)."""
    cr, sr = math.cos(q[0]), math.sin(q[0])
    cp, tp = math.cos(q[1]), math.tan(q[1])
    a = sr * w[1] + cr * w[2]
    b = cr * w[1] - sr * w[2]
    return np.array([[b * tp, a / cp**2, 0.0], [-a, 0.0, 0.0], [b / cp, a * tp / cp, 0.0]])


def _trig(q0: float, q1: float, q2: float):
    return math.cos(q0), math.sin(q0), math.cos(q1), math.sin(q1), math.cos(q2), math.sin(q2)


def _R9(cr, sr, cp, sp, cy, sy):
    """R_world_body row-major as 9 floats."""
    return (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
            sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
            -sp, cp * sr, cp * cr)


def _Gi9(cr, sr, cp, sp):
    tp = sp / cp
    return (1.0, sr * tp, cr * tp, 0.0, cr, -sr, 0.0, sr / cp, cr / cp)


def _euler9(R):
    """ZYX angles of a row-major 9-tuple rotation."""
    return math.atan2(R[7], R[8]), -math.asin(max(-1.0, min(1.0, R[6]))), math.atan2(R[3], R[0])


def _wrap1(a: float) -> float:
    return math.pi - (math.pi - a) % (2 * math.pi)


def _flat_idx(blocks):
    """Flat indices into a 15-column matrix of the 3x3 blocks at (row0, col0), row-major."""
    return np.array([(r0 + i) * 15 + c0 + j for r0, c0 in blocks for i in range(3) for j in range(3)])


_F_IDX = np.concatenate([_flat_idx([(3, 3), (3, 9), (6, 3), (6, 12)]), [0 * 15 + 6, 1 * 15 + 7, 2 * 15 + 8]])


_HTW_IDX = _flat_idx([(3, 3), (3, 6)])       # twist H (6 x 15): rows 3-5 = velocity part


_HTW3_IDX = _flat_idx([(0, 3), (0, 6)])      # twist H (3 x 15), velocity only


_M_IDX = np.array([r * 6 + 3 + c for r in range(3) for c in range(3)] + [(3 + r) * 6 + c for r in range(3) for c in range(3)])


def wrap(a):
    """Angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)


def f_continuous(x, gyro, accel, gravity_world) -> np.ndarray:
    """x' of the continuous model for a held IMU sample (gyro, accel)."""
    q = x[Q_]
    out = np.zeros(15)
    out[P_] = x[V_]
    out[Q_] = euler_G_inv(q) @ (gyro - x[BG])
    out[V_] = euler_R(q) @ (accel - x[BA]) + gravity_world
    return out


def A_continuous(x, gyro, accel) -> np.ndarray:
    """Analytic Jacobian of ``f_continuous`` w.r.t. x."""
    q = x[Q_]
    w = gyro - x[BG]
    f = accel - x[BA]
    A = np.zeros((15, 15))
    A[P_, V_] = I3
    A[Q_, Q_] = euler_G_inv_dq(q, w)
    A[Q_, BG] = -euler_G_inv(q)
    dR = euler_dR(q)
    A[V_, Q_] = np.column_stack([dR[0] @ f, dR[1] @ f, dR[2] @ f])
    A[V_, BA] = -euler_R(q)
    return A


def h_twist(x) -> np.ndarray:
    """Body velocity R(q)^T v."""
    return euler_R(x[Q_]).T @ x[V_]


def H_twist(x) -> np.ndarray:
    """Analytic Jacobian of ``h_twist`` (3x15)."""
    q, v = x[Q_], x[V_]
    H = np.zeros((3, 15))
    dR = euler_dR(q)
    H[:, Q_] = np.column_stack([dR[0].T @ v, dR[1].T @ v, dR[2].T @ v])
    H[:, V_] = euler_R(q).T
    return H


def pose_meas_cov(R, q, cov_right) -> np.ndarray:
    """TagPose covariance [dphi_body, dp_body] -> covariance of z = [p_world, q_euler]."""
    M = np.zeros((6, 6))
    M[:3, 3:] = R            # dp_world = R dp_body
    M[3:, :3] = euler_G_inv(q)  # dq = G^-1 dphi
    return M @ cov_right @ M.T


def state_cov9(x, P) -> np.ndarray:
    """EKF covariance -> the project's 9x9 [rot right/body, pos body, vel world]:
    dphi_body = G(q) dq, dp_body = R^T dp_world (the translation of a Pose3 right perturbation)."""
    q = x[Q_]
    M = np.zeros((9, 9))
    M[0:3, 3:6] = euler_G(q)
    M[3:6, 0:3] = euler_R(q).T
    M[6:9, 6:9] = I3
    Psub = P[:9, :9]
    return M.dot(Psub).dot(M.T)


def process_noise_basis(sig, has_imu: bool):
    """The process noise of a hold of dt as a basis scattered into P: ``P.flat[idx] += basis @
    (dt, dt², dt³, four attitude terms, the floor weight)``, one small product per hold.

    sig = (white gyro, white accel, gyro walk, accel walk) densities. Q1 dt + Q2 dt² + Q3 dt³:
    v gets sa² dt, p sa² dt³/4, p-v sa² dt²/2, the biases sb² dt; with IMU the held sample's
    dt³/4, without, the continuous white-acceleration model's dt³/3 (as the smoother:
    graph.estimators.smoother.models.integrate_zero); the attitude block sg² dt G^-1 G^-T (its
    four pitch-dependent entries) and the position floor of POSITION_FLOOR_SIGMA."""
    from graph.estimators.settings import POSITION_FLOOR_SIGMA
    sg, sa, sbg, sba = sig
    Q1 = np.zeros((15, 15))
    Q1[V_, V_] = sa**2 * I3
    Q1[BG, BG] = sbg**2 * I3
    Q1[BA, BA] = sba**2 * I3
    Q2 = np.zeros((15, 15))
    Q2[P_, V_] = Q2[V_, P_] = 0.5 * sa**2 * I3
    Q3 = np.zeros((15, 15))
    Q3[P_, P_] = (0.25 if has_imu else 1.0 / 3.0) * sa**2 * I3
    att = np.zeros((4, 15, 15))
    att[0, 3, 3] = 1.0
    att[1, 3, 5] = att[1, 5, 3] = 1.0
    att[2, 4, 4] = 1.0
    att[3, 5, 5] = 1.0
    floor = np.zeros((15, 15))
    floor[P_, P_] = POSITION_FLOOR_SIGMA**2 * I3
    basis = np.stack([Q1, Q2, Q3, *att, floor]).reshape(8, 225)
    idx = np.flatnonzero(np.any(basis != 0, axis=0))
    return idx, basis[:, idx].T.copy()          # (nnz,), (nnz, 8)
