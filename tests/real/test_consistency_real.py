"""Estimator quality on the real course flight: the vision estimates as measurements, no IMU."""
import numpy as np
import pytest

from graph.config import Config
from frontends.core.geometry import make_T
from graph.estimators.ekf.filter import Ekf
from graph.estimators.smoother.offline import smooth_offline
from graph.estimators.smoother.online import Smoother
from tests.flights.test_consistency import _raw, _rmse


def _real_frames(rob6213, cfg):
    vision, vicon = rob6213 / "dataset1_vision.mat", rob6213 / "dataset1_vicon.mat"
    try:
        from frontends.logs import read_flight
        from frontends.pipeline import FramePipeline
    except ImportError:  # before the readers existed: the same frames, built here
        return _frames_from_mat(vision, vicon, cfg)
    flight = read_flight(vision, truth=vicon)
    truth = flight.truth_at_packets()
    return list(FramePipeline(flight, cfg).frames()), truth.p_world_body, truth.R_world_body, truth.v_world


def _frames_from_mat(vision, vicon, cfg):
    import scipy.io as sio

    from frontends.core.calib import course_T_body_cam
    from frontends.core.geometry import euler_to_R, skew
    from frontends.core.measurements import Frame, TagPose, Twist
    d = sio.loadmat(vision, squeeze_me=True)
    g = sio.loadmat(vicon, squeeze_me=True)["vicon"]
    nz = cfg.noise
    T_bc = course_T_body_cam()
    R_bc, p_bc = T_bc[:3, :3], T_bc[:3, 3]
    J = np.zeros((6, 6))
    J[:3, :3] = J[3:, 3:] = R_bc
    J[3:, :3] = skew(p_bc) @ R_bc
    C_tw = J @ np.diag([nz.vision_omega_sigma**2] * 3 + [nz.vision_vel_sigma**2] * 3) @ J.T
    C_pose = np.diag([nz.vision_rot_sigma**2] * 3 + [nz.vision_pos_sigma**2] * 3)
    R = euler_to_R(d["angle"])
    frames = []
    for k, t in enumerate(d["time"]):
        w_b = R_bc @ d["angVel"][k]
        v_b = R_bc @ d["linearVel"][k] - np.cross(w_b, p_bc)
        frames.append(Frame(k=k, t=float(t), tag_pose=TagPose(float(t), make_T(R[k], d["position"][k]), C_pose),
                            twist=Twist(float(t), float(t), w_b, v_b, 0.5 * (C_tw + C_tw.T))))
    return frames, g[:3].T, euler_to_R(g[3:6].T), g[6:9].T


@pytest.mark.slow
def test_real_flight_smoother_beats_raw_and_ekf(rob6213):
    cfg = Config()
    frames, p_true, R_true, v_true = _real_frames(rob6213, cfg)
    ekf = Ekf(cfg, has_imu=False)
    sm = Smoother(cfg, has_imu=False)
    for f in frames:
        ekf.add(f)
        sm.add(f)
    assert sm.stats["recovered"] == 0
    off = smooth_offline(frames, cfg, has_imu=False)
    assert off.valid.all() and np.all(np.isfinite(off.cov))
    r = {name: _rmse(est, p_true, R_true, v_true) for name, est in (
        ("raw", _raw(frames)), ("ekf", ekf.trajectory()), ("smoother_online", sm.online_trajectory()),
        ("smoother", off))}
    for name, (p, a, v) in r.items():
        print(f"real flight {name}: position {1e3 * p:.2f} mm, rotation {a:.3f} deg, velocity {1e3 * v:.1f} mm/s")
    raw, ekf_r, off_r = r["raw"], r["ekf"], r["smoother"]
    assert off_r[2] <= 0.6 * raw[2]              # velocity <= 0.6x the raw vision twist's
    assert off_r[0] <= raw[0] and off_r[1] <= raw[1]   # pose no worse than raw
    assert np.all(off_r < ekf_r)                 # beats the EKF on position, rotation, velocity
    assert np.all(np.isfinite(r["smoother_online"]))
