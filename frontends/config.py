"""Settings of the frontends: tag pose, optical flow, the IMU's noise, the noise of measurements
that come without a covariance, the calibration sources, and the Euler convention of the logs.

Each section is a dataclass whose fields declare their range (``frontends.core.settings``); the
defaults fit the course logs and the simulator. ``FrontendConfig`` is what the frontends take; the
estimators' sections and the TOML file of a run are ``graph.config.Config``, which extends it.
Why the defaults are what they are: docs/tuning.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from frontends.core.settings import check_section, setting


@dataclass
class TagPoseConfig:
    pixel_sigma_px: float = setting(0.5, 0, 100, lo_open=True)          # corner noise when the residual says little
    detected_pixel_sigma_px: float = setting(0.15, 0, 100, lo_open=True)  # the same for corners our detector finds
    refine: bool = setting(True)                                        # nonlinear refinement of the reprojection error
    outlier_px: float = setting(4.0, 0, 1e4, lo_open=True)              # a tag whose corners miss by more: a wrong id
    min_tags: int = setting(1, 1, 10000)
    use_centre: bool = setting(True)                                    # use p0 as well as p1..p4
    hypothesis_gate_px: float = setting(12.0, 0, 1e5, lo_open=True)     # consensus: a tag agrees with another's pose
    sigma_prior_dof: float = setting(20.0, 0, 1e6)                      # weight of pixel_sigma_px in the pooled sigma


@dataclass
class FlowConfig:
    max_corners: int = setting(100, 1, 5000)
    grid: tuple = setting((4, 6), item_range=(1, 64))                   # corner detection grid (rows, cols)
    klt_win_px: int = setting(13, 3, 101)                               # KLT window (px, odd or even)
    klt_levels: int = setting(3, 0, 8)                                  # OpenCV maxLevel: 3 = four pyramid images
    klt_levels_predicted: int = setting(0, 0, 8)                        # maxLevel when KLT starts from the prediction
    klt_err_jump: float = setting(3.0, 0, 1e6, lo_open=True)            # a predicted KLT whose patch difference jumps
    #                                                                    this much has failed: full pyramid again
    fb_check: bool = setting(False)                                     # forward-backward check (off: docs/tuning.md)
    fb_max_px: float = setting(1.0, 0, 1e3, lo_open=True)
    ransac_p_success: float = setting(0.99, 0, 0.999999, lo_open=True)
    ransac_eps: float = setting(0.7, 0.05, 0.999)                       # assumed inlier ratio (course: 0.7)
    ransac_threshold_px: float = setting(1.5, 0, 1e3, lo_open=True)     # inlier residual on the flow (px)
    min_inliers: int = setting(10, 3, 5000)
    detector: str = setting("fast", choices=("fast", "shi-tomasi"))
    fast_threshold: int = setting(20, 0, 255)                           # FAST intensity threshold (grey levels)
    min_distance_px: float = setting(5.0, 0, 1e3)                       # Shi-Tomasi minimum corner spacing
    border_px: int = setting(8, 0, 1000)                                # no corners closer to the image edge
    klt_iters: int = setting(10, 1, 1000)                               # KLT stopping: iterations per level ...
    klt_eps: float = setting(0.03, 0, 100, lo_open=True)                # ... or update below this (px)
    ransac_max_iters: int = setting(300, 1, 100000)                     # cap on the adaptive hypothesis count
    min_sigma_px: float = setting(0.05, 0, 100, lo_open=True)           # floor of the residual sigma (px)
    min_inv_depth: float = setting(0.02, 0, 1e3, lo_open=True)          # tracks meet the mat closer than 1/this (m)
    max_dt: float = setting(0.25, 0, 10, lo_open=True)                  # no twist across a larger frame gap (s)
    seed: int = setting(0, 0, 2**32 - 1)                                # RANSAC sampling
    redetect_fraction: float = setting(0.7, 0, 1)                       # detect anew below this fraction of tracks


@dataclass
class ImuNoise:
    """Continuous-time densities (IMU datasheet style). accel_unit: 'auto', 'mps2' or 'g'."""
    gyro_sigma: float = setting(2.0e-3, 0, 10, lo_open=True)            # rad/s/sqrt(Hz)
    accel_sigma: float = setting(2.0e-2, 0, 100, lo_open=True)          # m/s²/sqrt(Hz)
    gyro_bias_walk: float = setting(2.0e-4, 0, 10, lo_open=True)        # rad/s²/sqrt(Hz)
    accel_bias_walk: float = setting(2.0e-3, 0, 100, lo_open=True)      # m/s³/sqrt(Hz)
    gravity: float = setting(9.81, 1.0, 30.0)                           # m/s²
    accel_unit: str = setting("auto", choices=("auto", "mps2", "g"))


@dataclass
class MeasurementNoise:
    """Noise of measurements that come without a covariance (vision-estimate files)."""
    vision_rot_sigma: float = setting(0.01, 0, 10, lo_open=True)        # rad
    vision_pos_sigma: float = setting(0.01, 0, 100, lo_open=True)       # m
    vision_omega_sigma: float = setting(0.4, 0, 100, lo_open=True)      # rad/s (dataset1: 0.2 white, lags Vicon)
    vision_vel_sigma: float = setting(0.1, 0, 100, lo_open=True)        # m/s (dataset1: 0.03-0.065, lags ~50 ms)
    cov_scale_tagpose: float = setting(1.0, 0, 1e6, lo_open=True)       # inflation of frontend covariances
    cov_scale_twist: float = setting(1.0, 0, 1e6, lo_open=True)


@dataclass
class FrontendConfig:
    """What the frontends take. ``calibration``: the ``[calibration]`` table, one source of the
    calibration (``frontends.core.calib.resolve``). ``euler``: convention of the logs' angles."""
    tagpose: TagPoseConfig = field(default_factory=TagPoseConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    imu: ImuNoise = field(default_factory=ImuNoise)
    noise: MeasurementNoise = field(default_factory=MeasurementNoise)
    calibration: dict = field(default_factory=dict)
    euler: str = setting("ZYX", choices=("ZYX", "ZXY"))

    def check(self, where: str = "config") -> None:
        """Check every section built in code (from TOML, ``graph.config.Config.from_dict`` does)."""
        for name in ("tagpose", "flow", "imu", "noise"):
            check_section(getattr(self, name), f"{where}: {name}")
        check_section(self, where)
