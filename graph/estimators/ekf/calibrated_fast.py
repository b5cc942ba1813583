"""The calibrated EKF's default layout in scalar Python: image + IMU logs with the IMU time-offset
residual ``delta`` as the only calibration state (``StateLayout(mount=False, offset=True)``, the
16-state filter every run with an IMU gets by default). numpy only.

With no mount in the state the mount map is the identity (``S = I``), so the generic rows of
``calibrated.CalibEkf`` (4x4 and 6x6 products of ``exp6``, ``log6``, ``adj6``, ``inv4``) reduce
to a few 3x3 products of Python floats, done here as ``filter.Ekf`` does its own (``rodrigues9``,
``mm9``, ``mv9``: numpy's per-call overhead, not the arithmetic, was the cost). The same
equations, term for term:

- tag pose: ``h = X Exp(delta xi)``, xi = [omega_m - b_g; R^T v]; ``H_X = Ad(Exp(delta xi)^-1)``
  plus ``delta [0; hat(nu)]`` on the rotation columns; ``H_delta = xi``;
- flow twist: ``h = [omega; Exp(-omega dt) R^T (v + a dt)]``, dt = delta - tau;
- the state handed out: the Gaussian conditional when delta is not significant (the 1x1 chi-square
  test of ``CalibPlan.significance`` as z^2 against its limit), then ``shift_state1`` to the
  frame stamp with ``J_r(delta xi)`` to second order (only its translation columns are read).

``CalibEkf`` takes these when ``_fast`` is true and the layout is this one; the tests hold them
to the generic rows to round-off (tests/unit/test_calib_ekf_fast.py) and their Jacobians to
central differences. Speed (tests/bench/bench_calib_ekf.py, add + estimate, best of 7, the
same frames): 1.1-1.25x the plain Ekf's per frame, 2.5-3.1x with the generic rows.
"""
from __future__ import annotations

import numpy as np

from frontends.core.geometry import mm9, mv9, rodrigues9
from graph.estimators.base import State
from graph.estimators.calibration.fast import log6_9
from graph.estimators.ekf.model import _R9, _trig

__all__ = ["OffsetFastPath", "mean_rate"]


def _t9(A):
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


def _mG(A, cr, sr, sp, srcp, crcp):
    """A G(q) of a 9-tuple A, G = [[1, 0, -sin p], [0, cos r, sin r cos p], [0, -sin r, cos r cos p]]."""
    return (A[0], A[1] * cr - A[2] * sr, -A[0] * sp + A[1] * srcp + A[2] * crcp,
            A[3], A[4] * cr - A[5] * sr, -A[3] * sp + A[4] * srcp + A[5] * crcp,
            A[6], A[7] * cr - A[8] * sr, -A[6] * sp + A[7] * srcp + A[8] * crcp)


def _mhat(A, x, y, z):
    """A hat(a) of a 9-tuple A: each row r of A becomes r x a."""
    return (A[1] * z - A[2] * y, A[2] * x - A[0] * z, A[0] * y - A[1] * x,
            A[4] * z - A[5] * y, A[5] * x - A[3] * z, A[3] * y - A[4] * x,
            A[7] * z - A[8] * y, A[8] * x - A[6] * z, A[6] * y - A[7] * x)


def _idx(n: int, cells) -> np.ndarray:
    """Flat indices into an (rows, n) matrix of the (row, col) cells."""
    return np.array([r * n + c for r, c in cells])


def _block(r0: int, c0: int):
    return [(r0 + i, c0 + j) for i in range(3) for j in range(3)]


def mean_rate(imu, tw):
    """``calibrated._mean_rate`` in floats: the gyro averaged over the twist's interval as a
    triple (None with one sample or no twist)."""
    if imu is None or tw is None or imu.t.size < 2:
        return None
    t = imu.t.tolist()
    g = imu.gyro.tolist()
    a, b = tw.t0, tw.t1
    ends = t[1:] + [imu.t1]
    sw = s0 = s1 = s2 = 0.0
    for ti, ei, gi in zip(t, ends, g):
        w = min(ei, b) - max(ti, a)
        if w > 0.0:
            sw += w
            s0 += w * gi[0]
            s1 += w * gi[1]
            s2 += w * gi[2]
    if sw <= 0:
        return None
    return (s0 / sw, s1 / sw, s2 / sw)


class OffsetFastPath:
    """The scalar rows of ``CalibEkf`` for the offset-only layout (a mixin of it: x, P, layout,
    plan, last_sample, last_hold, g, use_twist_omega, _gyro_R, _gyro_mean)."""

    def _fast_setup(self) -> None:
        n = self.layout.n
        D = self.layout.D
        self._fn = n
        # tag pose H (6 x n): rows 3-5 on p; rows 0-5 on q; rows 3-5 on v; -delta on b_g rows 0-2;
        # the offset column
        self._fidx_pose = _idx(n, _block(3, 0) + _block(0, 3) + _block(3, 3) + _block(3, 6)
                               + [(i, 9 + i) for i in range(3)] + [(i, D) for i in range(6)])
        # twist H (6 x n): rows 3-5 on q, v, b_g; -I on b_g rows 0-2; the offset column rows 3-5
        self._fidx_tw = _idx(n, _block(3, 3) + _block(3, 6) + _block(3, 9) + [(3 + i, D) for i in range(3)])
        H = np.zeros((6, n))
        H[0, 9] = H[1, 10] = H[2, 11] = -1.0
        self._H_tw0 = H
        # the state conversion: the 10 x 10 of [p, q, v, delta] from P, its map to [phi, rho, v,
        # delta], and J (9 x 10) of the shift to the frame stamp
        sel = list(range(9)) + [D]
        self._fidx_P10 = np.array([[r * n + c for c in sel] for r in sel])
        M = np.zeros((10, 10))
        M[6:, 6:] = np.eye(4)
        self._M10_0 = M
        self._fidx_M10 = _idx(10, _block(0, 3) + _block(3, 0))
        J = np.zeros((9, 10))
        J[6, 6] = J[7, 7] = J[8, 8] = 1.0
        self._J0 = J
        self._fidx_J = _idx(10, _block(0, 0) + _block(3, 0) + _block(3, 3) + _block(3, 6)
                            + [(i, 9) for i in range(9)])
        self._fidx_JM = _idx(10, _block(0, 3) + _block(3, 0) + _block(3, 3) + _block(3, 6)
                             + [(i, 9) for i in range(9)])
        self._kin = None
        self._d_lim = {name: lim for name, _, lim in self.plan._limits()}["time_offset"]
        i_d = self.plan.layout.i_d
        self._d_ref = float((self.plan.prior_mean if self.plan.reference is None else self.plan.reference)[i_d])

    def _kinematics(self):
        """(x as floats, the Euler angles' cosines and sines, R, R^T) of the current state: one
        frame's rows share them (``_parts_d``)."""
        kin = self._kin
        if kin is None:
            xs = self.x.tolist()
            trig = _trig(xs[3], xs[4], xs[5])
            R = _R9(*trig)
            kin = (xs, trig, R, _t9(R))
        return kin

    def _parts_d(self, frame, w_last, a_last) -> list:
        """The frame's parts (``Ekf._parts``) with the gyro mean and the kinematics once."""
        self._gyro_mean = mean_rate(frame.imu, frame.twist)
        self._kin = None
        self._kin = self._kinematics()
        try:
            return super()._parts(frame, w_last, a_last)
        finally:
            self._kin = None

    # --- tag pose --------------------------------------------------------------------------
    def _pose_part_d(self, tp):
        xs, (cr, sr, cp, sp, _, _), R, Rt = self._kinematics()
        d = xs[self.layout.D]
        if self.last_sample is not None:
            g0, g1, g2 = self.last_sample[0].tolist()
            om = (g0 - xs[9], g1 - xs[10], g2 - xs[11])
        else:
            om = (0.0, 0.0, 0.0)
        nu = mv9(Rt, xs[6], xs[7], xs[8])
        ER, Jl = rodrigues9(d * om[0], d * om[1], d * om[2], True)
        Et = mv9(Jl, d * nu[0], d * nu[1], d * nu[2])
        # e = Log(z^-1 X E)
        Tz = tp.T_world_body.tolist()
        Rz = (*Tz[0][:3], *Tz[1][:3], *Tz[2][:3])
        Rzt = _t9(Rz)
        RA = mm9(R, ER)
        pa = mv9(R, *Et)
        pa = (pa[0] + xs[0] - Tz[0][3], pa[1] + xs[1] - Tz[1][3], pa[2] + xs[2] - Tz[2][3])
        e = log6_9(mm9(Rzt, RA), mv9(Rzt, *pa))
        # H_X = Ad(E^-1) = [[Ri, 0], [hat(ti) Ri, Ri]] (ti = -Ri Et: hat(ti) Ri = Ri hat(-Et)), its
        # rotation columns + delta [0; hat(nu)]; p and q through R^T and G
        Ri = _t9(ER)
        L = _mhat(Ri, -Et[0], -Et[1], -Et[2])
        n0, n1, n2 = d * nu[0], d * nu[1], d * nu[2]
        L = (L[0], L[1] - n2, L[2] + n1, L[3] + n2, L[4], L[5] - n0, L[6] - n1, L[7] + n0, L[8])
        srcp, crcp = sr * cp, cr * cp
        H = np.zeros((6, self._fn))
        md = -d
        H.flat[self._fidx_pose] = (*_t9(RA), *_mG(Ri, cr, sr, sp, srcp, crcp), *_mG(L, cr, sr, sp, srcp, crcp),
                                   d * Rt[0], d * Rt[1], d * Rt[2], d * Rt[3], d * Rt[4], d * Rt[5], d * Rt[6],
                                   d * Rt[7], d * Rt[8], md, md, md, *om, *nu)
        r = np.array((-e[0], -e[1], -e[2], -e[3], -e[4], -e[5]))
        return "pose", r, H, tp.cov, tp

    # --- flow twist ------------------------------------------------------------------------
    def _twist_part_d(self, tw, tau: float, a_last):
        xs, (_, _, _, _, cy, sy), _, Rt = self._kinematics()
        gm = self._gyro_mean if self._gyro_mean is not None else self.last_sample[0].tolist()
        om = (gm[0] - xs[9], gm[1] - xs[10], gm[2] - xs[11])
        a0, a1, a2 = (float(a) for a in a_last)
        dt = xs[self.layout.D] - tau
        E = rodrigues9(-om[0] * dt, -om[1] * dt, -om[2] * dt, False)[0]
        ux, uy, uz = xs[6] + a0 * dt, xs[7] + a1 * dt, xs[8] + a2 * dt
        y = mv9(Rt, ux, uy, uz)
        Mt = mm9(E, Rt)                                    # E R^T
        nu = mv9(E, *y)
        # d(E R^T u)/dq = E [(R^T u) x e_x, R^T (u x Rz e_y), R^T (u x e_z)]; E (a x b) = Ea x Eb
        e0, e1, e2 = E[0], E[3], E[6]
        c1 = (nu[1] * e2 - nu[2] * e1, nu[2] * e0 - nu[0] * e2, nu[0] * e1 - nu[1] * e0)
        c2 = mv9(Mt, -uz * cy, -uz * sy, ux * cy + uy * sy)
        c3 = mv9(Mt, uy, -ux, 0.0)
        # d nu / d omega = E [y]x (I + [w]x / 2) dt, w = omega dt; [y]x [w]x = w y^T - (y . w) I
        w0, w1, w2 = 0.5 * om[0] * dt, 0.5 * om[1] * dt, 0.5 * om[2] * dt
        y0, y1, y2 = y
        yw = y0 * w0 + y1 * w1 + y2 * w2
        dnu = mm9(E, (w0 * y0 - yw, -y2 + w0 * y1, y1 + w0 * y2,
                      y2 + w1 * y0, w1 * y1 - yw, -y0 + w1 * y2,
                      -y1 + w2 * y0, y0 + w2 * y1, w2 * y2 - yw))
        ea = mv9(Mt, a0, a1, a2)
        hd = (-(om[1] * nu[2] - om[2] * nu[1]) + ea[0], -(om[2] * nu[0] - om[0] * nu[2]) + ea[1],
              -(om[0] * nu[1] - om[1] * nu[0]) + ea[2])
        H = self._H_tw0.copy()
        H.flat[self._fidx_tw] = (c1[0], c2[0], c3[0], c1[1], c2[1], c3[1], c1[2], c2[2], c3[2], *Mt,
                                 -dt * dnu[0], -dt * dnu[1], -dt * dnu[2], -dt * dnu[3], -dt * dnu[4],
                                 -dt * dnu[5], -dt * dnu[6], -dt * dnu[7], -dt * dnu[8], *hd)
        ow = tw.omega_body.tolist()
        ov = tw.v_body.tolist()
        if not self.use_twist_omega:
            r = np.array([ov[0] - nu[0], ov[1] - nu[1], ov[2] - nu[2]])
            return "twist", r, H[3:], tw.cov[3:, 3:], tw
        r = np.array([ow[0] - om[0], ow[1] - om[1], ow[2] - om[2], ov[0] - nu[0], ov[1] - nu[1], ov[2] - nu[2]])
        Rm = tw.cov + self._gyro_R * (1.0 / max(self.last_hold, 1e-4))
        return "twist", r, H, Rm, tw

    # --- the state handed out --------------------------------------------------------------
    def _state_d(self, t: float, x, P, gyro=None, accel=None) -> State:
        D = self.layout.D
        xs = x.tolist()
        cr, sr, cp, sp, cy, sy = _trig(xs[3], xs[4], xs[5])
        R = _R9(cr, sr, cp, sp, cy, sy)
        Rt0 = _t9(R)
        G = (1.0, 0.0, -sp, 0.0, cr, sr * cp, 0.0, -sr, cr * cp)
        P10 = P.take(self._fidx_P10)                    # [p, q, v, delta] of P
        px, py, pz = xs[0], xs[1], xs[2]
        vx, vy, vz = xs[6], xs[7], xs[8]
        d = xs[D]
        var = P10[9, 9]
        wcol = None
        if self.layout.mount:
            # the parts that are not significant (plan.conditioned): the state moves by
            # M P[:9, c][:, b] w
            cs = self.layout.calib
            c, b, wv, _ = self.plan.conditioned(x[cs], P[cs, cs])
            d = float(c[self.plan.layout.i_d])
            if len(b):
                wcol = P[:9, cs][:, b].dot(wv).tolist()
        else:
            dev = d - self._d_ref
            stat = dev * (dev / var)                    # CalibPlan.significance of the 1x1 block
            if not (self.plan.apply_p <= 0 or stat > self._d_lim):
                w = (self._d_ref - d) / var             # conditioned on the given offset
                d = d + var * w
                wcol = [u * w for u in P10[:9, 9].tolist()]
        C = None
        if wcol is not None:
            # the state conditioned on the given values; the covariance at the filter's state,
            # its cross with delta through the moved attitude
            dq = mv9(G, wcol[3], wcol[4], wcol[5])      # dx = M P[:9, c][:, b] w: [G dq, R^T dp, dv]
            rho = mv9(Rt0, wcol[0], wcol[1], wcol[2])
            E, Jl = rodrigues9(dq[0], dq[1], dq[2], True)
            tt = mv9(R, *mv9(Jl, *rho))
            px, py, pz = px + tt[0], py + tt[1], pz + tt[2]
            R = mm9(R, E)
            vx, vy, vz = vx + wcol[6], vy + wcol[7], vz + wcol[8]
            M10 = self._M10_0.copy()
            M10.flat[self._fidx_M10] = (*G, *Rt0)
            C = M10.dot(P10).dot(M10.T)
            col = P10[:9, 9].tolist()
            cross = (*mv9(G, col[3], col[4], col[5]), *mv9(_t9(R), col[0], col[1], col[2]), col[6], col[7], col[8])
            C[:9, 9] = cross
            C[9, :9] = cross
        Rt = _t9(R)
        if gyro is None:
            gyro = self.last_sample[0] if self.last_sample is not None else np.zeros(3)
        if accel is None:
            accel = self.last_sample[1] if self.last_sample is not None else -self.g
        g0, g1, g2 = gyro.tolist()
        f0, f1, f2 = accel.tolist()
        om = (g0 - xs[9], g1 - xs[10], g2 - xs[11])
        aw = mv9(R, f0 - xs[12], f1 - xs[13], f2 - xs[14])
        gx, gy, gz = self._g3
        aw = (aw[0] + gx, aw[1] + gy, aw[2] + gz)
        # shift_state1: T' = T Exp(d xi), xi = [om; R^T v]; v' = v + d a_w
        nu = mv9(Rt, vx, vy, vz)
        w0, w1, w2 = d * om[0], d * om[1], d * om[2]
        ER, Jl = rodrigues9(w0, w1, w2, True)
        Et = mv9(Jl, d * nu[0], d * nu[1], d * nu[2])
        R2 = mm9(R, ER)
        p2 = mv9(R, *Et)
        T2 = np.array((R2[0], R2[1], R2[2], px + p2[0], R2[3], R2[4], R2[5], py + p2[1],
                       R2[6], R2[7], R2[8], pz + p2[2], 0.0, 0.0, 0.0, 1.0)).reshape(4, 4)
        v2 = np.array((vx + d * aw[0], vy + d * aw[1], vz + d * aw[2]))
        # J = [[Ad(E^-1) + K G, K_v R^T, xi]; [0, I, a_w]] (9 x 10, of [phi, rho, v, delta]): K =
        # d J_r(d xi) to second order, of which only its translation columns d [0; N] are read,
        # N = I - W/2 + W^2/6 (W = hat(d om), W^2 = w w^T - |w|^2 I)
        Ri = _t9(ER)
        Lt = _mhat(Ri, -Et[0], -Et[1], -Et[2])          # hat(-E^-1 t) E^-1 = -E^-1 hat(t)
        q6 = (w0 * w0 + w1 * w1 + w2 * w2) / 6.0
        h0, h1, h2 = 0.5 * w0, 0.5 * w1, 0.5 * w2
        a01, a02, a12 = w0 * w1 / 6.0, w0 * w2 / 6.0, w1 * w2 / 6.0
        N = (d * (1.0 + w0 * w0 / 6.0 - q6), d * (h2 + a01), d * (-h1 + a02),
             d * (-h2 + a01), d * (1.0 + w1 * w1 / 6.0 - q6), d * (h0 + a12),
             d * (h1 + a02), d * (-h0 + a12), d * (1.0 + w2 * w2 / 6.0 - q6))
        NG = _mhat(N, *nu)
        Lt = (Lt[0] + NG[0], Lt[1] + NG[1], Lt[2] + NG[2], Lt[3] + NG[3], Lt[4] + NG[4], Lt[5] + NG[5],
              Lt[6] + NG[6], Lt[7] + NG[7], Lt[8] + NG[8])
        NR = mm9(N, Rt)
        J = self._J0.copy()
        if C is None:
            # J M10 (M10: [p, q, v, delta] -> [phi, rho, v, delta] at the filter's state) in one:
            # the rho columns of J through R^T onto p, its phi columns through G onto q
            srcp, crcp = sr * cp, cr * cp
            J.flat[self._fidx_JM] = (*_mG(Ri, cr, sr, sp, srcp, crcp), *_t9(R2), *_mG(Lt, cr, sr, sp, srcp, crcp),
                                     *NR, *om, *nu, *aw)
            C = P10
        else:
            J.flat[self._fidx_J] = (*Ri, *Lt, *Ri, *NR, *om, *nu, *aw)
        return State(t, T2, v2, x[9:15].copy(), J.dot(C).dot(J.T))
