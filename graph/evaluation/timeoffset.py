"""The truth's time offset to the log, by cross-correlating a motion signal both of them see.

Convention (the project's, as for the IMU): ``truth time offset = d`` means the truth sample
stored with stamp t describes the state at t - d on the log's clock. Then for any signal f of the
motion, ``truth_signal(t + d) = log_signal(t)``, and

    d_hat = argmax_tau  rho(tau),   rho(tau) = corr( a(t_j), b(t_j + tau) )  over a uniform grid t_j

with a = the log's signal and b = the truth's, both interpolated (linearly) at the grid and the
shifted grid, so the lag is continuous and the truth is never resampled onto a coarse grid. rho
is the Pearson correlation over the overlap (a plain correlation is biased toward tau = 0 by the
overlap length on short clips). The peak is found on a grid of ``dt`` and refined by a parabola
through the three best points. Signals, frame-free so that a truth frame that is not the IMU's
does not matter:

- ``gyro``: |omega| of the IMU against |omega| of the truth (given, or a symmetric difference of
  its attitude), both averaged over ~0.2 s;
- ``velocity``: the world velocity of an estimate (components jointly) against the truth's
  velocity (given, or a symmetric difference of its positions over ~40 ms). Weaker than the
  gyro: an estimate's velocity is smoother and noisier than a gyro, and its own lag (a vision
  twist that lags) shows as the truth's offset. Prefer the gyro when the log has an IMU.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.core.geometry import so3_log

MIN_RELIABLE_PEAK = 0.8

__all__ = ["OffsetResult", "estimate_offset", "truth_angular_rate", "truth_velocity", "truth_time_offset", "box_mean"]


@dataclass(frozen=True)
class OffsetResult:
    offset_s: float           # d: the truth stamped t describes the log's state at t - d
    peak: float               # correlation at the peak (1 = identical shapes)
    n: int                    # grid samples over the overlap
    signal: str
    max_lag_s: float

    def to_dict(self) -> dict:
        edge = bool(abs(self.offset_s) > 0.95 * self.max_lag_s)
        return {"offset_s": self.offset_s, "peak_correlation": self.peak, "samples": self.n, "signal": self.signal,
                "search_s": self.max_lag_s, "at_search_edge": edge,
                # a flight that barely moves (a hover) has no timing in its signal: a low peak says so
                "reliable": bool(self.peak >= MIN_RELIABLE_PEAK and not edge)}


def _interp(t, tq, x):
    x = np.asarray(x, float)
    if x.ndim == 1:
        return np.interp(tq, t, x)
    return np.column_stack([np.interp(tq, t, x[:, i]) for i in range(x.shape[1])])


def _highpass(x: np.ndarray, n: int) -> np.ndarray:
    """x (G, k) on a uniform grid minus its centred moving average over n samples (edges: the
    average over what there is)."""
    if n < 2:
        return x - x.mean(axis=0)
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i = np.arange(x.shape[0])
    lo, hi = np.clip(i - n // 2, 0, x.shape[0]), np.clip(i + n // 2 + 1, 0, x.shape[0])
    return x - (c[hi] - c[lo]) / (hi - lo)[:, None]


def estimate_offset(t_a, a, t_b, b, max_lag_s: float = 0.2, dt: float = 0.002, signal: str = "",
                    highpass_s: float = 2.0) -> OffsetResult:
    """tau maximising corr(a(t), b(t + tau)) (see the module docstring). a, b: (N,) or (N, k)
    (components correlated jointly). Both are high-passed (their ``highpass_s`` moving average
    removed), so a slow drift in one of them -- a gyro's bias walk -- does not pull the peak.
    ValueError when the overlap is too short or a signal flat."""
    t_a, t_b = np.asarray(t_a, float), np.asarray(t_b, float)
    a, b = np.asarray(a, float), np.asarray(b, float)
    oka = np.isfinite(t_a) & np.all(np.isfinite(a.reshape(len(t_a), -1)), axis=1)
    okb = np.isfinite(t_b) & np.all(np.isfinite(b.reshape(len(t_b), -1)), axis=1)
    t_a, a, t_b, b = t_a[oka], a[oka], t_b[okb], b[okb]
    if t_a.size < 4 or t_b.size < 4:
        raise ValueError("time offset: fewer than 4 samples of a signal")
    lo, hi = max(t_a[0], t_b[0] + max_lag_s), min(t_a[-1], t_b[-1] - max_lag_s)
    if not hi - lo > 10 * max_lag_s:
        raise ValueError(f"time offset: the overlap {max(hi - lo, 0):.2f} s is too short for a +-{max_lag_s} s search")
    grid = np.arange(lo, hi, dt)
    n_hp = int(round(highpass_s / dt))
    A = _highpass(_interp(t_a, grid, a).reshape(grid.size, -1), n_hp)
    A = (A - A.mean(axis=0)).ravel()
    AA = np.einsum("i,i->", A, A)      # einsum, not BLAS: a threaded ddot per lag costs ~30x on a busy machine
    lags = np.arange(-max_lag_s, max_lag_s + 0.5 * dt, dt)
    rho = np.empty(lags.size)
    for i, tau in enumerate(lags):
        B = _highpass(_interp(t_b, grid + tau, b).reshape(grid.size, -1), n_hp)
        B = (B - B.mean(axis=0)).ravel()
        den = np.sqrt(AA * np.einsum("i,i->", B, B))
        rho[i] = np.einsum("i,i->", A, B) / den if den > 0 else np.nan
    if not np.any(np.isfinite(rho)):
        raise ValueError("time offset: a signal is constant over the overlap")
    i = int(np.nanargmax(rho))
    tau = lags[i]
    if 0 < i < lags.size - 1 and np.all(np.isfinite(rho[i - 1:i + 2])):
        y0, y1, y2 = rho[i - 1], rho[i], rho[i + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            tau += 0.5 * dt * (y0 - y2) / den
    return OffsetResult(float(tau), float(rho[i]), int(grid.size), signal, float(max_lag_s))


def _half_width(t, baseline_s: float) -> int:
    return max(1, int(round(0.5 * baseline_s / float(np.median(np.diff(t))))))


def box_mean(t, x, width_s: float) -> np.ndarray:
    """The mean of x (N, k) over [t_i - w/2, t_i + w/2] at every t_i (time-weighted; what the
    attitude difference over that window is to the rate)."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    dt = np.gradient(t) if t.size > 1 else np.ones(1)
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x * dt[:, None], axis=0)])
    ct = np.r_[0.0, np.cumsum(dt)]
    lo, hi = np.searchsorted(t, t - 0.5 * width_s), np.searchsorted(t, t + 0.5 * width_s, side="right")
    return (c[hi] - c[lo]) / (ct[hi] - ct[lo])[:, None]


def truth_angular_rate(truth, baseline_s: float = 0.2):
    """(t, omega_body (N, 3)) of the truth, averaged over ~baseline_s: its own rate when it has one
    that moves, else the symmetric difference of its attitude Log(R[i-k]^T R[i+k]) / (t[i+k] -
    t[i-k]): no lag, and a Vicon's 0.1 deg per sample at 100 Hz gives ~0.01 rad/s of rate noise
    instead of 0.25 rad/s from neighbouring samples (more than a slow flight turns)."""
    if truth.omega is not None and np.nanmax(np.abs(truth.omega)) > 0:
        return truth.t, box_mean(truth.t, truth.omega, baseline_s)
    t, R = truth.t, truth.R_world_body
    k = _half_width(t, baseline_s)
    if t.size <= 2 * k:
        k = 1 if t.size > 2 else 0
        if k == 0:
            raise ValueError("time offset: fewer than 3 truth samples")
    dR = np.einsum("nji,njk->nik", R[:-2 * k], R[2 * k:])
    return t[k:-k], so3_log(dR) / (t[2 * k:] - t[:-2 * k])[:, None]


def truth_velocity(truth, baseline_s: float = 0.04):
    """(t, v_world) of the truth: its own velocity if given, else the symmetric difference
    (p[i+k] - p[i-k]) / (t[i+k] - t[i-k]) over ~baseline_s (no lag; position noise sigma gives
    velocity noise ~sigma / (k dt) instead of sigma / dt, and the lag search needs only the low
    frequencies)."""
    if truth.v_world is not None and np.nanmax(np.abs(truth.v_world)) > 0:
        return truth.t, truth.v_world
    t, p = truth.t, truth.p_world_body
    k = _half_width(t, baseline_s)
    if t.size <= 2 * k:
        return t, np.gradient(p, t, axis=0)
    return t[k:-k], (p[2 * k:] - p[:-2 * k]) / (t[2 * k:] - t[:-2 * k])[:, None]


def truth_time_offset(truth, imu=None, estimate=None, max_lag_s: float = 0.2, dt: float = 0.002,
                      baseline_s: float = 0.2) -> OffsetResult:
    """The truth's offset to the log from the gyro (``imu``: ``ImuData`` or ``ImuStream`` on the
    camera clock) when given, else from an estimate's world velocity (a ``TrajectoryEstimate``).
    The gyro is averaged over the same ``baseline_s`` window as the truth's rate (measured:
    1-2 ms on 12 s simulated flights with a Vicon's noise, the figure-eight, the lawnmower and a
    fast yaw; a flight that barely turns has no timing in its rate: see ``peak``)."""
    if imu is not None:
        tw, w = truth_angular_rate(truth, baseline_s)
        g = box_mean(imu.t, imu.gyro, baseline_s)
        return estimate_offset(imu.t, np.linalg.norm(g, axis=1), tw, np.linalg.norm(w, axis=1),
                               max_lag_s, dt, "gyro |omega|")
    if estimate is None:
        raise ValueError("time offset: needs an IMU or an estimate's velocity")
    tv, v = truth_velocity(truth)
    return estimate_offset(estimate.t, estimate.v_world, tv, v, max_lag_s, dt, f"velocity of {estimate.name}")
