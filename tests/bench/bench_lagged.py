"""Why the lagged output is not read from gtsam (graph/estimators/smoother/lagged.py), measured:

1. gtsam's marginal of the state about to leave the fixed-lag window (``jointMarginalCovariance``
   of X, V on the smoother's iSAM2, asked right before the state leaves, as the lagged output
   needs it every frame) against the smoother's whole step, on the same frames;
2. iSAM2's own estimate of the leaving states (wildfire threshold 1e-3: back-substitution stops
   where a delta changes less) against the exact one (wildfire 0) and against the chain's, and
   what the exact one costs per frame (the two smoothers interleaved frame by frame).

    python tests/bench/bench_lagged.py [--duration 30] [--lag 2]
"""
from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X

import graph.estimators.smoother.online as online
from graph.config import Config
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.estimators.base import feed
from graph.estimators.smoother.online import Smoother


def marginal_cost(frames, cfg) -> dict:
    sm = Smoother(cfg, mode="fixed_lag")
    step, query = [], []
    lag = cfg.smoother.lag_s
    for f in frames:
        t0 = time.perf_counter()
        sm.add(f)
        sm.estimate()
        step.append(time.perf_counter() - t0)
        if f.t > frames[0].t + lag:          # the window is full: its oldest state leaves about now
            i = sm._live[0]
            t0 = time.perf_counter()
            sm._backend.getISAM2().jointMarginalCovariance([X(i), V(i)])
            query.append(time.perf_counter() - t0)
    return {"step_median_ms": 1e3 * float(np.median(step[200:])), "marginal_median_ms": 1e3 * float(np.median(query[200:]))}


def staleness(frames, cfg) -> dict:
    params = online._isam_params

    def exact(config, relin_threshold=None):
        p = params(config, relin_threshold)
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(0.0))
        return p
    online._isam_params = exact
    try:
        ref = Smoother(cfg, mode="fixed_lag")
    finally:
        online._isam_params = params
    stale = Smoother(cfg, mode="fixed_lag")
    t_ref, t_stale = [], []
    for k, f in enumerate(frames):
        for sm, out in ((ref, t_ref), (stale, t_stale)) if k % 2 else ((stale, t_stale), (ref, t_ref)):
            t0 = time.perf_counter()
            sm.add(f)
            sm.estimate()
            out.append(time.perf_counter() - t0)
    chain = Smoother(cfg, mode="fixed_lag", lagged=True)
    feed(chain, frames)
    r = ref.trajectory(with_cov=False).p_world_body
    d_stale = np.linalg.norm(stale.trajectory(with_cov=False).p_world_body - r, axis=1)
    d_chain = np.linalg.norm(chain.lagged_trajectory().p_world_body - r, axis=1)
    return {"stale_max_mm": 1e3 * float(d_stale.max()), "stale_rms_mm": 1e3 * float(np.sqrt(np.mean(d_stale**2))),
            "chain_max_mm": 1e3 * float(d_chain.max()),
            "exact_over_default_step": float(np.median(t_ref[200:]) / np.median(t_stale[200:]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--lag", type=float, default=2.0)
    a = ap.parse_args()
    cfg = Config()
    cfg.smoother.lag_s = a.lag
    frames = simulate_frames(tr.figure_eight(duration=a.duration), seed=3).frames
    m = marginal_cost(frames, cfg)
    print(f"figure-eight {a.duration:g} s, lag {a.lag:g} s: fixed-lag step {m['step_median_ms']:.3f} ms (median); "
          f"gtsam's marginal of the leaving state {m['marginal_median_ms']:.3f} ms "
          f"({m['marginal_median_ms'] / m['step_median_ms']:.1f}x the step)")
    s = staleness(frames, cfg)
    print(f"leaving states against exact iSAM2 (wildfire 0): iSAM2's own read max {s['stale_max_mm']:.3f} mm, "
          f"rms {s['stale_rms_mm']:.3f} mm; the chain's max {s['chain_max_mm']:.5f} mm; iSAM2 with wildfire 0 "
          f"costs {s['exact_over_default_step']:.2f}x the default's step (medians, interleaved)")


if __name__ == "__main__":
    main()
