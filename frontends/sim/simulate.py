"""Synthetic flights over the tag mat, written exactly in the course ``studentdata`` format.

API. ``simulate(traj, calib=None, opts=None) -> Flight`` flies a
``frontends.sim.trajectory.Trajectory`` (``parse_trajectory("figure8")``, a preset name with optional
``name:key=value,...`` overrides, or a replay file path) with ``SimOptions`` (rate, jitter, pixel
noise, images, IMU noise densities and biases, outliers, dropped frames, leaving the mat, file
quirks, seed) and returns the Flight that ``read_flight`` would give for the file
``write_studentdata(flight, path)`` writes: packets (t, tags with corners p0..p4 in pixels, 240x376
uint8 images rendered by ``frontends.sim.render``, gyro, accel in m/s², on-board rpy), the Vicon truth
at ``vicon_rate_hz`` (``flight.truth``), and in ``flight.meta`` what no file holds: the true IMU
biases at the packet times (``bias_gyro``, ``bias_accel``, (N, 3)), the exact trajectory at the
packet times (``true_p_world_body`` (N, 3), ``true_R_world_body`` (N, 3, 3), ``true_v_world``,
``true_omega_body``, ``true_accel_body`` (N, 3)), ``wrong_id_mask`` (one bool array per packet,
aligned with its tags), the per-sample IMU sigmas (``imu_sigma_gyro``, ``imu_sigma_accel``) and the
options (``sim_options``). Per-packet meta entries are listed in ``meta['packet_arrays']`` so that
``Flight.subset``/``slice_time`` keep them aligned. ``write_studentdata(flight, path)`` writes the
course MAT file atomically; ``studentdata_dict(flight)`` gives the dict it passes to
``scipy.io.savemat`` (tests build quirky files from it).

Models. Packet times: 20 ms gaps with 8 % jitter, occasional late frames (a long gap followed by
a short one, down to 3 ms) and missed frames (up to 52 ms), as in the real logs. IMU: one sample
per packet at the packet time (with ``imu_rate_hz``: a stream at its own rate from t_0 on, as EuRoC
folders and ROS bags carry it, ``frontends.sim.imu``), ``omega_body + b_g + n_g`` and
``f_body + b_a + n_a``; white noise with the per-sample sigma ``sigma_c / sqrt(dt)`` for the nominal sample period dt = 1/rate (the
sensor's own bandwidth does not depend on when the packet is sent), biases a random walk with
increments ``N(0, walk_c^2 dt_k)`` over the actual gaps. Tags: every tag with all five points in
front of the camera and inside the image by ``margin_px`` is detected; its p0..p4 are the
projections plus white pixel noise; a wrong id (``wrong_id_rate``) is a valid id of a tag not in
view, on the true tag's corners. Images: the mat seen from the true camera pose
(``frontends.sim.render.get_renderer(calib).render(T_world_cam)``); during ``off_mat`` a floor with
texture and no tags. Dropped frames (``drop_rate``): ``is_ready`` false (skipped by the reader,
listed in ``flight.skipped``) or, with ``drop_mode='empty'``, a packet without tags or image
(its IMU sample kept). On-board rpy: the true attitude (``euler`` convention) plus white noise.
Vicon: exact trajectory samples on a regular grid (velocity world, angular rate
body), starting ``vicon_start_delay_s`` after the first packet (0: just before it).
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from frontends.config import ImuNoise
from frontends.core.calib import Calibration
from frontends.core.errors import ConfigError, FlightError
from frontends.core.flight import Flight, ImuData, Tags
from frontends.core.geometry import R_to_euler, inv_T, make_T
from frontends.core.progress import tick
from frontends.core.settings import check_section, section_from_dict, setting
from frontends.logs.vicon import truth_from_vicon
from frontends.sim.trajectory import Trajectory

log = logging.getLogger(__name__)


SIM_VERSION = 1
MAX_SIM_PACKETS = 2_000_000          # a day at 25 Hz: more is not a flight to simulate
MAX_IMAGE_BYTES = 2 * 2**30          # rendered images of a flight are held in memory


@dataclass
class SimOptions:
    """What ``simulate`` makes; every field's range declared (ConfigError names the option)."""
    rate_hz: float = setting(50.0, 0, 1000, lo_open=True)             # packet rate (Hz)
    jitter: bool = setting(True)                                      # real-log packet-time jitter (else a grid)
    pixel_noise_px: float = setting(0.5, 0, 100)                      # white noise on every written corner (px)
    images: bool = setting(True)                                      # render images (else the log has none)
    blur_sigma_px: float = setting(0.7, 0, 20)                        # Gaussian optical blur of the images (px)
    image_noise: float = setting(2.0, 0, 128)                         # white sensor noise of the images (grey levels)
    imu: bool = setting(True)                                         # IMU samples in the packets
    imu_rate_hz: float = setting(0.0, 0, 10000)                       # > 0: the IMU at its own rate and clock
    #                                                                   (EuRoC, bags); 0: one sample per packet
    imu_noise: ImuNoise = field(default_factory=ImuNoise)             # continuous-time densities
    gyro_bias0: tuple = setting((0.004, -0.003, 0.002), item_range=(-10, 10))   # initial gyro bias (rad/s)
    accel_bias0: tuple = setting((0.05, -0.03, 0.04), item_range=(-100, 100))   # initial accelerometer bias (m/s²)
    rpy_noise_rad: float = setting(0.005, 0, 10)                      # on-board attitude estimate noise (rad)
    vicon_rate_hz: float = setting(100.0, 0, 10000, lo_open=True)
    wrong_id_rate: float = setting(0.0, 0, 1)                         # probability that a tag carries a wrong id
    drop_rate: float = setting(0.0, 0, 0.99)                          # probability that a packet is a dropped frame
    drop_mode: str = setting("not_ready", choices=("not_ready", "empty"))  # is_ready false, or no tags and no image
    off_mat: tuple | None = None                                      # (t0, t1): no tags seen (floor images)
    acc_in_g: bool = setting(False)                                   # file quirk: acc written in g
    gyro_field: str = setting("omg", choices=("omg", "drpy"))         # file quirk
    rgb: bool = setting(False)                                        # file quirk: 240x376x3 images
    euler: str = setting("ZYX", choices=("ZYX", "ZXY"))               # convention of the written rpy
    vicon_start_delay_s: float = setting(0.0, 0, 3600)                # Vicon starts this long after the first packet
    margin_px: float = setting(2.0, -100, 100)                        # a tag is detected this far inside the image
    min_depth_m: float = setting(0.05, 0, 100, lo_open=True)
    t_first: float = setting(0.02, -1e6, 1e6)                         # time of the first packet (s)
    seed: int = setting(0, 0, 2**32 - 1)

    def __post_init__(self):
        check_section(self, "simulate")
        if isinstance(self.imu_noise, dict):
            self.imu_noise = section_from_dict(ImuNoise, self.imu_noise, "simulate: imu_noise")
        if self.off_mat is not None:
            try:
                self.off_mat = tuple(float(x) for x in self.off_mat)
            except (TypeError, ValueError):
                raise ConfigError(f"simulate: off_mat must be (t0, t1) seconds, got {self.off_mat!r}") from None
            if len(self.off_mat) != 2 or not self.off_mat[0] <= self.off_mat[1] or not all(map(math.isfinite, self.off_mat)):
                raise ConfigError(f"simulate: off_mat must be (t0, t1) with t0 <= t1, got {self.off_mat}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def packet_times(duration: float, rate_hz: float, jitter: bool, rng: np.random.Generator, t_first: float = 0.02) -> np.ndarray:
    """Packet time stamps over [t_first, duration]: a regular grid, or the real logs' jitter
    (gaps 0.15-2.6 periods, i.e. 3-52 ms at 50 Hz, mean ~1.02 periods)."""
    T = 1.0 / rate_hz
    n = int(np.floor((duration - t_first) / T)) + 1
    if n < 2:
        raise FlightError(f"simulate: trajectory of {duration:.3f} s is too short for packets at {rate_hz} Hz")
    if not jitter:
        return t_first + T * np.arange(n)
    m = int(n * 1.1) + 10
    gaps = T * (1.0 + 0.08 * rng.standard_normal(m))
    late = np.flatnonzero(rng.random(m - 1) < 0.06)          # late frame: long gap, then short
    d = T * rng.uniform(0.3, 0.85, late.size)
    gaps[late] += d
    gaps[late + 1] -= d
    missed = rng.random(m) < 0.015                            # a frame that never came
    gaps[missed] += T
    gaps = np.clip(gaps, 0.15 * T, 2.6 * T)
    t = t_first + np.concatenate([[0.0], np.cumsum(gaps)])
    return t[t <= duration]


def _project_all(calib: Calibration, T_world_cam: np.ndarray, margin_px: float, min_depth: float):
    """Project every tag's p0..p4 into every frame: (N, n_tags, 5, 2) pixels and (N, n_tags)
    visibility (all five points in front and inside the image)."""
    tm, cam = calib.tagmap, calib.camera
    P = tm.corners.reshape(-1, 3)                            # (n_tags*5, 3) world
    T_cw = inv_T(T_world_cam)                                # (N, 4, 4)
    p_cam = np.einsum("nij,mj->nmi", T_cw[:, :3, :3], P) + T_cw[:, None, :3, 3]
    N, M = p_cam.shape[:2]
    z = p_cam[..., 2]
    front = z > min_depth
    xy = p_cam[..., :2] / np.where(front, z, 1.0)[..., None]
    if cam.has_distortion:
        # only rays inside the undistorted field of view (+5 %): distortion polynomials fold
        # back far outside it and would put points "into" the image that are not there
        edge = np.array([[0, 0], [cam.width_px - 1, 0], [0, cam.height_px - 1], [cam.width_px - 1, cam.height_px - 1]], float)
        r_max = 1.05 * np.max(np.linalg.norm(cam.normalize(edge), axis=1))
        front &= np.linalg.norm(xy, axis=-1) < r_max
    px = cam.distort_normalized(xy.reshape(-1, 2)).reshape(N, M, 2)
    inside = cam.in_image(px.reshape(-1, 2), margin_px).reshape(N, M)
    vis = (front & inside).reshape(N, tm.n_tags, 5).all(axis=2)
    return px.reshape(N, tm.n_tags, 5, 2), vis


def simulate(traj: Trajectory, calib: Calibration | None = None, opts: SimOptions | None = None) -> Flight:
    """A synthetic flight along ``traj`` (see the module docstring)."""
    calib = calib if calib is not None else Calibration.default()
    opts = opts if opts is not None else SimOptions()
    n_est = (traj.duration - opts.t_first) * opts.rate_hz
    if n_est > MAX_SIM_PACKETS:
        raise ConfigError(f"simulate: {traj.duration:g} s at {opts.rate_hz:g} Hz is {n_est:.3g} packets "
                          f"(at most {MAX_SIM_PACKETS:,}): a shorter flight or a lower rate")
    cam = calib.camera
    if opts.images and n_est * cam.width_px * cam.height_px > MAX_IMAGE_BYTES:
        raise ConfigError(f"simulate: {n_est:.0f} rendered images of {cam.width_px}x{cam.height_px} need "
                          f"{n_est * cam.width_px * cam.height_px / 2**30:.1f} GiB (at most "
                          f"{MAX_IMAGE_BYTES / 2**30:.0f}): --no-images, a shorter flight or a lower rate")
    ss = np.random.SeedSequence(opts.seed)
    r_time, r_imu, r_px, r_img, r_out, r_rpy = (np.random.default_rng(s) for s in ss.spawn(6))
    tm = calib.tagmap

    # ---- packet times and truth ------------------------------------------------------------
    t_all = packet_times(traj.duration, opts.rate_hz, opts.jitter, r_time, opts.t_first)
    n_all = t_all.size
    dropped = r_out.random(n_all) < opts.drop_rate
    wrong_draw = r_out.random((n_all, tm.n_tags))             # per packet and tag: fixed stream
    wrong_pick = r_out.random((n_all, tm.n_tags))
    smp = traj.sample(t_all)
    T_world_body = make_T(smp.R_world_body, smp.p_world_body)
    T_world_cam = T_world_body @ calib.T_body_cam

    dtv = 1.0 / opts.vicon_rate_hz
    v0 = t_all[0] + opts.vicon_start_delay_s if opts.vicon_start_delay_s > 0 else max(t_all[0] - dtv, 0.0)
    t_vicon = v0 + dtv * np.arange(int(np.ceil((t_all[-1] - v0) / dtv)) + 2)
    vs = traj.sample(t_vicon)
    vicon = np.vstack([vs.p_world_body.T, R_to_euler(vs.R_world_body, opts.euler).T, vs.v_world.T, vs.omega_body.T])
    truth = truth_from_vicon(t_vicon, vicon, opts.euler, f"simulate:{traj.name}")

    # ---- IMU -------------------------------------------------------------------------------
    gyro = accel = bias_g = bias_a = None
    noise = opts.imu_noise
    dt_nom = 1.0 / opts.rate_hz
    sig_g, sig_a = noise.gyro_sigma / np.sqrt(dt_nom), noise.accel_sigma / np.sqrt(dt_nom)
    if opts.imu:
        dts = np.diff(t_all, prepend=t_all[0] - dt_nom)
        walk = r_imu.standard_normal((2, n_all, 3)) * np.sqrt(dts)[None, :, None]
        walk[:, 0] = 0.0
        bias_g = np.asarray(opts.gyro_bias0, float) + noise.gyro_bias_walk * np.cumsum(walk[0], axis=0)
        bias_a = np.asarray(opts.accel_bias0, float) + noise.accel_bias_walk * np.cumsum(walk[1], axis=0)
        white = r_imu.standard_normal((2, n_all, 3))
        gyro = smp.omega_body + bias_g + sig_g * white[0]
        # the trajectory's gravity is what the IMU feels; the file's g unit uses ImuNoise.gravity
        accel = smp.accel_body + bias_a + sig_a * white[1]
    rpy = R_to_euler(smp.R_world_body, opts.euler) + opts.rpy_noise_rad * r_rpy.standard_normal((n_all, 3))
    own = None
    if opts.imu and opts.imu_rate_hz > 0:
        # the IMU on its own clock and rate (frontends.sim.imu), from its own random stream
        from frontends.sim.imu import imu_times, simulate_imu
        t_imu = imu_times(max(t_all[0] - 1.0 / opts.imu_rate_hz, 0.0), t_all[-1], opts.imu_rate_hz)
        # its sample stamped t measured at t - d, d the calibration's time_offset_imu_s (the truth
        # the simulation is made with: a run given another calibration sees that offset as an error)
        own = simulate_imu(traj, t_imu, noise, opts.gyro_bias0, opts.accel_bias0,
                           np.random.default_rng(np.random.SeedSequence(opts.seed, spawn_key=(6,))),
                           time_offset_imu_s=float(calib.time_offset_imu_s))

    # ---- tags ------------------------------------------------------------------------------
    # in blocks of frames: one block of 2000 frames x 108 tags x 5 points is ~30 MB per array
    blocks = [_project_all(calib, T_world_cam[i:i + 2000], opts.margin_px, opts.min_depth_m)
              for i in range(0, n_all, 2000)]
    px = np.concatenate([b[0] for b in blocks])
    vis = np.concatenate([b[1] for b in blocks])
    if opts.off_mat is not None:
        vis[(t_all >= opts.off_mat[0]) & (t_all <= opts.off_mat[1])] = False
    vis[dropped] = False
    noisy = px + opts.pixel_noise_px * r_px.standard_normal(px.shape)
    all_ids = tm.ids
    tags, wrong_masks = [], []
    for k in range(n_all):
        idx = np.flatnonzero(vis[k])
        ids = all_ids[idx].copy()
        wrong = wrong_draw[k, idx] < opts.wrong_id_rate
        if np.any(wrong):
            # a wrong id is a valid id of a tag not in view (what a bit error decodes to)
            pool = np.setdiff1d(all_ids, ids)
            ids[wrong] = pool[(wrong_pick[k, idx[wrong]] * pool.size).astype(int)]
        tags.append(Tags(ids, noisy[k, idx]))
        wrong_masks.append(wrong)

    # ---- images ----------------------------------------------------------------------------
    images = None
    if opts.images:
        from frontends.sim.render import get_renderer
        renderer = get_renderer(calib)
        seeds = r_img.integers(0, 2**31 - 1, n_all)
        on = np.ones(n_all, bool) if opts.off_mat is None else ~((t_all >= opts.off_mat[0]) & (t_all <= opts.off_mat[1]))
        images = []
        for k in range(n_all):
            if k % 50 == 0:
                tick(k, n_all)             # the progress of an open stage (frontends.core.progress)
            if dropped[k]:
                images.append(None)
                continue
            images.append(renderer.render(T_world_cam[k], blur_sigma_px=opts.blur_sigma_px,
                                          noise_sigma=opts.image_noise, seed=int(seeds[k]), tags=bool(on[k])))

    # ---- packets kept (dropped 'not_ready' frames are skipped as the reader would) -----------
    skipped = []
    keep = np.ones(n_all, bool)
    if opts.drop_mode == "not_ready":
        keep = ~dropped
        skipped = [(int(k), "not ready") for k in np.flatnonzero(dropped)]
    sel = np.flatnonzero(keep)
    take = lambda a: None if a is None else a[sel]
    meta = {
        "format": "simulated", "trajectory": traj.name, "sim_version": SIM_VERSION, "euler": opts.euler,
        "truth_noise": {"position_sigma_m": 0.0, "rotation_sigma_rad": 0.0, "what": "simulated: exact"},
        "sim_options": opts.to_dict(),
        "studentdata": {"acc_in_g": opts.acc_in_g, "gyro_field": opts.gyro_field, "rgb": opts.rgb,
                        "gravity": noise.gravity},
        "imu_sigma_gyro": float(sig_g), "imu_sigma_accel": float(sig_a),
        "bias_gyro": take(bias_g), "bias_accel": take(bias_a),
        "true_p_world_body": smp.p_world_body[sel], "true_R_world_body": smp.R_world_body[sel],
        "true_v_world": smp.v_world[sel], "true_omega_body": smp.omega_body[sel],
        "true_accel_body": smp.accel_body[sel],
        "wrong_id_mask": [wrong_masks[k] for k in sel],
        "dropped_tags": [],
        "packets_before_truth": int(np.sum(t_all[sel] < truth.t[0])),
    }
    if own is not None:        # the true biases at the packets, the per-sample sigmas of the stream
        interp = lambda b: np.column_stack([np.interp(t_all[sel], own.t, b[:, i]) for i in range(3)])
        meta.update(bias_gyro=interp(own.bias_gyro), bias_accel=interp(own.bias_accel),
                    imu_sigma_gyro=own.sigma_gyro, imu_sigma_accel=own.sigma_accel)
    meta = {k: v for k, v in meta.items() if v is not None}
    meta["packet_arrays"] = [k for k in ("bias_gyro", "bias_accel", "true_p_world_body", "true_R_world_body",
                                         "true_v_world", "true_omega_body", "true_accel_body", "wrong_id_mask")
                             if k in meta]
    return Flight(
        name=f"sim-{traj.name}", t=t_all[sel], tags=[tags[k] for k in sel], calib=calib,
        images=None if images is None else [images[k] for k in sel],
        imu=(ImuData(own.t, own.gyro, own.accel) if own is not None else
             None if gyro is None else ImuData(t_all[sel], gyro[sel], accel[sel])), rpy=rpy[sel], truth=truth,
        skipped=skipped, meta=meta,
    )
