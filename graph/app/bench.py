"""``tagsmooth bench``: what the online pipeline and the smoothers cost (issue 6).

Measured in one run on one machine, so the ratios are meaningful even on a shared, noisy box
(the load average is recorded before and after; OpenCV is held to one thread: "one core"):

- per-stage time per frame (median / p90 / p99): read (per frame of the flight file, when one is
  given), detection, tag pose, flow (corners, KLT, RANSAC), IMU, smoother update (iSAM2 update +
  reading the new state) and its marginal covariance (``[smoother] online_cov``) separately,
  the EKF step; the real-time factor (flight duration / processing time) of the frontends alone,
  of frontends + EKF, of frontends + iSAM2 (the online pipeline) and of frontends + EKF + iSAM2
  (both estimators, as ``tagsmooth run`` compares them); peak memory (max RSS);
- pipeline / floor: the online pipeline per frame against the bare OpenCV work on the same
  frames -- FAST corners (the tracker's detector and threshold, its corner budget) in frame k-1
  and one forward pyramidal KLT of them into frame k (the tracker's window, levels and
  stopping criteria) on every frame, which no optical-flow implementation can avoid;
- incremental / batch: iSAM2's per-frame cost around frame N (update + estimate + marginal
  covariance) against re-solving the graph of the first N frames in batch (Levenberg-Marquardt,
  no marginals), at N = 1,000 and 5,000, and the largest position difference between iSAM2's
  current solution and the batch solution;
- scaling on measurement-level simulated flights (``frontends.sim.frames``; no images): per-frame
  cost of fixed-lag and of full iSAM2 around the start and the end of 1, 5, 20 minute flights,
  and the offline batch smoother (with marginals) on 1, 5 and 10 minutes, each in a child
  process so that its time and peak memory are its own. Full iSAM2 is skipped at 20 minutes
  (it grows without bound: that is what fixed-lag is for), offline at 20 minutes (the 10-minute
  figure is the target);
- the lagged output (``smoother_lagged``, issue 18) against the fixed-lag smoother without it on
  the 20-minute flight: per-frame cost interleaved in one process, memory in child processes
  (``graph.app.bench_lagged``);
- self-calibration (issue 14): each estimator with the calibration estimated against itself
  without, on a 30 s simulated flight with known errors (the online smoother's windowed mount,
  the EKF's offset, the offline smoother's mount and offset; ``graph.app.bench_selfcal``).

``--repeat N`` (default 3, 1 with ``--quick``) runs the online pipeline and the floor N times
and keeps the least (see ``pipeline_bench``). ``--quick`` shrinks every size (a smoke test: the
numbers then mean little). ``--kernels`` picks the frontends' kernels it times
(``frontends.core.backend``): the compiled ones when numba is installed (the [fast] extra;
compiled once per machine, behind the "kernels" stage), else numpy's; ``both`` times the
pipeline with each, interleaved in the same run. Every part is a progress stage; stdout gets a
summary table (``graph.app.bench_summary``), ``--out DIR`` the whole result as DIR/bench.json.
The scripts tests/bench/bench_frontends.py and tests/bench/bench_estimators.py give more detail per module.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from frontends.core.progress import stage, tick


def _stats(v) -> dict:
    v = 1e3 * np.asarray(v, dtype=float)
    if v.size == 0:
        return {"median_ms": None, "p90_ms": None, "p99_ms": None, "n": 0}
    return {"median_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90)),
            "p99_ms": float(np.percentile(v, 99)), "n": int(v.size)}


def peak_rss_mb() -> float:
    """Peak resident memory of this process (MB): VmHWM of /proc/self/status where there is one
    (it starts afresh at exec; ru_maxrss keeps the high-water mark of the parent a child was
    forked from), else ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _load() -> list:
    return [round(x, 2) for x in os.getloadavg()]


# ----------------------------------------------------------------------------------------------
# Images: the online pipeline and its OpenCV floor

def opencv_floor(flight, flow_cfg) -> list:
    """Per-frame seconds of FAST corners in frame k-1 + one forward pyramidal KLT into frame k,
    with the tracker's parameters (``FlowConfig``), on every pair of consecutive images."""
    fast = cv2.FastFeatureDetector_create(flow_cfg.fast_threshold, True)
    win = (int(flow_cfg.klt_win_px), int(flow_cfg.klt_win_px))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(flow_cfg.klt_iters), float(flow_cfg.klt_eps))
    out, prev = [], None
    for img in flight.images or []:
        if img is None:
            prev = None
            continue
        img = np.ascontiguousarray(img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
        if prev is not None:
            t0 = time.perf_counter()
            kps = fast.detect(prev, None)
            kps = sorted(kps, key=lambda k: -k.response)[: flow_cfg.max_corners]
            pts = cv2.KeyPoint_convert(kps).reshape(-1, 1, 2)
            if len(pts):
                cv2.calcOpticalFlowPyrLK(prev, img, pts, None, winSize=win, maxLevel=int(flow_cfg.klt_levels),
                                         criteria=crit)
            out.append(time.perf_counter() - t0)
        prev = img
    return out


def pipeline_bench(flight, config, label: str, use_detection="auto", repeat: int = 1, progress=None,
                   kernels: str | None = None) -> dict:
    """The online path of ``tagsmooth run`` (graph.runner.run): frontends frame by frame, each
    Frame fed to the EKF and online iSAM2; every part timed on its own, per frame.

    repeat: run the flight this many times and keep the run with the least total time (the
    machine's own speed swings by up to 2x within seconds on a shared VM; the least is the
    run the neighbours disturbed least, the usual estimator of a cost, as timeit's min);
    ``runs_total_s`` lists every run's total. kernels: the implementation of the frontends'
    kernels to run with (``frontends.core.backend``; None: the one selected). progress: a stage
    per run, "LABEL i/N"."""
    from frontends.core import backend
    from graph.runner import run

    if kernels is not None:
        backend.select(kernels)
    best, totals = None, []
    n_runs = max(1, int(repeat))
    for i in range(n_runs):
        name = f"{label} {i + 1}/{n_runs}"
        stage_progress = None if progress is None else (
            lambda s, done, total, name=name: progress(name if s == "online" else s, done, total))
        # one process ("one core": the per-stage figures and the floor are single-core ones)
        r = run(flight, config, estimators=("ekf", "smoother_online"), mode="online", use_detection=use_detection,
                progress=stage_progress, frontend_process=False)
        tot = float(np.sum(r.frontend_frame_s) + np.sum(r.latencies["ekf"]) + np.sum(r.latencies["smoother_online"]))
        totals.append(tot)
        if best is None or tot < best[0]:
            best = (tot, r)
    result = best[1]
    front, t_ekf, t_sm = result.frontend_frame_s, result.latencies["ekf"], result.latencies["smoother_online"]
    sm_stats = result.stats["smoother_online"]
    dur = float(flight.duration)
    n = len(front)
    tf, te, ts = float(np.sum(front)), float(np.sum(t_ekf)), float(np.sum(t_sm))
    stages = {k: _stats(v) for k, v in result.frontend_timings.items() if v}
    stages["frontends_per_frame"] = _stats(front)
    stages["ekf_step"] = _stats(t_ekf)
    stages["smoother_online_step"] = _stats(t_sm)          # update + estimate, cov included
    stages["smoother_update"] = _stats(sm_stats["latency_s"])
    stages["smoother_cov"] = _stats(sm_stats["cov_s"])
    return {"label": label, "frames": n, "duration_s": dur, "use_detection": result.use_detection,
            "kernels": backend.active(), "runs_total_s": totals,
            "frontends_s": tf, "ekf_s": te, "smoother_online_s": ts,
            # the online pipeline a vehicle runs: frontends + iSAM2; the EKF (the comparison's
            # baseline) on top of it, and in place of it
            "real_time_factor": {"frontends": dur / tf, "frontends_ekf": dur / (tf + te),
                                 "frontends_isam2": dur / (tf + ts), "frontends_ekf_isam2": dur / (tf + te + ts)},
            "per_frame_ms": {"frontends": 1e3 * tf / n, "frontends_ekf": 1e3 * (tf + te) / n,
                             "frontends_isam2": 1e3 * (tf + ts) / n, "frontends_ekf_isam2": 1e3 * (tf + te + ts) / n},
            "stages": stages}


# ----------------------------------------------------------------------------------------------
# Measurement level: incremental vs batch, scaling

from graph.app.bench_lagged import bench_frames as _frames  # noqa: E402  (one flight for both)


def incremental_vs_batch(config, sizes=(1000, 5000)) -> dict:
    """iSAM2 per-frame cost (update + estimate + marginal covariance; median of the 100 frames
    before frame N) vs a batch re-solve (LM, no marginals) of the first N frames. Progress:
    ``tick`` per 100 frames of the open stage."""
    from graph.estimators.base import step
    from graph.estimators.smoother.offline import smooth_offline
    from graph.estimators.smoother.online import Smoother

    N = max(sizes)
    frames = _frames(N / 50.0 / 60.0 + 0.05)[:N]
    sm = Smoother(config, has_imu=True, mode="online")
    lat, snap = [], {}
    for k, f in enumerate(frames, 1):
        lat.append(step(sm, f)[1])
        if k % 100 == 0:
            tick(k, N + len(sizes))
        if k in sizes:
            snap[k] = sm.trajectory(with_cov=False).p_world_body.copy()
    out = {}
    for n in sizes:
        t0 = time.perf_counter()
        batch = smooth_offline(frames[:n], config, has_imu=True, with_cov=False)
        t_batch = time.perf_counter() - t0
        inc = float(np.median(lat[max(0, n - 100):n]))
        d = np.linalg.norm(snap[n] - batch.p_world_body[:n], axis=1)
        out[str(n)] = {"isam2_per_frame_ms": 1e3 * inc, "batch_resolve_ms": 1e3 * t_batch,
                       "ratio": t_batch / inc, "max_position_diff_m": float(np.nanmax(d))}
    return out


def _online_scaling(config, frames, mode: str) -> dict:
    from graph.estimators.base import step
    from graph.estimators.smoother.online import Smoother

    sm = Smoother(config, has_imu=True, mode=mode)
    rss0 = peak_rss_mb()
    t0 = time.perf_counter()
    lat = []
    for k, f in enumerate(frames):
        lat.append(step(sm, f)[1])
        if k % 500 == 0:
            tick(k, len(frames))
    total = time.perf_counter() - t0
    n, w = len(lat), min(1000, len(lat) // 2)
    first, last = _stats(lat[:w]), _stats(lat[n - w:])
    return {"total_s": total, "first_frames": first, "last_frames": last,
            "last_over_first_median": last["median_ms"] / first["median_ms"],
            "peak_rss_mb_before": rss0, "peak_rss_mb_after": peak_rss_mb()}


def offline_child(minutes: float) -> dict:
    """Offline batch smoother (with marginals) on a simulated flight: run in a child process."""
    from graph.config import Config
    from graph.estimators.smoother.offline import smooth_offline

    frames = _frames(minutes)
    rss0 = peak_rss_mb()
    t0 = time.perf_counter()
    smooth_offline(frames, Config(), has_imu=True, with_cov=True)
    return {"frames": len(frames), "offline_s": time.perf_counter() - t0,
            "peak_rss_mb_frames_only": rss0, "peak_rss_mb": peak_rss_mb()}


def _offline_in_child(minutes: float) -> dict:
    code = f"import json; from graph.app.bench import offline_child; print(json.dumps(offline_child({minutes!r})))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def smoother_scaling(config, minutes=(1, 5, 20), online_max=5, offline=(1, 5, 10), progress=None) -> dict:
    out = {}
    for m in minutes:
        with stage(progress, f"flight {m:g} min"):
            frames = _frames(m)
        with stage(progress, f"fixed-lag {m:g} min"):
            row = {"frames": len(frames), "fixed_lag": _online_scaling(config, frames, "fixed_lag")}
        if m <= online_max:
            with stage(progress, f"iSAM2 {m:g} min"):
                row["online_isam2"] = _online_scaling(config, frames, "online")
        else:
            row["online_isam2"] = "skipped"
        out[f"{m}min"] = row
        del frames
    if len(minutes) > 1:
        a, b = out[f"{minutes[0]}min"]["fixed_lag"], out[f"{minutes[-1]}min"]["fixed_lag"]
        out["fixed_lag_longest_over_shortest"] = {
            "last_frames_median": b["last_frames"]["median_ms"] / a["last_frames"]["median_ms"],
            "mean_per_frame": (b["total_s"] / out[f"{minutes[-1]}min"]["frames"])
            / (a["total_s"] / out[f"{minutes[0]}min"]["frames"])}
    out["offline"] = {}
    for m in offline:
        with stage(progress, f"offline {m:g} min"):
            out["offline"][f"{m}min"] = _offline_in_child(m)
    return out


# ----------------------------------------------------------------------------------------------

def _kernels(choice: str, flight, config, progress) -> list:
    """The implementations of the frontends' kernels to time (``--kernels``), the compiled ones
    compiled (or loaded from numba's cache) first, behind the "kernels" stage."""
    from frontends.core import backend
    impls = ["numba", "numpy"] if choice == "both" else [backend.select(choice)]
    if "numba" in impls:
        if not backend.numba_available():
            from frontends.core.errors import UsageError
            raise UsageError("--kernels numba: numba is not installed: pip install -e '.[fast]'")
        backend.select("numba")
        if flight.vision is None:
            from frontends.pipeline import warm_up
            with stage(progress, "kernels"):       # compiled on a machine's first use (20-45 s)
                warm_up(flight.calib, config)
    return impls


def main(args) -> int:
    from dataclasses import replace

    from frontends.core import backend
    from graph.app.bench_summary import summary_table
    from graph.config import Config

    progress = getattr(args, "progress", None)
    cv2.setNumThreads(1)      # "one core": OpenCV's worker threads would use the second core
    t_all = time.perf_counter()
    config = Config()
    quick = bool(getattr(args, "quick", False))
    report = {"machine": {"python": sys.version.split()[0], "cpus": os.cpu_count(), "opencv": cv2.__version__,
                          "cv2_threads": cv2.getNumThreads(), "load_before": _load()},
              "quick": quick}
    if getattr(args, "lagged_only", False):
        return _lagged_only(report, config, quick, args, t_all, progress)
    if args.flight:
        from frontends.logs import read_flight
        t0 = time.perf_counter()
        with stage(progress, "read"):
            flight = read_flight(args.flight, truth=getattr(args, "truth", None), config=config)
        t_read = time.perf_counter() - t0
        report["read"] = {"seconds": t_read, "per_frame_ms": 1e3 * t_read / max(len(flight), 1)}
        report["flight"] = str(args.flight)
    else:
        from frontends.sim import trajectory
        from frontends.sim.simulate import SimOptions, simulate
        dur = 4.0 if quick else 60.0
        with stage(progress, "simulate"):
            flight = simulate(trajectory.figure_eight(duration=dur), None, SimOptions(seed=0))
        report["flight"] = f"simulated figure-eight, {dur:.0f} s, 50 Hz, rendered images, given corners"
    impls = _kernels(getattr(args, "kernels", None) or "auto", flight, config, progress)
    report["kernels"] = impls[0]
    report["kernels_compared"] = impls
    report["versions"] = {"numba": _version("numba")} if "numba" in impls else {}
    # 1. given corners (no detection; a vision file: its given pose and twist); 2. detection
    # from the images; with --kernels both, each with both implementations, interleaved
    label = ("measurement level (given pose and twist)" if flight.vision is not None
             else "given corners" if any(len(g) for g in flight.tags) else "frontends as configured")
    repeat = max(1, int(getattr(args, "repeat", None) or (1 if quick else 3)))
    report["repeat"] = repeat
    stripped = None
    if flight.has_images and any(len(g) for g in flight.tags):
        from frontends.core.flight import Tags
        stripped = replace(flight, tags=[Tags.empty() for _ in flight.tags])
    for impl in impls:
        suffix = "" if impl == impls[0] else f"_{impl}"
        report["given_corners" + suffix] = pipeline_bench(flight, config, label + (f" ({impl})" if suffix else ""),
                                                          "auto", repeat, progress, impl)
    if stripped is not None:
        for impl in impls:
            suffix = "" if impl == impls[0] else f"_{impl}"
            report["detection" + suffix] = pipeline_bench(stripped, config, "detection" + (f" ({impl})" if suffix else ""),
                                                          True, repeat, progress, impl)
    backend.select(impls[0])
    if flight.has_images:
        # the floor as often, its least median kept (the same rule as the pipeline's runs)
        with stage(progress, "OpenCV floor"):
            floor = min((opencv_floor(flight, config.flow) for _ in range(repeat)),
                        key=lambda f: float(np.median(f)) if f else 0.0)
        report["opencv_floor"] = _stats(floor)
        if floor:
            fm = float(np.median(floor))
            b = report["given_corners"]
            report["pipeline_over_floor"] = {
                "frontends": b["stages"]["frontends_per_frame"]["median_ms"] / (1e3 * fm),
                "frontends_isam2": (b["stages"]["frontends_per_frame"]["median_ms"]
                                    + b["stages"]["smoother_online_step"]["median_ms"]) / (1e3 * fm),
                "frontends_ekf_isam2": (b["stages"]["frontends_per_frame"]["median_ms"] + b["stages"]["ekf_step"]["median_ms"]
                                        + b["stages"]["smoother_online_step"]["median_ms"]) / (1e3 * fm),
                "frontends_mean": b["per_frame_ms"]["frontends"] / (1e3 * float(np.mean(floor))),
            }
    sizes = (200, 500) if quick else (1000, 5000)
    with stage(progress, "incremental vs batch"):
        report["incremental_vs_batch"] = incremental_vs_batch(config, sizes)
    if quick:
        report["scaling"] = smoother_scaling(config, (0.1, 0.2), online_max=1, offline=(0.1,), progress=progress)
    else:
        report["scaling"] = smoother_scaling(config, (1, 5, 20), online_max=5, offline=(1, 5, 10), progress=progress)
    from graph.app.bench_lagged import lagged_bench
    with stage(progress, "lagged"):
        report["lagged"] = lagged_bench(config, 0.2 if quick else 20.0)
    from graph.app.bench_selfcal import selfcal_bench
    with stage(progress, "self-calibration"):
        report["selfcal"] = selfcal_bench(config, 12.0 if quick else 30.0, 1 if quick else 3)
    report["peak_rss_mb"] = peak_rss_mb()
    report["machine"]["load_after"] = _load()
    report["wall_s"] = time.perf_counter() - t_all
    close = getattr(progress, "close", None)
    if close is not None:
        close()
    if args.out:
        from frontends.core.files import atomic_write_bytes
        atomic_write_bytes(Path(args.out) / "bench.json", (json.dumps(report, indent=2) + "\n").encode())
    print(summary_table(report))
    print(f"the whole result: {Path(args.out) / 'bench.json'}" if args.out else
          "(the whole result as JSON: tagsmooth bench --out DIR)")
    return 0


def _version(pkg: str) -> str | None:
    from importlib import metadata
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return None


def _lagged_only(report: dict, config, quick: bool, args, t_all: float, progress=None) -> int:
    """``tagsmooth bench --lagged-only``: the lagged section alone (it takes ~6 of the bench's
    ~25 minutes); its summary lines on stdout, the whole result in OUT/bench.json."""
    from graph.app.bench_lagged import lagged_bench, summary_lines
    with stage(progress, "lagged"):
        report["lagged"] = lagged_bench(config, 0.2 if quick else 20.0)
    report["machine"]["load_after"] = _load()
    report["wall_s"] = time.perf_counter() - t_all
    close = getattr(progress, "close", None)
    if close is not None:
        close()
    if args.out:
        from frontends.core.files import atomic_write_bytes
        atomic_write_bytes(Path(args.out) / "bench.json", (json.dumps(report, indent=2) + "\n").encode())
    print(f"machine: {report['machine']['cpus']} cpus, load average before {report['machine']['load_before']} "
          f"after {report['machine']['load_after']}")
    for line in summary_lines(report["lagged"]):
        print(line)
    print(f"the whole result: {Path(args.out) / 'bench.json'}" if args.out else
          "(the whole result as JSON: tagsmooth bench --out DIR)")
    return 0
