"""The online smoother's per-frame cost with its mount estimated as the flight goes
(``graph.estimators.smoother.windowcal``) against the same smoother without calibration (a
script, not collected by pytest; issue 14's target: <= 1.3x). The measurement is
``graph.app.bench_selfcal.online_smoother`` (also in ``tagsmooth bench``, section "selfcal"):

    python tests/bench/bench_windowcal.py [--duration 30] [--repeats 3] [--window 5]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from graph.app.bench_selfcal import flight, online_smoother  # noqa: E402
from graph.config import Config  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="s of simulated flight")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--window", type=float, default=5.0, help="[selfcal] online_window_s")
    args = ap.parse_args(argv)
    frames, calib = flight(args.duration)
    r = online_smoother(Config(), frames, calib, args.repeats, args.window)
    print(f"{r['frames']} frames, {r['windows']} windows of {r['window_s']:g} s (Gauss-Newton steps {r['gn_steps']})")
    print(f"  per frame (each frame's best of {args.repeats}): plain {r['plain_ms']:.3f} ms, "
          f"windowed {r['calibrated_ms']:.3f} ms: windowed/plain {r['ratio']:.2f}")
    print(f"  window solves: {r['window_solve_ms']:.1f} ms each (best of the repeats), "
          f"{r['window_solves_per_frame_ms']:.3f} ms a frame amortised; the start-up seed once: {r['seed_s']:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
