"""ROS 1 and ROS 2 bags through rosbags: writer -> reader round trips of a simulated 5 s flight,
topic selection, one-line errors, and the Odometry output with its covariance in ROS's frames."""
import cv2
import numpy as np
import pytest
import yaml

from frontends.core.errors import FlightError, OutputError, UsageError
from frontends.core.geometry import so3_exp, so3_log
from frontends.logs import read_flight
from frontends.logs.bagio import BagWriter
from frontends.logs.rosbag import parse_topics
from frontends.sim.bag_writer import write_bag
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.trajectory import make
from graph.estimators.base import TrajectoryEstimate
from graph.outputs.odometry import (check_bag_target, pose_cov_to_ros, read_odometry_bag, ros_pose_cov_to_project,
                                    twist_cov_to_ros, write_odometry_bag)


@pytest.fixture(scope="module")
def sim():
    return simulate(make("figure8", duration=5.0), None, SimOptions(rate_hz=20, imu_rate_hz=200, jitter=False, seed=5))


def _check_round_trip(fl, sim, velocity):
    np.testing.assert_allclose(fl.t, sim.t, atol=1e-9)
    assert len(fl) == 100 and len(fl.imu) == len(sim.imu) and fl.has_images
    for k in (0, 50, 99):
        np.testing.assert_array_equal(fl.images[k], sim.images[k])
    np.testing.assert_allclose(fl.imu.t, sim.imu.t, atol=1e-9)
    np.testing.assert_array_equal(fl.imu.gyro, sim.imu.gyro)
    np.testing.assert_array_equal(fl.imu.accel, sim.imu.accel)
    np.testing.assert_allclose(fl.truth.t, sim.truth.t, atol=1e-9)
    np.testing.assert_allclose(fl.truth.p_world_body, sim.truth.p_world_body, atol=1e-15)
    np.testing.assert_allclose(fl.truth.R_world_body, sim.truth.R_world_body, atol=1e-12)
    if velocity:
        np.testing.assert_allclose(fl.truth.v_world, sim.truth.v_world, atol=1e-12)
        np.testing.assert_allclose(fl.truth.omega, sim.truth.omega, atol=1e-15)
    else:
        assert fl.truth.v_world is None
    np.testing.assert_allclose(fl.calib.camera.K, sim.calib.camera.K)
    np.testing.assert_allclose(fl.calib.T_body_cam, sim.calib.T_body_cam, atol=1e-12)      # from /tf_static
    assert "CameraInfo + /tf_static" in dict(fl.calib.sources)["T_body_cam"]


@pytest.mark.slow
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_round_trip(sim, tmp_path, storage):
    p = tmp_path / f"flight_{storage}"
    write_bag(p, sim, version=2, storage=storage)
    meta = yaml.safe_load((p / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == storage
    assert {t["topic_metadata"]["name"] for t in meta["topics_with_message_count"]} == \
        {"/cam0/image_raw", "/cam0/camera_info", "/imu0", "/vicon/body", "/tf_static"}
    fl = read_flight(p)
    assert fl.meta["format"] == "ros2 bag" and fl.meta["topics"]["truth"] == "/vicon/body"
    _check_round_trip(fl, sim, velocity=True)          # Odometry truth: velocity and body rate
    store = next(p.glob("*.db3" if storage == "sqlite3" else "*.mcap"))
    assert len(read_flight(store)) == 100                # the storage file is sniffed by its magic


@pytest.mark.slow
@pytest.mark.parametrize("truth_type, encoding", [("PoseStamped", "mono8"), ("TransformStamped", "bgr8"),
                                                  ("Odometry", "mono8")])
def test_ros1_round_trip(sim, tmp_path, truth_type, encoding):
    p = tmp_path / "flight.bag"
    write_bag(p, sim, version=1, truth_type=truth_type, encoding=encoding)
    assert p.read_bytes()[:12] == b"#ROSBAG V2.0"
    fl = read_flight(p)
    assert fl.meta["format"] == "ros1 bag"
    _check_round_trip(fl, sim, velocity=truth_type == "Odometry")


def _two_imu_bag(sim, path, version=2):
    with BagWriter(path, version=version) as bw:
        m = bw.msgs
        ci = bw.add("/cam0/image_raw", "sensor_msgs/msg/Image")
        a = bw.add("/imu0", "sensor_msgs/msg/Imu")
        b = bw.add("/mavros/imu/data", "sensor_msgs/msg/Imu")
        for k in range(3):
            n = int(round(sim.t[k] * 1e9))
            bw.write(ci, n, m.image(n, "cam0", sim.images[k]))
        for i in range(30):
            n = int(round(sim.imu.t[i] * 1e9))
            bw.write(a, n, m.imu(n, "imu0", sim.imu.gyro[i], sim.imu.accel[i]))
            bw.write(b, n, m.imu(n, "fcu", 2 * sim.imu.gyro[i], sim.imu.accel[i]))
    return path


def test_two_imu_topics_need_the_topics_option(sim, tmp_path):
    p = _two_imu_bag(sim, tmp_path / "two_imus")
    with pytest.raises(FlightError) as e:
        read_flight(p)
    assert str(e.value) == f"{p}: 2 IMU topics (/imu0, /mavros/imu/data): name one with --topics imu=TOPIC"
    fl = read_flight(p, options={"topics": "imu=/mavros/imu/data"})
    np.testing.assert_allclose(fl.imu.gyro, 2 * sim.imu.gyro[:30])
    assert dict(fl.calib.sources)["camera"] == "default"          # no CameraInfo, no /tf_static
    with pytest.raises(FlightError, match=r"--topics imu=/imu1: no such topic \(topics: /cam0/image_raw, /imu0, "
                                          r"/mavros/imu/data\)"):
        read_flight(p, options={"topics": "imu=/imu1"})
    with pytest.raises(FlightError, match="--topics image=/imu0: type sensor_msgs/msg/Imu, expected"):
        read_flight(p, options={"topics": "image=/imu0,imu=/imu0"})


def test_bag_without_an_image_topic(sim, tmp_path):
    p = tmp_path / "imu_only.bag"
    with BagWriter(p, version=1) as bw:
        c = bw.add("/imu0", "sensor_msgs/msg/Imu")
        for i in range(5):
            n = int(round(sim.imu.t[i] * 1e9)) + 1
            bw.write(c, n, bw.msgs.imu(n, "imu0", sim.imu.gyro[i], sim.imu.accel[i]))
    with pytest.raises(FlightError) as e:
        read_flight(p)
    assert str(e.value) == f"{p}: no image topic (sensor_msgs/Image or CompressedImage); topics: /imu0 (sensor_msgs/msg/Imu)"


def test_compressed_images_and_several_camera_infos(sim, tmp_path):
    p = tmp_path / "compressed"
    with BagWriter(p, version=2, storage="mcap") as bw:
        m = bw.msgs
        c = bw.add("/cam0/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        i0 = bw.add("/cam0/image_raw/camera_info", "sensor_msgs/msg/CameraInfo")
        bw.add("/cam1/camera_info", "sensor_msgs/msg/CameraInfo")
        for k in range(3):
            n = int(round(sim.t[k] * 1e9))
            ok, png = cv2.imencode(".png", sim.images[k])
            bw.write(c, n, m.T["sensor_msgs/msg/CompressedImage"](header=m.header(n, "cam0"), format="mono8; png compressed",
                                                                 data=png.ravel()))
            bw.write(i0, n, m.camera_info(n, "cam0", sim.calib.camera))
    fl = read_flight(p)
    np.testing.assert_array_equal(fl.images[2], sim.images[2])
    assert fl.meta["topics"]["camera_info"] == "/cam0/image_raw/camera_info"
    assert dict(fl.calib.sources)["camera"].endswith("(CameraInfo)") and dict(fl.calib.sources)["T_body_cam"] == "default"


@pytest.mark.parametrize("make_path, expect", [
    (lambda d: ((d / "x.bag").write_bytes(b"#ROSBAG V2.0\nxxxx"), d / "x.bag")[1], "cannot open bag"),
    (lambda d: ((d / "x.mcap").write_bytes(b"\x89MCAP0\r\nxx"), d / "x.mcap")[1], "a ROS 2 storage file without its bag folder's metadata.yaml"),
    (lambda d: ((d / "b").mkdir(), (d / "b" / "metadata.yaml").write_text("x: 1\n"), d / "b")[2], "cannot open bag"),
    (lambda d: ((d / "rosbag1").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 40), d / "rosbag1")[1],
     "a ROS 1 bag (#ROSBAG V2.0) must be named *.bag"),
])
def test_bad_bags_are_one_line(tmp_path, make_path, expect):
    p = make_path(tmp_path)
    with pytest.raises(FlightError) as e:
        read_flight(p)
    assert expect in str(e.value) and str(e.value).startswith(str(p)) and "\n" not in str(e.value), str(e.value)


def test_topics_option(tmp_path):
    assert parse_topics("image=/a, imu=/b") == {"image": "/a", "imu": "/b"}
    with pytest.raises(FlightError, match="unknown role 'camera'"):
        parse_topics("camera=/a")
    with pytest.raises(FlightError, match="expected role=TOPIC"):
        parse_topics("image")
    from frontends.sim.studentdata import write_studentdata
    write_studentdata(simulate(make("hover", duration=1.0), None, SimOptions(images=False)), tmp_path / "f.mat")
    with pytest.raises(UsageError, match="--topics applies to ROS bags"):
        read_flight(tmp_path / "f.mat", options={"topics": "imu=/imu0"})


def _estimate(sim):
    rng = np.random.default_rng(0)
    tr = sim.truth.at(sim.t)
    L = rng.standard_normal((9, 9)) * 0.01
    cov = np.repeat((L @ L.T + 1e-6 * np.eye(9))[None], len(sim), axis=0)
    est = TrajectoryEstimate("smoother", sim.t.copy(), tr.p_world_body + 0.001, tr.R_world_body.copy(),
                             tr.v_world.copy(), cov)
    est.p_world_body[:3] = np.nan                         # rows without an estimate are skipped
    return est, tr


@pytest.mark.slow
@pytest.mark.parametrize("name", ["out", "out.bag"])
def test_odometry_output_round_trip(sim, tmp_path, name):
    est, tr = _estimate(sim)
    p = tmp_path / name
    counts = write_odometry_bag(p, {"smoother": est}, tr, truth_sigma=(np.radians(0.1), 0.0005))
    assert counts == {"/tagsmooth/smoother/odometry": 97, "/tagsmooth/truth/odometry": 100}
    got = read_odometry_bag(p)
    s = got["/tagsmooth/smoother/odometry"]
    np.testing.assert_allclose(s["t"], sim.t[3:], atol=1e-9)
    np.testing.assert_allclose(s["p"], est.p_world_body[3:], atol=1e-15)
    np.testing.assert_allclose(s["v_world"], est.v_world[3:], atol=1e-12)
    for k in (0, 40):
        np.testing.assert_allclose(ros_pose_cov_to_project(tr.R_world_body[3 + k], s["pose_cov"][k]),
                                   est.cov[3 + k][:6, :6], atol=1e-15)
    np.testing.assert_allclose(np.diag(got["/tagsmooth/truth/odometry"]["pose_cov"][0]),
                               [0.0005**2] * 3 + [np.radians(0.1) ** 2] * 3)
    # a bag of tagsmooth's own may be replaced; anything else at the path is refused
    assert check_bag_target(p) == p
    write_odometry_bag(p, {"smoother": est}, None)
    assert set(read_odometry_bag(p)) == {"/tagsmooth/smoother/odometry"}
    other = tmp_path / ("theirs.bag" if name.endswith(".bag") else "theirs")
    write_bag(other, simulate(make("hover", duration=0.5), None, SimOptions(rate_hz=10)), version=1 if name.endswith(".bag") else 2)
    with pytest.raises(OutputError, match="exists and is not a bag tagsmooth wrote"):
        check_bag_target(other)
    with pytest.raises(OutputError, match="--bag inside --out"):
        check_bag_target(tmp_path / "run" / "odo", tmp_path / "run")


def test_ros_covariance_frames_by_monte_carlo():
    """pose_cov_to_ros: the covariance of the world-frame position error and of the rotation error
    about the fixed (world) axes, for errors drawn with the project's right perturbation;
    twist_cov_to_ros: of the child-frame velocity."""
    rng = np.random.default_rng(1)
    R = so3_exp([0.3, -0.5, 1.2])
    v_w = np.array([0.4, -0.2, 0.1])
    L = np.diag([0.02, 0.01, 0.03, 0.05, 0.02, 0.01, 0.03, 0.02, 0.04])
    L[3, 0] = 0.01
    P = L @ L.T
    xi = rng.standard_normal((40000, 9)) @ L.T
    dp_w = xi[:, 3:6] @ R.T                              # p_true - p_est (first order)
    dth_w = so3_log(np.einsum("ij,njk,lk->nil", R, so3_exp(xi[:, :3]), R))     # R_true R^T = Exp(R dth_b)
    np.testing.assert_allclose(np.cov(np.column_stack([dp_w, dth_w]).T), pose_cov_to_ros(R, P), atol=3e-5)
    R_true = np.einsum("ij,njk->nik", R, so3_exp(xi[:4000, :3]))
    v_b_true = np.einsum("nji,nj->ni", R_true, v_w + xi[:4000, 6:9])
    np.testing.assert_allclose(np.cov((v_b_true - R.T @ v_w).T), twist_cov_to_ros(R, v_w, P)[:3, :3], atol=2e-4)
