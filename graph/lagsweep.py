"""Accuracy against delay: the fixed-lag smoother's lagged estimate (``smoother_lagged``) once per
lag on the same frames, between the online smoother (delay 0: iSAM2's causal estimate) and the
offline one (delay infinity: batch LM over the whole flight) -- the curve a user reads to choose
``lag_s``.

``tagsmooth run --lag-sweep 0,0.1,0.25,0.5,1,2,5`` calls ``lag_sweep`` on the frames the run's
frontends gave, and writes the result into metrics.json (``"lag_sweep"``), a figure
(``figures/lag_sweep.png``) and the report. Each lag is a whole fixed-lag run; its estimate of
a frame is the state as smoothed when it left the window, ``lag`` after the frame, except the
last ``lag`` of the flight, which the flight's end hands out at a shorter delay
(``frames_full_lag`` counts the others). RMSE and NEES as in metrics.json (no alignment).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from frontends.core.errors import FlightError
from graph.config import Config
from graph.estimators.base import feed
from graph.evaluation.metrics import metrics

_KEYS = ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps", "nees_pose_mean", "frames")


def parse_lags(text: str) -> tuple[float, ...]:
    """'0,0.1,0.25' -> (0.0, 0.1, 0.25): non-negative finite seconds, sorted, repeats dropped.
    ValueError (with the offending item) otherwise."""
    out = []
    for item in str(text).split(","):
        item = item.strip()
        try:
            v = float(item)
        except ValueError:
            raise ValueError(f"--lag-sweep: {item!r} is not a number of seconds") from None
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"--lag-sweep: {item!r}: a lag must be >= 0 and finite (the offline smoother is the "
                             "infinite delay, always shown)")
        out.append(v)
    if not out:
        raise ValueError("--lag-sweep: no lag given")
    return tuple(sorted(set(out)))


@dataclass
class LagSweep:
    """rows: one dict per lag (``lag_s``, the metrics of ``_KEYS``, ``frames_full_lag``,
    ``step_median_ms`` of the fixed-lag smoother with the lagged output); online / offline: the
    same metrics of ``smoother_online`` (delay 0) and ``smoother`` (delay infinity)."""

    flight: str
    rows: list
    online: dict
    offline: dict

    @property
    def lags_s(self) -> np.ndarray:
        return np.array([r["lag_s"] for r in self.rows], float)

    def column(self, key: str) -> np.ndarray:
        return np.array([r.get(key, np.nan) for r in self.rows], float)

    def to_dict(self) -> dict:
        return {"flight": self.flight, "lags_s": self.lags_s.tolist(), "rows": self.rows,
                "online": self.online, "offline": self.offline}

    def text(self) -> str:
        """A plain-text table: delay, position / rotation / velocity RMSE, pose NEES."""
        head = f"{'delay':>10}{'pos RMSE [mm]':>15}{'rot RMSE [deg]':>16}{'vel RMSE [mm/s]':>17}{'pose NEES':>11}"
        lines = [head]

        def row(label, m):
            return (f"{label:>10}{1e3 * m.get('position_rmse_m', np.nan):>15.3f}{m.get('rotation_rmse_deg', np.nan):>16.4f}"
                    f"{1e3 * m.get('velocity_rmse_mps', np.nan):>17.2f}{m.get('nees_pose_mean', np.nan):>11.2f}")
        lines.append(row("online", self.online))
        lines += [row(f"{r['lag_s']:g} s", r) for r in self.rows]
        lines.append(row("offline", self.offline))
        return "\n".join(lines)


def _summary(est, truth) -> dict:
    m = metrics(est, truth)
    return {k: m[k] for k in _KEYS if k in m}


def _seeded(sm, plan):
    if plan is None or not plan.active or plan.seed is None:
        return sm
    from graph.estimators.calibration.corrected import MountCorrected
    return MountCorrected(sm, plan)


def lag_sweep(frames, flight, config: Config | None = None, lags=(0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0),
              known: dict | None = None, progress=None, plan=None) -> LagSweep:
    """The lagged fixed-lag smoother once per lag on ``frames`` (the ``Frame`` values of a run),
    against ``flight.truth``. known: estimates already computed on these frames
    (``smoother_online``, ``smoother``) for the two ends; the missing ones are computed here.
    progress: optional ``progress(stage, done, total)``. plan: the run's online self-calibration
    plan (``RunResult.calibration["online_plan"]``): the smoothers then see the frames corrected
    by its start-up mount, as the run's online smoother did."""
    from graph.estimators.smoother.offline import smooth_offline
    from graph.estimators.smoother.online import Smoother

    if flight.truth is None:
        raise FlightError(f"{flight.name}: --lag-sweep needs a flight with truth (nothing to measure the delays against)")
    config = config or Config()
    frames = list(frames)
    known = dict(known or {})
    t = np.array([f.t for f in frames], float)
    truth = flight.truth.at(t)
    lags = tuple(float(x) for x in lags)
    total = len(lags) + 2
    if progress is not None:
        progress("lag sweep", 0, total)
    if "smoother_online" not in known:
        sm = _seeded(Smoother(config, calib=flight.calib, has_imu=flight.has_imu, mode="online"), plan)
        feed(sm, frames)
        known["smoother_online"] = sm.online_trajectory()
    if progress is not None:
        progress("lag sweep", 1, total)
    if "smoother" not in known:
        known["smoother"] = smooth_offline(frames, config, calib=flight.calib, has_imu=flight.has_imu)
    if progress is not None:
        progress("lag sweep", 2, total)
    rows = []
    for n, lag in enumerate(lags):
        cfg = dataclasses.replace(config, smoother=dataclasses.replace(config.smoother, lag_s=lag))
        sm = _seeded(Smoother(cfg, calib=flight.calib, has_imu=flight.has_imu, mode="fixed_lag", lagged=True), plan)
        t0 = time.perf_counter()
        _, seconds = feed(sm, frames)
        est = sm.lagged_trajectory()
        row = {"lag_s": lag, **_summary(est, truth), "frames_full_lag": int(sm.stats["lagged_full_lag"]),
               "step_median_ms": 1e3 * float(np.median(seconds)) if seconds else float("nan"),
               "run_s": time.perf_counter() - t0}
        rows.append(row)
        if progress is not None:
            progress("lag sweep", 3 + n, total)
    return LagSweep(flight.name, rows, _summary(known["smoother_online"], truth), _summary(known["smoother"], truth))
