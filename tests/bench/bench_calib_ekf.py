"""The self-calibrating EKF's per-frame cost against the plain EKF's (a script, not collected by
pytest; issue 14's target: <= 1.3x for the default layout):

    python tests/bench/bench_calib_ekf.py [--layout offset|mount|twist|all] [--repeats 5]
    python tests/bench/bench_calib_ekf.py --log LOG      # a log's frames, through the runner

Both filters get the same frames; a frame's cost is ``add`` + ``estimate`` (what the runner's
``graph.estimators.base.step`` times). The two run interleaved, a fresh filter each repeat (the
same deterministic sequence of states each time), and each frame's best time over the repeats
counts: the mean of those per-frame minima is the undisturbed cost (the machine is shared; an
interruption spoils one frame of one repeat, not a whole repeat). The ratio of two such means in
one run is what compares; the best whole repeat is printed too. Layouts: ``offset`` -- the default of an image + IMU log (the IMU time-offset
residual alone; a simulated 30 s figure-eight, two IMU samples a frame, 15 ms IMU offset);
``mount`` -- the same with the mount in the state (``[selfcal] ekf_mount``); ``twist`` -- a
vision-estimate log (no IMU, instantaneous twists 20 ms late: the clones). ``--generic`` adds
the calibrated filter's generic rows (``CalibEkf._fast = False``), the reference of its fast path.
``--log``: the log's frames and its run's plan (frontends and start-up once, as ``tagsmooth run``).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from frontends.core.calib import Calibration  # noqa: E402
from graph.app.bench_selfcal import feed  # noqa: E402  (add + estimate per frame, shared)
from frontends.sim import trajectory as tr  # noqa: E402
from frontends.sim.frames import simulate_frames  # noqa: E402
from graph.config import Config  # noqa: E402
from graph.estimators.calibration.plan import plan_for  # noqa: E402
from graph.estimators.ekf.calibrated import CalibEkf  # noqa: E402
from graph.estimators.ekf.filter import Ekf  # noqa: E402
from graph.estimators.settings import SelfCalSettings  # noqa: E402


def simulated(layout: str, duration: float, seed: int):
    """(frames, calib, has_imu, plan, frame period) of a simulated flight for the layout."""
    calib = Calibration.default()
    traj = tr.make("figure8", duration=duration, period=5.0, yaw_rate=0.3)
    if layout == "twist":
        sim = simulate_frames(traj, calib, seed=seed, imu=False, twist_instant=True, twist_time_offset_s=0.02)
        plan = plan_for(SelfCalSettings(), calib, False, True, None)
        return sim.frames, calib, False, plan
    sim = simulate_frames(traj, calib, seed=seed, imu_per_frame=2, imu_time_offset_s=0.015)
    plan = plan_for(SelfCalSettings(mount=layout == "mount"), calib, True, False, None)
    return sim.frames, calib, True, plan


def from_log(path: str):
    from frontends.logs import read_flight
    from graph import runner
    fl = read_flight(path)
    r = runner.run(fl, Config(), estimators=["vision"], mode="online")
    plan = r.calibration["online_plan"]
    if plan is None or not plan.active:
        raise SystemExit(f"{path}: the run estimates no calibration (nothing to compare)")
    return r.frames, fl.calib, fl.has_imu, plan.without_mount()


def compare(name: str, frames, calib, has_imu: bool, plan, repeats: int, generic: bool) -> None:
    cfg = Config()
    period = (frames[-1].t - frames[0].t) / max(len(frames) - 1, 1)

    def calibrated(fast: bool):
        def make():
            e = CalibEkf(cfg, calib, has_imu, plan=plan, frame_period_s=period)
            e._fast = fast
            return e
        return make

    makers = {"plain": lambda: Ekf(cfg, calib, has_imu), "calibrated": calibrated(True)}
    if generic:
        makers["generic"] = calibrated(False)
    per_frame = {k: np.full(len(frames), np.inf) for k in makers}
    whole = {k: float("inf") for k in makers}
    lay = None
    for _ in range(repeats):
        for k, make in makers.items():
            t, e = feed(make, frames)
            per_frame[k] = np.minimum(per_frame[k], t)
            whole[k] = min(whole[k], float(t.sum()))
            lay = getattr(e, "layout", lay)
    best = {k: float(v.mean()) for k, v in per_frame.items()}
    line = ", ".join(f"{k} {1e3 * v:.3f} ms" for k, v in best.items())
    ratios = ", ".join(f"{k}/plain {best[k] / best['plain']:.2f}" for k in makers if k != "plain")
    wline = ", ".join(f"{k}/plain {whole[k] / whole['plain']:.2f}" for k in makers if k != "plain")
    print(f"{name}: {len(frames)} frames, {lay}\n  per frame (each frame's best of {repeats}): {line}\n"
          f"  {ratios}   (best whole repeats: {wline})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--layout", choices=("offset", "mount", "twist", "all"), default="offset")
    ap.add_argument("--log", help="a log's frames instead of a simulated flight (its run's plan, without the mount)")
    ap.add_argument("--duration", type=float, default=30.0, help="s of simulated flight")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--generic", action="store_true", help="also time the generic rows (CalibEkf._fast = False)")
    args = ap.parse_args(argv)
    if args.log:
        frames, calib, has_imu, plan = from_log(args.log)
        compare(Path(args.log).name, frames, calib, has_imu, plan, args.repeats, args.generic)
        return 0
    for layout in (("offset", "mount", "twist") if args.layout == "all" else (args.layout,)):
        frames, calib, has_imu, plan = simulated(layout, args.duration, args.seed)
        compare(f"simulated ({layout})", frames, calib, has_imu, plan, args.repeats, args.generic)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
