"""gtsam noise models and IMU preintegration parameters from ``frontends.config``.

Conventions: Pose3 tangent [rotation, translation] (right perturbation), so a TagPose covariance
goes into a ``PriorFactorPose3`` as is, and a Twist covariance [omega_body, v_body] times dt²
into a ``BetweenFactorPose3`` on ``Exp(xi dt)``. gtsam's ``imuBias.ConstantBias`` vector is
[accel, gyro]; the project's bias vectors are [gyro, accel] (``State.bias``).

IMU densities are continuous-time (datasheet style); gtsam's preintegration takes their squares
as covariances and discretises them itself (checked: one sample of dt adds sigma_g² dt to the
rotation block and sigma_bg² dt to the bias block).

How to tune (both estimators read the same numbers; both read ``[prior]`` and ``[motion]``):

1. Measurements first. A frontend covariance should match its errors: on a flight with truth the
   raw estimate's mean NEES (the ``vision`` row of ``metrics.json``; 6 for a pose) should be
   near its dof. Too high: raise ``[noise] cov_scale_tagpose`` / ``cov_scale_twist`` (image
   frontends) or the ``vision_*_sigma`` (vision files). Errors that are correlated in time or
   late carry less information than their per-frame sigma says: inflate that sigma until the
   smoother stops following them. dataset1 (offline smoother, RMSE position / rotation /
   velocity; raw 17.6 mm / 1.116 deg / 81.6 mm/s): its vision twist lags Vicon by ~50 ms and is
   time-correlated, its angular rate is noisier (0.2 rad/s) than the pose suggests;
   ``vision_vel_sigma`` 0.05 -> 29 mm/s, 0.1 -> 25.5, 0.2 -> 28; ``vision_omega_sigma`` 0.1 ->
   1.159 deg (worse than raw), 0.2 -> 1.124, 0.3 -> 1.114, 0.4 -> 1.110, 1.0 -> 1.106.
2. Then the motion model. With IMU: the datasheet densities in ``[imu]``, and bias priors
   (``[prior] *_bias_sigma``) that cover the turn-on bias; check the Monte Carlo NEES
   (tests/test_consistency.py): 9 for pose + velocity. Without IMU the motion model is a
   modelling choice, tuned on a flight with truth: ``[motion] accel_sigma`` (white
   acceleration, m/s²/sqrt(Hz)) sets how fast the velocity may change -- dataset1 velocity RMSE
   34 mm/s at 0.05 (too stiff), 25 at 0.1, 25.5 at 0.25, 29 at 0.5, 32 at 1.0, 36 at 2.0, with
   position and rotation nearly unchanged; 0.25 leaves margin for livelier flights.
   ``[motion] alpha_sigma`` (body-rate random walk) and ``[motion] omega_sigma`` (rotation
   jitter) hardly matter there.
3. ``huber_k`` (Mahalanobis threshold on a 6-D pose residual; 4.0 leaves 99 % of consistent
   residuals untouched) only needs changing if outliers are frequent; with frontend covariances
   far off, fix those first (a kernel on an overconfident prior rejects good data).
4. ``relinearize_threshold`` trades online latency for nothing measurable in accuracy here
   (0.01: p99 16-23 ms, re-eliminating ~1000 old states at times; 0.05: p99 ~3 ms; offline
   smoothing converges fully either way).
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from graph.config import Config

I3 = np.eye(3)

# Without IMU the motion model keeps the accelerometer "bias" frozen at zero (so the factor is
# a constant-velocity model): a tight prior and a negligible walk.
FROZEN_ACCEL_BIAS_SIGMA = 1e-3        # m/s²
FROZEN_ACCEL_BIAS_WALK = 1e-3         # m/s³/sqrt(Hz)
POSITION_FLOOR_SIGMA = 1e-4           # m: least position noise of a frame interval (see set_integration_cov)


def pim_params(config: Config, has_imu: bool) -> gtsam.PreintegrationCombinedParams:
    """Preintegration parameters.

    With IMU: gravity ``config.imu.gravity`` along -z (``MakeSharedU``), white-noise densities
    and bias random walks from ``config.imu``.

    Without IMU the same CombinedImuFactor, fed zero "measurements" and no gravity, is exactly
    a kinematic motion model in native code: the velocity is a random walk driven by white
    acceleration (density ``[motion] accel_sigma``), and the "gyro bias" is minus the body
    angular rate (omega = 0 - b_g), itself a random walk driven by white angular acceleration
    (``[motion] alpha_sigma``) -- a constant-velocity, constant-rate model -- with a white
    rotation jitter ``[motion] omega_sigma`` on top. No Python CustomFactor involved.
    """
    if has_imu:
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(config.imu.gravity)
        p.setGyroscopeCovariance(config.imu.gyro_sigma**2 * I3)
        p.setAccelerometerCovariance(config.imu.accel_sigma**2 * I3)
        p.setBiasOmegaCovariance(config.imu.gyro_bias_walk**2 * I3)
        p.setBiasAccCovariance(config.imu.accel_bias_walk**2 * I3)
    else:
        m = config.motion
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(0.0)
        p.setGyroscopeCovariance(m.omega_sigma**2 * I3)
        p.setAccelerometerCovariance(m.accel_sigma**2 * I3)
        p.setBiasOmegaCovariance(m.alpha_sigma**2 * I3)
        p.setBiasAccCovariance(FROZEN_ACCEL_BIAS_WALK**2 * I3)
    set_integration_cov(p, 0.02, None if has_imu else config.motion.accel_sigma)
    return p


def bias_prior_sigmas(config: Config, has_imu: bool) -> np.ndarray:
    """Sigmas of the prior on B(0), in gtsam's order [accel (3), gyro (3)]."""
    if has_imu:
        return np.r_[[config.prior.accel_bias_sigma] * 3, [config.prior.gyro_bias_sigma] * 3]
    return np.r_[[FROZEN_ACCEL_BIAS_SIGMA] * 3, [config.motion.prior_omega_sigma] * 3]


def to_gtsam_bias(b_gyro_accel) -> gtsam.imuBias.ConstantBias:
    b = np.asarray(b_gyro_accel, float)
    return gtsam.imuBias.ConstantBias(b[3:], b[:3])


def pose3(T) -> gtsam.Pose3:
    """gtsam.Pose3 of a 4x4 matrix (the keyword selects that constructor at once: half the cost
    of letting pybind11 try the other four first)."""
    return gtsam.Pose3(mat=np.asarray(T, float))


def from_gtsam_bias(b: gtsam.imuBias.ConstantBias) -> np.ndarray:
    return np.concatenate((b.gyroscope(), b.accelerometer()))


def gaussian(cov) -> gtsam.noiseModel.Gaussian:
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float))


def robust(cov, huber_k: float, kernel=None):
    """Gaussian with a Huber kernel on the Mahalanobis norm of the whole residual (gtsam's Block
    reweighting): weight 1 while ||e||_Sigma <= k. kernel: a ``huber(k)`` to share (it holds
    no state; one per frame would be built for nothing)."""
    return gtsam.noiseModel.Robust.Create(kernel if kernel is not None else huber(huber_k), gaussian(cov))


def huber(k: float):
    return gtsam.noiseModel.mEstimator.Huber.Create(float(k))


def left_jacobian(phi) -> np.ndarray:
    """SO(3) left Jacobian J_l(phi) = integral_0^1 Exp(u phi) du."""
    phi = np.asarray(phi, float)
    th2 = float(phi @ phi)
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if th2 < 1e-12:
        return I3 + 0.5 * K + K @ K / 6.0
    th = np.sqrt(th2)
    return I3 + (1 - np.cos(th)) / th2 * K + (th - np.sin(th)) / (th2 * th) * (K @ K)


def integrate(pim, imu, bias_hat: np.ndarray | None = None) -> None:
    """Add the zero-order-held samples of ``ImuSamples`` to ``pim``.

    gtsam's per-sample update applies the body-frame specific force with the rotation at the
    *start* of the sample (NavState::update); at 50 Hz with one sample per frame that leaves a
    systematic velocity error of ~|omega x f| dt²/2 per frame (~2 mm/s at 1 rad/s of tilt rate).
    A held force f rotating with the body integrates exactly to ``R J_l(omega dt) f dt``, so
    handing gtsam ``J_l(omega dt) f`` makes the velocity increment exact for a held sample (the
    position increment then errs by ~|omega| |f| dt³/12, ~1e-5 m, without accumulating).
    bias_hat: the PIM's bias [gyro, accel] (the correction uses the bias-corrected sample).
    """
    bg = np.zeros(3) if bias_hat is None else bias_hat[:3]
    ba = np.zeros(3) if bias_hat is None else bias_hat[3:]
    for w, a, dt in zip(imu.gyro, imu.accel, imu.dt):
        pim.integrateMeasurement(ba + _left_jacobian_times((w - bg) * dt, a - ba), w, dt)


def _left_jacobian_times(phi, f) -> np.ndarray:
    """``left_jacobian(phi) @ f`` without the matrices, with K^2 = phi phi^T - |phi|^2 I:
    f + c1 (phi x f) + c2 (phi (phi . f) - |phi|^2 f) (one sample per frame: this runs every frame)."""
    p0, p1, p2 = float(phi[0]), float(phi[1]), float(phi[2])
    f0, f1, f2 = float(f[0]), float(f[1]), float(f[2])
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    if th2 < 1e-12:
        c1, c2 = 0.5, 1.0 / 6.0
    else:
        th = math.sqrt(th2)
        c1, c2 = (1.0 - math.cos(th)) / th2, (th - math.sin(th)) / (th2 * th)
    pf = p0 * f0 + p1 * f1 + p2 * f2
    return np.array([f0 + c1 * (p1 * f2 - p2 * f1) + c2 * (p0 * pf - th2 * f0),
                     f1 + c1 * (p2 * f0 - p0 * f2) + c2 * (p1 * pf - th2 * f1),
                     f2 + c1 * (p0 * f1 - p1 * f0) + c2 * (p2 * pf - th2 * f2)])


def set_integration_cov(params, dt: float, accel_sigma: float | None = None) -> None:
    """Integration covariance of the frame interval about to be integrated (gtsam adds it
    times dt to the position block; the PIM's covariance is read when the factor is built, so
    changing the shared parameters between frames is harmless).

    - A floor of POSITION_FLOOR_SIGMA² on the position noise of every interval: the held-sample
      integration itself errs by ~|omega| |f| dt³/12 (~2e-5 m at 50 Hz), and without the floor a
      3 ms interval gives a position information of ~1e11 while a stretch off the mat leaves the
      absolute position at ~1: condition numbers that iSAM2's Cholesky rejects as indeterminate.
    - Without IMU (``accel_sigma``): a held white-acceleration sample makes the position and
      velocity noises perfectly correlated (dt³/4, dt²/2, dt: singular); the continuous
      white-noise-acceleration model has dt³/3 on the position, and the extra sigma² dt³/12
      goes in here too.
    """
    c = POSITION_FLOOR_SIGMA**2 / max(dt, 1e-6)
    if accel_sigma is not None:
        c += accel_sigma**2 * dt**2 / 12.0
    params.setIntegrationCovariance(c * I3)


def integrate_zero(pim, dt: float) -> None:
    """The no-IMU motion model: zero measurements over dt (see ``pim_params``)."""
    pim.integrateMeasurement(np.zeros(3), np.zeros(3), dt)
