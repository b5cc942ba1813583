"""The real course flight against Vicon, aligned: the mat-to-Vicon offset is a property of the
mat and the Vicon, not of an estimator, so every estimate's Umeyama alignment finds the same one;
removing it lowers every position error; the truth's time offset is a few milliseconds."""
import numpy as np
import pytest

from frontends.core.geometry import so3_log
from frontends.logs import read_flight
from graph.config import Config
from graph.outputs.report import compute_metrics
from graph.runner import run

pytestmark = [pytest.mark.real, pytest.mark.slow]


@pytest.fixture(scope="module")
def metrics(rob6213):
    fl = read_flight(rob6213 / "dataset1_vision.mat", truth=rob6213 / "dataset1_vicon.mat")
    return compute_metrics(run(fl), Config())[0]


def test_every_estimate_finds_the_same_mat_to_vicon_offset(metrics):
    """The raw vision poses and the offline smoother, which do not lag, find it within 1 mm and
    0.05 deg of each other; the causal estimators (EKF, online smoother) lag along the path and
    pull it by a few millimetres."""
    T = {n: np.array(e["aligned"]["alignment"]["T_truth_est"]) for n, e in metrics["estimates"].items()}
    ref = T["smoother"]
    assert 0.005 < np.linalg.norm(ref[:3, 3]) < 0.05          # there is one, of a few centimetres at most
    for n, (mm, deg) in {"vision": (1.0, 0.05), "ekf": (5.0, 0.3), "smoother_online": (5.0, 0.3)}.items():
        assert 1e3 * np.linalg.norm(T[n][:3, 3] - ref[:3, 3]) < mm, n
        assert np.degrees(np.linalg.norm(so3_log(T[n][:3, :3].T @ ref[:3, :3]))) < deg, n
    assert metrics["truth"]["alignment"]["estimate"] == "smoother"


def test_the_alignment_removes_a_fixed_part_of_every_position_error(metrics):
    for n, e in metrics["estimates"].items():
        assert e["aligned"]["position_rmse_m"] < 0.8 * e["position_rmse_m"], n
        assert e["aligned"]["frames"] == e["frames"]


def test_the_truths_time_offset_is_small_and_found(metrics):
    off = metrics["truth"]["time_offset"]
    assert off["signal"] == "velocity of smoother" and off["peak_correlation"] > 0.9
    assert abs(off["offset_s"]) < 0.02 and not off["at_search_edge"]
