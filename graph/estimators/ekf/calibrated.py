"""The EKF with self-calibration: the 15-state core of ``filter.Ekf`` with the calibration blocks
appended (OpenVINS style; ``StateLayout``), numpy only.

State: ``core`` (15: p, ZYX Euler q, v, b_g, b_a -- the course filter, unchanged), then, each
only when the run's plan (``graph.estimators.calibration.plan``) estimates it:

- ``mount`` (6): m, the mount ``T_body_cam = T0 Exp(m)`` (right perturbation of the given one);
- ``offset`` (1): image + IMU logs: delta, the residual of time_offset_imu_s after the offset
  the frames' IMU was cut with; vision logs: time_offset_twist_s itself;
- ``clones`` (6 each, vision logs): the body twist ``[-b_g; R^T v]`` of the last frames
  (stochastic cloning: a copy of a function of the state when the frame comes, static after),
  so a twist that describes the motion d before its stamp updates that past through them.

The calibration blocks are constants (no process noise); propagation is the core's transition
``F`` on the core block and on its cross-covariance with the rest.

Image + IMU logs (``graph.estimators.calibration.models``): the state is at true time
``t_k - delta``.
- tag pose: ``h = X Exp(delta xi) S(m)``, xi = [omega_m - b_g; R^T v]; innovation
  ``-Log(z^-1 h)`` with the TagPose's covariance as it is (its right perturbation), Jacobians
  mapped to the Euler state (``phi = G(q) dq``, ``rho = R^T dp``); ``J_r^-1`` of the innovation
  and ``J_r(delta xi)`` taken as the identity (both differ from it by the size of the innovation
  or of delta xi: ~1e-3, the EKF's own linearisation error);
- flow twist (the average over the image interval: the body twist at its midpoint, tau before
  the stamp): the body twist at ``delta - tau`` from the state with the frame's mean rate and
  acceleration, ``nu = Exp(-omega dt) R^T (v + a dt)``, seen in the frontend's body frame
  ``Ad(S^-1) [omega; nu]``; the rate rows replace the core's ``omega_m - b_g`` rows;
- the state handed out is moved to the frame stamp (``models.shift_state``).
Vision logs: each twist stamped t updates the blend of the two clones that bracket ``t - d``.

Start: the core from the first tag pose as today, with the cross-covariances the prior of the
calibration implies (``z = X S`` through a mount known to its prior: ``dx = -Ad(T0) dm``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from frontends.core.geometry import R_to_euler, so3_exp
from frontends.core.measurements import Frame
from graph.estimators.base import State
from graph.estimators.calibration.fast import ad6, adj6, exp6, inv4, jr6_small, log6, shift_state1
from graph.estimators.calibration.plan import CalibHistory
from graph.estimators.ekf.calibrated_fast import OffsetFastPath
from graph.estimators.ekf.filter import Ekf
from graph.estimators.ekf.model import BA, BG, P_, Q_, V_, euler_dR, euler_G, euler_G_inv, euler_R

__all__ = ["StateLayout", "CalibEkf"]

I3 = np.eye(3)


@dataclass(frozen=True)
class StateLayout:
    """The EKF's state: the 15-state core, then the named blocks."""

    mount: bool = False
    offset: bool = False
    n_clones: int = 0

    @property
    def n(self) -> int:
        return 15 + 6 * self.mount + self.offset + 6 * self.n_clones

    @property
    def M(self) -> slice | None:
        return slice(15, 21) if self.mount else None

    @property
    def D(self) -> int | None:
        return 15 + 6 * self.mount if self.offset else None

    @property
    def calib(self) -> slice:
        return slice(15, 15 + 6 * self.mount + self.offset)

    def clone(self, j: int) -> slice:
        o = 15 + 6 * self.mount + self.offset + 6 * j
        return slice(o, o + 6)


def _hat(w) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _pose_map(R, q) -> np.ndarray:
    """d[p, q] / d[phi, rho] of a right perturbation of the pose: dp = R rho, dq = G^-1 phi."""
    M = np.zeros((6, 6))
    M[:3, 3:] = R
    M[3:, :3] = euler_G_inv(q)
    return M


def _state_map(R, q) -> np.ndarray:
    """d[phi, rho, v] / d[p, q, v] (the project's 9-state convention from the EKF's)."""
    M = np.zeros((9, 9))
    M[0:3, 3:6] = euler_G(q)
    M[3:6, 0:3] = R.T
    M[6:9, 6:9] = I3
    return M


def _mean_rate(imu, tw):
    """The frame's gyro averaged over the twist's interval (None with one sample or no twist)."""
    if imu is None or tw is None or imu.t.size < 2:
        return None
    ends = np.r_[imu.t[1:], imu.t1]
    w = np.clip(np.minimum(ends, tw.t1) - np.maximum(imu.t, tw.t0), 0.0, None)
    if w.sum() <= 0:
        return None
    return (w[:, None] * imu.gyro).sum(axis=0) / w.sum()


class CalibEkf(OffsetFastPath, Ekf):
    """``Ekf`` with the state augmented by the calibration of ``plan`` (see the module docstring).

    frame_period_s: the log's frame period (the vision clones must span the twist's delay).
    ``calibration()`` -> the CalibEstimate at the latest frame; ``calibration_history()`` -> the
    ``CalibHistory`` of every frame.

    The default layout (image + IMU, the offset alone) runs its rows in scalar Python
    (``calibrated_fast``); ``_fast = False`` (class or instance, before the first frame) runs the
    generic ones below, the reference the tests hold the fast path to."""

    _fast = True

    def __init__(self, config=None, calib=None, has_imu: bool = True, name: str | None = None,
                 track_nis: bool = False, plan=None, frame_period_s: float = 0.02):
        super().__init__(config, calib, has_imu, name, track_nis)
        self.plan = plan
        self.kind = plan.kind
        lay = plan.layout
        n_clones = 0
        if self.kind == "twist":
            reach = abs(float(plan.prior_mean[0])) + 4.0 * float(plan.prior_sigma[0])
            n_clones = int(min(max(math.ceil(reach / max(frame_period_s, 1e-3)) + 2, 3), 24))
        self.layout = StateLayout(lay.mount, lay.offset, n_clones)
        n = self.layout.n
        self.T0 = np.asarray(plan.T0, float)
        self._AdT0 = adj6(self.T0)
        self.x, self.P = np.zeros(n), np.eye(n)
        # the process-noise scatter of the core, re-indexed into the n x n covariance
        r, c = np.divmod(self._q_idx, 15)
        self._q_idx = r * n + c
        r, c = np.divmod(self._qg_idx, 15)
        self._qg_idx = r * n + c
        self._In = np.eye(n)
        if n <= 24:                 # a small state: F n x n (the calibration's rows the identity), one F P F^T
            r, c = np.divmod(self._F_idx, 15)
            self._F0, self._F_idx = self._In, r * n + c
        self._started = False
        self.clone_t: list[float] = []
        self._pending: list = []
        self._raw: list = []            # (t, c, P_c) per frame: the history, converted when asked
        self._S_cache = (None, None)
        self._gyro_mean = None
        self._offset_only = self.kind == "imu" and lay.offset and not lay.mount
        self._state_fast = self.kind == "imu" and lay.offset      # the state handed out: with the mount too
        if self._state_fast:
            self._fast_setup()

    # --- the calibration at the current estimate ------------------------------------------
    def _S(self):
        """(S, J, S^-1) at the current mount estimate: ``S = T0 Exp(m) T0^-1``,
        ``S(m + dm) = S Exp(J dm)``, ``J = Ad(T0) J_r(m)``."""
        lay = self.layout
        if not lay.mount:
            return np.eye(4), None, np.eye(4)
        m = self.x[lay.M]
        key = m.tobytes()
        if self._S_cache[0] == key:
            return self._S_cache[1]
        S = self.T0 @ exp6(m) @ inv4(self.T0)
        out = (S, self._AdT0 @ jr6_small(m), inv4(S))
        self._S_cache = (key, out)
        return out

    def _delta(self) -> float:
        D = self.layout.D
        return float(self.x[D]) if D is not None else 0.0

    # --- start ------------------------------------------------------------------------------
    def _initialise(self, frame: Frame, keep: bool = False) -> None:
        lay = self.layout
        n = lay.n
        x_old, P_old = self.x.copy(), self.P.copy()
        if keep:
            self.x, self.P = x_old[:15].copy(), P_old[:15, :15].copy()
        super()._initialise(frame, keep)
        x, P = np.zeros(n), np.zeros((n, n))
        x[:15], P[:15, :15] = self.x, self.P
        if keep or self._started:
            x[15:], P[15:, 15:] = x_old[15:], P_old[15:, 15:]
        else:
            self._prior_blocks(frame, x, P)
            self.clone_t = []
        self.x, self.P = x, P
        self._started = True
        if frame.imu is not None:
            self.last_sample = (frame.imu.gyro[-1], frame.imu.accel[-1])

    def _prior_blocks(self, frame: Frame, x, P) -> None:
        """The calibration's prior and what it implies for the first pose and velocity: they come
        through the given mount, ``X = z S^-1 E^-1`` and ``v = R (Ad(S) xi_z)_v``."""
        lay, plan = self.layout, self.plan
        cs = lay.calib
        P[cs, cs] = np.diag(np.asarray(plan.prior_sigma, float) ** 2)
        x[cs] = plan.prior_mean
        if self.kind != "imu":
            return
        JS = self._AdT0
        if lay.mount and np.any(x[lay.M]):     # a seeded mount (runner: the start-up window's): X = z S^-1
            self.x = x
            S, JS, Si = self._S()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = euler_R(x[Q_]), x[P_]
            T = T @ Si
            x[P_] = T[:3, 3]
            x[Q_] = R_to_euler(T[:3, :3][None])[0]
        R, q = euler_R(x[Q_]), x[Q_]
        Mp = _pose_map(R, q)
        J = np.zeros((9, lay.n))              # d[p, q, v] / d c of the first state
        tw = frame.twist
        if lay.mount:
            J[:6, lay.M] = -Mp @ JS                                   # dx = -J dm (J = Ad(T0) at m = 0)
            if tw is not None:
                xi_z = np.r_[tw.omega_body, tw.v_body]
                J[6:, lay.M] = R @ (-(ad6(xi_z) @ self._AdT0))[3:]   # Ad(Exp(s)) xi ~ xi - ad(xi) s
        if lay.offset:
            om = tw.omega_body if tw is not None else np.zeros(3)
            nu = tw.v_body if tw is not None else R.T @ x[V_]
            J[:6, lay.D] = -Mp @ np.r_[om, nu]                         # X = z E^-1: dx = -xi d delta
        Jc = J[:, cs]
        Pcc = P[cs, cs]
        P[:9, :9] += Jc @ Pcc @ Jc.T
        cross = Jc @ Pcc
        P[:9, cs] = cross
        P[cs, :9] = cross.T

    # --- propagation: the core's F on the core and on its cross-covariance -------------------
    def _covariance_step(self, P, F):
        if P.shape[0] == F.shape[0]:
            return F.dot(P).dot(F.T)
        P[:15, :15] = F @ P[:15, :15] @ F.T
        Pca = F @ P[:15, 15:]
        P[:15, 15:] = Pca
        P[15:, :15] = Pca.T
        return P

    def _propagate(self, segments):
        """``Ekf._propagate``; with several holds a frame the twist's rows get the mean acceleration
        over the frame, ``(v_k - v_{k-1}) / dt``: the last hold's is one sample's noise (``_twist_part``)."""
        if len(segments) < 2 or self.kind != "imu":
            return super()._propagate(segments)
        v0 = self.x[V_].copy()
        w, _ = super()._propagate(segments)
        return w, tuple(((self.x[V_] - v0) / sum(seg[2] for seg in segments)).tolist())

    # --- measurements -------------------------------------------------------------------------
    def _parts(self, frame: Frame, w_last, a_last) -> list:
        if self.kind != "twist":
            if self._offset_only and self._fast:
                return self._parts_d(frame, w_last, a_last)
            self._gyro_mean = _mean_rate(frame.imu, frame.twist)
            return super()._parts(frame, w_last, a_last)
        parts = []
        if self.variant == "filter1" and frame.tag_pose is not None:
            parts.append(self._pose_part(frame.tag_pose))
        self._clone_now(frame.t)
        tw = frame.twist if self.use_twist else None
        if tw is not None:
            self._pending.append(tw)
        rows, keep = [], []
        for p in self._pending:
            part = self._delayed_twist(p)
            if part is not None:
                rows.append(part)
            elif p.t1 - self._delta() > self.clone_t[-1]:
                keep.append(p)                 # describes the future of the newest clone: wait
        self._pending = keep
        if rows:
            r = np.concatenate([a[0] for a in rows])
            H = np.vstack([a[1] for a in rows])
            Rm = np.zeros((r.size, r.size))
            o = 0
            for _, _, C in rows:
                Rm[o:o + len(C), o:o + len(C)] = C
                o += len(C)
            parts.append(("twist", r, H, Rm, rows[0]))
        return parts

    def _pose_part(self, tp):
        if self.kind != "imu":
            kind, r, H, Rm, m = super()._pose_part(tp)
            Hn = np.zeros((6, self.layout.n))
            Hn[:, :15] = H
            return kind, r, Hn, Rm, m
        if self._offset_only and self._fast:
            return self._pose_part_d(tp)
        lay, x = self.layout, self.x
        q = x[Q_]
        R = euler_R(q)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, x[P_]
        S, JS, Si = self._S()
        d = self._delta()
        om = self.last_sample[0] - x[BG] if self.last_sample is not None else np.zeros(3)
        nu = R.T @ x[V_]
        xi = np.r_[om, nu]
        E = exp6(d * xi)
        ES = E @ S
        e = log6(inv4(tp.T_world_body) @ T @ ES)
        AdSi = adj6(Si)
        H_X = adj6(inv4(ES))
        H = np.zeros((6, lay.n))
        if d != 0.0:
            H_xi = d * AdSi
            H_X[:, :3] += H_xi[:, 3:] @ _hat(nu)
            H[:, V_] = H_xi[:, 3:] @ R.T
            H[:, BG] = -H_xi[:, :3]
        H[:, P_] = H_X[:, 3:] @ R.T
        H[:, Q_] = H_X[:, :3] @ euler_G(q)
        if lay.mount:
            H[:, lay.M] = JS
        if lay.offset:
            H[:, lay.D] = AdSi @ xi
        return "pose", -e, H, tp.cov, tp

    def _twist_part(self, tw, tau: float, w_last, a_last):
        if self.kind != "imu":
            kind, r, H, Rm, m = super()._twist_part(tw, tau, w_last, a_last)
            Hn = np.zeros((len(r), self.layout.n))
            Hn[:, :15] = H
            return kind, r, Hn, Rm, m
        if self._offset_only and self._fast and self.last_sample is not None:
            return self._twist_part_d(tw, tau, a_last)
        lay, x = self.layout, self.x
        q, v = x[Q_], x[V_]
        R = euler_R(q)
        # the twist is the motion averaged over its interval: its rate rows against the gyro
        # averaged over the same interval (the last held sample alone, with several samples a
        # frame, is the rate at the interval's end: it turned the mount by the angular
        # acceleration times half the interval -- measured 0.09 -> 0.35 deg rotation RMSE at
        # four samples a frame before this)
        om = (self.last_sample[0] if self._gyro_mean is None else self._gyro_mean) - x[BG]
        a = np.asarray(a_last, float)
        dt = self._delta() - tau               # from the state (t_k - delta) to the twist (t_k - tau)
        E = so3_exp(-om * dt)
        u = v + a * dt
        y = R.T @ u
        nu = E @ y
        S, JS, Si = self._S()
        RSt, pS = Si[:3, :3], S[:3, 3]
        hw = RSt @ om
        hv = RSt @ (nu + _hat(om) @ pS)               # om x pS (np.cross: ~40 us a call)
        H = np.zeros((6, lay.n))
        dR = euler_dR(q)
        A = RSt @ E
        H[3:, Q_] = A @ np.column_stack([dR[0].T @ u, dR[1].T @ u, dR[2].T @ u])
        H[3:, V_] = A @ R.T
        # d/d omega of Exp(-omega dt) y = Exp(-omega dt) [y]x J_r(-omega dt) dt; omega = gyro - b_g
        dnu = E @ _hat(y) @ (I3 + 0.5 * _hat(om * dt)) * dt
        H[:3, BG] = -RSt
        H[3:, BG] = -RSt @ (dnu - _hat(pS))
        h = np.r_[hw, hv]
        if lay.mount:
            H[:, lay.M] = ad6(h) @ JS          # Ad((S Exp(s))^-1) xi = h + ad(h) s
        if lay.offset:
            H[3:, lay.D] = RSt @ (-(_hat(om) @ nu) + E @ (R.T @ a))
        meas = np.r_[tw.omega_body, tw.v_body]
        Rm = tw.cov + self._gyro_R * (1.0 / max(self.last_hold, 1e-4))
        if not self.use_twist_omega:
            return "twist", meas[3:] - hv, H[3:], tw.cov[3:, 3:], tw
        return "twist", meas - h, H, Rm, tw

    # --- vision logs: clones of the body twist ---------------------------------------------------
    def _clone_now(self, t: float) -> None:
        """Append a clone of the current body twist [-b_g; R^T v] (dropping the oldest if full)."""
        lay = self.layout
        x, P = self.x, self.P
        q, v = x[Q_], x[V_]
        R = euler_R(q)
        dR = euler_dR(q)
        Hc = np.zeros((6, lay.n))
        Hc[:3, BG] = -I3
        Hc[3:, Q_] = np.column_stack([dR[0].T @ v, dR[1].T @ v, dR[2].T @ v])
        Hc[3:, V_] = R.T
        val = np.r_[-x[BG], R.T @ v]
        k = len(self.clone_t)
        if k == lay.n_clones:                 # drop clone 0: the others move up one slot
            o = lay.clone(0).start
            order = np.r_[np.arange(o), np.arange(o + 6, lay.n), np.arange(o, o + 6)]
            self.x = x = x[order]
            self.P = P = P[np.ix_(order, order)]
            Hc = Hc[:, order]
            self.clone_t.pop(0)
            k -= 1
        sl = lay.clone(k)
        Hc[:, sl] = 0.0
        x[sl] = val
        row = Hc @ P
        P[sl, :] = row
        P[:, sl] = row.T
        P[sl, sl] = Hc @ P @ Hc.T
        self.clone_t.append(float(t))

    def _delayed_twist(self, tw):
        """(r, H, R) of a vision twist stamped t1 describing the motion at t1 - d: the blend of
        the two clones that bracket it; None when they do not (yet) exist."""
        lay = self.layout
        d = self._delta()
        tau = tw.t1 - d
        ts = self.clone_t
        if len(ts) < 2 or not ts[0] <= tau <= ts[-1]:
            return None
        j = min(int(np.searchsorted(ts, tau, side="right")) - 1, len(ts) - 2)
        h = ts[j + 1] - ts[j]
        a = (tau - ts[j]) / h
        c0, c1 = self.x[lay.clone(j)], self.x[lay.clone(j + 1)]
        H = np.zeros((6, lay.n))
        H[:, lay.clone(j)] = (1 - a) * np.eye(6)
        H[:, lay.clone(j + 1)] = a * np.eye(6)
        H[:, lay.D] = (c1 - c0) * (-1.0 / h)
        r = np.r_[tw.omega_body, tw.v_body] - ((1 - a) * c0 + a * c1)
        if not self.use_twist_omega:
            return r[3:], H[3:], tw.cov[3:, 3:]
        return r, H, tw.cov

    # --- one frame, and the outputs ---------------------------------------------------------------
    def add(self, frame: Frame) -> None:
        started = self.t is not None
        super().add(frame)
        if self.t is None:
            return
        if not started and self.kind == "twist":
            self._clone_now(frame.t)
        s = self._states[-1]
        if isinstance(s, tuple) and len(s) == 3:
            f = self.last_sample[1] if self.last_sample is not None else -self.g
            om = self.last_sample[0] if self.last_sample is not None else np.zeros(3)
            self._states[-1] = (*s, om, f)
        cs = self.layout.calib
        self._raw.append((float(frame.t), self.x[cs].copy(), self.P[cs, cs].copy()))

    def _state(self, t: float, x=None, P=None, gyro=None, accel=None) -> State:
        x = self.x if x is None else x
        P = self.P if P is None else P
        if self._state_fast and self._fast:
            return self._state_d(t, x, P, gyro, accel)
        st = super()._state(t, x, P)
        lay = self.layout
        cs = lay.calib
        c, b, w, _ = self.plan.conditioned(x[cs], P[cs, cs])
        R = st.T_world_body[:3, :3]
        if len(b):
            # parts that do not differ significantly from the given calibration: the state
            # conditioned on the given values (plan.conditioned), the joint covariance kept
            dx = _state_map(R, x[Q_]) @ P[:9, cs][:, b] @ w
            T = st.T_world_body @ exp6(dx[:6])
            st = State(st.t, T, st.v_world + dx[6:], st.bias, st.cov)
            R = T[:3, :3]
        if not (self.kind == "imu" and lay.offset):
            return st
        d = float(c[self.plan.layout.i_d])
        gyro = (self.last_sample[0] if self.last_sample is not None else np.zeros(3)) if gyro is None else gyro
        accel = (self.last_sample[1] if self.last_sample is not None else -self.g) if accel is None else accel
        a_w = R @ (accel - x[BA]) + self.g
        cross = _state_map(R, x[Q_]) @ P[:9, lay.D]
        T2, v2, cov2 = shift_state1(st.T_world_body, st.v_world, gyro - x[BG], a_w, d, st.cov, P[lay.D, lay.D], cross)
        return State(st.t, T2, v2, st.bias, cov2)

    def calibration(self):
        """The CalibEstimate at the latest frame (the prior's before the first)."""
        if not self._raw:
            return self.plan.prior_estimate()
        _, c, Pc = self._raw[-1]
        return self.plan.estimate(c, Pc)

    def calibration_history(self) -> CalibHistory:
        h = CalibHistory()
        raw = self._raw
        if self.layout.mount or not self._fast or len(raw) < 2:
            for t, c, Pc in raw:
                h.append(t, self.plan.estimate(c, Pc), self.T0)
            return h
        # the offset alone: every entry's mount part is the first one's (the given mount), its
        # offset the plan's (applied + delta, or delta itself) -- ~0.2 ms a frame less than one
        # plan.estimate a frame (a test holds it to that loop)
        h.append(raw[0][0], self.plan.estimate(raw[0][1], raw[0][2]), self.T0)
        i = self.plan.layout.i_d
        d = np.array([c[i] for _, c, _ in raw])
        var = np.array([Pc[i, i] for _, _, Pc in raw])
        values = np.repeat(h.values[0][None], len(raw), axis=0)
        sigmas = np.repeat(h.sigmas[0][None], len(raw), axis=0)
        values[:, 6] = (self.plan.applied_imu_offset_s if self.kind == "imu" else 0.0) + d
        sigmas[:, 6] = np.sqrt(var)
        h.t, h.values, h.sigmas = [t for t, _, _ in raw], list(values), list(sigmas)
        return h
