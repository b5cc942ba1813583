"""The measurement models with the calibration, and their Jacobians (numpy, batched over frames).

The frontends turn a camera pose into a body pose with the *given* mount ``T0 = T_body_cam``
(``flight.calib``) and move camera twists into the body frame with ``Ad(T0)``. When the camera
really sits at ``M = T0 Exp(m)`` (right perturbation, camera frame), the frontend's body pose is

    z = X_true M T0^-1 = X_true S,        S = M T0^-1 = Exp(Ad(T0) m)

and its body twist ``Ad(S^-1) xi_true`` (exactly, for the relative motion between two frames).

Time offsets: the frames' IMU samples were cut with an offset ``a`` already applied
(``frontends.imu.ImuStream`` moves the stamps by ``time_offset_imu_s``; the start-up estimate
adds to it), so the state X_k, the end of the preintegrated interval, is the body at true time
``t_k - delta`` with the residual ``delta = d - a``; the image of stamp t_k is delta later. With
the body twist held over that shift, ``xi_k = [omega_k; R_k^T v_k]``:

    tag pose:   z_k = X_k Exp(delta xi_k) S
    flow twist: Exp(xi_m dt) = (X_{k-1} E_{k-1} S)^-1 (X_k E_k S),    E_j = Exp(delta xi_j)

exact for a constant twist over the shift, first order in delta otherwise (delta is the small
residual after the start-up). The calibration vector of the estimators is ``c = [m (6); delta]``
(``CalibLayout``: either part may be absent).

Conventions: Pose3 tangent [rotation, translation], right perturbation, ``Exp`` = gtsam's
Pose3.Expmap, errors ``Log(z^-1 h)``; derivations in the docstrings, every Jacobian checked
against central differences on the manifold (tests/unit/test_calibration_models.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.core.geometry import (
    adjoint_batch,
    hat,
    inv_T,
    se3_exp_batch,
    se3_jr_batch,
    se3_jr_inv_batch,
    se3_log_batch,
)

__all__ = ["CalibLayout", "mount_S", "tag_model", "twist_model", "shift_state", "mount_cov_body", "mount_of"]


@dataclass(frozen=True)
class CalibLayout:
    """The calibration vector ``c``: ``[m (6, with mount); delta (1, with offset)]``."""

    mount: bool
    offset: bool

    @property
    def dim(self) -> int:
        return 6 * self.mount + self.offset

    @property
    def i_d(self) -> int | None:
        return 6 * self.mount if self.offset else None

    def vector(self, m=None, delta: float = 0.0) -> np.ndarray:
        c = np.zeros(self.dim)
        if self.mount and m is not None:
            c[:6] = m
        if self.offset:
            c[self.i_d] = delta
        return c

    def split(self, c) -> tuple[np.ndarray, float]:
        """(m (6,), zeros without mount; delta, 0 without offset)."""
        c = np.asarray(c, float)
        m = c[:6] if self.mount else np.zeros(6)
        return m, (float(c[self.i_d]) if self.offset else 0.0)

    def columns(self, H_m, H_d) -> np.ndarray:
        """The Jacobian wrt c from those wrt m (..., r, 6) and delta (..., r)."""
        H = H_m if H_m is not None else H_d
        rows = H.shape[:-1] if H is H_m else H.shape
        out = np.zeros(rows + (self.dim,))
        if self.mount:
            out[..., :6] = H_m
        if self.offset:
            out[..., self.i_d] = H_d
        return out


def mount_of(T0, m) -> np.ndarray:
    """The mount ``M = T0 Exp(m)`` (4x4)."""
    return np.asarray(T0, float) @ se3_exp_batch(np.asarray(m, float))


def mount_S(T0, m) -> tuple[np.ndarray, np.ndarray]:
    """``S = T0 Exp(m) T0^-1`` and its Jacobian: ``S(m + dm) = S Exp(J dm)``, ``J = Ad(T0) J_r(m)``."""
    T0 = np.asarray(T0, float)
    S = T0 @ se3_exp_batch(m) @ inv_T(T0)
    return S, adjoint_batch(T0) @ se3_jr_batch(m)


def _G(nu) -> np.ndarray:
    """d xi / dX of the body twist ``xi = [omega; R^T v]`` under ``X Exp([phi; rho])``:
    ``R^T v`` changes by ``[nu]x phi``."""
    G = np.zeros(nu.shape[:-1] + (6, 6))
    G[..., 3:, :3] = hat(nu)
    return G


def _mv(A, x):
    return np.einsum("...ij,...j->...i", A, x)


def tag_model(T_wb, xi, z_inv, T0, m, delta: float):
    """Tag pose with the calibration: ``e = Log(z^-1 X Exp(delta xi) S)`` over N frames.

    T_wb (N, 4, 4) the states X, xi (N, 6) their body twists [omega; R^T v], z_inv (N, 4, 4)
    the measured poses inverted; T0 the given mount, m (6,), delta (s). Returns ``(e (N, 6),
    H_X, H_xi, H_m (N, 6, 6), H_d (N, 6))``:

    - ``H_X = A [Ad((E S)^-1) + delta Ad(S^-1) J_r(delta xi) G]`` (A = J_r^-1(e); G: the twist's
      dependence on the attitude, ``_G``) -- the xi held at the state's own rotation;
    - ``H_xi = delta A Ad(S^-1) J_r(delta xi)`` (velocity columns ``H_xi[..., 3:] R^T``, the gyro
      bias's ``-H_xi[..., :3]``);
    - ``H_m = A Ad(T0) J_r(m)`` (``S Exp(sigma)``, sigma = Ad(T0) J_r(m) dm: Y Exp(sigma));
    - ``H_d = A Ad(S^-1) xi`` (``Exp((delta + dd) xi) = E Exp(xi dd)``).
    """
    S, Jm = mount_S(T0, m)
    Si = inv_T(S)
    dxi = delta * xi
    E = se3_exp_batch(dxi)
    ES = E @ S
    e = se3_log_batch(z_inv @ T_wb @ ES)
    A = se3_jr_inv_batch(e)
    AdSi = adjoint_batch(Si)
    K = A @ AdSi @ se3_jr_batch(dxi)
    H_xi = delta * K
    H_X = A @ adjoint_batch(inv_T(ES)) + H_xi @ _G(xi[..., 3:])
    H_m = A @ Jm
    H_d = _mv(A @ AdSi, xi)
    return e, H_X, H_xi, H_m, H_d


def twist_model(T_wb0, T_wb1, xi0, xi1, meas_inv, T0, m, delta: float):
    """Flow twist between the images of frames k-1, k with the calibration:
    ``e = Log(meas^-1 W)``, ``W = S^-1 E0^-1 X0^-1 X1 E1 S``, ``E_j = Exp(delta xi_j)``,
    meas = Exp(xi_m dt) (the frontend's twist, through T0). Returns ``(e, H_X0, H_X1, H_xi0,
    H_xi1, H_m, H_d)`` (A = J_r^-1(e)):

    - ``H_X1 = A Ad((E1 S)^-1) + H_xi1 G1``, ``H_xi1 = delta A Ad(S^-1) J_r(delta xi1)``;
    - ``H_X0 = -A Ad(W^-1) Ad(S^-1 E0^-1) + H_xi0 G0``, ``H_xi0 = -delta A Ad(W^-1) Ad(S^-1) J_r(delta xi0)``;
    - ``H_m = A (I - Ad(W^-1)) Ad(T0) J_r(m)`` (S Exp(sigma) on both sides of W);
    - ``H_d = A [Ad(S^-1) xi1 - Ad(W^-1) Ad(S^-1) xi0]``.
    """
    S, Jm = mount_S(T0, m)
    Si = inv_T(S)
    E0, E1 = se3_exp_batch(delta * xi0), se3_exp_batch(delta * xi1)
    W = Si @ inv_T(E0) @ inv_T(T_wb0) @ T_wb1 @ E1 @ S
    e = se3_log_batch(meas_inv @ W)
    A = se3_jr_inv_batch(e)
    AdSi = adjoint_batch(Si)
    AWi = A @ adjoint_batch(inv_T(W))
    H_xi1 = delta * (A @ AdSi @ se3_jr_batch(delta * xi1))
    H_xi0 = -delta * (AWi @ AdSi @ se3_jr_batch(delta * xi0))
    H_X1 = A @ adjoint_batch(inv_T(E1 @ S)) + H_xi1 @ _G(xi1[..., 3:])
    H_X0 = -AWi @ adjoint_batch(Si @ inv_T(E0)) + H_xi0 @ _G(xi0[..., 3:])
    H_m = (A - AWi) @ Jm
    H_d = _mv(A @ AdSi, xi1) - _mv(AWi @ AdSi, xi0)
    return e, H_X0, H_X1, H_xi0, H_xi1, H_m, H_d


def shift_state(T, v, omega, a_world, delta: float, cov=None, var_d=None, cross=None):
    """States on the IMU's clock (true time t - delta) moved to the frame stamps t:
    ``T' = T Exp(delta [omega; R^T v])``, ``v' = v + delta a_world``; one state or a batch
    (leading axis). cov: 9x9 [rot, pos, vel] (the project's State convention) of (T, v); var_d
    the variance of delta; cross (9,) the covariance of (T, v) with delta. Returns (T', v',
    cov' or None)."""
    T = np.asarray(T, float)
    v = np.asarray(v, float)
    R = T[..., :3, :3]
    xi = np.concatenate((np.broadcast_to(omega, v.shape), np.einsum("...ji,...j->...i", R, v)), axis=-1)
    E = se3_exp_batch(delta * xi)
    T2 = T @ E
    v2 = v + delta * np.asarray(a_world, float)
    if cov is None:
        return T2, v2, None
    J = np.zeros(v.shape[:-1] + (9, 10))
    K = delta * se3_jr_batch(delta * xi)           # d Log / d xi of the shift, xi = [omega; R^T v]
    J[..., :6, :6] = adjoint_batch(inv_T(E)) + K @ _G(xi[..., 3:])
    J[..., :6, 6:9] = K[..., :, 3:] @ np.swapaxes(R, -1, -2)
    J[..., :6, 9] = xi
    J[..., 6:, 6:9] = np.eye(3)
    J[..., 6:, 9] = a_world
    C = np.zeros(v.shape[:-1] + (10, 10))
    C[..., :9, :9] = cov
    if var_d is not None:
        C[..., 9, 9] = var_d
    if cross is not None:
        C[..., :9, 9] = cross
        C[..., 9, :9] = cross
    out = J @ C @ np.swapaxes(J, -1, -2)
    return T2, v2, 0.5 * (out + np.swapaxes(out, -1, -2))


def mount_cov_body(T_body_cam, cov_m) -> np.ndarray:
    """The covariance of m (right perturbation of the mount, camera frame) as errors of
    T_body_cam expressed in the body frame: ``dtheta_body = R_bc phi``, ``dp_body = R_bc rho``
    (to first order: ``M Exp(dm) = Exp(Ad(M) dm) M`` and the translation part of a left
    perturbation of a pose is the change of its position once its rotation part is removed)."""
    R = np.asarray(T_body_cam, float)[:3, :3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    C = A @ np.asarray(cov_m, float) @ A.T
    return 0.5 * (C + C.T)
