"""The IMU's sample time convention against the estimated time offset (issue 14): a log's IMU
sample stamped t is the rate at t (DESIGN.md: measured at t - d), which the simulator writes; the
pipeline holds it over the half-intervals around its stamp (``frontends.imu.ImuStream``,
instants). Held from its stamp to the next sample instead, every sample stood half a period late
and both estimators found time_offset_imu_s = dt / 2 on flights whose true offset is 0 (measured:
10.45 / 5.00 / 2.50 / 1.25 ms at one sample a 50 Hz packet / 100 / 200 / 400 Hz on a noiseless
25 s figure-eight).

Noiseless image-less flights (tag corners without pixel noise, IMU noise densities 1e-9, the
estimators' default noise models), 10 s figure-eights, no start-up estimate (no flow twist): the
offline smoother's offset to 0.1 ms of the truth -- the issue's noiseless bound; measured
<= 0.025 ms with a true offset of 0 and <= 0.05 ms with +15 / -20 ms at 100-400 Hz (the offset's
sigma there is 0.58 ms) -- and the EKF's to 0.1 ms with a true offset of 0 (measured <= 0.034
ms). With a nonzero true offset and no start-up the EKF's first-order model errs by 0.1-0.6 ms
at 400-100 Hz (1.8 ms at one sample a packet), hence not asserted here."""
import dataclasses

import pytest

from frontends.config import ImuNoise
from frontends.core.calib import Calibration
from frontends.core.flight import ImuData
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.trajectory_spec import parse_trajectory
from graph.config import Config
from graph.runner import run

NOISELESS = dict(pixel_noise_px=0.0, rpy_noise_rad=0.0,
                 imu_noise=ImuNoise(gyro_sigma=1e-9, accel_sigma=1e-9, gyro_bias_walk=1e-9, accel_bias_walk=1e-9))


def _offsets(rate_hz: float, d: float, duration: float = 10.0, seed: int = 3) -> dict:
    """{estimator: (estimated time_offset_imu_s - d, its sigma)} on a noiseless flight whose IMU
    sample stamped t was measured at t - d (the simulator's stamps moved by +d)."""
    fl = simulate(parse_trajectory("figure8", duration=duration), Calibration.default(),
                  SimOptions(seed=seed, images=False, imu_rate_hz=rate_hz, **NOISELESS))
    if d:
        fl = dataclasses.replace(fl, imu=ImuData(fl.imu.t + d, fl.imu.gyro, fl.imu.accel))
    res = run(fl, Config(), estimators=["smoother", "ekf"])
    est = res.calibration["estimates"]
    return {n: (e.time_offset_imu_s - d, e.sigma()["time_offset_imu_s"]) for n, e in est.items()}


@pytest.mark.slow
@pytest.mark.parametrize("rate_hz", [0.0, 100.0, 200.0, 400.0])
def test_true_offset_zero_is_found_zero_at_any_imu_rate(rate_hz):
    """rate 0: one sample a packet (its stamp the packet's); else the IMU at its own rate and
    clock. Before the fix (samples held from their stamps on): the smoother found 11.5 / 5.0 /
    2.5 / 1.25 ms, 2-20 sigma."""
    out = _offsets(rate_hz, 0.0)
    for name in ("smoother", "ekf"):
        err, sigma = out[name]
        assert abs(err) < 1e-4, (name, err)
        assert sigma < 1e-3, (name, sigma)


@pytest.mark.slow
@pytest.mark.parametrize("rate_hz,d", [(100.0, -0.020), (200.0, 0.015), (400.0, 0.015)])
def test_known_offset_is_recovered_by_the_offline_smoother(rate_hz, d):
    err, _ = _offsets(rate_hz, d)["smoother"]
    assert abs(err) < 1e-4, err
