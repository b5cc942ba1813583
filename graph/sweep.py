"""Many flights: Monte Carlo consistency and noise tuning, run on Dask (``dask.distributed``).

A sweep is flights × settings. Flights are files, or simulated flights given by a scenario
(trajectory preset + simulator options) and a seed; settings are a grid or a random sample over
configuration keys written dotted (``imu.gyro_sigma``), applied through ``Config.from_dict`` so an
unknown key is rejected by name before anything runs.

Every (flight, setting) pair is one **run**, keyed by a stable hash of the flight (for files: their
content), the resolved configuration, the estimators and the tagsmooth version. A run is a plain
dict in and a plain dict out (no GTSAM object ever crosses a process boundary); its record is
written atomically to ``OUT/runs/<key>.json`` **by the task itself**, on the worker, the moment it
is done. That choice is what survives faults:

- a worker killed mid-run loses only that run: the scheduler reschedules it on another worker
  (up to ``distributed.scheduler.allowed-failures`` deaths); a run whose record was written just
  before its worker died is found on disk by the rescheduled task and returned, not redone;
- a killed client (Ctrl-C, lost laptop) loses nothing that finished: records are on disk already,
  not waiting in the client's memory; the next ``run_sweep`` of the same spec skips them;
- on a cluster whose workers cannot write ``OUT`` (no shared file system), the client writes the
  record it receives instead (same bytes, same atomic rename), so nothing depends on which side
  wrote it.

Records are collected into ``OUT/results.csv`` (+ ``results.parquet`` when pyarrow is installed),
``OUT/summary.json`` (per scenario, setting and estimator: mean/median/worst RMSE, ANEES with its
χ² interval, runtime), ``OUT/figures/*.png`` and ``OUT/summary.html``.

Where it runs: a ``LocalCluster`` of ``n_workers`` single-threaded worker processes by default;
``scheduler="tcp://HOST:PORT"`` sends the same tasks to an existing cluster; ``serial=True`` runs
them in this process (for the speed comparison). BLAS is pinned to one thread per worker process
(``OMP_NUM_THREADS=1`` etc. before the worker starts): two workers on two cores, not 2 × N threads.
"""
from __future__ import annotations

import argparse
import base64
import csv
import dataclasses
import hashlib
import html
import io
import itertools
import json
import logging
import math
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from frontends import FlightError

log = logging.getLogger("tagsmooth")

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


def tagsmooth_version() -> str:
    try:
        return metadata.version("tagsmooth")
    except metadata.PackageNotFoundError:
        return "0+unknown"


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


# --------------------------------------------------------------------------------------------
# What a sweep is made of: scenarios, flights, settings


def simulator_options(level: str) -> set:
    """Option names a scenario may set: ``simulate_frames`` arguments (with ``imu_noise.<field>``
    for the simulated IMU) at measurement level, ``SimOptions`` fields with images. The seed
    and the trajectory come from the sweep itself."""
    import inspect

    from frontends.config import ImuNoise
    if level == "images":
        from frontends.simulate import SimOptions
        names = {f.name for f in dataclasses.fields(SimOptions)}
    else:
        from frontends.simmeas import simulate_frames
        names = set(inspect.signature(simulate_frames).parameters) - {"traj", "calib"}
    return (names - {"seed", "imu_noise"}) | {f"imu_noise.{f.name}" for f in dataclasses.fields(ImuNoise)}


@dataclass(frozen=True)
class Scenario:
    """A family of simulated flights: a trajectory and the simulator's options; seeds pick members.

    trajectory: preset name (``frontends.trajectory.PRESETS``) or a replay file (t x y z roll
    pitch yaw). duration (s) / height (m): None keeps the preset's. level: ``"measurement"`` (tag
    poses and twists drawn directly from the truth with their covariances, by
    ``frontends.simmeas.simulate_frames``: no images, fast) or ``"images"`` (the full simulator
    ``frontends.simulate.simulate`` and the frontends on its images). options: keyword arguments
    of ``simulate_frames`` (measurement level) or fields of ``SimOptions`` (images).
    """

    trajectory: str = "figure8"
    duration: float | None = None
    height: float | None = None
    level: str = "measurement"
    options: tuple = ()          # sorted (name, value) pairs: hashable and order-free

    def __post_init__(self):
        if self.level not in LEVELS:
            raise FlightError(f"scenario {self.trajectory}: level must be one of {', '.join(LEVELS)}, got {self.level!r}")
        opts = self.options.items() if isinstance(self.options, dict) else self.options
        object.__setattr__(self, "options", tuple(sorted((str(k), v) for k, v in opts)))
        for name, value in (("duration", self.duration), ("height", self.height)):
            if value is not None and not (isinstance(value, (int, float)) and value > 0):
                raise FlightError(f"scenario {self.trajectory}: {name} must be > 0, got {value!r}")
        from frontends.trajectory import PRESETS
        if self.trajectory not in PRESETS:
            path = Path(self.trajectory)
            if not path.is_file():
                raise FlightError(f"scenario {self.trajectory!r}: not a trajectory preset ({', '.join(PRESETS)}) "
                                  "nor a trajectory file")
            object.__setattr__(self, "trajectory", str(path.resolve()))
        allowed = simulator_options(self.level)
        for k, _ in self.options:
            if k not in allowed:
                raise FlightError(f"scenario {self.trajectory}: unknown simulator option {k!r} "
                                  f"(allowed: {', '.join(sorted(allowed))})")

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
            raise FlightError("sweep flight: give either a file or a scenario, not both or neither")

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
            from frontends.trajectory import PRESETS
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
                raise FlightError(f"sweep setting {key!r}: {p!r} is both a value and a section")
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
    from frontends.config import Config

    if not isinstance(key, str) or not key or any(not p for p in key.split(".")):
        raise FlightError(f"sweep setting {key!r}: not a dotted configuration key like 'imu.gyro_sigma'")
    try:
        Config.from_dict(_merge(base or {}, dotted_to_nested({key: value})), source="config")
    except FlightError as e:
        raise FlightError(f"sweep setting {key!r}: {e}") from None


def grid(axes: dict) -> list[dict]:
    """Every combination of the values of each key: {"a.b": [1, 2], "c.d": [3]} -> 2 settings."""
    if not axes:
        return [{}]
    keys = list(axes)
    vals = [list(v) if isinstance(v, (list, tuple)) else [v] for v in axes.values()]
    for k, v in zip(keys, vals):
        if not v:
            raise FlightError(f"sweep grid {k!r}: no values")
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
                    raise FlightError(f"sweep random {k!r}: need 0 < lo < hi for log, lo < hi for uniform, got {lo}, {hi}")
                x = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if kind == "log" else float(rng.uniform(lo, hi))
                s[k] = float(f"{x:.4g}")
            elif isinstance(d, (list, tuple)) and d:
                s[k] = d[int(rng.integers(len(d)))]
            else:
                raise FlightError(f"sweep random {k!r}: expected ('log'|'uniform', lo, hi) or a list of choices, got {d!r}")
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
        from frontends.config import Config
        from .runner import select

        if not self.flights:
            raise FlightError("sweep: no flights")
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
            raise FlightError(f"sweep: {e}") from None

    def config_dict(self, settings: dict) -> dict:
        return _merge(self.base_config, dotted_to_nested(settings))

    def tasks(self, out_dir=None) -> list[dict]:
        """One plain-dict task per run, in a stable order (flights outer, settings inner)."""
        from frontends.config import Config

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


# --------------------------------------------------------------------------------------------
# One run: the task a worker executes (plain dict in, plain dict out)


def _trajectory(fd: dict):
    from frontends import trajectory

    name = fd["trajectory"]
    if name in trajectory.PRESETS:
        return trajectory.make(name, duration=fd.get("duration"), height=fd.get("height"))
    traj = trajectory.replay(name)
    if fd.get("duration") is not None and fd["duration"] < traj.duration:
        traj.duration = float(fd["duration"])
    return traj


def build_flight(fd: dict, config):
    """The flight of a task: ``(flight, frames)``; frames is None unless the measurement-level
    simulator produced the measurements itself (then the frontends are skipped)."""
    if fd["kind"] == "file":
        from frontends.readers import read_flight
        return read_flight(fd["path"], truth=fd.get("truth"), calib=config.calibration_obj(), config=config), None
    from frontends.config import ImuNoise

    traj = _trajectory(fd)
    opts = dict(fd.get("options") or {})
    # "imu_noise.gyro_sigma" options set the simulated IMU (the world), independent of the
    # estimators' imu.* settings (what they assume): tuning sweeps vary the latter only.
    imu = {k.split(".", 1)[1]: opts.pop(k) for k in list(opts) if k.startswith("imu_noise.")}
    if imu:
        opts["imu_noise"] = ImuNoise(**imu)
    opts = {k: tuple(v) if isinstance(v, list) else v for k, v in opts.items()}
    if fd["level"] == "images":
        from frontends.simulate import SimOptions, simulate
        return simulate(traj, None, SimOptions(seed=fd["seed"], **opts)), None
    from frontends.simmeas import simulate_frames
    sim = simulate_frames(traj, seed=fd["seed"], **opts)
    return _sim_flight(sim, fd), list(sim.frames)


def _sim_flight(sim, fd: dict):
    """The Flight that goes with measurement-level frames: their times, the truth, and the IMU
    samples nearest each frame (the runner asks the flight whether there is an IMU)."""
    from frontends.flight import Flight, Tags, Truth

    frames = sim.frames
    t = np.array([f.t for f in frames], dtype=float)
    tr = sim.truth
    truth = Truth(tr.t, tr.p_world_body, tr.R_world_body, tr.v_world, tr.omega_body)
    gyro = accel = None
    with_imu = [k for k, f in enumerate(frames) if f.imu is not None]
    if with_imu:
        gyro, accel = np.zeros((len(t), 3)), np.zeros((len(t), 3))
        for k in with_imu:
            gyro[k], accel[k] = frames[k].imu.gyro[-1], frames[k].imu.accel[-1]
        gyro[0], accel[0] = gyro[with_imu[0]], accel[with_imu[0]]
    return Flight(name=f"{getattr(sim, 'name', fd['trajectory'])}-seed{fd['seed']}", t=t,
                  tags=[Tags.empty() for _ in t], gyro=gyro, accel=accel, truth=truth,
                  meta={"format": "simmeas", "seed": fd["seed"]})


def _record_path(out_dir, key: str) -> Path:
    return Path(out_dir) / "runs" / f"{key}.json"


def read_record(path, key: str | None = None) -> dict | None:
    """A finished run's record, or None when it is absent or unusable (then the run is redone)."""
    path = Path(path)
    try:
        rec = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        log.warning("%s: unreadable run record (%s): the run will be redone", path, e)
        return None
    ok = (isinstance(rec, dict) and rec.get("format") == RECORD_FORMAT and rec.get("format_version") == RECORD_VERSION
          and isinstance(rec.get("rows"), list) and (key is None or rec.get("key") == key))
    if not ok:
        log.warning("%s: not a run record of this version: the run will be redone", path)
        return None
    return rec


def write_record(out_dir, rec: dict) -> Path:
    from .io import atomic_write_bytes, to_json

    path = _record_path(out_dir, rec["key"])
    atomic_write_bytes(path, (to_json(rec) + "\n").encode())
    return path


def _series(values) -> list:
    return [None if not np.isfinite(v) else round(float(v), 4) for v in np.asarray(values, float)]


def run_task(task: dict) -> dict:
    """Run one (flight, setting) pair and return its record (plain values only).

    Idempotent: when ``task["out_dir"]`` already holds this run's record, that record is returned
    (a rescheduled task after a worker died just after writing). Otherwise the record is written
    there atomically before returning, when the directory is writable from here.
    """
    out_dir = task.get("out_dir")
    if out_dir:
        old = read_record(_record_path(out_dir, task["key"]), task["key"])
        if old is not None:
            return dict(old, reused=True, written=True)
    from frontends.config import Config
    from .report import compute_metrics
    from .runner import run

    t_start, cpu_start = time.perf_counter(), time.process_time()
    config = Config.from_dict(task["config"], source=f"run {task['key']}")
    flight, frames = build_flight(task["flight"], config)
    t_built = time.perf_counter()
    kwargs = {"frames": frames} if frames is not None else {}
    result = run(flight, config, estimators=task["estimators"], mode=task["mode"], **kwargs)
    m, errs, _ = compute_metrics(result)
    runtime, cpu = time.perf_counter() - t_start, time.process_time() - cpu_start
    t0 = float(flight.t[0]) if len(flight) else 0.0
    rows, series = [], {}
    for name, e in m["estimates"].items():
        row = {k: e.get(k) for k in METRIC_COLUMNS if k in e}
        err = errs.get(name)
        for key in ("nees_pose", "nees"):
            arr = getattr(err, key) if err is not None else np.zeros(0)
            row[f"{key}_n"] = int(np.sum(np.isfinite(arr)))
            row.setdefault(f"{key}_mean", None)
        if name in result.latencies:
            row["estimator_runtime_s"] = float(np.sum(result.latencies[name]))
            row["step_median_ms"] = m["timing"].get(f"{name}_step_median_ms")
        elif name == "smoother":
            row["estimator_runtime_s"] = m["timing"].get("offline_s")
        elif name == "vision":
            row["estimator_runtime_s"] = m["timing"].get("frontends_s")
        row["estimator"] = name
        rows.append(row)
        if err is not None and row["nees_pose_n"]:
            series[name] = {"t": _series(err.t - t0), "nees_pose": _series(err.nees_pose), "nees": _series(err.nees)}
    rec = {
        "format": RECORD_FORMAT, "format_version": RECORD_VERSION, "key": task["key"],
        "flight": task["flight"], "flight_label": task["flight_label"], "flight_name": m["flight"],
        "scenario": task["scenario"], "seed": task["seed"], "settings": task["settings"],
        "setting_id": task["setting_id"], "setting": task["setting"], "estimators": task["estimators"],
        "mode": task["mode"], "version": task["version"], "rows": rows, "nees_series": series,
        "has_truth": m["has_truth"], "timing": m["timing"], "build_s": t_built - t_start, "runtime_s": runtime,
        "cpu_s": cpu,   # runtime much above cpu: the worker waited for a core (a busy machine)
        "worker": f"{socket.gethostname()}:{os.getpid()}",
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS"),
        "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    written = False
    if out_dir:
        try:
            write_record(out_dir, rec)
            written = True
        except OSError as e:   # a worker that cannot see OUT: the client writes the record
            log.warning("run %s: cannot write its record on the worker (%s); the client will", task["key"], e)
    return dict(rec, written=written)


# --------------------------------------------------------------------------------------------
# Running many: serial, LocalCluster, or an existing scheduler


@dataclass
class SweepResult:
    """What ``run_sweep`` gives back. table: one row per run and estimator (results.csv)."""

    table: list
    summary: dict
    out_dir: Path
    computed: int = 0           # runs executed now
    skipped: int = 0            # runs whose record existed already
    failed: list = field(default_factory=list)   # (key, flight label, setting, error)
    wall_s: float = 0.0
    startup_s: float = 0.0      # cluster start (0 for serial or an external scheduler)
    where: str = ""
    paths: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.failed


def _failure(task: dict, err: str, out_dir) -> tuple:
    from .io import atomic_write_bytes, to_json
    rec = {"key": task["key"], "flight": task["flight_label"], "setting": task["setting"], "error": err,
           "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    try:
        atomic_write_bytes(Path(out_dir) / "runs" / "failed" / f"{task['key']}.json", (to_json(rec) + "\n").encode())
    except OSError:
        pass
    log.error("run %s (%s, %s) failed: %s", task["key"], task["flight_label"], task["setting"], err)
    return (task["key"], task["flight_label"], task["setting"], err)


def _cluster(n_workers: int):
    """A LocalCluster of single-threaded worker processes with BLAS pinned to one thread."""
    import dask
    from dask.distributed import LocalCluster

    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    env.update(THREAD_ENV)
    env.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")   # workers: no start-up chatter on stderr
    # pre-spawn-environ is applied before the worker process starts, so numpy's OpenBLAS sees it.
    with dask.config.set({"distributed.nanny.pre-spawn-environ": env}):
        return LocalCluster(n_workers=int(n_workers), threads_per_worker=1, processes=True,
                            dashboard_address=None, silence_logs=logging.ERROR)


def run_sweep(spec: SweepSpec, out_dir, scheduler: str | None = None, n_workers: int = 2, progress=None,
              serial: bool = False, retries: int = 1, client=None) -> SweepResult:
    """Run every run of ``spec`` not finished yet, then collect all of them into the outputs.

    scheduler: None -> a LocalCluster of ``n_workers`` processes; "tcp://HOST:PORT" -> that
    cluster (its workers must be able to import tagsmooth and read file flights at the same
    paths). serial: run in this process instead. client: an existing ``dask.distributed.Client``.
    progress: ``progress(stage, done, total)``. retries: extra attempts for a run that raised
    (a dead worker is handled by the scheduler, which reschedules its run elsewhere).
    Interrupting (KeyboardInterrupt) keeps every finished run; calling again resumes.
    """
    out_dir = Path(out_dir)
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    from .io import atomic_write_bytes, to_json
    atomic_write_bytes(out_dir / "sweep.json", (to_json(spec.to_dict()) + "\n").encode())
    tasks = spec.tasks(out_dir)
    todo = [t for t in tasks if read_record(_record_path(out_dir, t["key"]), t["key"]) is None]
    res = SweepResult([], {}, out_dir, skipped=len(tasks) - len(todo))
    log.info("sweep %s: %d runs (%d flights x %d settings), %d finished already, %d to run",
             spec.name, len(tasks), len(spec.flights), len(spec.settings), res.skipped, len(todo))
    done = res.skipped
    if progress is not None:
        progress("sweep", done, len(tasks))

    def finished(task, rec):
        nonlocal done
        if not rec.get("written") or read_record(_record_path(out_dir, task["key"]), task["key"]) is None:
            # The worker could not write it (or wrote it on a disk this machine does not see).
            write_record(out_dir, {k: v for k, v in rec.items() if k not in ("written", "reused")})
        stale = out_dir / "runs" / "failed" / f"{task['key']}.json"
        if stale.exists():     # it failed once, and has now succeeded
            stale.unlink(missing_ok=True)
        if rec.get("reused"):
            res.skipped += 1
        else:
            res.computed += 1
        done += 1
        if progress is not None:
            progress("sweep", done, len(tasks))

    t0 = time.perf_counter()
    if todo and serial:
        res.where = "serial (this process)"
        for task in todo:
            try:
                rec = run_task(task)
            except KeyboardInterrupt:
                raise
            except Exception as e:   # one bad run does not end the sweep; it is listed and retried on resume
                res.failed.append(_failure(task, f"{type(e).__name__}: {e}", out_dir))
                continue
            finished(task, rec)
    elif todo:
        res.where, res.startup_s = _run_dask(todo, scheduler, n_workers, retries, client, finished, res, out_dir)
    res.wall_s = time.perf_counter() - t0
    collect(spec, out_dir, res, tasks)
    return res


def _run_dask(todo, scheduler, n_workers, retries, client, finished, res, out_dir):
    from dask.distributed import Client, as_completed

    t0 = time.perf_counter()
    cluster, own_client = None, client is None
    # Dask logs every worker start and stop at INFO through the root logger the CLI configures:
    # keep its warnings (a worker that died), not the chatter.
    dlog = logging.getLogger("distributed")
    old_level = dlog.level
    if dlog.getEffectiveLevel() < logging.WARNING:
        dlog.setLevel(logging.WARNING)
    if client is None:
        if scheduler is None:
            cluster = _cluster(n_workers)
            client = Client(cluster)
            where = f"LocalCluster, {n_workers} worker processes x 1 thread"
        else:
            try:
                client = Client(scheduler, timeout="20s")
            except OSError as e:
                raise FlightError(f"--scheduler {scheduler}: cannot connect: {e}") from None
            where = f"scheduler {scheduler}"
    else:
        where = f"client {client.scheduler.address}"
    startup = time.perf_counter() - t0 if cluster is not None else 0.0
    try:
        n = len(client.scheduler_info().get("workers", {}))
        log.info("sweep on %s (%d workers now)", where, n)
        # The dask key is the run key: the same run submitted twice (two clients, a resumed
        # sweep racing an old one) is computed once by the cluster.
        futures = {}
        for task in todo:
            fut = client.submit(run_task, task, key=f"tagsmooth-run-{task['key']}", pure=False, retries=retries)
            futures[fut] = task
        for fut in as_completed(list(futures)):
            task = futures.pop(fut)
            try:
                rec = fut.result()
            except Exception as e:   # the run raised on every attempt, or killed allowed-failures workers
                res.failed.append(_failure(task, f"{type(e).__name__}: {e}", out_dir))
                continue
            finally:
                fut.release()        # nothing of a finished run stays on the cluster to be recomputed
            finished(task, rec)
    finally:
        if own_client:
            client.close()
        if cluster is not None:
            cluster.close()
        dlog.setLevel(old_level)
    return where, startup


# --------------------------------------------------------------------------------------------
# Collecting: the table, the summary, the figures, the page


def _table(records: list, setting_keys: list) -> list:
    rows = []
    for rec in records:
        for r in rec["rows"]:
            row = {"key": rec["key"], "scenario": rec["scenario"], "flight": rec["flight_label"], "seed": rec["seed"],
                   "setting_id": rec["setting_id"], "setting": rec["setting"], "estimator": r["estimator"]}
            for k in setting_keys:
                row[k] = rec["settings"].get(k)
            for k in METRIC_COLUMNS:
                row[k] = r.get(k)
            row["runtime_s"] = rec["runtime_s"]
            row["worker"] = rec["worker"]
            rows.append(row)
    return rows


def _csv_text(rows: list, columns: list) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    return buf.getvalue()


def _write_parquet(rows: list, columns: list, path: Path) -> bool:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    try:
        table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows])
    except (pa.ArrowInvalid, pa.ArrowTypeError) as e:   # e.g. a setting column mixing strings and numbers
        log.warning("%s: not written (%s); results.csv has every row", path, e)
        return False
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return True


def _stats(v) -> dict:
    v = np.asarray([x for x in v if x is not None and np.isfinite(x)], float)
    if not v.size:
        return {"mean": None, "median": None, "worst": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "worst": float(v.max())}


def consistency(nees_means, nees_counts, dof: int, p: float = 0.95) -> dict:
    """ANEES over runs (every NEES value of every run weighted alike) with its χ² interval.

    The interval assumes independent NEES values; values of one run are correlated in time, so
    a consistent estimator can fall outside it on long runs. ``runs_inside`` counts runs whose
    own mean NEES lies in its own interval, a check that does not pool runs.
    """
    from .evaluate import chi2_interval

    pairs = [(m, int(n)) for m, n in zip(nees_means, nees_counts) if m is not None and n and np.isfinite(m)]
    if not pairs:
        return {"anees": None, "dof": dof, "n": 0}
    n = sum(c for _, c in pairs)
    anees = sum(m * c for m, c in pairs) / n
    lo, hi = chi2_interval(dof, n, p)
    inside = sum(1 for m, c in pairs if chi2_interval(dof, c, p)[0] <= m <= chi2_interval(dof, c, p)[1])
    verdict = "consistent" if lo <= anees <= hi else ("overconfident" if anees > hi else "conservative")
    return {"anees": anees, "dof": dof, "n": n, "runs": len(pairs), "interval": [lo, hi], "p": p,
            "verdict": verdict, "runs_inside": inside, "ratio_to_dof": anees / dof}


def summarize(records: list) -> dict:
    """Per scenario, setting and estimator: RMSE statistics, ANEES with χ² interval, runtime."""
    groups: dict = {}
    for rec in records:
        for r in rec["rows"]:
            g = groups.setdefault((rec["scenario"], rec["setting_id"], r["estimator"]),
                                  {"scenario": rec["scenario"], "setting_id": rec["setting_id"],
                                   "setting": rec["setting"], "settings": rec["settings"],
                                   "estimator": r["estimator"], "rows": [], "runtime": []})
            g["rows"].append(r)
            g["runtime"].append(rec["runtime_s"])
    out = []
    for g in groups.values():
        rows, runtime = g.pop("rows"), g.pop("runtime")
        s = dict(g, runs=len(rows))
        for k in RMSE_KEYS:
            s[k] = _stats([r.get(k) for r in rows])
        s["nees_pose"] = consistency([r.get("nees_pose_mean") for r in rows], [r.get("nees_pose_n") for r in rows], 6)
        s["nees"] = consistency([r.get("nees_mean") for r in rows], [r.get("nees_n") for r in rows], 9)
        s["runtime_s"] = _stats(runtime)
        s["estimator_runtime_s"] = _stats([r.get("estimator_runtime_s") for r in rows])
        out.append(s)
    out.sort(key=lambda s: (s["scenario"], s["setting"], s["estimator"]))
    best = {}
    for s in out:   # the tuning answer: per scenario and estimator, the setting with the lowest mean position RMSE
        m = s["position_rmse_m"]["mean"]
        k = (s["scenario"], s["estimator"])
        if m is not None and (k not in best or m < best[k]["position_rmse_m"]):
            best[k] = {"scenario": s["scenario"], "estimator": s["estimator"], "setting": s["setting"],
                       "settings": s["settings"], "position_rmse_m": m, "anees_pose": s["nees_pose"].get("anees")}
    return {"groups": out, "best": list(best.values()), "runs": len(records)}


def anees_over_time(records: list, estimator: str, key: str = "nees_pose", dof: int = 6, p: float = 0.95) -> dict:
    """Monte Carlo ANEES per time step (Bar-Shalom's test): at each frame index k, the mean NEES
    over the runs that have it, with the χ² interval of that many values; about 95 % of the
    steps of a consistent estimator lie inside. t: the runs' mean time of frame k (s from start).
    Frame index, not time bins: jittered frame times would put 0..3 values of a run in a bin."""
    from .evaluate import chi2_interval

    series = [r["nees_series"][estimator] for r in records if r.get("nees_series", {}).get(estimator)]
    if not series:
        return {}
    n = max(len(s[key]) for s in series)
    V = np.full((len(series), n), np.nan)
    T = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        V[i, :len(s[key])] = [np.nan if x is None else x for x in s[key]]
        T[i, :len(s["t"])] = [np.nan if x is None else x for x in s["t"]]
    cnt = np.sum(np.isfinite(V), axis=0)
    keep = cnt > 0
    if keep.sum() < 2:
        return {}
    with np.errstate(invalid="ignore"):
        anees = np.nanmean(V[:, keep], axis=0)
        t = np.nanmean(T[:, keep], axis=0)
    lo_hi = np.array([chi2_interval(dof, int(c), p) for c in cnt[keep]])
    inside = (anees >= lo_hi[:, 0]) & (anees <= lo_hi[:, 1])
    return {"t": t, "k": np.flatnonzero(keep), "anees": anees, "count": cnt[keep], "lo": lo_hi[:, 0],
            "hi": lo_hi[:, 1], "fraction_inside": float(inside.mean()), "runs": len(series), "dof": dof}


def _auto_log(ax) -> None:
    """Log scale when the NEES values span a decade or more (an inconsistent estimator's do)."""
    lo, hi = ax.get_ylim()
    if lo > 0 and hi / lo > 10:
        ax.set_yscale("log")


def _figures(records: list, summary: dict) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .evaluate import chi2_interval
    from .plots import _color, png_bytes

    figs = {}
    combos = sorted({(r["scenario"], r["setting_id"], r["setting"]) for r in records}, key=lambda c: (c[0], c[2]))
    if not combos:
        return figs
    shown = combos[:6]
    est_names = sorted({row["estimator"] for r in records for row in r["rows"] if row.get("nees_pose_mean") is not None})
    if est_names:
        # ANEES vs run: each run's mean pose NEES, with that run's χ² interval as bars.
        fig, axes = plt.subplots(len(shown), 1, figsize=(10, 3.0 * len(shown) + 0.6), squeeze=False)
        for ax, (scen, sid, slabel) in zip(axes[:, 0], shown):
            recs = [r for r in records if r["scenario"] == scen and r["setting_id"] == sid]
            for j, name in enumerate(est_names):
                xs, ys, los, his = [], [], [], []
                for i, r in enumerate(recs):
                    row = next((x for x in r["rows"] if x["estimator"] == name), None)
                    if row and row.get("nees_pose_mean") is not None and row.get("nees_pose_n"):
                        lo, hi = chi2_interval(6, row["nees_pose_n"])
                        xs.append(i + (j - len(est_names) / 2) * 0.08)
                        ys.append(row["nees_pose_mean"])
                        los.append(lo)
                        his.append(hi)
                if xs:
                    ax.plot(xs, ys, "o", ms=4, color=_color(name), label=name)
                    ax.vlines(xs, los, his, color=_color(name), alpha=0.25, lw=3)
            g = next((s for s in summary["groups"] if s["scenario"] == scen and s["setting_id"] == sid
                      and s["nees_pose"].get("anees") is not None), None)
            ax.axhline(6, color="k", lw=1, ls="--", label="dof = 6")
            if g:
                lo, hi = g["nees_pose"]["interval"]
                ax.axhspan(lo, hi, color="k", alpha=0.1, label="χ² 95 % (all runs pooled)")
            _auto_log(ax)
            ax.set_xlabel("run")
            ax.set_ylabel("mean pose NEES")
            ax.set_title(f"{scen} — {slabel}", fontsize=10)
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7, ncol=3, loc="best")
        fig.suptitle("NEES per run, with each run's χ² 95 % interval (bars)")
        fig.tight_layout()
        figs["anees_runs.png"] = png_bytes(fig)
        plt.close(fig)
        # Monte Carlo ANEES over time for the first (scenario, setting).
        scen, sid, slabel = shown[0]
        recs = [r for r in records if r["scenario"] == scen and r["setting_id"] == sid]
        fig, ax = plt.subplots(figsize=(10, 3.6))
        drew = False
        for name in est_names:
            a = anees_over_time(recs, name)
            if a:
                ax.plot(a["t"], a["anees"], lw=1, color=_color(name), label=f"{name} ({100 * a['fraction_inside']:.0f} % inside)")
                drew = True
                lo, hi = a["lo"], a["hi"]
                tt = a["t"]
        if drew:
            ax.fill_between(tt, lo, hi, color="k", alpha=0.12, step="mid", label=f"χ² 95 % interval, {len(recs)} runs")
            ax.axhline(6, color="k", lw=1, ls="--")
            _auto_log(ax)
            ax.set_xlabel("t [s]")
            ax.set_ylabel("ANEES (pose, 6 dof)")
            ax.set_title(f"Monte Carlo ANEES over time — {scen}, {slabel}", fontsize=10)
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7, loc="best")
            fig.tight_layout()
            figs["anees_time.png"] = png_bytes(fig)
        plt.close(fig)
    settings = sorted({(s["setting_id"], s["setting"]) for s in summary["groups"]}, key=lambda x: x[1])
    if len(settings) > 1:
        # Tuning: mean position RMSE and ANEES per setting, one line per (scenario, estimator).
        fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
        xi = {sid: i for i, (sid, _) in enumerate(settings)}
        scens = sorted({s["scenario"] for s in summary["groups"]})
        for (scen, name) in sorted({(s["scenario"], s["estimator"]) for s in summary["groups"]}):
            ls = ("-", "--", ":", "-.")[scens.index(scen) % 4]   # colour: estimator; line: scenario
            gs = sorted((s for s in summary["groups"] if s["scenario"] == scen and s["estimator"] == name),
                        key=lambda s: xi[s["setting_id"]])
            x = [xi[s["setting_id"]] for s in gs]
            rm = [np.nan if s["position_rmse_m"]["mean"] is None else 100 * s["position_rmse_m"]["mean"] for s in gs]
            an = [np.nan if s["nees_pose"].get("anees") is None else s["nees_pose"]["anees"] for s in gs]
            lab = name if len({s["scenario"] for s in summary["groups"]}) == 1 else f"{name} ({scen})"
            axes[0].plot(x, rm, marker="o", ls=ls, color=_color(name), label=lab)
            if np.any(np.isfinite(an)):
                axes[1].plot(x, an, marker="o", ls=ls, color=_color(name))
        axes[1].axhline(6, color="k", lw=1, ls="--")
        axes[0].set_ylabel("mean position RMSE [cm]")
        axes[1].set_ylabel("ANEES (pose, 6 dof)")
        _auto_log(axes[1])
        axes[1].set_xticks(range(len(settings)))
        axes[1].set_xticklabels([lab for _, lab in settings], rotation=30, ha="right", fontsize=7)
        for ax in axes:
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=2)
        fig.suptitle("settings compared")
        fig.tight_layout()
        figs["settings.png"] = png_bytes(fig)
        plt.close(fig)
    return figs


def _fmt(v, scale=1.0, d=2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{d}f}"


def render_summary_html(summary: dict, figs: dict, meta: dict) -> str:
    rows = []
    for s in summary["groups"]:
        np_, nf = s["nees_pose"], s["nees"]

        def nees_cell(c):
            if c.get("anees") is None:
                return "<td>–</td><td>–</td>"
            lo, hi = c["interval"]
            cls = {"consistent": "ok", "overconfident": "bad", "conservative": "cons"}[c["verdict"]]
            return f"<td class='{cls}'>{c['anees']:.2f}</td><td>[{lo:.2f}, {hi:.2f}] {c['verdict']}</td>"

        rows.append(
            f"<tr><td>{html.escape(s['scenario'])}</td><td>{html.escape(s['setting'])}</td>"
            f"<td><b>{html.escape(s['estimator'])}</b></td><td>{s['runs']}</td>"
            + "".join(f"<td>{_fmt(s['position_rmse_m'][k], 100)}</td>" for k in ("mean", "median", "worst"))
            + f"<td>{_fmt(s['rotation_rmse_deg']['mean'], 1, 3)}</td><td>{_fmt(s['velocity_rmse_mps']['mean'], 100)}</td>"
            + nees_cell(np_) + nees_cell(nf)
            + f"<td>{_fmt(s['estimator_runtime_s']['mean'], 1, 3)}</td></tr>")
    best = "".join(f"<tr><td>{html.escape(b['scenario'])}</td><td>{html.escape(b['estimator'])}</td>"
                   f"<td>{html.escape(b['setting'])}</td><td>{_fmt(b['position_rmse_m'], 100)}</td>"
                   f"<td>{_fmt(b['anees_pose'])}</td></tr>" for b in summary["best"])
    imgs = "".join(f"<figure><img alt='{html.escape(n)}' src='data:image/png;base64,{base64.b64encode(d).decode()}'>"
                   f"<figcaption>{html.escape(n)}</figcaption></figure>" for n, d in figs.items())
    failed = ""
    if meta.get("failed"):
        failed = "<h2>Failed runs</h2><ul>" + "".join(
            f"<li>{html.escape(k)}: {html.escape(f)}, {html.escape(s)}: {html.escape(e)}</li>" for k, f, s, e in meta["failed"]) + "</ul>"
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>tagsmooth sweep: {html.escape(meta['name'])}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5rem auto; max-width: 1300px; padding: 0 1rem; color: #222; }}
table {{ border-collapse: collapse; font-size: .85rem; margin: .5rem 0; }}
td, th {{ border: 1px solid #ddd; padding: .2rem .5rem; text-align: right; }} th {{ background: #f6f6f6; }}
td:nth-child(-n+3) {{ text-align: left; }} .ok {{ background: #e6f4ea; }} .bad {{ background: #fde8e8; }}
.cons {{ background: #fff4d6; }} img {{ max-width: 100%; }} figcaption {{ color: #666; font-size: .8rem; }}
</style></head><body>
<h1>tagsmooth sweep — {html.escape(meta['name'])}</h1>
<p>{meta['runs']} runs ({meta['computed']} computed now, {meta['skipped']} found finished) on {html.escape(meta['where'] or '–')};
wall time {meta['wall_s']:.1f} s. RMSE against truth, no alignment. ANEES: NEES averaged over every frame of every
run; χ² 95 % interval for that many independent values (green inside, red above = overconfident, yellow below = conservative).</p>
<h2>Per scenario, setting and estimator</h2>
<table><tr><th>scenario</th><th>setting</th><th>estimator</th><th>runs</th><th>pos RMSE mean [cm]</th><th>median</th>
<th>worst</th><th>rot RMSE mean [deg]</th><th>vel RMSE mean [cm/s]</th><th>ANEES pose (6)</th><th>interval</th>
<th>ANEES full (9)</th><th>interval</th><th>estimator time / run [s]</th></tr>
{''.join(rows)}</table>
<h2>Best setting per estimator (lowest mean position RMSE)</h2>
<table><tr><th>scenario</th><th>estimator</th><th>setting</th><th>pos RMSE [cm]</th><th>ANEES pose</th></tr>{best}</table>
{failed}
<h2>Figures</h2>
{imgs}
<p style="color:#888;font-size:.8rem">tagsmooth {html.escape(meta['version'])}</p>
</body></html>
"""


def collect(spec: SweepSpec, out_dir, res: SweepResult | None = None, tasks=None) -> SweepResult:
    """Read the records of ``spec``'s runs from ``out_dir`` and write results.csv (+ parquet),
    summary.json, figures/*.png and summary.html. Runs without a record are left out (and listed)."""
    from .io import atomic_write_bytes, to_json

    out_dir = Path(out_dir)
    res = res or SweepResult([], {}, out_dir)
    tasks = tasks if tasks is not None else spec.tasks(out_dir)
    records = [r for r in (read_record(_record_path(out_dir, t["key"]), t["key"]) for t in tasks) if r is not None]
    setting_keys = sorted({k for s in spec.settings for k in s})
    res.table = _table(records, setting_keys)
    columns = list(ID_COLUMNS) + setting_keys + [c for c in METRIC_COLUMNS]
    atomic_write_bytes(out_dir / "results.csv", _csv_text(res.table, columns).encode())
    res.paths = {"results_csv": out_dir / "results.csv", "runs": out_dir / "runs"}
    if _write_parquet(res.table, columns, out_dir / "results.parquet"):
        res.paths["results_parquet"] = out_dir / "results.parquet"
    summary = summarize(records)
    mc = {}
    for scen, sid in sorted({(r["scenario"], r["setting_id"]) for r in records}):
        recs = [r for r in records if r["scenario"] == scen and r["setting_id"] == sid]
        for name in sorted({k for r in recs for k in r.get("nees_series", {})}):
            a = anees_over_time(recs, name)
            if a:
                mc.setdefault(f"{scen} | {recs[0]['setting']}", {})[name] = {
                    "runs": a["runs"], "steps": int(len(a["t"])), "fraction_inside": a["fraction_inside"]}
    summary.update({"name": spec.name, "monte_carlo_steps": mc, "missing": len(tasks) - len(records),
                    "computed": res.computed, "skipped": res.skipped, "failed": [list(f) for f in res.failed],
                    "wall_s": res.wall_s, "startup_s": res.startup_s, "where": res.where,
                    "version": tagsmooth_version()})
    res.summary = summary
    figs = _figures(records, summary)
    for name, data in figs.items():
        atomic_write_bytes(out_dir / "figures" / name, data)
    atomic_write_bytes(out_dir / "summary.json", (to_json(summary) + "\n").encode())
    meta = {"name": spec.name, "runs": len(records), "computed": res.computed, "skipped": res.skipped,
            "where": res.where, "wall_s": res.wall_s, "version": tagsmooth_version(), "failed": res.failed}
    atomic_write_bytes(out_dir / "summary.html", render_summary_html(summary, figs, meta).encode())
    res.paths.update({"summary_json": out_dir / "summary.json", "summary_html": out_dir / "summary.html"})
    return res


# --------------------------------------------------------------------------------------------
# Monte Carlo consistency: the first sweep users get


def monte_carlo(scenario, n: int, out_dir, seed0: int = 0, settings: list | None = None, estimators=None,
                base_config: dict | None = None, scheduler=None, n_workers: int = 2, serial: bool = False,
                progress=None, client=None) -> SweepResult:
    """N simulated flights of ``scenario`` (a Scenario or a trajectory preset name), seeds
    seed0 .. seed0+n-1, through both estimators; ANEES with χ² bounds in summary.json and plotted
    (figures/anees_runs.png, figures/anees_time.png)."""
    if isinstance(scenario, str):
        scenario = Scenario(scenario)
    scenarios = scenario if isinstance(scenario, (list, tuple)) else [scenario]
    flights = [FlightSpec.simulated(s, seed) for s in scenarios for seed in range(seed0, seed0 + int(n))]
    spec = SweepSpec(flights, settings or [{}], estimators=estimators, base_config=base_config or {},
                     name=f"monte-carlo {', '.join(s.label for s in scenarios)} x{n}")
    return run_sweep(spec, out_dir, scheduler=scheduler, n_workers=n_workers, progress=progress, serial=serial,
                     client=client)


# --------------------------------------------------------------------------------------------
# Command line: tagsmooth sweep


def parse_value(text: str):
    """A setting value from the command line: int, float, true/false, or a string."""
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    return t


def parse_seeds(text: str) -> list[int]:
    """'0-39' -> 0..39; '1,3,10-12' -> [1, 3, 10, 11, 12]."""
    out = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else part[1:].split("-", 1)
                a, b = int(a), int(b)
                if b < a:
                    raise ValueError
                out.extend(range(a, b + 1))
            elif part:
                out.append(int(part))
        except ValueError:
            raise FlightError(f"--seeds: {part!r} is not a seed or a range like 0-39") from None
    if not out:
        raise FlightError("--seeds: no seeds")
    return list(dict.fromkeys(out))


def _key_value(text: str, flag: str) -> tuple[str, str]:
    if "=" not in text:
        raise FlightError(f"{flag} {text!r}: expected KEY=VALUE")
    k, v = text.split("=", 1)
    return k.strip(), v


def parse_grid(items) -> dict:
    axes = {}
    for it in items or []:
        k, v = _key_value(it, "--grid")
        axes[k] = [parse_value(x) for x in v.split(",") if x.strip()]
    return axes


def parse_random(items) -> dict:
    """'imu.gyro_sigma=log:1e-4:1e-2', 'smoother.huber_k=uniform:1:3', 'ekf.variant=filter1,filter2'."""
    space = {}
    for it in items or []:
        k, v = _key_value(it, "--random")
        head = v.split(":", 1)[0]
        if head in ("log", "uniform"):
            parts = v.split(":")
            if len(parts) != 3:
                raise FlightError(f"--random {it!r}: expected {head}:LO:HI")
            try:
                space[k] = (head, float(parts[1]), float(parts[2]))
            except ValueError:
                raise FlightError(f"--random {it!r}: LO and HI must be numbers") from None
        else:
            space[k] = [parse_value(x) for x in v.split(",") if x.strip()]
    return space


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sweep", help="many flights x settings on Dask: Monte Carlo consistency, noise tuning",
        description="Run flights (files, or simulated by scenario and seed) x settings (a grid or a random "
                    "sample of configuration keys) on a Dask cluster; collect every run's metrics into "
                    "OUT/results.csv and a summary (summary.json, summary.html, figures). Finished runs are "
                    "kept in OUT/runs and skipped when the same command runs again.")
    p.add_argument("flights", nargs="*", metavar="FLIGHT",
                   help="flight files; a vision-estimate file with its Vicon file as VISION.mat,VICON.mat")
    p.add_argument("--scenario", action="append", default=[],
                   help="simulated flights: trajectory preset (hover, figure8, lawnmower, fast_yaw) or replay file; "
                        "comma-separated or repeated")
    p.add_argument("--seeds", default="0-9", help="seeds of the simulated flights, e.g. 0-39 or 1,5,7 (default: %(default)s)")
    p.add_argument("--duration", type=float, default=None, help="simulated flight length, s (default: the preset's)")
    p.add_argument("--height", type=float, default=None, help="simulated flight height, m")
    p.add_argument("--level", choices=LEVELS, default="measurement",
                   help="measurement: tag poses and twists drawn from the truth (fast); images: full simulator and "
                        "frontends (default: %(default)s)")
    p.add_argument("--sim", action="append", default=[], metavar="KEY=VALUE",
                   help="simulator option (SimOptions field, or simulate_frames argument for --level measurement)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a setting axis, e.g. imu.gyro_sigma=1e-3,2e-3; repeated axes make a grid")
    p.add_argument("--random", action="append", default=[], metavar="KEY=DIST",
                   help="a randomly sampled setting: log:LO:HI, uniform:LO:HI or V1,V2,... (with --samples)")
    p.add_argument("--samples", type=int, default=10, help="random settings to draw (default: %(default)s)")
    p.add_argument("--sample-seed", type=int, default=0, help="seed of the random settings")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="base setting under every run")
    p.add_argument("--config", help="TOML configuration under every run")
    p.add_argument("--estimators", nargs="+", metavar="NAME",
                   help="subset of: vision ekf ekf_twist smoother_online smoother_fixed_lag smoother")
    p.add_argument("--mode", choices=("online", "offline", "both"), default="both")
    p.add_argument("--out", default="tagsmooth-sweep", help="output directory (default: %(default)s)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask scheduler (default: a LocalCluster)")
    where.add_argument("--serial", action="store_true", help="run everything in this process (speed comparison)")
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default: %(default)s)")
    p.add_argument("--retries", type=int, default=1, help="extra attempts for a run that raised (default: %(default)s)")
    p.set_defaults(func=cmd_sweep)
    return p


def spec_from_args(args) -> SweepSpec:
    import tomllib

    base = {}
    if args.config:
        try:
            base = tomllib.loads(Path(args.config).read_text())
        except (OSError, UnicodeDecodeError) as e:
            raise FlightError(f"{args.config}: cannot read config: {e}") from None
        except tomllib.TOMLDecodeError as e:
            raise FlightError(f"{args.config}: not valid TOML: {e}") from None
    for it in args.set:
        k, v = _key_value(it, "--set")
        check_setting(k, parse_value(v), base)
        base = _merge(base, dotted_to_nested({k: parse_value(v)}))
    flights = []
    for f in args.flights:
        path, _, truth = f.partition(",")
        flights.append(FlightSpec.file(path, truth or None))
    options = dict(_key_value(it, "--sim") for it in args.sim)
    options = {k: [parse_value(x) for x in v.split(",")] if "," in v else parse_value(v) for k, v in options.items()}
    scen_names = [s.strip() for item in args.scenario for s in item.split(",") if s.strip()]
    if scen_names:
        seeds = parse_seeds(args.seeds)
        for name in scen_names:
            sc = Scenario(name, args.duration, args.height, args.level, options)
            flights += [FlightSpec.simulated(sc, s) for s in seeds]
    if not flights:
        raise FlightError("sweep: no flights: give FLIGHT files or --scenario NAME")
    if args.random and args.grid:
        raise FlightError("sweep: give --grid or --random, not both")
    settings = random_settings(parse_random(args.random), args.samples, args.sample_seed) if args.random else grid(parse_grid(args.grid))
    if args.workers < 1:
        raise FlightError(f"--workers: must be >= 1, got {args.workers}")
    name = ", ".join(scen_names) or f"{len(flights)} files"
    return SweepSpec(flights, settings, estimators=args.estimators, mode=args.mode, base_config=base, name=name)


def cmd_sweep(args) -> int:
    spec = spec_from_args(args)
    progress = None
    if not getattr(args, "quiet", False):
        from .cli import Progress
        progress = Progress()
    try:
        res = run_sweep(spec, args.out, scheduler=args.scheduler, n_workers=args.workers, progress=progress,
                        serial=args.serial, retries=args.retries)
    except KeyboardInterrupt:
        n = len(list((Path(args.out) / "runs").glob("*.json")))
        print(f"tagsmooth sweep: interrupted: {n} finished runs are kept in {Path(args.out) / 'runs'}; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    if not getattr(args, "quiet", False):
        print(f"{res.computed} runs computed, {res.skipped} already finished, {len(res.failed)} failed; "
              f"{res.wall_s:.1f} s on {res.where or 'nothing to run'}")
        print(f"{'scenario':<22}{'setting':<28}{'estimator':<18}{'pos RMSE [cm] mean/med/worst':>30}{'ANEES pose':>12}  verdict")
        for s in res.summary["groups"]:
            r = s["position_rmse_m"]
            c = s["nees_pose"]
            print(f"{s['scenario'][:21]:<22}{s['setting'][:27]:<28}{s['estimator']:<18}"
                  f"{_fmt(r['mean'], 100) + ' / ' + _fmt(r['median'], 100) + ' / ' + _fmt(r['worst'], 100):>30}"
                  f"{_fmt(c.get('anees')):>12}  {c.get('verdict', '-')}")
        print(f"outputs in {Path(args.out).resolve()} (results.csv, summary.json, summary.html)")
    if res.failed:
        print(f"tagsmooth sweep: {len(res.failed)} runs failed (see {Path(args.out) / 'runs' / 'failed'}); "
              "run the same command again to retry them", file=sys.stderr)
        return 1
    return 0
