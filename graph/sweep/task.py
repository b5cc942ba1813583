"""One run of a sweep, as a worker runs it: build the flight, run the estimators, write its
record atomically.
"""
from __future__ import annotations

import json
import logging
import os
import socket
import time
from pathlib import Path

import numpy as np

from graph.sweep.spec import METRIC_COLUMNS, RECORD_FORMAT, RECORD_VERSION

log = logging.getLogger(__name__)


def _trajectory(fd: dict):
    from frontends.sim import trajectory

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
        from frontends.logs import read_flight
        return read_flight(fd["path"], truth=fd.get("truth"), config=config), None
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
        from frontends.sim.simulate import SimOptions, simulate
        return simulate(traj, None, SimOptions(seed=fd["seed"], **opts)), None
    from frontends.sim.frames import simulate_frames
    sim = simulate_frames(traj, seed=fd["seed"], **opts)
    return _sim_flight(sim, fd), list(sim.frames)


def _sim_flight(sim, fd: dict):
    """The Flight that goes with measurement-level frames (the runner asks it for the truth and
    whether there is an IMU)."""
    flight = sim.flight(f"{getattr(sim, 'name', fd['trajectory'])}-seed{fd['seed']}")
    flight.meta["seed"] = fd["seed"]
    return flight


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
    from frontends.core.files import atomic_write_bytes
    from graph.outputs.contract import to_json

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
    from graph.config import Config
    from graph.outputs.report import compute_metrics
    from graph.runner import run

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
