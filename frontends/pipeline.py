"""Flight -> Frames, online: the frontends run frame by frame, as on the vehicle.

``FramePipeline(flight, config).frames()`` yields one ``frontends.core.measurements.Frame`` per packet
k (in time order), with

- ``tag_pose``: from the tag detections of the packet (given in the log, or detected in its image
  by ``frontends.tags.detect`` when the log has images but no detections, or when asked), through
  ``frontends.tags.pose.estimate_tag_pose``; for measurement-level flights (the course
  vision-estimate files, ``flight.vision``) the given body pose with the configured sigmas;
- ``twist``: the optical-flow twist over [t_{k-1}, t_k] (``frontends.flow.FlowTracker``; needs
  images and a body pose at k-1: the tag pose of k-1, or the latest one moved to t_{k-1} with
  the latest twist, at most ``MAX_POSE_AGE_S`` old); for measurement-level flights the given
  camera-frame velocities moved into the body frame by the same adjoint as the flow (t0 == t1);
- ``imu``: the samples over [t_{k-1}, t_k) (``frontends.imu.ImuStream``), None for k = 0;
- ``skipped``: why a measurement is missing (or flagged, e.g. an IMU gap).

Covariances are scaled by ``config.noise.cov_scale_tagpose`` / ``cov_scale_twist``.
``pipe.timings`` maps each stage (detection, tagpose, flow_corners, flow_klt, flow_ransac, imu,
vision) to the list of its per-frame times (s), one entry per frame where the stage ran;
``pipe.stats`` counts what was produced and why not.
"""
from __future__ import annotations

import dataclasses
import time
from collections import Counter

import numpy as np

from frontends.config import FrontendConfig
from frontends.core.geometry import adjoint, inv_T, so3_exp
from frontends.core.measurements import Frame, ImuSamples, Skip, TagPose, Twist
from frontends.core.backend import flow as kernels
from frontends.flow.tracker import FlowTracker
from frontends.flow.twist import twist_from_tracks
from frontends.imu import ImuStream
from frontends.tags.detect import detect_tags
from frontends.tags.pose import estimate_tag_pose, reprojection

__all__ = ["FramePipeline", "warm_up", "STAGES"]

STAGES = ("detection", "tagpose", "flow_corners", "flow_klt", "flow_ransac", "imu", "vision")
MAX_POSE_AGE_S = 1.0     # a pose older than this is not used for the depth of the flow


class FramePipeline:
    """Turns a Flight into Frames, one at a time (see the module docstring).

    use_detection: 'auto' (detect in the images when the log has images but no packet has tag
    detections), True (always detect, ignoring given detections) or False (never).
    clock: the timer of ``timings`` (``time.perf_counter``: wall time; ``time.process_time``:
    CPU time of the process, which a loaded machine does not inflate).
    """

    def __init__(self, flight, config: FrontendConfig | None = None, use_detection="auto", clock=time.perf_counter):
        self.flight = flight
        self._clock = clock       # stage timer: wall time by default, time.process_time for CPU time
        self.config = config if config is not None else FrontendConfig()
        self.calib = flight.calib          # resolved once, when the flight was read
        if use_detection not in ("auto", True, False):
            raise ValueError(f"use_detection must be 'auto', True or False, got {use_detection!r}")
        if use_detection == "auto":
            use_detection = bool(flight.vision is None and flight.has_images
                                 and not any(len(g) for g in flight.tags))
        self.use_detection = bool(use_detection) and flight.has_images
        # Corners found by our detector are more accurate than the logged ones the default
        # pixel sigma describes (measured: 0.12 px median against 0.5 px): use its own prior.
        tp = self.config.tagpose
        self._tagpose_cfg = dataclasses.replace(tp, pixel_sigma_px=tp.detected_pixel_sigma_px) if self.use_detection else tp
        self.timings = {s: [] for s in STAGES}
        self.stats = Counter()
        self.reasons = Counter()

    # ------------------------------------------------------------------------------------------
    def frames(self):
        """Generator of Frames k = 0..N-1 (fresh state on every call)."""
        self.timings = {s: [] for s in STAGES}
        self.stats, self.reasons = Counter(), Counter()
        fl, cfg = self.flight, self.config
        imu = ImuStream.from_flight(fl)
        if fl.vision is not None:
            make = self._vision_frame
            self._vision_constants()
        else:
            make = self._image_frame
            self._tracker = FlowTracker(self.calib, cfg.flow, clock=self._clock) if fl.has_images else None
            self._last_pose = None          # (t, T_world_body) of the latest tag pose
            self._last_twist = None         # latest Twist
        for k in range(len(fl)):
            t = float(fl.t[k])
            skipped = []
            samples = None
            if imu is not None and k > 0:
                t0 = self._clock()
                samples, info = imu.between(float(fl.t[k - 1]), t)
                self.timings["imu"].append(self._clock() - t0)
                if samples is None:
                    skipped.append(Skip("imu", info.get("reason", "none")))
                elif info["gap"]:
                    skipped.append(Skip("imu", "gap, a sample held", f"{info['max_hold_s']:.3f} s"))
                    self.stats["imu_gaps"] += 1
                if info.get("nan_skipped"):
                    skipped.append(Skip("imu", "non-finite samples skipped", f"{info['nan_skipped']}"))
            tag_pose, twist = make(k, t, skipped)
            self.stats["frames"] += 1
            self.stats["tag_poses"] += tag_pose is not None
            self.stats["twists"] += twist is not None
            self.stats["imu"] += samples is not None
            for s in skipped:
                self.reasons[s.kind] += 1
            yield Frame(k=k, t=t, tag_pose=tag_pose, twist=twist, imu=samples, skipped=tuple(skipped))

    # ------------------------------------------------------------------------------------------
    def _image_frame(self, k, t, skipped):
        fl, cfg = self.flight, self.config
        image = fl.images[k] if fl.images is not None else None
        # tags
        if self.use_detection and image is not None:
            t0 = self._clock()
            tags = detect_tags(image, self.calib)
            self.timings["detection"].append(self._clock() - t0)
        else:
            tags = fl.tags[k]
        tag_pose = None
        if len(tags):
            t0 = self._clock()
            tag_pose, why = estimate_tag_pose(t, tags.ids, tags.corners_px, self.calib, self._tagpose_cfg)
            self.timings["tagpose"].append(self._clock() - t0)
            if tag_pose is None:
                skipped.append(why)
            else:
                self.stats["tags_rejected"] += tag_pose.n_rejected
                skipped.extend(why)          # what was dropped from the pose (ids off the mat, wrong ids)
                tag_pose = _scaled_pose(tag_pose, cfg.noise.cov_scale_tagpose)
        else:
            skipped.append(Skip("tagpose", "no tags" if image is not None or not self.use_detection else "no image"))
        # flow
        twist = None
        if self._tracker is not None:
            if image is None:
                skipped.append(Skip("twist", "no image"))
            else:
                T_prev = self._pose_at(float(fl.t[k - 1])) if k > 0 else None
                T_now = tag_pose.T_world_body if tag_pose is not None else None
                twist, info = self._tracker.step(t, image, T_prev, T_now)
                self.timings["flow_klt"].append(info["t_klt"])
                if info.get("t_corners"):
                    self.timings["flow_corners"].append(info["t_corners"])
                if info["t_ransac"]:
                    self.timings["flow_ransac"].append(info["t_ransac"])
                if twist is None:
                    if k > 0:
                        skipped.append(Skip("twist", info["reason"], info.get("detail", "")))
                else:
                    twist = _scaled_twist(twist, cfg.noise.cov_scale_twist)
                    self._last_twist = twist
        if tag_pose is not None:
            self._last_pose = (t, tag_pose.T_world_body)
        return tag_pose, twist

    def _pose_at(self, t):
        """Body pose at time t for the depth of the flow: the latest tag pose (at or before t),
        moved to t with the latest twist (first order, body frame), if not older than
        MAX_POSE_AGE_S."""
        if self._last_pose is None:
            return None
        t_p, T = self._last_pose
        age = t - t_p
        if age > MAX_POSE_AGE_S:
            return None
        if age > 0 and self._last_twist is not None:
            T = T.copy()
            R = T[:3, :3]
            T[:3, 3] = T[:3, 3] + R @ (self._last_twist.v_body * age)
            T[:3, :3] = R @ so3_exp(self._last_twist.omega_body * age)
        return T

    # ------------------------------------------------------------------------------------------
    def _vision_constants(self):
        """What every measurement-level frame shares (one calibration and one set of sigmas per
        flight): the pose covariance, the camera-to-body adjoint and the body twist covariance,
        computed once instead of per frame (they were most of a vision frame's cost)."""
        nz = self.config.noise
        self._vis_pose_cov = (np.diag([nz.vision_rot_sigma**2] * 3 + [nz.vision_pos_sigma**2] * 3)
                              * nz.cov_scale_tagpose)
        Ad = adjoint(self.calib.T_body_cam)
        C = np.diag([nz.vision_omega_sigma**2] * 3 + [nz.vision_vel_sigma**2] * 3)
        cov = Ad @ C @ Ad.T * nz.cov_scale_twist
        self._vis_Ad = Ad
        self._vis_twist_cov = 0.5 * (cov + cov.T)

    def _vision_frame(self, k, t, skipped):
        """Measurement-level flight: the given pose and camera-frame twist (course vision files)."""
        t0 = self._clock()
        v = self.flight.vision
        T = v.T_world_body[k]
        tag_pose = twist = None
        if np.all(np.isfinite(T)):
            try:
                tag_pose = TagPose(t, T, self._vis_pose_cov)
            except ValueError as e:
                skipped.append(Skip("tagpose", "invalid vision pose", str(e)))
        else:
            skipped.append(Skip("tagpose", "vision pose not finite"))
        xi_c = np.concatenate((v.omega_cam[k], v.v_cam[k]))
        if np.all(np.isfinite(xi_c)):
            # the adjoint of T_body_cam: the camera twist as the body's
            xi_b = self._vis_Ad @ xi_c
            twist = Twist(t, t, xi_b[:3], xi_b[3:], self._vis_twist_cov)
        else:
            skipped.append(Skip("twist", "vision velocity not finite"))
        self.timings["vision"].append(self._clock() - t0)
        return tag_pose, twist


def _scaled_pose(p: TagPose, s: float) -> TagPose:
    if s == 1.0:
        return p
    return TagPose(p.t, p.T_world_body, p.cov * s, p.tag_ids, p.reproj_rmse_px, p.n_rejected)


def _scaled_twist(w: Twist, s: float) -> Twist:
    if s == 1.0:
        return w
    return Twist(w.t0, w.t1, w.omega_body, w.v_body, w.cov * s, w.n_inliers)


def warm_up(calib, config: FrontendConfig | None = None) -> float:
    """Run the frontends' kernels once, with the argument types of a real flight, on a small
    synthetic view: four tags seen straight down from 1 m, and the tracks of their corners moving
    by a pixel (tests/flights/test_pipeline.py checks that a flight then compiles nothing more). With the
    compiled kernels (``frontends.core.backend``: numba) their compilation (20-45 s on a
    machine's first use, a cache load of well under a second after) then is not timed as the
    first frame's processing; with numpy's there is nothing to do. Returns the seconds it took."""
    t0 = time.perf_counter()
    cfg = config or FrontendConfig()
    ids = calib.tagmap.ids[:4]
    X = calib.tagmap.corners_world(ids).reshape(-1, 3)
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])          # looking down the world's -z
    T_world_cam[:3, 3] = [*X[:, :2].mean(axis=0), 1.0]
    T_cam_world = inv_T(T_world_cam)
    cam = calib.camera
    px = cam.project(X @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])
    estimate_tag_pose(0.0, ids, px.reshape(len(ids), 5, 2), calib, cfg.tagpose)
    xy0 = cam.normalize(px)
    reprojection(T_world_cam @ inv_T(calib.T_body_cam), X, xy0, calib.T_body_cam, cam.K[[0, 1], [0, 1]],
                 jacobian=False)      # the check of the consensus over tags (wrong ids)
    p0 = px.astype(np.float32)         # as FlowTracker keeps its corners
    kernels.klt_found(p0, np.ones(len(p0), np.uint8), np.ones(len(p0), np.float32), cam.width_px, cam.height_px)
    kernels.predict_pixels(p0, cam.K_inv, cam.K, T_world_cam, np.zeros(6), 0.02, cfg.flow.min_inv_depth)
    for T1 in (None, T_world_cam):
        twist_from_tracks(xy0, xy0 + 1e-3, 0.02, T_world_cam, float(cam.K[0, 0]), cfg.flow, None, T1)
    ImuSamples(0.0, 0.02, [0.0], np.zeros((1, 3)), np.zeros((1, 3)))
    return time.perf_counter() - t0
