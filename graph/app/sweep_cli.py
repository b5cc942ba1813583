"""``tagsmooth sweep``: its arguments and the command.

The parser is built for every command (``tagsmooth run`` too): the sweep's machinery (Dask,
its execution, the report) is imported by the command itself, not here.
"""
from __future__ import annotations

import argparse
import importlib.util
import logging
import sys
from pathlib import Path

from frontends.core.errors import UsageError
from graph.sweep.spec import LEVELS

log = logging.getLogger("tagsmooth")


def parse_value(text: str):
    """A setting value from the command line: int, float, true/false, or a string."""
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    return t


MAX_SEEDS = 100_000        # flights of one sweep: more would not finish on a cluster either
MAX_RUNS = 1_000_000       # flights x settings


def parse_seeds(text: str) -> list[int]:
    """'0-39' -> 0..39; '1,3,10-12' -> [1, 3, 10, 11, 12] (seeds >= 0, at most MAX_SEEDS)."""
    out = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else part[1:].split("-", 1)
                a, b = int(a), int(b)
                if b < a or a < 0:
                    raise ValueError
                if b - a + 1 + len(out) > MAX_SEEDS:
                    raise UsageError(f"--seeds: {part!r} is {b - a + 1:,} seeds (at most {MAX_SEEDS:,} in a sweep)")
                out.extend(range(a, b + 1))
            elif part:
                if int(part) < 0:
                    raise ValueError
                out.append(int(part))
        except ValueError:
            raise UsageError(f"--seeds: {part!r} is not a seed (>= 0) or a range like 0-39") from None
    if not out:
        raise UsageError("--seeds: no seeds")
    return list(dict.fromkeys(out))


def _key_value(text: str, flag: str) -> tuple[str, str]:
    if "=" not in text:
        raise UsageError(f"{flag} {text!r}: expected KEY=VALUE")
    k, v = text.split("=", 1)
    return k.strip(), v


def parse_grid(items) -> dict:
    """Every --grid KEY=V1,V2 an axis of the grid (a key given twice is an error, not overwritten)."""
    axes = {}
    for it in items or []:
        k, v = _key_value(it, "--grid")
        if k in axes:
            raise UsageError(f"--grid {k}: given twice (give all its values in one --grid {k}=V1,V2,...)")
        axes[k] = [parse_value(x) for x in v.split(",") if x.strip()]
        if not axes[k]:
            raise UsageError(f"--grid {it!r}: no values")
    return axes


def parse_random(items) -> dict:
    """'imu.gyro_sigma=log:1e-4:1e-2', 'smoother.huber_k=uniform:1:3', 'ekf.variant=filter1,filter2'."""
    space = {}
    for it in items or []:
        k, v = _key_value(it, "--random")
        head = v.split(":", 1)[0]
        if head in ("log", "uniform"):
            parts = v.split(":")
            if len(parts) != 3:
                raise UsageError(f"--random {it!r}: expected {head}:LO:HI")
            try:
                space[k] = (head, float(parts[1]), float(parts[2]))
            except ValueError:
                raise UsageError(f"--random {it!r}: LO and HI must be numbers") from None
        else:
            space[k] = [parse_value(x) for x in v.split(",") if x.strip()]
    return space


def add_sweep_parser(subparsers, parents=()) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sweep", help="many flights x settings on Dask: Monte Carlo consistency, noise tuning", parents=list(parents),
        description="Run flights (files, or simulated by scenario and seed) x settings (a grid or a random "
                    "sample of configuration keys) on a Dask cluster; collect every run's metrics into "
                    "OUT/results.csv and a summary (summary.json, summary.html, figures). Finished runs are "
                    "kept in OUT/runs and skipped when the same command runs again.")
    p.add_argument("flights", nargs="*", metavar="FLIGHT",
                   help="flight files; a vision-estimate file with its Vicon file as VISION.mat,VICON.mat")
    p.add_argument("--scenario", action="append", default=[],
                   help="simulated flights: trajectory preset (hover, figure8, lawnmower, fast_yaw) or replay file; "
                        "comma-separated or repeated")
    p.add_argument("--seeds", default="0-9", help="seeds of the simulated flights, e.g. 0-39 or 1,5,7 (default: %(default)s)")
    p.add_argument("--duration", type=float, default=None, help="simulated flight length, s (default: the preset's)")
    p.add_argument("--height", type=float, default=None, help="simulated flight height, m")
    p.add_argument("--level", choices=LEVELS, default="measurement",
                   help="measurement: tag poses and twists drawn from the truth (fast); images: full simulator and "
                        "frontends (default: %(default)s)")
    p.add_argument("--sim", action="append", default=[], metavar="KEY=VALUE",
                   help="simulator option (SimOptions field, or simulate_frames argument for --level measurement)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a setting axis, e.g. imu.gyro_sigma=1e-3,2e-3; repeated axes make a grid")
    p.add_argument("--random", action="append", default=[], metavar="KEY=DIST",
                   help="a randomly sampled setting: log:LO:HI, uniform:LO:HI or V1,V2,... (with --samples)")
    p.add_argument("--samples", type=int, default=10, help="random settings to draw (default: %(default)s)")
    p.add_argument("--sample-seed", type=int, default=0, help="seed of the random settings")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="base setting under every run")
    p.add_argument("--config", help="TOML configuration under every run")
    p.add_argument("--estimators", nargs="+", metavar="NAME",
                   help="subset of: vision ekf ekf_twist smoother_online smoother_fixed_lag smoother")
    p.add_argument("--mode", choices=("online", "offline", "both"), default="both",
                   help="online: the causal estimates only; offline: the smoothed one; both (default): as run --mode")
    p.add_argument("--out", default="tagsmooth-sweep", help="output directory (default: %(default)s)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask scheduler (default: a LocalCluster)")
    where.add_argument("--serial", action="store_true", help="run everything in this process (speed comparison)")
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default: %(default)s)")
    p.add_argument("--retries", type=int, default=1, help="extra attempts for a run that raised (default: %(default)s)")
    p.set_defaults(func=cmd_sweep)
    return p


def spec_from_args(args):
    """The ``graph.sweep.spec.SweepSpec`` of the command's arguments."""
    from frontends.core.settings import load_toml
    from graph.sweep.spec import FlightSpec, Scenario, SweepSpec, _merge, check_setting, dotted_to_nested, grid, random_settings

    base = load_toml(args.config) if args.config else {}
    for it in args.set:
        k, v = _key_value(it, "--set")
        check_setting(k, parse_value(v), base)
        base = _merge(base, dotted_to_nested({k: parse_value(v)}))
    flights = []
    for f in args.flights:
        path, _, truth = f.partition(",")
        flights.append(FlightSpec.file(path, truth or None))
    options = dict(_key_value(it, "--sim") for it in args.sim)
    options = {k: [parse_value(x) for x in v.split(",")] if "," in v else parse_value(v) for k, v in options.items()}
    scen_names = [s.strip() for item in args.scenario for s in item.split(",") if s.strip()]
    if scen_names:
        seeds = parse_seeds(args.seeds)
        for name in scen_names:
            sc = Scenario(name, args.duration, args.height, args.level, options)
            flights += [FlightSpec.simulated(sc, s) for s in seeds]
    if not flights:
        raise UsageError("sweep: no flights: give FLIGHT files or --scenario NAME")
    if args.random and args.grid:
        raise UsageError("sweep: give --grid or --random, not both")
    if not 1 <= args.samples <= MAX_SEEDS:
        raise UsageError(f"--samples: must be in [1, {MAX_SEEDS:,}], got {args.samples}")
    axes = parse_grid(args.grid)
    size = 1
    for v in axes.values():
        size *= len(v)
    n_settings = args.samples if args.random else size
    if len(flights) * n_settings > MAX_RUNS:
        raise UsageError(f"sweep: {len(flights):,} flights x {n_settings:,} settings is more than {MAX_RUNS:,} runs")
    settings = random_settings(parse_random(args.random), args.samples, args.sample_seed) if args.random else grid(axes)
    if args.workers < 1:
        raise UsageError(f"--workers: must be >= 1, got {args.workers}")
    name = ", ".join(scen_names) or f"{len(flights)} files"
    return SweepSpec(flights, settings, estimators=args.estimators, mode=args.mode, base_config=base, name=name)


def dask_available() -> bool:
    """dask.distributed is installed (the [sweep] extra); not imported by asking."""
    return importlib.util.find_spec("dask") is not None and importlib.util.find_spec("distributed") is not None


def cmd_sweep(args) -> int:
    from graph.outputs.sweep_report import _fmt
    from graph.sweep.execute import run_sweep

    spec = spec_from_args(args)
    if not args.serial and not dask_available():
        if args.scheduler:
            raise UsageError(f"--scheduler {args.scheduler}: needs Dask, which is not installed: "
                             "pip install -e '.[sweep]' (or run with --serial)")
        log.warning("Dask is not installed (pip install -e '.[sweep]' for %d worker processes): the sweep runs "
                    "serially in this process", args.workers)
        args.serial = True
    progress = None
    if not getattr(args, "quiet", False):
        from graph.app.progress import Progress
        progress = Progress()
    try:
        res = run_sweep(spec, args.out, scheduler=args.scheduler, n_workers=args.workers, progress=progress,
                        serial=args.serial, retries=args.retries)
    except KeyboardInterrupt:
        n = len(list((Path(args.out) / "runs").glob("*.json")))
        print(f"tagsmooth sweep: interrupted: {n} finished runs are kept in {Path(args.out) / 'runs'}; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    if not getattr(args, "quiet", False):
        print(f"{res.computed} runs computed, {res.skipped} already finished, {len(res.failed)} failed; "
              f"{res.wall_s:.1f} s on {res.where or 'nothing to run'}")
        print(f"{'scenario':<22}{'setting':<28}{'estimator':<18}{'pos RMSE [mm] mean/med/worst':>30}{'ANEES pose':>12}  verdict")
        for s in res.summary["groups"]:
            r = s["position_rmse_m"]
            c = s["nees_pose"]
            print(f"{s['scenario'][:21]:<22}{s['setting'][:27]:<28}{s['estimator']:<18}"
                  f"{_fmt(r['mean'], 1e3) + ' / ' + _fmt(r['median'], 1e3) + ' / ' + _fmt(r['worst'], 1e3):>30}"
                  f"{_fmt(c.get('anees')):>12}  {c.get('verdict', '-')}")
        print(f"outputs in {Path(args.out).resolve()} (results.csv, summary.json, summary.html)")
    if res.failed:
        print(f"tagsmooth sweep: {len(res.failed)} runs failed (see {Path(args.out) / 'runs' / 'failed'}); "
              "run the same command again to retry them", file=sys.stderr)
        return 1
    return 0
