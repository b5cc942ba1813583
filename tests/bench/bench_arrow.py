"""The calibrated offline smoother's marginals and the whole smoother, this tree against a git
revision (a script, not collected by pytest):

    python tests/bench/bench_arrow.py FLIGHT [--ref REV] [--repeats 5]

FLIGHT is read and run online once (``graph.runner.run``: its frames and the self-calibration
plan); ``smooth_offline_calib`` of this tree then runs on those frames and the graph it hands to
``arrow_marginals`` is kept. REF's ``smoother/calibrated.py`` and ``smoother/calib_factors.py``
(git revision REF, default HEAD; once this tree is committed, the commit before it) are imported
from their source (tests/bench/gitref.py), REF's calibrated module pointed at REF's factors.
Timed, interleaved (old, new, new, old, ...), best of --repeats in CPU time of this process:
the flight's graph (``_batch``), its calibration problem (``_Problem``: the records, the smoothed
IMU rates; REF's ``calibration/startup.py`` imported for it too), the calibration factors of one
Gauss-Newton iteration (``_Problem.factors`` at the solution),
``arrow_marginals`` of the kept graph, ``offline._chain_marginals`` (the smoother without the
calibration: its batch graph at its solution; REF's offline module), and ``smooth_offline_calib`` of the frames (graph, Gauss-
Newton, marginals); beside them a pure-Python gauge (a 5e6-step loop) per repeat, for the
machine's speed at the time. Printed: the times, their ratios, and the largest differences of
the results (relative to each result's largest entry). E.g. the 26 s log of issue 16:

    tagsmooth simulate s26.mat --duration 26 --rate 46.4 --seed 3
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import gitref  # noqa: E402  (tests/bench/gitref.py, beside this script)

CALIBRATED = ("graph/estimators/smoother/calibrated.py",)
FACTORS = ("graph/estimators/smoother/calib_factors.py",)
STARTUP = ("graph/estimators/calibration/startup.py",)
OFFLINE = ("graph/estimators/smoother/offline.py",)


def cpu(fn, *args, **kw):
    t = time.process_time()
    out = fn(*args, **kw)
    return time.process_time() - t, out


def rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.nanmax(np.abs(a - b)) / max(np.nanmax(np.abs(a)), 1e-300))   # NaN: frames without a state


def problem(mod, frames, config, plan, has_imu, batch=None):
    """mod's ``_Problem`` of the frames (its calibration factors at any values); batch: the
    frames' ``_batch`` (else made here)."""
    _, _, key, _, records = batch or mod._batch(frames, config, has_imu, plan.kind)
    state_t = np.array([f.t for f in frames], float)[key >= 0]
    return mod._Problem(frames, config, plan, has_imu, state_t, records)


def chain_problem(frames, config, has_imu):
    """(graph, values, n) of the smoother without the calibration (``offline.smooth_offline``'s
    batch graph at its Levenberg-Marquardt solution): the input of ``offline._chain_marginals``."""
    import gtsam
    from graph.estimators.smoother.factors import batch_graph
    graph, init, _, n = batch_graph(frames, config, has_imu)
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    return graph, gtsam.LevenbergMarquardtOptimizer(graph, init, p).optimize(), n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("flight", help="a log tagsmooth run reads (e.g. a simulated 26 s MAT file)")
    ap.add_argument("--ref", default="HEAD", help="git revision of the reference modules")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    from frontends.logs import read_flight
    from graph import runner
    from graph.config import Config
    import graph.estimators.smoother.calibrated as new

    config = Config()
    flight = read_flight(args.flight, config=config)
    res = runner.run(flight, config, mode="online", frontend_process=False)
    plan = res.calibration.get("plan")
    if plan is None or not plan.active:
        raise SystemExit(f"{args.flight}: no active self-calibration plan: nothing to compare")
    old_cf = gitref.load_module("calib_factors", gitref.source_at(args.ref, FACTORS)[1])
    old = gitref.load_module("calibrated", gitref.source_at(args.ref, CALIBRATED)[1])
    old.cf = old_cf
    old.held_stream = gitref.load_module("startup", gitref.source_at(args.ref, STARTUP)[1]).held_stream
    frames = res.frames
    kept = {}
    inner = new.arrow_marginals

    def keep(gfg, values, n):
        kept.update(gfg=gfg, values=values, n=n)
        return inner(gfg, values, n)
    new.arrow_marginals = keep
    try:
        new.smooth_offline_calib(frames, config, plan, flight.has_imu)
    finally:
        new.arrow_marginals = inner
    g, v, n = kept["gfg"], kept["values"], kept["n"]
    import graph.estimators.smoother.offline as new_off
    old_off = gitref.load_module("offline", gitref.source_at(args.ref, OFFLINE)[1])
    chain = chain_problem(frames, config, flight.has_imu)
    mods = {"old": old, "new": new}
    offs = {"old": old_off, "new": new_off}
    probs = {k: problem(m, frames, config, plan, flight.has_imu) for k, m in mods.items()}
    batch = new._batch(frames, config, flight.has_imu, plan.kind)
    tasks = {
        "_batch": lambda m: m._batch(frames, config, flight.has_imu, plan.kind)[3],
        "_Problem": lambda m: problem(m, frames, config, plan, flight.has_imu, batch).rec.tag_i.size,
        "_Problem.factors": lambda m: probs["old" if m is old else "new"].factors(v, n)[1],
        "arrow_marginals": lambda m: m.arrow_marginals(g, v, n),
        "_chain_marginals": lambda m: offs["old" if m is old else "new"]._chain_marginals(*chain),
        "smooth_offline_calib": lambda m: m.smooth_offline_calib(frames, config, plan, flight.has_imu),
    }
    best = {(t, k): float("inf") for t in tasks for k in mods}
    outs, gauges = {}, []
    for r in range(args.repeats):
        gauges.append(gitref.gauge())
        order = ("old", "new") if r % 2 == 0 else ("new", "old")
        for t, fn in tasks.items():
            for k in order:
                s, outs[t, k] = cpu(fn, mods[k])
                best[t, k] = min(best[t, k], s)
    print(f"{args.flight}: {n} states, {g.size()} linear factors; {args.ref} against this tree, "
          f"best of {args.repeats} (CPU ms)")
    print(f"{'':22s} {'ref ms':>8s} {'new ms':>8s} {'ratio':>6s}")
    for t in tasks:
        o, w = best[t, "old"], best[t, "new"]
        print(f"{t:22s} {1e3 * o:8.1f} {1e3 * w:8.1f} {o / w:6.2f}")
    print("pure-Python gauge (s, per repeat): " + " ".join(f"{x:.3f}" for x in gauges))
    a, b = outs["arrow_marginals", "old"], outs["arrow_marginals", "new"]
    print(f"_Problem.factors' cost at the solution: ref {outs['_Problem.factors', 'old']!r}, "
          f"new {outs['_Problem.factors', 'new']!r}")
    print("arrow_marginals, largest difference / largest entry: "
          + ", ".join(f"{nm} {rel(x, y):.1e}" for nm, x, y in zip(("cov9", "cov_c", "cross"), a, b)))
    print(f"_chain_marginals, largest difference / largest entry: "
          f"{rel(outs['_chain_marginals', 'old'], outs['_chain_marginals', 'new']):.1e}")
    (to, co), (tn, cn) = outs["smooth_offline_calib", "old"], outs["smooth_offline_calib", "new"]
    print("smooth_offline_calib, largest difference / largest entry: "
          f"position {rel(to.p_world_body, tn.p_world_body):.1e}, velocity {rel(to.v_world, tn.v_world):.1e}, "
          f"covariance {rel(to.cov, tn.cov):.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
