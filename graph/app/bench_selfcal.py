"""``tagsmooth bench``, self-calibration (issue 14): what estimating the calibration costs each
estimator against the same estimator without it, on one simulated flight with known errors
(the 30 s figure-eight of tests/flights/test_selfcal_offline.py's flight A: mount error 1.5 /
-1 / 1 deg and 6 / -5 / 5 mm, IMU offset 25 ms; tag pose 2 mm / 0.002 rad, twist 0.01, one IMU
sample a frame, measurement level; the issue's targets: online <= 1.3x, offline <= 2x).

- online smoother: ``Smoother`` (iSAM2) against ``WindowCalibrated`` around it (the mount and
  the offset, seeded by the offline smoother over the start-up window as ``tagsmooth run`` does;
  every window's solve counted in the frame that triggers it; the seed, a start-up cost paid
  once, reported apart);
- EKF: ``Ekf`` against ``CalibEkf`` with the offset in its state (the default layout);
- offline: ``smooth_offline`` against ``smooth_offline_calib`` with the mount and the offset.

A frame's cost is ``add`` + ``estimate``; the two run interleaved with a fresh estimator each
repeat, and each frame's best time over the repeats counts (the machine is shared: an
interruption spoils one frame of one repeat): the ratio of the two means is what compares. The
offline pair: the best whole run of each, interleaved.
"""
from __future__ import annotations

import time

import numpy as np

MOUNT_ERROR = (1.5, -1.0, 1.0, 0.006, -0.005, 0.005)     # deg (3), m (3)
IMU_OFFSET_S = 0.025


def flight(duration: float = 30.0, seed: int = 1):
    """(frames, calib) of the benchmark's flight."""
    from frontends.core.calib import Calibration
    from frontends.core.geometry import se3_exp_batch
    from frontends.sim import trajectory as tr
    from frontends.sim.frames import simulate_frames

    calib = Calibration.default()
    traj = tr.make("figure8", duration=duration, period=5.0, yaw_rate=0.3)
    dm = np.r_[np.radians(MOUNT_ERROR[:3]), MOUNT_ERROR[3:]]
    sim = simulate_frames(traj, calib, seed=seed, T_body_cam_true=calib.T_body_cam @ se3_exp_batch(dm),
                          imu_time_offset_s=IMU_OFFSET_S, tagpose_sigma=(0.002, 0.002), twist_sigma=(0.01, 0.01))
    return sim.frames, calib


def feed(make, frames) -> tuple[np.ndarray, object]:
    """Seconds of each frame's add + estimate, and the estimator."""
    e = make()
    out = np.empty(len(frames))
    clock = time.perf_counter
    for i, f in enumerate(frames):
        t0 = clock()
        e.add(f)
        e.estimate()
        out[i] = clock() - t0
    return out, e


def per_frame(makers: dict, frames, repeats: int) -> tuple[dict, dict]:
    """{name: mean over frames of each frame's best time (s)}, {name: the last estimator}."""
    best = {k: np.full(len(frames), np.inf) for k in makers}
    last = {}
    for _ in range(repeats):
        for k, make in makers.items():
            t, e = feed(make, frames)
            best[k] = np.minimum(best[k], t)
            last[k] = e
    return {k: float(v.mean()) for k, v in best.items()}, last


def seeded_plan(frames, calib, config, plan):
    """The plan seeded by the offline smoother over the start-up window (graph.runner), and the
    seconds it took."""
    from graph.estimators.smoother.calibrated import smooth_offline_calib
    t0 = time.perf_counter()
    ready = [f for f in frames if f.t - frames[0].t < config.selfcal.startup_s]
    info: dict = {}
    smooth_offline_calib(ready, config, plan, True, with_cov=True, info=info)
    out = plan.seeded(info["c"], info["cov_c"], config.selfcal.startup_sigma_scale, t_end=ready[-1].t)
    return out, time.perf_counter() - t0


def online_smoother(config, frames, calib, repeats: int = 3, window_s: float | None = None) -> dict:
    from graph.estimators.calibration.plan import plan_for
    from graph.estimators.settings import SelfCalSettings
    from graph.estimators.smoother.online import Smoother
    from graph.estimators.smoother.windowcal import WindowCalibrated

    window_s = config.selfcal.online_window_s if window_s is None else window_s
    plan, seed_s = seeded_plan(frames, calib, config, plan_for(SelfCalSettings(mount=True), calib, True, False, None))
    solves: list = []

    def windowed():
        w = WindowCalibrated(Smoother(config, calib=calib, has_imu=True), plan, config, window_s)
        solve = w._solve

        def timed(win):
            t0 = time.perf_counter()
            solve(win)
            solves.append(time.perf_counter() - t0)
        w._solve = timed
        return w

    best, last = per_frame({"plain": lambda: Smoother(config, calib=calib, has_imu=True), "calibrated": windowed},
                           frames, repeats)
    st = last["calibrated"].stats_windows
    n_win = max(st["solved"], 1)
    solve_s = float(np.min(np.reshape(solves, (repeats, -1)), axis=0).sum()) if solves else 0.0
    return {"frames": len(frames), "plain_ms": 1e3 * best["plain"], "calibrated_ms": 1e3 * best["calibrated"],
            "ratio": best["calibrated"] / best["plain"], "windows": st["solved"], "window_s": window_s,
            "gn_steps": list(st["gn_steps"]), "window_solve_ms": 1e3 * solve_s / n_win,
            "window_solves_per_frame_ms": 1e3 * solve_s / len(frames), "seed_s": seed_s}


def ekf(config, frames, calib, repeats: int = 3) -> dict:
    from graph.estimators.calibration.plan import plan_for
    from graph.estimators.ekf.calibrated import CalibEkf
    from graph.estimators.ekf.filter import Ekf
    from graph.estimators.settings import SelfCalSettings

    plan = plan_for(SelfCalSettings(mount=False), calib, True, False, None)
    period = (frames[-1].t - frames[0].t) / max(len(frames) - 1, 1)
    best, _ = per_frame({"plain": lambda: Ekf(config, calib, True),
                         "calibrated": lambda: CalibEkf(config, calib, True, plan=plan, frame_period_s=period)},
                        frames, repeats)
    return {"frames": len(frames), "plain_ms": 1e3 * best["plain"], "calibrated_ms": 1e3 * best["calibrated"],
            "ratio": best["calibrated"] / best["plain"]}


def offline(config, frames, calib, repeats: int = 3) -> dict:
    from graph.estimators.calibration.plan import plan_for
    from graph.estimators.settings import SelfCalSettings
    from graph.estimators.smoother.calibrated import smooth_offline_calib
    from graph.estimators.smoother.offline import smooth_offline

    plan = plan_for(SelfCalSettings(mount=True), calib, True, False, None)
    a, b = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        smooth_offline(frames, config, calib=calib, has_imu=True)
        a.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        smooth_offline_calib(frames, config, plan, True)
        b.append(time.perf_counter() - t0)
    return {"frames": len(frames), "plain_s": min(a), "calibrated_s": min(b), "ratio": min(b) / min(a)}


def selfcal_bench(config, duration: float = 30.0, repeats: int = 3) -> dict:
    """The three comparisons (see the module docstring) on the benchmark's flight."""
    frames, calib = flight(duration)
    return {"flight": f"figure-eight {duration:g} s, flight A's errors", "repeats": repeats,
            "smoother_online": online_smoother(config, frames, calib, repeats),
            "ekf": ekf(config, frames, calib, repeats), "offline": offline(config, frames, calib, repeats)}


def summary_lines(r: dict, width: int = 34) -> list:
    o, e, f = r["smoother_online"], r["ekf"], r["offline"]
    return [(f"{'selfcal: online smoother':<{width}}x{o['ratio']:.2f} a frame ({o['plain_ms']:.3f} -> "
             f"{o['calibrated_ms']:.3f} ms; {o['windows']} window solves of {o['window_solve_ms']:.0f} ms; "
             f"the seed once {o['seed_s']:.2f} s; target <= 1.3)"),
            (f"{'selfcal: EKF (offset)':<{width}}x{e['ratio']:.2f} a frame ({e['plain_ms']:.3f} -> "
             f"{e['calibrated_ms']:.3f} ms)"),
            (f"{'selfcal: offline smoother':<{width}}x{f['ratio']:.2f} ({f['plain_s']:.2f} -> "
             f"{f['calibrated_s']:.2f} s; target <= 2)")]
