"""The offline smoother's rate fit (``calibrated.rate_function``) spans a time, not a number of
IMU samples: with the IMU at several samples a frame, the Monte Carlo of
``test_selfcal_offline.mc_flights`` still gives honest calibration sigmas.

Measured (12 flights of 10 s at 8 IMU samples a 50 Hz frame): the straight line over seven held
samples (17.5 ms there) gave the offset's mean NEES 3.03 (99 % interval [0.26, 2.36]; rms error
0.36 ms against sigmas of 0.21 ms) and the mount's 4.96; the parabola over +-140 ms gives 1.10
and 4.88 (rms 0.29 ms, sigmas 0.27 ms)."""
import pytest

from tests.flights.test_selfcal_offline import assert_honest, mc_flights


@pytest.mark.slow
def test_monte_carlo_sigmas_are_honest_at_eight_imu_samples_a_frame():
    """12 flights of 10 s, random mount errors (<= 2 deg, <= 1 cm) and offsets (+-30 ms), the IMU
    at 8 samples a frame: the mean NEES of the offline smoother's offset (1 dof) and mount (6 dof)
    inside their 99 % chi-square intervals for 12 samples."""
    assert_honest(mc_flights(12, 10.0, imu_per_frame=8))
