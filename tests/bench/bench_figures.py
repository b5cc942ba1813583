"""The report's figures, this tree against a git revision (a script, not collected by pytest):

    python tests/bench/bench_figures.py FLIGHT [--ref REV] [--repeats 5]

FLIGHT is run once as ``tagsmooth run`` runs it (``graph.runner.run``, ``compute_metrics``) and
the report's figure jobs (png name, plots function, arguments) are made from it by this tree's
``graph.outputs.report.figure_jobs`` and by REF's (the report module at git revision REF, --ref,
default HEAD; once this tree is committed, the commit before it, imported from its source as a
module of the package: tests/bench/gitref.py). E.g. the 26 s log of issue 16:

    tagsmooth simulate figs26.mat --duration 26 --rate 46.4 --seed 3

Each tree's jobs are drawn to PNG bytes in this process by its plots module (REF's imported the
same way), interleaved (old, new, new, old, ...) so that load from other processes hits both
alike; each figure's time is its best of --repeats, in CPU time of this process
(``time.process_time``: a process waiting for a core is not charged). Printed per figure: ms of
both, their ratio and the PNG sizes; then the totals, and "cold": a fresh interpreter unpickling
its tree's jobs, importing its plots module and drawing every figure once (what a figure worker
of ``tagsmooth run`` pays, or the main process with ``TAGSMOOTH_FIGURE_WORKERS=0``, less the
imports it already has: imports, caches cold, one-time parsers), best of --repeats, interleaved.
"""
from __future__ import annotations

import argparse
import pickle
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import gitref  # noqa: E402  (tests/bench/gitref.py, beside this script)

PLOTS = ("graph/outputs/plots.py",)
REPORT = ("graph/outputs/report.py",)


def figure_jobs(flight_path: str, ref: str) -> dict:
    """{"new": this tree's figure jobs, "ref": REF's (its report module's figure_jobs, imported
    from its source like the plots module), each pickled, "rev": ref} of one run of the flight."""
    from frontends.logs import read_flight
    from graph.config import Config
    from graph.outputs.report import compute_metrics, figure_jobs as jobs_of
    from graph.runner import run

    config = Config()
    flight = read_flight(flight_path, config=config)
    result = run(flight, config)
    _, errs, _ = compute_metrics(result, config)
    old = gitref.load_module("report", gitref.source_at(ref, REPORT)[1])
    # each list pickled on its own: a cold interpreter unpickles only its own tree's
    return {"new": pickle.dumps(jobs_of(result, errs)), "ref": pickle.dumps(old.figure_jobs(result, errs)), "rev": ref}


def draw(mod, job) -> tuple[float, int]:
    name, fn, args = job
    t = time.process_time()
    data = mod.png_bytes(getattr(mod, fn)(*args))
    return time.process_time() - t, len(data)


COLD = """
import pickle, sys, time
sys.path[:0] = [{root!r}, {bench!r}]
data = open({cache!r}, "rb").read()
t = time.process_time()
jobs = pickle.loads(pickle.loads(data)[{key!r}])   # what a figure worker is sent (and imports for it)
if {rev!r}:
    import gitref
    p = gitref.load_module("plots", gitref.source_at({rev!r}, {paths!r})[1])
else:
    import graph.outputs.plots as p
for name, fn, args in jobs:
    p.png_bytes(getattr(p, fn)(*args))
print(time.process_time() - t)
"""


def cold_s(rev: str | None, cache: str, repeats: int = 3) -> float:
    """Best of ``repeats`` fresh interpreters, each unpickling its tree's figure jobs, importing
    its plots module (this tree's, or REF's) and drawing every figure once: what one figure
    worker or one ``TAGSMOOTH_FIGURE_WORKERS=0`` run pays (imports, caches cold, one-time
    parsers), in CPU time of that process."""
    code = COLD.format(root=str(ROOT), bench=str(ROOT / "tests" / "bench"), cache=cache, rev=rev or "",
                       paths=PLOTS, key="ref" if rev else "new")
    return min(float(subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, capture_output=True,
                                    text=True).stdout.split()[-1]) for _ in range(repeats))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("flight", help="a log tagsmooth run reads (e.g. a simulated 26 s MAT file)")
    ap.add_argument("--ref", default="HEAD", help="git revision of the reference plots module")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    data = figure_jobs(args.flight, args.ref)
    jobs = {"old": pickle.loads(data["ref"]), "new": pickle.loads(data["new"])}

    from graph.outputs import plots as new
    old = gitref.load_module("plots", gitref.source_at(args.ref, PLOTS)[1])
    mods = {"old": old, "new": new}
    for key, mod in mods.items():          # fonts and caches warm in both, as in a figure worker
        draw(mod, jobs[key][-1])
    names = [name for name, _, _ in jobs["new"]]
    assert names == [name for name, _, _ in jobs["old"]], "the two trees draw different figures"
    best = {(m, n): (float("inf"), 0) for m in mods for n in names}
    for r in range(args.repeats):
        order = ("old", "new") if r % 2 == 0 else ("new", "old")
        for i, name in enumerate(names):
            for key in order:
                s, size = draw(mods[key], jobs[key][i])
                best[key, name] = (min(best[key, name][0], s), size)
    print(f"the report's figures, best of {args.repeats} (ms; PNG kB): {args.ref} against this tree")
    print(f"{'figure':22s} {'ref ms':>8s} {'new ms':>8s} {'ratio':>6s} {'ref kB':>7s} {'new kB':>7s}")
    tot = {"old": 0.0, "new": 0.0}
    for name in names:
        (so, ko), (sn, kn) = best["old", name], best["new", name]
        tot["old"] += so
        tot["new"] += sn
        print(f"{name:22s} {1e3 * so:8.1f} {1e3 * sn:8.1f} {so / sn:6.2f} {ko / 1e3:7.0f} {kn / 1e3:7.0f}")
    print(f"{'all':22s} {1e3 * tot['old']:8.1f} {1e3 * tot['new']:8.1f} {tot['old'] / tot['new']:6.2f}")
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:   # this run's own jobs for the fresh interpreters, removed after
        cache = str(Path(tmp) / "jobs.pkl")
        Path(cache).write_bytes(pickle.dumps(data))
        co, cn = [], []
        for _ in range(args.repeats):        # interleaved, as above
            co.append(cold_s(args.ref, cache, 1))
            cn.append(cold_s(None, cache, 1))
    print(f"{'cold (unpickle, import, all)':22s} {1e3 * min(co):8.1f} {1e3 * min(cn):8.1f} {min(co) / min(cn):6.2f}"
          "   (a fresh interpreter each)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
