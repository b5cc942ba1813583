"""``tagsmooth bench``: what the online pipeline and the smoothers cost (issue 6).

Measured in one run on one machine, so the ratios are meaningful even on a shared, noisy box:
- per-stage time per frame (median / p90 / p99): read, detection, tag pose, flow (corners, KLT,
  RANSAC), smoother update, EKF step; the real-time factor; peak memory (max RSS);
- pipeline / floor: the whole online pipeline against the bare OpenCV work on the same frames
  (corner detection + KLT alone), which no implementation can avoid;
- incremental / batch: iSAM2's per-frame cost around frame N against re-solving the graph of the
  first N frames in batch, at N = 1,000 and 5,000;
- scaling: online iSAM2, fixed-lag and offline on measurement-level flights of 1, 5, 20 minutes.
"""
from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

import cv2
import numpy as np


def _stats(v) -> dict:
    v = 1e3 * np.asarray(v, dtype=float)
    if v.size == 0:
        return {"median_ms": None, "p90_ms": None, "p99_ms": None, "n": 0}
    return {"median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)),
            "p99_ms": float(np.percentile(v, 99)), "n": int(v.size)}


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def opencv_floor(flight, max_corners: int = 200) -> list:
    """Per-frame seconds of corner detection + pyramidal KLT alone on the flight's images."""
    out, prev = [], None
    fast = cv2.FastFeatureDetector_create(threshold=20)
    for img in flight.images or []:
        if img is None:
            prev = None
            continue
        t0 = time.perf_counter()
        if prev is not None:
            kps = fast.detect(prev)
            pts = cv2.KeyPoint_convert(kps[:max_corners]).reshape(-1, 1, 2)
            if len(pts):
                cv2.calcOpticalFlowPyrLK(prev, img, pts, None, winSize=(21, 21), maxLevel=3)
        out.append(time.perf_counter() - t0)
        prev = img
    return out[1:]


def pipeline_bench(flight, config, label: str, estimators=("ekf", "smoother_online")) -> dict:
    from .runner import run

    t0 = time.perf_counter()
    result = run(flight, config, estimators=("vision",) + tuple(estimators), mode="online")
    wall = time.perf_counter() - t0
    stages = {k: _stats(v) for k, v in result.frontend_timings.items()}
    for n, v in result.latencies.items():
        stages[f"{n}_update"] = _stats(v)
    per_frame = wall / max(len(flight), 1)
    return {"label": label, "frames": len(flight), "duration_s": flight.duration, "wall_s": wall,
            "per_frame_ms": 1e3 * per_frame, "real_time_factor": flight.duration / wall, "stages": stages}


def _frames(minutes: float, seed: int = 0, rate_hz: float = 50.0):
    from frontends import trajectory
    from frontends.simmeas import simulate_frames

    traj = trajectory.lawnmower(duration=60.0 * minutes)
    return simulate_frames(traj, rate_hz=rate_hz, seed=seed).frames


def smoother_scaling(config, minutes=(1, 5, 20), quick=False) -> dict:
    """Online iSAM2 / fixed-lag per-frame cost against flight length, and offline totals."""
    from .smoother import Smoother, smooth_offline

    out = {}
    for m in minutes:
        frames = _frames(m)
        row = {"frames": len(frames)}
        for mode in ("fixed_lag", "online"):
            if mode == "online" and m > 5 and not quick:
                continue   # full iSAM2 over 60k frames grows without bound: that is what fixed-lag is for
            sm = Smoother(config, has_imu=True, mode=mode)
            lat = []
            t0 = time.perf_counter()
            for f in frames:
                s = time.perf_counter()
                sm.add(f)
                sm.estimate()
                lat.append(time.perf_counter() - s)
            row[f"{mode}_total_s"] = time.perf_counter() - t0
            n = len(lat)
            row[f"{mode}_first_1000"] = _stats(lat[: min(1000, n)])
            row[f"{mode}_last_1000"] = _stats(lat[max(0, n - 1000):])
        t0 = time.perf_counter()
        smooth_offline(frames, config, has_imu=True)
        row["offline_s"] = time.perf_counter() - t0
        row["peak_rss_mb"] = peak_rss_mb()
        out[f"{m}min"] = row
    return out


def incremental_vs_batch(config, sizes=(1000, 5000)) -> dict:
    """iSAM2 per-frame cost around frame N vs a batch re-solve of the first N frames."""
    from .smoother import Smoother, smooth_offline

    frames = _frames(max(sizes) / 50.0 / 60.0 + 0.05)
    sm = Smoother(config, has_imu=True, mode="online")
    lat = []
    for f in frames[: max(sizes)]:
        s = time.perf_counter()
        sm.add(f)
        sm.estimate()
        lat.append(time.perf_counter() - s)
    isam_final = sm.trajectory()
    out = {}
    for n in sizes:
        t0 = time.perf_counter()
        batch = smooth_offline(frames[:n], config, has_imu=True)
        t_batch = time.perf_counter() - t0
        inc = float(np.median(lat[max(0, n - 100):n]))
        row = {"isam2_per_frame_ms": 1e3 * inc, "batch_resolve_ms": 1e3 * t_batch, "ratio": t_batch / inc}
        if n == max(sizes):
            d = np.linalg.norm(isam_final.p_world_body[:n] - batch.p_world_body[:n], axis=1)
            row["final_estimate_max_diff_m"] = float(np.nanmax(d))
        out[str(n)] = row
    return out


def main(args) -> int:
    from frontends.config import Config

    config = Config()
    report = {"machine": {"python": sys.version.split()[0], "cpus": __import__("os").cpu_count()}}
    if args.flight:
        from frontends.readers import read_flight
        t0 = time.perf_counter()
        flight = read_flight(args.flight, truth=args.truth)
        report["read_s"] = time.perf_counter() - t0
    else:
        from frontends import trajectory
        from frontends.simulate import SimOptions, simulate
        dur = 10.0 if args.quick else 60.0
        flight = simulate(trajectory.figure_eight(duration=dur), None, SimOptions(seed=0))
    # 1. given corners (no detection), 2. detection from the images
    report["given_corners"] = pipeline_bench(flight, config, "given corners")
    if flight.has_images:
        from dataclasses import replace
        from frontends.flight import Tags
        stripped = replace(flight, tags=[Tags.empty() for _ in flight.tags])
        report["detection"] = pipeline_bench(stripped, config, "AprilTag detection from images")
        floor = opencv_floor(flight, config.flow.max_corners)
        report["opencv_floor"] = _stats(floor)
        pf = report["given_corners"]["per_frame_ms"]
        report["pipeline_over_floor"] = pf / (1e3 * float(np.mean(floor))) if floor else None
    sizes = (300, 1000) if args.quick else (1000, 5000)
    report["incremental_vs_batch"] = incremental_vs_batch(config, sizes)
    minutes = (0.5, 1) if args.quick else (1, 5, 20)
    report["scaling"] = smoother_scaling(config, minutes, quick=args.quick)
    report["peak_rss_mb"] = peak_rss_mb()
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        from .io import atomic_write_bytes
        atomic_write_bytes(Path(args.out) / "bench.json", (text + "\n").encode())
    return 0
