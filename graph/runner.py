"""One runner for every estimator: a flight's frames go through the frontends once, online, and
the very same ``Frame`` values are added to every estimator (DESIGN.md: one interface, one runner).

The estimates and their names: ``graph.estimators.registry``.
"""
from __future__ import annotations

import contextlib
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
    calibration: dict = field(default_factory=dict)         # self-calibration: plan, estimates, histories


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
        progress=None, frames=None, use_detection="auto", frontend_process=None, on_online=None) -> RunResult:
    """Frontends once, online; every online estimator fed frame by frame; then offline smoothing.

    progress: optional callable ``progress(stage, done, total)``.
    frames: ready-made ``Frame`` values (measurement-level simulation, ``frontends.sim.frames``):
    the frontends are skipped and these are fed instead; ``flight`` then supplies the truth,
    the calibration and whether there is an IMU.
    frontend_process: run the frontends in a forked process beside the estimators
    (``frontends.forked``; the same frames); None: ``frontends.forked.wanted`` decides.
    on_online: called with the RunResult of the online stage (no offline smoother yet) when it
    ends, before the offline smoother starts (``tagsmooth run`` hands its figures out then).
    """
    given = None if frames is None else list(frames)
    config = config or Config()
    names = select(estimators, mode)
    makers = {n: REGISTRY[n].make for n in names if REGISTRY[n].make is not None}
    online: dict = {}
    states = {n: [] for n in makers}
    lat = {n: [] for n in makers}
    vision = []
    frames = []
    cal = _Calibrating(config, flight, given)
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
        from frontends import forked
        pipe = FramePipeline(flight, config, use_detection=use_detection)
        if forked.wanted(flight) if frontend_process is None else frontend_process:
            it = forked.forked_frames(pipe)
        else:
            it = _timed(pipe.frames())
    else:
        pipe, it = None, _timed(given)
    n_total = len(flight) if given is None else len(given)
    front_s = []
    def feed(frame):
        frames.append(frame)
        vision.append(vision_state(frame))
        for n, est in online.items():
            s, dt = step(est, frame)
            lat[n].append(dt)
            states[n].append(s)
        if progress is not None:
            progress("online", len(frames), n_total)

    with contextlib.closing(it):          # a forked frontends process ends with the loop, however it ends
        for frame, dt in it:
            t0 = time.perf_counter()
            ready = cal.take(frame)       # the start-up window's frames wait for its estimate
            front_s.append(dt + time.perf_counter() - t0)
            if ready is not None:
                if not online and makers:
                    online = {n: _make(mk, config, flight, cal.online_plan) for n, mk in makers.items()}
                for f in ready:
                    feed(f)
    if cal.plan is None:                  # a flight shorter than the start-up window
        ready = cal.finish()
        online = {n: _make(mk, config, flight, cal.online_plan) for n, mk in makers.items()}
        for f in ready:
            feed(f)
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

    def result(estimates):
        ordered = {n: estimates[n] for n in REGISTRY if n in estimates}
        return RunResult(flight, ordered, frames, {**timing, **cal.timing}, lat,
                         {n: getattr(e, "stats", {}) for n, e in online.items()},
                         {k: list(v) for k, v in getattr(pipe, "timings", {}).items()},
                         front_s, bool(getattr(pipe, "use_detection", False)),
                         calibration=cal.results(ordered, online))
    if on_online is not None:
        on_online(result(estimates))
    if "smoother" in names:
        from graph.estimators.smoother.offline import smooth_offline

        t0 = time.perf_counter()
        estimates["smoother"] = smooth_offline(frames, config, calib=flight.calib, has_imu=flight.has_imu,
                                               progress=progress, plan=cal.plan)
        estimates["smoother"].name = "smoother"
        timing["offline_s"] = time.perf_counter() - t0
    for n, v in lat.items():
        timing[f"{n}_step_median_ms"] = 1e3 * float(np.median(v)) if v else float("nan")
        timing[f"{n}_step_p99_ms"] = 1e3 * float(np.percentile(v, 99)) if v else float("nan")
    dur = flight.duration
    timing["flight_duration_s"] = dur
    timing["real_time_factor_online"] = dur / t_online if t_online > 0 else float("inf")
    return result(estimates)


def _timed(frames):
    """(frame, seconds it took to make) of an iterable of frames."""
    it = iter(frames)
    while True:
        t0 = time.perf_counter()
        try:
            frame = next(it)
        except StopIteration:
            return
        yield frame, time.perf_counter() - t0


def _make(make, config, flight, plan):
    return make(config, flight, plan)


class _Calibrating:
    """The run's self-calibration plan (``graph.estimators.calibration``): the frames of the
    start-up window are held until its time offset is estimated (the start-up of a visual-inertial
    estimator: they are then fed to the estimators at once), and every frame's IMU samples are
    cut anew with the offset it found, so all estimators see the same frames."""

    def __init__(self, config, flight, given):
        from graph.estimators.calibration.startup import needs_startup
        self.config, self.flight, self.given = config, flight, given
        self.settings = config.selfcal
        self.kind = needs_startup(self.settings, flight)
        self.plan = None
        self.online_plan = None
        self.buffer: list = []
        self.stream = None
        self.t_prev = None
        self.timing: dict = {}
        self._online_part = None          # (names, their calibration and history): once, in results()
        if not self.kind:
            self._start()

    def _start(self) -> list:
        from graph.estimators.calibration.plan import plan_for
        from graph.estimators.calibration.startup import recut_imu, recut_stream, startup_estimate
        t0 = time.perf_counter()
        fl = self.flight
        startup = startup_estimate(self.kind, self.buffer, self.settings) if self.kind else None
        per_frame = len(fl.imu) / max(len(fl), 1) if fl.has_imu and fl.imu is not None else None
        self.plan = plan_for(self.settings, fl.calib, fl.has_imu, fl.vision is not None, startup, per_frame)
        if self.settings.mount and fl.has_imu and self.plan.kind == "imu" and not self.plan.layout.mount:
            log.info("calibration: the mount is not estimated: %.1f IMU samples a frame, [selfcal] "
                     "mount_min_imu_per_frame = %g", per_frame, self.settings.mount_min_imu_per_frame)
        ready = self.buffer
        shift = self.plan.applied_imu_offset_s - fl.calib.time_offset_imu_s if self.plan.kind == "imu" else 0.0
        if shift:
            self.stream = recut_stream(fl, self.given or ready, shift, self.given is not None)
            if self.stream is not None:
                ready = recut_imu(ready, self.stream)
        self.buffer = []
        self.online_plan = self._seeded(ready)
        self.timing["calibration_startup_s"] = time.perf_counter() - t0
        if startup is not None:
            log.info("calibration start-up: %s %.1f +- %.1f ms over the first %.1f s (%s)",
                     "time_offset_imu_s (residual)" if self.kind == "imu" else "time_offset_twist_s",
                     1e3 * startup["offset_s"], 1e3 * startup["sigma_s"], startup["window_s"], startup["what"])
        return ready

    def _seeded(self, ready):
        """The online estimators' plan: the mount's prior from the offline smoother over the
        start-up window (``[selfcal] startup_mount``), so they do not start from a wrong mount."""
        plan = self.plan
        wanted = self.settings.startup_mount or self.settings.online_window_s > 0
        if not (plan.kind == "imu" and plan.layout.mount and self.settings.startup and wanted and len(ready) > 10):
            return plan
        from graph.estimators.smoother.calibrated import smooth_offline_calib
        info: dict = {}
        smooth_offline_calib(ready, self.config, plan, self.flight.has_imu, with_cov=True, info=info)
        if info.get("cov_c") is None:
            return plan
        return plan.seeded(info["c"], info["cov_c"], self.settings.startup_sigma_scale, t_end=ready[-1].t)

    def take(self, frame):
        """The frames ready for the estimators after this one (None while the window fills)."""
        if self.plan is None:
            self.buffer.append(frame)
            if frame.t - self.buffer[0].t < self.settings.startup_s:
                return None
            ready = self._start()
        else:
            ready = [self._recut(frame) if self.stream is not None else frame]
        if ready:
            self.t_prev = ready[-1].t
        return ready

    def _recut(self, frame):
        import dataclasses
        if frame.imu is None or self.t_prev is None:
            return frame
        imu, _ = self.stream.between(self.t_prev, frame.t)
        return dataclasses.replace(frame, imu=imu)

    def finish(self) -> list:
        return self._start()

    def results(self, estimates: dict, online: dict) -> dict:
        """{"plan", "online_plan" (the online estimators', seeded by the start-up window), "estimates":
        {name: CalibEstimate}, "histories": {name: CalibHistory}}."""
        plan = self.plan
        if plan is None or not plan.active:
            return {"plan": plan, "online_plan": self.online_plan, "estimates": {}, "histories": {}}
        est = {name: e.calibration for name, e in estimates.items() if getattr(e, "calibration", None) is not None}
        # the online estimators' part, once: they have seen every frame (called for the online
        # stage's result and again with the offline smoother's estimate)
        if self._online_part is None or self._online_part[0] != list(online):
            part = {n: (o.calibration(), o.calibration_history()) for n, o in online.items()
                    if hasattr(o, "calibration") and callable(o.calibration)}
            self._online_part = (list(online), part)
        part = self._online_part[1]
        est.update({n: c for n, (c, _) in part.items()})
        hist = {n: h for n, (_, h) in part.items()}
        return {"plan": plan, "online_plan": self.online_plan, "estimates": est, "histories": hist}
