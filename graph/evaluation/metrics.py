"""Estimates against ground truth: errors, RMSE, NEES and their chi-square bounds.

No trajectory alignment: the mat fixes the world frame (DESIGN.md's output contract). RMSE is over
the frames where both the estimate and the truth exist; position as the 3-D norm, rotation as the
geodesic angle, velocity as the 3-D norm (world frame).
"""
from __future__ import annotations

import numpy as np

from frontends.core.flight import Truth
from graph.estimators.base import TrajectoryEstimate
from graph.evaluation.errors import Errors, errors
from graph.evaluation.truthnoise import nees_verdict


def _rmse(x) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def metrics(est: TrajectoryEstimate, truth: Truth, err: Errors | None = None) -> dict:
    """The metrics.json entry of one estimate (keys of the output contract first)."""
    err = errors(est, truth) if err is None else err
    pos_norm = np.linalg.norm(err.dp, axis=1)
    vel_norm = np.linalg.norm(err.dv, axis=1)
    m = {
        "position_rmse_m": _rmse(pos_norm),
        "rotation_rmse_deg": float(np.degrees(_rmse(err.dtheta))),
        "velocity_rmse_mps": _rmse(vel_norm),
        "frames": int(np.sum(err.both)),
        "frames_total": int(len(est)),
        "frames_estimated": int(np.sum(est.valid)),
        "position_rmse_xyz_m": [_rmse(err.dp[:, i]) for i in range(3)],
        "velocity_rmse_xyz_mps": [_rmse(err.dv[:, i]) for i in range(3)],
        "position_max_m": float(np.nanmax(pos_norm)) if np.any(np.isfinite(pos_norm)) else float("nan"),
        "rotation_max_deg": float(np.degrees(np.nanmax(err.dtheta))) if np.any(np.isfinite(err.dtheta)) else float("nan"),
    }
    for key, arr, dof in (("nees_pose", err.nees_pose, 6), ("nees", err.nees, 9)):
        v = arr[np.isfinite(arr)]
        if v.size:
            m[f"{key}_mean"] = float(v.mean())
            m[f"{key}_dof"] = dof
            # the 95 % chi2 interval of the mean of that many independent frames, and the verdict
            # (frames of one flight are correlated in time: the interval is then too narrow)
            vd = nees_verdict(v, dof)
            m[f"{key}_interval"], m[f"{key}_verdict"] = vd["interval"], vd["verdict"]
    return m


def rmse_windows(errs: dict, width_s: float = 1.0) -> tuple[np.ndarray, dict]:
    """RMSE of every estimate's errors (``graph.evaluation.Errors``) in consecutive windows of
    ``width_s`` from the first frame: where along the flight an estimate is good or bad.

    Returns ``(t_start (W,), {name: (W, 3)})``, columns [position m (3-D norm), rotation deg
    (geodesic), velocity m/s (3-D norm)]; NaN in a window without a frame that has both estimate
    and truth. The estimates must share their frame times (as those of one run do).
    """
    if not errs:
        return np.zeros(0), {}
    t = next(iter(errs.values())).t
    w = np.floor((t - t[0]) / width_s).astype(int)
    n_w = int(w.max()) + 1 if w.size else 0
    out = {}
    for name, e in errs.items():
        sq = np.column_stack([np.sum(e.dp**2, axis=1), np.degrees(e.dtheta) ** 2, np.sum(e.dv**2, axis=1)])
        ok = np.isfinite(sq)
        cnt = np.column_stack([np.bincount(w, ok[:, i], n_w) for i in range(3)])
        tot = np.column_stack([np.bincount(w, np.where(ok[:, i], sq[:, i], 0.0), n_w) for i in range(3)])
        with np.errstate(invalid="ignore", divide="ignore"):
            out[name] = np.sqrt(tot / cnt)
    return t[0] + width_s * np.arange(n_w), out


def comparison(m: dict, errs: dict, filt: str = "ekf", online: str = "smoother_online",
               offline: str = "smoother", width_s: float = 1.0) -> dict:
    """The numbers behind "where does the smoother beat the filter, and why" for one run.

    m, errs: ``graph.outputs.report.compute_metrics``. Quantities are [position, rotation, velocity].
    Returns a dict of
      ``ratio``: filter RMSE / offline-smoother RMSE (> 1: the smoother is better);
      ``model``: filter / online smoother -- both causal, the same measurements up to each frame,
      so this is what the estimator itself (relinearisation, IMU preintegration, noise models)
      buys;
      ``hindsight``: online / offline smoother -- the same model, the offline one also sees the
      frames after each one; ratio = model x hindsight;
      ``frames_better``: fraction of the frames where the offline smoother's error is below the
      filter's;
      ``windows``: (t_start (W,), ratio per ``width_s`` window (W, 3)); ``best_window`` /
      ``worst_window``: per quantity, (t_start, ratio) of the window with the largest / smallest
      ratio;
      ``nees_pose_mean``: mean pose NEES of the three estimates (6 when consistent).
    Estimates missing from the run give NaN entries.
    """
    keys = ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps")
    est = m["estimates"]
    nan3 = np.full(3, np.nan)

    def rm(name):
        return np.array([est[name][k] for k in keys]) if name in est else nan3

    with np.errstate(invalid="ignore", divide="ignore"):
        ratio, model, hind = rm(filt) / rm(offline), rm(filt) / rm(online), rm(online) / rm(offline)
    quantities = ("position", "rotation", "velocity")
    out = {"ratio": dict(zip(quantities, ratio)), "model": dict(zip(quantities, model)),
           "hindsight": dict(zip(quantities, hind)),
           "nees_pose_mean": {n: est.get(n, {}).get("nees_pose_mean", float("nan")) for n in (filt, online, offline)}}
    if filt in errs and offline in errs:
        a, b = errs[filt], errs[offline]
        pairs = ((np.linalg.norm(a.dp, axis=1), np.linalg.norm(b.dp, axis=1)), (a.dtheta, b.dtheta),
                 (np.linalg.norm(a.dv, axis=1), np.linalg.norm(b.dv, axis=1)))
        frac = [float(np.mean(eb[ok] < ea[ok])) if (ok := np.isfinite(ea) & np.isfinite(eb)).any() else float("nan")
                for ea, eb in pairs]
        t0, per = rmse_windows({filt: a, offline: b}, width_s)
        with np.errstate(invalid="ignore", divide="ignore"):
            wr = per[filt] / per[offline]
        out["frames_better"] = dict(zip(quantities, frac))
        out["windows"] = (t0, wr)
        has = np.isfinite(wr).any(axis=0)
        out["best_window"] = {q: (float(t0[np.nanargmax(wr[:, i])]), float(np.nanmax(wr[:, i]))) if has[i]
                              else (float("nan"), float("nan")) for i, q in enumerate(quantities)}
        out["worst_window"] = {q: (float(t0[np.nanargmin(wr[:, i])]), float(np.nanmin(wr[:, i]))) if has[i]
                               else (float("nan"), float("nan")) for i, q in enumerate(quantities)}
    return out


def comparison_text(c: dict, title: str = "", filt: str = "ekf") -> str:
    """``comparison`` as a few lines of text; every statement is read off the numbers."""
    q = ("position", "rotation", "velocity")

    def fmt(d):
        return ", ".join(f"{k} {d[k]:.2f}x" for k in q)

    lines = [title] if title else []
    lines.append(f"{filt} RMSE / offline smoother RMSE: {fmt(c['ratio'])}")
    lines.append(f"  = model ({filt} / online smoother, both causal): {fmt(c['model'])}")
    lines.append(f"  x hindsight (online / offline smoother, same model): {fmt(c['hindsight'])}")
    for k in q:
        mo, hi = c["model"][k], c["hindsight"][k]
        if np.isfinite(mo) and np.isfinite(hi):
            what = "hindsight (later frames)" if hi > mo else "the estimator model"
            lines.append(f"  {k}: the larger factor is {what} ({max(mo, hi):.2f}x against {min(mo, hi):.2f}x)")
    if "frames_better" in c:
        lines.append("offline smoother below the filter on " + ", ".join(
            f"{100 * c['frames_better'][k]:.0f} % of the frames ({k})" for k in q))
        lines.append("largest gain: " + "; ".join(
            f"{k} {c['best_window'][k][1]:.1f}x in the window from {c['best_window'][k][0]:.1f} s" for k in q))
        lines.append("smallest gain: " + "; ".join(
            f"{k} {c['worst_window'][k][1]:.1f}x in the window from {c['worst_window'][k][0]:.1f} s" for k in q))
    lines.append("mean pose NEES (6 = consistent): " + ", ".join(f"{n} {v:.1f}" for n, v in c["nees_pose_mean"].items()))
    return "\n".join(lines)
