"""Writing a flight as an EuRoC/ASL folder (the layout ``frontends.logs.euroc`` reads): images as
PNG, the IMU at its own rate, the truth as ``state_groundtruth_estimate0`` (and optionally
``vicon0``), the calibration as the sensor.yaml files.

Values are written with ``repr(float)``, so a round trip is bit-exact; stamps are integer
nanoseconds, ``round(t × 1e9) + origin_ns``. EuRoC has no field for an IMU time offset: a
calibration with one is refused (Kalibr's camchain-imucam holds it: ``kalibr_camchain_text``).
The folder is built beside OUT and renamed into place, so a reader never sees half of one.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from frontends.core.calibfiles import euroc_body_yaml_text, euroc_camera_yaml_text, euroc_imu_yaml_text
from frontends.core.errors import OutputError
from frontends.core.geometry import R_to_quat_wxyz
from frontends.logs.euroc import CAM_HEADER, GT_HEADER, IMU_HEADER, VICON_HEADER, s_to_ns

__all__ = ["write_euroc", "check_new_folder"]


def check_new_folder(out: Path) -> None:
    """OUT must be absent or an empty folder (a writer never mixes its files with others')."""
    if out.is_symlink() or (out.exists() and (not out.is_dir() or any(out.iterdir()))):
        raise OutputError(f"{out}: exists and is not an empty folder: choose a new path")


def _csv(path: Path, header: str, ns, rows) -> None:
    lines = [header] + [f"{int(n)}," + ",".join(repr(float(v)) for v in r) for n, r in zip(ns, rows)]
    path.write_text("\n".join(lines) + "\n")


def _at(t_src, a, t):
    if a is None or t_src is None or len(t_src) < 1:
        return np.zeros((len(t), 3))
    a = np.asarray(a, float)
    return np.column_stack([np.interp(t, t_src, a[:, i]) for i in range(3)])


def write_euroc(out, flight, imu_noise=None, origin_ns: int = 0, vicon: bool = False) -> Path:
    """Write ``flight`` as OUT/mav0 (OUT absent or empty). ``imu_noise``: the ``ImuNoise`` for
    imu0/sensor.yaml (the simulator's). The true IMU biases (``flight.meta['bias_gyro'|
    'bias_accel']`` at the packets, when the simulator gave them) go to the ground-truth file;
    zeros otherwise. Returns OUT/mav0."""
    out = Path(out)
    check_new_folder(out)
    if flight.images is None or any(im is None for im in flight.images):
        raise OutputError(f"{out}: an EuRoC/ASL folder needs an image in every packet ({flight.name} has "
                          f"{'none' if flight.images is None else 'gaps'})")
    if flight.calib.time_offset_imu_s:
        raise OutputError(f"{out}: EuRoC has no field for the IMU time offset "
                          f"({flight.calib.time_offset_imu_s * 1e3:.1f} ms): write a ROS bag with a Kalibr camchain")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    except OSError as e:
        raise OutputError(f"{out}: cannot write here: {e.strerror or e}") from None
    try:
        m = tmp / "mav0"
        cdir = m / "cam0"
        (cdir / "data").mkdir(parents=True)
        ns = s_to_ns(flight.t, origin_ns)
        for n, im in zip(ns, flight.images):
            if not cv2.imwrite(str(cdir / "data" / f"{int(n)}.png"), im):
                raise OutputError(f"{cdir / 'data' / f'{int(n)}.png'}: cannot write the image")
        (cdir / "data.csv").write_text("\n".join([CAM_HEADER] + [f"{int(n)},{int(n)}.png" for n in ns]) + "\n")
        rate = (len(flight) - 1) / flight.duration if flight.duration > 0 else 20.0
        (cdir / "sensor.yaml").write_text(euroc_camera_yaml_text(flight.calib, round(rate, 3)))
        if flight.has_imu:
            imu = flight.imu
            (m / "imu0").mkdir()
            _csv(m / "imu0" / "data.csv", IMU_HEADER, s_to_ns(imu.t, origin_ns), np.column_stack([imu.gyro, imu.accel]))
            (m / "imu0" / "sensor.yaml").write_text(euroc_imu_yaml_text(round(imu.rate_hz, 3) or 200.0, imu_noise))
        tr = flight.truth
        if tr is not None:
            q = R_to_quat_wxyz(tr.R_world_body)
            v = tr.v_world if tr.v_world is not None else np.zeros((len(tr), 3))
            meta = flight.meta
            bg, ba = (_at(flight.t, meta.get(k), tr.t) for k in ("bias_gyro", "bias_accel"))
            gns = s_to_ns(tr.t, origin_ns)
            gdir = m / "state_groundtruth_estimate0"
            gdir.mkdir()
            _csv(gdir / "data.csv", GT_HEADER, gns, np.column_stack([tr.p_world_body, q, v, bg, ba]))
            (gdir / "sensor.yaml").write_text(euroc_body_yaml_text("visual-inertial", None,
                                                                   "ground truth of the body (= IMU)"))
            if vicon:
                (m / "vicon0").mkdir()
                _csv(m / "vicon0" / "data.csv", VICON_HEADER, gns, np.column_stack([tr.p_world_body, q]))
                (m / "vicon0" / "sensor.yaml").write_text(euroc_body_yaml_text("visual-inertial", None,
                                                                           "Vicon markers = body"))
        if out.exists():
            out.rmdir()                 # empty (checked): replaced by the finished folder
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out / "mav0"
