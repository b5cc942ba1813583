"""Per-frame cost of the flow frontend (KLT + twist), this tree against a git revision (not
collected by pytest).

    python tests/bench/bench_flow.py [LOG] [--ref main] [--repeats 3] [--frames N]
                                     [--kernels numpy|numba]

LOG: any log with images (default ../shared/data's course flight is not assumed: give the path;
the README's figure is on /work/scratch/s2/s26.mat, 26 s, 1,178 frames). The online
FramePipeline runs once to record what ``FlowTracker.step`` is given on each frame (time, image,
the previous and the current body pose); then two trackers replay that sequence, the one of this
tree and the one of REF (``frontends/flow/{kernels,twist,tracker}.py`` at ``--ref``, imported
through tests/bench/gitref.py, each bound to its own revision's kernels and twist), interleaved
frame by frame with the order alternating, so that the swings of a shared machine hit both
alike. Each pass starts both from scratch (the RANSAC seed of the config); the per-frame time of
each is its best over ``--repeats`` passes. Printed, old and new: ms per frame of the whole step
(mean and median), of its KLT part and of its twist part (``t_klt`` / ``t_ransac`` of the step's
info: RANSAC, refit, covariance and the body twist), their ratios, the largest difference of the
twists and their covariances (relative), how many frames differ in having a twist, and a
pure-Python gauge (a fixed loop, s) before and after, to tell a slow machine from slow code.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from frontends.core import backend  # noqa: E402
from frontends.flow import tracker as new_tracker  # noqa: E402
from frontends.logs import read_flight  # noqa: E402
from frontends.pipeline import FramePipeline  # noqa: E402
from graph.config import Config  # noqa: E402

import gitref  # noqa: E402  (tests/bench/gitref.py, beside this script)


def load_reference(rev: str, impl: str):
    """FlowTracker of git revision rev, its twist and kernels those of rev too."""
    kern_name = "kernels" if impl == "numpy" else "kernels_numba"
    kern = gitref.load_module(f"flow_{kern_name}", gitref.source_at(rev, (f"frontends/flow/{kern_name}.py",))[1])
    tw = gitref.load_module("flow_twist", gitref.source_at(rev, ("frontends/flow/twist.py",))[1])
    tw.kernels = kern
    tr = gitref.load_module("flow_tracker", gitref.source_at(rev, ("frontends/flow/tracker.py",))[1])
    tr.kernels = kern
    for name in ("twist_from_tracks", "inverse_depth", "motion_field_matrix"):
        setattr(tr, name, getattr(tw, name))
    return tr


def record(flight, cfg, n_max):
    """(t, image, T_prev, T_now) of every FlowTracker.step of the online pipeline."""
    calls = []
    cls = new_tracker.FlowTracker
    step = cls.step

    def recording(self, t, image, T_prev, T_now=None):
        calls.append((t, image, None if T_prev is None else T_prev.copy(), None if T_now is None else T_now.copy()))
        return step(self, t, image, T_prev, T_now)

    cls.step = recording
    try:
        pipe = FramePipeline(flight, cfg)
        for k, _ in enumerate(pipe.frames()):
            if n_max and k + 1 >= n_max:
                break
    finally:
        cls.step = step
    return calls


def replay(modules, calib, cfg, calls, repeats):
    """Per-frame best-of-repeats (2, 3, n) times (s): step, its KLT part, its twist part; and
    the twists of the last pass of each."""
    n = len(calls)
    best = np.full((2, 3, n), np.inf)
    clock = time.perf_counter
    out = [[None] * n, [None] * n]
    for rep in range(repeats):
        trackers = [m.FlowTracker(calib, cfg) for m in modules]
        for k, (t, image, T_prev, T_now) in enumerate(calls):
            for j in ((0, 1) if (k + rep) % 2 == 0 else (1, 0)):
                t0 = clock()
                tw, info = trackers[j].step(t, image, T_prev, T_now)
                dt = clock() - t0
                b = best[j, :, k]
                b[0] = min(b[0], dt)
                b[1] = min(b[1], info["t_klt"])
                b[2] = min(b[2], info["t_ransac"])
                out[j][k] = tw
    return best, out


def differences(a, b):
    """Largest twist difference (abs), covariance difference (relative to its largest entry),
    frames where only one has a twist."""
    d_xi = d_cov = 0.0
    one = 0
    for x, y in zip(a, b):
        if (x is None) != (y is None):
            one += 1
            continue
        if x is None:
            continue
        d_xi = max(d_xi, float(np.abs(np.r_[x.omega_body - y.omega_body, x.v_body - y.v_body]).max()))
        d_cov = max(d_cov, float(np.abs(x.cov - y.cov).max() / np.abs(y.cov).max()))
    return d_xi, d_cov, one


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log", help="a flight log with images (e.g. /work/scratch/s2/s26.mat)")
    ap.add_argument("--ref", default="main", help="git revision of the old flow modules (default main)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=0, help="at most this many frames (0: all)")
    ap.add_argument("--kernels", default="numpy", choices=backend.IMPLEMENTATIONS)
    a = ap.parse_args(argv)
    backend.select(a.kernels)
    cfg = Config()
    fl = read_flight(a.log)
    calls = record(fl, cfg, a.frames)
    old = load_reference(a.ref, a.kernels)
    g0 = gitref.gauge()
    # warm both (numba: compile) on a short prefix, then the timed passes
    replay((old, new_tracker), fl.calib, cfg.flow, calls[:20], 1)
    best, (tw_old, tw_new) = replay((old, new_tracker), fl.calib, cfg.flow, calls, a.repeats)
    g1 = gitref.gauge()
    ms = 1e3 * best
    print(f"{a.log}: {len(calls)} frames, kernels {a.kernels}, best of {a.repeats} interleaved passes; "
          f"gauge {g0:.3f} s before, {g1:.3f} s after")
    print(f"{'ms per frame':24s} {'old (' + a.ref + ')':>18s} {'new':>14s}   new/old")
    for i, name in enumerate(("flow step (mean)", "  KLT part (mean)", "  twist part (mean)")):
        o, nw = ms[0, i].mean(), ms[1, i].mean()
        print(f"{name:24s} {o:18.3f} {nw:14.3f}   {nw / o:6.3f}")
    o, nw = np.median(ms[0, 0]), np.median(ms[1, 0])
    print(f"{'flow step (median)':24s} {o:18.3f} {nw:14.3f}   {nw / o:6.3f}")
    d_xi, d_cov, one = differences(tw_old, tw_new)
    print(f"twists: {sum(x is not None for x in tw_new)} new, {sum(x is not None for x in tw_old)} old; "
          f"largest difference {d_xi:.2e} (rad/s, m/s), covariance {d_cov:.2e} (relative); "
          f"{one} frames with a twist in only one")
    return best


if __name__ == "__main__":
    main()
