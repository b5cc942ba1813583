"""The one list of estimator names: what each is, whether it runs online (fed frame by frame, its
estimate at each frame causal) or offline (over the whole flight), whether ``tagsmooth run`` runs
it by default, and how it is made. The runner, the command line, the sweep, the plots and the
report read the names from here.

A new estimator: implement ``graph.estimators.base.Estimator`` (``add(frame)``, ``estimate()``,
``trajectory()``) and add its entry below.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class EstimatorSpec:
    name: str
    online: bool                  # fed frame by frame by the runner (else it smooths the whole flight)
    default: bool                 # run by ``tagsmooth run`` when no --estimators is given
    help: str
    make: Callable | None = None  # (config, flight, plan=None) -> Estimator, for the online ones (vision has
    #                               none); plan: the run's self-calibration (graph.estimators.calibration.plan)
    final: Callable | None = None  # estimator -> TrajectoryEstimate after the flight (None: its causal
    #                                estimates, one per frame as it came)


def _ekf(variant: str, name: str):
    def make(config, flight, plan=None):
        cfg = dataclasses.replace(config, ekf=dataclasses.replace(config.ekf, variant=variant))
        from graph.estimators.ekf.filter import Ekf
        if plan is None or not plan.active:
            return Ekf(cfg, calib=flight.calib, has_imu=flight.has_imu, name=name)
        # self-calibration: the augmented state; the mount in it only with [selfcal] ekf_mount,
        # else the start-up window's mount as a constant correction (calibration.corrected)
        from graph.estimators.ekf.calibrated import CalibEkf
        own = plan if config.selfcal.ekf_mount else plan.without_mount()
        period = float(np.median(np.diff(flight.t))) if len(flight) > 1 else 0.02
        ekf = (CalibEkf(cfg, calib=flight.calib, has_imu=flight.has_imu, name=name, plan=own, frame_period_s=period)
               if own.active else Ekf(cfg, calib=flight.calib, has_imu=flight.has_imu, name=name))
        outside = own is not plan                       # the mount not in its state
        if not config.selfcal.startup_mount and plan.seed is not None:    # seeded for the smoother's windows only
            plan = plan.seed["base"]
        if outside and (plan.seed is not None or not own.active):
            from graph.estimators.calibration.corrected import MountCorrected
            return MountCorrected(ekf, plan, apply_p=config.selfcal.online_apply_p)
        return ekf
    return make


def _smoother(mode: str, lagged: bool = False):
    def make(config, flight, plan=None):
        from graph.estimators.smoother.online import Smoother
        sm = Smoother(config, calib=flight.calib, has_imu=flight.has_imu, mode=mode, lagged=lagged)
        if plan is not None and plan.active and plan.kind == "imu":   # the start-up's offset (and window mount)
            if config.selfcal.online_window_s > 0:      # the mount and / or the offset, as the flight goes
                from graph.estimators.smoother.windowcal import WindowCalibrated
                return WindowCalibrated(sm, plan, config, config.selfcal.online_window_s)
            from graph.estimators.calibration.corrected import MountCorrected
            if not config.selfcal.startup_mount and plan.seed is not None:
                plan = plan.seed["base"]
            return MountCorrected(sm, plan)
        return sm
    return make


REGISTRY: dict[str, EstimatorSpec] = {s.name: s for s in (
    EstimatorSpec("vision", True, True, "the raw per-frame tag pose; velocity from the flow twist"),
    EstimatorSpec("ekf", True, True, "the classic EKF, filter 1 of the course (tag pose + twist)", _ekf("filter1", "ekf")),
    EstimatorSpec("ekf_twist", True, False, "the EKF, filter 2 of the course (twist only)", _ekf("filter2", "ekf_twist")),
    EstimatorSpec("smoother_online", True, True, "iSAM2, the estimate right after each frame's update",
                  _smoother("online")),
    EstimatorSpec("smoother_fixed_lag", True, False, "the bounded-window smoother, its causal estimate",
                  _smoother("fixed_lag")),
    EstimatorSpec("smoother_lagged", True, False, "the bounded-window smoother's lagged estimate: each frame as "
                  "smoothed when it leaves the window, [smoother] lag_s later, with its covariance then",
                  _smoother("fixed_lag", lagged=True), final=lambda est: est.lagged_trajectory()),
    EstimatorSpec("smoother", False, True, "the offline smoother over the whole flight (batch LM), with marginals"),
)}


def names(online: bool | None = None) -> tuple:
    return tuple(n for n, s in REGISTRY.items() if online is None or s.online == online)


def default_names() -> tuple:
    return tuple(n for n, s in REGISTRY.items() if s.default)


def select(estimators=None, mode: str = "both") -> tuple:
    """The estimators a run computes, in registry order. ``mode`` online/offline/both; an
    estimator asked for that the mode excludes is an error (ValueError: a usage error)."""
    if mode not in ("online", "offline", "both"):
        raise ValueError(f"mode must be online, offline or both, got {mode!r}")
    asked = tuple(estimators) if estimators else default_names()
    unknown = [n for n in asked if n not in REGISTRY]
    if unknown:
        raise ValueError(f"unknown estimator {unknown[0]!r} (choose from {', '.join(REGISTRY)})")

    def kept(n):
        return mode == "both" or n == "vision" or REGISTRY[n].online == (mode == "online")
    excluded = [n for n in asked if not kept(n)]
    if estimators and excluded:
        other = "offline" if mode == "online" else "online"
        raise ValueError(f"--mode {mode} cannot run {excluded[0]!r} (an {other} estimator): drop it or use --mode both")
    return tuple(n for n in REGISTRY if n in asked and kept(n))
