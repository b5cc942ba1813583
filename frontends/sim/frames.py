"""Measurement-level simulation: the Frames a flight would give, without rendering images.

For estimator tests, Monte Carlo runs and benchmarks. Every measurement is drawn from the
covariance it carries, so a consistent estimator must show NEES inside its chi-square bounds:

- tag pose: ``T_true = T_meas * Exp(xi)``, xi ~ N(0, cov), cov 6x6 [rotation, translation]
  (right perturbation, the convention of ``frontends.core.measurements``); ``Exp`` is the SE(3)
  exponential (gtsam's ``Pose3.Expmap``);
- twist over [t_{k-1}, t_k]: the *average* body twist ``Log(T_{k-1}^-1 T_k) / dt`` (SE(3) log) --
  exactly what ``BetweenFactorPose3(X(k-1), X(k), Exp(xi dt))`` expects -- plus N(0, cov),
  cov [omega_body, v_body]; or, with ``twist_instant=True``, the instantaneous body twist at
  t_k stamped ``t0 == t1`` (like the course vision files);
- IMU: one zero-order-held sample per frame interval [t_{k-1}, t_k), as a real IMU reports it:
  integrated over the interval (delta angle, delta velocity -- coning and sculling included),
  held as a rate and a specific force. ``imu_model="increment"`` (default) makes the held sample
  reproduce the true rotation and velocity increments exactly:
  ``gyro = Log(R_{k-1}^T R_k) / dt`` and ``accel = J_l(gyro dt)^-1 R_{k-1}^T (dv - g dt) / dt``
  (J_l the SO(3) left Jacobian: a held force rotating with the body integrates to
  ``R_{k-1} J_l(phi) f dt``); the position increment then agrees to O(dt³), without drift.
  ``"midpoint"`` takes the truth at the interval's midpoint instead: an O(dt²) approximation of
  the average that is worse where the trajectory's angular rate is discontinuous (the C2
  blends of figure8 / lawnmower at t = 2 s: a 7e-3 rad rotation error in that one interval).
  The sample at the interval's *start* would add ~|omega x f| dt²/2 per frame of systematic
  velocity error (~2 mm/s per frame at 1 rad/s of tilt rate). To that: the bias of frame k-1
  (random walk, ``b_k = b_{k-1} + sigma_walk sqrt(dt) n``) and white noise discretised from the
  density, ``sigma_d = sigma_c / sqrt(dt)``.

``noiseless=True`` draws no noise (no white noise, no bias walk, no outliers) but keeps the
covariances the measurements carry, so estimators weigh them as usual. numpy only.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from frontends.config import ImuNoise
from frontends.core.geometry import adjoint, inv_T, make_T, se3_exp, se3_log, so3_left_jacobian
from frontends.core.measurements import Frame, ImuSamples, Skip, TagPose, Twist
from frontends.sim.trajectory import Trajectory, TrajectorySample


@dataclass(frozen=True, eq=False)
class SimFrames:
    """frames: one Frame per kept camera frame. truth: TrajectorySample at the frame times.
    bias: (N, 6) true IMU bias at the frame times, [gyro (rad/s), accel (m/s²)] (zeros without IMU).
    tagpose_outlier: (N,) bool, frames whose tag pose is a gross outlier."""

    frames: list
    truth: TrajectorySample
    bias: np.ndarray
    tagpose_outlier: np.ndarray
    name: str = "sim"
    errors: dict = field(default_factory=dict)   # the calibration errors injected (simulate_frames)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def t(self) -> np.ndarray:
        return self.truth.t

    @property
    def T_world_body(self) -> np.ndarray:
        return make_T(self.truth.R_world_body, self.truth.p_world_body)

    def flight(self, name: str | None = None, calib=None):
        """The Flight that goes with these frames (what the runner reads beside them: frame
        times, truth, calibration, and the IMU stream the frames' samples come from)."""
        from frontends.core.flight import Flight, ImuData, Tags, Truth
        tr = self.truth
        imu = None
        parts = [f.imu for f in self.frames if f.imu is not None]
        if parts:
            imu = ImuData(np.concatenate([p.t for p in parts]), np.concatenate([p.gyro for p in parts]),
                          np.concatenate([p.accel for p in parts]))
        kw = {} if calib is None else {"calib": calib}
        return Flight(name=name or f"sim-{self.name}", t=self.t.copy(), tags=[Tags.empty() for _ in self.frames],
                      imu=imu, truth=Truth(tr.t, tr.p_world_body, tr.R_world_body, tr.v_world, tr.omega_body),
                      meta={"format": "simmeas"}, **kw)






def _frame_times(duration: float, rate_hz: float, jitter: bool, rng) -> np.ndarray:
    period = 1.0 / rate_hz
    n = int(np.floor(duration * rate_hz)) + 1
    if not jitter:
        return np.arange(n) * period
    # Real logs: gaps from 3 to 52 ms around a 20 ms mean (DATA.md); keep the mean rate.
    gaps = np.clip(rng.normal(period, 0.3 * period, n - 1), 0.15 * period, 2.6 * period)
    t = np.concatenate([[0.0], np.cumsum(gaps)])
    return t[t <= duration + 1e-9]


def _pose_cov(sigma_rot: float, sigma_pos: float, rho: float) -> np.ndarray:
    """Diagonal sigmas plus the homography tilt/translation ambiguity: rotation about body x
    correlates with translation along body y (and y with -x), coefficient rho."""
    C = np.diag([sigma_rot**2] * 3 + [sigma_pos**2] * 3)
    c = rho * sigma_rot * sigma_pos
    C[0, 4] = C[4, 0] = c
    C[1, 3] = C[3, 1] = -c
    return C


def _visible(T_world_body: np.ndarray, calib) -> np.ndarray:
    """(N,) True where at least one tag lies fully in the image."""
    T_world_cam = T_world_body @ calib.T_body_cam
    T_cam_world = inv_T(T_world_cam)
    corners = calib.tagmap.corners[:, 1:]  # (n,4,3)
    pts = corners.reshape(-1, 3)
    p_cam = np.einsum("nij,mj->nmi", T_cam_world[:, :3, :3], pts) + T_cam_world[:, None, :3, 3]
    cam = calib.camera
    z = p_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.K[0, 0] * p_cam[..., 0] / z + cam.K[0, 2]
        v = cam.K[1, 1] * p_cam[..., 1] / z + cam.K[1, 2]
    ok = (z > 0.05) & (u >= 0) & (u <= cam.width_px - 1) & (v >= 0) & (v <= cam.height_px - 1)
    return ok.reshape(len(T_world_body), -1, 4).all(axis=2).any(axis=1)


def simulate_frames(
    traj: Trajectory,
    calib=None,
    rate_hz: float = 50.0,
    jitter: bool = True,
    seed: int = 0,
    imu: bool = True,
    imu_noise: ImuNoise | None = None,
    tagpose_sigma: tuple = (0.01, 0.01),
    tagpose_rho: float = 0.5,
    twist_sigma: tuple = (0.05, 0.05),
    noiseless: bool = False,
    drop_tagpose=0.0,
    drop_twist: float = 0.0,
    drop_frame: float = 0.0,
    tagpose_outlier: float = 0.0,
    outlier_m: float = 0.3,
    twist_instant: bool = False,
    require_view: bool = False,
    bias0=None,
    bias0_sigma: tuple = (0.01, 0.1),
    duration: float | None = None,
    imu_model: str = "increment",
    T_body_cam_true=None,
    imu_time_offset_s: float = 0.0,
    twist_time_offset_s: float = 0.0,
    imu_per_frame: int = 1,
) -> SimFrames:
    """Frames of a flight along ``traj``.

    tagpose_sigma: (rotation rad, position m) per axis; tagpose_rho: rotation/translation
    correlation (see ``_pose_cov``). twist_sigma: (omega rad/s, velocity m/s) per axis.
    drop_tagpose: probability per frame, or a list of (t0, t1) windows (s) without tag pose
    (off the mat). drop_twist: probability per frame. drop_frame: probability that a camera frame
    is lost altogether (its IMU sample is kept and goes with the next frame). tagpose_outlier:
    probability of a gross tag-pose error of ``outlier_m`` (a wrong tag id) with the nominal
    covariance. require_view: no tag pose when no tag is fully in view (needs ``calib``).
    bias0: initial IMU bias [gyro, accel] (6,), else drawn from N(0, bias0_sigma) (zero when
    noiseless). imu_model: "increment" (default) or "midpoint" (see the module docstring).

    Calibration errors (issue 14; DESIGN.md's conventions), each a deterministic change of the
    values, so the same seed draws the same noise with and without them: ``T_body_cam_true``,
    the real camera mount, when the frontends assume ``calib.T_body_cam`` (default: the course
    mount): the tag pose is then ``X_true S`` and the twist ``Ad(S^-1) xi_true`` with
    ``S = T_body_cam_true T_body_cam^-1``, what the frontends report through the wrong mount;
    ``imu_time_offset_s = d``: the IMU samples of frame k cover the true interval
    [t_{k-1} - d, t_k - d) (stamped [t_{k-1}, t_k)); ``twist_time_offset_s = d`` (with
    ``twist_instant``): the twist stamped t is the body twist at t - d. ``imu_per_frame``: that
    many samples over each frame interval (sub-intervals of equal length, each with the
    increment model): the held samples' O(dt³) position error shrinks with its cube.
    ``errors`` of the result records what was injected.
    """
    rng = np.random.default_rng(seed)
    imu_noise = imu_noise or ImuNoise()
    duration = traj.duration if duration is None else float(duration)
    t_all = _frame_times(duration, rate_hz, jitter, rng)
    n = t_all.size
    s = traj.sample(t_all)
    T_all = make_T(s.R_world_body, s.p_world_body)

    # IMU bias: random walk at the packet times (the sample over [t_{k-1}, t_k) carries b_{k-1}).
    if bias0 is None:
        bias0 = np.zeros(6) if noiseless else np.concatenate(
            [rng.normal(0, bias0_sigma[0], 3), rng.normal(0, bias0_sigma[1], 3)])
    bias = np.tile(np.asarray(bias0, float), (n, 1))
    dts = np.diff(t_all)
    if imu and not noiseless:
        walk = np.concatenate([rng.normal(0, imu_noise.gyro_bias_walk, (n - 1, 3)),
                               rng.normal(0, imu_noise.accel_bias_walk, (n - 1, 3))], axis=1)
        bias[1:] += np.cumsum(walk * np.sqrt(dts)[:, None], axis=0)
    if not imu:
        bias[:] = 0.0

    # IMU samples: see the module docstring ("increment": exact rotation and velocity increments),
    # over imu_per_frame sub-intervals of each frame interval, from the motion d earlier.
    n_sub = int(imu_per_frame)
    if n_sub < 1:
        raise ValueError(f"simulate_frames: imu_per_frame must be >= 1, got {imu_per_frame!r}")
    if imu and n > 1:
        if n_sub == 1:
            ts = t_all
        else:
            frac = np.arange(n_sub) / n_sub
            ts = np.concatenate([(t_all[:-1, None] + frac * dts[:, None]).ravel(), t_all[-1:]])
        si = s if (n_sub == 1 and not imu_time_offset_s) else traj.sample(ts - imu_time_offset_s)
        dti = np.diff(ts)
        if imu_model == "increment":
            phi = Rotation.from_matrix(np.einsum("nji,njk->nik", si.R_world_body[:-1], si.R_world_body[1:])).as_rotvec()
            true_gyro = phi / dti[:, None]
            g_world = np.array([0.0, 0.0, -traj.gravity])
            dv_body = np.einsum("nji,nj->ni", si.R_world_body[:-1], si.v_world[1:] - si.v_world[:-1] - g_world * dti[:, None])
            true_accel = np.linalg.solve(so3_left_jacobian(phi), dv_body[..., None])[..., 0] / dti[:, None]
        elif imu_model == "midpoint":
            mid = traj.sample(0.5 * (ts[1:] + ts[:-1]) - imu_time_offset_s)
            true_gyro, true_accel = mid.omega_body, mid.accel_body
        else:
            raise ValueError(f"simulate_frames: imu_model must be 'increment' or 'midpoint', got {imu_model!r}")
        gyro = true_gyro + np.repeat(bias[:-1, :3], n_sub, axis=0)
        accel = true_accel + np.repeat(bias[:-1, 3:], n_sub, axis=0)
        if not noiseless:
            gyro = gyro + rng.normal(0, 1, gyro.shape) * (imu_noise.gyro_sigma / np.sqrt(dti))[:, None]
            accel = accel + rng.normal(0, 1, accel.shape) * (imu_noise.accel_sigma / np.sqrt(dti))[:, None]

    # Which camera frames survive (the first one always does).
    keep = np.ones(n, bool)
    if drop_frame > 0:
        keep[1:] = rng.random(n - 1) >= drop_frame
    idx = np.flatnonzero(keep)

    # Tag poses.
    C_pose = _pose_cov(tagpose_sigma[0], tagpose_sigma[1], tagpose_rho)
    L_pose = np.linalg.cholesky(C_pose)
    m = idx.size
    has_pose = np.ones(m, bool)
    if isinstance(drop_tagpose, (int, float)):
        if drop_tagpose > 0:
            has_pose &= rng.random(m) >= drop_tagpose
    else:
        for a, b in drop_tagpose:
            has_pose &= ~((t_all[idx] >= a) & (t_all[idx] < b))
    if require_view:
        if calib is None:
            from frontends.core.calib import Calibration
            calib = Calibration.default()
        seen = calib if T_body_cam_true is None else dataclasses.replace(calib, T_body_cam=np.asarray(T_body_cam_true, float))
        has_pose &= _visible(T_all[idx], seen)
    xi = np.zeros((m, 6)) if noiseless else rng.normal(0, 1, (m, 6)) @ L_pose.T
    S = None                            # the frontend's body is X_true S (a wrong mount), S = T_bc_true T_bc^-1
    if T_body_cam_true is not None:
        if calib is None:
            from frontends.core.calib import Calibration
            calib = Calibration.default()
        S = np.asarray(T_body_cam_true, float) @ inv_T(calib.T_body_cam)
    T_meas = (T_all[idx] if S is None else T_all[idx] @ S) @ se3_exp(-xi)  # T_true S = T_meas Exp(xi)
    outlier = np.zeros(m, bool)
    if tagpose_outlier > 0 and not noiseless:
        outlier = has_pose & (rng.random(m) < tagpose_outlier)
        ang = rng.uniform(0, 2 * np.pi, m)
        T_meas[outlier, 0, 3] += outlier_m * np.cos(ang[outlier])
        T_meas[outlier, 1, 3] += outlier_m * np.sin(ang[outlier])

    # Twists between kept frames.
    C_tw = np.diag([twist_sigma[0] ** 2] * 3 + [twist_sigma[1] ** 2] * 3)
    L_tw = np.linalg.cholesky(C_tw)
    if twist_instant:
        st = s if not twist_time_offset_s else traj.sample(t_all - twist_time_offset_s)
        v_body = np.einsum("nji,nj->ni", st.R_world_body, st.v_world)
        tw_true = np.concatenate([st.omega_body, v_body], axis=1)[idx[1:]]
    else:
        if twist_time_offset_s:
            raise ValueError("simulate_frames: twist_time_offset_s needs instantaneous twists (twist_instant=True)")
        rel = inv_T(T_all[idx[:-1]]) @ T_all[idx[1:]]
        tw_true = se3_log(rel) / np.diff(t_all[idx])[:, None]
    if S is not None:                     # seen through the wrong mount: Ad(S^-1) xi (exact for relative motion)
        tw_true = tw_true @ adjoint(inv_T(S)).T
    tw_noise = np.zeros_like(tw_true) if noiseless else rng.normal(0, 1, tw_true.shape) @ L_tw.T
    tw_meas = tw_true + tw_noise
    has_twist = np.ones(m, bool)
    has_twist[0] = False
    if drop_twist > 0:
        has_twist[1:] &= rng.random(m - 1) >= drop_twist

    frames = []
    for j, k in enumerate(idx):
        tag = None
        skipped = []
        if has_pose[j]:
            tag = TagPose(float(t_all[k]), T_meas[j], C_pose)
        else:
            skipped.append(Skip("tagpose", "no tags"))
        tw = None
        if has_twist[j]:
            t0 = float(t_all[k]) if twist_instant else float(t_all[idx[j - 1]])
            tw = Twist(t0, float(t_all[k]), tw_meas[j - 1, :3], tw_meas[j - 1, 3:], C_tw, n_inliers=100)
        elif j > 0:
            skipped.append(Skip("twist", "no twist"))
        ims = None
        if imu and j > 0:
            a, b = idx[j - 1], k  # packets a..b-1 cover [t_a, t_b)
            ims = ImuSamples(float(t_all[a]), float(t_all[b]), ts[a * n_sub:b * n_sub], gyro[a * n_sub:b * n_sub],
                             accel[a * n_sub:b * n_sub])
        frames.append(Frame(k=j, t=float(t_all[k]), tag_pose=tag, twist=tw, imu=ims, skipped=tuple(skipped)))

    truth = traj.sample(t_all[idx])
    errors = {"T_body_cam_true": None if T_body_cam_true is None else np.asarray(T_body_cam_true, float),
              "imu_time_offset_s": float(imu_time_offset_s), "twist_time_offset_s": float(twist_time_offset_s)}
    return SimFrames(frames, truth, bias[idx], outlier, name=traj.name, errors=errors)

