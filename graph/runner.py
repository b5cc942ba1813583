"""One runner for every estimator: a flight's frames go through the frontends once, online, and
the very same ``Frame`` values are added to every estimator (DESIGN.md: one interface, one runner).

The estimates and their names: ``graph.estimators.registry``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from frontends.core import backend
from frontends.core.flight import Flight
from graph.config import Config
from graph.estimators.base import State, TrajectoryEstimate, step
from graph.estimators.registry import REGISTRY, select

log = logging.getLogger("tagsmooth")

@dataclass
class RunResult:
    flight: Flight
    estimates: dict                      # name -> TrajectoryEstimate
    frames: list                         # the Frame values every estimator saw
    timing: dict = field(default_factory=dict)
    latencies: dict = field(default_factory=dict)   # name -> per-frame seconds
    stats: dict = field(default_factory=dict)       # name -> estimator stats
    frontend_timings: dict = field(default_factory=dict)   # stage -> per-frame seconds
    frontend_frame_s: list = field(default_factory=list)   # all frontends, per frame
    use_detection: bool = False                             # tags were detected in the images


def vision_state(frame) -> State | None:
    """The raw measurement as a state: tag pose, and the twist's velocity rotated into the world."""
    tp = frame.tag_pose
    if tp is None:
        return None
    R = tp.T_world_body[:3, :3]
    cov = np.full((9, 9), np.nan)
    cov[:6, :6] = tp.cov
    v = np.full(3, np.nan)
    if frame.twist is not None:
        v = R @ frame.twist.v_body
        cv = frame.twist.cov[3:, 3:]
        cov[6:, 6:] = R @ cv @ R.T
        cov[:6, 6:] = 0.0
        cov[6:, :6] = 0.0
    return State(frame.t, tp.T_world_body, v, None, cov)


def run(flight: Flight, config: Config | None = None, estimators=None, mode: str = "both",
        progress=None, frames=None, use_detection="auto") -> RunResult:
    """Frontends once, online; every online estimator fed frame by frame; then offline smoothing.

    progress: optional callable ``progress(stage, done, total)``.
    frames: ready-made ``Frame`` values (measurement-level simulation, ``frontends.sim.frames``):
    the frontends are skipped and these are fed instead; ``flight`` then supplies the truth,
    the calibration and whether there is an IMU.
    """
    given = None if frames is None else list(frames)
    config = config or Config()
    names = select(estimators, mode)
    online = {n: REGISTRY[n].make(config, flight) for n in names if REGISTRY[n].make is not None}
    states = {n: [] for n in online}
    lat = {n: [] for n in online}
    vision = []
    frames = []
    warm_s = 0.0
    if given is None and flight.vision is None and backend.active() == "numba":
        # the compiled kernels (TAGSMOOTH_KERNELS=numba, or the bench): compiled on a machine's
        # first use (20-45 s), loaded from numba's cache after; not timed as frames
        from frontends.pipeline import warm_up
        if progress is not None:
            progress("kernels", 0, 0)
        warm_s = warm_up(flight.calib, config)
        if progress is not None:
            progress("kernels", 1, 1)
    t_start = time.perf_counter()
    if given is None:
        from frontends.pipeline import FramePipeline
        pipe = FramePipeline(flight, config, use_detection=use_detection)
        it = iter(pipe.frames())
    else:
        pipe, it = None, iter(given)
    n_total = len(flight) if given is None else len(given)
    front_s = []
    while True:
        t0 = time.perf_counter()
        try:
            frame = next(it)
        except StopIteration:
            break
        front_s.append(time.perf_counter() - t0)
        frames.append(frame)
        vision.append(vision_state(frame))
        for n, est in online.items():
            s, dt = step(est, frame)
            lat[n].append(dt)
            states[n].append(s)
        if progress is not None:
            progress("online", len(frames), n_total)
    t_online = time.perf_counter() - t_start
    t = np.array([f.t for f in frames])
    estimates = {}
    if "vision" in names:
        estimates["vision"] = TrajectoryEstimate.from_states("vision", t, vision)
    for n, est in online.items():       # the causal states, or what the registry says the estimate is
        final = REGISTRY[n].final
        estimates[n] = final(est) if final is not None else TrajectoryEstimate.from_states(n, t, states[n])
    # numbers only (tools read them as such); which kernels ran is in metrics.json's "versions"
    timing = {"frontends_s": float(np.sum(front_s)), "online_total_s": t_online, "kernels_warm_up_s": warm_s}
    if "smoother" in names:
        from graph.estimators.smoother.offline import smooth_offline

        t0 = time.perf_counter()
        estimates["smoother"] = smooth_offline(frames, config, calib=flight.calib, has_imu=flight.has_imu,
                                               progress=progress)
        estimates["smoother"].name = "smoother"
        timing["offline_s"] = time.perf_counter() - t0
    for n, v in lat.items():
        timing[f"{n}_step_median_ms"] = 1e3 * float(np.median(v)) if v else float("nan")
        timing[f"{n}_step_p99_ms"] = 1e3 * float(np.percentile(v, 99)) if v else float("nan")
    dur = flight.duration
    timing["flight_duration_s"] = dur
    timing["real_time_factor_online"] = dur / t_online if t_online > 0 else float("inf")
    ordered = {n: estimates[n] for n in REGISTRY if n in estimates}
    return RunResult(flight, ordered, frames, timing, lat,
                     {n: getattr(e, "stats", {}) for n, e in online.items()},
                     {k: list(v) for k, v in getattr(pipe, "timings", {}).items()},
                     front_s, bool(getattr(pipe, "use_detection", False)))
