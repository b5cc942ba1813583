"""Benchmark of the frontends on a simulated flight (not collected by pytest).

    python tests/bench/bench_frontends.py [--duration 60] [--trajectory figure8] [--noise 0.5]
                                    [--detect] [--threads N] [--seed 0] [--json OUT]

Simulates a flight with images (frontends.sim.simulate: corners with --noise px white noise,
rendered 376x240 images), runs the online FramePipeline and prints

- accuracy of the raw tag pose against the truth at the packet times: 3-D position RMSE,
  rotation RMSE (geodesic, deg), mean NEES;
- accuracy of the flow twist against the body twist that moves the true pose of frame k-1 onto
  that of frame k (what a frame's flow measures): body-velocity RMSE (3-D), angular-rate RMSE,
  mean NEES;
- time per frame of each frontend stage and of both frontends together (median / p90, ms), as
  wall time and as CPU time (time.process_time: what the work costs, unaffected by other jobs
  on a shared machine; it counts every OpenCV thread).

Targets (issue 3): position <= 2 cm, rotation <= 1.2 deg, body velocity <= 0.10 m/s, tag pose +
flow <= 3 ms median per frame. Times depend on the load of the machine (printed).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import cv2  # noqa: E402

from frontends.core.geometry import make_T, pose_error, so3_exp, so3_log  # noqa: E402
from frontends.pipeline import FramePipeline  # noqa: E402
from frontends.sim import trajectory  # noqa: E402
from frontends.sim.simulate import SimOptions, simulate  # noqa: E402
from graph.config import Config  # noqa: E402


def interval_twist(T0, T1, dt):
    w = so3_log(T0[:3, :3].T @ T1[:3, :3]) / dt
    Rm = T0[:3, :3] @ so3_exp(w * dt / 2)
    return w, Rm.T @ (T1[:3, 3] - T0[:3, 3]) / dt


def stats_ms(x):
    x = 1e3 * np.asarray(x, float)
    return (float(np.median(x)), float(np.percentile(x, 90))) if x.size else (float("nan"), float("nan"))


def _run(pipe, accuracy=True):
    """Run the pipeline; per-frame stage sums (s, by the pipeline's clock) and the errors."""
    fl = pipe.flight
    T_true = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
    per_frame = {"tagpose": [], "flow": [], "both": [], "detection": []}
    pos_e, rot_e, pose_nees, v_e, w_e, tw_nees = [], [], [], [], [], []
    t0 = time.perf_counter()
    gen = pipe.frames()
    while True:
        before = {k: len(v) for k, v in pipe.timings.items()}
        try:
            f = next(gen)
        except StopIteration:
            break
        new = {k: sum(v[before.get(k, 0):]) for k, v in pipe.timings.items()}
        tp, fw = new["tagpose"], new["flow_corners"] + new["flow_klt"] + new["flow_ransac"]
        per_frame["tagpose"].append(tp)
        per_frame["flow"].append(fw)
        per_frame["both"].append(tp + fw)
        per_frame["detection"].append(new["detection"])
        if not accuracy:
            continue
        if f.tag_pose is not None:
            e = pose_error(f.tag_pose.T_world_body, T_true[f.k])
            pos_e.append(np.linalg.norm(e[3:]))
            rot_e.append(np.linalg.norm(e[:3]))
            pose_nees.append(e @ np.linalg.solve(f.tag_pose.cov, e))
        if f.twist is not None:
            w, v = interval_twist(T_true[f.k - 1], T_true[f.k], f.twist.t1 - f.twist.t0)
            d = np.r_[f.twist.omega_body - w, f.twist.v_body - v]
            w_e.append(np.linalg.norm(d[:3]))
            v_e.append(np.linalg.norm(d[3:]))
            tw_nees.append(d @ np.linalg.solve(f.twist.cov, d))
    per_frame["_total_s"] = time.perf_counter() - t0
    return per_frame, (pos_e, rot_e, pose_nees, v_e, w_e, tw_nees)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--trajectory", default="figure8", choices=sorted(trajectory.PRESETS))
    ap.add_argument("--noise", type=float, default=0.5, help="corner pixel noise (px)")
    ap.add_argument("--detect", action="store_true", help="detect tags in the images instead of the given corners")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fb-check", action="store_true", help="KLT forward-backward check on (FlowConfig.fb_check)")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    a = ap.parse_args(argv)
    if a.threads is not None:
        cv2.setNumThreads(a.threads)

    t0 = time.perf_counter()
    traj = trajectory.make(a.trajectory, duration=a.duration)
    fl = simulate(traj, opts=SimOptions(seed=a.seed, pixel_noise_px=a.noise))
    t_sim = time.perf_counter() - t0

    det = True if a.detect else "auto"
    # Run 1 (wall clock): accuracy and wall time per stage. Run 2 (CPU clock): the same work timed
    # with time.process_time, which a machine shared with other jobs does not inflate (wall
    # time counts the time the process waits for a core; CPU time counts every OpenCV thread).
    cfg = Config()
    cfg.flow.fb_check = a.fb_check
    pipe = FramePipeline(fl, cfg, use_detection=det)
    per_frame, gen_times = _run(pipe)
    cpu_pipe = FramePipeline(fl, cfg, use_detection=det, clock=time.process_time)
    cpu_per_frame, _ = _run(cpu_pipe, accuracy=False)
    pos_e, rot_e, pose_nees, v_e, w_e, tw_nees = gen_times
    t_run = per_frame.pop("_total_s")
    cpu_per_frame.pop("_total_s")
    n = len(fl)
    rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")
    out = {
        "flight": {"trajectory": a.trajectory, "duration_s": round(fl.duration, 2), "frames": n,
                   "corner_noise_px": a.noise, "tags_per_frame": round(float(fl.n_tags.mean()), 2),
                   "corners": "detected" if pipe.use_detection else "given", "simulate_s": round(t_sim, 1)},
        "tag_pose": {"frames": len(pos_e), "position_rmse_m": rms(pos_e), "rotation_rmse_deg": float(np.degrees(rms(rot_e))),
                     "mean_nees": float(np.mean(pose_nees)), "tags_rejected": int(pipe.stats["tags_rejected"])},
        "twist": {"frames": len(v_e), "body_velocity_rmse_mps": rms(v_e), "angular_rate_rmse_radps": rms(w_e),
                  "mean_nees": float(np.mean(tw_nees)), "median_nees": float(np.median(tw_nees))},
        "time_ms": {k: stats_ms(v) for k, v in pipe.timings.items() if v},
        "time_per_frame_ms": {k: stats_ms(v) for k, v in per_frame.items() if any(v)},
        "cpu_time_ms": {k: stats_ms(v) for k, v in cpu_pipe.timings.items() if v},
        "cpu_time_per_frame_ms": {k: stats_ms(v) for k, v in cpu_per_frame.items() if any(v)},
        "pipeline_s": round(t_run, 2),
        "machine": {"cpus": os.cpu_count(), "loadavg": [round(x, 2) for x in os.getloadavg()],
                    "cv2_threads": cv2.getNumThreads(), "opencv": cv2.__version__},
    }
    f, tp, tw = out["flight"], out["tag_pose"], out["twist"]
    print(f"flight: {f['trajectory']} {f['duration_s']} s, {n} frames, {f['tags_per_frame']} tags/frame, "
          f"{f['corners']} corners (noise {a.noise} px); simulated in {f['simulate_s']} s")
    print(f"tag pose ({tp['frames']} frames): position RMSE {100 * tp['position_rmse_m']:.2f} cm (target <= 2), "
          f"rotation RMSE {tp['rotation_rmse_deg']:.3f} deg (<= 1.2), mean NEES {tp['mean_nees']:.2f} (6), "
          f"{tp['tags_rejected']} tags rejected")
    print(f"flow twist ({tw['frames']} frames): body velocity RMSE {tw['body_velocity_rmse_mps']:.4f} m/s (<= 0.10), "
          f"angular rate RMSE {tw['angular_rate_rmse_radps']:.4f} rad/s, mean NEES {tw['mean_nees']:.2f} "
          f"(median {tw['median_nees']:.2f})")
    print("time per frame, median / p90 (ms)          wall clock            CPU time")
    for k in out["time_per_frame_ms"]:
        (m1, p1), (m2, p2) = out["time_per_frame_ms"][k], out["cpu_time_per_frame_ms"].get(k, (np.nan, np.nan))
        print(f"  {k:28s} {m1:7.3f} / {p1:7.3f}     {m2:7.3f} / {p2:7.3f}" + ("   (target: median <= 3)" if k == "both" else ""))
    print("  stages (frames where they ran):")
    for k, (m1, p1) in out["time_ms"].items():
        m2, p2 = out["cpu_time_ms"].get(k, (np.nan, np.nan))
        print(f"    {k:26s} {m1:7.3f} / {p1:7.3f}     {m2:7.3f} / {p2:7.3f}   ({len(pipe.timings[k])} frames)")
    m = out["machine"]
    print(f"machine: {m['cpus']} cpus, load average {m['loadavg']}, OpenCV {m['opencv']} with {m['cv2_threads']} threads")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
