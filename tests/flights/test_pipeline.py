"""Flight -> Frames (frontends.pipeline): both frontends and the IMU on simulated flights, with
given and detected tags, measurement-level flights (synthetic and the real course flight)."""
from dataclasses import replace

import numpy as np
import pytest

from frontends.core.flight import Flight, ImuData, Tags, VisionEstimates
from frontends.core.geometry import adjoint, make_T, pose_error, so3_exp, so3_log
from frontends.pipeline import STAGES, FramePipeline
from graph.config import Config

pytestmark = pytest.mark.slow      # its fixture simulates a flight with images (~0.5 s here); frontends over it


@pytest.fixture(scope="module")
def flight():
    from frontends.sim import trajectory
    from frontends.sim.simulate import SimOptions, simulate
    return simulate(trajectory.figure_eight(duration=3.0), opts=SimOptions(seed=21, wrong_id_rate=0.03))


def true_poses(fl):
    return make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])


def interval_twist(T0, T1, dt):
    w = so3_log(T0[:3, :3].T @ T1[:3, :3]) / dt
    Rm = T0[:3, :3] @ so3_exp(w * dt / 2)
    return w, Rm.T @ (T1[:3, 3] - T0[:3, 3]) / dt


def test_frames_from_a_simulated_flight(flight):
    pipe = FramePipeline(flight)
    assert not pipe.use_detection                     # the log has detections
    frames = list(pipe.frames())
    T = true_poses(flight)
    assert [f.k for f in frames] == list(range(len(flight)))
    assert np.array_equal([f.t for f in frames], flight.t)
    n_pose = n_twist = 0
    for f in frames:
        if f.tag_pose is not None:
            n_pose += 1
            assert np.linalg.norm(pose_error(f.tag_pose.T_world_body, T[f.k])[3:]) < 0.05
        if f.twist is not None:
            n_twist += 1
            w, v = interval_twist(T[f.k - 1], T[f.k], f.twist.t1 - f.twist.t0)
            assert f.twist.t0 == flight.t[f.k - 1] and f.twist.t1 == f.t
            assert np.linalg.norm(f.twist.v_body - v) < 0.1 and np.linalg.norm(f.twist.omega_body - w) < 0.1
        if f.k == 0:
            assert f.imu is None and f.twist is None
        else:
            assert f.imu.t0 == flight.t[f.k - 1] and f.imu.t1 == f.t
            # packet samples are values at the packet times, each held around its stamp: frame k
            # gets packet k-1's over the interval's first half and packet k's over its second
            np.testing.assert_array_equal(f.imu.gyro, flight.imu.gyro[f.k - 1:f.k + 1])
            np.testing.assert_allclose(f.imu.t, [flight.t[f.k - 1], 0.5 * (flight.t[f.k - 1] + f.t)])
    assert n_pose >= 0.95 * len(frames) and n_twist >= 0.95 * (len(frames) - 1)
    wrong = sum(int(np.sum(m)) for m in flight.meta["wrong_id_mask"])
    assert pipe.stats["tags_rejected"] >= 0.8 * wrong          # wrong ids caught (2-tag frames give none)
    assert pipe.stats["frames"] == len(frames) and pipe.stats["twists"] == n_twist
    assert set(pipe.timings) == set(STAGES)
    for stage in ("tagpose", "flow_klt", "flow_ransac", "flow_corners", "imu"):
        assert len(pipe.timings[stage]) > 0 and all(x >= 0 for x in pipe.timings[stage])
    assert pipe.timings["detection"] == []


def test_detection_from_images_when_the_log_has_none(flight):
    no_tags = replace(flight, tags=[Tags.empty() for _ in flight.tags])
    pipe = FramePipeline(no_tags)
    assert pipe.use_detection
    frames = list(pipe.frames())
    T = true_poses(flight)
    err = [np.linalg.norm(pose_error(f.tag_pose.T_world_body, T[f.k])[3:]) for f in frames if f.tag_pose]
    assert len(err) >= 0.95 * len(frames)
    assert np.sqrt(np.mean(np.square(err))) < 0.01
    assert len(pipe.timings["detection"]) == len(frames)
    assert not FramePipeline(no_tags, use_detection=False).use_detection
    assert FramePipeline(flight, use_detection=True).use_detection
    with pytest.raises(ValueError):
        FramePipeline(flight, use_detection="sometimes")


def test_warm_up_compiles_every_kernel_a_flight_uses(flight):
    """After warm_up, a flight through the compiled frontends compiles nothing more: the
    one-time numba compilation (20-45 s on a machine's first run) is never timed as a frame's
    processing."""
    from frontends.core import backend
    if not backend.numba_available():
        pytest.skip("numba not installed")
    from frontends.core import kernels_numba as core_kernels
    from frontends.flow import kernels_numba as flow_kernels
    from frontends.pipeline import warm_up
    from frontends.tags import kernels_numba as tag_kernels
    previous = backend.active()
    backend.select("numba")
    try:
        def signatures():
            return {n: len(getattr(k, n).signatures) for k in (core_kernels, flow_kernels, tag_kernels)
                    for n in k.__all__ if hasattr(getattr(k, n), "signatures")}
        assert warm_up(flight.calib, Config()) >= 0.0
        before = signatures()
        assert before["tag_fit"] and before["refit_twist"] and before["covariance_status"]
        list(FramePipeline(flight).frames())
        assert signatures() == before
    finally:
        backend.select(previous)


def test_covariance_scaling(flight):
    short = flight.subset(np.arange(15))
    cfg = Config()
    cfg.noise.cov_scale_tagpose = 4.0
    cfg.noise.cov_scale_twist = 9.0
    a, b = list(FramePipeline(short).frames()), list(FramePipeline(short, cfg).frames())
    for fa, fb in zip(a, b):
        if fa.tag_pose is not None:
            np.testing.assert_allclose(fb.tag_pose.cov, 4.0 * fa.tag_pose.cov)
        if fa.twist is not None:
            np.testing.assert_allclose(fb.twist.cov, 9.0 * fa.twist.cov)
            np.testing.assert_allclose(fb.twist.v_body, fa.twist.v_body)


def test_dropped_images_imu_gap_and_no_images(flight):
    short = flight.slice_time(flight.t[0], flight.t[39])      # 40 packets, the IMU over them
    images = list(short.images)
    images[10] = None
    gyro = short.imu.gyro.copy()
    keep = np.ones(len(short), bool)
    keep[15:30] = False                         # IMU missing for 0.3 s
    gyro[~keep] = np.nan
    fl = replace(short, images=images, imu=ImuData(short.imu.t, gyro, short.imu.accel))
    frames = list(FramePipeline(fl).frames())
    assert any(s.kind == "twist: no image" for s in frames[10].skipped)
    assert frames[11].twist is not None          # tracks from frame 9 across the missing image
    assert any(s.kind == "imu: gap, a sample held" for f in frames for s in f.skipped)
    assert all(f.imu is not None for f in frames[1:])
    no_img = replace(short, images=None)
    frames = list(FramePipeline(no_img).frames())
    assert all(f.twist is None for f in frames) and all(f.tag_pose is not None for f in frames)


def test_twist_uses_a_propagated_pose_when_the_previous_frame_has_none(flight):
    short = flight.subset(np.arange(30))
    tags = list(short.tags)
    tags[12] = Tags.empty()
    frames = list(FramePipeline(replace(short, tags=tags)).frames())
    assert frames[12].tag_pose is None and frames[13].twist is not None
    T = true_poses(short)
    w, v = interval_twist(T[12], T[13], frames[13].twist.t1 - frames[13].twist.t0)
    assert np.linalg.norm(frames[13].twist.v_body - v) < 0.05


def _vision_flight(n=200, seed=0):
    """A measurement-level flight from a known trajectory: the course files' camera-frame
    velocities are built from the body truth with the inverse adjoint."""
    from frontends.core.calib import Calibration
    from frontends.sim import trajectory
    calib = Calibration()
    t = 0.02 + 0.02 * np.arange(n)
    s = trajectory.lawnmower().sample(t)
    T_wb = make_T(s.R_world_body, s.p_world_body)
    v_body = np.einsum("nji,nj->ni", s.R_world_body, s.v_world)
    Ad_inv = np.linalg.inv(adjoint(calib.T_body_cam))
    cam = np.column_stack([s.omega_body, v_body]) @ Ad_inv.T
    vision = VisionEstimates(T_wb, cam[:, 3:], cam[:, :3])
    fl = Flight("vision-sim", t, [Tags.empty()] * n, calib=calib, vision=vision)
    return fl, s, v_body


def test_measurement_level_flight():
    fl, s, v_body = _vision_flight()
    cfg = Config()
    cfg.noise.cov_scale_twist = 2.0
    pipe = FramePipeline(fl, cfg)
    frames = list(pipe.frames())
    assert not pipe.use_detection and len(pipe.timings["vision"]) == len(fl)
    for f in frames:
        np.testing.assert_allclose(f.tag_pose.T_world_body, fl.vision.T_world_body[f.k])
        np.testing.assert_allclose(f.tag_pose.cov, np.diag([cfg.noise.vision_rot_sigma**2] * 3 + [cfg.noise.vision_pos_sigma**2] * 3))
        assert f.twist.t0 == f.twist.t1 == f.t
        np.testing.assert_allclose(f.twist.omega_body, s.omega_body[f.k], atol=1e-9)
        np.testing.assert_allclose(f.twist.v_body, v_body[f.k], atol=1e-9)
        assert f.imu is None
    # the camera-frame noise moves through the adjoint (lever arm couples omega into v)
    Ad = adjoint(fl.calib.T_body_cam)
    C = np.diag([cfg.noise.vision_omega_sigma**2] * 3 + [cfg.noise.vision_vel_sigma**2] * 3)
    np.testing.assert_allclose(frames[0].twist.cov, 2.0 * Ad @ C @ Ad.T, atol=1e-15)
    # non-finite values: that measurement is skipped with a reason, the frame stays
    bad = VisionEstimates(fl.vision.T_world_body.copy(), fl.vision.v_cam.copy(), fl.vision.omega_cam.copy())
    bad.T_world_body[3] = np.nan
    bad.v_cam[5, 1] = np.inf
    frames = list(FramePipeline(replace(fl, vision=bad)).frames())
    assert frames[3].tag_pose is None and frames[3].twist is not None and frames[3].skipped[0].stage == "tagpose"
    assert frames[5].twist is None and frames[5].tag_pose is not None
