"""The command line: parse, call the library, print. Exit codes: 0 success, 1 bad input (one line,
no traceback), 2 usage error, 3 internal error (one line; TAGSMOOTH_DEBUG=1 shows the traceback),
130 interrupted (SIGINT), 143 terminated (SIGTERM)."""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import signal
import sys
import threading
from pathlib import Path

from frontends.core.errors import FlightError, InputError, UsageError
from frontends.core.progress import stage
from frontends.core.version import tagsmooth_version
from graph.app.progress import Progress, ProgressAwareHandler

log = logging.getLogger("tagsmooth")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


LOG_LEVELS = ("debug", "info", "warning", "error")


def _output_options(sub: bool) -> argparse.ArgumentParser:
    """-q / -v / --log-level, before or after the subcommand: on the subcommands their default is
    SUPPRESS, so that one not given after the subcommand leaves what was given before it."""
    p = argparse.ArgumentParser(add_help=False)
    kw = {"default": argparse.SUPPRESS} if sub else {}
    p.add_argument("-q", "--quiet", action="store_true", help="no progress, no log lines, no table: errors only",
                   **({"default": False} | kw))
    p.add_argument("-v", "--verbose", action="store_true", help="debug log lines too (--log-level debug)",
                   **({"default": False} | kw))
    p.add_argument("--log-level", choices=LOG_LEVELS, type=str.lower, help="log lines from this level on "
                   "(default: info; warning with -q)", **({"default": None} | kw))
    return p


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="tagsmooth", description="State estimation over an AprilTag mat: GTSAM smoother vs classic EKF.",
                parents=[_output_options(sub=False)])
    p.add_argument("--version", action="version", version=f"tagsmooth {tagsmooth_version()}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    common = [_output_options(sub=True)]

    r = sub.add_parser("run", help="estimate a flight with every estimator and compare against truth", parents=common,
                       description="Run vision, EKF, online and offline smoother on one flight; write "
                                   "trajectories/*.csv, metrics.json, figures and report.html.")
    r.add_argument("flight", nargs="?", help="course studentdata .mat, vision-estimate .mat (with --truth), "
                                             "tagsmooth .npz, EuRoC/ASL folder (holding mav0/), ROS 2 bag folder "
                                             "or ROS 1 .bag; default: the embedded demo flight")
    r.add_argument("--truth", help="Vicon file for a vision-estimate flight (replaces a log's own truth)")
    r.add_argument("--config", help="TOML configuration (see README: configuration)")
    r.add_argument("--calib", help="calibration file: course parameters.txt, Kalibr camchain-imucam YAML or "
                                   "EuRoC cam0/sensor.yaml (over the log's own and [calibration])")
    r.add_argument("--board", help="tag board file: Kalibr aprilgrid YAML, TagSLAM YAML or a tag list "
                                   "(default: the course mat)")
    r.add_argument("--topics", help="ROS bag topics by role, e.g. image=/cam0/image_raw,imu=/imu0"
                                    "[,camera_info=...,truth=...] (needed when a role has several)")
    r.add_argument("--bag", metavar="OUT", help="also write the estimates and the truth as nav_msgs/Odometry "
                                                "with covariance: a ROS 2 bag folder (mcap), or ROS 1 if OUT ends in .bag")
    r.add_argument("--out", default="tagsmooth-out", help="output directory (default: %(default)s)")
    r.add_argument("--mode", choices=("online", "offline", "both"), default="both",
                   help="online: the causal estimates only (vision, ekf, smoother_online: each frame's estimate from "
                        "the frames up to it); offline: the smoothed one (smoother, the whole flight at once); "
                        "both (default)")
    r.add_argument("--detect", action="store_true",
                   help="detect the tags in the images (cv2.aruco), even when the log also has their corners")
    r.add_argument("--estimators", nargs="+", metavar="NAME",
                   help="subset of: vision ekf ekf_twist smoother_online smoother_fixed_lag smoother_lagged smoother")
    r.add_argument("--lag", type=float, metavar="SECONDS",
                   help="fixed-lag window, the delay of smoother_lagged (config [smoother] lag_s; default 2)")
    r.add_argument("--lag-sweep", metavar="LAGS",
                   help="comma-separated lags in seconds, e.g. 0,0.1,0.25,0.5,1,2,5: the fixed-lag smoother once per "
                        "lag on the same frames, accuracy against delay in metrics.json, a figure and the report")
    r.add_argument("--t0", type=float, default=None, help="start time (s, log clock)")
    r.add_argument("--t1", type=float, default=None, help="end time (s, log clock)")

    s = sub.add_parser("simulate", help="write a synthetic flight (course .mat, .npz, EuRoC folder, ROS bags)",
                       parents=common,
                       description="Simulate a flight over the mat (or --board) and write it, with its truth, as a "
                                   "course studentdata .mat, a tagsmooth .npz, an EuRoC/ASL folder, a ROS 1 .bag or "
                                   "a ROS 2 bag folder (--format ros2).")
    s.add_argument("out", help="output: .mat (course format), .npz (tagsmooth), .bag (ROS 1), or a new folder "
                               "(EuRoC/ASL; a ROS 2 bag with --format ros2)")
    s.add_argument("--format", default="auto", choices=("auto", "mat", "npz", "euroc", "ros1", "ros2"),
                   help="the writer (default: from OUT)")
    s.add_argument("--imu-rate", type=float, default=None,
                   help="IMU rate, Hz, on its own clock (default: 200 for EuRoC and bags, one sample per packet for "
                        ".mat and .npz)")
    s.add_argument("--board", help="fly over this tag board file instead of the course mat")
    s.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"), help="ROS 2 bag storage")
    s.add_argument("--truth-type", default="Odometry", choices=("Odometry", "PoseStamped", "TransformStamped"),
                   help="message type of the truth in bags (default: %(default)s, which carries the velocity)")
    s.add_argument("--trajectory", default="figure8",
                   help="hover, figure8, lawnmower, fast_yaw, or a file of t x y z roll pitch yaw (default: %(default)s)")
    s.add_argument("--duration", type=float, default=None, help="seconds (default: the preset's)")
    s.add_argument("--height", type=float, default=None, help="flight height over the mat, m")
    s.add_argument("--rate", type=float, default=50.0, help="packet rate, Hz")
    s.add_argument("--seed", type=int, default=0,
                   help="seed of every random draw (noise, jitter, biases, wrong ids, drops): the same seed, the same "
                        "flight (default: %(default)s)")
    s.add_argument("--pixel-noise", type=float, default=0.5, help="corner noise, px")
    s.add_argument("--no-images", action="store_true", help="corners and IMU only")
    s.add_argument("--no-jitter", action="store_true", help="regular packet times")
    s.add_argument("--wrong-id-rate", type=float, default=0.0, help="fraction of tags given a wrong id")
    s.add_argument("--drop-rate", type=float, default=0.0, help="fraction of packets dropped")
    s.add_argument("--off-mat", type=float, nargs=2, metavar=("T0", "T1"), help="no tags in view in this interval")
    s.add_argument("--acc-in-g", action="store_true", help="write accelerometer in g (older logs)")
    s.add_argument("--drpy", action="store_true", help="name the gyro field drpy (older logs)")
    s.add_argument("--rgb", action="store_true", help="write 3-channel images")

    b = sub.add_parser("bench", help="time the online pipeline and the smoothers (see README: speed)", parents=common,
                       description="Per-stage time per frame, real-time factor, peak memory, the pipeline against "
                                   "OpenCV's floor, incremental against batch, and the smoothers on long flights; "
                                   "a summary table on stdout, the whole result as JSON in --out.")
    b.add_argument("flight", nargs="?", help="flight file (default: a simulated 60 s figure-eight with images)")
    b.add_argument("--truth", help="Vicon file for a vision-estimate flight (as run --truth)")
    b.add_argument("--kernels", choices=("auto", "numpy", "numba"), default="auto",
                   help="the frontends' kernels to time: auto (default) is numba when it is installed "
                        "(pip install -e '.[fast]'), else numpy")
    b.add_argument("--out", default=None, help="a folder: the whole result goes to OUT/bench.json")
    b.add_argument("--quick", action="store_true", help="small sizes (a smoke test)")
    b.add_argument("--lagged-only", action="store_true",
                   help="only the lagged output against the fixed-lag smoother (20-minute flight; --quick: 12 s)")
    b.add_argument("--repeat", type=int, default=None,
                   help="runs of the online pipeline and the floor; the least is kept (default 3, --quick 1)")

    from graph.app.sweep_cli import add_sweep_parser
    add_sweep_parser(sub, parents=common)
    return p


def _load_flight(args, config):
    """The flight, its calibration resolved once from its sources in order (the defaults, the
    log's own, ``[calibration]`` of --config, --calib FILE) and logged."""
    from frontends.core.calib import calibration_file, resolve
    from frontends.logs import calibration_patches
    extra = [(f"--calib {args.calib}", calibration_file(args.calib))] if getattr(args, "calib", None) else []
    if getattr(args, "board", None):
        extra.append((f"--board {args.board}", {"board": {"file": args.board}}))
    patches = calibration_patches(config, extra, source=f"{args.config} [calibration]" if args.config else None)
    if args.flight is None:
        if args.truth:
            raise UsageError("--truth needs a FLIGHT")
        if getattr(args, "topics", None):
            raise UsageError("--topics needs a FLIGHT (a ROS bag)")
        from frontends.sim.demo import demo_flight
        flight = demo_flight()
        flight.calib = resolve(flight.calib, patches)
    else:
        from frontends.logs import read_flight
        flight = read_flight(args.flight, truth=args.truth, config=config, calib_patches=patches,
                             options={"topics": getattr(args, "topics", None)})
    log.info("%s", flight.calib.describe())
    return flight


def cmd_run(args) -> int:
    from graph.config import Config
    from graph.estimators.registry import select
    from graph.outputs.rundir import RunDir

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
    diff = config.changed()
    log.info("configuration: %s", f"defaults but {json.dumps(diff, default=str)}" if diff else "the defaults "
             "(all of it goes to config.json)")
    if args.bag:     # checked before any work, as the output folder is
        from graph.outputs.odometry import check_bag_target
        check_bag_target(args.bag, args.out)
    # the output folder is checked and locked before any work: a folder that cannot take the
    # run fails now, not after the estimators
    with RunDir(args.out, inputs=[args.flight, args.truth]) as out, _figure_workers() as workers:
        return _run_into(args, config, out, workers)


def _figure_workers():
    """Worker processes for the report's figures, started now so that they import matplotlib
    while the log is read and the estimators run (``graph.outputs.figworkers``). Their number:
    TAGSMOOTH_FIGURE_WORKERS (0: the figures are drawn in this process), else 2 on a machine with
    two cores or more, else none."""
    import contextlib
    import os
    raw = os.environ.get("TAGSMOOTH_FIGURE_WORKERS", "")
    try:
        n = int(raw) if raw.strip() else (2 if (os.cpu_count() or 1) >= 2 else 0)
    except ValueError:
        raise UsageError(f"TAGSMOOTH_FIGURE_WORKERS={raw!r}: must be a whole number (0: no workers)") from None
    if n <= 0:
        return contextlib.nullcontext(None)
    from graph.outputs.figworkers import FigureWorkers
    return FigureWorkers(min(n, 8))


def _run_into(args, config, out, workers=None) -> int:
    from graph.evaluation.errors import truth_misfit
    from graph.outputs.report import write_run
    from graph.runner import run

    progress = args.progress
    with stage(progress, "read" if args.flight else "demo"):
        flight = _load_flight(args, config)
    name = args.flight or "demo"
    span = f"the flight spans {flight.t[0]:.3f}-{flight.t[-1]:.3f} s" if len(flight) else "the flight has no packet"
    if args.t0 is not None or args.t1 is not None:
        if args.t0 is not None and args.t1 is not None and args.t1 < args.t0:
            raise UsageError(f"--t0 {args.t0:g} is after --t1 {args.t1:g}")
        flight = flight.slice_time(args.t0 if args.t0 is not None else -float("inf"),
                                   args.t1 if args.t1 is not None else float("inf"))
        if len(flight) < 2:
            raise UsageError(f"--t0/--t1 leave {len(flight)} packet(s) of {name}: {span}")
    s = flight.summary()
    if len(flight) < 2:
        why = "; ".join(f"{k}: {v}" for d in (s["skipped_reasons"], s["tags_dropped"]) for k, v in sorted(d.items()))
        raise FlightError(f"{name}: fewer than 2 usable packets ({len(flight)} left{'; skipped ' + why if why else ''})")
    if flight.truth is None:
        hint = " (a course vision-estimate file carries none: give its Vicon file with --truth)" \
            if s["measurement_level"] else " (give a Vicon file with --truth)"
        log.warning("%s: no ground truth: the estimates are written, errors cannot be computed%s", name, hint)
    if s["frames_with_tags"] == 0 and not s["measurement_level"] and not s["has_images"]:
        why = "; ".join(f"{k}: {v}" for k, v in sorted(s["tags_dropped"].items()))
        raise FlightError(f"{name}: data: no packet has a usable tag{' (dropped ' + why + ')' if why else ''}: "
                          "no pose to estimate")
    if args.detect and not flight.has_images:
        raise UsageError(f"--detect: {name} has no images to detect the tags in")
    log.info("%s", flight.summary_text())
    if args.lag_sweep and flight.truth is None:
        raise FlightError(f"{name}: --lag-sweep needs a flight with truth (nothing to measure the delays against)")
    def on_online(partial):     # the online figures, drawn by the workers while the offline smoother runs
        from graph.outputs.report import submit_online_figures
        submit_online_figures(partial, workers)
    result = run(flight, config, estimators=args.estimators, mode=args.mode, progress=progress,
                 use_detection=True if args.detect else "auto", on_online=on_online if workers is not None else None)
    if not any(f.tag_pose is not None for f in result.frames):
        from graph.outputs.report import measurement_skips
        why = "; ".join(f"{k}: {v}" for k, v in measurement_skips(result.frames).items() if k.startswith("tagpose"))
        raise FlightError(f"{name}: no frame gave a tag pose ({why or 'no tags'}): nothing written")
    misfit = truth_misfit(result)
    if misfit:
        log.warning("%s: the truth does not fit this flight: %s", args.truth or name, misfit)
    sweep = None
    if args.lag_sweep:
        from graph.lagsweep import lag_sweep
        sweep = lag_sweep(result.frames, flight, config, args.lag_sweep, known=result.estimates, progress=progress,
                          plan=result.calibration.get("online_plan"))
    m = write_run(result, out, config, progress, lag_sweep=sweep, workers=workers)
    progress.close()
    if args.bag:
        from graph.outputs.odometry import write_run_bag
        counts = write_run_bag(args.bag, result, config)
        log.info("wrote %s: %s", args.bag, ", ".join(f"{t} ({n})" for t, n in counts.items()))
    if not args.quiet:
        from graph.outputs.tables import metrics_table
        from graph.outputs.truth_report import truth_text
        print(metrics_table(m))
        if truth_text(m):
            print(truth_text(m))
        if sweep is not None:
            print("accuracy against delay (the fixed-lag smoother's lagged estimate, once per lag):")
            print(sweep.text())
        t = m["timing"]
        print(f"real-time factor (online) {t['real_time_factor_online']:.1f}; outputs in {Path(args.out).resolve()}")
    return 0


def cmd_simulate(args) -> int:
    from frontends.core.calib import Calibration
    from frontends.sim.simulate import SimOptions, simulate
    from frontends.sim.trajectory_spec import parse_trajectory
    from frontends.sim.writers import format_for, write_flight

    fmt = format_for(args.out, args.format)
    calib = Calibration.default()
    if args.board:
        calib = calib.patched({"board": {"file": args.board}}, f"--board {args.board}")
    board = calib.tagmap if args.board else None
    traj = parse_trajectory(args.trajectory, duration=args.duration, height=args.height, board=board)
    imu_rate = args.imu_rate if args.imu_rate is not None else (200.0 if fmt in ("euroc", "ros1", "ros2") else 0.0)
    opts = SimOptions(rate_hz=args.rate, seed=args.seed, pixel_noise_px=args.pixel_noise, images=not args.no_images,
                      jitter=not args.no_jitter, wrong_id_rate=args.wrong_id_rate, drop_rate=args.drop_rate,
                      off_mat=tuple(args.off_mat) if args.off_mat else None, acc_in_g=args.acc_in_g,
                      gyro_field="drpy" if args.drpy else "omg", rgb=args.rgb, imu_rate_hz=imu_rate)
    flight = simulate(traj, calib, opts)
    out = Path(args.out)
    write_flight(flight, out, fmt, storage=args.storage, truth_type=args.truth_type, imu_noise=opts.imu_noise)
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
    if sys.stderr is None:            # started with stderr closed (2>&-): messages go nowhere, not to stdout
        sys.stderr = open(os.devnull, "w")
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:
        signal.signal(signal.SIGTERM, _terminate)     # the same clean-up as Ctrl-C, exit code 143
    try:
        return _main(argv)
    finally:
        if main_thread and argv is None:   # the process is ending: a late Ctrl-C must not print a traceback
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            # CPython marks the process as interrupted when a KeyboardInterrupt ends any string
            # exec (dataclasses and namedtuples build their methods so, at import), even a caught
            # one, and ``python -m`` then dies of SIGINT instead of returning our exit code; a
            # string exec that ends normally clears the mark (no Ctrl-C can come now)
            exec("pass")


def _main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:          # --help, --version, a usage error: argparse has printed it
        return e.code if isinstance(e.code, int) else 2
    if args.quiet and (args.verbose or args.log_level in ("debug", "info")):
        print(f"tagsmooth {args.command}: error: -q and {'-v' if args.verbose else '--log-level ' + args.log_level} "
              "contradict each other", file=sys.stderr)
        return 2
    level = getattr(logging, (args.log_level or ("debug" if args.verbose else "warning" if args.quiet else "info")).upper())
    args.progress = Progress(enabled=not args.quiet)
    handler = ProgressAwareHandler(args.progress, sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    # debug lines of this project only (matplotlib's, numba's and Dask's would drown them)
    logging.basicConfig(level=max(level, logging.INFO), handlers=[handler], force=True)
    for name in ("tagsmooth", "frontends", "graph"):
        logging.getLogger(name).setLevel(level if level < logging.INFO else logging.NOTSET)
    from frontends.core import backend
    if backend.environment_note:
        log.warning("%s", backend.environment_note)
    try:
        return {"run": cmd_run, "simulate": cmd_simulate, "bench": cmd_bench, "sweep": cmd_sweep}[args.command](args)
    except InputError as e:
        print(f"tagsmooth: error: {e}", file=sys.stderr)
        return 1
    except UsageError as e:
        print(f"tagsmooth {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        from graph.outputs.rundir import InterruptedAfterCommit, Terminated
        term = isinstance(e, Terminated) or getattr(e, "signum", None) == signal.SIGTERM
        what = "terminated" if term else "interrupted"
        if isinstance(e, InterruptedAfterCommit):
            print(f"tagsmooth: {what}: the outputs in {e.root} are complete (this run's)", file=sys.stderr)
        else:
            print(f"tagsmooth: {what}: nothing was written (earlier outputs, if any, are untouched)", file=sys.stderr)
        return 143 if term else 130
    except BrokenPipeError:
        # stdout closed early (``run ... | head``): the outputs are complete; say nothing more
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as e:
        # disk full, permission denied, a path that is a directory: the user's to fix, in one line
        where = f"{e.filename}: " if e.filename else ""
        print(f"tagsmooth: error: {InputError(where + (e.strerror or str(e)))}", file=sys.stderr)
        return 1
    except Exception as e:  # a bug of ours: one line by default, the traceback on request
        if os.environ.get("TAGSMOOTH_DEBUG"):
            raise
        print(f"tagsmooth: internal error: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
              "(set TAGSMOOTH_DEBUG=1 for the traceback, and please report it)", file=sys.stderr)
        return 3


def entry() -> None:
    """The ``tagsmooth`` command and ``python -m graph.app.cli``: ``main``, then the process ends
    at once. The exit handlers run and the streams are flushed, as at a normal exit, but the
    interpreter does not then take its modules and objects apart one by one: ~0.2 s after a run
    (gtsam's graphs, the frames, numpy arrays), measured in the README's "The whole run"."""
    import atexit
    code = main()
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(code)                   # a thread still working (a library's): the normal exit waits for it
    atexit._run_exitfuncs()
    for f in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            f.flush()
    os._exit(code if isinstance(code, int) else 1)


if __name__ == "__main__":
    entry()
