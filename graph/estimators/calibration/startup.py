"""Start-up estimates of the time offsets by cross-correlation (numpy / scipy): they seed the
estimators and re-cut the IMU samples, so the estimators only model a small residual.

- ``estimate_lag``: the delay between two signals, ``y(t) ~ g x(t - lag) + b``, by least squares
  on a grid of lags refined by Gauss-Newton, with its sigma. Both signals are resampled on one
  uniform grid and low-passed by the same Gaussian (the same linear filter leaves their lag
  alone, and without it the regressor's derivative is its noise's: sigmas absurdly small); the
  sigma comes from the Jacobian ``g x'(t - lag)`` with the residual variance inflated by the
  residual's and the regressor's correlation (Bartlett's factor).
- ``imu_offset``: time_offset_imu_s from the flow twists' body rates (the frontend's body frame)
  against the gyro, vector components aligned by one Kabsch rotation (the mount's rotation error
  turns them; norms of small noisy rates are biased). Rates carry timing only where they change:
  a flight with little angular motion gets a large sigma, which the estimators' prior then takes.
- ``twist_offset``: time_offset_twist_s of a vision-estimate log: its twist (velocity in the
  world and, scaled, the body rate) against the finite-differenced vision pose.

Signs (DESIGN.md): the IMU sample stored with stamp t was measured at t - d, so
``gyro_stored(t) = omega(t - d)``; the twist stored with stamp t describes the motion at t - d.
A log's IMU sample is the value at its stamp, held over the half-intervals around it
(``frontends.imu.ImuStream``, instants), so a true offset of 0 is found as 0 at any IMU rate
(held from its stamp on, as before, every sample stood half a period late: the offsets found
then included dt / 2, ~10 ms with one sample a 50 Hz packet, 2.5 ms at 200 Hz).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from frontends.core.geometry import so3_log

__all__ = ["LagEstimate", "estimate_lag", "imu_offset_from_frames", "twist_offset_from_frames", "recut_imu"]


@dataclass(frozen=True)
class LagEstimate:
    """lag_s with its sigma_s; n_eff: the residual's independent samples; what: the signals."""

    lag_s: float
    sigma_s: float
    n_eff: float
    what: str = ""

    def as_dict(self, window_s: float) -> dict:
        return {"offset_s": self.lag_s, "sigma_s": self.sigma_s, "window_s": float(window_s), "what": self.what}


def _interp(t, x, tq):
    return np.column_stack([np.interp(tq, t, x[:, j]) for j in range(x.shape[1])])


def _smoothed(t, x, grid, sigma_s):
    from scipy.ndimage import gaussian_filter1d
    xs = _interp(t, x, grid)
    return gaussian_filter1d(xs, sigma_s / (grid[1] - grid[0]), axis=0, mode="nearest") if sigma_s > 0 else xs


def _bartlett(r, J, max_k: int = 200) -> float:
    """1 + 2 sum_k rho_r(k) rho_J(k): the variance factor of a regression coefficient whose
    errors and regressor are both autocorrelated, summed while both stay positive."""
    rc, Jc = r - r.mean(axis=0), J - J.mean(axis=0)
    vr, vj = np.sum(rc * rc), np.sum(Jc * Jc)
    f = 1.0
    for k in range(1, min(max_k, len(r) // 4)):
        pr, pj = np.sum(rc[k:] * rc[:-k]) / vr, np.sum(Jc[k:] * Jc[:-k]) / vj
        if pr <= 0 or pj <= 0:
            break
        f += 2 * pr * pj
    return max(f, 1.0)


def estimate_lag(t_x, x, t_y, y, max_lag_s: float = 0.15, step_s: float = 0.001, smooth_s: float = 0.04,
                 grid_s: float = 0.005, what: str = "") -> LagEstimate | None:
    """Lag of y against x: ``y(t) ~ g x(t - lag) + b`` (one gain g, per-column offsets b); None
    when the signals are too short or carry no variation."""
    t_x, t_y = np.asarray(t_x, float), np.asarray(t_y, float)
    x = np.asarray(x, float).reshape(len(t_x), -1)
    y = np.asarray(y, float).reshape(len(t_y), -1)
    okx, oky = np.all(np.isfinite(x), axis=1), np.all(np.isfinite(y), axis=1)
    t_x, x, t_y, y = t_x[okx], x[okx], t_y[oky], y[oky]
    if len(t_x) < 10 or len(t_y) < 10:
        return None
    lo = max(t_x[0] + max_lag_s, t_y[0]) + 3 * smooth_s
    hi = min(t_x[-1] - max_lag_s, t_y[-1]) - 3 * smooth_s
    if hi - lo < 20 * grid_s:
        return None
    gx = np.arange(t_x[0], t_x[-1], grid_s)
    xg = _smoothed(t_x, x, gx, smooth_s)
    tq = np.arange(lo, hi, grid_s)
    yc = _smoothed(t_y, y, tq, smooth_s)
    yc = yc - yc.mean(axis=0)

    def fit(lag):
        xc = _interp(gx, xg, tq - lag)
        xc = xc - xc.mean(axis=0)
        xx = float(np.sum(xc * xc))
        g = float(np.sum(xc * yc)) / xx if xx > 0 else 0.0
        r = yc - g * xc
        return float(np.sum(r * r)), g, r

    def slope(lag, g):
        dx = (_interp(gx, xg, tq - lag - grid_s) - _interp(gx, xg, tq - lag + grid_s)) / (2 * grid_s)
        return g * (dx - dx.mean(axis=0))

    lags = np.arange(-max_lag_s, max_lag_s + 0.5 * step_s, step_s)
    lag = float(lags[int(np.argmin([fit(L)[0] for L in lags]))])
    for _ in range(8):
        _, g, r = fit(lag)
        J = slope(lag, g)
        jj = float(np.sum(J * J))
        if jj <= 0:
            return None
        step = float(np.sum(J * r)) / jj
        lag += float(np.clip(step, -step_s, step_s))
        if abs(step) < 1e-7:
            break
    _, g, r = fit(lag)
    J = slope(lag, g)
    jj = float(np.sum(J * J))
    if jj <= 0 or not abs(lag) < max_lag_s:
        return None
    n, m = r.shape
    s2 = float(np.sum(r * r)) / max(n * m - 2 - m, 1)
    f = _bartlett(r, J)
    return LagEstimate(float(lag), float(np.sqrt(s2 / jj * f)), float(n / f), what)


def _kabsch(a, b) -> np.ndarray:
    """R minimising sum |b - a R|^2 over row vectors (b ~ a R)."""
    U, _, Vt = np.linalg.svd(a.T @ b)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def held_samples(frames, field: str = "gyro"):
    """The frames' held IMU samples of ``field`` ("gyro" or "accel"): (interval starts, interval
    ends, values)."""
    t0, t1, g = [], [], []
    for f in frames:
        imu = f.imu
        if imu is None:
            continue
        t0.append(imu.t)
        t1.append(np.concatenate((imu.t[1:], [imu.t1])))   # (np.r_: 10 µs a call, every frame)
        g.append(getattr(imu, field))
    if not t0:
        return np.zeros(0), np.zeros(0), np.zeros((0, 3))
    return np.concatenate(t0), np.concatenate(t1), np.concatenate(g)


def held_stream(frames, field: str = "gyro"):
    """The frames' held IMU samples of ``field`` ("gyro" or "accel"): (midpoint times, values)
    -- a held sample is the rate averaged over its interval, so it stands at its midpoint."""
    t0, t1, g = held_samples(frames, field)
    return 0.5 * (t0 + t1), g


def imu_offset_from_frames(frames, max_lag_s: float = 0.15) -> LagEstimate | None:
    """time_offset_imu_s (the residual after the offset the frames' IMU was cut with) from the
    flow twists' body rates, stamped at their intervals' midpoints, against the gyro:
    ``omega_twist(t) = R^T gyro_frames(t + d)``, so the twist lags the gyro by -d."""
    tg, g = held_stream(frames)
    tw = [f.twist for f in frames if f.twist is not None]
    if len(tg) < 10 or len(tw) < 10:
        return None
    tt = np.array([0.5 * (w.t0 + w.t1) for w in tw])
    w = np.array([w.omega_body for w in tw])
    e = estimate_lag(tg, g, tt, w, max_lag_s)
    if e is None:
        return None
    gi = _interp(tg, g, tt - e.lag_s)
    R = _kabsch(gi, w)
    e = estimate_lag(tg, g @ R, tt, w, max_lag_s)
    return None if e is None else LagEstimate(-e.lag_s, e.sigma_s, e.n_eff, "flow-twist rates against the gyro")


def twist_offset_from_frames(frames, max_lag_s: float = 0.15, smooth_s: float = 0.06) -> LagEstimate | None:
    """time_offset_twist_s from the frames of a vision-estimate log: the twist against the
    finite-differenced pose (velocity components in the world; the body rate scaled to the
    velocity's size so both count)."""
    fr = [f for f in frames if f.tag_pose is not None and f.twist is not None]
    if len(fr) < 20:
        return None
    t = np.array([f.t for f in fr])
    T = np.array([f.tag_pose.T_world_body for f in fr])
    R, p = T[:, :3, :3], T[:, :3, 3]
    dt = np.diff(t)
    ok = dt > 1e-4
    tm = 0.5 * (t[1:] + t[:-1])[ok]
    v_fd = (np.diff(p, axis=0) / np.where(ok, dt, 1.0)[:, None])[ok]
    w_fd = (so3_log(np.einsum("nji,njk->nik", R[:-1], R[1:])) / np.where(ok, dt, 1.0)[:, None])[ok]
    v_tw = np.einsum("nij,nj->ni", R, np.array([f.twist.v_body for f in fr]))
    w_tw = np.array([f.twist.omega_body for f in fr])
    scale = np.std(v_tw) / max(np.std(w_tw), 1e-9)
    x = np.hstack([v_fd, scale * w_fd])
    y = np.hstack([v_tw, scale * w_tw])
    e = estimate_lag(tm, x, t, y, max_lag_s, smooth_s=smooth_s)
    return None if e is None else dataclasses.replace(e, what="vision twist against the differenced vision pose")


def recut_imu(frames, stream):
    """The frames with their IMU samples cut anew from ``stream`` (a ``frontends.imu.ImuStream``
    whose stamps carry the applied offset): frame k gets the samples over [t_{k-1}, t_k)."""
    out = []
    for k, f in enumerate(frames):
        imu = None
        if k > 0 and f.imu is not None:
            imu, _ = stream.between(frames[k - 1].t, f.t)
        out.append(dataclasses.replace(f, imu=imu) if imu is not f.imu else f)
    return out


def needs_startup(settings, flight) -> str:
    """Which start-up a run does before its estimators start: "imu" (image + IMU logs estimating
    time_offset_imu_s), "twist" (vision-estimate logs estimating time_offset_twist_s) or ""."""
    if not settings.startup:
        return ""
    if flight.has_imu and settings.imu_offset:
        return "imu"
    if not flight.has_imu and flight.vision is not None and settings.twist_offset:
        return "twist"
    return ""


def startup_estimate(kind: str, frames, settings) -> dict | None:
    """The start-up offset over ``frames`` (the first ``startup_s`` of the flight) as a plan's
    ``startup`` dict, or None when the signals say nothing (a hover: no rate changes)."""
    if not frames:
        return None
    est = (imu_offset_from_frames(frames, settings.max_offset_s) if kind == "imu"
           else twist_offset_from_frames(frames, settings.max_offset_s) if kind == "twist" else None)
    if est is None or not np.isfinite(est.sigma_s) or est.sigma_s <= 0:
        return None
    return est.as_dict(frames[-1].t - frames[0].t)


def recut_stream(flight, frames, shift_s: float, given_frames: bool):
    """The IMU stream the frames' samples are cut anew from, ``shift_s`` later than they were
    (its stamps moved by -shift_s): the log's own stream with the whole applied offset, or, for
    frames handed in ready-made (measurement-level simulation), a stream of their samples."""
    from frontends.imu import ImuStream
    if not given_frames and flight.has_imu:
        return ImuStream.from_flight(flight, shift_s=shift_s)
    parts = [f.imu for f in frames if f.imu is not None]
    if not parts:
        return None
    return ImuStream(np.concatenate([p.t for p in parts]) - shift_s, np.concatenate([p.gyro for p in parts]),
                     np.concatenate([p.accel for p in parts]))
