"""The command line: parse, call the library, print. Exit codes: 0 success, 1 bad input (one line,
no traceback), 2 usage error, 3 internal error (one line; TAGSMOOTH_DEBUG=1 shows the traceback),
130 interrupted (SIGINT), 143 terminated (SIGTERM)."""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
from importlib import metadata
from pathlib import Path

from frontends.core.errors import FlightError
from graph.app.progress import Progress

log = logging.getLogger("tagsmooth")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _version() -> str:
    try:
        return metadata.version("tagsmooth")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="tagsmooth", description="State estimation over an AprilTag mat: GTSAM smoother vs classic EKF.")
    p.add_argument("--version", action="version", version=f"tagsmooth {_version()}")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or log lines")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("run", help="estimate a flight with every estimator and compare against truth",
                       description="Run vision, EKF, online and offline smoother on one flight; write "
                                   "trajectories/*.csv, metrics.json, figures and report.html.")
    r.add_argument("flight", nargs="?", help="course studentdata .mat, vision-estimate .mat (with --truth), "
                                             "or tagsmooth .npz; default: the embedded demo flight")
    r.add_argument("--truth", help="Vicon file for a vision-estimate flight")
    r.add_argument("--config", help="TOML configuration (see README: configuration)")
    r.add_argument("--calib", help="course parameters.txt to use instead of the default calibration")
    r.add_argument("--out", default="tagsmooth-out", help="output directory (default: %(default)s)")
    r.add_argument("--mode", choices=("online", "offline", "both"), default="both")
    r.add_argument("--estimators", nargs="+", metavar="NAME",
                   help="subset of: vision ekf ekf_twist smoother_online smoother_fixed_lag smoother_lagged smoother")
    r.add_argument("--lag", type=float, metavar="SECONDS",
                   help="fixed-lag window, the delay of smoother_lagged (config [smoother] lag_s; default 2)")
    r.add_argument("--lag-sweep", metavar="LAGS",
                   help="comma-separated lags in seconds, e.g. 0,0.1,0.25,0.5,1,2,5: the fixed-lag smoother once per "
                        "lag on the same frames, accuracy against delay in metrics.json, a figure and the report")
    r.add_argument("--t0", type=float, default=None, help="start time (s, log clock)")
    r.add_argument("--t1", type=float, default=None, help="end time (s, log clock)")

    s = sub.add_parser("simulate", help="write a synthetic flight in the course studentdata format",
                       description="Simulate a flight over the mat and write it as a course studentdata .mat "
                                   "(with Vicon truth inside), or as a tagsmooth .npz.")
    s.add_argument("out", help="output file (.mat: course format; .npz: tagsmooth format)")
    s.add_argument("--trajectory", default="figure8",
                   help="hover, figure8, lawnmower, fast_yaw, or a file of t x y z roll pitch yaw (default: %(default)s)")
    s.add_argument("--duration", type=float, default=None, help="seconds (default: the preset's)")
    s.add_argument("--height", type=float, default=None, help="flight height over the mat, m")
    s.add_argument("--rate", type=float, default=50.0, help="packet rate, Hz")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--pixel-noise", type=float, default=0.5, help="corner noise, px")
    s.add_argument("--no-images", action="store_true", help="corners and IMU only")
    s.add_argument("--no-jitter", action="store_true", help="regular packet times")
    s.add_argument("--wrong-id-rate", type=float, default=0.0, help="fraction of tags given a wrong id")
    s.add_argument("--drop-rate", type=float, default=0.0, help="fraction of packets dropped")
    s.add_argument("--off-mat", type=float, nargs=2, metavar=("T0", "T1"), help="no tags in view in this interval")
    s.add_argument("--acc-in-g", action="store_true", help="write accelerometer in g (older logs)")
    s.add_argument("--drpy", action="store_true", help="name the gyro field drpy (older logs)")
    s.add_argument("--rgb", action="store_true", help="write 3-channel images")

    b = sub.add_parser("bench", help="time the online pipeline and the smoothers (see README: speed)",
                       description="Per-stage time per frame, real-time factor, peak memory and the ratios of issue 6.")
    b.add_argument("flight", nargs="?", help="flight file (default: the demo flight)")
    b.add_argument("--truth")
    b.add_argument("--out", default=None, help="write the figures as JSON here")
    b.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    b.add_argument("--lagged-only", action="store_true",
                   help="only the lagged output against the fixed-lag smoother (20-minute flight; --quick: 12 s)")
    b.add_argument("--repeat", type=int, default=None,
                   help="runs of the online pipeline and the floor; the least is kept (default 3, --quick 1)")

    from graph.app.sweep_cli import add_sweep_parser
    add_sweep_parser(sub)
    return p


def _load_flight(args, config):
    from frontends.core.calib import Calibration
    calib = Calibration.from_parameters_txt(args.calib) if getattr(args, "calib", None) else config.calibration_obj()
    if args.flight is None:
        if args.truth:
            raise FlightError("--truth needs a FLIGHT")
        from frontends.sim.demo import demo_flight
        flight = demo_flight()
    else:
        from frontends.logs import read_flight
        flight = read_flight(args.flight, truth=args.truth, calib=calib, config=config)
    return flight


def cmd_run(args) -> int:
    from frontends.config import Config
    from graph.outputs.rundir import RunDir
    from graph.runner import select

    config = Config.load(args.config) if args.config else Config()
    try:
        select(args.estimators, args.mode)
        if args.lag is not None:
            if not (math.isfinite(args.lag) and args.lag >= 0):
                raise ValueError(f"--lag {args.lag!r}: must be >= 0 and finite (seconds)")
            config.smoother.lag_s = float(args.lag)
        if args.lag_sweep is not None:
            from graph.lagsweep import parse_lags
            args.lag_sweep = parse_lags(args.lag_sweep)
    except ValueError as e:
        print(f"tagsmooth run: error: {e}", file=sys.stderr)
        return 2
    log.info("configuration: %s", json.dumps(config.resolved(), default=str))
    # the output folder is checked and locked before any work: a folder that cannot take the
    # run fails now, not after the estimators
    with RunDir(args.out, inputs=[args.flight, args.truth]) as out:
        return _run_into(args, config, out)


def _run_into(args, config, out) -> int:
    from graph.outputs.report import write_run
    from graph.runner import run

    flight = _load_flight(args, config)
    if args.t0 is not None or args.t1 is not None:
        flight = flight.slice_time(args.t0 if args.t0 is not None else -float("inf"),
                                   args.t1 if args.t1 is not None else float("inf"))
    name = args.flight or "demo"
    s = flight.summary()
    if len(flight) < 2:
        why = "; ".join(f"{k}: {v}" for d in (s["skipped_reasons"], s["tags_dropped"]) for k, v in sorted(d.items()))
        raise FlightError(f"{name}: fewer than 2 usable packets ({len(flight)} left{'; skipped ' + why if why else ''})")
    if s["frames_with_tags"] == 0 and not s["measurement_level"] and not s["has_images"]:
        why = "; ".join(f"{k}: {v}" for k, v in sorted(s["tags_dropped"].items()))
        raise FlightError(f"{name}: data: no packet has a usable tag{' (dropped ' + why + ')' if why else ''}: "
                          "no pose to estimate")
    log.info("%s", flight.summary_text())
    if args.lag_sweep and flight.truth is None:
        raise FlightError(f"{name}: --lag-sweep needs a flight with truth (nothing to measure the delays against)")
    progress = Progress(enabled=not args.quiet)
    result = run(flight, config, estimators=args.estimators, mode=args.mode, progress=progress)
    if not any(f.tag_pose is not None for f in result.frames):
        from graph.outputs.report import measurement_skips
        why = "; ".join(f"{k}: {v}" for k, v in measurement_skips(result.frames).items() if k.startswith("tagpose"))
        raise FlightError(f"{name}: no frame gave a tag pose ({why or 'no tags'}): nothing written")
    sweep = None
    if args.lag_sweep:
        from graph.lagsweep import lag_sweep
        sweep = lag_sweep(result.frames, flight, config, args.lag_sweep, known=result.estimates, progress=progress)
    m = write_run(result, out, config, lag_sweep=sweep)
    if not args.quiet:
        from graph.outputs.plots import metrics_table
        print(metrics_table(m))
        if sweep is not None:
            print("accuracy against delay (the fixed-lag smoother's lagged estimate, once per lag):")
            print(sweep.text())
        t = m["timing"]
        print(f"real-time factor (online) {t['real_time_factor_online']:.1f}; outputs in {Path(args.out).resolve()}")
    return 0


def cmd_simulate(args) -> int:
    from frontends.logs.npz import save_flight
    from frontends.sim.simulate import SimOptions, simulate
    from frontends.sim.studentdata import write_studentdata
    from frontends.sim.trajectory_spec import parse_trajectory

    traj = parse_trajectory(args.trajectory, duration=args.duration, height=args.height)
    opts = SimOptions(rate_hz=args.rate, seed=args.seed, pixel_noise_px=args.pixel_noise, images=not args.no_images,
                      jitter=not args.no_jitter, wrong_id_rate=args.wrong_id_rate, drop_rate=args.drop_rate,
                      off_mat=tuple(args.off_mat) if args.off_mat else None, acc_in_g=args.acc_in_g,
                      gyro_field="drpy" if args.drpy else "omg", rgb=args.rgb)
    flight = simulate(traj, None, opts)
    out = Path(args.out)
    if out.suffix == ".npz":
        save_flight(flight, out)
    else:
        write_studentdata(flight, out)
    if not args.quiet:
        print(flight.summary_text())
        print(f"wrote {out}")
    return 0


def cmd_bench(args) -> int:
    from graph.app.bench import main as bench_main
    return bench_main(args)


def cmd_sweep(args) -> int:
    from graph.app.sweep_cli import cmd_sweep as sweep_main
    return sweep_main(args)


def _terminate(signum, frame):
    from graph.outputs.rundir import Terminated
    raise Terminated()


def main(argv=None) -> int:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)     # the same clean-up as Ctrl-C, exit code 143
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s", stream=sys.stderr)
    try:
        return {"run": cmd_run, "simulate": cmd_simulate, "bench": cmd_bench, "sweep": cmd_sweep}[args.command](args)
    except FlightError as e:
        print(f"tagsmooth: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        from graph.outputs.rundir import InterruptedAfterCommit, Terminated
        term = isinstance(e, Terminated) or getattr(e, "signum", None) == signal.SIGTERM
        what = "terminated" if term else "interrupted"
        if isinstance(e, InterruptedAfterCommit):
            print(f"tagsmooth: {what}: the outputs in {e.root} are complete (this run's)", file=sys.stderr)
        else:
            print(f"tagsmooth: {what}: nothing was written (earlier outputs, if any, are untouched)", file=sys.stderr)
        return 143 if term else 130
    except OSError as e:
        # disk full, permission denied, a path that is a directory: the user's to fix, in one line
        print(f"tagsmooth: error: {e.filename or ''}: {e.strerror or e}".replace(": : ", ": "), file=sys.stderr)
        return 1
    except Exception as e:  # a bug of ours: one line by default, the traceback on request
        if os.environ.get("TAGSMOOTH_DEBUG"):
            raise
        print(f"tagsmooth: internal error: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
              "(set TAGSMOOTH_DEBUG=1 for the traceback, and please report it)", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
