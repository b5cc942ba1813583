"""The EKF's calibration states ([selfcal] ekf_mount: the mount T0 Exp(m) and the IMU-offset
residual in its augmented state) on the measurement-level flights of test_selfcal_offline.py.

Two causes of its inconsistency, each with the test that failed before its fix:

- a seeded plan (the start-up window's mount as the prior, [selfcal] online_window_s) had the
  mount's excitation measured against the seed's own sigmas: the EKF, starting from them, found
  the mount unexcited for 1.4 s and handed out states conditioned on the given mount, 2 deg off
  (flight A: NEES 83 over the first 2 s, rotation 6.5x the error-free flight; plan.excitation);
- with several IMU samples a frame the twist's rows took the last hold's acceleration -- one
  sample's white noise, sqrt(samples a frame) times a frame-long sample's -- into the offset's
  column and into the prediction it regresses on (errors in variables): over 12 flights at 8
  samples a frame the offset's mean NEES was 26.2 (1 dof) and the mount's 12.1 (6 dof); the mean
  over the frame, (v_k - v_{k-1}) / dt (CalibEkf._propagate), gives 1.31 and 6.16."""
import numpy as np
import pytest
from test_selfcal_offline import CAL, ERRORS, _config, _flight, _run

from graph.evaluation.errors import errors
from graph.evaluation.stats import chi2_interval

pytestmark = pytest.mark.slow


def test_ekf_mount_is_consistent_from_the_first_frame_on_flight_a():
    """Flight A (30 s, mount 1.5/-1/1 deg, 6/-5/5 mm, +25 ms), the mount in the EKF's state and
    seeded by the start-up window: NEES within 2x its dof over the flight and over its first 2 s
    (measured 9.2 and 8.4; 13.4 and 83 before); rotation within 2.5x and position within 3.5x
    of the error-free flight with calibration off (measured 2.1x, 3.2x; 6.5x, 3.2x before:
    the position pays the mount translation's own sigma, 2 mm per axis after 30 s, as the
    offline smoother's 2.2x does)."""
    sim0, _ = _flight(np.zeros(6), 0.0)
    _, clean = _run(sim0, _config(on=False), ("ekf",))
    dm, d = ERRORS["A"]
    sim, _ = _flight(dm, d)
    res, on = _run(sim, _config(ekf_mount=True), ("ekf",))
    est = res.estimates["ekf"]
    nees = errors(est, sim.flight().truth.at(est.t)).nees
    first = est.t < est.t[0] + 2.0
    assert on["ekf"]["nees_mean"] < 2 * 9
    assert np.nanmean(nees[first]) < 2 * 9
    assert on["ekf"]["rotation_rmse_deg"] < 2.5 * clean["ekf"]["rotation_rmse_deg"]
    assert on["ekf"]["position_rmse_m"] < 3.5 * clean["ekf"]["position_rmse_m"]


def test_ekf_offset_is_honest_with_several_imu_samples_a_frame():
    """The error-free 30 s flight with 8 IMU samples a frame, the offset alone in the EKF's state:
    its error within 3 sigma (measured 0.31 ms, 1.8 sigma; 2.3 ms, 14.7 sigma before)."""
    sim, _ = _flight(np.zeros(6), 0.0, imu_per_frame=8)
    res, _ = _run(sim, _config(), ("ekf",))
    err = res.calibration["estimates"]["ekf"].errors_to(CAL.T_body_cam, imu_true=0.0)
    assert err["time_offset_imu_nees"] < 9.0


def test_monte_carlo_ekf_calibration_sigmas_are_honest_with_a_fast_imu():
    """12 flights of 10 s at 8 IMU samples a frame, random mount errors (0.5-2 deg, 2-10 mm) and
    offsets (+-30 ms), the mount in the EKF's state: the mean NEES of its mount (6 dof) and of
    its offset (1 dof) inside their 99 % chi-square intervals for 12 samples (measured 6.16 and
    1.31; 12.1 and 26.2 before)."""
    rng = np.random.default_rng(100)
    mount, offset = [], []
    for k in range(12):
        rot = rng.normal(size=3)
        rot *= np.radians(rng.uniform(0.5, 2.0)) / np.linalg.norm(rot)
        pos = rng.normal(size=3)
        pos *= rng.uniform(0.002, 0.01) / np.linalg.norm(pos)
        d = float(rng.uniform(-0.03, 0.03))
        sim, T_true = _flight(np.r_[rot, pos], d, duration=10.0, seed=100 + k, period=float(rng.uniform(4.0, 6.0)),
                              yaw_rate=float(rng.uniform(0.2, 0.5)), imu_per_frame=8)
        res, _ = _run(sim, _config(ekf_mount=True), ("ekf",))
        err = res.calibration["estimates"]["ekf"].errors_to(T_true, imu_true=d)
        mount.append(err["mount_nees"])
        offset.append(err["time_offset_imu_nees"])
    lo6, hi6 = chi2_interval(6, len(mount), 0.99)
    lo1, hi1 = chi2_interval(1, len(offset), 0.99)
    assert lo6 <= np.mean(mount) <= hi6, (np.mean(mount), lo6, hi6)
    assert lo1 <= np.mean(offset) <= hi1, (np.mean(offset), lo1, hi1)
