"""The classic 15-state EKF of the course's Project 1, fed the same Frames as the smoother. numpy only.

State ``x = [p (3), q (3), v (3), b_g (3), b_a (3)]``: position of the body in the world (m),
ZYX Euler angles ``q = [roll, pitch, yaw]`` of ``R_world_body = Rz(yaw) Ry(pitch) Rx(roll)``,
world velocity (m/s), gyro bias (rad/s), accelerometer bias (m/s²).

Process model (continuous, the course's): ``p' = v``, ``q' = G(q)^-1 (omega_m - b_g)`` (the body
rate ``omega = G(q) q'``), ``v' = R(q) (a_m - b_a) + g``, biases random walks. The mean is
propagated exactly for a zero-order-held IMU sample (``R <- R Exp(omega dt)``, ``v <- v +
R J_l(omega dt) f dt + g dt``: the same integration as the smoother's preintegration, so both see
the same model), the covariance with ``F = I + A dt`` (A the analytic Jacobian of the continuous
model, checked numerically in the tests) and the held-sample noise ``Q`` (the white densities
squared over dt, the bias walks times dt; the very discretisation gtsam's preintegration uses).

Without IMU (``has_imu=False``) the same filter runs as a constant-velocity, constant-rate model:
no gravity, zero "measurements", the velocity driven by white acceleration
(``[motion] accel_sigma``) and the gyro-bias slot holding minus the body rate (omega =
0 - b_g), a random walk driven by white angular acceleration (``[motion] alpha_sigma``), plus
rotation jitter ``[motion] omega_sigma``; the accelerometer-bias slot stays frozen at zero.
This is the smoother's no-IMU motion model, state for state.

Measurements:
- tag pose (filter1): ``z = [p, q]``, linear; the angle residual wrapped to (-pi, pi]; its
  covariance converted from the TagPose's right perturbation [dphi_body, dp_body] with
  ``dp_world = R dp_body`` and ``dq = G(q)^-1 dphi_body``;
- twist: ``h(x) = R(q)^T v`` (body velocity, nonlinear, analytic Jacobian) and, with
  ``ekf.use_twist_omega``, the body rate ``omega_m - b_g`` (with IMU; the gyro sample's own white
  noise added to R: the twist's rate then mostly informs the gyro bias) or ``-b_g`` (no IMU).
  A twist averaged over [t0, t1] is the velocity at its midpoint: ``h = Exp(w tau) R^T (v - a
  tau)`` with tau = t - t_mid and the last hold's rate w and acceleration a (without this a
  noiseless flight at 1 m/s² is off by ~1 cm/s and 3 mm). Filter2 uses the twist only: the
  position is dead-reckoned from the first tag pose.
One stacked update per frame (pose, then twist), Joseph form (stays symmetric positive
semi-definite under round-off and for any gain). ``last_innovation`` / ``last_nis`` /
``last_update`` expose it; ``nis`` keeps each part's NIS per kind (the twist's given the pose,
as a sequential update would see it). Optional chi-square gating (``ekf.gate_chi2_p``) rejects a
part whose NIS exceeds the (1 - p) quantile; after ``ekf.gate_reinit_after`` consecutive
rejections of a kind the filter re-initialises that part from the measurement, so it can never
lock itself out.

Speed: the step builds its small matrices in scalar Python from one set of sines and cosines
and touches numpy about twenty times (0.12-0.19 ms here); the numpy functions below are the
reference the tests hold the fast path to.
"""
from __future__ import annotations

import math
import time

import numpy as np

from frontends.core.geometry import mm9 as _mm
from frontends.core.geometry import mv9 as _mv
from frontends.core.geometry import rodrigues9 as _rodrigues
from frontends.core.measurements import Frame
from graph.config import Config
from graph.estimators.base import State, TrajectoryEstimate
from graph.estimators.ekf.model import (
    _F_IDX,
    _HTW3_IDX,
    _HTW_IDX,
    _M_IDX,
    _R9,
    BA,
    BG,
    I3,
    P_,
    Q_,
    V_,
    R_euler,
    _euler9,
    _Gi9,
    _trig,
    _wrap1,
    euler_R,
    pose_meas_cov,
    process_noise_basis,
    state_cov9,
)
from graph.estimators.ekf.update import UpdateMixin
from graph.estimators.settings import (
    FROZEN_ACCEL_BIAS_SIGMA,
    FROZEN_ACCEL_BIAS_WALK,
    MIN_DT,
)


def _chi2_ppf(p_tail: float, dof: int) -> float:
    from graph.evaluation.stats import chi2_ppf
    return float(chi2_ppf(1.0 - p_tail, dof))


class Ekf(UpdateMixin):
    """``Ekf(config, calib=None, has_imu=True)``; ``add(frame)``, ``estimate()``, ``trajectory()``.

    Per frame: propagate over the frame's IMU samples (or the motion model), then one stacked
    update with the frame's tag pose (filter1) and twist. ``last_innovation`` / ``last_nis`` /
    ``last_update`` describe that update (``last_update`` names its parts, e.g. "pose+twist");
    with ``track_nis = True`` ``nis`` keeps each part's NIS per kind: the pose's own, the twist's
    given the pose (as in a sequential update); the gate tests these. ``stats``: per-frame ``latency_s``, ``rejected`` updates per kind,
    ``reinit``, ``imu_gaps``, ``frames``, ``waiting`` (frames before the first tag pose).
    """

    def __init__(self, config: Config | None = None, calib=None, has_imu: bool = True, name: str | None = None,
                 track_nis: bool = False):
        self.config = config or Config()
        self.calib = calib  # twists arrive in the body frame (the frontends apply the extrinsics)
        self.has_imu = has_imu
        e = self.config.ekf
        self.variant = e.variant
        self.name = name or ("ekf" if e.variant == "filter1" else "ekf_twist")
        self.use_twist = e.use_twist or e.variant == "filter2"
        self.use_twist_omega = e.use_twist_omega
        self.track_nis = track_nis  # True: keep each part's NIS per kind in ``nis`` (a few us a step)
        imu = self.config.imu
        if has_imu:
            self.g = np.array([0.0, 0.0, -imu.gravity])
            self.sig = (imu.gyro_sigma, imu.accel_sigma, imu.gyro_bias_walk, imu.accel_bias_walk)
        else:
            self.g = np.zeros(3)
            m = self.config.motion
            self.sig = (m.omega_sigma, m.accel_sigma, m.alpha_sigma,
                        FROZEN_ACCEL_BIAS_WALK)
        self.gate = {}
        if e.gate_chi2_p > 0:
            self.gate = {"pose": _chi2_ppf(e.gate_chi2_p, 6),
                         "twist": _chi2_ppf(e.gate_chi2_p, 6 if self.use_twist_omega else 3)}
        self.x = np.zeros(15)
        self.P = np.eye(15)
        self.t = None
        self.last_sample = None  # (gyro, accel) of the last IMU sample, held over gaps
        self.last_hold = 0.0     # s: hold time of last_sample
        self.last_innovation = None
        self.last_nis = float("nan")
        self.last_update = None
        self.nis = {"pose": [], "twist": []}
        self._run = {"pose": 0, "twist": 0}
        self._t: list[float] = []
        self._states: list[State | None] = []
        self._blind = False       # a gap (hold > [motion] max_gap_s) since the last tag pose
        self.stats = {"latency_s": [], "rejected": {"pose": 0, "twist": 0}, "reinit": 0, "imu_gaps": 0, "gaps": 0,
                      "restarts": 0,
                      "frames": 0, "waiting": 0}
        # Constants of the hot path.
        self._I15 = np.eye(15)
        self._F0, self._F_idx = self._I15, _F_IDX   # F's identity and where A dt goes (n x n: ekf.calibrated)
        self._H_pose = np.eye(6, 15)  # z = [p, q] picks the first six states (never written to)
        self._M0 = np.zeros((6, 6))
        self._masks = {}
        self._stacks = {}
        self._Htw3 = np.zeros((3, 15))
        self._Htw6 = np.zeros((6, 15))
        self._Htw6[0, 9] = self._Htw6[1, 10] = self._Htw6[2, 11] = -1.0
        self._zero3 = np.zeros(3)
        sg, sa, sbg, sba = self.sig
        self._q_idx, self._q_basis = process_noise_basis(self.sig, has_imu)
        # a hold longer than [motion] max_gap_s: its motion unmeasured (white acceleration and
        # rotation of the gap densities on top of the hold's own noise)
        mo = self.config.motion
        self.max_gap_s, self._gap_sg2 = mo.max_gap_s, mo.gap_omega_sigma**2
        self._qg_idx, self._qg_basis = process_noise_basis((mo.gap_omega_sigma, mo.gap_accel_sigma, 0.0, 0.0), False)
        self._g3 = tuple(self.g.tolist())
        self._gyro_R = np.zeros((6, 6))
        self._gyro_R[:3, :3] = sg**2 * I3

    # --- interface ------------------------------------------------------------------------
    def add(self, frame: Frame) -> None:
        t0 = time.perf_counter()
        self.stats["frames"] += 1
        self._t.append(float(frame.t))
        if self.t is None:
            if frame.tag_pose is None:
                self._states.append(None)
                self.stats["waiting"] += 1
                return
            self._initialise(frame)
        else:
            segments = self._segments(frame)
            self._blind |= any(seg[2] > self.max_gap_s for seg in segments)
            w_last, a_last = self._propagate(segments)
            self.t = float(frame.t)
            if self._blind:
                # after a gap the attitude may be off by radians: a stacked update would linearise
                # the twist there. Start again at the next tag pose (biases kept); until then
                # only the honest, grown covariance.
                if frame.tag_pose is not None:
                    self._restart(frame)
                self.stats["latency_s"].append(time.perf_counter() - t0)
                self._states.append((float(frame.t), self.x.copy(), self.P.copy()))
                return
            parts = self._parts(frame, w_last, a_last)
            if parts:
                self._update(parts, frame)
        self.stats["latency_s"].append(time.perf_counter() - t0)
        # kept raw, converted to States when asked for (the conversion is output, not filtering)
        self._states.append((float(frame.t), self.x.copy(), self.P.copy()))

    def estimate(self) -> State | None:
        if not self._states or self._states[-1] is None:
            return None
        s = self._states[-1]
        return s if isinstance(s, State) else self._state(*s)

    def trajectory(self) -> TrajectoryEstimate:
        states = [None if s is None else s if isinstance(s, State) else self._state(*s) for s in self._states]
        self._states = states
        return TrajectoryEstimate.from_states(self.name, self._t, states)

    # --- internals ------------------------------------------------------------------------
    def _state(self, t: float, x=None, P=None) -> State:
        x = self.x if x is None else x
        P = self.P if P is None else P
        T = np.eye(4)
        T[:3, :3] = euler_R(x[Q_])
        T[:3, 3] = x[P_]
        bias = np.concatenate([x[BG], x[BA]]) if self.has_imu else None
        return State(t, T, x[V_].copy(), bias, state_cov9(x, P))

    def _initialise(self, frame: Frame, keep: bool = False) -> None:
        """Attitude and position from the tag pose (its covariance converted), velocity from
        the twist rotated into the world (else zero, ``[prior] vel_sigma``), biases zero with
        their priors. keep=True (re-initialisation) keeps velocity and biases."""
        pr = self.config.prior
        tp = frame.tag_pose
        R = tp.T_world_body[:3, :3]
        q = R_euler(R)
        x_old, P_old = self.x.copy(), self.P.copy()
        self.x = np.zeros(15)
        self.P = np.zeros((15, 15))
        self.x[P_] = tp.T_world_body[:3, 3]
        self.x[Q_] = q
        self.P[:6, :6] = pose_meas_cov(R, q, tp.cov)
        if keep:
            self.x[6:] = x_old[6:]
            self.P[6:, 6:] = P_old[6:, 6:]
        else:
            tw = frame.twist
            if tw is not None:
                self.x[V_] = R @ tw.v_body
                self.P[V_, V_] = R @ tw.cov[3:, 3:] @ R.T
            else:
                self.P[V_, V_] = pr.vel_sigma**2 * I3
            if self.has_imu:
                self.P[BG, BG] = pr.gyro_bias_sigma**2 * I3
                self.P[BA, BA] = pr.accel_bias_sigma**2 * I3
            else:
                if tw is not None:  # no IMU: the gyro-bias slot is minus the body rate
                    self.x[BG] = -tw.omega_body
                    self.P[BG, BG] = tw.cov[:3, :3]
                else:
                    self.P[BG, BG] = self.config.motion.prior_omega_sigma**2 * I3
                self.P[BA, BA] = FROZEN_ACCEL_BIAS_SIGMA**2 * I3
        self.t = float(frame.t)
        if frame.imu is not None and not keep:
            self.last_sample = (frame.imu.gyro[-1], frame.imu.accel[-1])

    def _restart(self, frame: Frame) -> None:
        """After a gap: pose from the tag pose, velocity from the twist (else the propagated one
        with its grown covariance), the biases (or, without IMU, the body rate) kept; the
        cross-covariances of the old state dropped."""
        x_old, P_old = self.x.copy(), self.P.copy()
        self._initialise(frame)
        tw = frame.twist
        if tw is None:
            self.x[V_], self.P[V_, V_] = x_old[V_], P_old[V_, V_]
        if self.has_imu or tw is None:
            self.x[9:], self.P[9:, 9:] = x_old[9:], P_old[9:, 9:]
        self._blind = False
        self.stats["restarts"] += 1

    def _segments(self, frame: Frame):
        """(gyro, accel, dt) holds covering [self.t, frame.t); gaps bridged by the last sample."""
        t_prev, t_now = self.t, float(frame.t)
        if not self.has_imu:
            return [(self._zero3, self._zero3, max(t_now - t_prev, MIN_DT))]
        out = []
        covered = 0.0
        imu = frame.imu
        if imu is not None:
            lead = imu.t0 - t_prev
            if lead > 1e-9 and self.last_sample is not None:
                out.append((*self.last_sample, lead))
                covered += lead
            if imu.t.size == 1:
                if lead <= 1e-9 and abs(imu.t1 - t_now) <= 1e-9:  # the usual case: one sample, no gap
                    self.last_sample = (imu.gyro[0], imu.accel[0])
                    self.last_hold = imu.t1 - imu.t0
                    return [(imu.gyro[0], imu.accel[0], self.last_hold)]
                out.append((imu.gyro[0], imu.accel[0], imu.t1 - imu.t0))
            else:
                out.extend(zip(imu.gyro, imu.accel, imu.dt))
            covered += imu.t1 - imu.t0
            self.last_sample = (imu.gyro[-1], imu.accel[-1])
        rest = (t_now - t_prev) - covered
        if rest > 1e-9 or not out:
            self.stats["imu_gaps"] += 1
            if self.last_sample is None:  # nothing to hold yet: assume hover
                self.last_sample = (self._zero3, -self.g)
            out.append((*self.last_sample, max(rest, MIN_DT)))
        self.last_hold = out[-1][2]
        return out

    def _propagate(self, segments):
        """Propagate over the held samples; returns the last hold's bias-corrected body rate
        and world acceleration (for the twist's midpoint model), as float triples."""
        sg2 = self.sig[0] ** 2
        gx, gy, gz = self._g3
        x, P = self.x, self.P
        w = a_w = (0.0, 0.0, 0.0)
        total = sum(seg[2] for seg in segments)
        for gyro, accel, dt in segments:
            xs = x.tolist()
            F, (cp, tp, R, w, f) = self._transition_f(xs, gyro.tolist(), accel.tolist(), dt)
            P = self._covariance_step(P, F)
            # Process noise in one scatter: the white densities and walks (dt, dt², dt³ terms),
            # the attitude block sg² dt G^-1 G^-T = sg² dt [[1 + tan²p, 0, tan p / cos p],
            # [0, 1, 0], [tan p / cos p, 0, 1 / cos² p]] (pitch only), and the position floor.
            c = sg2 * dt
            P.flat[self._q_idx] += self._q_basis.dot((dt, dt * dt, dt * dt * dt, c * (1.0 + tp * tp), c * tp / cp,
                                                      c, c / (cp * cp), dt / total))
            if dt > self.max_gap_s:              # unmeasured motion: the covariance says so
                self.stats["gaps"] += 1
                c = self._gap_sg2 * dt
                P.flat[self._qg_idx] += self._qg_basis @ (dt, dt * dt, dt * dt * dt, c * (1.0 + tp * tp), c * tp / cp,
                                                          c, c / (cp * cp), 0.0)
            # Mean: exact for the held sample (the smoother's preintegration does the same).
            E, Jl = _rodrigues(w[0] * dt, w[1] * dt, w[2] * dt, True)
            ax, ay, az = _mv(R, *_mv(Jl, *f))
            ax, ay, az = ax + gx, ay + gy, az + gz
            h = 0.5 * dt * dt
            px, py, pz, _, _, _, vx, vy, vz = xs[:9]
            x[:9] = (px + vx * dt + h * ax, py + vy * dt + h * ay, pz + vz * dt + h * az,
                     *_euler9(_mm(R, E)), vx + ax * dt, vy + ay * dt, vz + az * dt)
            a_w = (ax, ay, az)
        self.P = P
        return w, a_w

    @staticmethod
    def _covariance_step(P, F):
        """F P F^T (a layout with more blocks than the 15 of the core: ``ekf.calibrated``)."""
        return F.dot(P).dot(F.T)

    def _transition_f(self, xs, gyro, accel, dt: float):
        """F = I + A dt (A = A_continuous at the start of the hold), and the kinematics the
        mean step reuses: (cos pitch, tan pitch, R, bias-corrected rate, bias-corrected force)."""
        cr, sr, cp, sp, cy, sy = _trig(xs[3], xs[4], xs[5])
        R = _R9(cr, sr, cp, sp, cy, sy)
        tp = sp / cp
        w0, w1, w2 = gyro[0] - xs[9], gyro[1] - xs[10], gyro[2] - xs[11]
        f0, f1, f2 = accel[0] - xs[12], accel[1] - xs[13], accel[2] - xs[14]
        a = sr * w1 + cr * w2
        b = cr * w1 - sr * w2
        # d(R f)/dq = [R (e_x x f), (Rz e_y) x (R f), e_z x (R f)]
        u0, u1, u2 = _mv(R, 0.0, -f2, f1)
        rx, ry, rz = _mv(R, f0, f1, f2)
        m = -dt
        F = self._F0.copy()
        F.flat[self._F_idx] = (
            # I + dt d(G^-1 w)/dq (columns roll, pitch, yaw)
            1.0 + dt * b * tp, dt * a / (cp * cp), 0.0, -dt * a, 1.0, 0.0, dt * b / cp, dt * a * tp / cp, 1.0,
            # -dt G^-1 (gyro bias)
            m, m * sr * tp, m * cr * tp, 0.0, m * cr, -m * sr, 0.0, m * sr / cp, m * cr / cp,
            # dt d(R f)/dq
            dt * u0, dt * cy * rz, -dt * ry, dt * u1, dt * sy * rz, dt * rx, dt * u2, dt * (-sy * ry - cy * rx), 0.0,
            # -dt R (accelerometer bias)
            m * R[0], m * R[1], m * R[2], m * R[3], m * R[4], m * R[5], m * R[6], m * R[7], m * R[8],
            # dt (velocity into position)
            dt, dt, dt)
        return F, (cp, tp, R, (w0, w1, w2), (f0, f1, f2))

    def _transition(self, x, gyro, accel, dt: float) -> np.ndarray:
        """F of a hold (for the tests: the hot path's F against I + A_continuous dt)."""
        return self._transition_f(np.asarray(x, float).tolist(), [float(g) for g in gyro], [float(a) for a in accel], dt)[0]

    def _parts(self, frame: Frame, w_last, a_last) -> list:
        """The frame's measurement parts (pose first, then twist) for ``_update``."""
        parts = []
        if self.variant == "filter1" and frame.tag_pose is not None:
            parts.append(self._pose_part(frame.tag_pose))
        tw = frame.twist if self.use_twist else None
        if tw is not None:
            # A twist averaged over [t0, t1] is the body velocity at the interval's midpoint
            # (to O(dt²); at 1 m/s² it differs from the end-point velocity by ~1 cm/s): its
            # model maps the state back by tau = t - t_mid along the last held sample.
            parts.append(self._twist_part(tw, max(0.0, self.t - 0.5 * (tw.t0 + tw.t1)), w_last, a_last))
        return parts

    def _pose_part(self, tp):
        """(kind, residual, H, R): z = [p, q], linear; angle residual wrapped; R converted from
        the TagPose's right perturbation (pose_meas_cov, in scalar form)."""
        T = tp.T_world_body.tolist()
        Rm9 = (*T[0][:3], *T[1][:3], *T[2][:3])
        qm = _euler9(Rm9)
        xs = self.x[:6].tolist()
        r = np.array([T[0][3] - xs[0], T[1][3] - xs[1], T[2][3] - xs[2],
                      _wrap1(qm[0] - xs[3]), _wrap1(qm[1] - xs[4]), _wrap1(qm[2] - xs[5])])
        cr, sr, cp, sp = math.cos(qm[0]), math.sin(qm[0]), math.cos(qm[1]), math.sin(qm[1])
        M = self._M0.copy()
        M.flat[_M_IDX] = (*Rm9, *_Gi9(cr, sr, cp, sp))   # dp_world = R dp_body, dq = G^-1 dphi
        return "pose", r, self._H_pose, M.dot(tp.cov).dot(M.T), tp

    def _twist_part(self, tw, tau: float, w_last, a_last):
        """(kind, residual, H, R) of a body twist at t - tau:
        h(x) = Exp(w tau) R^T (v - a tau) (w, a: the last hold's rate and world acceleration,
        held fixed in the Jacobian: O(tau) terms), and the body rate omega_m - b_g (no IMU: -b_g)."""
        xs = self.x.tolist()
        cr, sr, cp, sp, cy, sy = _trig(xs[3], xs[4], xs[5])
        R = _R9(cr, sr, cp, sp, cy, sy)
        vx, vy, vz = xs[6:9]
        Rt = (R[0], R[3], R[6], R[1], R[4], R[7], R[2], R[5], R[8])
        if tau > 0:
            vx, vy, vz = vx - a_last[0] * tau, vy - a_last[1] * tau, vz - a_last[2] * tau
            E = _rodrigues(w_last[0] * tau, w_last[1] * tau, w_last[2] * tau, False)[0]
            Mt = _mm(E, Rt)                                # E R^T
            e0, e1, e2 = E[0], E[3], E[6]                  # E e_x
        else:
            Mt, (e0, e1, e2) = Rt, (1.0, 0.0, 0.0)
        hv = _mv(Mt, vx, vy, vz)                           # E R^T v
        # d(E R^T v)/dq = E [(R^T v) x e_x, R^T (v x Rz e_y), R^T (v x e_z)]; E (a x b) = Ea x Eb
        c1 = (hv[1] * e2 - hv[2] * e1, hv[2] * e0 - hv[0] * e2, hv[0] * e1 - hv[1] * e0)
        c2 = _mv(Mt, -vz * cy, -vz * sy, vx * cy + vy * sy)
        c3 = _mv(Mt, vy, -vx, 0.0)
        Hvals = (c1[0], c2[0], c3[0], c1[1], c2[1], c3[1], c1[2], c2[2], c3[2], *Mt)
        ov = tw.v_body.tolist()
        if not self.use_twist_omega:
            H = self._Htw3.copy()
            H.flat[_HTW3_IDX] = Hvals
            r = np.array([ov[0] - hv[0], ov[1] - hv[1], ov[2] - hv[2]])
            return "twist", r, H, tw.cov[3:, 3:], tw
        H = self._Htw6.copy()          # rows 0-2: d(-b_g) = -I on the gyro bias
        H.flat[_HTW_IDX] = Hvals
        ow = tw.omega_body.tolist()
        if self.has_imu:
            g0, g1, g2 = self.last_sample[0].tolist()
            hw = (g0 - xs[9], g1 - xs[10], g2 - xs[11])
            Rm = tw.cov + self._gyro_R * (1.0 / max(self.last_hold, MIN_DT))  # + the gyro sample's noise
        else:
            hw = (-xs[9], -xs[10], -xs[11])
            Rm = tw.cov
        r = np.array([ow[0] - hw[0], ow[1] - hw[1], ow[2] - hw[2], ov[0] - hv[0], ov[1] - hv[1], ov[2] - hv[2]])
        return "twist", r, H, Rm, tw
