"""Writing a flight as a ROS 1 ``.bag`` or a ROS 2 bag folder (mcap or sqlite3), the topics that
``frontends.logs.rosbag`` reads and ROS tools know:

    /cam0/image_raw     sensor_msgs/Image (mono8, or bgr8), at the packet stamps
    /cam0/camera_info   sensor_msgs/CameraInfo (plumb_bob K, D; R = I, P = [K | 0]) with each image
    /imu0               sensor_msgs/Imu at the IMU's own stamps (no orientation: covariance[0] = -1;
                        the per-sample noise variances on the diagonals when the simulator gave them)
    /vicon/body         the truth: nav_msgs/Odometry (default: world velocity as the child-frame
                        twist, so velocity errors exist), PoseStamped or TransformStamped
    /tf_static          imu0 -> cam0 = T_body_cam (the extrinsics)

Bag time = header stamp = round(t × 1e9) + origin_ns. Written beside the target and renamed into
place (``frontends.logs.bagio.BagWriter``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from frontends.core.errors import OutputError
from frontends.logs.bagio import BagWriter
from frontends.logs.euroc import s_to_ns

__all__ = ["write_bag", "TRUTH_TYPES"]

TRUTH_TYPES = {"Odometry": "nav_msgs/msg/Odometry", "PoseStamped": "geometry_msgs/msg/PoseStamped",
               "TransformStamped": "geometry_msgs/msg/TransformStamped"}


def write_bag(path, flight, version: int = 2, storage: str = "mcap", truth_type: str = "Odometry",
              encoding: str = "mono8", origin_ns: int = 0, camera_info: bool = True, tf_static: bool = True,
              cam_frame: str = "cam0", imu_frame: str = "imu0", world_frame: str = "world",
              body_frame: str = "body") -> Path:
    """Write ``flight`` as a ROS 1 .bag (version 1) or a ROS 2 bag folder (version 2)."""
    path = Path(path)
    if truth_type not in TRUTH_TYPES:
        raise OutputError(f"{path}: truth type must be one of {', '.join(TRUTH_TYPES)}, got {truth_type!r}")
    if flight.images is None or any(im is None for im in flight.images):
        raise OutputError(f"{path}: a bag of this flight needs an image in every packet")
    events = [(int(n), 1, "image", k) for k, n in enumerate(s_to_ns(flight.t, origin_ns))]
    imu, tr = flight.imu if flight.has_imu else None, flight.truth
    if imu is not None:
        events += [(int(n), 0, "imu", i) for i, n in enumerate(s_to_ns(imu.t, origin_ns))]
    if tr is not None:
        events += [(int(n), 2, "truth", i) for i, n in enumerate(s_to_ns(tr.t, origin_ns))]
    events.sort(key=lambda e: (e[0], e[1]))
    sig = (float(flight.meta.get("imu_sigma_gyro", 0.0)), float(flight.meta.get("imu_sigma_accel", 0.0)))
    with BagWriter(path, version, storage) as bw:
        m, conn = bw.msgs, {}
        conn["image"] = bw.add("/cam0/image_raw", "sensor_msgs/msg/Image")
        if camera_info:
            conn["camera_info"] = bw.add("/cam0/camera_info", "sensor_msgs/msg/CameraInfo")
        if imu is not None:
            conn["imu"] = bw.add("/imu0", "sensor_msgs/msg/Imu")
        if tr is not None:
            conn["truth"] = bw.add("/vicon/body", TRUTH_TYPES[truth_type])
        if tf_static:
            c = bw.add("/tf_static", "tf2_msgs/msg/TFMessage")
            T, n0 = flight.calib.T_body_cam, events[0][0]
            bw.write(c, n0, m.tf_message([m.transform_stamped(n0, imu_frame, cam_frame, T[:3, :3], T[:3, 3])]))
        for n, _, role, i in events:
            if role == "image":
                bw.write(conn["image"], n, m.image(n, cam_frame, flight.images[i], encoding))
                if camera_info:
                    bw.write(conn["camera_info"], n, m.camera_info(n, cam_frame, flight.calib.camera))
            elif role == "imu":
                bw.write(conn["imu"], n, m.imu(n, imu_frame, imu.gyro[i], imu.accel[i], *sig))
            else:
                R, p = tr.R_world_body[i], tr.p_world_body[i]
                if truth_type == "PoseStamped":
                    msg = m.pose_stamped(n, world_frame, R, p)
                elif truth_type == "TransformStamped":
                    msg = m.transform_stamped(n, world_frame, body_frame, R, p)
                else:
                    v = tr.v_world[i] if tr.v_world is not None else np.zeros(3)
                    w = tr.omega[i] if tr.omega is not None else None
                    msg = m.odometry(n, world_frame, body_frame, R, p, R.T @ v, omega_body=w)
                bw.write(conn["truth"], n, msg)
    return path
