"""Real flight 1 (course vision estimates, no IMU; ../shared/data/rob6213): the vision twist lags
its pose. The start-up cross-correlation finds the lag, the offline smoother and the EKF estimate
time_offset_twist_s with a sigma, and both improve on the run without it (measured: start-up
51.0 +- 3.3 ms over the first 5 s; smoother 59.7 +- 2.7 ms, EKF 77.6 +- 3.3 ms at the last frame;
EKF position 19.38 -> 18.37 mm, velocity 83.0 -> 76.9 mm/s; smoother velocity 25.5 -> 25.2 mm/s)."""
import dataclasses

import pytest

from frontends.logs import read_flight
from graph.config import Config
from graph.outputs.report import compute_metrics
from graph.runner import run

pytestmark = [pytest.mark.real, pytest.mark.slow]


@pytest.fixture(scope="module")
def both(rob6213):
    fl = read_flight(rob6213 / "dataset1_vision.mat", truth=rob6213 / "dataset1_vicon.mat")
    c = Config()
    off = dataclasses.replace(c, selfcal=dataclasses.replace(c.selfcal, twist_offset=False))
    return {k: compute_metrics(run(fl, cfg, estimators=["ekf", "smoother"]), cfg)[0]
            for k, cfg in (("off", off), ("on", c))}


def test_the_twist_offset_is_estimated_with_its_sigma(both):
    c = both["on"]["calibration"]
    assert "calibration" not in both["off"]
    su = c["given"]["startup"]
    assert 0.03 < su["offset_s"] < 0.09 and su["sigma_s"] < 0.01
    for name in ("smoother", "ekf"):
        e = c["estimated"][name]
        assert "time_offset_imu_s" not in e                      # no IMU: only the twist's offset
        assert 0.04 < e["time_offset_twist_s"] < 0.095, name
        assert 0 < e["sigma"]["time_offset_twist_s"] < 0.006, name
        assert e["sigma"]["rotation_deg"] is None                # the mount: not observable without an IMU


def test_the_smoother_velocity_and_the_ekf_position_improve(both):
    on, off = both["on"]["estimates"], both["off"]["estimates"]
    assert on["smoother"]["velocity_rmse_mps"] < off["smoother"]["velocity_rmse_mps"]
    assert on["ekf"]["position_rmse_m"] < 0.97 * off["ekf"]["position_rmse_m"]
    assert on["ekf"]["velocity_rmse_mps"] < 0.95 * off["ekf"]["velocity_rmse_mps"]
    assert on["smoother"]["position_rmse_m"] < 1.01 * off["smoother"]["position_rmse_m"]
