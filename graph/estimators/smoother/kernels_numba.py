"""Compiled (numba) small linear algebra of the lagged chain (``smoother.lagged``), the optional
fast twin of ``smoother.kernels`` (numpy, the default): the per-frame
conditioning step and the compositions of its backward maps.

States are 15-dim tangents ``s = [rotation 3, position 3 (Pose3, right perturbation),
velocity 3 (world), bias 6 (gtsam's order: accel, gyro)]`` at their linearisation points. A map
``f = (G, Q, c)`` is the backward (Rauch-Tung-Striebel) step from a state's successor to the
state: mean ``mu -> G mu + c``, covariance ``Sigma -> G Sigma G^T + Q``. numpy's per-call
overhead on 15x15 matrices (3-30 us a call on this machine, against ~1.5 us for a whole product
here) is what these replace; the loops write into the caller's arrays. ``tests/unit/test_kernels.py``
checks each against plain numpy.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from frontends.core.kernels_numba import _cholesky

__all__ = ["information", "spd_inverse", "condition", "push", "compose", "apply", "oldest", "suffix_scan",
           "backward", "retract", "warm_up"]

D = 15      # state tangent dimension (X 6, V 3, B 6)
_WARM = False


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _mm(a, b, out):
    """out = a @ b (out must not alias a or b)."""
    n, m = a.shape[0], b.shape[1]
    for i in range(n):
        oi = out[i]
        oi[:] = 0.0
        for k in range(a.shape[1]):
            aik = a[i, k]
            if aik == 0.0:
                continue
            bk = b[k]
            for j in range(m):
                oi[j] += aik * bk[j]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _mv(a, x, y, out):
    """out = a @ x + y (out must not alias x)."""
    for i in range(a.shape[0]):
        ai = a[i]
        s = y[i]
        for k in range(a.shape[1]):
            s += ai[k] * x[k]
        out[i] = s


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _sandwich(g, s, q, rows, tmp, out):
    """out[:rows, :rows] = (g s g^T + q)[:rows, :rows], exactly symmetric; tmp (rows, n)
    scratch; out must not alias g or s (it may alias q)."""
    n = s.shape[0]
    for i in range(rows):
        ti = tmp[i]
        ti[:] = 0.0
        for k in range(n):
            gik = g[i, k]
            if gik == 0.0:
                continue
            sk = s[k]
            for j in range(n):
                ti[j] += gik * sk[j]
    for i in range(rows):
        ti = tmp[i]
        for j in range(i, rows):
            gj = g[j]
            acc = 0.0
            for k in range(n):
                acc += ti[k] * gj[k]
            v = acc + 0.5 * (q[i, j] + q[j, i])
            out[i, j] = v
            out[j, i] = v


@nb.njit(cache=True, nogil=True, error_model="numpy")
def spd_inverse(M, out):
    """out = M^-1 of a symmetric positive definite M (its lower triangle) through its Cholesky
    factor, exactly symmetric; False when M is not positive definite (out then undefined)."""
    n = M.shape[0]
    L = np.empty((n, n))
    if not _cholesky(M, L):
        return False
    Li = np.zeros((n, n))
    for j in range(n):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * Li[k, j]
            Li[i, j] = s / L[i, i]
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for k in range(j, n):
                s += Li[k, i] * Li[k, j]
            out[i, j] = s
            out[j, i] = s
    return True


@nb.njit(cache=True, nogil=True, error_model="numpy")
def information(A, b):
    """(A^T A, A^T b) of a whitened linear system ``A x ~ b`` (m, n): the information matrix
    (exactly symmetric) and vector. Rows are summed as rank-one updates skipping zero entries
    (a frame's tag pose and twist rows touch 6 or 12 of its 30 columns)."""
    n = A.shape[1]
    P = np.zeros((n, n))
    r = np.zeros(n)
    for k in range(A.shape[0]):
        row = A[k]
        bk = b[k]
        for i in range(n):
            a = row[i]
            if a == 0.0:
                continue
            r[i] += a * bk
            Pi = P[i]
            for j in range(n):       # the full row: a loop the compiler vectorises
                Pi[j] += a * row[j]
    for i in range(n):
        for j in range(i):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    return P, r


@nb.njit(cache=True, nogil=True, error_model="numpy")
def condition(A, b, F, h, G, Q, c, F_next, h_next, S_next):
    """One frame of the chain. ``A x ~ b`` (m, 30): frame j's factors, whitened, linearised,
    over (s_{j-1}, s_j); (F, h): the information matrix and vector on s_{j-1} of every factor of
    the frames before j. Writes the backward map of s_{j-1}: ``p(s_{j-1} | s_j)`` has covariance
    ``Q = J^-1`` and mean ``G s_j + c`` with ``J = F + P_aa``, ``G = -J^-1 P_ab``,
    ``c = J^-1 (h + r_a)`` ((P, r) = ``information(A, b)``); the forward information on s_j,
    ``F_next = P_bb + P_ab^T G`` (the Schur complement), ``h_next = r_b - P_ab^T c``, and
    ``S_next = F_next^-1``, the marginal covariance of s_j given the frames <= j. False when J or
    F_next is not positive definite. The outputs must not alias the inputs."""
    P, r = information(A, b)
    J = np.empty((D, D))
    for i in range(D):
        for k in range(D):
            J[i, k] = F[i, k] + P[i, k]
    if not spd_inverse(J, Q):
        return False
    Pab = np.ascontiguousarray(P[:D, D:])
    _mm(Q, Pab, G)
    ha = np.empty(D)
    for i in range(D):
        ha[i] = h[i] + r[i]
        for k in range(D):
            G[i, k] = -G[i, k]
    _mv(Q, ha, np.zeros(D), c)
    # F_next = P_bb + Pab^T G, symmetric in exact arithmetic (= P_bb - Pab^T J^-1 Pab)
    for i in range(D):
        s = r[D + i]
        for k in range(D):
            s -= Pab[k, i] * c[k]
        h_next[i] = s
        for k in range(i, D):
            acc = 0.0
            g_ki = 0.0
            for q in range(D):
                acc += Pab[q, i] * G[q, k]
                g_ki += Pab[q, k] * G[q, i]
            v = P[D + i, D + k] + 0.5 * (acc + g_ki)
            F_next[i, k] = v
            F_next[k, i] = v
    return spd_inverse(F_next, S_next)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def compose(G1, Q1, c1, G2, Q2, c2, G_out, Q_out, c_out):
    """(f1 o f2) -- f2 the map of the later state: ``G = G1 G2``, ``Q = Q1 + G1 Q2 G1^T``,
    ``c = G1 c2 + c1``. The outputs may alias f1 (not f2)."""
    G = np.empty((D, D))
    _mm(G1, G2, G)
    cc = np.empty(D)
    _mv(G1, c2, c1, cc)
    _sandwich(G1, Q2, Q1, D, np.empty((D, D)), Q_out)
    G_out[:, :] = G
    c_out[:] = cc


@nb.njit(cache=True, nogil=True, error_model="numpy")
def push(A, b, F, h, S, G, Q, c, aG, aQ, ac, keep):
    """``condition`` in place: (F, h, S) become the newest state's, (G, Q, c) the map of the state
    before it; with keep, that map is composed onto the back aggregate (aG, aQ, ac) in place.
    False (nothing changed) when ``condition`` fails."""
    Fn, Sn, hn = np.empty((D, D)), np.empty((D, D)), np.empty(D)
    if not condition(A, b, F, h, G, Q, c, Fn, hn, Sn):
        return False
    F[:, :] = Fn
    S[:, :] = Sn
    h[:] = hn
    if keep:
        compose(aG, aQ, ac, G, Q, c, aG, aQ, ac)
    return True


@nb.njit(cache=True, nogil=True, error_model="numpy")
def apply(G, Q, c, S, mu, rows):
    """The map applied to (mu, S): ``(G mu + c, (G S G^T + Q)[:rows, :rows])``, the covariance
    exactly symmetric."""
    out = np.empty((rows, rows))
    _sandwich(G, S, Q, rows, np.empty((rows, S.shape[0])), out)
    m = np.empty(D)
    _mv(G, mu, c, m)
    return m, out


@nb.njit(cache=True, nogil=True, error_model="numpy")
def oldest(fG, fQ, fc, aG, aQ, ac, S, h, has_back, rows):
    """The oldest state's mean (15) and covariance [:rows, :rows]: its front suffix map applied
    to the back aggregate applied to the newest state's (S h, S) (without a back: to those)."""
    mu = np.empty(D)
    _mv(S, h, np.zeros(D), mu)
    if has_back:
        mu, T = apply(aG, aQ, ac, S, mu, D)
        return apply(fG, fQ, fc, T, mu, rows)
    return apply(fG, fQ, fc, S, mu, rows)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def suffix_scan(G, Q, c, n, G_out, Q_out, c_out):
    """Suffix compositions of the maps [:n] (oldest first): ``out[i] = f_i o ... o f_{n-1}``,
    computed from the newest back."""
    G_out[n - 1] = G[n - 1]
    Q_out[n - 1] = Q[n - 1]
    c_out[n - 1] = c[n - 1]
    for i in range(n - 2, -1, -1):
        compose(G[i], Q[i], c[i], G_out[i + 1], Q_out[i + 1], c_out[i + 1], G_out[i], Q_out[i], c_out[i])


@nb.njit(cache=True, nogil=True, error_model="numpy")
def backward(G, Q, c, n, S_last, h_last, mu_out, S_out):
    """Means and covariances of a chain of n + 1 states from its newest one's information
    vector and covariance and the maps of the n older ones (oldest first): ``out[i] =
    f_i(out[i + 1])``, ``out[n] = (S_last h_last, S_last)``; mu_out (n + 1, 15), S_out
    (n + 1, 15, 15)."""
    _mv(S_last, h_last, np.zeros(D), mu_out[n])
    S_out[n] = S_last
    for i in range(n - 1, -1, -1):
        m, C = apply(G[i], Q[i], c[i], S_out[i + 1], mu_out[i + 1], D)
        mu_out[i] = m
        S_out[i] = C


@nb.njit(cache=True, nogil=True, error_model="numpy")
def retract(T, v, b, mu):
    """A state at its linearisation point (T_world_body 4x4, v_world, bias [gyro, accel]) moved
    by the tangent mu (15): gtsam's retractions -- ``T Exp(mu[:6])`` (Pose3's chart is its
    exponential map, [rotation, translation]), velocity and bias added (the bias tangent in
    gtsam's order [accel, gyro]). Returns (T', v', b')."""
    w0, w1, w2 = mu[0], mu[1], mu[2]
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-16:       # series of sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3
        a, bb, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = np.sqrt(th2)
        a, bb, c = np.sin(th) / th, (1.0 - np.cos(th)) / th2, (th - np.sin(th)) / (th2 * th)
    W = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    W2 = W @ W
    E = np.eye(3)
    R = E + a * W + bb * W2               # Rodrigues
    J = E + bb * W + c * W2               # the SO(3) left Jacobian: Exp's translation is J rho
    out = np.eye(4)
    for i in range(3):
        out[i, 3] = T[i, 3]
    for i in range(3):          # R' = R R_d, p' = p + R (J rho)
        ti = J[i, 0] * mu[3] + J[i, 1] * mu[4] + J[i, 2] * mu[5]
        for k in range(3):
            out[i, k] = T[i, 0] * R[0, k] + T[i, 1] * R[1, k] + T[i, 2] * R[2, k]
        for k in range(3):
            out[k, 3] += T[k, i] * ti
    v2 = v + mu[6:9]
    b2 = np.empty(6)
    b2[:3] = b[:3] + mu[12:15]
    b2[3:] = b[3:] + mu[9:12]
    return out, v2, b2


def warm_up() -> None:
    """Compile (a machine's first use: ~10-30 s) or load (well under a second) every kernel with
    the argument types ``LaggedChain`` passes, on a small well-conditioned chain, once per
    process: so that no frame's time includes it (tests/unit/test_kernels.py checks that a flight
    then compiles nothing more)."""
    global _WARM
    if _WARM:
        return
    rng = np.random.default_rng(0)
    A0, b0 = rng.normal(size=(2 * D, D)), rng.normal(size=2 * D)
    F, h = information(A0, b0)
    S = np.empty((D, D))
    spd_inverse(F, S)
    A, b = rng.normal(size=(2 * D + 6, 2 * D)), rng.normal(size=2 * D + 6)
    bG, bQ, bc = np.empty((2, D, D)), np.empty((2, D, D)), np.empty((2, D))
    aG, aQ, ac = np.eye(D), np.zeros((D, D)), np.zeros(D)
    push(A, b, F, h, S, bG[0], bQ[0], bc[0], aG, aQ, ac, True)
    push(A, b, F, h, S, bG[1], bQ[1], bc[1], aG, aQ, ac, False)
    fG, fQ, fc = np.empty((2, D, D)), np.empty((2, D, D)), np.empty((2, D))
    suffix_scan(bG, bQ, bc, 2, fG, fQ, fc)
    oldest(fG[0], fQ[0], fc[0], aG, aQ, ac, S, h, True, 9)
    apply(fG[0], fQ[0], fc[0], S, h, 9)
    backward(bG, bQ, bc, 1, S, h, np.empty((2, D)), np.empty((2, D, D)))
    retract(np.eye(4), np.zeros(3), np.zeros(6), np.ascontiguousarray(h))
    _WARM = True
