"""ROS 1 ``.bag`` files and ROS 2 bag folders (sqlite3 or mcap) as flights, through rosbags.

Topics by role: ``image`` (sensor_msgs/Image mono8, bgr8, rgb8, bgra8, rgba8, mono16, or
CompressedImage), ``imu`` (sensor_msgs/Imu), ``camera_info`` (sensor_msgs/CameraInfo) and
``truth`` (geometry_msgs/PoseStamped, PoseWithCovarianceStamped, TransformStamped or
nav_msgs/Odometry). A role with one topic of its types takes it; several need ``--topics
role=TOPIC,...`` (``topics``); none is an error for ``image`` and an absent stream for the others.
Among several CameraInfo topics the image topic's sibling ``<ns>/camera_info`` is preferred.

Stamps: ``header.stamp`` (the sensor's time), the bag time only where a header stamp is zero
(counted in ``meta['stamps_from_bag_time']``), in seconds of the log's clock (``ns × 1e-9``).
Truth: taken as the body pose in the truth's world (a Vicon object frame that is not the IMU needs
its fixed transform applied first); an Odometry's twist is in its child frame, so
``v_world = R v_child``, and its angular twist is the body's rate. Calibration, as the log's own
(then the run's patches): the camera from the first CameraInfo, the camera-IMU extrinsics from ``/tf_static`` when it links the IMU's and the
image's ``frame_id`` (directly, inverted, or through one common frame).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from frontends.config import FrontendConfig
from frontends.core.calib import Calibration, resolve
from frontends.core.errors import FlightError
from frontends.core.flight import Flight, ImuData, Tags, Truth
from frontends.core.geometry import inv_T, make_T, quat_wxyz_to_R
from frontends.logs.bagio import ROS1_MAGIC, one_line, open_reader, stamp_ns
from frontends.logs.euroc import ns_to_s
from frontends.logs.images import to_grey
from frontends.logs.vicon import _resolve_truth

__all__ = ["read_bag", "parse_topics", "sniff_ros1", "sniff_ros2", "ROLE_TYPES"]

ROLE_TYPES = {
    "image": ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
    "imu": ("sensor_msgs/msg/Imu",),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
    "truth": ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry"),
}
ROLE_NAMES = {"image": "image", "imu": "IMU", "camera_info": "CameraInfo", "truth": "truth"}
_MCAP_MAGIC, _SQLITE_MAGIC = b"\x89MCAP0\r\n", b"SQLite format 3\x00"


def sniff_ros1(path: Path, head: bytes) -> bool:
    return head.startswith(ROS1_MAGIC)


def sniff_ros2(path: Path, head: bytes) -> bool:
    """A folder with metadata.yaml, or a .mcap / .db3 storage file (by its magic: the reader reads
    its folder, or says that the folder's metadata.yaml is missing)."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return head.startswith((_MCAP_MAGIC, _SQLITE_MAGIC))


def parse_topics(spec) -> dict:
    """'image=/cam0/image_raw,imu=/imu0' (or a dict) -> {'image': '/cam0/image_raw', 'imu': '/imu0'}."""
    if isinstance(spec, dict):
        items = [f"{k}={v}" for k, v in spec.items()]
    else:
        items = [s.strip() for s in (spec or "").split(",") if s.strip()]
    out = {}
    for item in items:
        role, eq, topic = item.partition("=")
        role = role.strip()
        if not eq or not topic.strip():
            raise FlightError(f"--topics: expected role=TOPIC, got {item!r}")
        if role not in ROLE_TYPES:
            raise FlightError(f"--topics: unknown role {role!r} (roles: {', '.join(ROLE_TYPES)})")
        out[role] = topic.strip()
    return out


def _pick(path, conns, role, topics):
    """(topic, connections) of one role: by --topics, else by type (one topic), else an error."""
    want = ROLE_TYPES[role]
    by_topic = {}
    for c in conns:
        by_topic.setdefault(c.topic, []).append(c)
    if role in topics:
        t = topics[role]
        if t not in by_topic:
            raise FlightError(f"{path}: --topics {role}={t}: no such topic (topics: {', '.join(sorted(by_topic))})")
        if by_topic[t][0].msgtype not in want:
            raise FlightError(f"{path}: --topics {role}={t}: type {by_topic[t][0].msgtype}, expected {' or '.join(want)}")
        return t, by_topic[t]
    cands = sorted(t for t, cs in by_topic.items() if cs[0].msgtype in want)
    if not cands:
        return None, []
    if len(cands) > 1:
        raise FlightError(f"{path}: {len(cands)} {ROLE_NAMES[role]} topics ({', '.join(cands)}): name one with "
                          f"--topics {role}=TOPIC")
    return cands[0], by_topic[cands[0]]


def _decode_image(msg, msgtype, where):
    if msgtype.endswith("CompressedImage"):
        im = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise FlightError(f"{where}: compressed image ({msg.format!r}) cannot be decoded")
        return to_grey(im, where)
    enc = msg.encoding.lower()
    ch = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4, "mono16": 2, "16uc1": 2}.get(enc)
    if ch is None:
        raise FlightError(f"{where}: image encoding {msg.encoding!r} is not supported (mono8, bgr8, rgb8, bgra8, "
                          "rgba8, mono16)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if step < w * ch or data.size < step * h or h < 1 or w < 1:
        raise FlightError(f"{where}: image data of {data.size} bytes for {w}x{h} {msg.encoding} (step {step})")
    rows = data[:step * h].reshape(h, step)[:, :w * ch]
    if ch == 2:                                     # 16-bit: keep the top byte
        v = rows.reshape(h, w, 2)
        return np.ascontiguousarray(v[:, :, 0] if msg.is_bigendian else v[:, :, 1])
    if ch == 1:
        return rows.reshape(h, w).copy()
    code = {("bgr8", 3): cv2.COLOR_BGR2GRAY, ("rgb8", 3): cv2.COLOR_RGB2GRAY,
            ("bgra8", 4): cv2.COLOR_BGRA2GRAY, ("rgba8", 4): cv2.COLOR_RGBA2GRAY}[(enc, ch)]
    return cv2.cvtColor(np.ascontiguousarray(rows.reshape(h, w, ch)), code)


def _camera_table(msg, where) -> dict:
    K = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), float).reshape(3, 3)
    D = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), float).ravel()
    model = msg.distortion_model or ("plumb_bob" if D.size else "")
    if model in ("plumb_bob", "rational_polynomial", "") and D.size in (0, 4, 5, 8):
        dist = np.zeros(5) if D.size == 0 else D
    else:
        raise FlightError(f"{where}: CameraInfo distortion_model {model!r} with {D.size} coefficients is not "
                          "supported (plumb_bob, rational_polynomial)")
    if not K[0, 0] > 0:
        raise FlightError(f"{where}: CameraInfo K is not set (K[0] = {K[0, 0]}): an uncalibrated camera")
    return {"K": K.tolist(), "dist": dist.tolist(), "width_px": int(msg.width), "height_px": int(msg.height)}


def _tf_chain(tfs: dict, a: str, b: str):
    """T_a_b from static transforms {(parent, child): T_parent_child}: direct, inverse, or via
    one common frame. None when they are not linked that closely."""
    if a == b:
        return np.eye(4)
    edges = dict(tfs)
    for (p, c), T in tfs.items():
        edges[(c, p)] = inv_T(T)
    if (a, b) in edges:
        return edges[(a, b)]
    for (p, c), T in edges.items():
        if p == a and (c, b) in edges:
            return T @ edges[(c, b)]
    return None


def _truth(rows, path, topic) -> Truth:
    a = np.array([r[1:] for r in rows], float)
    tns = np.array([r[0] for r in rows], np.int64)
    o = np.argsort(tns, kind="stable")
    tns, a = tns[o], a[o]
    keep = np.r_[True, np.diff(tns) > 0]
    tns, a = tns[keep], a[keep]
    nq = np.linalg.norm(a[:, 3:7], axis=1)
    if np.any(np.abs(nq - 1) > 1e-3):
        raise FlightError(f"{path}: {topic}: a quaternion of norm {nq[np.argmax(np.abs(nq - 1))]:.4f}")
    R = quat_wxyz_to_R(a[:, 3:7] / nq[:, None])
    v = np.einsum("nij,nj->ni", R, a[:, 7:10]) if np.all(np.isfinite(a[:, 7:10])) else None
    w = a[:, 10:13].copy() if np.all(np.isfinite(a[:, 10:13])) else None      # body rates (child frame)
    return Truth(ns_to_s(tns), a[:, 0:3].copy(), R, v, w)


def read_bag(path, truth=None, config: FrontendConfig | None = None, calib_patches=(), topics=None) -> Flight:
    """Read a ROS 1 .bag or a ROS 2 bag folder into a Flight (see the module docstring)."""
    path = Path(path)
    if path.is_file() and path.suffix != ".bag":
        with open(path, "rb") as f:
            if f.read(len(ROS1_MAGIC)) == ROS1_MAGIC:
                raise FlightError(f"{path}: a ROS 1 bag (#ROSBAG V2.0) must be named *.bag to be read")
    topics = parse_topics(topics)
    reader, bag = open_reader(path)
    try:
        conns = reader.connections
        picked = {"image": _pick(path, conns, "image", topics)}
        img_topic = picked["image"][0]
        if img_topic is None:
            have = ", ".join(sorted({f"{c.topic} ({c.msgtype})" for c in conns})) or "none"
            raise FlightError(f"{path}: no image topic (sensor_msgs/Image or CompressedImage); topics: {have}")
        sibling = img_topic.rsplit("/", 1)[0] + "/camera_info"
        if "camera_info" not in topics and any(c.topic == sibling and c.msgtype in ROLE_TYPES["camera_info"]
                                               for c in conns):
            topics = {**topics, "camera_info": sibling}
        for role in ("camera_info", "imu", "truth"):
            picked[role] = _pick(path, conns, role, topics)
        role_of = {t: r for r, (t, _) in picked.items() if t is not None}
        sel = [c for _, cs in picked.values() for c in cs]
        tf_conns = [c for c in conns if c.topic == "/tf_static" and c.msgtype == "tf2_msgs/msg/TFMessage"]
        images, img_ns, img_frame, imu_rows, imu_frame, truth_rows = [], [], None, [], None, []
        info, tfs, from_bag_time = None, {}, 0
        for c, t_bag, raw in reader.messages(connections=sel + tf_conns):
            try:
                msg = reader.deserialize(raw, c.msgtype)
            except Exception as e:
                raise FlightError(f"{path}: {c.topic}: message at {t_bag} ns cannot be decoded: {one_line(e)}") from None
            if c.msgtype == "tf2_msgs/msg/TFMessage":
                for tf in msg.transforms:
                    q, tv = tf.transform.rotation, tf.transform.translation
                    tfs[(tf.header.frame_id, tf.child_frame_id)] = make_T(quat_wxyz_to_R([q.w, q.x, q.y, q.z]),
                                                                          [tv.x, tv.y, tv.z])
                continue
            ns = stamp_ns(msg.header.stamp)
            if ns == 0:
                ns, from_bag_time = int(t_bag), from_bag_time + 1
            role = role_of[c.topic]
            where = f"{path}: {c.topic} @ {ns} ns"
            if role == "image":
                images.append(_decode_image(msg, c.msgtype, where))
                img_ns.append(ns)
                img_frame = msg.header.frame_id
            elif role == "camera_info":
                if info is None:
                    info = _camera_table(msg, where)
            elif role == "imu":
                g, a = msg.angular_velocity, msg.linear_acceleration
                imu_rows.append((ns, g.x, g.y, g.z, a.x, a.y, a.z))
                imu_frame = msg.header.frame_id
            else:
                v = w = (np.nan,) * 3
                if c.msgtype.endswith("TransformStamped"):
                    q, p = msg.transform.rotation, msg.transform.translation
                else:
                    pose = msg.pose.pose if c.msgtype.endswith(("Odometry", "PoseWithCovarianceStamped")) else msg.pose
                    q, p = pose.orientation, pose.position
                    if c.msgtype.endswith("Odometry"):
                        lv, av = msg.twist.twist.linear, msg.twist.twist.angular
                        v, w = (lv.x, lv.y, lv.z), (av.x, av.y, av.z)
                truth_rows.append((ns, p.x, p.y, p.z, q.w, q.x, q.y, q.z, *v, *w))
    finally:
        reader.close()

    if not img_ns:
        raise FlightError(f"{path}: {img_topic}: no messages")
    order = np.argsort(np.array(img_ns, np.int64), kind="stable")
    img_ns = np.array(img_ns, np.int64)[order]
    images = [images[i] for i in order]
    dup = np.flatnonzero(np.diff(img_ns) == 0)
    if dup.size:
        raise FlightError(f"{path}: {img_topic}: two images with the stamp {img_ns[dup[0]]} ns")
    imu = None
    if imu_rows:
        a = np.array(imu_rows, float)
        ins = np.array([r[0] for r in imu_rows], np.int64)
        o = np.argsort(ins, kind="stable")
        ins, a = ins[o], a[o]
        last = np.r_[ins[1:] != ins[:-1], True]         # repeated stamps: the later sample wins
        imu = ImuData(ns_to_s(ins[last]), a[last, 1:4], a[last, 4:7])
    tr = _truth(truth_rows, path, picked["truth"][0]) if truth_rows else None
    if truth is not None:
        tr = _resolve_truth(truth, (config or FrontendConfig()).euler)

    calib, table = Calibration.default(), {}
    if info is not None:
        table["camera"] = info
    T_body_cam = _tf_chain(tfs, imu_frame, img_frame) if (imu_frame and img_frame) else None
    if T_body_cam is not None:
        table["extrinsics"] = {"T_body_cam": T_body_cam.tolist()}
    if table:
        what = " + ".join(w for w, has in (("CameraInfo", info is not None), ("/tf_static", T_body_cam is not None)) if has)
        calib = calib.patched(table, f"{path} ({what})")
    if calib_patches:
        calib = resolve(calib, calib_patches)
    cam = calib.camera
    for k in (0, len(images) - 1):
        if images[k].shape != (cam.height_px, cam.width_px):
            raise FlightError(f"{path}: {img_topic}: image {k} is {images[k].shape[1]}x{images[k].shape[0]}, the "
                              f"calibration says {cam.width_px}x{cam.height_px}")
    ros = 2 if reader.is2 else 1
    meta = {"format": f"ros{ros} bag", "path": str(path), "ros_version": ros,
            "topics": {r: t for t, r in role_of.items()}, "stamps_from_bag_time": from_bag_time,
            "first_stamp_ns": int(img_ns[0])}
    name = path.stem if path.suffix in (".bag", ".db3", ".mcap") else path.name
    return Flight(name=name, t=ns_to_s(img_ns), tags=[Tags.empty() for _ in images], calib=calib, images=images,
                  imu=imu, truth=tr, meta=meta)
