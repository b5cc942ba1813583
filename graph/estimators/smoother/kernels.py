"""Small linear algebra of the lagged chain (``smoother.lagged``) in numpy and LAPACK: the
per-frame conditioning step and the compositions of its backward maps. The default; the
compiled twin with the same functions and results (to rounding) is ``kernels_numba`` (the
``[fast]`` extra), chosen with the frontends' kernels (``frontends.core.backend``).

States are 15-dim tangents ``s = [rotation 3, position 3 (Pose3, right perturbation),
velocity 3 (world), bias 6 (gtsam's order: accel, gyro)]`` at their linearisation points. A map
``f = (G, Q, c)`` is the backward (Rauch-Tung-Striebel) step from a state's successor to the
state: mean ``mu -> G mu + c``, covariance ``Sigma -> G Sigma G^T + Q``. Every function writes
into the caller's arrays where the compiled one does, and every covariance it returns is exactly
symmetric. ``tests/unit/test_kernels.py`` checks both against plain numpy and against each other.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotri

__all__ = ["information", "spd_inverse", "condition", "push", "compose", "apply", "oldest", "suffix_scan",
           "backward", "retract", "warm_up"]

D = 15      # state tangent dimension (X 6, V 3, B 6)
_DIAG3 = (np.arange(3), np.arange(3))


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


_IU = np.triu_indices(D, 1)


def spd_inverse(M, out) -> bool:
    """out = M^-1 of a symmetric positive definite M (its upper triangle) through its Cholesky
    factor (LAPACK's potrf and potri: 9 us at 15x15, against 24 for numpy's cholesky + inv),
    exactly symmetric; False when M is not positive definite (out then undefined)."""
    if not np.isfinite(M).all():
        return False
    U, info = dpotrf(M, lower=0, clean=0)
    if info != 0:
        return False
    inv, info = dpotri(U, lower=0)
    if info != 0:
        return False
    iu = _IU if inv.shape[0] == D else np.triu_indices(inv.shape[0], 1)
    inv.T[iu] = inv[iu]                 # the upper triangle mirrored into the lower
    out[:, :] = inv
    return True


def information(A, b):
    """(A^T A, A^T b) of a whitened linear system ``A x ~ b`` (m, n): the information matrix
    (exactly symmetric) and vector."""
    return _sym(A.T @ A), A.T @ b


def condition(A, b, F, h, G, Q, c, F_next, h_next, S_next) -> bool:
    """One frame of the chain (see ``kernels_numba.condition`` for the algebra): the backward map
    (G, Q, c) of s_{j-1} and the forward information (F_next, h_next) and covariance S_next of
    s_j. False when J or F_next is not positive definite."""
    P, r = information(A, b)
    if not spd_inverse(F + P[:D, :D], Q):
        return False
    Pab = P[:D, D:]
    G[:, :] = -(Q @ Pab)
    c[:] = Q @ (h + r[:D])
    h_next[:] = r[D:] - Pab.T @ c
    F_next[:, :] = P[D:, D:] + _sym(Pab.T @ G)
    return spd_inverse(F_next, S_next)


def compose(G1, Q1, c1, G2, Q2, c2, G_out, Q_out, c_out) -> None:
    """(f1 o f2) -- f2 the map of the later state: ``G = G1 G2``, ``Q = Q1 + G1 Q2 G1^T``,
    ``c = G1 c2 + c1``. The outputs may alias f1 (not f2)."""
    G, cc = G1 @ G2, G1 @ c2 + c1
    Qn = G1 @ Q2 @ G1.T + Q1
    G_out[:, :], c_out[:] = G, cc
    Q_out[:, :] = Qn
    Q_out += Qn.T
    Q_out *= 0.5


def push(A, b, F, h, S, G, Q, c, aG, aQ, ac, keep) -> bool:
    """``condition`` in place: (F, h, S) become the newest state's, (G, Q, c) the map of the state
    before it; with keep, that map is composed onto the back aggregate (aG, aQ, ac) in place.
    False (nothing changed) when ``condition`` fails."""
    Fn, Sn, hn = np.empty((D, D)), np.empty((D, D)), np.empty(D)
    if not condition(A, b, F, h, G, Q, c, Fn, hn, Sn):
        return False
    F[:, :], S[:, :], h[:] = Fn, Sn, hn
    if keep:
        compose(aG, aQ, ac, G, Q, c, aG, aQ, ac)
    return True


def apply(G, Q, c, S, mu, rows):
    """The map applied to (mu, S): ``(G mu + c, (G S G^T + Q)[:rows, :rows])``, the covariance
    exactly symmetric."""
    g = G[:rows]
    C = g @ S @ g.T + Q[:rows, :rows]
    return G @ mu + c, _sym(C)


def oldest(fG, fQ, fc, aG, aQ, ac, S, h, has_back, rows):
    """The oldest state's mean (15) and covariance [:rows, :rows]: its front suffix map applied
    to the back aggregate applied to the newest state's (S h, S) (without a back: to those)."""
    mu = S @ h
    if has_back:
        mu, S = apply(aG, aQ, ac, S, mu, D)
    return apply(fG, fQ, fc, S, mu, rows)


def suffix_scan(G, Q, c, n, G_out, Q_out, c_out) -> None:
    """Suffix compositions of the maps [:n] (oldest first): ``out[i] = f_i o ... o f_{n-1}``,
    computed from the newest back."""
    G_out[n - 1], Q_out[n - 1], c_out[n - 1] = G[n - 1], Q[n - 1], c[n - 1]
    for i in range(n - 2, -1, -1):
        compose(G[i], Q[i], c[i], G_out[i + 1], Q_out[i + 1], c_out[i + 1], G_out[i], Q_out[i], c_out[i])


def backward(G, Q, c, n, S_last, h_last, mu_out, S_out) -> None:
    """Means and covariances of a chain of n + 1 states from its newest one's information
    vector and covariance and the maps of the n older ones (oldest first): ``out[i] =
    f_i(out[i + 1])``, ``out[n] = (S_last h_last, S_last)``."""
    mu_out[n], S_out[n] = S_last @ h_last, S_last
    for i in range(n - 1, -1, -1):
        mu_out[i], S_out[i] = apply(G[i], Q[i], c[i], S_out[i + 1], mu_out[i + 1], D)


def retract(T, v, b, mu):
    """A state at its linearisation point (T_world_body 4x4, v_world, bias [gyro, accel]) moved
    by the tangent mu (15): gtsam's retractions -- ``T Exp(mu[:6])`` (Pose3's chart is its
    exponential map, [rotation, translation]), velocity and bias added (the bias tangent in
    gtsam's order [accel, gyro]). Returns (T', v', b')."""
    w = mu[:3]
    th2 = float(w @ w)
    if th2 < 1e-16:       # series of sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3
        a, bb, cc = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        s, co = math.sin(th), math.cos(th)
        a, bb, cc = s / th, (1.0 - co) / th2, (th - s) / (th2 * th)
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    W2 = W @ W
    R = a * W + bb * W2               # Rodrigues, less the identity
    J = bb * W + cc * W2              # the SO(3) left Jacobian less the identity: Exp's translation is J rho
    R[_DIAG3] += 1.0
    J[_DIAG3] += 1.0
    out = np.eye(4)
    out[:3, :3] = T[:3, :3] @ R
    out[:3, 3] = T[:3, 3] + T[:3, :3] @ (J @ mu[3:6])
    return out, v + mu[6:9], np.concatenate((b[:3] + mu[12:15], b[3:] + mu[9:12]))


def warm_up() -> None:
    """Nothing to compile (the compiled twin's ``warm_up`` compiles or loads its kernels)."""
