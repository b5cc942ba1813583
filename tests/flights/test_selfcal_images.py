"""Self-calibration (issue 14) at image level: a 20 s figure-eight rendered at 25 Hz with its IMU at
200 Hz on its own clock (the EuRoC / bag case: the mount is estimated by default there), simulated
with a camera mounted 1.5 / -1 / 1 deg and 6 / -5 / 5 mm away from the written calibration and the
IMU 20 ms late (``simulate`` with the true calibration, the run given the written one), against
the same flight simulated with the written calibration.

Measured (seed 5): the offline smoother's mount to 0.045 deg / 2.1 mm, its offset to 0.15 ms; with
the errors and calibration on, position / rotation 2.2x / 1.4x the error-free flight (offline),
1.8x / 1.5x (online smoother), 1.9x / 1.3x (EKF) -- the mount's remaining sigma (2 mm) against
error-free errors of 1-2 mm: README, self-calibration --, NEES 6.6 / 7.1 / 11.3 against 1.4e5-3.5e5
uncalibrated; on the error-free flight calibration on gives 1.0x the errors (EKF 0.87x)."""
import dataclasses

import numpy as np
import pytest

from frontends.core.calib import Calibration
from frontends.core.geometry import se3_exp_batch
from frontends.sim import trajectory as tr
from frontends.sim.simulate import SimOptions, simulate
from graph.config import Config
from graph.evaluation.metrics import metrics
from graph.runner import run

pytestmark = pytest.mark.slow
NAMES = ("ekf", "smoother_online", "smoother")
GIVEN = Calibration.default()
TRUE = dataclasses.replace(GIVEN, T_body_cam=GIVEN.T_body_cam @ se3_exp_batch(
    np.r_[np.radians([1.5, -1.0, 1.0]), 0.006, -0.005, 0.005]), time_offset_imu_s=0.02)


def _config(on: bool) -> Config:
    c = Config()
    return dataclasses.replace(c, selfcal=dataclasses.replace(c.selfcal, mount=on, imu_offset=on))


@pytest.fixture(scope="module")
def runs():
    traj = tr.make("figure8", duration=20.0, period=5.0, yaw_rate=0.3)
    opts = SimOptions(rate_hz=25.0, imu_rate_hz=200.0, jitter=False, seed=5)
    clean = simulate(traj, GIVEN, opts)
    wrong = dataclasses.replace(simulate(traj, TRUE, opts), calib=GIVEN)      # the log says GIVEN
    out = {}
    for label, fl in (("clean", clean), ("wrong", wrong)):
        for on in (False, True):
            r = run(fl, _config(on), estimators=list(NAMES))
            out[label, on] = (r, {n: metrics(e, fl.truth.at(e.t)) for n, e in r.estimates.items()})
    return out


def test_the_offline_smoother_recovers_the_mount_and_the_offset_from_images(runs):
    r, _ = runs["wrong", True]
    est = r.calibration["estimates"]["smoother"]
    err = est.errors_to(TRUE.T_body_cam, imu_true=TRUE.time_offset_imu_s)
    assert np.max(np.abs(err["rotation_deg"])) < 0.1
    assert np.max(np.abs(err["translation_m"])) < 0.005
    assert abs(err["time_offset_imu_s"]) < 0.002
    assert err["mount_nees"] < 3 * 6
    assert est.applied["rotation"] and est.applied["translation"]


@pytest.mark.parametrize("name", NAMES)
def test_every_estimator_is_consistent_and_much_better_with_calibration(runs, name):
    off, on = runs["wrong", False][1][name], runs["wrong", True][1][name]
    assert on["nees_mean"] < 2 * 9
    assert off["nees_mean"] > 100 * on["nees_mean"]
    assert on["position_rmse_m"] < 0.4 * off["position_rmse_m"]
    assert on["rotation_rmse_deg"] < 0.1 * off["rotation_rmse_deg"]
    # what is left: the mount's remaining error, about its sigma (2 mm, 0.04 deg) on top of the
    # error-free flight's
    clean = runs["clean", False][1][name]
    assert on["position_rmse_m"] < clean["position_rmse_m"] + 0.003
    assert on["rotation_rmse_deg"] < clean["rotation_rmse_deg"] + 0.1


@pytest.mark.parametrize("name", NAMES)
def test_an_error_free_image_flight_is_no_worse_with_calibration_on(runs, name):
    off, on = runs["clean", False][1][name], runs["clean", True][1][name]
    assert on["position_rmse_m"] <= 1.1 * off["position_rmse_m"]
    assert on["rotation_rmse_deg"] <= 1.1 * off["rotation_rmse_deg"]
