"""Self-calibration online (issue 14) on the same 30 s simulated flights as
tests/flights/test_selfcal_offline.py (tag pose 2 mm / 0.002 rad, twist 0.01): with
[selfcal] startup_mount (off by default: README) the online estimators start from the mount the
offline smoother finds over the start-up window (5 s) and apply it as a constant correction
(calibration.corrected); the EKF estimates the time offset in its augmented state (the mount
too with [selfcal] ekf_mount, off by default).

Measured on seed 1 (errors A / B; ratios to the same flight without errors, calibration off):
- the start-up window's mount 0.05 / 0.08 deg, 1.4 / 3.0 mm (mount NEES 0.8 / 2.1);
- EKF: offset 0.09 / 0.01 ms; position 1.8x / 3.9x, rotation 1.4x / 1.6x; NEES 4.6 / 6.0 (9 dof;
  the pose's alone 1.5 / 2.7 of 6) against 3182 / 2535 uncalibrated -- 19 / 59 before the
  trajectory's covariance carried the window mount's (calibration.corrected: a consider parameter;
  the window's mount errors themselves had NEES 0.8 / 2.1 of 6: smaller than their sigmas here);
- online smoother: position 1.8x / 3.9x, rotation 1.5x / 1.8x; NEES 3.8 / 5.2 (22 / 69 before)."""
import numpy as np
import pytest
from test_selfcal_offline import ERRORS, _config, _flight, _run

pytestmark = pytest.mark.slow
NAMES = ("ekf", "smoother_online")


@pytest.fixture(scope="module")
def runs():
    sim0, _ = _flight(np.zeros(6), 0.0)
    _, clean = _run(sim0, _config(on=False), NAMES)
    out = {}
    for case in ("A", "B"):
        dm, d = ERRORS[case]
        sim, T_true = _flight(dm, d)
        _, off = _run(sim, _config(on=False), NAMES)
        res, on = _run(sim, _config(on=True, startup_mount=True), NAMES)
        out[case] = (res, on, off, T_true, d)
    return clean, out


def _case(runs, case, name):
    """(the error-free flight's metrics, the run, its metrics with and without calibration,
    the calibration errors of estimator ``name``) of flight ``case``."""
    clean, out = runs
    res, on, off, T_true, d = out[case]
    return clean, res, on, off, res.calibration["estimates"][name].errors_to(T_true, imu_true=d)


@pytest.mark.parametrize("case", ["A", "B"])
def test_ekf_estimates_the_calibration_online(runs, case):
    _, res, on, off, err = _case(runs, case, "ekf")
    assert np.max(np.abs(err["rotation_deg"])) < 0.2
    assert np.max(np.abs(err["translation_m"])) < 0.003
    assert abs(err["time_offset_imu_s"]) < 0.001
    assert on["ekf"]["nees_mean"] < 0.05 * off["ekf"]["nees_mean"]          # thousands -> a few
    assert 9 / 3 < on["ekf"]["nees_mean"] < 2 * 9                          # 9 dof: within the 2x, not vacuous
    assert on["ekf"]["rotation_rmse_deg"] < 0.3 * off["ekf"]["rotation_rmse_deg"]
    assert on["ekf"]["position_rmse_m"] < 0.5 * off["ekf"]["position_rmse_m"]
    # the history: one entry a frame, the last one the reported estimate
    t, v, s = res.calibration["histories"]["ekf"].arrays()
    assert len(t) == len(res.frames) and np.all(np.isfinite(v[-1])) and np.all(s[-1] > 0)


@pytest.mark.parametrize("case", ["A", "B"])
def test_online_smoother_uses_the_start_up_window_mount(runs, case):
    clean, res, on, off, err = _case(runs, case, "smoother_online")
    assert np.max(np.abs(err["rotation_deg"])) < 0.15
    assert err["mount_nees"] < 3 * 6                                       # its sigma says so
    assert 9 / 3 < on["smoother_online"]["nees_mean"] < 2 * 9              # the window mount's sigma carried
    assert on["smoother_online"]["rotation_rmse_deg"] < 2.0 * clean["smoother_online"]["rotation_rmse_deg"]
    assert on["smoother_online"]["rotation_rmse_deg"] < 0.1 * off["smoother_online"]["rotation_rmse_deg"]
    assert on["smoother_online"]["position_rmse_m"] < 0.5 * off["smoother_online"]["position_rmse_m"]


def test_ekf_with_the_mount_in_its_state():
    """[selfcal] ekf_mount: the mount in the EKF's augmented state (OpenVINS style) on flight A
    (measured: mount 0.07 deg, 0.9 mm, offset 0.13 ms; position 3.2x, rotation 2.0x; NEES 8.2:
    tests/flights/test_selfcal_ekf_mount.py)."""
    dm, d = ERRORS["A"]
    sim, T_true = _flight(dm, d)
    _, off = _run(sim, _config(on=False), ("ekf",))
    res, on = _run(sim, _config(on=True, ekf_mount=True), ("ekf",))
    est = res.calibration["estimates"]["ekf"]
    err = est.errors_to(T_true, imu_true=d)
    assert np.max(np.abs(err["rotation_deg"])) < 0.15
    assert np.max(np.abs(err["translation_m"])) < 0.003
    assert abs(err["time_offset_imu_s"]) < 0.001
    assert on["ekf"]["nees_mean"] < 0.02 * off["ekf"]["nees_mean"]
    assert on["ekf"]["rotation_rmse_deg"] < 0.3 * off["ekf"]["rotation_rmse_deg"]
