"""The smoother's calibration factors: the tag pose and the flow twist with the camera mount and
the IMU time offset, and the delayed vision twist, as gtsam ``LinearContainerFactor``s of our own
linearisation (``graph.estimators.calibration.models``).

Why linearised here: the Python wrapper has no native factor or expression for ``z = X S(c)``
with the calibration a variable, and a ``CustomFactor`` called from inside LM or iSAM2 is handed
a copy of the whole Values on every callback, so its cost grows with the flight (measured: 2.3 ms
per callback at 8,000 variables). A JacobianFactor wrapped with its linearisation point is native:
its error elsewhere is the affine model in the local coordinates of that point, exact at
convergence once the caller relinearises (the offline rounds). The calibration is one vector
variable ``C(0) = c`` (``CalibLayout``) because the wrapper's JacobianFactor takes at most three
keys, and a flow twist needs X(k-1), X(k) and c. The factors drop the velocity and gyro-bias
columns of the held body twist (their size is the residual offset times the change of the
velocity over one frame, which the IMU pins; the residual is evaluated exactly at every
relinearisation, so only the step, not the fixed point, is approximate).
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, C, V, X

from graph.estimators.calibration.models import CalibLayout, tag_model, twist_model

KEY_C = C(0)
_UNIT: dict = {}


def unit(m: int):
    u = _UNIT.get(m)
    if u is None:
        u = _UNIT[m] = gtsam.noiseModel.Unit.Create(m)
    return u


def whiteners(covs) -> np.ndarray:
    """(N, m, m) covariances -> W with W C W^T = I (inverse Cholesky factors)."""
    L = np.linalg.cholesky(np.asarray(covs, float))
    eye = np.broadcast_to(np.eye(L.shape[-1]), L.shape)
    return np.linalg.solve(L, eye)


def huber_scale(r, k: float | None) -> np.ndarray:
    """Per-row-block IRLS weights of a Huber kernel on the whitened norm (sqrt of gtsam's
    Huber weight k / |r| beyond k), at the linearisation point."""
    if k is None:
        return np.ones(len(r))
    nr = np.sqrt(np.sum(r * r, axis=-1))
    return np.where(nr > k, np.sqrt(k / np.maximum(nr, 1e-300)), 1.0)


def calib_prior(plan) -> gtsam.PriorFactorVector:
    return gtsam.PriorFactorVector(KEY_C, np.asarray(plan.prior_mean, float),
                                   gtsam.noiseModel.Diagonal.Sigmas(np.asarray(plan.prior_sigma, float)))


@dataclass
class FrameRecords:
    """The measurements the calibration factors are built from, per state (arrays over states).

    tag: state indices with a tag pose, their z^-1 and whiteners; twist: state indices i >= 1
    with a flow twist over (i-1, i), Exp(xi_m dt)^-1 and the whiteners of dt² Sigma."""

    tag_i: np.ndarray
    tag_z_inv: np.ndarray
    tag_W: np.ndarray
    tw_i: np.ndarray
    tw_meas_inv: np.ndarray
    tw_W: np.ndarray

    @classmethod
    def build(cls, recs, use_twist: bool = True) -> "FrameRecords":
        """recs: (state index, frame, dt or None) in state order."""
        from frontends.core.geometry import se3_exp_batch
        ti, tz, tc, wi, wxi, wc = [], [], [], [], [], []
        for i, f, dt in recs:
            if f.tag_pose is not None:
                ti.append(i)
                tz.append(f.tag_pose.T_world_body)
                tc.append(f.tag_pose.cov)
            tw = f.twist
            if use_twist and tw is not None and dt is not None:
                wi.append(i)
                wxi.append(np.concatenate((tw.omega_body, tw.v_body)) * dt)   # (np.r_: 10 µs a call)
                wc.append(tw.cov * dt * dt)
        z = np.array(tz).reshape(-1, 4, 4)
        mi = se3_exp_batch(np.array(wxi).reshape(-1, 6)).reshape(-1, 4, 4)
        inv = lambda T: np.linalg.inv(T) if len(T) else T
        return cls(np.asarray(ti, int), inv(z), whiteners(tc) if tc else np.zeros((0, 6, 6)),
                   np.asarray(wi, int), inv(mi), whiteners(wc) if wc else np.zeros((0, 6, 6)))


@dataclass
class FrameRows:
    """``frame_rows``'s whitened rows, stacked by shape: groups of (state indices i (K,), A_prev
    (K, r, 6) or None, A_i (K, r, 6), A_c (K, r, dim c), b (K, r), the factors' places (K,)) --
    tag only (r 6), tag and twist (r 12: the tag's rows first, A_prev zero there), twist only.
    A factor's place is its position in the list ``jacobian_factors`` returns: the states with a
    tag pose in order, then those with only a twist."""

    groups: list
    count: int


def frame_rows(rec: FrameRecords, T, xi, lay: CalibLayout, T0, c, huber_k: float | None,
               twist_offset_column: bool = True) -> FrameRows:
    """Whitened rows of every frame at the states T (n, 4, 4), body twists xi (n, 6) and the
    calibration c (``FrameRows``): one factor per state with a tag pose and / or a flow twist,
    ``A x ~ b`` for the tangent steps of X(i-1) (twist only), X(i) and c (b = -r: gtsam's
    JacobianFactor convention).

    twist_offset_column: keep the flow twist's column of the time offset. Off by default: that
    column is the change of the body twist over one frame, computed from the gyro and the
    accelerometer, whose noise then sits in the regressor (errors in variables) and pulls the
    offset -- measured over 20 simulated 10 s flights: offset errors 0.56 ms rms against sigmas of
    0.25 ms (mean NEES 3.8) with it, 0.24 ms and NEES 0.63 without it. Without it the twist is
    re-timed at the current offset at each relinearisation (its residual stays exact there) and
    the offset is carried by the tag poses; Gauss-Newton then converges linearly, not
    quadratically, in the offset (the residual offset after the start-up's re-cut is small)."""
    m, d = lay.split(c)
    groups = []
    ti, wi = rec.tag_i, rec.tw_i
    both_t, both_w = np.isin(ti, wi), np.isin(wi, ti)
    if len(ti):
        e, H_X, _, H_m, H_d = tag_model(T[ti], xi[ti], rec.tag_z_inv, T0, m, d)
        W = rec.tag_W
        r = np.einsum("nij,nj->ni", W, e)
        s = huber_scale(r, huber_k)[:, None]
        tA = s[..., None] * (W @ H_X)
        tC = s[..., None] * (W @ lay.columns(H_m if lay.mount else None, H_d))
        tb = -s * r
        pos = np.arange(len(ti))
        o = ~both_t
        groups.append((ti[o], None, tA[o], tC[o], tb[o], pos[o]))
    if len(wi):
        e, H_X0, H_X1, _, _, H_m, H_d = twist_model(T[wi - 1], T[wi], xi[wi - 1], xi[wi], rec.tw_meas_inv, T0, m, d)
        W = rec.tw_W
        A0, A1 = W @ H_X0, W @ H_X1
        Ac = W @ lay.columns(H_m if lay.mount else None, H_d if twist_offset_column else np.zeros_like(H_d))
        b = -np.einsum("nij,nj->ni", W, e)
        if np.any(both_t):
            # each shared state's twist row (in the tag's order: the states ascend in both)
            sw = np.argsort(wi, kind="stable")
            o = sw[np.searchsorted(wi, ti[both_t], sorter=sw)]
            groups.append((ti[both_t], np.concatenate((np.zeros_like(tA[both_t]), A0[o]), axis=1),
                           np.concatenate((tA[both_t], A1[o]), axis=1), np.concatenate((tC[both_t], Ac[o]), axis=1),
                           np.concatenate((tb[both_t], b[o]), axis=1), pos[both_t]))
        o = ~both_w
        groups.append((wi[o], A0[o], A1[o], Ac[o], b[o], len(ti) + np.arange(np.count_nonzero(o))))
    return FrameRows(groups, len(ti) + int(np.count_nonzero(~both_w)))


def rows_cost(rows: FrameRows, huber_k: float | None) -> float:
    """The cost (gtsam's 0.5 |r|², Huber beyond k) of ``frame_rows`` at their linearisation
    point (b = -s r with s the Huber scale: |b|² = s² |r|²)."""
    return 0.5 * float(sum(np.sum(g[4] * g[4]) for g in rows.groups))


def jacobian_factors(rows: FrameRows, values=None) -> list:
    """The rows of ``frame_rows`` as JacobianFactors (a Gaussian factor graph linearised at the
    rows' point: a Gauss-Newton step), or, with values (the rows' linearisation point: its
    poses X and calibration c), as LinearContainerFactors that remember that point (nonlinear
    solvers, iSAM2)."""
    out = [None] * rows.count
    cv = None if values is None else np.asarray(values.atVector(KEY_C), float)
    for i, A0, A1, Ac, b, pos in rows.groups:
        m = unit(b.shape[1])
        for k, (idx, p) in enumerate(zip(i.tolist(), pos.tolist())):
            if A0 is None:
                jf = gtsam.JacobianFactor(X(idx), A1[k], KEY_C, Ac[k], b[k], m)
            else:
                jf = gtsam.JacobianFactor(X(idx - 1), A0[k], X(idx), A1[k], KEY_C, Ac[k], b[k], m)
            if values is not None:
                lin = gtsam.Values()
                lin.insert(X(idx), pose3=values.atPose3(X(idx)))
                lin.insert(KEY_C, vector=cv)
                if A0 is not None:
                    lin.insert(X(idx - 1), pose3=values.atPose3(X(idx - 1)))
                jf = gtsam.LinearContainerFactor(jf, lin)
            out[p] = jf
    return out


# --- vision-estimate logs: the twist stamped t describes the motion at t - d ----------------------

def delayed_twist_factors(twists, state_t, v, bg, R, d: float, lay: CalibLayout, W_w, W_v,
                          container: bool = True) -> tuple[list, float]:
    """Two 3-key linear factors per vision twist (stamped t, describing t - d): the body rate
    ``-(1-a) b_g,j - a b_g,j+1 = omega_m`` on (B_j, B_{j+1}, c) and the body velocity
    ``R^T ((1-a) v_j + a v_{j+1}) = v_m`` on (V_j, V_{j+1}, c), j the states that bracket t - d,
    ``a = (t - d - t_j) / (t_{j+1} - t_j)`` (the no-IMU model's gyro-bias slot is minus the body
    rate). Exact in V, B and d for the bracket; the rotation held at its estimate R (its error
    times |v|: mm/s) and the twist's omega-v correlation dropped (~0.2 for the course mount).
    twists: list of (t, omega, v, state index of the frame); state_t, v, bg (n, 3), R (n, 3, 3)
    the estimates; W_w, W_v: the rate's and the velocity's whiteners (3x3). container: as
    LinearContainerFactors (else plain JacobianFactors). Returns (factors, their cost there)."""
    out = []
    cost = 0.0
    ts = np.asarray(state_t, float)
    i_d = lay.i_d
    for t, omega, vel, _ in twists:
        tau = t - d
        j = int(np.searchsorted(ts, tau, side="right")) - 1
        if j < 0 or j + 1 >= len(ts):
            continue
        h = ts[j + 1] - ts[j]
        a = (tau - ts[j]) / h
        da = -1.0 / h
        e_w = -(1 - a) * bg[j] - a * bg[j + 1] - omega
        HB0, HB1 = np.zeros((3, 6)), np.zeros((3, 6))        # gtsam bias vector: [accel, gyro]
        HB0[:, 3:] = -(1 - a) * np.eye(3)
        HB1[:, 3:] = -a * np.eye(3)
        Hc = np.zeros((3, lay.dim))
        Hc[:, i_d] = (bg[j] - bg[j + 1]) * da
        rw = W_w @ e_w
        cost += 0.5 * float(rw @ rw)
        jf = gtsam.JacobianFactor(B(j), W_w @ HB0, B(j + 1), W_w @ HB1, KEY_C, W_w @ Hc, -rw, unit(3))
        if container:
            lin = gtsam.Values()
            lin.insert(B(j), constant_bias=gtsam.imuBias.ConstantBias(np.zeros(3), bg[j]))
            lin.insert(B(j + 1), constant_bias=gtsam.imuBias.ConstantBias(np.zeros(3), bg[j + 1]))
            lin.insert(KEY_C, vector=lay.vector(None, d))
            jf = gtsam.LinearContainerFactor(jf, lin)
        out.append(jf)
        Rj = R[j] if a < 0.5 else R[j + 1]
        Rt = Rj.T
        e_v = Rt @ ((1 - a) * v[j] + a * v[j + 1]) - vel
        Hc = np.zeros((3, lay.dim))
        Hc[:, i_d] = Rt @ (v[j + 1] - v[j]) * da
        rv = W_v @ e_v
        cost += 0.5 * float(rv @ rv)
        jf = gtsam.JacobianFactor(V(j), W_v @ ((1 - a) * Rt), V(j + 1), W_v @ (a * Rt), KEY_C, W_v @ Hc, -rv, unit(3))
        if container:
            lin = gtsam.Values()
            lin.insert(V(j), vector=np.asarray(v[j], float))
            lin.insert(V(j + 1), vector=np.asarray(v[j + 1], float))
            lin.insert(KEY_C, vector=lay.vector(None, d))
            jf = gtsam.LinearContainerFactor(jf, lin)
        out.append(jf)
    return out, cost
