"""Calibration files of the field as ``[calibration]`` tables: Kalibr ``camchain-imucam`` YAML and
EuRoC/ASL ``sensor.yaml`` (read and written). ``frontends.core.calib.calibration_file`` picks the
format by content (a course ``parameters.txt`` too) and ``Calibration.patched`` applies the table.

Frames and signs (the reason this module exists):

- Kalibr ``T_cam_imu`` maps IMU coordinates into the camera: ``p_cam = T_cam_imu @ p_imu``. The
  project's body frame is the IMU, so ``T_body_cam = inv(T_cam_imu)``.
- EuRoC ``T_BS`` maps sensor coordinates into the dataset's body frame B: ``p_B = T_BS @ p_S``.
  In EuRoC the body frame is the IMU (imu0's T_BS is the identity), but a file may say otherwise,
  so ``T_body_cam = inv(T_BS_imu) @ T_BS_cam`` (imu0's yaml when present, else the identity).
- Kalibr ``timeshift_cam_imu`` = s with ``t_imu = t_cam + s`` (kalibr IccSensors.py: the camera
  observation stamped t_cam is evaluated on the IMU-time pose spline at ``t_cam + s``): an event
  that the camera stamps t is stamped ``t + s`` by the IMU. The project's ``time_offset_imu_s = d``
  means "the IMU sample stored with stamp t was measured at t - d" on the image clock: the same
  event, imaged at t, is in the IMU sample stamped ``t + d``. Hence **d = s, same sign**
  (tests/unit/test_calibfiles.py checks it on a simulated IMU whose stamps lag, with the lag
  convention of Kalibr's own prior estimator).
- Distortion: Kalibr ``radtan`` [k1, k2, r1, r2] and EuRoC ``radial-tangential`` [k1, k2, p1, p2]
  are OpenCV's (k1, k2, p1, p2); ``none`` is no distortion. ``equidistant`` (Kalibr's fisheye),
  ``fov``, ``omni`` and ``ds`` are other models the project's Camera cannot express: refused.
  Kalibr, EuRoC, ROS and OpenCV agree on pixel coordinates (0, 0 = centre of the top-left pixel).
- Intrinsics ``[fu, fv, pu, pv]`` = K's fx, fy, cx, cy (no skew).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from frontends.core.errors import ConfigError
from frontends.core.geometry import inv_T
from frontends.core.yamlfiles import (as_float, as_floats, as_matrix, check_keys, check_rigid, dump_yaml, join,
                                      load_yaml, need)

__all__ = ["kalibr_table", "kalibr_camchain_text", "euroc_camera_table", "euroc_imu_yaml", "euroc_body_T",
           "euroc_camera_yaml_text", "euroc_imu_yaml_text", "euroc_body_yaml_text", "yaml_calibration_table",
           "IMU_NOISE_KEYS"]

KALIBR_CAM_KEYS = {"T_cam_imu", "T_cn_cnm1", "cam_overlaps", "camera_model", "distortion_coeffs",
                   "distortion_model", "intrinsics", "resolution", "rostopic", "timeshift_cam_imu", "line_delay"}
EUROC_CAM_KEYS = {"sensor_type", "comment", "T_BS", "rate_hz", "resolution", "camera_model", "intrinsics",
                  "distortion_model", "distortion_coefficients"}
EUROC_IMU_KEYS = {"sensor_type", "comment", "T_BS", "rate_hz", "gyroscope_noise_density", "gyroscope_random_walk",
                  "accelerometer_noise_density", "accelerometer_random_walk"}
EUROC_BODY_KEYS = {"sensor_type", "comment", "T_BS"}
# EuRoC imu0/sensor.yaml name -> the project's [imu] setting (the same continuous-time units)
IMU_NOISE_KEYS = {"gyroscope_noise_density": "gyro_sigma", "gyroscope_random_walk": "gyro_bias_walk",
                  "accelerometer_noise_density": "accel_sigma", "accelerometer_random_walk": "accel_bias_walk"}
_RADTAN = {"radtan", "radial-tangential", "plumb_bob"}
MAX_SHIFT_S = 1.0


# ---------------------------------------------------------------------------------------------
# pieces shared by both formats
# ---------------------------------------------------------------------------------------------
def _camera(path, where, model, intrinsics, dist_model, dist, resolution, dist_key, error) -> dict:
    if model != "pinhole":
        raise error(f"{path}: {join(where, 'camera_model')}: {model!r} is not supported (only 'pinhole')")
    fu, fv, pu, pv = as_floats(intrinsics, 4, join(where, "intrinsics"), path, error)
    if not (fu > 0 and fv > 0):
        raise error(f"{path}: {join(where, 'intrinsics')}: focal lengths must be > 0, got {fu}, {fv}")
    if dist_model in _RADTAN:
        d = as_floats(dist, None, join(where, dist_key), path, error)
        if d.size not in (4, 5):
            raise error(f"{path}: {join(where, dist_key)}: {dist_model} takes 4 (k1 k2 p1 p2) or 5 (+k3) "
                        f"coefficients, got {d.size}")
    elif dist_model == "none":
        d = np.zeros(5)
    else:
        raise error(f"{path}: {join(where, 'distortion_model')}: {dist_model!r} is not supported by the camera "
                    "model (OpenCV radial-tangential k1 k2 p1 p2 [k3], or 'none')")
    w, h = as_floats(resolution, 2, join(where, "resolution"), path, error)
    if not (1 <= w <= 20000 and 1 <= h <= 20000 and w == int(w) and h == int(h)):
        raise error(f"{path}: {join(where, 'resolution')}: expected [width, height] in pixels, got {resolution}")
    return {"K": [[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]], "dist": d.tolist(),
            "width_px": int(w), "height_px": int(h)}


def _intrinsics(camera) -> list:
    K = camera.K
    if abs(K[0, 1]) > 1e-12:
        raise ConfigError(f"camera: skew K[0,1] = {K[0, 1]} cannot be written as [fu, fv, pu, pv]")
    return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]


def _dist_list(camera) -> list:
    d = [float(x) for x in camera.dist]
    if len(d) == 5 and d[4] == 0.0:
        d = d[:4]               # Kalibr / EuRoC radtan is 4 coefficients
    if len(d) not in (4, 5):
        raise ConfigError(f"camera: {len(d)} distortion coefficients cannot be written as radial-tangential")
    return d


# ---------------------------------------------------------------------------------------------
# Kalibr
# ---------------------------------------------------------------------------------------------
def kalibr_table(path, cam: str = "cam0", error=ConfigError, data: dict | None = None) -> dict:
    """A Kalibr ``camchain-imucam-*.yaml`` -> ``[calibration]`` table of camera ``cam``: its
    intrinsics, ``T_body_cam = inv(T_cam_imu)`` and ``time_offset_imu_s = timeshift_cam_imu``.
    Unknown keys, a plain camchain (no T_cam_imu) and other camera models are errors."""
    path = Path(path)
    d = load_yaml(path, "Kalibr camchain", error) if data is None else data
    for k in d:
        if not (isinstance(k, str) and k.startswith("cam") and k[3:].isdigit()):
            raise error(f"{path}: {k}: unknown key (a Kalibr camchain has cam0, cam1, ...)")
    if cam not in d:
        raise error(f"{path}: {cam}: missing (cameras in the file: {', '.join(map(str, d)) or 'none'})")
    c = d[cam]
    check_keys(c, KALIBR_CAM_KEYS, cam, path, error)
    if "T_cam_imu" not in c:
        raise error(f"{path}: {cam}.T_cam_imu: missing (a camchain without the IMU: use Kalibr's camchain-imucam file)")
    camera = _camera(path, cam, need(c, "camera_model", cam, path, error), need(c, "intrinsics", cam, path, error),
                     need(c, "distortion_model", cam, path, error), need(c, "distortion_coeffs", cam, path, error),
                     need(c, "resolution", cam, path, error), "distortion_coeffs", error)
    T_cam_imu = check_rigid(as_matrix(c["T_cam_imu"], f"{cam}.T_cam_imu", path, error=error), f"{cam}.T_cam_imu",
                            path, error)
    shift = c.get("timeshift_cam_imu", 0.0)
    if isinstance(shift, bool) or not isinstance(shift, (int, float)):
        raise error(f"{path}: {cam}.timeshift_cam_imu: not a number: {shift!r}")
    if not abs(shift) <= MAX_SHIFT_S:
        raise error(f"{path}: {cam}.timeshift_cam_imu: {shift} s is not a clock offset (|s| <= {MAX_SHIFT_S:g} s)")
    return {"camera": camera, "extrinsics": {"T_body_cam": inv_T(T_cam_imu).tolist()},
            "time_offset_imu_s": float(shift)}


def kalibr_camchain_text(calib, rostopic: str = "/cam0/image_raw") -> str:
    """A Kalibr camchain-imucam YAML of a ``Calibration`` (camera, extrinsics, IMU time offset)."""
    d = {"cam0": {
        "T_cam_imu": inv_T(calib.T_body_cam).tolist(),
        "cam_overlaps": [],
        "camera_model": "pinhole",
        "distortion_coeffs": _dist_list(calib.camera),
        "distortion_model": "radtan",
        "intrinsics": _intrinsics(calib.camera),
        "resolution": [int(calib.camera.width_px), int(calib.camera.height_px)],
        "rostopic": rostopic,
        "timeshift_cam_imu": float(calib.time_offset_imu_s),   # same sign: see the module docstring
    }}
    return dump_yaml(d)


# ---------------------------------------------------------------------------------------------
# EuRoC / ASL sensor.yaml
# ---------------------------------------------------------------------------------------------
def _T_BS(d, path, error) -> np.ndarray:
    return check_rigid(as_matrix(need(d, "T_BS", "", path, error), "T_BS", path, error=error), "T_BS", path, error)


def euroc_imu_yaml(path, error=ConfigError) -> tuple[np.ndarray, float | None, dict]:
    """imu0/sensor.yaml -> (T_B_imu, rate_hz or None, {[imu] setting: value} of the noise it gives)."""
    path = Path(path)
    d = load_yaml(path, "EuRoC sensor.yaml", error)
    check_keys(d, EUROC_IMU_KEYS, "", path, error)
    if d.get("sensor_type", "imu") != "imu":
        raise error(f"{path}: sensor_type: {d.get('sensor_type')!r}, expected 'imu'")
    noise = {}
    for k, setting in IMU_NOISE_KEYS.items():
        if k in d:
            v = as_float(d[k], k, path, error)
            if not v > 0:
                raise error(f"{path}: {k}: must be > 0, got {v}")
            noise[setting] = v
    rate = as_float(d["rate_hz"], "rate_hz", path, error) if "rate_hz" in d else None
    return (_T_BS(d, path, error) if "T_BS" in d else np.eye(4)), rate, noise


def euroc_body_T(path, error=ConfigError) -> np.ndarray:
    """T_BS of a vicon0 / state_groundtruth_estimate0 / leica0 sensor.yaml (identity if absent)."""
    path = Path(path)
    d = load_yaml(path, "EuRoC sensor.yaml", error)
    check_keys(d, EUROC_BODY_KEYS, "", path, error)
    return _T_BS(d, path, error) if "T_BS" in d else np.eye(4)


def euroc_camera_table(path, imu_yaml=None, error=ConfigError, data: dict | None = None) -> tuple[dict, dict]:
    """cam0/sensor.yaml (+ imu0/sensor.yaml for the body frame, when given) -> (``[calibration]``
    table, info: camera ``rate_hz``, IMU ``imu_rate_hz`` and ``imu_noise`` as [imu] settings)."""
    path = Path(path)
    d = load_yaml(path, "EuRoC sensor.yaml", error) if data is None else data
    check_keys(d, EUROC_CAM_KEYS, "", path, error)
    if d.get("sensor_type", "camera") != "camera":
        raise error(f"{path}: sensor_type: {d.get('sensor_type')!r}, expected 'camera'")
    camera = _camera(path, "", need(d, "camera_model", "", path, error), need(d, "intrinsics", "", path, error),
                     d.get("distortion_model", "radial-tangential"),
                     need(d, "distortion_coefficients", "", path, error), need(d, "resolution", "", path, error),
                     "distortion_coefficients", error)
    T_B_cam = _T_BS(d, path, error)
    T_B_imu, imu_rate, noise = (np.eye(4), None, {}) if imu_yaml is None else euroc_imu_yaml(imu_yaml, error)
    info = {"rate_hz": as_float(d["rate_hz"], "rate_hz", path, error) if "rate_hz" in d else None,
            "imu_rate_hz": imu_rate, "imu_noise": noise}
    return {"camera": camera, "extrinsics": {"T_body_cam": (inv_T(T_B_imu) @ T_B_cam).tolist()}}, info


def _euroc_T(T) -> dict:
    return {"cols": 4, "rows": 4, "data": [float(v) for v in np.asarray(T, float).ravel()]}


def euroc_camera_yaml_text(calib, rate_hz: float, comment: str = "tagsmooth camera") -> str:
    d = {"sensor_type": "camera", "comment": comment, "T_BS": _euroc_T(calib.T_body_cam), "rate_hz": float(rate_hz),
         "resolution": [int(calib.camera.width_px), int(calib.camera.height_px)], "camera_model": "pinhole",
         "intrinsics": _intrinsics(calib.camera), "distortion_model": "radial-tangential",
         "distortion_coefficients": _dist_list(calib.camera)}
    return dump_yaml(d, "# General sensor definitions.")


def euroc_imu_yaml_text(rate_hz: float, imu_noise=None, comment: str = "tagsmooth IMU") -> str:
    """imu0/sensor.yaml; ``imu_noise``: an ``ImuNoise`` (its densities, the same units)."""
    d = {"sensor_type": "imu", "comment": comment, "T_BS": _euroc_T(np.eye(4)), "rate_hz": float(rate_hz)}
    if imu_noise is not None:
        for k, setting in IMU_NOISE_KEYS.items():
            d[k] = float(getattr(imu_noise, setting))
    return dump_yaml(d, "#Default imu sensor yaml file")


def euroc_body_yaml_text(sensor_type: str, T_BS=None, comment: str = "") -> str:
    return dump_yaml({"sensor_type": sensor_type, "comment": comment,
                      "T_BS": _euroc_T(np.eye(4) if T_BS is None else T_BS)})


# ---------------------------------------------------------------------------------------------
# --calib FILE (YAML): Kalibr or EuRoC, by content
# ---------------------------------------------------------------------------------------------
def yaml_calibration_table(path, error=ConfigError, data: dict | None = None) -> dict:
    """A YAML calibration file -> ``[calibration]`` table: a Kalibr camchain-imucam (top-level
    cam0, cam1, ...) or an EuRoC camera ``sensor.yaml`` (``sensor_type: camera``; the
    ``../imu0/sensor.yaml`` beside it gives the body frame when present)."""
    path = Path(path)
    d = load_yaml(path, "calibration file", error) if data is None else data
    if any(isinstance(k, str) and k.startswith("cam") and k[3:].isdigit() for k in d):
        return kalibr_table(path, error=error, data=d)
    if d.get("sensor_type") == "camera" or ("T_BS" in d and "intrinsics" in d):
        imu = path.parent.parent / "imu0" / "sensor.yaml"
        return euroc_camera_table(path, imu if imu.is_file() else None, error, data=d)[0]
    if {"target_type", "bodies", "tags"} & set(d):
        raise error(f"{path}: file: a tag board file, not a calibration: give it with --board")
    raise error(f"{path}: file: not a calibration file this reads (course parameters.txt, Kalibr camchain-imucam "
                f"with cam0, or EuRoC sensor.yaml with sensor_type: camera); top-level keys: "
                f"{', '.join(map(str, d)) or 'none'}")
