"""``--bag OUT``: every estimate as ``nav_msgs/Odometry`` with its covariance, and the truth, in a
ROS 2 bag folder (mcap: what Foxglove opens; ``OUT.bag``: ROS 1) that robot_localization, rviz,
Foxglove and evo (``evo_traj bag2``) read.

Topics ``/tagsmooth/<name>/odometry`` and ``/tagsmooth/truth/odometry``; ``header.frame_id``
``world`` (the mat), ``child_frame_id`` ``body``; stamps = the frame times (``ns = t × 1e9``).
ROS semantics (geometry_msgs/PoseWithCovariance: "x, y, z, rotation about X, Y, Z" of the header
frame, fixed axes; the twist in child_frame_id):

- pose covariance = J P6 J^T with J = [[0, R], [R, 0]]: the project's [rotation, translation]
  right (body) perturbation, T_true = T Exp(xi), gives the world position error R dp_b and the
  rotation about the world axes R dth_b (R_true = R Exp(dth_b) = Exp(R dth_b) R);
- twist.linear = R^T v_world with covariance A P9 A^T, A = [[v_b]x, 0, R^T] (v_b = R^T v_w
  moves with the attitude too); angular twist not estimated: 0 with variance 1e6 (unknown);
- the truth's covariance: diag(sigma_p^2, sigma_r^2) of ``[truth]``.

An existing OUT is replaced only when it is a bag of tagsmooth's own (every topic under
/tagsmooth/); anything else there is refused before the run starts (``check_bag_target``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from frontends.core.errors import OutputError
from frontends.core.geometry import quat_wxyz_to_R, skew
from frontends.logs.bagio import BagWriter, open_reader, require_rosbags, stamp_ns
from frontends.logs.euroc import ns_to_s, s_to_ns

__all__ = ["pose_cov_to_ros", "twist_cov_to_ros", "ros_pose_cov_to_project", "write_odometry_bag", "write_run_bag",
           "read_odometry_bag", "check_bag_target", "PREFIX"]

PREFIX = "/tagsmooth"


def pose_cov_to_ros(R, P) -> np.ndarray:
    """Project covariance (first 6 rows/cols: [rotation, translation], right perturbation) at
    attitude R -> ROS pose covariance 6x6 [x y z, rotation about X Y Z] of the world frame."""
    R = np.asarray(R, float)
    J = np.zeros((6, 6))
    J[0:3, 3:6] = R
    J[3:6, 0:3] = R
    return J @ np.asarray(P, float)[:6, :6] @ J.T


def ros_pose_cov_to_project(R, C6) -> np.ndarray:
    """Inverse of ``pose_cov_to_ros``: ROS 6x6 -> project 6x6 [rot_b, trans_b]."""
    R = np.asarray(R, float)
    Jinv = np.zeros((6, 6))
    Jinv[0:3, 3:6] = R.T
    Jinv[3:6, 0:3] = R.T
    return Jinv @ np.asarray(C6, float) @ Jinv.T


def twist_cov_to_ros(R, v_world, P9) -> np.ndarray:
    """ROS twist covariance 6x6 [v_body, omega] from the 9x9 project covariance."""
    R = np.asarray(R, float)
    A = np.zeros((3, 9))
    A[:, 0:3] = skew(R.T @ np.asarray(v_world, float))
    A[:, 6:9] = R.T
    out = np.zeros((6, 6))
    out[:3, :3] = A @ np.asarray(P9, float) @ A.T
    out[3:, 3:] = 1e6 * np.eye(3)
    return out


def _ours(path: Path) -> bool:
    try:
        reader, _ = open_reader(path)
    except Exception:
        return False
    try:
        topics = {c.topic for c in reader.connections}
    finally:
        reader.close()
    return bool(topics) and all(t.startswith(PREFIX + "/") for t in topics)


def check_bag_target(path, out_dir=None) -> Path:
    """Refuse, before any work, a --bag path tagsmooth may not write: inside the run folder, or an
    existing file or folder that is not a bag of tagsmooth's own; without rosbags, what to install."""
    require_rosbags()
    path = Path(path)
    if out_dir is not None and path.resolve().is_relative_to(Path(out_dir).resolve()):
        raise OutputError(f"{path}: --bag inside --out {out_dir} (the run folder owns only its own files): "
                          "choose a path outside it")
    if path.is_symlink() or (path.exists() and not _ours(path)):
        raise OutputError(f"{path}: exists and is not a bag tagsmooth wrote: choose a new path")
    return path


def write_odometry_bag(path, estimates: dict, truth=None, truth_sigma=(None, None), storage: str = "mcap",
                       frame_id: str = "world", child_frame_id: str = "body", origin_ns: int = 0) -> dict:
    """Write the bag (see the module docstring); ``truth``: the truth at the frame times;
    ``truth_sigma`` = (rotation rad, position m). Returns {topic: message count}."""
    path = Path(path)
    counts = {}
    version = 1 if path.suffix == ".bag" else 2
    with BagWriter(path, version, storage, replace=path.exists()) as bw:
        m = bw.msgs
        for name, est in estimates.items():
            topic = f"{PREFIX}/{name}/odometry"
            c, counts[topic] = bw.add(topic, "nav_msgs/msg/Odometry"), 0
            for k in np.flatnonzero(est.valid):
                R, p = est.R_world_body[k], est.p_world_body[k]
                v = est.v_world[k] if np.all(np.isfinite(est.v_world[k])) else np.zeros(3)
                pc = tc = None
                if est.cov is not None and np.all(np.isfinite(est.cov[k][:6, :6])):
                    pc = pose_cov_to_ros(R, est.cov[k])
                    if np.all(np.isfinite(est.cov[k])):
                        tc = twist_cov_to_ros(R, v, est.cov[k])
                n = int(s_to_ns(est.t[k], origin_ns))
                bw.write(c, n, m.odometry(n, frame_id, child_frame_id, R, p, R.T @ v, pc, tc))
                counts[topic] += 1
        if truth is not None:
            topic = f"{PREFIX}/truth/odometry"
            c, counts[topic] = bw.add(topic, "nav_msgs/msg/Odometry"), 0
            sr, sp = truth_sigma
            pc = None if sr is None or sp is None else np.diag([sp**2] * 3 + [sr**2] * 3)   # isotropic
            for k in range(len(truth.t)):
                R, p = truth.R_world_body[k], truth.p_world_body[k]
                if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
                    continue
                v = truth.v_world[k] if truth.v_world is not None and np.all(np.isfinite(truth.v_world[k])) \
                    else np.zeros(3)
                n = int(s_to_ns(truth.t[k], origin_ns))
                bw.write(c, n, m.odometry(n, frame_id, child_frame_id, R, p, R.T @ v, pc, None))
                counts[topic] += 1
    return counts


def read_odometry_bag(path) -> dict:
    """{topic: {t, p, q_wxyz, v_world, pose_cov (N, 6, 6), twist_cov}} of the Odometry topics."""
    reader, _ = open_reader(Path(path))
    out = {}
    try:
        conns = [c for c in reader.connections if c.msgtype == "nav_msgs/msg/Odometry"]
        for c, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, c.msgtype)
            d = out.setdefault(c.topic, {k: [] for k in ("t", "p", "q_wxyz", "v_world", "pose_cov", "twist_cov")})
            o, p, lv = msg.pose.pose.orientation, msg.pose.pose.position, msg.twist.twist.linear
            d["t"].append(float(ns_to_s(stamp_ns(msg.header.stamp))))
            d["p"].append([p.x, p.y, p.z])
            d["q_wxyz"].append([o.w, o.x, o.y, o.z])
            d["v_world"].append(quat_wxyz_to_R([o.w, o.x, o.y, o.z]) @ np.array([lv.x, lv.y, lv.z]))
            d["pose_cov"].append(np.asarray(msg.pose.covariance, float).reshape(6, 6))
            d["twist_cov"].append(np.asarray(msg.twist.covariance, float).reshape(6, 6))
    finally:
        reader.close()
    return {k: {kk: np.array(vv) for kk, vv in d.items()} for k, d in out.items()}


def write_run_bag(path, result, config=None) -> dict:
    """``write_odometry_bag`` of a run: its estimates and its truth at the frame times (on the
    log's clock: ``[truth] time_offset_s`` applied), the truth's noise of ``[truth]``."""
    from graph.evaluation.against_truth import shifted_truth, truth_noise_settings
    s, _ = truth_noise_settings(getattr(config, "truth", None), result.flight)
    truth = None
    if result.flight.truth is not None and result.estimates:
        t = next(iter(result.estimates.values())).t
        truth = shifted_truth(result.flight.truth, s.time_offset_s).at(t)
    return write_odometry_bag(path, result.estimates, truth, truth_sigma=(s.rotation_sigma, s.position_sigma))
