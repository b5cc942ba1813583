"""An IMU at its own rate beside a 25 Hz camera (a script, not collected by pytest):

    python tests/bench/bench_imu_rate.py [--trajectory lawnmower:duration=15] [--seeds 6]

One sensor model (the same noise densities and bias walk), three ways to log it, each over the
same seeds, given tag corners (no images, so the IMU is what differs): a 200 Hz stream on its
own clock (EuRoC folders, ROS bags), a 25 Hz stream on its own clock, and the 200 Hz stream's
sample holding at each packet (what a course .mat of that sensor keeps). Prints the mean RMSE
of the EKF and both smoothers for each.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from frontends.core.flight import ImuData  # noqa: E402
from frontends.sim.simulate import SimOptions, simulate  # noqa: E402
from frontends.sim.studentdata import imu_at_packets  # noqa: E402
from frontends.sim.trajectory_spec import parse_trajectory  # noqa: E402
from graph.outputs.report import compute_metrics  # noqa: E402
from graph.runner import run  # noqa: E402

CASES = (("200 Hz, own clock", 200.0, False), ("25 Hz, own clock", 25.0, False),
         ("200 Hz, held per packet", 200.0, True))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trajectory", default="lawnmower:duration=15")
    ap.add_argument("--seeds", type=int, default=6)
    args = ap.parse_args()
    res: dict = {}
    for seed in range(args.seeds):
        for label, rate, held in CASES:
            fl = simulate(parse_trajectory(args.trajectory), None,
                          SimOptions(rate_hz=25, imu_rate_hz=rate, jitter=False, seed=seed, images=False))
            if held:
                fl.imu = ImuData(fl.t, *imu_at_packets(fl))
            m = compute_metrics(run(fl, estimators=["ekf", "smoother_online", "smoother"]))[0]["estimates"]
            for n, e in m.items():
                res.setdefault((label, n), []).append([e["position_rmse_m"], e["rotation_rmse_deg"],
                                                      e["velocity_rmse_mps"]])
    print(f"{args.trajectory}, camera 25 Hz, seeds 0-{args.seeds - 1}: mean RMSE")
    for (label, n), v in res.items():
        a = np.mean(v, axis=0)
        print(f"  {label:24s} {n:16s} position {1e3 * a[0]:.3f} mm, rotation {a[1]:.4f} deg, velocity "
              f"{1e3 * a[2]:.2f} mm/s")


if __name__ == "__main__":
    main()
