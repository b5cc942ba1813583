"""One simulated flight (rendered images, a 200 Hz IMU on its own clock beside a 25 Hz camera)
written as a course .mat, an EuRoC/ASL folder, a ROS 2 bag (mcap) and a ROS 1 bag, read back by
content and estimated: the new formats give the .mat run's estimates or better, the two bags and
the folder the very same ones, and the 200 Hz IMU beats one sample per packet. Then a flight over
a Kalibr aprilgrid (6x6, 88 mm tags) end to end with its board file."""
import numpy as np
import pytest

from frontends.core.flight import ImuData
from frontends.core.geometry import make_T, so3_exp, so3_log
from frontends.logs import read_flight
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import imu_at_packets
from frontends.sim.trajectory_spec import parse_trajectory
from frontends.sim.truth_errors import offset_noisy_truth
from frontends.sim.writers import write_flight
from graph.config import Config
from graph.outputs.report import compute_metrics
from graph.runner import run

pytestmark = pytest.mark.slow

KEYS = ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps")
ESTIMATORS = ("ekf", "smoother_online", "smoother")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    sim = simulate(parse_trajectory("lawnmower:duration=12"), None,
                   SimOptions(rate_hz=25, imu_rate_hz=200, jitter=False, seed=1))
    d = tmp_path_factory.mktemp("formats")
    for name, fmt in (("flight.mat", "mat"), ("euroc", "euroc"), ("ros2", "ros2"), ("flight.bag", "ros1")):
        write_flight(sim, d / name, fmt)
    out = {}
    for case, name in (("mat", "flight.mat"), ("euroc", "euroc"), ("ros2", "ros2"), ("ros1", "flight.bag")):
        fl = read_flight(d / name)
        r = run(fl)
        out[case] = (fl, r, compute_metrics(r)[0])
    # the same EuRoC flight with its IMU cut to one sample per packet (as the course format keeps it)
    fl = read_flight(d / "euroc")
    fl.imu = ImuData(fl.t, *imu_at_packets(fl))
    r = run(fl)
    out["euroc_per_packet"] = (fl, r, compute_metrics(r)[0])
    return out


def test_each_format_is_read_as_what_it_holds(runs):
    assert [runs[c][0].meta["format"] for c in ("mat", "euroc", "ros2", "ros1")] == \
        ["studentdata", "euroc", "ros2 bag", "ros1 bag"]
    assert runs["mat"][0].imu.rate_hz == pytest.approx(25.0, rel=0.01)        # the course format: one per packet
    for c in ("euroc", "ros2", "ros1"):
        assert runs[c][0].imu.rate_hz == pytest.approx(200.0, rel=1e-3) and runs[c][1].use_detection


def test_the_new_formats_estimate_as_well_as_the_mat(runs):
    mat = runs["mat"][2]["estimates"]
    for case in ("euroc", "ros2", "ros1"):
        m = runs[case][2]["estimates"]
        for name in ESTIMATORS:
            for k in KEYS:
                assert m[name][k] <= 1.2 * mat[name][k], (case, name, k, m[name][k], mat[name][k])


def test_the_folder_and_both_bags_give_the_same_estimates(runs):
    ref = runs["euroc"][1].estimates
    for case in ("ros2", "ros1"):
        est = runs[case][1].estimates
        assert set(est) == set(ref)
        for name in ref:
            np.testing.assert_allclose(est[name].p_world_body, ref[name].p_world_body, atol=1e-9)
            np.testing.assert_allclose(est[name].v_world, ref[name].v_world, atol=1e-9)
        # Odometry truth in the bags carries the velocity: velocity errors exist
        assert np.isfinite(runs[case][2]["estimates"]["smoother"]["velocity_rmse_mps"])


def test_the_200hz_imu_beats_one_sample_per_packet(runs):
    fast, slow = runs["euroc"][2]["estimates"], runs["euroc_per_packet"][2]["estimates"]
    for name in ESTIMATORS:
        for k in ("position_rmse_m", "velocity_rmse_mps"):
            assert fast[name][k] < slow[name][k], (name, k, fast[name][k], slow[name][k])


def test_metrics_recover_a_known_mat_to_truth_offset(runs):
    """The EuRoC run against a truth offset as on real flight 1 and with a Vicon's noise: the
    alignment metrics.json reports is that offset (<= 1 mm, <= 0.02 deg)."""
    fl, r, _ = runs["euroc"]
    T_off = make_T(so3_exp(np.radians([0.2, -0.3, 0.25])), [-0.007, -0.019, 0.008])
    exact = fl.truth
    fl.truth = offset_noisy_truth(exact, T_off, 0.0005, np.radians(0.1), seed=4)
    try:
        m = compute_metrics(r, Config())[0]
    finally:
        fl.truth = exact
    T = np.array(m["truth"]["alignment"]["T_truth_est"])
    assert m["truth"]["alignment"]["estimate"] == "smoother"
    assert np.linalg.norm(T[:3, 3] - T_off[:3, 3]) <= 0.001
    assert np.degrees(np.linalg.norm(so3_log(T[:3, :3].T @ T_off[:3, :3]))) <= 0.02
    e = m["estimates"]["smoother"]
    assert e["aligned"]["position_rmse_m"] < 0.2 * e["position_rmse_m"]      # the offset was most of the error
    off = m["truth"]["time_offset"]
    assert off["signal"] == "gyro |omega|" and abs(off["offset_s"]) < 0.002      # simulated clocks agree


APRILGRID = "target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n"


def test_a_flight_over_a_kalibr_aprilgrid_end_to_end(tmp_path):
    """Not the course mat: 36 tags of 88 mm with Kalibr's 2-bit border and 180-degree code
    rotation, 26.4 mm gaps (off the renderer's texel grid), flown at 0.77 m; written as a ROS 2
    bag (which knows nothing of the board) and read back with the board file."""
    (tmp_path / "april_6x6.yaml").write_text(APRILGRID)
    board_patch = [("--board", {"board": {"file": str(tmp_path / "april_6x6.yaml")}})]
    from frontends.core.calib import resolve
    calib = resolve(None, board_patch)
    sim = simulate(parse_trajectory("figure8:duration=10", board=calib.tagmap), calib,
                   SimOptions(rate_hz=25, imu_rate_hz=200, jitter=False, seed=4))
    assert np.median(sim.n_tags) >= 12
    write_flight(sim, tmp_path / "grid_bag", "ros2")
    fl = read_flight(tmp_path / "grid_bag", calib_patches=board_patch)
    assert fl.calib.tagmap.n_tags == 36 and dict(fl.calib.sources)["tagmap"] == "--board"
    r = run(fl)
    m = compute_metrics(r)[0]["estimates"]
    assert sum(f.tag_pose is not None for f in r.frames) >= 0.98 * len(r.frames)
    assert m["smoother"]["position_rmse_m"] < 0.001 and m["smoother"]["rotation_rmse_deg"] < 0.05
    assert m["ekf"]["position_rmse_m"] < 0.002
    # without the board the tags are not the mat's: nothing to estimate from
    no_board = read_flight(tmp_path / "grid_bag")
    from frontends.tags.detect import detect_tags
    assert len(detect_tags(no_board.images[len(no_board) // 2], no_board.calib)) == 0
