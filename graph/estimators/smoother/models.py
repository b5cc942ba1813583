"""gtsam noise models and IMU preintegration parameters from ``frontends.config``.

Conventions: Pose3 tangent [rotation, translation] (right perturbation), so a TagPose covariance
goes into a ``PriorFactorPose3`` as is, and a Twist covariance [omega_body, v_body] times dt²
into a ``BetweenFactorPose3`` on ``Exp(xi dt)``. gtsam's ``imuBias.ConstantBias`` vector is
[accel, gyro]; the project's bias vectors are [gyro, accel] (``State.bias``).

IMU densities are continuous-time (datasheet style); gtsam's preintegration takes their squares
as covariances and discretises them itself (checked: one sample of dt adds sigma_g² dt to the
rotation block and sigma_bg² dt to the bias block).

How to tune them, with the figures measured on the real flight: docs/tuning.md.
"""
from __future__ import annotations

import gtsam
import numpy as np

from frontends.core.geometry import mv9, rodrigues9
from graph.config import Config
from graph.estimators.settings import (
    FROZEN_ACCEL_BIAS_SIGMA,
    FROZEN_ACCEL_BIAS_WALK,
    POSITION_FLOOR_SIGMA,
)

I3 = np.eye(3)

# Without IMU the motion model keeps the accelerometer "bias" frozen at zero (so the factor is
# a constant-velocity model): a tight prior and a negligible walk.


def pim_params(config: Config, has_imu: bool, gap: bool = False) -> gtsam.PreintegrationCombinedParams:
    """Preintegration parameters (``gap``: for an interval with a hold longer than ``[motion]
    max_gap_s``, whose motion is unmeasured: white acceleration and rotation of the ``gap_*``
    densities instead of the IMU's or the motion model's).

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
    if gap:
        p.setGyroscopeCovariance(config.motion.gap_omega_sigma**2 * I3)
        p.setAccelerometerCovariance(config.motion.gap_accel_sigma**2 * I3)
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
    """``so3_left_jacobian(phi) @ f`` in scalar form (one sample per frame: this runs every frame)."""
    J = rodrigues9(float(phi[0]), float(phi[1]), float(phi[2]), True)[1]
    return np.array(mv9(J, float(f[0]), float(f[1]), float(f[2])))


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
