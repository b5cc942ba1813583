"""Frames -> factors and initial values: the one graph builder shared by the online,
fixed-lag and batch smoothers, and reading states out of gtsam Values.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from frontends.core.measurements import Frame
from graph.config import Config
from graph.estimators.base import State
from graph.estimators.settings import MIN_DT
from graph.estimators.smoother import models as noise


@dataclass
class _Nav:
    """A state estimate: pose, world velocity, bias [gyro, accel], its 9x9 covariance or None."""

    pose: gtsam.Pose3
    v: np.ndarray
    bias: np.ndarray
    cov: np.ndarray | None = None
    gbias: gtsam.imuBias.ConstantBias | None = None    # the same bias as gtsam's object

    def gtsam_bias(self) -> gtsam.imuBias.ConstantBias:
        if self.gbias is None:
            self.gbias = noise.to_gtsam_bias(self.bias)
        return self.gbias

    def state(self, t: float, has_imu: bool) -> State:
        return State(t, self.pose.matrix(), np.asarray(self.v, float).copy(),
                     self.bias.copy() if has_imu else None, self.cov)


class _Builder:
    """Turns frames into factors and initial values (shared by the online, fixed-lag and batch
    smoothers, so all of them build the very same graph)."""

    def __init__(self, config: Config, has_imu: bool):
        self.config, self.has_imu = config, has_imu
        s = config.smoother
        self.params = noise.pim_params(config, has_imu)
        self.pim = gtsam.PreintegratedCombinedMeasurements(self.params)
        # an interval with a hold longer than [motion] max_gap_s: its motion unmeasured
        self.gap_params = noise.pim_params(config, has_imu, gap=True)
        self.gap_pim = gtsam.PreintegratedCombinedMeasurements(self.gap_params)
        self.max_gap_s = config.motion.max_gap_s
        self.gaps = 0                      # intervals treated as unmeasured
        self.huber_k = s.huber_k
        self._huber = noise.huber(s.huber_k)
        self._dt_cov = None                # the interval the PIM's integration covariance is set for
        self.use_twist = s.use_twist
        pr = config.prior
        self.prior_pose = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[pr.rot_sigma] * 3, [pr.pos_sigma] * 3])
        self.prior_vel_sigma = pr.vel_sigma
        self.prior_bias = gtsam.noiseModel.Diagonal.Sigmas(noise.bias_prior_sigmas(config, has_imu))
        self.last_sample = None  # (gyro, accel) of the last IMU sample: held over IMU gaps
        self.imu_gaps = 0

    def first(self, frame: Frame):
        """Priors and measurements of the first state; None when the frame has no tag pose."""
        if frame.tag_pose is None:
            return None
        pose = noise.pose3(frame.tag_pose.T_world_body)
        R = pose.rotation().matrix()
        bias = np.zeros(6)
        if frame.twist is not None:
            v = R @ frame.twist.v_body
            cov_v = R @ frame.twist.cov[3:, 3:] @ R.T + 1e-6 * np.eye(3)
            if not self.has_imu:
                bias[:3] = -frame.twist.omega_body  # no IMU: the "gyro bias" is minus the body rate
        else:
            v, cov_v = np.zeros(3), self.prior_vel_sigma**2 * np.eye(3)
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(X(0), pose, self.prior_pose))
        g.add(gtsam.PriorFactorVector(V(0), v, noise.gaussian(cov_v)))
        g.add(gtsam.PriorFactorConstantBias(B(0), noise.to_gtsam_bias(bias), self.prior_bias))
        self._measurements(g, 0, frame, dt=None)
        vals = _nav_values(0, pose, v, noise.to_gtsam_bias(bias))
        if frame.imu is not None and frame.imu.gyro.size:
            self.last_sample = (frame.imu.gyro[-1], frame.imu.accel[-1])
        return g, vals, _Nav(pose, v, bias)

    def next(self, i: int, frame: Frame, t_prev: float, prev: _Nav, init_from_tag: bool = False):
        """Factors linking state i-1 (estimate ``prev``) to the new state i, and i's initial value."""
        dt = max(frame.t - t_prev, MIN_DT)
        gap = _longest_hold(frame, t_prev, dt, self.has_imu) > self.max_gap_s
        pim = self.gap_pim if gap else self.pim
        gbias = prev.gtsam_bias()
        pim.resetIntegrationAndSetBias(gbias)
        if gap:
            self.gaps += 1
            noise.set_integration_cov(self.gap_params, dt, None if self.has_imu else self.config.motion.gap_accel_sigma)
            self._dt_cov = None
        elif self._dt_cov is None or abs(dt - self._dt_cov) > 1e-9 * dt:   # a steady camera's frames share it
            noise.set_integration_cov(self.params, dt, None if self.has_imu else self.config.motion.accel_sigma)
            self._dt_cov = dt
        self._active = pim
        if self.has_imu:
            self._integrate_imu(frame, t_prev, dt, prev.bias)
        else:
            noise.integrate_zero(pim, dt)
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.CombinedImuFactor(X(i - 1), V(i - 1), X(i), V(i), B(i - 1), B(i), pim))
        self._measurements(g, i, frame, dt)
        pred = pim.predict(gtsam.NavState(prev.pose, prev.v), gbias)
        pose, v = pred.pose(), pred.velocity()
        if (init_from_tag or gap) and frame.tag_pose is not None:
            # Batch initialisation (and after a gap): anchor each guess on its own tag pose so
            # dead reckoning cannot drift; velocity from the twist where there is one.
            pose = noise.pose3(frame.tag_pose.T_world_body)
            if frame.twist is not None:
                v = pose.rotation().matrix() @ frame.twist.v_body
        return g, _nav_values(i, pose, v, gbias), _Nav(pose, np.asarray(v, float), prev.bias.copy(), gbias=gbias)

    def _measurements(self, g, i: int, frame: Frame, dt):
        tp = frame.tag_pose
        if tp is not None:
            g.add(gtsam.PriorFactorPose3(X(i), noise.pose3(tp.T_world_body),
                                         noise.robust(tp.cov, self.huber_k, self._huber)))
        tw = frame.twist
        if tw is not None and dt is not None and self.use_twist:
            # The body twist held over the frame interval: T_i = T_{i-1} Exp(xi dt); the
            # tangent noise is dt * (twist noise), order [omega, v] = Pose3's [rot, trans].
            xi = np.concatenate((tw.omega_body, tw.v_body)) * dt
            g.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3.Expmap(xi), noise.gaussian(tw.cov * dt**2)))

    def _integrate_imu(self, frame: Frame, t_prev: float, dt: float, bias: np.ndarray):
        """Integrate the samples covering [t_prev, t); a gap (missing samples) is bridged by
        holding the last sample, counted in ``imu_gaps``."""
        imu = frame.imu
        covered = 0.0
        if imu is not None:
            lead = imu.t0 - t_prev
            if lead > 1e-9 and self.last_sample is not None:
                self._hold(lead, bias)
                covered += lead
            noise.integrate(self._active, imu, bias)
            covered += imu.t1 - imu.t0
            self.last_sample = (imu.gyro[-1], imu.accel[-1])
        rest = dt - covered
        if rest > 1e-9:
            self.imu_gaps += 1
            if self.last_sample is None:  # nothing to hold yet: assume hover
                self.last_sample = (np.zeros(3), np.array([0.0, 0.0, self.config.imu.gravity]))
            self._hold(rest, bias)

    def _hold(self, dt: float, bias):
        from frontends.core.measurements import ImuSamples
        w, a = self.last_sample
        noise.integrate(self._active, ImuSamples(0.0, dt, [0.0], w[None], a[None]), bias)


def _longest_hold(frame: Frame, t_prev: float, dt: float, has_imu: bool) -> float:
    """The longest stretch of [t_prev, t) without a motion measurement: the longest IMU sample
    hold, the lead before the first sample and the rest after the last; without IMU the interval."""
    imu = frame.imu
    if not has_imu:
        return dt
    if imu is None:
        return dt
    return max(float(imu.dt.max()), imu.t0 - t_prev, (t_prev + dt) - imu.t1)


def _nav_values(i: int, pose, v, gbias) -> gtsam.Values:
    """Values of X(i), V(i), B(i). The keywords pick the overload of Values.insert directly:
    pybind11 otherwise tries the ~40 overloads before ConstantBias's one by one (~40 us a
    frame, measured)."""
    vals = gtsam.Values()
    vals.insert(X(i), pose3=pose)
    vals.insert(V(i), vector=v)
    vals.insert(B(i), constant_bias=gbias)
    return vals


def _joint_cov(marg, i: int) -> np.ndarray:
    """9x9 [rot, pos, vel] of X(i), V(i) from an object with jointMarginalCovariance (the
    JointMarginal's full matrix is in the order of the keys asked for: tests/flights/test_smoother.py),
    made exactly symmetric."""
    C = marg.jointMarginalCovariance([X(i), V(i)]).fullMatrix()
    C += C.T
    C *= 0.5
    return C


def _try_joint_cov(marg, i: int) -> np.ndarray | None:
    """``_joint_cov``, or None where gtsam cannot give it (an ill-conditioned system)."""
    try:
        return _joint_cov(marg, i)
    except RuntimeError:
        return None


def _state_at(values, i: int, t: float, has_imu: bool, cov=None) -> State:
    """Frame i's X/V/B out of a gtsam Values as a State."""
    bias = noise.from_gtsam_bias(values.atConstantBias(B(i))) if has_imu else None
    return State(t, values.atPose3(X(i)).matrix(), np.asarray(values.atVector(V(i)), float), bias, cov)


def batch_graph(frames, config: Config, has_imu: bool = True, progress=None, builder=None):
    """The whole flight's factor graph and initial values, as the online smoother would build
    it frame by frame: ``(graph, initial, key, n)`` with ``key[row]`` the state index of each
    frame (-1 before the first tag pose) and n states. builder: the factors' builder (default
    ``factors._Builder(config, has_imu)``; the calibrated smoother passes its recording one). progress: ``progress(stage, done,
    total)`` every 64 frames (``graph.app.progress``)."""
    b = _Builder(config, has_imu) if builder is None else builder
    graph, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    key = np.full(len(frames), -1)
    n, prev, t_prev = 0, None, None
    for row, f in enumerate(frames):
        built = b.first(f) if n == 0 else b.next(n, f, t_prev, prev, init_from_tag=True)
        if built is None:
            continue
        g, vals, prev = built
        graph.push_back(g)
        init.insert(vals)
        key[row], t_prev, n = n, f.t, n + 1
        if progress is not None and row % 64 == 63:
            progress("offline graph", row + 1, len(frames))
    if progress is not None:
        progress("offline graph", len(frames), len(frames))
    return graph, init, key, n
