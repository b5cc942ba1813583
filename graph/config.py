"""The configuration of a run: the frontends' sections and the estimators', one TOML file.

``Config.load(path)`` / ``Config.from_dict(d)`` reject unknown keys and impossible values by name
(ConfigError: ``<file>: <section>.<key>: <problem>``). ``resolved()`` is the whole configuration
(``config.json``); ``changed()`` what differs from the defaults (the start-up log line).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from frontends.config import FlowConfig, FrontendConfig, ImuNoise, MeasurementNoise, TagPoseConfig
from frontends.core.errors import ConfigError
from frontends.core.settings import changed, check_keys, check_section, load_toml, section_from_dict
from graph.estimators.settings import EkfSettings, MotionSettings, PriorSettings, SelfCalSettings, SmootherSettings
from graph.evaluation.truthnoise import TruthSettings

SECTIONS = {"tagpose": TagPoseConfig, "flow": FlowConfig, "imu": ImuNoise, "noise": MeasurementNoise,
            "prior": PriorSettings, "motion": MotionSettings, "smoother": SmootherSettings, "ekf": EkfSettings,
            "truth": TruthSettings, "selfcal": SelfCalSettings}
# keys that moved (the message says where to)
MOVED = {f"{s}.{a}": f"{b}" for s in ("smoother", "ekf") for a, b in (
    ("const_vel_accel_sigma", "motion.accel_sigma"), ("const_vel_alpha_sigma", "motion.alpha_sigma"),
    ("const_vel_omega_sigma", "motion.omega_sigma"), ("const_vel_prior_omega_sigma", "motion.prior_omega_sigma"),
    ("prior_vel_sigma", "prior.vel_sigma"), ("prior_gyro_bias_sigma", "prior.gyro_bias_sigma"),
    ("prior_accel_bias_sigma", "prior.accel_bias_sigma"), ("prior_rot_sigma", "prior.rot_sigma"),
    ("prior_pos_sigma", "prior.pos_sigma"))}


@dataclass
class Config(FrontendConfig):
    prior: PriorSettings = field(default_factory=PriorSettings)
    motion: MotionSettings = field(default_factory=MotionSettings)
    smoother: SmootherSettings = field(default_factory=SmootherSettings)
    ekf: EkfSettings = field(default_factory=EkfSettings)
    selfcal: SelfCalSettings = field(default_factory=SelfCalSettings)
    truth: TruthSettings = field(default_factory=TruthSettings)    # the evaluation's view of the truth

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "Config":
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: must be a table of sections")
        check_keys(d, set(SECTIONS) | {"calibration", "euler"}, source)
        kwargs = {}
        for name, value in d.items():
            if name in SECTIONS:
                if isinstance(value, dict):
                    for k in value:
                        if f"{name}.{k}" in MOVED:
                            raise ConfigError(f"{source}: {name}.{k}: moved to [{MOVED[f'{name}.{k}'].split('.')[0]}] "
                                              f"{MOVED[f'{name}.{k}'].split('.')[1]} (one setting for both estimators)")
                kwargs[name] = section_from_dict(SECTIONS[name], value, f"{source}: {name}")
            elif name == "calibration":
                if not isinstance(value, dict):
                    raise ConfigError(f"{source}: calibration: must be a table")
                from frontends.core.calib import Calibration
                Calibration.from_dict(value, f"{source}: calibration")       # checked here: names the file
                kwargs[name] = value
            else:
                kwargs[name] = value
        cfg = cls(**kwargs)
        check_section(cfg, source)
        return cfg

    @classmethod
    def load(cls, path) -> "Config":
        return cls.from_dict(load_toml(path), str(path))

    def resolved(self) -> dict:
        return dataclasses.asdict(self)

    def changed(self) -> dict:
        """What differs from the defaults, section by section."""
        return changed(self)
