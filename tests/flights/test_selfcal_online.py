"""Self-calibration online (issue 14) on the same 30 s simulated flights as
tests/flights/test_selfcal_offline.py (tag pose 2 mm / 0.002 rad, twist 0.01): the online
smoother estimates the mount as the flight goes (smoother.windowcal: seeded by the offline
smoother over the start-up window, refined by a window solve every [selfcal] online_window_s);
with [selfcal] startup_mount (off by default: README) the EKF starts from the start-up window's
mount and applies it as a constant correction (calibration.corrected); the EKF estimates the time
offset in its augmented state (the mount too with [selfcal] ekf_mount, off by default).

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
def test_online_smoother_estimates_the_mount_as_the_flight_goes(runs, case):
    """The online smoother's mount (smoother.windowcal: the start-up window's seed, then a window
    solve every 5 s fused with it): at the last frame within the issue's bounds for the offline
    smoother (0.1 deg, 5 mm, 2 ms) and its sigma honest; its sigmas never growing as the windows
    add up (the seed's first 5 s, with the figure-eight's start, told more than any later window:
    translation 2.3-3.3 mm against 4.4-7.5 mm);
    the trajectory's errors what the mount's own reported uncertainty explains over the flight
    (error^2 <= the error-free flight's + 2 x the mean trace of the mount's covariance then);
    NEES within 2x its dof (measured, A / B: mount 0.07 / 0.06 deg, 2.8 / 2.3 mm, offset 0.34 /
    0.28 ms, mount NEES 5.0 / 4.3; position 2.3x / 3.2x, rotation 2.0x / 1.8x; NEES 7.1 / 6.5)."""
    clean, res, on, off, err = _case(runs, case, "smoother_online")
    name = "smoother_online"
    assert np.max(np.abs(err["rotation_deg"])) < 0.1
    assert np.max(np.abs(err["translation_m"])) < 0.005
    assert abs(err["time_offset_imu_s"]) < 0.002
    assert err["mount_nees"] < 3 * 6                                       # its sigma says so
    assert 9 / 3 < on[name]["nees_mean"] < 2 * 9
    t, v, s = res.calibration["histories"][name].arrays()
    assert len(t) == len(res.frames)
    est = res.calibration["estimates"][name]
    np.testing.assert_allclose(s[-1, :3], np.radians(est.sigma()["rotation_deg"]), rtol=1e-9)
    assert np.all(np.diff(s[:, :7], axis=0) <= 1e-12)                     # information only adds up...
    assert np.all(s[-1, :7] < 0.95 * s[0, :7])                              # ...and the windows added some
    m_rot = np.mean(np.sum(s[:, :3] ** 2, axis=1))
    m_pos = np.mean(np.sum(s[:, 3:6] ** 2, axis=1))
    assert np.radians(on[name]["rotation_rmse_deg"]) ** 2 < np.radians(clean[name]["rotation_rmse_deg"]) ** 2 + 2 * m_rot
    assert on[name]["position_rmse_m"] ** 2 < clean[name]["position_rmse_m"] ** 2 + 2 * m_pos
    assert on[name]["rotation_rmse_deg"] < 0.1 * off[name]["rotation_rmse_deg"]
    assert on[name]["position_rmse_m"] < 0.5 * off[name]["position_rmse_m"]


@pytest.mark.parametrize("name", ["smoother_online", "smoother_fixed_lag"])
def test_online_mount_switched_on_late_restarts_the_smoother_without_a_transient(name):
    """A flight whose start-up window (0.5 s here) says nothing of the mount: the first window
    solve (5.5 s) switches the correction on and iSAM2 restarts around its newest state
    (``Smoother.restart``), so the half second after the switch is already near the settled
    error, not a transient of the two corrections meeting in one graph (measured on flight B:
    5.5 mm in the half second after the switch against 3.9 mm settled; 9.0 mm without the
    restart: 2.3x; the fixed-lag smoother 5.4 against 9.2 mm)."""
    dm, d = ERRORS["B"]
    sim, _ = _flight(dm, d)
    res, on = _run(sim, _config(on=True, startup_s=0.5), (name,))
    e = res.estimates[name]
    truth = sim.flight().truth.at(e.t)
    err = np.linalg.norm(e.p_world_body - truth.p_world_body, axis=1)
    t, v, s = res.calibration["histories"][name].arrays()
    t_on = t[np.flatnonzero(np.any(np.diff(v, axis=0) != 0, axis=1))[0] + 1]
    rms = lambda a, b: float(np.sqrt(np.mean(err[(e.t >= a) & (e.t < b)] ** 2)))
    assert 5.0 < t_on < 6.0
    assert rms(0.0, 5.0) > 0.006                                            # before: the 9 mm mount error
    assert rms(t_on, t_on + 0.5) < 1.75 * rms(t_on + 2.0, t_on + 5.0)


def test_ekf_with_the_mount_in_its_state():
    """[selfcal] ekf_mount: the mount in the EKF's augmented state (OpenVINS style) on flight A
    recovers the calibration (measured: mount 0.08 deg, 0.9 mm, offset 0.13 ms; NEES 9.2; its
    consistency and error ratios are held in tests/flights/test_selfcal_ekf_mount.py)."""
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
