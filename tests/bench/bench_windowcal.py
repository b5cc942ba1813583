"""The online smoother's per-frame cost with its mount estimated as the flight goes
(``graph.estimators.smoother.windowcal``) against the same smoother without calibration (a
script, not collected by pytest; issue 14's target: <= 1.3x):

    python tests/bench/bench_windowcal.py [--duration 30] [--repeats 3] [--window 5]

The flight: the simulated 30 s figure-eight of tests/flights/test_selfcal_offline.py's flight A
(mount error 1.5 / -1 / 1 deg, 6 / -5 / 5 mm, IMU offset 25 ms; tag pose 2 mm / 0.002 rad, twist
0.01, one IMU sample a frame). ``plain``: ``Smoother`` (online iSAM2) on the frames;
``windowed``: ``WindowCalibrated`` around it with the mount and offset plan, seeded by the
offline smoother over the start-up window as ``tagsmooth run`` does (every window's solve counted
in the frame that triggers it; the seed, a start-up cost paid once, printed apart). A frame's cost is ``add`` + ``estimate``, the two run
interleaved with a fresh estimator each repeat, and each frame's best time over the repeats
counts (``bench_calib_ekf.feed``): the ratio of the two means is what compares. The window solves'
own time is printed too (their share of the total).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_calib_ekf import feed  # noqa: E402  (beside this script)

from frontends.core.calib import Calibration  # noqa: E402
from frontends.core.geometry import se3_exp_batch  # noqa: E402
from frontends.sim import trajectory as tr  # noqa: E402
from frontends.sim.frames import simulate_frames  # noqa: E402
from graph.config import Config  # noqa: E402
from graph.estimators.calibration.plan import plan_for  # noqa: E402
from graph.estimators.settings import SelfCalSettings  # noqa: E402
from graph.estimators.smoother.calibrated import smooth_offline_calib  # noqa: E402
from graph.estimators.smoother.online import Smoother  # noqa: E402
from graph.estimators.smoother.windowcal import WindowCalibrated  # noqa: E402

MOUNT_ERROR = np.r_[np.radians([1.5, -1.0, 1.0]), 0.006, -0.005, 0.005]


def flight(duration: float, seed: int = 1):
    calib = Calibration.default()
    traj = tr.make("figure8", duration=duration, period=5.0, yaw_rate=0.3)
    T_true = calib.T_body_cam @ se3_exp_batch(MOUNT_ERROR)
    sim = simulate_frames(traj, calib, seed=seed, T_body_cam_true=T_true, imu_time_offset_s=0.025,
                          tagpose_sigma=(0.002, 0.002), twist_sigma=(0.01, 0.01))
    return sim.frames, calib


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="s of simulated flight")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--window", type=float, default=5.0, help="[selfcal] online_window_s")
    args = ap.parse_args(argv)
    frames, calib = flight(args.duration)
    cfg = Config()
    plan = plan_for(SelfCalSettings(mount=True), calib, True, False, None)
    # seeded as the runner does it (graph.runner._Calibrating._seeded): the offline smoother over
    # the start-up window, once before the online estimators start (its cost printed apart)
    t0 = time.perf_counter()
    ready = [f for f in frames if f.t - frames[0].t < cfg.selfcal.startup_s]
    info: dict = {}
    smooth_offline_calib(ready, cfg, plan, True, with_cov=True, info=info)
    plan = plan.seeded(info["c"], info["cov_c"], cfg.selfcal.startup_sigma_scale, t_end=ready[-1].t)
    seed_s = time.perf_counter() - t0
    solves: list = []

    def windowed():
        w = WindowCalibrated(Smoother(cfg, calib=calib, has_imu=True), plan, cfg, args.window)
        solve = w._solve

        def timed(win):
            t0 = time.perf_counter()
            solve(win)
            solves.append(time.perf_counter() - t0)
        w._solve = timed
        return w

    makers = {"plain": lambda: Smoother(cfg, calib=calib, has_imu=True), "windowed": windowed}
    per_frame = {k: np.full(len(frames), np.inf) for k in makers}
    last = None
    for _ in range(args.repeats):
        for k, make in makers.items():
            t, e = feed(make, frames)
            per_frame[k] = np.minimum(per_frame[k], t)
            if k == "windowed":
                last = e
    best = {k: float(v.mean()) for k, v in per_frame.items()}
    n_win = max(last.stats_windows["solved"], 1)
    solve_s = float(np.min(np.reshape(solves, (args.repeats, -1)), axis=0).sum()) if solves else 0.0
    print(f"{len(frames)} frames, {n_win} windows of {args.window:g} s ({last.stats_windows})")
    print(f"  per frame (each frame's best of {args.repeats}): plain {1e3 * best['plain']:.3f} ms, "
          f"windowed {1e3 * best['windowed']:.3f} ms: windowed/plain {best['windowed'] / best['plain']:.2f}")
    print(f"  window solves: {1e3 * solve_s / n_win:.1f} ms each (best of the repeats), "
          f"{1e3 * solve_s / len(frames):.3f} ms a frame amortised; the start-up seed once: {seed_s:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
