"""Self-calibration's outputs (issue 14): metrics.json's "calibration" in the contract's form,
calibration.toml that ``--config`` reads back (the next run starts from the estimate), the
report's table and convergence figure."""
import json

import numpy as np
import pytest

from frontends.core.calib import Calibration, resolve
from frontends.core.geometry import se3_exp_batch
from frontends.core.settings import load_toml
from frontends.logs import calibration_patches
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.outputs.calibration import toml_dumps
from graph.outputs.report import write_run
from graph.runner import run

SIGMA_KEYS = {"rotation_deg", "translation_m", "time_offset_imu_s", "time_offset_twist_s"}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    cal = Calibration.default()
    T_true = cal.T_body_cam @ se3_exp_batch(np.r_[np.radians([1.0, -1.0, 0.5]), 0.004, -0.003, 0.002])
    traj = tr.make("figure8", duration=12.0, period=5.0, yaw_rate=0.3)
    sim = simulate_frames(traj, cal, seed=4, T_body_cam_true=T_true, imu_time_offset_s=0.02,
                          tagpose_sigma=(0.002, 0.002), twist_sigma=(0.01, 0.01))
    import dataclasses
    c = Config()
    # one IMU sample a frame, the measurement-level simulator's exact increment: the mount is estimated
    cfg = dataclasses.replace(c, selfcal=dataclasses.replace(c.selfcal, mount=True, mount_min_imu_per_frame=0.0))
    res = run(sim.flight(), cfg, estimators=["vision", "ekf", "smoother"], frames=sim.frames)
    out = tmp_path_factory.mktemp("run")
    write_run(res, out, cfg)
    return out, res, T_true


@pytest.mark.slow
def test_metrics_json_calibration_has_the_contract_form(written):
    out, res, _ = written
    m = json.loads((out / "metrics.json").read_text())
    c = m["calibration"]
    assert set(c) == {"given", "estimated"}
    assert set(c["estimated"]) == {"smoother", "ekf"}
    for part in [c["given"], *c["estimated"].values()]:
        T = np.array(part["T_body_cam"])
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert "time_offset_imu_s" in part and "time_offset_twist_s" not in part   # an IMU log
        assert set(part["sigma"]) == SIGMA_KEYS
    # the EKF's mount: the start-up window's ([selfcal] startup_mount), or its own with ekf_mount
    for part in (c["given"], c["estimated"]["smoother"], c["estimated"]["ekf"]):
        assert len(part["sigma"]["rotation_deg"]) == 3 and len(part["sigma"]["translation_m"]) == 3
    for part in [c["given"], *c["estimated"].values()]:
        assert part["sigma"]["time_offset_twist_s"] is None
    for part in c["estimated"].values():
        assert part["sigma"]["time_offset_imu_s"] > 0
    # the offset's prior came from the start-up (its mean and sigma there), not from the given 0
    su = c["given"]["startup"]
    assert c["given"]["sigma"]["time_offset_imu_s"] is None
    assert abs(su["offset_s"] - 0.02) < 3 * su["sigma_s"] and su["prior_sigma_s"] >= su["sigma_s"]
    assert c["given"]["time_offset_imu_s"] == 0.0
    np.testing.assert_allclose(c["given"]["T_body_cam"], Calibration.default().T_body_cam)
    # the estimate is the run's, the given sigmas are the priors' ([selfcal] defaults)
    sm = res.calibration["estimates"]["smoother"]
    np.testing.assert_allclose(c["estimated"]["smoother"]["T_body_cam"], sm.T_body_cam)
    assert c["estimated"]["smoother"]["time_offset_imu_s"] == pytest.approx(sm.time_offset_imu_s)
    np.testing.assert_allclose(c["given"]["sigma"]["translation_m"], [Config().selfcal.mount_pos_sigma] * 3)
    assert abs(c["estimated"]["smoother"]["time_offset_imu_s"] - 0.02) < 0.002


@pytest.mark.slow
def test_calibration_toml_is_read_back_by_config(written):
    out, res, T_true = written
    cfg = Config.load(out / "calibration.toml")
    calib = resolve(None, calibration_patches(cfg, source="calibration.toml"))
    sm = res.calibration["estimates"]["smoother"]
    np.testing.assert_allclose(calib.T_body_cam, sm.T_body_cam, atol=1e-12)
    assert calib.time_offset_imu_s == pytest.approx(sm.time_offset_imu_s, abs=1e-15)
    # the rest of the run's calibration unchanged
    np.testing.assert_allclose(calib.camera.K, res.flight.calib.camera.K)
    # and the estimate is closer to the true mount than the given one
    err = lambda T: np.linalg.norm(T[:3, 3] - T_true[:3, 3])
    assert err(calib.T_body_cam) < err(Calibration.default().T_body_cam)


@pytest.mark.slow
def test_report_shows_given_and_estimated_and_the_convergence(written):
    out, _, _ = written
    page = (out / "report.html").read_text()
    assert "<h2>Calibration</h2>" in page and "given (prior)" in page and "<b>smoother</b>" in page
    assert (out / "figures" / "calibration.png").stat().st_size > 1000


def test_toml_writer_round_trips(tmp_path):
    d = {"calibration": {"camera": {"K": [[1.5, 0.0], [0.0, 2.0]], "width_px": 640},
                         "time_offset_imu_s": -0.0123456789012345, "name": 'a "quoted" \\ name',
                         "tagmap": {"col_gaps": [0.1, 0.2], "first_id": 0, "flag": True}}}
    p = tmp_path / "x.toml"
    p.write_text(toml_dumps(d))
    assert load_toml(p) == d
