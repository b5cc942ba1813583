"""Micro-benchmark of the AprilTag detector, old vs new (not collected by pytest).

    python tests/bench/bench_detect.py [--flight /tmp/fig8_60.npz] [--step 1] [--no-extra]
                                 [--degrade] [--ref-rev 4c21d1b | --ref FILE] [--threads 1]

Compares ``frontends.tags.detect.detect_tags`` with that of an older ``frontends/detect.py``
(default: ``git show 4c21d1b:frontends/detect.py``, the three-window version before issue 6; or
any file with ``--ref``), on the same images, old and new called alternately on each image (the
order swapped from one image to the next) so that the load of a shared machine hits both alike.

Flights: ``--flight`` (a saved flight with images, e.g. the 60 s figure-eight of issue 6; without
it a 20 s figure-eight is simulated), and unless ``--no-extra`` five short simulated ones:
figure-eights at 0.5 m, 1.2-1.4 m and 1.5-1.9 m (the real course flight 1 reaches 1.8 m), a
faster figure-eight with larger tilts, a fast yaw. Corner errors are against the noiseless truth:
the mat's corners projected with the true pose of each packet (``meta['true_*_world_body']``,
the pose the image was rendered from). ``--degrade`` repeats the main flight (every 10th image)
and the 0.5 m and 1.2-1.4 m ones (every 3rd) on degraded images (vignetting, lighting ramp, blur, motion
blur, darker, low contrast, noise, a shadow edge, all but the shadow, a harsher mix with a
lighting ramp) for the tag counts.

Prints per flight and overall: median / p90 ms per image of the whole ``detect_tags`` call (wall
time, and the thread's CPU time: no waiting for the core, but still slowed by a busy sibling
core) and the old/new ratio; tags found (total; frames with fewer / more tags than the old
detector, the largest per-frame loss); detections farther than 3 px from the true tag (wrong);
corner error median / p99 / max (px).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

from frontends.core.calib import Calibration  # noqa: E402
from frontends.core.geometry import inv_T, make_T  # noqa: E402
from frontends.logs.npz import load_flight  # noqa: E402
from frontends.sim import trajectory  # noqa: E402
from frontends.sim.simulate import SimOptions, simulate  # noqa: E402
from frontends.tags import detect as new_detect  # noqa: E402

import gitref  # noqa: E402  (tests/bench/gitref.py, beside this script)

DETECT_PATHS = ("frontends/tags/detect.py", "frontends/detect.py")   # since issue 13; before it


def load_reference(path: str | None, rev: str):
    """The old detect module: the file ``path``, or the detector's file at git revision ``rev``
    (imported inside the package, for its relative imports: tests/bench/gitref.py)."""
    text = Path(path).read_text() if path else gitref.source_at(rev, DETECT_PATHS)[1]
    return gitref.load_module("detect", text)


def truth_px(calib, T_world_body, ids):
    T_cw = inv_T(T_world_body @ calib.T_body_cam)
    Xw = calib.tagmap.corners_world(ids).reshape(-1, 3)
    return calib.camera.project(Xw @ T_cw[:3, :3].T + T_cw[:3, 3]).reshape(-1, 5, 2)


def extra_flights():
    opts = SimOptions(seed=7, pixel_noise_px=0.0, imu=False)
    trajs = {"low 0.5 m": trajectory.figure_eight(duration=12.0, height=0.5),
             "high 1.2-1.4 m": trajectory.figure_eight(duration=12.0, height=1.3),
             "very high 1.5-1.9 m": trajectory.figure_eight(duration=8.0, height=1.7),
             "fast, tilted": trajectory.figure_eight(duration=12.0, height=0.9, period=5.0, size=(1.0, 0.7)),
             "fast yaw": trajectory.fast_yaw(duration=8.0, height=0.8, yaw_rate=3.0)}
    return {k: simulate(t, opts=opts) for k, t in trajs.items()}


def degradations(shape, rng):
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    u8 = lambda x: np.clip(x, 0, 255).astype(np.uint8)  # noqa: E731
    k = np.zeros((7, 7))
    k[3] = 1 / 7
    vign = lambda im: u8(im * (1 - 0.6 * r2))  # noqa: E731
    contrast = lambda im: u8(90 + (im.astype(float) - 25) * 80 / 205)  # noqa: E731
    noise = lambda im, s=8: u8(im + rng.normal(0, s, im.shape))  # noqa: E731
    mblur = lambda im: cv2.filter2D(im, -1, k)  # noqa: E731
    return {"vignetting": vign,
            "lighting ramp": lambda im: u8(im * (0.35 + 0.65 * xx / W)),
            "blur 1.5 px": lambda im: cv2.GaussianBlur(im, (0, 0), 1.5),
            "motion blur 7 px": mblur,
            "3x darker": lambda im: u8(im * 0.3 + rng.normal(0, 3, im.shape)),
            "low contrast": contrast,
            "noise 8": noise,
            "shadow edge": lambda im: u8(np.where(xx + 0.5 * yy > W * 0.5, im * 0.45, im)),
            "all but shadow": lambda im: noise(cv2.filter2D(vign(contrast(im)), -1, np.ones((1, 5)) / 5), 5),
            # like tests/flights/test_detect.py's mix: the dark side keeps ~20 grey levels of contrast
            "harsh mix": lambda im: noise(cv2.filter2D(u8(vign(contrast(im)) * (0.5 + 0.5 * xx / W)), -1,
                                                       np.ones((1, 5)) / 5), 5)}


def compare(name, images, Ts, calib, old, new):
    """Run both modules' default detect_tags alternately on every image (the new one with its
    second pass on frames where the first finds nothing); times, counts, corner errors."""
    t_old, t_new, n_old, n_new, e_old, e_new, bad = [], [], [], [], [], [], [0, 0]
    c_old, c_new = [], []
    for k, im in enumerate(images):
        calls = [(old, t_old, c_old), (new, t_new, c_new)]
        res = {}
        for mod, tl, cl in (calls if k % 2 == 0 else calls[::-1]):
            c0, t0 = time.thread_time(), time.perf_counter()
            tags = mod.detect_tags(im, calib)
            tl.append(time.perf_counter() - t0)
            cl.append(time.thread_time() - c0)
            res[id(tl)] = tags
        for j, (tags, nl, el) in enumerate(((res[id(t_old)], n_old, e_old), (res[id(t_new)], n_new, e_new))):
            nl.append(len(tags))
            if len(tags):
                err = np.linalg.norm(tags.corners_px - truth_px(calib, Ts[k], tags.ids), axis=-1)
                wrong = err.max(axis=1) > 3.0      # a wrong id or a corner on the wrong edge
                bad[j] += int(wrong.sum())
                el.append(err[~wrong].ravel())
    r = dict(name=name, n=len(images), t_old=1e3 * np.array(t_old), t_new=1e3 * np.array(t_new),
             c_old=1e3 * np.array(c_old), c_new=1e3 * np.array(c_new),
             n_old=np.array(n_old), n_new=np.array(n_new), bad=bad,
             e_old=np.concatenate(e_old) if e_old else np.zeros(0),
             e_new=np.concatenate(e_new) if e_new else np.zeros(0))
    report(r)
    return r


def _err(e):
    return f"{np.median(e):.3f} / {np.percentile(e, 99):.3f} / {e.max():.3f}" if e.size else "-"


def report(r):
    to, tn = r["t_old"], r["t_new"]
    d = r["n_new"] - r["n_old"]
    print(f"{r['name']}: {r['n']} images")
    print(f"   time ms  median / p90   old {np.median(to):.2f} / {np.percentile(to, 90):.2f}   "
          f"new {np.median(tn):.2f} / {np.percentile(tn, 90):.2f}   ratio (old/new median) {np.median(to) / np.median(tn):.2f}")
    co, cn = r["c_old"], r["c_new"]
    print(f"   cpu ms   median / p90   old {np.median(co):.2f} / {np.percentile(co, 90):.2f}   "
          f"new {np.median(cn):.2f} / {np.percentile(cn, 90):.2f}   ratio (old/new median) {np.median(co) / np.median(cn):.2f}")
    print(f"   tags     old {r['n_old'].sum()}  new {r['n_new'].sum()}   frames new < old {np.sum(d < 0)} "
          f"(largest loss {max(0, -d.min())}), new > old {np.sum(d > 0)}; frames with no tag old "
          f"{np.sum(r['n_old'] == 0)} new {np.sum(r['n_new'] == 0)}; wrong (> 3 px) old {r['bad'][0]} new {r['bad'][1]}")
    print(f"   corner error px  median / p99 / max   old {_err(r['e_old'])}   new {_err(r['e_new'])}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--flight", default="/tmp/fig8_60.npz" if Path("/tmp/fig8_60.npz").exists() else None,
                    help="saved flight with images and meta truth (default /tmp/fig8_60.npz if present, else simulate 20 s)")
    ap.add_argument("--step", type=int, default=1, help="use every step-th image of the main flight")
    ap.add_argument("--no-extra", action="store_true", help="skip the four short simulated flights")
    ap.add_argument("--degrade", action="store_true", help="also degraded images of the main and the high flight")
    ap.add_argument("--ref", default=None, help="old detect.py file (default: the detector at --ref-rev)")
    ap.add_argument("--ref-rev", default="4c21d1b", help="git revision of the old detector (default 4c21d1b)")
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (default 1: one core)")
    a = ap.parse_args()
    cv2.setNumThreads(a.threads)
    old = load_reference(a.ref, a.ref_rev)
    for mod in (old, new_detect):     # build the cached default detectors outside the timing
        mod.detect_tags(np.zeros((240, 376), np.uint8), Calibration())
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} thread(s), load average {os.getloadavg()[0]:.2f}; "
          f"old: {a.ref or a.ref_rev}")
    if a.flight:
        main_fl, main_name = load_flight(a.flight), Path(a.flight).name
    else:
        main_fl = simulate(trajectory.figure_eight(duration=20.0), opts=SimOptions(seed=0, pixel_noise_px=0.0, imu=False))
        main_name = "simulated figure-eight 20 s"
    flights = {main_name: (main_fl, a.step)}
    if not a.no_extra:
        flights.update({k: (f, 1) for k, f in extra_flights().items()})
    results = []
    for name, (fl, step) in flights.items():
        T = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
        sel = [k for k in range(0, len(fl), step) if fl.images[k] is not None]
        results.append(compare(name, [fl.images[k] for k in sel], T[sel], fl.calib, old, new_detect))
    if len(results) > 1:
        cat = {k: (np.concatenate([r[k] for r in results]) if k not in ("name", "n", "bad") else None)
               for k in results[0]}
        cat.update(name="ALL FLIGHTS", n=sum(r["n"] for r in results),
                   bad=[sum(r["bad"][j] for r in results) for j in range(2)])
        report(cat)
    if a.degrade:
        rng = np.random.default_rng(0)
        targets = [(main_name, main_fl, 10)] + [(k, f, 3) for k, (f, _) in flights.items()
                                                if k.startswith(("high", "low"))]
        for name, fl, step in targets:
            T = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
            sel = [k for k in range(0, len(fl), step) if fl.images[k] is not None]
            for dname, fn in degradations(fl.images[sel[0]].shape, rng).items():
                imgs = [fn(fl.images[k]) for k in sel]
                compare(f"{name}, {dname}", imgs, T[sel], fl.calib, old, new_detect)

if __name__ == "__main__":
    main()
