"""The real course files (../shared/data/rob6213): the vision-estimate file and Vicon read as
DATA.md describes them, broken copies of them refused in one line, and the project's own format
round-trips them."""
import numpy as np
import pytest
import scipy.io

from frontends.core.errors import FlightError
from frontends.core.flight import Truth
from frontends.core.geometry import so3_log
from frontends.logs import read_flight
from frontends.logs.npz import load_flight, save_flight
from frontends.logs.vicon import read_vicon
from frontends.logs.vision import read_vision
from tests.unit.test_readers import _one_line_error, _same, _save


def test_broken_vision_files(tmp_path, rob6213):
    vis = scipy.io.loadmat(rob6213 / "dataset1_vision.mat")
    vic = scipy.io.loadmat(rob6213 / "dataset1_vicon.mat")
    vf = rob6213 / "dataset1_vision.mat"
    short = _save(tmp_path, {"time": vic["time"][:, :-1], "vicon": vic["vicon"][:, :-1]}, "short_vicon.mat")
    msg = _one_line_error(vf, truth=short)
    assert "863 Vicon samples for the 864 packets" in msg
    shifted = _save(tmp_path, {"time": vic["time"] + 0.5, "vicon": vic["vicon"]}, "shift_vicon.mat")
    assert "differ" in _one_line_error(vf, truth=shifted)
    bad = dict((k, v) for k, v in vis.items() if not k.startswith("__"))
    bad["position"] = bad["position"][:-2]
    assert "position: expected shape (864, 3)" in _one_line_error(_save(tmp_path, bad, "badpos.mat"))
    nan = dict((k, v) for k, v in vis.items() if not k.startswith("__"))
    nan["angle"] = nan["angle"].copy()
    nan["angle"][17, 1] = np.nan
    assert "packet 17: angle is not finite" in _one_line_error(_save(tmp_path, nan, "nanang.mat"))
    nokey = {"time": vic["time"]}
    assert "no 'data'" in _one_line_error(_save(tmp_path, nokey, "timeonly.mat"))
    novic = _save(tmp_path, {"time": vic["time"]}, "novic.mat")
    with pytest.raises(FlightError) as ei:                 # the broken file is the Vicon file
        read_flight(vf, truth=novic)
    assert str(ei.value) == f"{novic}: vicon: missing (a Vicon file has 'time' and 'vicon')"


@pytest.fixture(scope="module")
def real(rob6213):
    return read_flight(rob6213 / "dataset1_vision.mat", truth=rob6213 / "dataset1_vicon.mat")


def _rmse(e):
    return np.sqrt(np.mean(np.asarray(e) ** 2, axis=0))


def test_real_vision_file_loads(real):
    assert len(real) == 864 and real.vision is not None and real.truth is not None
    assert real.t[0] == pytest.approx(0.017, abs=1e-3) and real.t[-1] == pytest.approx(17.68, abs=0.01)
    assert not real.has_imu and not real.has_images and real.truth.omega is None
    assert np.all(np.diff(real.t) > 0)
    s = real.summary()
    assert s["measurement_level"] and s["packets"] == 864
    # tag-pose flights look down at the mat: camera z (optical axis) points down in the world
    R_wc = real.vision.T_world_body[:, :3, :3] @ real.calib.T_body_cam[:3, :3]
    assert np.all(R_wc[:, 2, 2] < -0.9)


def test_real_vision_agrees_with_vicon_as_data_md_says(real):
    tr = real.truth_at_packets()
    T = real.vision.T_world_body
    pos_mm = 1e3 * _rmse(T[:, :3, 3] - tr.p_world_body)
    np.testing.assert_allclose(pos_mm, [9.5, 13.8, 5.3], atol=0.5)
    from frontends.core.geometry import R_to_euler
    d = R_to_euler(T[:, :3, :3]) - R_to_euler(tr.R_world_body)
    ang = _rmse(np.angle(np.exp(1j * d)))
    np.testing.assert_allclose(ang, [0.009, 0.006, 0.016], atol=0.0015)


def test_real_linear_vel_is_in_the_camera_frame(real):
    """linearVel compared with Vicon's world velocity rotated into the camera frame through the
    extrinsics: ~5 cm/s per axis (DATA.md); read in any other frame it misses by 30-80 cm/s."""
    tr = real.truth_at_packets()
    R_wb = tr.R_world_body
    R_bc = real.calib.T_body_cam[:3, :3]
    v_cam_truth = np.einsum("nji,nj->ni", R_wb @ R_bc, tr.v_world)
    err_cam = _rmse(real.vision.v_cam - v_cam_truth)
    print("linearVel vs Vicon in the camera frame, RMSE (m/s):", err_cam.round(4))
    np.testing.assert_allclose(err_cam, [0.048, 0.051, 0.039], atol=0.005)
    err_world = _rmse(real.vision.v_cam - tr.v_world)
    err_body = _rmse(real.vision.v_cam - np.einsum("nji,nj->ni", R_wb, tr.v_world))
    assert np.linalg.norm(err_world) > 4 * np.linalg.norm(err_cam)
    assert np.linalg.norm(err_body) > 4 * np.linalg.norm(err_cam)
    # angVel: agrees better with Vicon's (finite-difference) body rate in the camera frame
    dt = np.diff(real.t)[:, None]
    w_body = so3_log(np.einsum("nji,njk->nik", R_wb[:-1], R_wb[1:])) / dt
    w_vis = 0.5 * (real.vision.omega_cam[:-1] + real.vision.omega_cam[1:])
    assert np.linalg.norm(_rmse(w_vis - w_body @ R_bc)) < 0.8 * np.linalg.norm(_rmse(w_vis - w_body))


def test_read_vision_direct_and_without_truth(rob6213):
    f = read_vision(rob6213 / "dataset1_vision.mat")
    assert f.truth is None and len(f) == 864
    g = read_flight(rob6213 / "dataset1_vision.mat", truth=read_vicon(rob6213 / "dataset1_vicon.mat"))
    assert isinstance(g.truth, Truth) and len(g.truth) == 864


def test_own_format_round_trip_vision(tmp_path, real):
    p = tmp_path / "v.npz"
    save_flight(real, p)
    back = load_flight(p)
    _same(real, back)
    np.testing.assert_array_equal(back.vision.T_world_body, real.vision.T_world_body)
    np.testing.assert_array_equal(back.vision.v_cam, real.vision.v_cam)
    assert back.truth.omega is None and back.images is None
