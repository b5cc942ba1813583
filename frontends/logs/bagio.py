"""ROS 1 ``.bag`` files and ROS 2 bag folders through ``rosbags`` (pure Python, Apache-2.0; no ROS
install): message building, an atomic writer, and opening a bag to read.

rosbags 0.11 API used:

- types: ``get_typestore(Stores.ROS1_NOETIC)`` for ROS 1, ``get_typestore(Stores.ROS2_HUMBLE)``
  for ROS 2; message classes ``ts.types['sensor_msgs/msg/Image'](...)`` (rosbags spells ROS 1
  types the ROS 2 way too); ``ts.serialize_ros1(msg, type)`` / ``ts.serialize_cdr(msg, type)``.
  Differences that bite: ROS 1 ``std_msgs/Header`` has ``seq``; ROS 1 CameraInfo has ``D K R P``,
  ROS 2 ``d k r p``; the noetic store has no ``tf2_msgs/TFMessage`` (registered here from its
  one-line definition); stamps are ``builtin_interfaces/msg/Time(sec, nanosec)`` in both.
- writing: ``rosbags.rosbag1.Writer(path)`` (a file), ``rosbags.rosbag2.Writer(path, version=9,
  storage_plugin=StoragePlugin.SQLITE3 | MCAP)`` (a folder with metadata.yaml and one .db3/.mcap);
  ``add_connection(topic, msgtype, typestore=ts)`` then ``write(conn, t_ns, raw)``. Both refuse an
  existing path: ``BagWriter`` writes into a fresh folder beside the target and renames on success.
- reading: ``rosbags.highlevel.AnyReader([path])`` reads either (a ``.bag`` suffix: ROS 1) with a
  typestore built from the definitions stored in the bag; ``connections`` (topic, msgtype),
  ``messages(connections=...)`` -> (connection, bag time ns, raw), ``deserialize(raw, msgtype)``.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from frontends.core.errors import FlightError, OutputError, UsageError
from frontends.core.geometry import R_to_quat_wxyz

__all__ = ["Messages", "BagWriter", "open_reader", "stamp_ns", "STORAGES", "ROS1_MAGIC", "one_line", "require_rosbags"]

STORAGES = ("mcap", "sqlite3")
ROS1_MAGIC = b"#ROSBAG V2.0"


def one_line(e) -> str:
    s = str(e).strip().splitlines()
    return (s[0] if s else type(e).__name__)[:300]


def require_rosbags() -> None:
    """rosbags is an extra (``pip install -e '.[ros]'``: five packages a user without bags never
    needs): without it, one line saying what to install, before anything is read or written."""
    import importlib.util
    if importlib.util.find_spec("rosbags") is None:
        raise UsageError("ROS bags need the rosbags package: pip install -e '.[ros]' (or pip install 'rosbags>=0.11')")


def typestore(ros1: bool):
    require_rosbags()
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


class Messages:
    """Builds messages of one typestore (ROS 1 or ROS 2 flavour)."""

    def __init__(self, ros1: bool):
        self.ros1 = ros1
        self.ts = typestore(ros1)
        self.T = self.ts.types
        self.seq = 0

    def serialize(self, msg, msgtype):
        return self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)

    def stamp(self, ns: int):
        ns = int(ns)
        return self.T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)

    def header(self, ns, frame_id):
        H = self.T["std_msgs/msg/Header"]
        if self.ros1:
            self.seq += 1
            return H(seq=self.seq, stamp=self.stamp(ns), frame_id=frame_id)
        return H(stamp=self.stamp(ns), frame_id=frame_id)

    def vec3(self, v):
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def point(self, v):
        return self.T["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, R):
        w, x, y, z = R_to_quat_wxyz(R)
        return self.T["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w))

    def pose(self, R, p):
        return self.T["geometry_msgs/msg/Pose"](position=self.point(p), orientation=self.quat(R))

    def image(self, ns, frame_id, img, encoding="mono8"):
        img = np.ascontiguousarray(img)
        if encoding == "mono8":
            data = img
        elif encoding == "bgr8":
            import cv2
            data = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img
        else:
            raise FlightError(f"bag: image encoding {encoding!r} is not written (mono8, bgr8)")
        h, w = data.shape[:2]
        ch = 1 if data.ndim == 2 else data.shape[2]
        return self.T["sensor_msgs/msg/Image"](header=self.header(ns, frame_id), height=h, width=w, encoding=encoding,
                                               is_bigendian=0, step=w * ch, data=data.reshape(-1).astype(np.uint8))

    def camera_info(self, ns, frame_id, cam):
        K = cam.K.astype(float)
        d, model = np.zeros(5), "plumb_bob"
        d[:min(5, cam.dist.size)] = cam.dist[:5]
        if cam.dist.size == 8:
            d, model = cam.dist.astype(float), "rational_polynomial"
        P = np.hstack([K, np.zeros((3, 1))])
        kw = dict(header=self.header(ns, frame_id), height=cam.height_px, width=cam.width_px, distortion_model=model,
                  binning_x=0, binning_y=0,
                  roi=self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                                 do_rectify=False))
        arrays = {"d": d, "k": K.ravel(), "r": np.eye(3).ravel(), "p": P.ravel()}
        kw.update({(k.upper() if self.ros1 else k): v.astype(float) for k, v in arrays.items()})
        return self.T["sensor_msgs/msg/CameraInfo"](**kw)

    def imu(self, ns, frame_id, gyro, accel, sigma_gyro=0.0, sigma_accel=0.0):
        no_orientation = np.zeros(9)
        no_orientation[0] = -1.0               # sensor_msgs/Imu: element 0 = -1: no orientation estimate
        return self.T["sensor_msgs/msg/Imu"](
            header=self.header(ns, frame_id),
            orientation=self.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=no_orientation,
            angular_velocity=self.vec3(gyro), angular_velocity_covariance=(sigma_gyro**2 * np.eye(3)).ravel(),
            linear_acceleration=self.vec3(accel), linear_acceleration_covariance=(sigma_accel**2 * np.eye(3)).ravel())

    def pose_stamped(self, ns, frame_id, R, p):
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(ns, frame_id), pose=self.pose(R, p))

    def transform_stamped(self, ns, frame_id, child, R, p):
        tf = self.T["geometry_msgs/msg/Transform"](translation=self.vec3(p), rotation=self.quat(R))
        return self.T["geometry_msgs/msg/TransformStamped"](header=self.header(ns, frame_id), child_frame_id=child,
                                                            transform=tf)

    def odometry(self, ns, frame_id, child, R, p, v_body, pose_cov=None, twist_cov=None, omega_body=None):
        """nav_msgs/Odometry: pose in ``frame_id``, twist in ``child`` (the body): ``v_body``."""
        pc = np.zeros(36) if pose_cov is None else np.asarray(pose_cov, float).ravel()
        tc = np.zeros(36) if twist_cov is None else np.asarray(twist_cov, float).ravel()
        twist = self.T["geometry_msgs/msg/Twist"](linear=self.vec3(v_body),
                                                  angular=self.vec3(np.zeros(3) if omega_body is None else omega_body))
        return self.T["nav_msgs/msg/Odometry"](
            header=self.header(ns, frame_id), child_frame_id=child,
            pose=self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(R, p), covariance=pc),
            twist=self.T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=tc))

    def tf_message(self, transforms):
        return self.T["tf2_msgs/msg/TFMessage"](transforms=transforms)


class BagWriter:
    """One writer for both ROS versions: ``add(topic, msgtype)``, ``write(conn, ns, msg)``. Written
    in a fresh folder beside the target and renamed into place when the block ends without an
    error (a reader never sees half a bag); ``replace=True`` swaps an existing bag for the new one
    by renames (the caller has checked that it may)."""

    def __init__(self, path, version: int = 2, storage: str = "mcap", replace: bool = False):
        require_rosbags()
        self.path = Path(path)
        if version not in (1, 2):
            raise OutputError(f"{self.path}: ROS version must be 1 or 2, got {version}")
        if storage not in STORAGES:
            raise OutputError(f"{self.path}: storage must be one of {', '.join(STORAGES)}, got {storage!r}")
        if version == 1 and self.path.suffix != ".bag":
            raise OutputError(f"{self.path}: a ROS 1 bag must be a .bag file")
        if (self.path.exists() or self.path.is_symlink()) and not replace:
            raise OutputError(f"{self.path}: exists already, not overwriting")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))
        except OSError as e:
            raise OutputError(f"{self.path}: cannot write here: {e.strerror or e}") from None
        self.version, self.storage, self.replace = version, storage, replace
        self.msgs = Messages(ros1=version == 1)
        self.tmp = self.tmpdir / self.path.name
        if version == 1:
            from rosbags.rosbag1 import Writer
            self.w = Writer(self.tmp)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer
            self.w = Writer(self.tmp, version=9,
                            storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self.w.open()

    def add(self, topic, msgtype):
        return self.w.add_connection(topic, msgtype, typestore=self.msgs.ts)

    def write(self, conn, ns, msg):
        self.w.write(conn, int(ns), self.msgs.serialize(msg, conn.msgtype))

    def close(self, ok: bool = True):
        try:
            self.w.close()
            if ok:
                old = self.tmpdir / ".old"
                if self.replace and (self.path.exists() or self.path.is_symlink()):
                    os.replace(self.path, old)          # then the new one in: two renames
                os.replace(self.tmp, self.path)
        finally:
            shutil.rmtree(self.tmpdir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(ok=exc_type is None)
        return False


def open_reader(path: Path):
    """(an open AnyReader, the bag's path): a ROS 1 .bag file, a ROS 2 bag folder, or a ROS 2
    storage file (.db3 / .mcap) inside its folder. One-line FlightError otherwise."""
    require_rosbags()
    from rosbags.highlevel import AnyReader
    path = Path(path)
    if not path.exists():
        raise FlightError(f"{path}: no such file or folder")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise FlightError(f"{path}: not a ROS 2 bag folder (no metadata.yaml)")
    elif path.suffix != ".bag":
        if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
            path = path.parent                      # a ROS 2 storage file: read its folder
        elif path.suffix in (".db3", ".mcap"):
            raise FlightError(f"{path}: a ROS 2 storage file without its bag folder's metadata.yaml")
        else:
            raise FlightError(f"{path}: not a bag (a ROS 1 bag is a .bag file, a ROS 2 bag a folder)")
    try:
        r = AnyReader([path])
        r.open()
    except Exception as e:      # rosbags raises several types on broken bags
        raise FlightError(f"{path}: cannot open bag: {one_line(e)}") from None
    return r, path
