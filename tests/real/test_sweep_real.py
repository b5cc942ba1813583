"""A sweep over a file flight: the real course flight (vision estimates + Vicon)."""
import pytest

from graph.sweep.execute import run_sweep
from graph.sweep.spec import FlightSpec, SweepSpec, grid


@pytest.mark.slow
def test_file_flight_sweep_on_the_real_flight(rob6213, tmp_path):
    """A file flight (course vision estimates + Vicon) under two EKF settings: the setting
    reaches the EKF and nothing else (vision identical), and the file is keyed by its content."""
    spec = SweepSpec([FlightSpec.file(rob6213 / "dataset1_vision.mat", rob6213 / "dataset1_vicon.mat")],
                     grid({"ekf.use_twist": [True, False]}), estimators=("vision", "ekf"))
    res = run_sweep(spec, tmp_path / "real", serial=True)
    assert res.ok and res.computed == 2
    by = {(r["setting"], r["estimator"]): r for r in res.table}
    v1, v2 = by[("ekf.use_twist=True", "vision")], by[("ekf.use_twist=False", "vision")]
    assert v1["position_rmse_m"] == v2["position_rmse_m"] and v1["frames"] == v2["frames"] > 800
    e1, e2 = by[("ekf.use_twist=True", "ekf")], by[("ekf.use_twist=False", "ekf")]
    assert e1["nees_pose_mean"] != e2["nees_pose_mean"]
    assert all(r["position_rmse_m"] < 0.05 for r in res.table)    # cm-level on the real flight
    assert {r["scenario"] for r in res.table} == {"files"} and {r["flight"] for r in res.table} == {"dataset1_vision.mat"}
