"""The one configuration of the pipeline: frontends, noise settings of both estimators, run options.

Loaded from TOML (or a dict); unknown keys are rejected with their name, impossible values with
the key and the value. Each section is a dataclass whose defaults fit the course logs and the
simulator. ``Config.resolved()`` gives the full, resolved configuration for the start-up log.
"""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from . import FlightError


def check_keys(d: dict, allowed, where: str) -> None:
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise FlightError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})")


@dataclass
class TagPoseConfig:
    pixel_sigma_px: float = 0.5        # corner noise assumed when the residual is uninformative
    refine: bool = True                 # nonlinear refinement of the reprojection error
    outlier_px: float = 4.0             # a tag whose corners miss by more than this is a wrong id
    min_tags: int = 1
    use_centre: bool = True             # use p0 as well as p1..p4


@dataclass
class FlowConfig:
    max_corners: int = 200
    grid: tuple = (4, 6)                # corner detection grid (rows, cols)
    klt_win_px: int = 21
    klt_levels: int = 3
    fb_max_px: float = 1.0              # forward-backward check
    ransac_p_success: float = 0.99
    ransac_eps: float = 0.7             # assumed inlier ratio (course: 0.7)
    ransac_threshold_px: float = 1.5    # inlier residual threshold on flow displacement (px)
    min_inliers: int = 10
    detector: str = "fast"              # "fast" or "shi-tomasi"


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
    vision_omega_sigma: float = 0.1     # rad/s
    vision_vel_sigma: float = 0.05      # m/s
    cov_scale_tagpose: float = 1.0      # inflation applied to frontend covariances
    cov_scale_twist: float = 1.0


@dataclass
class SmootherConfig:
    huber_k: float = 1.345              # robust kernel on tag-pose priors (sigmas)
    use_twist: bool = True
    const_vel_accel_sigma: float = 2.0  # m/s²/sqrt(Hz): motion model without IMU
    const_vel_alpha_sigma: float = 4.0  # rad/s²/sqrt(Hz)
    prior_rot_sigma: float = 0.05
    prior_pos_sigma: float = 0.05
    prior_vel_sigma: float = 0.5
    prior_gyro_bias_sigma: float = 0.02
    prior_accel_bias_sigma: float = 0.2
    relinearize_threshold: float = 0.01
    lag_s: float = 2.0                  # fixed-lag window


@dataclass
class EkfConfig:
    variant: str = "filter1"            # "filter1": pose + twist; "filter2": twist only
    use_twist: bool = True
    gate_chi2_p: float = 0.0            # 0 disables gating; else the chi-square tail probability
    const_vel_accel_sigma: float = 2.0
    const_vel_alpha_sigma: float = 4.0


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
                if not (isinstance(v, (int, float)) and v > 0):
                    raise FlightError(f"{source}: {section}.{n}: must be > 0, got {v!r}")
        positive("imu", "gyro_sigma", "accel_sigma", "gyro_bias_walk", "accel_bias_walk", "gravity")
        positive("tagpose", "pixel_sigma_px", "outlier_px")
        positive("flow", "max_corners", "klt_win_px", "fb_max_px", "ransac_threshold_px", "min_inliers")
        positive("noise", "vision_rot_sigma", "vision_pos_sigma", "vision_omega_sigma", "vision_vel_sigma",
                 "cov_scale_tagpose", "cov_scale_twist")
        positive("smoother", "huber_k", "prior_rot_sigma", "prior_pos_sigma", "prior_vel_sigma",
                 "prior_gyro_bias_sigma", "prior_accel_bias_sigma", "lag_s", "const_vel_accel_sigma",
                 "const_vel_alpha_sigma")
        if not 0 < self.flow.ransac_p_success < 1 or not 0 < self.flow.ransac_eps < 1:
            raise FlightError(f"{source}: flow.ransac_p_success and flow.ransac_eps must lie in (0, 1)")
        if self.imu.accel_unit not in ("auto", "mps2", "g"):
            raise FlightError(f"{source}: imu.accel_unit: must be 'auto', 'mps2' or 'g', got {self.imu.accel_unit!r}")
        if self.ekf.variant not in ("filter1", "filter2"):
            raise FlightError(f"{source}: ekf.variant: must be 'filter1' or 'filter2', got {self.ekf.variant!r}")
        if self.flow.detector not in ("fast", "shi-tomasi"):
            raise FlightError(f"{source}: flow.detector: must be 'fast' or 'shi-tomasi', got {self.flow.detector!r}")

    def resolved(self) -> dict:
        return dataclasses.asdict(self)

    def calibration_obj(self, default=None):
        from .calib import Calibration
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
            v = type(default)(v) if isinstance(default, float) or float(v).is_integer() else v
        elif isinstance(default, tuple):
            v = tuple(v)
        elif isinstance(default, str) and not isinstance(v, str):
            raise FlightError(f"{where}.{k}: must be a string, got {v!r}")
        out[k] = v
    return typ(**out)
