"""An IMU at its own rate beside the camera (what EuRoC folders and ROS bags carry): hundreds of Hz
on its own clock, sampled from the same trajectory as the camera frames.

    gyro(t_i)  = omega_body(t_i - d) + b_g(t_i) + n_g,   n_g ~ N(0, sigma_g^2 / dt)
    accel(t_i) = f_body(t_i - d)     + b_a(t_i) + n_a,   n_a ~ N(0, sigma_a^2 / dt)

with the continuous densities of ``ImuNoise`` (per-sample sigma = density / sqrt(dt) for the
nominal period dt, the simulator's and Kalibr's convention), biases a random walk with increments
``N(0, walk^2 dt_i)`` over the actual gaps, and d = the calibration's ``time_offset_imu_s`` (the
sample stamped t_i was measured at t_i - d). Samples are instantaneous values, which the
estimators hold over the half-intervals around their stamps (``frontends.imu.ImuStream`` with
instants: the midpoint rule, no lag; held from the stamp on instead, they would stand dt / 2 late
and the offset estimators would find d + dt / 2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from frontends.config import ImuNoise
from frontends.core.errors import FlightError

__all__ = ["ImuSim", "imu_times", "simulate_imu"]

MAX_IMU_RATE_HZ = 10000.0


@dataclass(frozen=True, eq=False)
class ImuSim:
    """t (M,) s; gyro, accel (M, 3); the true biases at each sample (M, 3); per-sample sigmas."""

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    bias_gyro: np.ndarray      # rad/s
    bias_accel: np.ndarray     # m/s²
    sigma_gyro: float          # per-sample white-noise sigma (rad/s)
    sigma_accel: float         # per-sample white-noise sigma (m/s²)


def imu_times(t0: float, t1: float, rate_hz: float) -> np.ndarray:
    """Stamps from t0 at rate_hz, covering [t0, t1] (one sample at or after t1)."""
    if not 0 < rate_hz <= MAX_IMU_RATE_HZ:
        raise FlightError(f"simulate: imu_rate_hz must be in (0, {MAX_IMU_RATE_HZ:g}], got {rate_hz}")
    n = int(np.ceil((t1 - t0) * rate_hz - 1e-9)) + 1
    return t0 + np.arange(n) / rate_hz


def simulate_imu(traj, t, noise: ImuNoise, gyro_bias0, accel_bias0, rng: np.random.Generator,
                 time_offset_imu_s: float = 0.0) -> ImuSim:
    """IMU samples stamped ``t`` (see the module docstring). The trajectory must cover t - d."""
    t = np.asarray(t, float).ravel()
    dt_nom = float(np.median(np.diff(t))) if t.size > 1 else 0.005
    smp = traj.sample(np.clip(t - time_offset_imu_s, 0.0, None))
    dts = np.diff(t, prepend=t[0] - dt_nom)
    walk = rng.standard_normal((2, t.size, 3)) * np.sqrt(dts)[None, :, None]
    walk[:, 0] = 0.0
    bg = np.asarray(gyro_bias0, float) + noise.gyro_bias_walk * np.cumsum(walk[0], axis=0)
    ba = np.asarray(accel_bias0, float) + noise.accel_bias_walk * np.cumsum(walk[1], axis=0)
    sg, sa = noise.gyro_sigma / np.sqrt(dt_nom), noise.accel_sigma / np.sqrt(dt_nom)
    white = rng.standard_normal((2, t.size, 3))
    return ImuSim(t, smp.omega_body + bg + sg * white[0], smp.accel_body + ba + sa * white[1], bg, ba,
                  float(sg), float(sa))
