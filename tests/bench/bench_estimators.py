"""Estimator speed (a script, not collected by pytest):

    python tests/bench/bench_estimators.py [--long-frames 20000] [--seed 0]

For a 60 s, 50 Hz simulated flight with IMU: the online iSAM2 update per frame (median, p99;
targets <= 3 ms / <= 20 ms, the frame period), the EKF step (median, target <= 0.2 ms), the
offline batch smoother (target <= 5 s); then a long flight through the fixed-lag smoother: the
per-frame update time around frame 1,000 and around frame 20,000 (target ratio <= 1.5), the
window size and the process memory. Times are wall-clock on a shared machine: run it alone.
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from frontends.sim import trajectory as tr  # noqa: E402
from frontends.sim.frames import simulate_frames  # noqa: E402
from graph.config import Config  # noqa: E402
from graph.estimators.ekf.filter import Ekf  # noqa: E402
from graph.estimators.smoother.offline import smooth_offline  # noqa: E402
from graph.estimators.smoother.online import Smoother  # noqa: E402


def ms(x) -> str:
    return f"{1e3 * x:.3f} ms"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="flight for the online/offline figures (s)")
    ap.add_argument("--long-frames", type=int, default=20000, help="frames of the fixed-lag flight")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    cfg = Config()
    sim = simulate_frames(tr.figure_eight(duration=args.duration), seed=args.seed)
    n = len(sim.frames)
    print(f"flight: figure8, {args.duration:.0f} s, {n} frames (~50 Hz, jittered), IMU, tag pose + twist every frame")

    # online iSAM2: latency of add() = factors + ISAM2.update + reading the new state
    sm = Smoother(cfg, mode="online")
    t0 = time.perf_counter()
    for f in sim.frames:
        sm.add(f)
    t_online = time.perf_counter() - t0
    lat = np.array(sm.stats["latency_s"])
    cov = np.array(sm.stats["cov_s"])
    print(f"online iSAM2 update: median {ms(np.median(lat))}, p99 {ms(np.percentile(lat, 99))}, "
          f"max {ms(lat.max())}  (targets <= 3 ms / <= 20 ms)")
    print(f"  + marginal covariance of the newest state: median {ms(np.median(cov))}, p99 {ms(np.percentile(cov, 99))}; "
          f"whole flight {t_online:.2f} s ({args.duration / t_online:.0f}x real time)")

    ekf = Ekf(cfg)
    for f in sim.frames:
        ekf.add(f)
    el = np.array(ekf.stats["latency_s"])
    print(f"EKF step: median {ms(np.median(el))}, p99 {ms(np.percentile(el, 99))}  (target <= 0.2 ms)")

    t0 = time.perf_counter()
    smooth_offline(sim.frames, cfg, with_cov=False)
    t_lm = time.perf_counter() - t0
    t0 = time.perf_counter()
    smooth_offline(sim.frames, cfg, with_cov=True)
    t_all = time.perf_counter() - t0
    print(f"offline batch LM: {t_lm:.2f} s; with marginal covariances of every frame {t_all:.2f} s  (target <= 5 s)")
    t0 = time.perf_counter()
    smooth_offline(sim.frames, cfg, method="isam2", with_cov=False)
    print(f"offline iSAM2 to the end (converged): {time.perf_counter() - t0:.2f} s")

    # fixed-lag on a long flight
    N = args.long_frames
    long = simulate_frames(tr.figure_eight(duration=N / 50.0 + 1.0), seed=args.seed + 1, drop_tagpose=0.05)
    frames = long.frames[:N]
    fl = Smoother(cfg, mode="fixed_lag", online_cov=False)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    for f in frames:
        fl.add(f)
    t_fl = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    lat = np.array(fl.stats["latency_s"])
    w = 500  # medians over 1,000 frames around each mark: single frames are at the mercy of the machine
    a = np.median(lat[1000 - w:1000 + w])
    b = np.median(lat[min(N, 20000) - 2 * w:min(N, 20000)])
    print(f"fixed-lag ({cfg.smoother.fixed_lag}, lag {cfg.smoother.lag_s} s), {len(frames)} frames in {t_fl:.1f} s: "
          f"per-frame median around frame 1,000 {ms(a)}, around frame {min(N, 20000):,} {ms(b)}, ratio {b / a:.2f} "
          f"(target <= 1.5); recovered {fl.stats['recovered']}")
    keys = fl._backend.calculateEstimate().size()
    slots = fl._backend.getISAM2().getFactorsUnsafe().size() if cfg.smoother.fixed_lag == "incremental" else -1
    marks = [m for m in (1000, 5000, 10000, 15000, 20000) if m <= N]
    trend = ", ".join(f"{m:,}: {ms(np.median(lat[max(0, m - 200):m]))}" for m in marks)
    print(f"  per-frame median of the 200 frames before frame {trend}")
    print(f"  window at the end: {keys} variables, {slots} factor slots; max RSS {rss0:.0f} -> {rss1:.0f} MB "
          f"(the growth is the stored trajectory, ~1 kB/frame)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
