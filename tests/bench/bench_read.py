"""Reading a course-format MAT log (the ``read`` stage of ``tagsmooth run``), this tree against a
git revision (a script, not collected by pytest):

    python tests/bench/bench_read.py LOG.mat [LOG.mat ...] [--ref REV] [--repeats 7]

E.g. the 26 s log of issue 16 (1,178 packets with images, 108 MB):

    tagsmooth simulate s26.mat --duration 26 --rate 46.4 --seed 3
    python tests/bench/bench_read.py s26.mat --ref b9010b2

REF's ``frontends/logs/matfile.py`` and ``studentdata.py`` (--ref, default main) are imported
from their source as modules of the package (tests/bench/gitref.py); each tree reads the log as
``frontends.logs._read_mat`` does (the variables' names, the checked load of data/vicon/time,
the reader, ``check_flight``), in this process, interleaved (ref, new, new, ref, ...) so that
load from other processes hits both alike. Printed per log: the best and the median of
--repeats in wall-clock seconds, per stage (``load``: the walk and scipy's read; ``reader``:
``read_studentdata``; ``all``) and their ratio; a pure-Python gauge (a 5-million-step loop)
before and after, to say how fast the machine was. The flights of both trees are checked to be
identical (tests/unit/same_flight.assert_identical) before anything is timed.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import gitref  # noqa: E402  (tests/bench/gitref.py, beside this script)

VARIABLES = ["data", "vicon", "time"]


def trees(ref: str) -> dict:
    """{"ref": (matfile, studentdata) of REF, "new": this tree's}."""
    from frontends.logs import matfile, studentdata
    old_mat = gitref.load_module("matfile", gitref.source_at(ref, ("frontends/logs/matfile.py",))[1])
    old_sd = gitref.load_module("studentdata", gitref.source_at(ref, ("frontends/logs/studentdata.py",))[1])
    old_sd._loadmat = old_mat._loadmat
    return {"ref": (old_mat, old_sd), "new": (matfile, studentdata)}


def read(tree, path: Path) -> tuple:
    """(flight, {stage: seconds}) of one read of the log by one tree."""
    from frontends.logs.checks import check_flight
    mat, sd = tree
    t0 = time.perf_counter()
    names = mat.mat_variables(path)
    assert "data" in names, f"{path}: not a studentdata log"
    m = mat._loadmat(path, variables=VARIABLES)
    t1 = time.perf_counter()
    flight = check_flight(sd.read_studentdata(path, _mat=m), str(path))
    t2 = time.perf_counter()
    return flight, {"load": t1 - t0, "reader": t2 - t1, "all": t2 - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+", type=Path, help="course-format MAT logs (studentdata)")
    ap.add_argument("--ref", default="main", help="git revision of the reference reader (default main)")
    ap.add_argument("--repeats", type=int, default=7, help="reads of each log by each tree")
    args = ap.parse_args(argv)
    from tests.unit.same_flight import assert_identical

    g0 = gitref.gauge()
    mods = trees(args.ref)
    print(f"ref {args.ref} against this tree; gauge {g0:.3f} s (5M-step Python loop)")
    for path in args.logs:
        assert_identical(read(mods["ref"], path)[0], read(mods["new"], path)[0], path.name)
        times = {"ref": [], "new": []}
        for r in range(args.repeats):
            for which in (("ref", "new") if r % 2 == 0 else ("new", "ref")):
                times[which].append(read(mods[which], path)[1])
        print(f"{path.name}: identical flights; seconds, best (median) of {args.repeats}")
        for stage in ("load", "reader", "all"):
            row = {w: [t[stage] for t in times[w]] for w in times}
            best = {w: min(v) for w, v in row.items()}
            med = {w: statistics.median(v) for w, v in row.items()}
            print(f"  {stage:7s} ref {best['ref']:.3f} ({med['ref']:.3f})  new {best['new']:.3f} ({med['new']:.3f})"
                  f"  ref/new {best['ref'] / best['new']:.2f}x ({med['ref'] / med['new']:.2f}x)")
    print(f"gauge {gitref.gauge():.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
