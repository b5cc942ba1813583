"""The one configuration of the pipeline: frontends, noise settings of both estimators, run options.

Loaded from TOML (or a dict); unknown keys are rejected with their name, impossible values with
the key and the value. Each section is a dataclass whose defaults fit the course logs and the
simulator. ``Config.resolved()`` gives the full, resolved configuration for the start-up log.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from frontends.core.errors import FlightError


def check_keys(d: dict, allowed, where: str) -> None:
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise FlightError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")


@dataclass
class TagPoseConfig:
    pixel_sigma_px: float = 0.5        # corner noise assumed when the residual is uninformative
    detected_pixel_sigma_px: float = 0.15  # the same for corners our aruco detector finds in the images
    refine: bool = True                 # nonlinear refinement of the reprojection error
    outlier_px: float = 4.0             # a tag whose corners miss by more than this is a wrong id
    min_tags: int = 1
    use_centre: bool = True             # use p0 as well as p1..p4
    hypothesis_gate_px: float = 12.0    # consensus over tags: a tag agrees with another's pose (px)
    sigma_prior_dof: float = 20.0       # weight (pseudo-residuals) of pixel_sigma_px in the pooled sigma


@dataclass
class FlowConfig:
    # KLT dominates the cost (tracks x window area x levels): 100 tracks, a 13 px window,
    # 3 pyramid levels and 10 iterations keep the twist within ~1-3 cm/s on simulated flights
    # (0.5-1.2 m, fast yaw included) at about a third of the cost of 200 tracks with 21 px
    # windows (tests/bench_frontends.py); 2 levels lose tracks at 0.5 m altitude.
    max_corners: int = 100
    grid: tuple = (4, 6)                # corner detection grid (rows, cols)
    klt_win_px: int = 13
    klt_levels: int = 3                 # OpenCV maxLevel: 3 = four pyramid images
    # maxLevel when KLT starts from the twist's prediction: 0, no pyramid (the prediction is good
    # to a pixel or two at 50 Hz): 43 % less KLT than 1 for +0.1-0.7 mm/s of twist error on
    # figure-eight, lawnmower and fast-yaw flights (issue 6); a failed prediction falls back to
    # the full pyramid
    klt_levels_predicted: int = 0
    # A predicted KLT whose median patch difference exceeds this times the previous frame's has
    # failed (measured on rendered flights: ~3 grey levels when tracked, ~85 after a wrong one)
    klt_err_jump: float = 3.0
    # Forward-backward check (KLT back again, keep the tracks that return within fb_max_px): off
    # by default. It doubles the KLT cost and, behind the 3-point RANSAC on the motion field,
    # changed nothing measurable: the same twist error to 0.1 mm/s on figure-eight, lawnmower and
    # fast-yaw flights (issue 6: tests/bench_frontends.py with and without --fb-check).
    fb_check: bool = False
    fb_max_px: float = 1.0
    ransac_p_success: float = 0.99
    ransac_eps: float = 0.7             # assumed inlier ratio (course: 0.7)
    ransac_threshold_px: float = 1.5    # inlier residual threshold on flow displacement (px)
    min_inliers: int = 10
    detector: str = "fast"              # "fast" or "shi-tomasi"
    fast_threshold: int = 20            # FAST intensity threshold (grey levels)
    min_distance_px: float = 5.0        # Shi-Tomasi minimum corner spacing
    border_px: int = 8                  # no corners closer than this to the image edge
    klt_iters: int = 10                 # KLT stopping: iterations per level ...
    klt_eps: float = 0.03               # ... or update below this (px)
    ransac_max_iters: int = 300         # cap on the adaptive RANSAC hypothesis count
    min_sigma_px: float = 0.05          # floor of the residual sigma in the twist covariance (px)
    min_inv_depth: float = 0.02         # tracks must meet the mat closer than 1/this (m)
    max_dt: float = 0.25                # no twist across a larger frame gap (s)
    seed: int = 0                       # RANSAC sampling
    redetect_fraction: float = 0.7      # keep tracking the surviving tracks until fewer than this
    #                                     fraction of the last detection is left, then detect anew


@dataclass
class ImuNoise:
    """Continuous-time densities (IMU datasheet style). accel_unit: 'auto', 'mps2' or 'g'."""
    gyro_sigma: float = 2.0e-3          # rad/s/sqrt(Hz)
    accel_sigma: float = 2.0e-2         # m/s²/sqrt(Hz)
    gyro_bias_walk: float = 2.0e-4      # rad/s²/sqrt(Hz)
    accel_bias_walk: float = 2.0e-3     # m/s³/sqrt(Hz)
    gravity: float = 9.81
    accel_unit: str = "auto"


@dataclass
class MeasurementNoise:
    """Noise of measurements that come without a covariance (vision-estimate files)."""
    vision_rot_sigma: float = 0.01      # rad
    vision_pos_sigma: float = 0.01      # m
    vision_omega_sigma: float = 0.4     # rad/s (dataset1: 0.2 white, and it lags Vicon by ~1-2 frames)
    vision_vel_sigma: float = 0.1       # m/s (dataset1: 0.03-0.065, time-correlated, lags Vicon ~50 ms)
    cov_scale_tagpose: float = 1.0      # inflation applied to frontend covariances
    cov_scale_twist: float = 1.0


@dataclass
class SmootherConfig:
    """Factor-graph smoother (graph/smoother.py). Sigmas are 1-sigma, SI units."""
    huber_k: float = 4.0                # Huber threshold on the Mahalanobis norm of the 6-D tag-pose
    #                                     residual (chi with 6 dof when consistent: mean 2.35, 99 % below 4.0)
    use_twist: bool = True
    const_vel_accel_sigma: float = 0.25  # m/s²/sqrt(Hz): motion model without IMU (white acceleration)
    const_vel_alpha_sigma: float = 4.0  # rad/s²/sqrt(Hz): random walk of the body rate (no IMU)
    const_vel_omega_sigma: float = 0.02  # rad/s/sqrt(Hz): white rotation jitter on top (no IMU)
    const_vel_prior_omega_sigma: float = 1.0  # rad/s: prior on the body rate at the first frame (no IMU)
    prior_rot_sigma: float = 0.05
    prior_pos_sigma: float = 0.05
    prior_vel_sigma: float = 0.5
    prior_gyro_bias_sigma: float = 0.02
    prior_accel_bias_sigma: float = 0.2
    relinearize_threshold: float = 0.05  # iSAM2 relinearises a variable whose delta exceeds this
    #                                      (rad, m, m/s, bias units): 0.01 re-eliminates ~1000 old states
    #                                      at times (p99 16 ms); offline smoothing converges fully anyway
    relinearize_skip: int = 1           # iSAM2: check for relinearisation every n updates
    online_cov: bool = True             # marginal covariance of the newest state after each update
    lag_s: float = 2.0                  # s: fixed-lag window, the delay of smoother_lagged (>= 0)
    fixed_lag: str = "incremental"      # "incremental" (gtsam IncrementalFixedLagSmoother) or "batch"


@dataclass
class EkfConfig:
    """Classic 15-state EKF (graph/ekf.py); priors and the no-IMU model as in [smoother]."""
    variant: str = "filter1"            # "filter1": pose + twist; "filter2": twist only
    use_twist: bool = True
    use_twist_omega: bool = True        # fuse the twist's angular rate too (gyro bias / body rate)
    gate_chi2_p: float = 0.0            # 0 disables gating; else the chi-square tail probability
    gate_reinit_after: int = 10         # consecutive rejected pose updates that re-initialise the filter
    const_vel_accel_sigma: float = 0.25  # m/s²/sqrt(Hz)
    const_vel_alpha_sigma: float = 4.0  # rad/s²/sqrt(Hz)
    const_vel_omega_sigma: float = 0.02  # rad/s/sqrt(Hz)
    const_vel_prior_omega_sigma: float = 1.0  # rad/s
    prior_vel_sigma: float = 0.5        # m/s, when the first frame has no twist
    prior_gyro_bias_sigma: float = 0.02
    prior_accel_bias_sigma: float = 0.2


@dataclass
class Config:
    tagpose: TagPoseConfig = field(default_factory=TagPoseConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    imu: ImuNoise = field(default_factory=ImuNoise)
    noise: MeasurementNoise = field(default_factory=MeasurementNoise)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    calibration: dict = field(default_factory=dict)   # see Calibration.from_dict
    euler: str = "ZYX"

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "Config":
        sections = {f.name: f for f in dataclasses.fields(cls)}
        check_keys(d, sections, source)
        kwargs = {}
        for name, value in d.items():
            f = sections[name]
            typ = f.default_factory if f.default_factory is not dataclasses.MISSING else None
            if name in ("calibration",):
                if not isinstance(value, dict):
                    raise FlightError(f"{source}: {name} must be a table")
                kwargs[name] = value
            elif name == "euler":
                if value not in ("ZYX", "ZXY"):
                    raise FlightError(f"{source}: euler: must be 'ZYX' or 'ZXY', got {value!r}")
                kwargs[name] = value
            else:
                if not isinstance(value, dict):
                    raise FlightError(f"{source}: [{name}] must be a table")
                kwargs[name] = _section(typ, value, f"{source}: {name}")
        cfg = cls(**kwargs)
        cfg.validate(source)
        return cfg

    @classmethod
    def load(cls, path) -> "Config":
        path = Path(path)
        try:
            d = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError) as e:
            raise FlightError(f"{path}: cannot read config: {e}") from None
        except tomllib.TOMLDecodeError as e:
            raise FlightError(f"{path}: not valid TOML: {e}") from None
        return cls.from_dict(d, str(path))

    def validate(self, source: str = "config") -> None:
        def positive(section, *names):
            for n in names:
                v = getattr(getattr(self, section), n)
                if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                    raise FlightError(f"{source}: {section}.{n}: must be > 0 and finite, got {v!r}")
        positive("imu", "gyro_sigma", "accel_sigma", "gyro_bias_walk", "accel_bias_walk", "gravity")
        positive("tagpose", "pixel_sigma_px", "detected_pixel_sigma_px", "outlier_px", "hypothesis_gate_px")
        positive("flow", "max_corners", "klt_win_px", "fb_max_px", "klt_err_jump", "ransac_threshold_px", "min_inliers",
                 "klt_iters", "klt_eps", "ransac_max_iters", "min_sigma_px", "min_inv_depth", "max_dt")
        if not self.tagpose.sigma_prior_dof >= 0 or not 0 <= self.flow.redetect_fraction <= 1:
            raise FlightError(f"{source}: tagpose.sigma_prior_dof must be >= 0 and flow.redetect_fraction in [0, 1]")
        positive("noise", "vision_rot_sigma", "vision_pos_sigma", "vision_omega_sigma", "vision_vel_sigma",
                 "cov_scale_tagpose", "cov_scale_twist")
        positive("smoother", "huber_k", "prior_rot_sigma", "prior_pos_sigma", "prior_vel_sigma",
                 "prior_gyro_bias_sigma", "prior_accel_bias_sigma", "const_vel_accel_sigma",
                 "const_vel_alpha_sigma", "const_vel_omega_sigma", "const_vel_prior_omega_sigma",
                 "relinearize_threshold", "relinearize_skip")
        positive("ekf", "const_vel_accel_sigma", "const_vel_alpha_sigma", "const_vel_omega_sigma",
                 "const_vel_prior_omega_sigma", "prior_vel_sigma", "prior_gyro_bias_sigma",
                 "prior_accel_bias_sigma", "gate_reinit_after")
        if not 0 <= self.ekf.gate_chi2_p < 1:
            raise FlightError(f"{source}: ekf.gate_chi2_p: must lie in [0, 1), got {self.ekf.gate_chi2_p!r}")
        lag = self.smoother.lag_s    # 0: each state leaves the window at the next frame (a filter)
        if not (isinstance(lag, (int, float)) and lag >= 0 and math.isfinite(lag)):
            raise FlightError(f"{source}: smoother.lag_s: must be >= 0 and finite, got {lag!r}")
        if self.smoother.fixed_lag not in ("incremental", "batch"):
            raise FlightError(f"{source}: smoother.fixed_lag: must be 'incremental' or 'batch', got {self.smoother.fixed_lag!r}")
        if not 0 < self.flow.ransac_p_success < 1 or not 0 < self.flow.ransac_eps < 1:
            raise FlightError(f"{source}: flow.ransac_p_success and flow.ransac_eps must lie in (0, 1)")
        if self.imu.accel_unit not in ("auto", "mps2", "g"):
            raise FlightError(f"{source}: imu.accel_unit: must be 'auto', 'mps2' or 'g', got {self.imu.accel_unit!r}")
        if self.ekf.variant not in ("filter1", "filter2"):
            raise FlightError(f"{source}: ekf.variant: must be 'filter1' or 'filter2', got {self.ekf.variant!r}")
        if self.flow.detector not in ("fast", "shi-tomasi"):
            raise FlightError(f"{source}: flow.detector: must be 'fast' or 'shi-tomasi', got {self.flow.detector!r}")
        for key, v, lo in (("flow.klt_levels", self.flow.klt_levels, 0),
                           ("flow.klt_levels_predicted", self.flow.klt_levels_predicted, 0), ("flow.border_px", self.flow.border_px, 0),
                           ("flow.fast_threshold", self.flow.fast_threshold, 0), ("tagpose.min_tags", self.tagpose.min_tags, 1)):
            if not v >= lo:
                raise FlightError(f"{source}: {key}: must be >= {lo}, got {v!r}")
        if not (len(self.flow.grid) == 2 and all(isinstance(g, int) and g >= 1 for g in self.flow.grid)):
            raise FlightError(f"{source}: flow.grid: must be [rows, cols] of positive integers, got {list(self.flow.grid)!r}")
        if self.calibration:
            # built here so that a broken [calibration] names the configuration file
            from frontends.core.calib import Calibration
            try:
                Calibration.from_dict(self.calibration, source)
            except FlightError as e:
                msg = str(e)
                raise FlightError(msg if msg.startswith(source) else f"{source}: calibration: {msg}") from None
            except (TypeError, ValueError, KeyError) as e:
                raise FlightError(f"{source}: calibration: {e}") from None

    def resolved(self) -> dict:
        return dataclasses.asdict(self)

    def calibration_obj(self, default=None):
        from frontends.core.calib import Calibration
        if not self.calibration:
            return default if default is not None else Calibration.default()
        return Calibration.from_dict(self.calibration, "config")


def _section(typ, d: dict, where: str):
    names = {f.name: f for f in dataclasses.fields(typ)}
    check_keys(d, names, where)
    base = typ()
    out = {}
    for k, v in d.items():
        default = getattr(base, k)
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise FlightError(f"{where}.{k}: must be true or false, got {v!r}")
        elif isinstance(default, (int, float)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise FlightError(f"{where}.{k}: must be a number, got {v!r}")
            if isinstance(default, int) and not float(v).is_integer():
                raise FlightError(f"{where}.{k}: must be an integer, got {v!r}")
            v = type(default)(v)
        elif isinstance(default, tuple):
            if not (isinstance(v, list) and len(v) == len(default)
                    and all(isinstance(x, type(y)) and not isinstance(x, bool) for x, y in zip(v, default))):
                raise FlightError(f"{where}.{k}: must be a list like {list(default)!r}, got {v!r}")
            v = tuple(v)
        elif isinstance(default, str) and not isinstance(v, str):
            raise FlightError(f"{where}.{k}: must be a string, got {v!r}")
        out[k] = v
    return typ(**out)
