"""Kalibr camchain-imucam and EuRoC sensor.yaml as [calibration] tables: the frames, the
timeshift sign, the format picked by content, and one-line errors naming the file and the key."""
import numpy as np
import pytest

from frontends.config import ImuNoise
from frontends.core.calib import Calibration, Camera, calibration_file, resolve
from frontends.core.calibfiles import (euroc_camera_table, euroc_camera_yaml_text, euroc_imu_yaml, euroc_imu_yaml_text,
                                       kalibr_camchain_text, kalibr_table)
from frontends.core.errors import ConfigError
from frontends.core.geometry import inv_T
from frontends.sim.imu import imu_times, simulate_imu
from frontends.sim.trajectory import make

# EuRoC MH_01 cam0/sensor.yaml and imu0/sensor.yaml, the layout and numbers of the dataset
EUROC_CAM0 = """# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""
EUROC_IMU0 = """#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )
"""
T_BS_CAM0 = np.array([[0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
                      [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
                      [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
                      [0.0, 0.0, 0.0, 1.0]])


def _kalibr_text(T_cam_imu, shift=0.0, model="radtan"):
    rows = "\n".join(f"  - [{', '.join(repr(float(v)) for v in r)}]" for r in T_cam_imu)
    return (f"cam0:\n  T_cam_imu:\n{rows}\n  cam_overlaps: []\n  camera_model: pinhole\n"
            f"  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n"
            f"  distortion_model: {model}\n  intrinsics: [458.654, 457.296, 367.215, 248.375]\n"
            f"  resolution: [752, 480]\n  rostopic: /cam0/image_raw\n  timeshift_cam_imu: {shift}\n")


@pytest.fixture
def euroc_yaml(tmp_path):
    (tmp_path / "cam0").mkdir()
    (tmp_path / "imu0").mkdir()
    (tmp_path / "cam0" / "sensor.yaml").write_text(EUROC_CAM0)
    (tmp_path / "imu0" / "sensor.yaml").write_text(EUROC_IMU0)
    return tmp_path / "cam0" / "sensor.yaml"


def test_euroc_camera_yaml_is_the_calibration_it_says(euroc_yaml):
    table, info = euroc_camera_table(euroc_yaml, euroc_yaml.parent.parent / "imu0" / "sensor.yaml")
    cal = Calibration.from_dict(table)
    np.testing.assert_allclose(cal.camera.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    np.testing.assert_allclose(cal.camera.dist, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    assert (cal.camera.width_px, cal.camera.height_px) == (752, 480) and cal.camera.has_distortion
    np.testing.assert_allclose(cal.T_body_cam, T_BS_CAM0, atol=1e-9)        # body = IMU (imu0 T_BS = I)
    assert info["rate_hz"] == 20 and info["imu_rate_hz"] == 200
    # the densities are the project's [imu] settings in the same units
    assert info["imu_noise"] == {"gyro_sigma": 1.6968e-4, "gyro_bias_walk": 1.9393e-5, "accel_sigma": 2e-3,
                                 "accel_bias_walk": 3e-3}


def test_a_non_identity_imu_body_frame_moves_the_extrinsics(tmp_path):
    T_B_imu = np.array([[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, -0.05], [0, 0, 0, 1.0]])
    (tmp_path / "imu.yaml").write_text(EUROC_IMU0.replace(
        "data: [1.0, 0.0, 0.0, 0.0,\n         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,",
        "data: [0.0, -1.0, 0.0, 0.1,\n         1.0, 0.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, -0.05,"))
    (tmp_path / "cam.yaml").write_text(EUROC_CAM0)
    table, _ = euroc_camera_table(tmp_path / "cam.yaml", tmp_path / "imu.yaml")
    np.testing.assert_allclose(table["extrinsics"]["T_body_cam"], inv_T(T_B_imu) @ T_BS_CAM0, atol=1e-9)


def test_kalibr_T_body_cam_is_the_inverse_of_T_cam_imu_and_the_timeshift_keeps_its_sign(tmp_path):
    p = tmp_path / "camchain-imucam.yaml"
    p.write_text(_kalibr_text(inv_T(T_BS_CAM0), shift=0.0123))
    cal = Calibration.from_dict(kalibr_table(p))
    np.testing.assert_allclose(cal.T_body_cam, T_BS_CAM0, atol=1e-9)
    assert cal.time_offset_imu_s == pytest.approx(0.0123)


PARAMETERS_TXT = """% Camera Matrix (zero-indexed):
[311.0520        0        201.8724;
  0         311.3885    113.6210;
  0            0           1   ];
% Camera-IMU Calibration (see attached images for details):
XYZ = [-0.04, 0.0, -0.03];
Yaw = pi/4;
"""


def test_calibration_file_picks_the_format_by_content(tmp_path, euroc_yaml):
    (tmp_path / "k.txt").write_text(_kalibr_text(inv_T(T_BS_CAM0), shift=-0.002))    # no .yaml suffix
    assert calibration_file(tmp_path / "k.txt")["time_offset_imu_s"] == pytest.approx(-0.002)
    assert calibration_file(euroc_yaml)["camera"]["width_px"] == 752
    (tmp_path / "parameters.yaml").write_text(PARAMETERS_TXT)                          # not by its name
    assert calibration_file(tmp_path / "parameters.yaml")["extrinsics"]["yaw"] == pytest.approx(np.pi / 4)
    (tmp_path / "grid.yaml").write_text("target_type: aprilgrid\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n")
    with pytest.raises(ConfigError, match="a tag board file, not a calibration: give it with --board"):
        calibration_file(tmp_path / "grid.yaml")


def test_calib_file_goes_through_patched_and_resolve(tmp_path):
    """--calib FILE and [calibration] file = ... are the same source, applied over the log's own."""
    p = tmp_path / "camchain-imucam.yaml"
    p.write_text(_kalibr_text(inv_T(T_BS_CAM0), shift=0.004))
    log_own = Calibration.default().patched({"time_offset_twist_s": 0.01}, "log")
    a = resolve(log_own, [(f"--calib {p}", calibration_file(p))])
    b = resolve(log_own, [("config [calibration]", {"file": str(p)})])
    for c in (a, b):
        np.testing.assert_allclose(c.T_body_cam, T_BS_CAM0, atol=1e-9)
        assert c.time_offset_imu_s == pytest.approx(0.004) and c.time_offset_twist_s == pytest.approx(0.01)
        assert dict(c.sources)["camera"] in (f"--calib {p}", str(p)) and dict(c.sources)["time_offset_twist_s"] == "log"


def test_writers_round_trip(tmp_path):
    cam = Camera(K=np.array([[311.05, 0, 201.87], [0, 311.39, 113.62], [0, 0, 1]]), dist=[-0.43, 0.25, 7e-4, -5e-4, -0.09])
    cal = Calibration(camera=cam, time_offset_imu_s=-0.004)
    (tmp_path / "k.yaml").write_text(kalibr_camchain_text(cal))
    back = Calibration.from_dict(calibration_file(tmp_path / "k.yaml"))
    np.testing.assert_allclose(back.T_body_cam, cal.T_body_cam, atol=1e-12)
    np.testing.assert_allclose(back.camera.K, cam.K)
    np.testing.assert_allclose(back.camera.dist, cam.dist)
    assert back.time_offset_imu_s == pytest.approx(-0.004)
    (tmp_path / "cam0").mkdir()
    (tmp_path / "imu0").mkdir()
    (tmp_path / "cam0" / "sensor.yaml").write_text(euroc_camera_yaml_text(cal, 50))
    (tmp_path / "imu0" / "sensor.yaml").write_text(euroc_imu_yaml_text(200, ImuNoise(gyro_sigma=3e-3)))
    back = Calibration.from_dict(calibration_file(tmp_path / "cam0" / "sensor.yaml"))
    np.testing.assert_allclose(back.T_body_cam, cal.T_body_cam, atol=1e-12)
    assert euroc_imu_yaml(tmp_path / "imu0" / "sensor.yaml")[2]["gyro_sigma"] == 3e-3


def test_opencv_yaml_header_and_matrix_tag_are_read(tmp_path):
    p = tmp_path / "sensor.yaml"
    p.write_text("%YAML:1.0\n" + EUROC_CAM0.replace("T_BS:\n", "T_BS: !!opencv-matrix\n"))
    np.testing.assert_allclose(euroc_camera_table(p)[0]["extrinsics"]["T_body_cam"], T_BS_CAM0, atol=1e-9)


@pytest.mark.parametrize("mutate, expect", [
    (lambda s: s.replace("  intrinsics:", "  intrinsic:"), "cam0.intrinsic: unknown key (did you mean 'intrinsics'?)"),
    (lambda s: s.replace("distortion_model: radtan", "distortion_model: equidistant"),
     "cam0.distortion_model: 'equidistant' is not supported"),
    (lambda s: s.replace("cam0:", "camera0:"), "not a calibration file this reads (course parameters.txt, Kalibr "
                                               "camchain-imucam with cam0, or EuRoC sensor.yaml with sensor_type: camera); "
                                               "top-level keys: camera0"),
    (lambda s: s.replace("resolution: [752, 480]", "resolution: [752]"), "cam0.resolution: expected 2 numbers"),
    (lambda s: s.replace("timeshift_cam_imu: 0.0", "timeshift_cam_imu: soon"), "cam0.timeshift_cam_imu: not a number"),
    (lambda s: s.replace("timeshift_cam_imu: 0.0", "timeshift_cam_imu: 3.5"), "is not a clock offset"),
    (lambda s: s.replace("  - [0.0, 0.0, 0.0, 1.0]", "  - [0.0, 0.0, 0.0, 2.0]"), "cam0.T_cam_imu: last row"),
    (lambda s: s.replace("cam0:\n", "cam0:\n  bad: [\n"), "not valid YAML"),
    (lambda s: s.replace("  T_cam_imu:", "  T_cn_cnm1:"), "cam0.T_cam_imu: missing (a camchain without the IMU"),
])
def test_kalibr_errors_are_one_line_naming_file_and_key(tmp_path, mutate, expect):
    p = tmp_path / "camchain-imucam.yaml"
    p.write_text(mutate(_kalibr_text(inv_T(T_BS_CAM0))))
    with pytest.raises(ConfigError) as e:
        calibration_file(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(p)) and expect in msg, msg


def test_euroc_yaml_errors(tmp_path):
    p = tmp_path / "sensor.yaml"
    p.write_text(EUROC_CAM0.replace("distortion_coefficients", "distortion_coeffs"))
    with pytest.raises(ConfigError, match=r"sensor.yaml: distortion_coeffs: unknown key \(did you mean "
                                          r"'distortion_coefficients'"):
        calibration_file(p)
    with pytest.raises(ConfigError, match="calibration: no such file"):
        calibration_file(tmp_path / "nope.yaml")
    p.write_text("foo: 1\n")
    with pytest.raises(ConfigError, match="not a calibration file this reads .* top-level keys: foo"):
        calibration_file(p)


def test_kalibr_timeshift_sign_on_a_simulated_imu_that_lags(tmp_path):
    """The IMU sample stamped t was measured at t - d (the project's convention). Kalibr's prior
    estimate (IccSensors.findTimeshiftCameraImuPrior) finds the lag L that best matches |omega|
    predicted from the camera-time trajectory at the IMU stamps, predicted[n + L], with the
    measured |omega|[n], and says ``shift = -L dT``, 't_imu = t_cam + shift'. It must give +d, and
    the file's shift must come back as time_offset_imu_s = d."""
    d = 0.035
    traj = make("figure8", duration=12.0)
    t = imu_times(1.0, 11.0, 200.0)
    quiet = ImuNoise(gyro_sigma=1e-9, accel_sigma=1e-9, gyro_bias_walk=1e-12, accel_bias_walk=1e-12)
    sim = simulate_imu(traj, t, quiet, (0, 0, 0), (0, 0, 0), np.random.default_rng(0), time_offset_imu_s=d)
    measured = np.linalg.norm(sim.gyro, axis=1)
    predicted = np.linalg.norm(traj.sample(t).omega_body, axis=1)      # camera clock = true time
    n = measured.size

    def match(L):     # a Pearson match per lag (a raw correlation is biased to L = 0 on a short clip)
        a, v = (predicted[L:], measured[:n - L]) if L >= 0 else (predicted[:n + L], measured[-L:])
        return np.corrcoef(a, v)[0, 1]

    lags = np.arange(-40, 41)
    shift = -lags[np.argmax([match(L) for L in lags])] * np.mean(np.diff(t))
    assert shift == pytest.approx(d, abs=0.5 / 200)
    (tmp_path / "k.yaml").write_text(_kalibr_text(inv_T(T_BS_CAM0), shift=float(shift)))
    assert Calibration.from_dict(calibration_file(tmp_path / "k.yaml")).time_offset_imu_s == pytest.approx(d, abs=0.5 / 200)
