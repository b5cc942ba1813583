"""What a sweep runs: flights (files, or simulated scenarios and seeds) x settings, each run
keyed by a hash of flight, settings and version.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from frontends.core.errors import ConfigError, FlightError
from frontends.core.version import tagsmooth_version

log = logging.getLogger(__name__)


RECORD_FORMAT = "tagsmooth-sweep-run"


RECORD_VERSION = 1


LEVELS = ("measurement", "images")


# Set in every worker process before it starts (numpy/OpenBLAS read them once, at import).
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}


# Columns of results.csv, before the setting columns and after them.
ID_COLUMNS = ("key", "scenario", "flight", "seed", "setting_id", "setting", "estimator")


METRIC_COLUMNS = ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps", "position_max_m",
                  "rotation_max_deg", "nees_pose_mean", "nees_pose_n", "nees_mean", "nees_n", "frames",
                  "frames_estimated", "frames_total", "estimator_runtime_s", "step_median_ms",
                  "runtime_s", "worker")


# Config sections read by the frontends only (measurement-level flights bypass them).
FRONTEND_SECTIONS = ("tagpose", "flow", "noise")


RMSE_KEYS = ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps")


def _canonical(obj) -> str:
    """JSON with sorted keys and no whitespace: the text that run keys hash."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_plain)


def _plain(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, (tuple, set)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not a plain value: {type(o).__name__}")


def _hash(obj, n: int = 16) -> str:
    return hashlib.sha256(_canonical(obj).encode()).hexdigest()[:n]


def file_digest(path) -> str:
    """sha256 of a file's bytes: a flight file is identified by its content, not where it lies."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError as e:
        raise FlightError(f"{path}: cannot read flight file: {e.strerror or e}") from None
    return h.hexdigest()


def simulator_options(level: str) -> set:
    """Option names a scenario may set: ``simulate_frames`` arguments (with ``imu_noise.<field>``
    for the simulated IMU) at measurement level, ``SimOptions`` fields with images. The seed
    and the trajectory come from the sweep itself."""
    import inspect

    from frontends.config import ImuNoise
    if level == "images":
        from frontends.sim.simulate import SimOptions
        names = {f.name for f in dataclasses.fields(SimOptions)}
    else:
        from frontends.sim.frames import simulate_frames
        names = set(inspect.signature(simulate_frames).parameters) - {"traj", "calib"}
    return (names - {"seed", "imu_noise"}) | {f"imu_noise.{f.name}" for f in dataclasses.fields(ImuNoise)}


@dataclass(frozen=True)
class Scenario:
    """A family of simulated flights: a trajectory and the simulator's options; seeds pick members.

    trajectory: preset name (``frontends.sim.trajectory.PRESETS``) or a replay file (t x y z roll
    pitch yaw). duration (s) / height (m): None keeps the preset's. level: ``"measurement"`` (tag
    poses and twists drawn directly from the truth with their covariances, by
    ``frontends.sim.frames.simulate_frames``: no images, fast) or ``"images"`` (the full simulator
    ``frontends.sim.simulate.simulate`` and the frontends on its images). options: keyword arguments
    of ``simulate_frames`` (measurement level) or fields of ``SimOptions`` (images).
    """

    trajectory: str = "figure8"
    duration: float | None = None
    height: float | None = None
    level: str = "measurement"
    options: tuple = ()          # sorted (name, value) pairs: hashable and order-free

    def __post_init__(self):
        if self.level not in LEVELS:
            raise ConfigError(f"scenario {self.trajectory}: level must be one of {', '.join(LEVELS)}, got {self.level!r}")
        opts = self.options.items() if isinstance(self.options, dict) else self.options
        object.__setattr__(self, "options", tuple(sorted((str(k), v) for k, v in opts)))
        for name, value in (("duration", self.duration), ("height", self.height)):
            if value is not None and not (isinstance(value, (int, float)) and value > 0):
                raise ConfigError(f"scenario {self.trajectory}: {name} must be > 0, got {value!r}")
        from frontends.sim.trajectory import PRESETS
        if self.trajectory not in PRESETS:
            path = Path(self.trajectory)
            if not path.is_file():
                raise ConfigError(f"scenario {self.trajectory!r}: not a trajectory preset ({', '.join(PRESETS)}) "
                                  "nor a trajectory file")
            object.__setattr__(self, "trajectory", str(path.resolve()))
        allowed = simulator_options(self.level)
        for k, _ in self.options:
            if k not in allowed:
                raise ConfigError(f"scenario {self.trajectory}: unknown simulator option {k!r} "
                                  f"(allowed: {', '.join(sorted(allowed))})")
        if self.level == "images":            # the values too, before any run (SimOptions declares their ranges)
            from frontends.sim.simulate import SimOptions
            SimOptions(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in self.options if "." not in k})

    @property
    def label(self) -> str:
        parts = [self.trajectory if not Path(self.trajectory).suffix else Path(self.trajectory).name]
        if self.duration is not None:
            parts.append(f"{self.duration:g}s")
        if self.height is not None:
            parts.append(f"h{self.height:g}")
        if self.level != "measurement":
            parts.append(self.level)
        parts += [f"{k}={v}" for k, v in self.options]
        return " ".join(parts)

    def to_dict(self) -> dict:
        return {"trajectory": self.trajectory, "duration": self.duration, "height": self.height,
                "level": self.level, "options": dict(self.options)}


@dataclass(frozen=True)
class FlightSpec:
    """One flight of a sweep: a file (with an optional separate truth file), or a scenario + seed."""

    scenario: Scenario | None = None
    seed: int = 0
    path: str | None = None
    truth: str | None = None

    def __post_init__(self):
        if (self.scenario is None) == (self.path is None):
            raise ConfigError("sweep flight: give either a file or a scenario, not both or neither")

    @classmethod
    def file(cls, path, truth=None) -> "FlightSpec":
        return cls(path=str(Path(path).resolve()), truth=None if truth is None else str(Path(truth).resolve()))

    @classmethod
    def simulated(cls, scenario: Scenario, seed: int) -> "FlightSpec":
        return cls(scenario=scenario, seed=int(seed))

    @property
    def label(self) -> str:
        if self.path is not None:
            return Path(self.path).name
        return f"{self.scenario.label} #{self.seed}"

    @property
    def scenario_label(self) -> str:
        return "files" if self.scenario is None else self.scenario.label

    def to_dict(self) -> dict:
        """What the worker gets (plain values only)."""
        if self.path is not None:
            return {"kind": "file", "path": self.path, "truth": self.truth}
        return {"kind": "simulated", "seed": self.seed, **self.scenario.to_dict()}

    def identity(self) -> dict:
        """What the run key hashes: a file's content digest (not its path), or scenario + seed."""
        d = self.to_dict()
        if self.path is not None:
            d = {"kind": "file", "sha256": file_digest(self.path),
                 "truth_sha256": None if self.truth is None else file_digest(self.truth)}
        else:
            from frontends.sim.trajectory import PRESETS
            if self.scenario.trajectory not in PRESETS:   # a replayed trajectory file: its content
                d["trajectory"] = {"sha256": file_digest(self.scenario.trajectory)}
        return d


def dotted_to_nested(settings: dict) -> dict:
    """{"imu.gyro_sigma": 1e-3, "euler": "ZYX"} -> {"imu": {"gyro_sigma": 1e-3}, "euler": "ZYX"}."""
    out: dict = {}
    for key, value in settings.items():
        parts = str(key).split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"sweep setting {key!r}: {p!r} is both a value and a section")
        node[parts[-1]] = value
    return out


def _merge(base: dict, over: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def check_setting(key: str, value, base: dict | None = None) -> None:
    """Reject an unknown or ill-typed setting with the dotted key in the message."""
    from graph.config import Config

    if not isinstance(key, str) or not key or any(not p for p in key.split(".")):
        raise ConfigError(f"sweep setting {key!r}: not a dotted configuration key like 'imu.gyro_sigma'")
    try:
        Config.from_dict(_merge(base or {}, dotted_to_nested({key: value})), source="config")
    except ConfigError as e:
        raise ConfigError(f"sweep setting {key!r}: {e}") from None


def grid(axes: dict) -> list[dict]:
    """Every combination of the values of each key: {"a.b": [1, 2], "c.d": [3]} -> 2 settings."""
    if not axes:
        return [{}]
    keys = list(axes)
    vals = [list(v) if isinstance(v, (list, tuple)) else [v] for v in axes.values()]
    for k, v in zip(keys, vals):
        if not v:
            raise ConfigError(f"sweep grid {k!r}: no values")
    return [dict(zip(keys, combo)) for combo in itertools.product(*vals)]


def random_settings(space: dict, n: int, seed: int = 0) -> list[dict]:
    """n settings drawn from ``space``: key -> ("log", lo, hi) | ("uniform", lo, hi) | [choices].

    Log-uniform suits noise densities (they span decades). Values are rounded to 4 significant
    digits so run keys and labels stay short and a repeated draw gives the very same keys.
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(int(n)):
        s = {}
        for k, d in space.items():
            if isinstance(d, (list, tuple)) and d and d[0] in ("log", "uniform"):
                kind, lo, hi = d
                lo, hi = float(lo), float(hi)
                if not lo < hi or (kind == "log" and lo <= 0):
                    raise ConfigError(f"sweep random {k!r}: need 0 < lo < hi for log, lo < hi for uniform, got {lo}, {hi}")
                x = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if kind == "log" else float(rng.uniform(lo, hi))
                s[k] = float(f"{x:.4g}")
            elif isinstance(d, (list, tuple)) and d:
                s[k] = d[int(rng.integers(len(d)))]
            else:
                raise ConfigError(f"sweep random {k!r}: expected ('log'|'uniform', lo, hi) or a list of choices, got {d!r}")
        out.append(s)
    return out


def setting_label(settings: dict) -> str:
    if not settings:
        return "default"
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in sorted(settings.items()))


@dataclass
class SweepSpec:
    """flights × settings, the estimators to run and the base configuration under every setting.

    settings: list of {dotted key: value}; ``grid(...)`` or ``random_settings(...)`` make them;
    ``[{}]`` (the default) runs the base configuration alone — a Monte Carlo sweep.
    base_config: nested dict as in a TOML config file (``Config.from_dict``).
    """

    flights: list
    settings: list = field(default_factory=lambda: [{}])
    estimators: tuple | None = None
    mode: str = "both"
    base_config: dict = field(default_factory=dict)
    name: str = "sweep"

    def __post_init__(self):
        from graph.config import Config
        from graph.estimators.registry import select

        if not self.flights:
            raise ConfigError("sweep: no flights")
        self.settings = [dict(s) for s in (self.settings or [{}])]
        Config.from_dict(self.base_config, source="sweep base config")
        for s in self.settings:
            for k, v in s.items():
                check_setting(k, v, self.base_config)
        front = sorted({k for st in self.settings for k in st if k.split(".")[0] in FRONTEND_SECTIONS})
        if front and any(f.scenario is not None and f.scenario.level == "measurement" for f in self.flights):
            log.warning("sweep: setting %r acts in the frontends, which measurement-level flights skip: "
                        "it changes nothing there (use --level images or flight files)", front[0])
        try:
            self.estimators = tuple(select(self.estimators, self.mode))
        except ValueError as e:
            raise ConfigError(f"sweep: {e}") from None

    def config_dict(self, settings: dict) -> dict:
        return _merge(self.base_config, dotted_to_nested(settings))

    def tasks(self, out_dir=None) -> list[dict]:
        """One plain-dict task per run, in a stable order (flights outer, settings inner)."""
        from graph.config import Config

        version = tagsmooth_version()
        resolved = {}
        for i, s in enumerate(self.settings):
            cfg = self.config_dict(s)
            resolved[i] = (cfg, Config.from_dict(cfg, source="sweep").resolved())
        out = []
        seen = set()
        for f in self.flights:
            ident = f.identity()
            for i, s in enumerate(self.settings):
                cfg, res = resolved[i]
                key = _hash({"flight": ident, "config": res, "estimators": list(self.estimators),
                             "mode": self.mode, "version": version}, 20)
                if key in seen:   # the same flight twice, or two settings that resolve alike
                    continue
                seen.add(key)
                out.append({"key": key, "flight": f.to_dict(), "flight_label": f.label,
                            "scenario": f.scenario_label, "seed": f.seed if f.scenario is not None else None,
                            "settings": s, "setting_id": _hash(res, 8), "setting": setting_label(s),
                            "config": cfg, "estimators": list(self.estimators), "mode": self.mode,
                            "version": version, "out_dir": None if out_dir is None else str(Path(out_dir).resolve())})
        return out

    def to_dict(self) -> dict:
        return {"name": self.name, "flights": [f.to_dict() for f in self.flights], "settings": self.settings,
                "estimators": list(self.estimators), "mode": self.mode, "base_config": self.base_config}
