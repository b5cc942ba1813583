"""EuRoC/ASL folders: writer -> reader round trip of a simulated 5 s flight (20 Hz camera, 200 Hz
IMU on its own clock), EuRoC's own headers and text, and one-line errors on broken folders."""
import shutil

import cv2
import numpy as np
import pytest

from frontends.core.errors import FlightError, OutputError
from frontends.core.geometry import R_to_quat_wxyz, euler_to_R, make_T
from frontends.logs import read_flight
from frontends.logs.euroc import CAM_HEADER, GT_HEADER, IMU_HEADER, VICON_HEADER, ns_to_s, read_euroc, s_to_ns
from frontends.sim.euroc_writer import write_euroc
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.trajectory import make


@pytest.fixture(scope="module")
def sim():
    return simulate(make("figure8", duration=5.0), None, SimOptions(rate_hz=20, imu_rate_hz=200, jitter=False, seed=3))


@pytest.fixture(scope="module")
def folder(sim, tmp_path_factory):
    root = tmp_path_factory.mktemp("euroc") / "sim_flight"
    write_euroc(root, sim, vicon=True)
    return root


def test_layout_and_headers_are_eurocs(folder):
    m = folder / "mav0"
    for f in ("cam0/data.csv", "cam0/sensor.yaml", "imu0/data.csv", "imu0/sensor.yaml",
              "state_groundtruth_estimate0/data.csv", "vicon0/data.csv"):
        assert (m / f).is_file(), f
    assert (m / "cam0/data.csv").read_text().splitlines()[0] == CAM_HEADER == "#timestamp [ns],filename"
    assert (m / "imu0/data.csv").read_text().splitlines()[0] == IMU_HEADER
    assert (m / "state_groundtruth_estimate0/data.csv").read_text().splitlines()[0] == GT_HEADER
    assert (m / "vicon0/data.csv").read_text().splitlines()[0] == VICON_HEADER
    ns, name = (m / "cam0/data.csv").read_text().splitlines()[1].split(",")
    assert name == f"{ns}.png" and (m / "cam0/data" / name).is_file() and ns == "20000000"
    assert len((m / "imu0/data.csv").read_text().splitlines()[1].split(",")) == 7
    assert len((m / "state_groundtruth_estimate0/data.csv").read_text().splitlines()[1].split(",")) == 17


def test_round_trip(sim, folder):
    fl = read_flight(folder)                      # sniffed: a folder holding mav0/
    assert fl.meta["format"] == "euroc" and fl.name == "sim_flight"
    np.testing.assert_allclose(fl.t, sim.t, atol=1e-9)
    assert len(fl) == 100 and len(fl.imu) == len(sim.imu) and fl.imu.rate_hz == pytest.approx(200.0)
    for k in (0, 7, 99):
        np.testing.assert_array_equal(fl.images[k], sim.images[k])               # PNG is lossless
    np.testing.assert_allclose(fl.imu.t, sim.imu.t, atol=1e-9)
    np.testing.assert_array_equal(fl.imu.gyro, sim.imu.gyro)                      # repr() round-trips
    np.testing.assert_array_equal(fl.imu.accel, sim.imu.accel)
    tr, tr0 = fl.truth, sim.truth
    np.testing.assert_allclose(tr.t, tr0.t, atol=1e-9)
    np.testing.assert_allclose(tr.p_world_body, tr0.p_world_body, atol=1e-15)
    np.testing.assert_allclose(tr.R_world_body, tr0.R_world_body, atol=1e-12)
    np.testing.assert_allclose(tr.v_world, tr0.v_world, atol=1e-15)
    assert fl.meta["truth_source"] == "state_groundtruth_estimate0"
    np.testing.assert_allclose(fl.calib.camera.K, sim.calib.camera.K)
    np.testing.assert_allclose(fl.calib.T_body_cam, sim.calib.T_body_cam, atol=1e-12)
    assert dict(fl.calib.sources)["camera"].endswith("cam0/sensor.yaml")
    # the true biases went to the ground-truth file (b_w, b_a columns)
    gt = np.loadtxt(folder / "mav0/state_groundtruth_estimate0/data.csv", delimiter=",", skiprows=1)
    at_truth = np.column_stack([np.interp(gt[:, 0] * 1e-9, sim.t, sim.meta["bias_gyro"][:, i]) for i in range(3)])
    np.testing.assert_allclose(gt[:, 11:14], at_truth, atol=1e-12)
    assert np.abs(gt[:, 11:14]).max() > 1e-3


def test_images_are_read_when_needed(folder, sim):
    fl = read_flight(folder)
    assert not isinstance(fl.images, list) and len(fl.images) == 100
    part = fl.slice_time(1.0, 2.0)
    assert len(part) == 20 and not isinstance(part.images, list)          # 1.02 ... 1.97 s
    np.testing.assert_array_equal(part.images[0], sim.images[int(np.searchsorted(sim.t, 1.0))])


def test_mav0_itself_and_vicon_truth(folder):
    fl = read_flight(folder / "mav0")
    assert fl.meta["format"] == "euroc"
    shutil.copytree(folder, folder.parent / "only_vicon")
    shutil.rmtree(folder.parent / "only_vicon" / "mav0" / "state_groundtruth_estimate0")
    v = read_euroc(folder.parent / "only_vicon")
    assert v.meta["truth_source"] == "vicon0" and v.truth.v_world is None
    np.testing.assert_allclose(v.truth.p_world_body, fl.truth.p_world_body, atol=1e-15)


def test_epoch_nanoseconds(sim, tmp_path):
    origin = 1403636579763555584                      # EuRoC MH_01's first camera stamp
    write_euroc(tmp_path / "e", sim.subset(np.arange(5)), origin_ns=origin)
    fl = read_euroc(tmp_path / "e")
    assert fl.meta["first_stamp_ns"] == origin + 20000000
    np.testing.assert_allclose(fl.t - origin * 1e-9, sim.t[:5], atol=5e-7)           # float s at 1.4e9 s: 0.24 us
    np.testing.assert_allclose(np.diff(fl.t), np.diff(sim.t[:5]), atol=5e-7)
    ns = np.array([origin, origin + 1, 2**62 + 12345], np.int64)
    assert np.all(s_to_ns(ns_to_s(ns)) - ns <= 512)


def test_vicon_marker_frame_is_moved_to_the_body(sim, tmp_path):
    write_euroc(tmp_path / "e", sim.subset(np.arange(3)), vicon=True)
    m = tmp_path / "e" / "mav0"
    shutil.rmtree(m / "state_groundtruth_estimate0")
    T_B_V = make_T(euler_to_R([0.1, -0.2, 0.3]), [0.05, -0.02, 0.1])
    tr = sim.truth
    T_R_V = make_T(tr.R_world_body, tr.p_world_body) @ T_B_V
    rows = [f"{int(round(t * 1e9))}," + ",".join(repr(float(x)) for x in np.r_[T[:3, 3], R_to_quat_wxyz(T[:3, :3])])
            for t, T in zip(tr.t, T_R_V)]
    (m / "vicon0/data.csv").write_text(VICON_HEADER + "\n" + "\n".join(rows) + "\n")
    d = ", ".join(repr(float(x)) for x in T_B_V.ravel())
    (m / "vicon0/sensor.yaml").write_text(f"sensor_type: visual-inertial\ncomment: vicon\nT_BS:\n  cols: 4\n  rows: 4\n"
                                          f"  data: [{d}]\n")
    fl = read_euroc(tmp_path / "e")
    np.testing.assert_allclose(fl.truth.p_world_body, tr.p_world_body, atol=1e-12)
    np.testing.assert_allclose(fl.truth.R_world_body, tr.R_world_body, atol=1e-12)


def test_eurocs_own_text_with_crlf(tmp_path):
    """Headers and rows as in MH_01_easy (CRLF line ends, the ground truth's header without [ns],
    no sensor.yaml: the camera from --calib or the defaults)."""
    m = tmp_path / "MH_01_easy" / "mav0"
    (m / "cam0" / "data").mkdir(parents=True)
    (m / "imu0").mkdir()
    (m / "state_groundtruth_estimate0").mkdir()
    (m / "cam0/data.csv").write_bytes(b"#timestamp [ns],filename\r\n1403636579763555584,1403636579763555584.png\r\n"
                                      b"1403636579813555456,1403636579813555456.png\r\n")
    for n in ("1403636579763555584", "1403636579813555456"):
        cv2.imwrite(str(m / "cam0/data" / f"{n}.png"), np.zeros((480, 752), np.uint8))
    (m / "imu0/data.csv").write_bytes(
        (IMU_HEADER + "\r\n1403636579758555392,-0.099134701513277898,0.14730578886832138,0.02722713633111154,"
         "8.1476917083333333,-0.37592158333333331,-2.4026292499999999\r\n").encode())
    (m / "state_groundtruth_estimate0/data.csv").write_bytes(
        (GT_HEADER + "\r\n1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,"
         "-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\r\n").encode())
    big = {"camera": {"K": [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]], "width_px": 752, "height_px": 480}}
    fl = read_flight(tmp_path / "MH_01_easy", calib_patches=[("--calib", big)])
    assert fl.name == "MH_01_easy" and len(fl) == 2 and fl.imu.gyro[0, 0] == pytest.approx(-0.099134701513277898)
    np.testing.assert_allclose(fl.truth.p_world_body[0], [4.688319, -1.786938, 0.783338])
    assert fl.images[1].shape == (480, 752)
    with pytest.raises(FlightError, match=r"1403636579763555584.png: image: size 752x480, the calibration says 376x240"):
        read_flight(tmp_path / "MH_01_easy")                       # the default camera is the course's


def _broken(folder, tmp_path, rel, edit):
    dst = tmp_path / "broken"
    shutil.copytree(folder, dst)
    f = dst / "mav0" / rel
    if edit is None:
        f.unlink()
    else:
        f.write_text(edit(f.read_text()))
    return dst


@pytest.mark.parametrize("rel, edit, expect", [
    ("cam0/data.csv", None, "mav0/cam0/data.csv: missing (an EuRoC/ASL folder needs mav0/cam0/data.csv)"),
    ("imu0/data.csv", lambda s: s.replace("w_RS_S_y", "w_RS_S_q", 1), "imu0/data.csv: line 1: header"),
    ("imu0/data.csv", lambda s: s.replace("\n", ",1.0\n", 2).replace(",1.0\n", "\n", 1),
     "imu0/data.csv: line 2: 8 fields, the header has 7"),
    ("imu0/data.csv", lambda s: s.replace("\n", "\nbad\n", 1), "imu0/data.csv: line 2: 1 fields, the header has 7"),
    ("imu0/data.csv", lambda s: s.replace(",9.", ",x9.", 1), "is not a number"),
    ("cam0/data.csv", lambda s: s.replace("70000000,", "7000000x,", 1), "cam0/data.csv: line 3: timestamp '7000000x' is not an integer"),
    ("cam0/data.csv", lambda s: s.replace("70000000.png", "70000001.png", 1), "line 3: image 70000001.png: no such file"),
    ("cam0/sensor.yaml", lambda s: s.replace("intrinsics", "intrinsic"),
     "cam0/sensor.yaml: intrinsic: unknown key (did you mean 'intrinsics'?)"),
    ("state_groundtruth_estimate0/data.csv", lambda s: s.replace(",0.", ",9.", 1), "quaternion norm"),
    ("imu0/data.csv", lambda s: "\n".join(s.splitlines()[:3] + [s.splitlines()[2]] + s.splitlines()[3:]) + "\n",
     "imu0/data.csv: line 4: IMU time stamp 20000000 is not after the previous one (20000000)"),
])
def test_broken_folders_give_one_line_errors(folder, tmp_path, rel, edit, expect):
    dst = _broken(folder, tmp_path, rel, edit)
    with pytest.raises(FlightError) as e:
        read_flight(dst)
    msg = str(e.value)
    assert expect in msg and "\n" not in msg, msg


def test_a_folder_without_mav0(tmp_path):
    (tmp_path / "something").mkdir()
    with pytest.raises(FlightError) as e:
        read_flight(tmp_path)
    assert str(e.value) == (f"{tmp_path}: is a directory, but neither an EuRoC/ASL log (no mav0/ inside) nor a ROS 2 "
                            "bag (no metadata.yaml); found: something")
    with pytest.raises(FlightError, match="no such file"):
        read_flight(tmp_path / "nope")


def test_writer_refuses_a_folder_in_use_and_leaves_nothing_half_written(sim, folder, tmp_path):
    with pytest.raises(OutputError, match="exists and is not an empty folder"):
        write_euroc(folder, sim)
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]
    with pytest.raises(OutputError, match="needs an image in every packet"):
        write_euroc(tmp_path / "x", simulate(make("hover", duration=1.0), None, SimOptions(images=False)))
    assert not (tmp_path / "x").exists() and not list(tmp_path.iterdir())
