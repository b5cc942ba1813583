"""Smooth, physical trajectories: the truth of synthetic flights and of the estimator tests.

A trajectory gives position and its first two derivatives analytically (or from splines), and a
quadrotor-like attitude: the body z axis along the thrust ``a + g e3`` and a yaw profile, so
roll and pitch follow the acceleration as on a real vehicle. Angular rates come from a central
difference of the attitude with a 1e-5 s step (error ~1e-10 rad/s).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import make_smoothing_spline

from frontends.core.errors import FlightError
from frontends.core.geometry import euler_to_R, so3_log

GRAVITY = 9.81


@dataclass(frozen=True, eq=False)
class TrajectorySample:
    """Truth at times t: p_world_body, v_world, a_world (N, 3); R_world_body (N, 3, 3);
    omega_body (N, 3) rad/s; accel_body (N, 3): the specific force an ideal IMU reads."""

    t: np.ndarray
    p_world_body: np.ndarray
    v_world: np.ndarray
    a_world: np.ndarray
    R_world_body: np.ndarray
    omega_body: np.ndarray
    accel_body: np.ndarray


class Trajectory:
    """``pos_fn(t) -> (p, v, a)`` (each (N, 3)) and ``yaw_fn(t) -> yaw`` (N,), or, for replays,
    ``rot_fn(t) -> R`` (N, 3, 3) directly."""

    def __init__(self, name: str, duration: float, pos_fn, yaw_fn=None, rot_fn=None, gravity: float = GRAVITY):
        self.name, self.duration, self.gravity = name, float(duration), gravity
        self._pos, self._yaw, self._rot = pos_fn, yaw_fn, rot_fn

    def R_world_body(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self._rot is not None:
            return self._rot(t)
        _, _, a = self._pos(t)
        z_b = a + np.array([0.0, 0.0, self.gravity])
        z_b /= np.linalg.norm(z_b, axis=1, keepdims=True)
        yaw = self._yaw(t)
        x_c = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
        x_b = np.cross(y_b, z_b)
        return np.stack([x_b, y_b, z_b], axis=2)

    def sample(self, t) -> TrajectorySample:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        p, v, a = self._pos(t)
        R = self.R_world_body(t)
        h = 1e-5
        R_m, R_p = self.R_world_body(t - h), self.R_world_body(t + h)
        omega_body = so3_log(np.einsum("nji,njk->nik", R_m, R_p)) / (2 * h)
        f_world = a + np.array([0.0, 0.0, self.gravity])
        accel_body = np.einsum("nji,nj->ni", R, f_world)
        return TrajectorySample(t, p, v, a, R, omega_body, accel_body)


def _sinusoids(centre, amp, omega, phase):
    """p_i(t) = c_i + A_i sin(w_i t + phi_i), with exact derivatives."""
    centre, amp, omega, phase = (np.asarray(x, dtype=float) for x in (centre, amp, omega, phase))

    def f(t):
        arg = np.outer(t, omega) + phase
        return centre + amp * np.sin(arg), amp * omega * np.cos(arg), -amp * omega**2 * np.sin(arg)

    return f


def _ramp(duration, t_ramp=2.0):
    """Smooth 0 -> 1 blend over the first t_ramp seconds, so flights start from rest.

    C4 (s' = 630 x^4 (1-x)^4): the attitude follows the acceleration, so the body rate depends on
    the jerk and the angular acceleration on the snap; a C2 blend made the body rate jump by
    ~0.7 rad/s at t_ramp (a step the gyro would see), C4 keeps rate and its derivative continuous.
    """
    def s(t):
        x = np.clip(np.asarray(t) / t_ramp, 0, 1)
        val = x**5 * (126 - 420 * x + 540 * x**2 - 315 * x**3 + 70 * x**4)
        d1 = 630 * x**4 * (1 - x) ** 4 / t_ramp
        d2 = 2520 * x**3 * (1 - x) ** 3 * (1 - 2 * x) / t_ramp**2
        return val, d1, d2
    return s


def _blend(base, moving, t_ramp=2.0):
    """Start at base's position at rest and blend smoothly into ``moving``."""
    s = _ramp(None, t_ramp)

    def f(t):
        p0, v0, a0 = base(t)
        p1, v1, a1 = moving(t)
        w, dw, ddw = (x[:, None] for x in s(t))
        d, dd, ddd = p1 - p0, v1 - v0, a1 - a0
        return p0 + w * d, v0 + w * dd + dw * d, a0 + w * ddd + 2 * dw * dd + ddw * d
    return f


MAT_CENTRE = (1.75, 1.32)


def hover(duration=20.0, height=1.0, centre=MAT_CENTRE, sway=0.02, yaw0=0.3) -> Trajectory:
    pos = _sinusoids([centre[0], centre[1], height], [sway, sway, sway / 2], [0.7, 0.9, 1.1], [0, 0, 0])
    return Trajectory("hover", duration, pos, yaw_fn=lambda t: yaw0 + 0.05 * np.sin(0.5 * t))


def figure_eight(duration=25.0, height=1.0, size=(0.9, 0.6), period=10.0, centre=MAT_CENTRE, yaw_rate=0.0) -> Trajectory:
    w = 2 * np.pi / period
    moving = _sinusoids([centre[0], centre[1], height], [size[0], size[1], 0.1 * height], [w, 2 * w, w], [0, 0, np.pi / 2])
    base = _sinusoids([centre[0], centre[1], height], [0, 0, 0.1 * height], [w, 2 * w, w], [0, 0, np.pi / 2])
    return Trajectory("figure8", duration, _blend(base, moving), yaw_fn=lambda t: 0.2 * np.sin(0.3 * t) + yaw_rate * t)


def lawnmower(duration=40.0, height=1.2, width=2.2, span=1.6, sweep_period=8.0, centre=MAT_CENTRE) -> Trajectory:
    """Back-and-forth sweeps along x, stepping across y (``span`` m over the flight), fastest at
    the turns so the passes stay parallel."""
    w = np.pi / sweep_period  # one pass (half a cosine period) per sweep_period
    A = width / 2
    n_passes = max(duration / sweep_period, 1.0)
    k = span / (np.pi * n_passes)
    y0 = centre[1] - span / 2

    def moving(t):
        t = np.asarray(t, float)
        wt = w * t
        x, vx, ax = centre[0] + A * np.cos(wt), -A * w * np.sin(wt), -A * w**2 * np.cos(wt)
        y, vy, ay = y0 + k * (wt + np.sin(2 * wt) / 2), k * w * (1 + np.cos(2 * wt)), -2 * k * w**2 * np.sin(2 * wt)
        return np.column_stack([x, y, 0 * t]), np.column_stack([vx, vy, 0 * t]), np.column_stack([ax, ay, 0 * t])

    def base(t):
        t = np.asarray(t, float)
        return np.tile([centre[0] + A, y0, 0.0], (len(t), 1)), np.zeros((len(t), 3)), np.zeros((len(t), 3))

    bob = _sinusoids([0, 0, height], [0, 0, 0.05], [1, 1, 0.4], [0, 0, 0])

    def pos(t):
        return tuple(m + b for m, b in zip(_blend(base, moving)(t), bob(t)))

    return Trajectory("lawnmower", duration, pos, yaw_fn=lambda t: 0.1 * np.sin(0.2 * t))


def fast_yaw(duration=20.0, height=1.0, centre=MAT_CENTRE, yaw_rate=1.5) -> Trajectory:
    """Hover with a fast, smoothly started yaw rotation (rad/s)."""
    pos = _sinusoids([centre[0], centre[1], height], [0.1, 0.1, 0.03], [0.5, 0.7, 0.9], [0, 0, 0])
    t_r = 2.0

    def yaw(t):
        t = np.asarray(t, float)
        x = np.clip(t / t_r, 0, 1)
        # integral of the C2 ramp times yaw_rate: smooth start from rest
        ramp_int = np.where(t < t_r, t_r * (x**4 * (2.5 - 3 * x + x**2)), t - t_r / 2)
        return yaw_rate * ramp_int

    return Trajectory("fast_yaw", duration, pos, yaw_fn=yaw)


def replay(path, lam: float | None = None) -> Trajectory:
    """A recorded trajectory file: whitespace/comma separated columns ``t x y z roll pitch yaw``
    (rad, ZYX). Positions and unwrapped angles are smoothed with smoothing splines (``lam`` =
    scipy's penalty; None chooses it by generalised cross-validation) so derivatives are physical."""
    path = Path(path)
    try:
        raw = np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, comments=("#", "%"), ndmin=2)
    except (OSError, ValueError) as e:
        raise FlightError(f"{path}: cannot read trajectory file: {e}") from None
    if raw.shape[1] != 7 or raw.shape[0] < 6:
        raise FlightError(f"{path}: trajectory file needs 7 columns (t x y z roll pitch yaw) and >= 6 rows, got {raw.shape}")
    if not np.all(np.isfinite(raw)):
        row = int(np.flatnonzero(~np.all(np.isfinite(raw), axis=1))[0])
        raise FlightError(f"{path}: row {row}: not finite")
    order = np.argsort(raw[:, 0], kind="stable")
    raw = raw[order]
    keep = np.concatenate([[True], np.diff(raw[:, 0]) > 0])
    raw = raw[keep]
    t = raw[:, 0] - raw[0, 0]
    pos = [make_smoothing_spline(t, raw[:, i], lam=lam) for i in (1, 2, 3)]
    ang = np.unwrap(raw[:, 4:7], axis=0)
    rot = [make_smoothing_spline(t, ang[:, i], lam=lam) for i in range(3)]
    d1 = [s.derivative(1) for s in pos]
    d2 = [s.derivative(2) for s in pos]

    def pos_fn(tt):
        tt = np.clip(tt, 0, t[-1])
        return (np.column_stack([s(tt) for s in pos]), np.column_stack([s(tt) for s in d1]),
                np.column_stack([s(tt) for s in d2]))

    def rot_fn(tt):
        tt = np.clip(tt, 0, t[-1])
        return euler_to_R(np.column_stack([s(tt) for s in rot]))

    return Trajectory(f"replay:{path.name}", float(t[-1]), pos_fn, rot_fn=rot_fn)


PRESETS = {"hover": hover, "figure8": figure_eight, "lawnmower": lawnmower, "fast_yaw": fast_yaw}


def make(name: str, duration: float | None = None, height: float | None = None, **kw) -> Trajectory:
    if name not in PRESETS:
        raise FlightError(f"trajectory: unknown preset {name!r} (choose from {', '.join(PRESETS)}, or a replay file)")
    if duration is not None:
        kw["duration"] = duration
    if height is not None:
        kw["height"] = height
    return PRESETS[name](**kw)
