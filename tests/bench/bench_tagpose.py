"""Micro-benchmark of frontends.tags.pose.estimate_tag_pose: this tree against a git revision.

Not collected by pytest (no test_ prefix). Run from the repository root:

    python tests/bench/bench_tagpose.py [flight] [--repeats 5] [--ref HEAD] [--rounds 1]

flight: any log ``frontends.logs.read_flight`` reads that has tag corners (s26.mat, a saved
.npz, ...). The reference is the tag pose module at git revision REF (--ref, default HEAD; once
this tree is committed, pass the commit before it: ``frontends/tags/pose.py``, or
``frontends/tagpose.py`` before issue 13) written to a temporary file and imported as a module
of the package (its imports resolve to this tree's frontends: tests/bench/gitref.py), with REF's
TagPose (from REF's measurements module: building the measurement is part of the cost) and, on
the numpy kernels (the default), REF's numpy kernels (``frontends/tags/kernels.py`` and the
measurement checks of ``frontends/core/kernels.py``, where REF has them). Both
implementations run on every frame of the flight, interleaved frame by frame (old, new, old, ...
with the order alternating), so load from other processes hits both alike; the per-frame time of
each is its best over ``--repeats`` passes. Three more cases run the same way on at most 500
frames and two passes, and are compared on all frames: one wrong id per frame with >= 3 tags
(the consensus path), the detection-mode config (pixel_sigma_px = detected_pixel_sigma_px) and
corners only (use_centre=False). Printed: median / p90 per frame (ms), their ratio (and, for
the flight as given, the new one timed alone, without the old one's calls in between), and the
largest difference of pose (pose_error, rad / m), covariance (relative to its largest entry) and
reprojection RMSE, and how many reason strings or kept id sets differ. ``--rounds N`` repeats
the timing of the flight as given N times, each with a pure-Python gauge (a 5e6-step loop, the
README's: the machine's speed swings 2x within minutes), and skips the other cases.
Without a flight file, a 20 s simulated figure eight is made (frontends.sim.simulate).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import types
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from frontends.core import backend  # noqa: E402
from frontends.core.geometry import pose_error  # noqa: E402
from frontends.tags import pose as new  # noqa: E402
from graph.config import Config  # noqa: E402

import gitref  # noqa: E402  (tests/bench/gitref.py, beside this script)


def _numpy_kernels_at(rev, path):
    """REF's numpy kernels module at ``path`` as a namespace of its ``__all__``, or None when
    REF has no such file (before the kernels were split: REF then runs this tree's)."""
    try:
        _, text = gitref.source_at(rev, (path,))
    except SystemExit:
        return None
    mod = gitref.load_module(path.replace("/", "_")[:-3], text)
    return types.SimpleNamespace(**{k: getattr(mod, k) for k in mod.__all__})


def load_reference(rev="HEAD"):
    """The tag pose module at git revision rev, imported as frontends._tagpose_ref, with the
    TagPose of the measurements module at rev (its validation is part of the cost); on the
    numpy kernels, both with rev's numpy kernels."""
    mods = {}
    for name, paths in (("measurements", ("frontends/core/measurements.py", "frontends/measurements.py")),
                        ("tagpose", ("frontends/tags/pose.py", "frontends/tagpose.py"))):   # since issue 13; before
        mods[name] = gitref.load_module(name, gitref.source_at(rev, paths)[1])
    mods["tagpose"].TagPose = mods["measurements"].TagPose
    if backend.active() == "numpy":
        for mod, path in ((mods["tagpose"], "frontends/tags/kernels.py"),
                          (mods["measurements"], "frontends/core/kernels.py")):
            ns = _numpy_kernels_at(rev, path)
            if ns is not None and hasattr(mod, "kernels"):
                mod.kernels = ns
    return mods["tagpose"]


def load_frames(path):
    if path:
        from frontends.logs import read_flight
        fl = read_flight(path)
    else:
        from frontends.sim import trajectory
        from frontends.sim.simulate import SimOptions, simulate
        fl = simulate(trajectory.figure_eight(duration=20.0), opts=SimOptions(seed=1, jitter=False))
    frames = [(float(fl.t[k]), fl.tags[k].ids, fl.tags[k].corners_px) for k in range(len(fl))
              if fl.tags[k] is not None and len(fl.tags[k].ids)]
    return frames, fl.calib


def with_wrong_ids(frames, calib, rng):
    """One id per frame with >= 3 tags replaced by an id not in view (tests/unit/test_tagpose.py)."""
    out = []
    for t, ids, px in frames:
        if len(ids) < 3:
            continue
        bad = np.array(ids).copy()
        bad[rng.integers(len(ids))] = rng.choice(np.setdiff1d(np.arange(calib.tagmap.n_tags), ids))
        out.append((t, bad, px))
    return out


def timed(frames, calib, cfg, repeats):
    """Per-frame best-of-repeats times (s) of old and new, interleaved."""
    fns = (ref.estimate_tag_pose, new.estimate_tag_pose)
    best = np.full((2, len(frames)), np.inf)
    clock = time.perf_counter
    for rep in range(repeats):
        for k, (t, ids, px) in enumerate(frames):
            for j in ((0, 1) if (k + rep) % 2 == 0 else (1, 0)):
                t0 = clock()
                fns[j](t, ids, px, calib, cfg)
                best[j, k] = min(best[j, k], clock() - t0)
    return best


def timed_alone(frames, calib, cfg, repeats):
    """Per-frame best-of-repeats times (s) of the new implementation alone (not interleaved:
    the old code's different calls do not evict the new one's from the caches in between)."""
    best = np.full(len(frames), np.inf)
    clock, fn = time.perf_counter, new.estimate_tag_pose
    for _ in range(repeats):
        for k, (t, ids, px) in enumerate(frames):
            t0 = clock()
            fn(t, ids, px, calib, cfg)
            best[k] = min(best[k], clock() - t0)
    return best


def compare(frames, calib, cfg):
    """Largest differences between old and new over the frames."""
    d = dict(rot=0.0, pos=0.0, cov=0.0, rmse=0.0, n=0, none=0, reasons=0, ids=0)
    for t, ids, px in frames:
        a, wa = ref.estimate_tag_pose(t, ids, px, calib, cfg)
        b, wb = new.estimate_tag_pose(t, ids, px, calib, cfg)
        d["reasons"] += wa != wb
        if a is None or b is None:
            d["none"] += 1
            d["reasons"] += (a is None) != (b is None)
            continue
        d["n"] += 1
        e = pose_error(b.T_world_body, a.T_world_body)
        d["rot"] = max(d["rot"], float(np.abs(e[:3]).max()))
        d["pos"] = max(d["pos"], float(np.abs(e[3:]).max()))
        d["cov"] = max(d["cov"], float(np.abs(b.cov - a.cov).max() / np.abs(a.cov).max()))
        d["rmse"] = max(d["rmse"], abs(b.reproj_rmse_px - a.reproj_rmse_px))
        d["ids"] += (a.tag_ids != b.tag_ids) or (a.n_rejected != b.n_rejected)
    return d


def main():
    global ref
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    default = "/tmp/fig8_60.npz" if Path("/tmp/fig8_60.npz").exists() else None
    ap.add_argument("flight", nargs="?", default=default, help="a flight with given corners")
    ap.add_argument("--repeats", type=int, default=5, help="timed passes (best of them per frame)")
    ap.add_argument("--ref", default="HEAD", help="git revision of the reference implementation")
    ap.add_argument("--rounds", type=int, default=0,
                    help="time the flight as given this many times, each with the gauge; no other cases")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    ref = load_reference(args.ref)
    frames, calib = load_frames(args.flight)
    cfg = Config().tagpose
    rng = np.random.default_rng(0)
    cases = {
        "given corners": (frames, cfg),
        "wrong ids": (with_wrong_ids(frames, calib, rng), cfg),
        "detection cfg": (frames, dataclasses.replace(
            cfg, pixel_sigma_px=cfg.detected_pixel_sigma_px)),
        "corners only": (frames, dataclasses.replace(cfg, use_centre=False)),
    }
    n_tags = np.mean([len(f[1]) for f in frames])
    print(f"{len(frames)} frames, {n_tags:.1f} tags per frame ({args.flight or 'simulated'}); "
          f"{backend.active()} kernels; ref {args.ref}")
    if args.rounds:
        for k in range(args.rounds):
            g = gitref.gauge()
            best = timed(frames, calib, cfg, args.repeats) * 1e3
            mean, med = best.mean(axis=1), np.median(best, axis=1)
            print(f"round {k + 1}: gauge {g:.3f} s; ms per frame (mean of the per-frame bests) "
                  f"old {mean[0]:.4f}  new {mean[1]:.4f}  ratio {mean[0] / mean[1]:.3f}; "
                  f"median old {med[0]:.4f}  new {med[1]:.4f}")
        d = compare(frames, calib, cfg)
        print(f"max diff: rotation {d['rot']:.2e} rad, position {d['pos']:.2e} m, cov {d['cov']:.2e}, "
              f"rmse {d['rmse']:.2e} px; {d['n']} poses, {d['reasons']} reason / {d['ids']} id-set mismatches")
        return
    for name, (fr, c) in cases.items():
        sub = fr if name == "given corners" else fr[::max(1, len(fr) // 500)]
        best = timed(sub, calib, c, args.repeats if name == "given corners" else 2) * 1e3
        med, p90 = np.median(best, axis=1), np.percentile(best, 90, axis=1)
        d = compare(fr, calib, c)
        print(f"\n[{name}] {len(sub)} frames timed, {len(fr)} compared")
        print(f"  old  median {med[0]:.3f} ms  p90 {p90[0]:.3f} ms")
        print(f"  new  median {med[1]:.3f} ms  p90 {p90[1]:.3f} ms")
        print(f"  ratio old/new  median {med[0] / med[1]:.2f}  p90 {p90[0] / p90[1]:.2f}")
        if name == "given corners":
            alone = timed_alone(sub, calib, c, args.repeats) * 1e3
            print(f"  new alone (not interleaved with old)  median {np.median(alone):.3f} ms  "
                  f"p90 {np.percentile(alone, 90):.3f} ms")
        print(f"  max diff: rotation {d['rot']:.2e} rad, position {d['pos']:.2e} m, "
              f"cov {d['cov']:.2e} (rel. to max entry), rmse {d['rmse']:.2e} px; "
              f"{d['n']} poses, {d['none']} None, "
              f"{d['reasons']} reason / {d['ids']} id-set mismatches")


if __name__ == "__main__":
    main()
