"""Sweep speed-up (issue 8): the same ≥ 40 simulated flights in one process, then on a LocalCluster
of 2 worker processes, timed in the same run. Not collected by pytest (a script):

    python tests/bench/bench_sweep.py [--flights 40] [--duration 10] [--workers 2] [--scenario figure8]

Both sweeps start cold (the serial one imports gtsam in this process at its first run, each
worker at its own) and write to separate fresh directories, so neither skips anything. Both
are single-threaded per process (BLAS pinned to one thread here too), so the ratio is processes,
not BLAS threads. The cluster's wall time includes starting it. The tables must agree run by run.
"""
from __future__ import annotations

import os

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")   # before numpy is imported: one core for the serial sweep

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def _rows(path):
    with open(path, newline="") as f:
        return {(r["key"], r["estimator"]): r for r in csv.DictReader(f)}


def _spin(n: int = 3_000_000) -> float:
    """A fixed CPU-bound job (pure Python): its wall time says how much of a core we get."""
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i % 7
    return time.perf_counter() - t0


def machine_capacity() -> float:
    """Cores this machine gives two processes right now: 2 * t(one alone) / t(two at once).
    2.0 on an idle 2-core machine; less when other work shares it (the ceiling of the speed-up)."""
    import multiprocessing as mp

    t1 = min(_spin() for _ in range(2))
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_spin, [10_000, 10_000])                  # start-up outside the timing
        t0 = time.perf_counter()
        pool.map(_spin, [3_000_000, 3_000_000], chunksize=1)
        t2 = time.perf_counter() - t0
    return 2 * t1 / t2


def _close(x: str, y: str) -> bool:
    if x == y:
        return True
    try:
        return abs(float(x) - float(y)) <= 1e-9 * max(1.0, abs(float(x)))
    except ValueError:
        return False


def main(argv=None) -> int:
    from graph.sweep.execute import run_sweep
    from graph.sweep.spec import FlightSpec, Scenario, SweepSpec

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=40)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per simulated flight")
    ap.add_argument("--scenario", default="figure8")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", help="keep the two sweeps' outputs here (default: a temporary folder)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")

    scen = Scenario(args.scenario, duration=args.duration)
    spec = SweepSpec([FlightSpec.simulated(scen, s) for s in range(args.flights)], name="bench")
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="tagsmooth-bench-sweep-"))
    for sub in ("serial", "cluster"):
        d = root / sub
        if (d / "runs").is_dir() and any((d / "runs").glob("*.json")):
            print(f"{d} holds finished runs: give an empty --out", file=sys.stderr)
            return 2
    load0 = os.getloadavg()
    cap0 = machine_capacity()
    t0 = time.perf_counter()
    serial = run_sweep(spec, root / "serial", serial=True)
    t_serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    par = run_sweep(spec, root / "cluster", n_workers=args.workers)
    t_par = time.perf_counter() - t0
    load1 = os.getloadavg()
    cap1 = machine_capacity()
    a, b = _rows(root / "serial" / "results.csv"), _rows(root / "cluster" / "results.csv")
    same = a.keys() == b.keys() and all(_close(a[k][c], b[k][c]) for k in a for c in
                                        ("position_rmse_m", "rotation_rmse_deg", "nees_pose_mean", "frames"))
    def per_run(sub):
        recs = [json.loads(f.read_text()) for f in (root / sub / "runs").glob("*.json")]
        return (round(sum(r["runtime_s"] for r in recs) / len(recs), 3),
                round(sum(r["cpu_s"] for r in recs) / len(recs), 3)) if recs else (None, None)
    report = {
        "flights": args.flights, "duration_s": args.duration, "scenario": args.scenario,
        "estimators": list(spec.estimators), "cpus": os.cpu_count(), "workers": args.workers,
        "serial_wall_s": round(t_serial, 2), "serial_runs_s": round(serial.wall_s, 2),
        "cluster_wall_s": round(t_par, 2), "cluster_runs_s": round(par.wall_s, 2),
        "cluster_startup_s": round(par.startup_s, 2),
        "speedup_wall": round(t_serial / t_par, 2), "speedup_runs": round(serial.wall_s / par.wall_s, 2),
        # Per run, mean wall and CPU seconds: wall well above CPU in the cluster means its
        # workers waited for a core (another process on the machine), not Dask overhead.
        "run_wall_cpu_s_serial": per_run("serial"), "run_wall_cpu_s_cluster": per_run("cluster"),
        "computed": [serial.computed, par.computed], "failed": [len(serial.failed), len(par.failed)],
        "tables_agree": bool(same), "loadavg_before_after": [round(load0[0], 2), round(load1[0], 2)],
        "machine_capacity_cores_before_after": [round(cap0, 2), round(cap1, 2)],
        "out": str(root),
    }
    print(json.dumps(report, indent=2))
    print(f"{args.flights} flights x {args.duration:g} s: serial {t_serial:.1f} s, LocalCluster({args.workers}) "
          f"{t_par:.1f} s (of which start-up {par.startup_s:.1f} s): speed-up {t_serial / t_par:.2f}x "
          f"({serial.wall_s / par.wall_s:.2f}x without start-up); the machine gave two processes "
          f"{cap0:.2f} / {cap1:.2f} cores before / after (2.00 = idle)")
    return 0 if same and not serial.failed and not par.failed else 1


if __name__ == "__main__":
    sys.exit(main())
