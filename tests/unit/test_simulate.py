"""Synthetic flights (frontends/simulate.py), rendered images (frontends/render.py), the demo."""

import cv2
import numpy as np
import pytest
import scipy.io

from frontends.config import ImuNoise
from frontends.core.calib import Calibration, Camera
from frontends.core.errors import ConfigError, FlightError
from frontends.core.geometry import (
    R_to_euler,
    euler_to_R,
    inv_T,
    make_T,
    rotation_angle,
)
from frontends.logs import read_flight
from frontends.sim import demo as demo_mod
from frontends.sim.render import MatRenderer, aruco_dictionary, get_renderer
from frontends.sim.simulate import SimOptions, packet_times, simulate
from frontends.sim.studentdata import write_studentdata
from frontends.sim.trajectory import figure_eight, hover, lawnmower
from frontends.sim.trajectory_spec import parse_trajectory
from tests.unit.same_flight import assert_same_packets

DATA_MD_FIELDS = ("is_ready", "t", "img", "id", "p0", "p1", "p2", "p3", "p4", "rpy", "omg", "acc")
NOISELESS_IMU = ImuNoise(gyro_sigma=0.0, accel_sigma=0.0, gyro_bias_walk=0.0, accel_bias_walk=0.0)
DISTORTED = Camera(K=np.array([[314.18, 0, 199.5], [0, 314.5, 113.5], [0, 0, 1]]),
                   dist=[-0.4386, 0.2486, 0.00072, -0.00048, -0.0911])


def _detector():
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(aruco_dictionary(), p)


def _n_detected(img) -> int:
    ids = _detector().detectMarkers(img)[1]
    return 0 if ids is None else int(np.size(ids))


def _projected(calib, T_world_cam, ids):
    """p0..p4 of the given tags projected through the calibration (independent of simulate)."""
    T_cw = inv_T(T_world_cam)
    pw = calib.tagmap.corners_world(ids).reshape(-1, 3)
    return calib.camera.project(pw @ T_cw[:3, :3].T + T_cw[:3, 3]).reshape(-1, 5, 2)


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    """A 3 s flight with images at two heights, written in the course format."""
    traj = figure_eight(duration=3.0, height=1.2)
    flight = simulate(traj, opts=SimOptions(seed=11))
    path = tmp_path_factory.mktemp("sim") / "studentdata_sim.mat"
    write_studentdata(flight, path)
    return flight, path


# ---- the file format -------------------------------------------------------------------------
def test_file_has_exactly_the_data_md_structure(sim_file):
    flight, path = sim_file
    mat = scipy.io.loadmat(path)                        # MATLAB's shapes, no squeezing
    assert {k for k in mat if not k.startswith("__")} == {"data", "vicon", "time"}
    data = mat["data"]
    assert data.shape == (1, len(flight))
    assert data.dtype.names == DATA_MD_FIELDS
    n_tags_seen = set()
    for k in range(data.shape[1]):
        pk = data[0, k]
        assert pk["is_ready"].shape == (1, 1) and pk["is_ready"][0, 0] == 1
        assert pk["t"].shape == (1, 1) and pk["t"].dtype == np.float64
        assert pk["img"].shape == (240, 376) and pk["img"].dtype == np.uint8
        n = len(flight.tags[k])
        n_tags_seen.add(n)
        assert pk["id"].shape == (1, n)
        for f in ("p0", "p1", "p2", "p3", "p4"):
            assert pk[f].shape == (2, n) and pk[f].dtype == np.float64
        for f in ("rpy", "omg", "acc"):
            assert pk[f].shape == (3, 1)
    assert len(n_tags_seen) > 1
    assert mat["vicon"].shape[0] == 12 and mat["time"].shape == (1, mat["vicon"].shape[1])
    np.testing.assert_allclose(np.diff(mat["time"][0]), 0.01, atol=1e-9)   # Vicon at 100 Hz
    t = mat["time"][0]
    assert t[0] <= flight.t[0] and t[-1] >= flight.t[-1]
    # acc at the flight's start (near hover) reads +9.81 on body z, in m/s²
    acc = np.array([data[0, k]["acc"].ravel() for k in range(5)])
    assert np.all(np.abs(acc[:, 2] - 9.81) < 0.5)


def test_empty_and_single_tag_packets_are_stored_as_matlab_does(tmp_path, sim_file):
    flight = sim_file[0].subset(range(4))
    flight.tags[0] = flight.tags[0].__class__(np.zeros(0, int), np.zeros((0, 5, 2)))
    one = flight.tags[1]
    flight.tags[1] = one.__class__(one.ids[:1], one.corners_px[:1])
    path = tmp_path / "shapes.mat"
    write_studentdata(flight, path)
    data = scipy.io.loadmat(path)["data"]
    assert data[0, 0]["id"].shape == (0, 0)
    assert all(data[0, 0][f].shape == (0, 0) for f in ("p0", "p1", "p2", "p3", "p4"))
    assert data[0, 1]["id"].shape == (1, 1) and data[0, 1]["p3"].shape == (2, 1)
    np.testing.assert_array_equal(data[0, 1]["p3"][:, 0], one.corners_px[0, 3])
    back = read_flight(path)
    assert len(back.tags[0]) == 0 and len(back.tags[1]) == 1
    np.testing.assert_array_equal(back.tags[1].corners_px, one.corners_px[:1])


def test_write_is_atomic(tmp_path, sim_file):
    flight = sim_file[0].subset(range(3))
    path = tmp_path / "a.mat"
    path.write_bytes(b"old")
    write_studentdata(flight, path)
    assert read_flight(path).t.size == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mat"]        # no temp file left
    with pytest.raises(FlightError, match="cannot write"):
        write_studentdata(flight, tmp_path / "no" / "such" / "dir.mat")


# ---- images --------------------------------------------------------------------------------
def test_aruco_finds_the_written_tags_in_the_images(sim_file):
    """cv2.aruco's 36h11 detector on the file's images: the written ids, corners within 1 px
    (median) of the written ones, in the order p4, p3, p2, p1 (aruco: TL, TR, BR, BL)."""
    _, path = sim_file
    data = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)["data"]
    det = _detector()
    errors, found, written, extra = [], 0, 0, 0
    for pk in data[::3]:
        ids_w = np.atleast_1d(pk.id).astype(int)
        corners_w = {int(i): np.stack([np.atleast_2d(getattr(pk, f"p{j}").T).reshape(-1, 2)[n] for j in range(5)])
                     for n, i in enumerate(ids_w)}
        corners, ids, _ = det.detectMarkers(pk.img)
        ids = np.zeros(0, int) if ids is None else ids.ravel()
        written += len(ids_w)
        for c, i in zip(corners, ids):
            if int(i) not in corners_w:
                extra += 1          # a tag at the image border that simulate does not report
                continue
            found += 1
            errors.append(np.linalg.norm(c[0] - corners_w[int(i)][[4, 3, 2, 1]], axis=1))
    errors = np.concatenate(errors)
    print(f"aruco: {found}/{written} written tags found, {extra} extra, corner error median "
          f"{np.median(errors):.2f} px, 95% {np.percentile(errors, 95):.2f} px")
    assert written > 50
    assert found >= 0.95 * written
    assert np.median(errors) < 1.0
    assert extra <= 0.1 * written


def test_detected_corner_order_is_p4_p3_p2_p1():
    """Only the mapping TL,TR,BR,BL -> p4,p3,p2,p1 fits; the other rotations miss by a tag side."""
    calib = Calibration.default()
    r = get_renderer(calib)
    T_wc = make_T(euler_to_R([0.03, -0.02, 2.0]), [1.5, 1.2, 0.8]) @ calib.T_body_cam
    img = r.render(T_wc, seed=0, noise_sigma=0.0)
    corners, ids, _ = _detector().detectMarkers(img)
    assert ids is not None and len(ids) >= 3
    proj = _projected(calib, T_wc, ids.ravel())
    for c, p in zip(corners, proj):
        errs = [np.median(np.linalg.norm(c[0] - p[np.roll([4, 3, 2, 1], s)], axis=1)) for s in range(4)]
        assert errs[0] < 0.5 and min(errs[1:]) > 20


@pytest.mark.slow
def test_render_distorted_camera():
    calib = Calibration(camera=DISTORTED)
    r = MatRenderer(calib)
    T_wc = make_T(euler_to_R([0.05, -0.03, 0.4]), [1.7, 1.3, 1.0]) @ calib.T_body_cam
    img = r.render(T_wc, seed=1)
    corners, ids, _ = _detector().detectMarkers(img)
    proj = _projected(calib, T_wc, ids.ravel())
    err = np.concatenate([np.linalg.norm(c[0] - p[[4, 3, 2, 1]], axis=1) for c, p in zip(corners, proj)])
    assert len(ids) >= 5 and np.median(err) < 1.0
    # the same pose through the pinhole model puts the corners elsewhere
    flat = _projected(Calibration.default(), T_wc, ids.ravel())
    assert np.median(np.linalg.norm(flat - proj, axis=2)) > 2.0


def test_render_is_deterministic_and_noisy_as_asked():
    r = get_renderer(Calibration.default())
    T_wc = make_T(euler_to_R([0, 0, 0.3]), [1.7, 1.3, 1.0]) @ Calibration.default().T_body_cam
    a = r.render(T_wc, seed=5, noise_sigma=3.0)
    b = r.render(T_wc, seed=5, noise_sigma=3.0)
    c = r.render(T_wc, seed=6, noise_sigma=3.0)
    clean = r.render(T_wc, noise_sigma=0.0)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    d = a.astype(float) - clean
    mid = (clean > 40) & (clean < 215)               # away from saturation
    assert np.std(d[mid]) == pytest.approx(3.0, rel=0.1)
    assert a.shape == (240, 376) and a.dtype == np.uint8
    floor = r.render(T_wc, seed=5, tags=False)
    assert _n_detected(floor) == 0
    assert floor.std() > 5                           # texture for optical flow


# ---- round trips ------------------------------------------------------------------------------
def _assert_same_flight(a, b, *, accel_rtol=1e-12, images=True):
    assert_same_packets(a, b, accel_rtol=accel_rtol, images=images)
    ta, tb = a.truth, b.truth
    np.testing.assert_allclose(ta.t, tb.t)
    np.testing.assert_allclose(ta.p_world_body, tb.p_world_body, atol=1e-12)
    np.testing.assert_allclose(ta.R_world_body, tb.R_world_body, atol=1e-9)
    np.testing.assert_allclose(ta.v_world, tb.v_world, atol=1e-12)


def test_simulate_write_read_gives_back_the_flight_and_the_truth(sim_file):
    flight, path = sim_file
    back = read_flight(path)
    _assert_same_flight(flight, back)
    # truth at the packets (interpolated Vicon) = the trajectory at the packet times
    tr = back.truth_at_packets()
    np.testing.assert_allclose(tr.p_world_body, flight.meta["true_p_world_body"], atol=1e-4)
    assert np.max(rotation_angle(tr.R_world_body, flight.meta["true_R_world_body"])) < 1e-3
    np.testing.assert_allclose(tr.v_world, flight.meta["true_v_world"], atol=2e-3)
    np.testing.assert_allclose(tr.omega, flight.meta["true_omega_body"], atol=2e-2)
    assert back.meta["format"] == "studentdata" and back.meta["accel_unit_in_file"] == "mps2"


QUIRKS = {
    "acc_in_g": dict(acc_in_g=True),
    "drpy": dict(gyro_field="drpy"),
    "zxy": dict(euler="ZXY"),
    "not_ready": dict(drop_rate=0.2, drop_mode="not_ready"),
    "empty_frames": dict(drop_rate=0.2, drop_mode="empty", images=True),
    "no_images": dict(images=False),
    "rgb": dict(rgb=True, images=True),
    "vicon_late": dict(vicon_start_delay_s=0.3),
    "wrong_ids": dict(wrong_id_rate=0.1),
    "no_jitter": dict(jitter=False),
}


@pytest.mark.slow
@pytest.mark.parametrize("quirk", sorted(QUIRKS))
def test_round_trip_with_file_quirks(tmp_path, quirk, caplog, sim_flight):
    kw = dict(images=False, seed=3)
    kw.update(QUIRKS[quirk])
    # images: 1 s hover (rendering costs); otherwise a figure-eight past its start-up, so that
    # roll and pitch are large enough to tell Euler conventions apart
    flight = sim_flight("hover", 1.0, **kw) if kw["images"] else sim_flight("figure8", 5.0, **kw)
    path = tmp_path / f"{quirk}.mat"
    write_studentdata(flight, path)
    from graph.config import Config
    cfg = Config.from_dict({"euler": kw.get("euler", "ZYX")})
    with caplog.at_level("INFO"):
        back = read_flight(path, config=cfg)
    _assert_same_flight(flight, back, accel_rtol=1e-12 if not kw.get("acc_in_g") else 1e-9)
    raw = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    pk = raw["data"][0]
    if quirk == "acc_in_g":
        assert abs(np.linalg.norm(pk.acc) - 1.0) < 0.05
        assert back.meta["accel_unit_in_file"] == "g" and "in g" in caplog.text
    if quirk == "drpy":
        assert "drpy" in pk._fieldnames and "omg" not in pk._fieldnames
        assert back.meta["gyro_field"] == "drpy"
    if quirk == "zxy":
        # read with the wrong convention the truth is off; with the right one it is the trajectory
        wrong = read_flight(path).truth
        assert np.max(rotation_angle(wrong.R_world_body, back.truth.R_world_body)) > 1e-3
    if quirk == "not_ready":
        assert raw["data"].size == len(flight) + len(flight.skipped)
        assert len(flight.skipped) > 0 and all(r == "not ready" for _, r in back.skipped)
        assert sum(int(d.is_ready) == 0 for d in raw["data"]) == len(flight.skipped)
    if quirk == "empty_frames":
        none = [k for k, im in enumerate(back.images) if im is None]
        assert none and all(len(back.tags[k]) == 0 for k in none)
    if quirk == "no_images":
        assert back.images is None and np.asarray(pk.img).size == 0
    if quirk == "rgb":
        assert pk.img.shape == (240, 376, 3) and back.meta["image_mode"] == "rgb"
    if quirk == "vicon_late":
        tr = back.truth_at_packets()
        late = back.t < back.truth.t[0]
        assert late.sum() == back.meta["packets_before_truth"] > 0
        assert np.all(np.isnan(tr.p_world_body[late])) and np.all(np.isfinite(tr.p_world_body[~late]))
    if quirk == "wrong_ids":
        mask = np.concatenate(flight.meta["wrong_id_mask"])
        assert 0.04 < mask.mean() < 0.2


# ---- models ----------------------------------------------------------------------------------
def test_packet_times_jitter_like_the_real_logs():
    t = packet_times(60.0, 50.0, True, np.random.default_rng(0))
    gaps = np.diff(t) * 1e3
    assert gaps.min() >= 3.0 - 1e-9 and gaps.max() <= 52.0 + 1e-9
    assert 19.5 < gaps.mean() < 21.0
    assert np.mean(gaps < 12) > 0.02 and np.mean(gaps > 30) > 0.02       # real jitter, both ways
    assert np.mean(np.abs(gaps - 20) < 4) > 0.7                           # mostly on time
    reg = packet_times(2.0, 50.0, False, np.random.default_rng(0))
    np.testing.assert_allclose(np.diff(reg), 0.02)


def test_noiseless_tags_are_the_projections_of_the_truth():
    calib = Calibration.default()
    flight = simulate(lawnmower(duration=2.0), calib,
                      SimOptions(images=False, pixel_noise_px=0.0, jitter=True, seed=1))
    T_wb = make_T(flight.meta["true_R_world_body"], flight.meta["true_p_world_body"])
    for k in range(0, len(flight), 7):
        T_wc = T_wb[k] @ calib.T_body_cam
        g = flight.tags[k]
        assert len(g) > 0
        np.testing.assert_allclose(g.corners_px, _projected(calib, T_wc, g.ids), atol=1e-9)
        assert calib.camera.in_image(g.corners_px.reshape(-1, 2), margin_px=2.0).all()
        # every tag fully in view is reported
        all_ids = np.arange(calib.tagmap.n_tags)
        px = _projected(calib, T_wc, all_ids)
        T_cw = inv_T(T_wc)
        z = (calib.tagmap.corners_world(all_ids) @ T_cw[:3, :3].T + T_cw[:3, 3])[..., 2]
        full = (z > 0).all(1) & calib.camera.in_image(px.reshape(-1, 2), 2.0).reshape(-1, 5).all(1)
        np.testing.assert_array_equal(np.sort(g.ids), all_ids[full])


def test_pixel_noise_and_attitude_noise():
    a = simulate(hover(duration=3.0), opts=SimOptions(images=False, pixel_noise_px=0.0, jitter=False, seed=2))
    b = simulate(hover(duration=3.0), opts=SimOptions(images=False, pixel_noise_px=0.5, jitter=False, seed=2))
    d = np.concatenate([x.corners_px - y.corners_px for x, y in zip(a.tags, b.tags)]).ravel()
    assert d.size > 1000 and np.std(d) == pytest.approx(0.5, rel=0.1) and abs(np.mean(d)) < 0.05
    rpy_true = R_to_euler(a.meta["true_R_world_body"])
    e = np.angle(np.exp(1j * (a.rpy - rpy_true)))
    assert np.std(e) == pytest.approx(0.005, rel=0.15)


@pytest.mark.slow
def test_imu_noiseless_is_exact_and_noise_has_the_discrete_sigmas():
    traj = figure_eight(duration=20.0)
    exact = simulate(traj, opts=SimOptions(images=False, imu_noise=NOISELESS_IMU, seed=4))
    np.testing.assert_allclose(exact.imu.gyro - exact.meta["bias_gyro"], exact.meta["true_omega_body"], atol=1e-12)
    np.testing.assert_allclose(exact.imu.accel - exact.meta["bias_accel"], exact.meta["true_accel_body"], atol=1e-12)
    np.testing.assert_allclose(exact.meta["bias_gyro"], np.tile([0.004, -0.003, 0.002], (len(exact), 1)))
    noise = ImuNoise()
    f = simulate(traj, opts=SimOptions(images=False, imu_noise=noise, seed=4))
    dt = 1 / 50
    wg = f.imu.gyro - f.meta["bias_gyro"] - f.meta["true_omega_body"]
    wa = f.imu.accel - f.meta["bias_accel"] - f.meta["true_accel_body"]
    assert np.std(wg) == pytest.approx(noise.gyro_sigma / np.sqrt(dt), rel=0.05)
    assert np.std(wa) == pytest.approx(noise.accel_sigma / np.sqrt(dt), rel=0.05)
    assert f.meta["imu_sigma_gyro"] == pytest.approx(noise.gyro_sigma / np.sqrt(dt))
    # bias random walk: increments N(0, walk^2 dt_k) over the actual packet gaps
    dts = np.diff(f.t)
    inc_g = np.diff(f.meta["bias_gyro"], axis=0) / np.sqrt(dts)[:, None]
    inc_a = np.diff(f.meta["bias_accel"], axis=0) / np.sqrt(dts)[:, None]
    assert np.std(inc_g) == pytest.approx(noise.gyro_bias_walk, rel=0.05)
    assert np.std(inc_a) == pytest.approx(noise.accel_bias_walk, rel=0.05)


def test_wrong_ids_are_valid_ids_not_in_view():
    calib = Calibration.default()
    f = simulate(figure_eight(duration=3.0), calib, SimOptions(images=False, pixel_noise_px=0.0, wrong_id_rate=0.2, seed=5))
    T_wb = make_T(f.meta["true_R_world_body"], f.meta["true_p_world_body"])
    n_wrong = 0
    for k, (g, m) in enumerate(zip(f.tags, f.meta["wrong_id_mask"])):
        assert m.shape == g.ids.shape
        assert calib.tagmap.contains(g.ids).all()
        if m.any():
            n_wrong += m.sum()
            proj = _projected(calib, T_wb[k] @ calib.T_body_cam, g.ids)
            miss = np.linalg.norm(proj - g.corners_px, axis=2).max(axis=1)
            assert np.all(miss[m] > 20) and np.all(miss[~m] < 1e-6)
            assert not set(g.ids[m]) & set(g.ids[~m])
    assert n_wrong > 10


@pytest.mark.slow
def test_off_mat_interval_has_no_tags_but_images():
    f = simulate(hover(duration=2.0), opts=SimOptions(off_mat=(0.8, 1.4), seed=6))
    off = (f.t >= 0.8) & (f.t <= 1.4)
    assert off.sum() > 20
    assert all(len(f.tags[k]) == 0 for k in np.flatnonzero(off))
    assert all(len(f.tags[k]) > 0 for k in np.flatnonzero(~off))
    assert f.summary()["longest_gap_without_tags_s"] > 0.6
    for k in np.flatnonzero(off)[::10]:
        assert f.images[k] is not None and _n_detected(f.images[k]) == 0
    assert _n_detected(f.images[0]) > 0


@pytest.mark.slow
def test_simulate_is_deterministic():
    a = simulate(hover(duration=1.0), opts=SimOptions(seed=7))
    b = simulate(hover(duration=1.0), opts=SimOptions(seed=7))
    c = simulate(hover(duration=1.0), opts=SimOptions(seed=8))
    _assert_same_flight(a, b)
    np.testing.assert_array_equal(a.images[3], b.images[3])
    assert np.any(a.imu.gyro[:10] != c.imu.gyro[:10]) and np.any(a.images[3] != c.images[3])


def test_simulate_distorted_camera_projects_with_distortion():
    calib = Calibration(camera=DISTORTED)
    f = simulate(hover(duration=1.0), calib, SimOptions(images=False, pixel_noise_px=0.0, seed=9))
    T_wb = make_T(f.meta["true_R_world_body"], f.meta["true_p_world_body"])
    g = f.tags[10]
    assert len(g) > 0
    np.testing.assert_allclose(g.corners_px, _projected(calib, T_wb[10] @ calib.T_body_cam, g.ids), atol=1e-9)


def test_sim_options_validation():
    with pytest.raises(ConfigError, match="drop_rate"):
        SimOptions(drop_rate=1.5)
    with pytest.raises(ConfigError, match="gyro_field"):
        SimOptions(gyro_field="gyr")
    with pytest.raises(ConfigError, match="off_mat"):
        SimOptions(off_mat=(2.0, 1.0))
    with pytest.raises(FlightError, match="too short"):
        simulate(hover(duration=0.01))


def test_subset_keeps_sim_meta_aligned():
    f = simulate(hover(duration=2.0), opts=SimOptions(images=False, seed=1))
    g = f.slice_time(0.5, 1.0)
    i0 = np.searchsorted(f.t, 0.5)
    np.testing.assert_array_equal(g.meta["bias_gyro"], f.meta["bias_gyro"][i0:i0 + len(g)])
    np.testing.assert_array_equal(g.meta["true_p_world_body"][0], f.meta["true_p_world_body"][i0])
    assert len(g.meta["wrong_id_mask"]) == len(g)


# ---- trajectories from the command line --------------------------------------------------------
@pytest.mark.slow
def test_parse_trajectory(tmp_path):
    tr = parse_trajectory("figure8")
    assert tr.name == "figure8" and tr.duration == 25.0
    tr = parse_trajectory("hover:duration=7,height=1.5")
    assert tr.duration == 7.0 and tr.sample([1.0]).p_world_body[0, 2] == pytest.approx(1.5, abs=0.05)
    f = tmp_path / "rec.txt"
    src = hover(duration=5)
    t = np.arange(0, 5, 0.05)
    s = src.sample(t)
    np.savetxt(f, np.column_stack([t, s.p_world_body, R_to_euler(s.R_world_body)]))
    rep = parse_trajectory(str(f))
    assert rep.name == "replay:rec.txt"
    np.testing.assert_allclose(rep.sample([2.0]).p_world_body, src.sample([2.0]).p_world_body, atol=2e-3)
    assert parse_trajectory("figure8:duration=9", duration=12.0).duration == 12.0     # CLI flags win
    assert parse_trajectory(str(f), duration=3.0).duration == 3.0
    with pytest.raises(FlightError, match="outside the recording"):
        parse_trajectory(str(f), duration=60.0)
    with pytest.raises(FlightError, match="recorded height"):
        parse_trajectory(str(f), height=2.0)
    with pytest.raises(FlightError, match="neither a preset"):
        parse_trajectory("loop")
    with pytest.raises(FlightError, match="not a number"):
        parse_trajectory("hover:height=high")
    with pytest.raises(FlightError, match="key=value"):
        parse_trajectory("hover:fast")
    with pytest.raises(FlightError, match="hover"):
        parse_trajectory("hover:wings=2")


# ---- the demo flight ---------------------------------------------------------------------------
@pytest.mark.slow
def test_demo_flight_cache(tmp_path, monkeypatch):
    calls = []

    def small():
        calls.append(1)
        f = simulate(hover(duration=1.0), opts=SimOptions(images=True, seed=1))
        f.meta["demo_version"] = demo_mod.DEMO_VERSION
        f.meta["demo_source"] = demo_mod.source_key()
        f.meta["n_call"] = len(calls)
        return f

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(demo_mod, "generate_demo_flight", small)
    monkeypatch.setattr(demo_mod, "_MEMO", {})
    path = demo_mod.cache_path()
    assert path == tmp_path / "cache" / "tagsmooth" / "demo-v1.npz"
    a = demo_mod.demo_flight()
    assert path.is_file() and len(calls) == 1
    demo_mod._MEMO.clear()
    b = demo_mod.demo_flight()                      # from the cache file
    assert len(calls) == 1
    _assert_same_flight(a, b)
    demo_mod._MEMO.clear()
    path.write_bytes(b"garbage")                     # unreadable cache: regenerated and rewritten
    c = demo_mod.demo_flight()
    assert len(calls) == 2 and path.stat().st_size > 1000
    _assert_same_flight(a, c)
    demo_mod._MEMO.clear()
    from frontends.logs.npz import save_flight
    stale = simulate(hover(duration=0.3), opts=SimOptions(images=False, seed=1))
    stale.meta.update(demo_version=demo_mod.DEMO_VERSION, sim_version=-1)
    save_flight(stale, path)                         # written by another simulator: regenerated
    demo_mod._MEMO.clear()
    s = demo_mod.demo_flight()
    assert len(calls) == 3 and s.meta["n_call"] == 3
    demo_mod._MEMO.clear()
    monkeypatch.setattr(demo_mod, "source_key", lambda: "other-code")   # made by other code: stale
    s2 = demo_mod.demo_flight()
    assert len(calls) == 4 and s2.meta["n_call"] == 4
    demo_mod._MEMO.clear()
    ro = tmp_path / "readonly"
    ro.write_text("a file where the cache directory should be")
    monkeypatch.setenv("XDG_CACHE_HOME", str(ro))    # cannot write: in memory only
    d = demo_mod.demo_flight()
    assert len(calls) == 5 and len(d) == len(a)
    e = demo_mod.demo_flight()                       # memoised in the process
    assert len(calls) == 5 and e is not d


@pytest.mark.slow
def test_demo_flight_content(demo_flight):
    """The session's demo flight (tests/conftest.py: made by this code into an empty cache)."""
    f = demo_flight
    assert 20 <= f.duration <= 30
    assert f.has_images and f.has_imu and f.truth is not None
    assert np.mean(f.n_tags > 0) > 0.95
    assert f.meta["trajectory"] == "figure8"
    assert f.meta["sim_options"]["seed"] == 2024 and f.meta["demo_version"] == demo_mod.DEMO_VERSION
