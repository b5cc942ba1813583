"""Settings of the estimators. Both estimators read ``[prior]`` (the first state) and
``[motion]`` (the model without IMU) from one place, so a fair comparison needs no care; each has
its own section for what only it does. Sigmas are 1-sigma, SI units.
"""
from __future__ import annotations

from dataclasses import dataclass

from frontends.core.settings import setting

# Constants of the models both estimators share (fixed: not settings).
MIN_DT = 1e-4                  # s: a frame interval shorter than this (duplicate stamps) counts as this
FROZEN_ACCEL_BIAS_SIGMA = 1e-3  # m/s²: without IMU the accelerometer-bias slot is held at zero ...
FROZEN_ACCEL_BIAS_WALK = 1e-3   # m/s³/sqrt(Hz): ... by a tight prior and a negligible walk
POSITION_FLOOR_SIGMA = 1e-4     # m: least position noise of a frame interval (smoother.models.set_integration_cov)


@dataclass
class PriorSettings:
    """The prior on the first state (the smoother's X(0), V(0), B(0); the EKF's initial P). The
    pose comes from the first tag pose: the smoother puts these loose sigmas on it, the EKF takes
    the tag pose's own covariance. The velocity: from the first twist where there is one."""
    rot_sigma: float = setting(0.05, 0, 10, lo_open=True)              # rad
    pos_sigma: float = setting(0.05, 0, 1e3, lo_open=True)             # m
    vel_sigma: float = setting(0.5, 0, 1e3, lo_open=True)              # m/s, when the first frame has no twist
    gyro_bias_sigma: float = setting(0.02, 0, 10, lo_open=True)        # rad/s
    accel_bias_sigma: float = setting(0.2, 0, 100, lo_open=True)       # m/s²


@dataclass
class MotionSettings:
    """The motion model of a log without IMU (constant velocity and body rate, both random walks),
    and what both estimators assume across a gap: a stretch longer than ``max_gap_s`` with no
    motion measurement (no IMU sample, or no frame in a log without IMU) is not dead-reckoned by
    holding the last sample -- its motion is taken as unknown, white acceleration and rotation of
    the ``gap_*`` densities, so the covariance grows as it should and the next tag pose decides."""
    accel_sigma: float = setting(0.25, 0, 1e3, lo_open=True)           # m/s²/sqrt(Hz): white acceleration
    alpha_sigma: float = setting(4.0, 0, 1e3, lo_open=True)            # rad/s²/sqrt(Hz): walk of the body rate
    omega_sigma: float = setting(0.02, 0, 100, lo_open=True)           # rad/s/sqrt(Hz): white rotation jitter
    prior_omega_sigma: float = setting(1.0, 0, 100, lo_open=True)      # rad/s: the body rate at the first frame
    max_gap_s: float = setting(1.0, 0, 3600, lo_open=True)             # s: the longest hold bridged as measured
    gap_accel_sigma: float = setting(3.0, 0, 1e3, lo_open=True)        # m/s²/sqrt(Hz): a quadrotor's motion, unmeasured
    gap_omega_sigma: float = setting(1.0, 0, 100, lo_open=True)        # rad/s/sqrt(Hz)


@dataclass
class SmootherSettings:
    """The factor-graph smoother (graph.estimators.smoother)."""
    huber_k: float = setting(4.0, 0, 1e6, lo_open=True)                # Huber threshold on the Mahalanobis norm of
    #                                                                   a 6-D tag-pose residual (99 % below 4.0)
    use_twist: bool = setting(True)
    relinearize_threshold: float = setting(0.05, 0, 10, lo_open=True)  # iSAM2 relinearises a variable whose delta
    #                                                                   exceeds this (rad, m, m/s, bias units)
    relinearize_skip: int = setting(1, 1, 1000000)                     # iSAM2: check every n updates
    online_cov: bool = setting(True)                                   # marginal of the newest state each update
    lag_s: float = setting(2.0, 0, 3600)                               # s: fixed-lag window, the delay of smoother_lagged
    fixed_lag: str = setting("incremental", choices=("incremental", "batch"))


@dataclass
class EkfSettings:
    """The classic EKF (graph.estimators.ekf)."""
    variant: str = setting("filter1", choices=("filter1", "filter2"))   # filter1: pose + twist; filter2: twist only
    use_twist: bool = setting(True)
    use_twist_omega: bool = setting(True)                              # fuse the twist's angular rate too
    gate_chi2_p: float = setting(0.0, 0, 0.5)                          # 0: no gate; else the chi-square tail
    gate_reinit_after: int = setting(10, 1, 1000000)                   # rejected pose updates that re-initialise


@dataclass
class SelfCalSettings:
    """Self-calibration (issue 14): which parts of the calibration the estimators estimate, and
    the priors around the given calibration (``flight.calib``: the defaults, the log's own,
    ``[calibration]``, ``--calib``). The time offsets are on by default where the log can tell them
    (``time_offset_imu_s`` with an IMU, ``time_offset_twist_s`` for a log of vision estimates), the
    mount ``T_body_cam`` where the log's IMU runs at its own rate (it needs an IMU: the IMU is what
    sees the true body).
    The start-up estimate (cross-correlation over the first ``startup_s``; ``calibration.startup``)
    seeds the time offset and re-cuts the IMU samples with it, so the estimators refine a small
    residual; its prior is then ``startup_sigma_scale`` times its own sigma (at least
    ``startup_sigma_floor_s``) instead of the ``*_offset_sigma`` around the given offset.
    What is estimated is always reported (metrics.json, with its sigma); a part -- the mount's
    rotation, its translation, the offset -- changes the trajectory only where the flight shows it
    differs from the given value (``apply_p``): on a flight whose calibration is right, the
    estimators give today's trajectory, with covariances that still carry the calibration's
    uncertainty (``graph.estimators.calibration.plan``)."""
    mount: bool = setting(True)                                        # estimate T_body_cam (IMU logs whose IMU
    #   runs at its own rate: mount_min_imu_per_frame)
    mount_min_imu_per_frame: float = setting(1.5, 0, 1e6)              # the mount is estimated only when the
    #   log's IMU gives at least this many samples a frame: with one sample held over a packet (the course .mat)
    #   the estimate took the held sample's model error (26 s course flight: roll 0.55 deg off at 2.3 sigma,
    #   applied: rotation 0.041 -> 0.57 deg; the same flight at 200 Hz: 0.8 sigma, not applied; README)
    imu_offset: bool = setting(True)                                   # estimate time_offset_imu_s (IMU logs)
    twist_offset: bool = setting(True)                                 # estimate time_offset_twist_s (vision logs)
    mount_rot_sigma: float = setting(0.02, 0, 1.0, lo_open=True)       # rad per axis: prior of the mount rotation
    mount_pos_sigma: float = setting(0.01, 0, 1.0, lo_open=True)       # m per axis: prior of the mount translation
    imu_offset_sigma: float = setting(0.05, 0, 1.0, lo_open=True)      # s: prior of time_offset_imu_s (no start-up)
    twist_offset_sigma: float = setting(0.05, 0, 1.0, lo_open=True)    # s: prior of time_offset_twist_s (no start-up)
    startup: bool = setting(True)                                      # seed the offsets by cross-correlation
    startup_s: float = setting(5.0, 0.5, 3600)                         # s of flight the start-up reads
    ekf_mount: bool = setting(False)                                   # the mount in the EKF's state (else the
    #   EKF takes the start-up window's mount as a constant correction, like the online smoother): off, as the
    #   augmented mount is inconsistent on image-level flights with a fast IMU (aprilgrid flight, 200 Hz IMU,
    #   25 Hz images: the mount translation drifts to 41 mm at 5 sigma, mount NEES 31; README, self-calibration)
    startup_mount: bool = setting(True)                                # the EKF's mount (without ekf_mount) from
    #   the offline smoother over the start-up window (its sigmas times startup_sigma_scale), applied as a constant
    #   correction where it passes the gate at online_apply_p (the online smoother always starts from it and
    #   refines it: online_window_s). At apply_p (0.2) a 5 s window's rotation passed wrongly on the demo flight
    #   (before the mount needed an IMU at its own rate: EKF 0.108 -> 0.494 deg, NEES 8 -> 774); README
    online_window_s: float = setting(5.0, 0, 3600)                     # s of flight per window solve of the
    #   online smoother's mount (smoother.windowcal: fused over the flight, seeded by the start-up window; 0: the
    #   start-up window's mount only, with startup_mount)
    online_apply_p: float = setting(0.05, 0, 0.5)                      # the online smoother's mount parts are
    #   switched on at this significance, tested at each window (smoother.windowcal): the windows so far have
    #   several times the flight's sigma, and a part switched on wrongly costs the trajectory about that much
    startup_sigma_scale: float = setting(3.0, 1.0, 100)                # prior sigma / the start-up's own sigma
    startup_sigma_floor_s: float = setting(0.003, 0, 1.0, lo_open=True)  # s: least prior sigma after a start-up
    max_offset_s: float = setting(0.15, 0.001, 1.0)                    # s: the lags the start-up searches
    excite_ratio: float = setting(0.5, 0, 1.0)                         # the mount's rotation / translation is
    #   applied only where the flight has told of it: its posterior sigma at most this times its prior's in every
    #   direction (plan.excitation; 1: no check). Measured (README): 0.04-0.1 / 0.22-0.41 on the figure-eights
    #   with mount errors, 0.59 / 0.96 on the 12 s lawnmower whose estimate absorbed the IMU model's error
    apply_p: float = setting(0.2, 0, 0.5)                              # a part is applied to the trajectory only
    #   when it differs from the given one at this significance (chi-square tail; 0: always); see plan.py.
    #   Measured (README, self-calibration): 0.01 left a 9 mm mount error unapplied (the smoother 8.8x the
    #   error-free flight, NEES 19); 0.2 applies it (2.1-3.6x, NEES 7-8) and keeps error-free flights at 1.0x
