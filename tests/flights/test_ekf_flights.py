"""The classic EKF on simulated flights: noiseless flights reproduce the truth, filter 2, NIS of
consistent measurements, gating that never locks out, gaps (its model: tests/unit/test_ekf.py)."""
from dataclasses import replace

import numpy as np
import pytest

from frontends.core.geometry import rotation_angle
from frontends.core.measurements import TagPose
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.estimators.base import feed
from graph.estimators.ekf import filter as ekf_filter


def _errors(est, sim):
    ok = est.valid
    dp = np.linalg.norm(est.p_world_body[ok] - sim.truth.p_world_body[ok], axis=1)
    dr = np.degrees(rotation_angle(est.R_world_body[ok], sim.truth.R_world_body[ok]))
    return dp, dr


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hover", "figure8", "lawnmower", "fast_yaw"])
def test_noiseless_flight_with_imu_reproduces_truth(name, sim_frames):
    sim = sim_frames(name, 8.0, noiseless=True, seed=1)
    ekf = ekf_filter.Ekf(Config())
    for f in sim.frames:
        ekf.add(f)
    dp, dr = _errors(ekf.trajectory(), sim)
    assert dp.max() <= 1e-3 and dr.max() <= 0.05, (dp.max(), dr.max())
    assert ekf.trajectory().valid.all()


def test_noiseless_flight_without_imu_stays_close(sim_frames):
    """Without IMU the constant-velocity model is not the truth, so a filter lags a little; on
    a hover it is still within the noiseless bounds."""
    sim = sim_frames("hover", 8.0, noiseless=True, seed=1, imu=False)
    ekf = ekf_filter.Ekf(Config(), has_imu=False)
    for f in sim.frames:
        ekf.add(f)
    dp, dr = _errors(ekf.trajectory(), sim)
    assert dp.max() <= 1e-3 and dr.max() <= 0.05, (dp.max(), dr.max())


def test_filter2_dead_reckons_from_the_first_pose():
    cfg = Config()
    cfg.ekf.variant = "filter2"
    sim = simulate_frames(tr.figure_eight(duration=10.0), seed=2)
    f2 = ekf_filter.Ekf(cfg)
    f1 = ekf_filter.Ekf(Config())
    for f in sim.frames:
        f2.add(f)
        f1.add(f)
    assert f2.name == "ekf_twist" and f2.last_update == "twist"
    dp2, _ = _errors(f2.trajectory(), sim)
    dp1, _ = _errors(f1.trajectory(), sim)
    # the first pose anchors it; velocity and IMU carry it: drift, but bounded on 10 s
    assert dp2[0] < 0.05 and dp2.max() < 0.5
    assert np.sqrt(np.mean(dp2**2)) > np.sqrt(np.mean(dp1**2))
    # its covariance knows it drifts
    c2 = f2.trajectory().cov
    assert np.trace(c2[-1, 3:6, 3:6]) > np.trace(c2[1, 3:6, 3:6])


def test_nis_of_consistent_measurements_is_near_its_dof():
    sim = simulate_frames(tr.lawnmower(duration=12.0), seed=3)
    ekf = ekf_filter.Ekf(Config(), track_nis=True)
    for f in sim.frames:
        ekf.add(f)
    pose_nis = np.array(ekf.nis["pose"][50:])
    twist_nis = np.array(ekf.nis["twist"][50:])
    assert 5.0 < pose_nis.mean() < 7.0, pose_nis.mean()
    assert 5.0 < twist_nis.mean() < 7.0, twist_nis.mean()
    assert np.isfinite(ekf.last_nis) and ekf.last_innovation.shape == (12,) and ekf.last_update == "pose+twist"


@pytest.mark.slow
def test_gate_rejects_wrong_ids_and_never_locks_out():
    cfg = Config()
    cfg.ekf.gate_chi2_p = 0.001
    sim = simulate_frames(tr.figure_eight(duration=12.0), seed=4, tagpose_outlier=0.05, outlier_m=0.3)
    ekf = ekf_filter.Ekf(cfg)
    plain = ekf_filter.Ekf(Config())
    for f in sim.frames:
        ekf.add(f)
        plain.add(f)
    n_out = int(sim.tagpose_outlier.sum())
    assert n_out > 10
    assert ekf.stats["rejected"]["pose"] >= 0.9 * n_out
    assert ekf.stats["rejected"]["pose"] <= n_out + 0.01 * len(sim.frames)
    dp_g, _ = _errors(ekf.trajectory(), sim)
    dp_p, _ = _errors(plain.trajectory(), sim)
    assert np.sqrt(np.mean(dp_g**2)) < 0.6 * np.sqrt(np.mean(dp_p**2))

    # A filter that is wrong (here: the world jumps by 0.5 m under it, as after a wrong
    # initialisation) rejects every pose -- and must re-initialise from them, not diverge.
    cfg.ekf.gate_reinit_after = 5
    jumpy = ekf_filter.Ekf(cfg)
    shift = np.eye(4)
    shift[0, 3] = 0.5
    for f in simulate_frames(tr.hover(duration=6.0), seed=5).frames:
        if f.t > 3.0 and f.tag_pose is not None:
            tp = f.tag_pose
            f = replace(f, tag_pose=TagPose(tp.t, shift @ tp.T_world_body, tp.cov))
        jumpy.add(f)
    assert jumpy.stats["reinit"] >= 1
    last = jumpy.estimate()
    assert abs(last.T_world_body[0, 3] - (tr.MAT_CENTRE[0] + 0.5)) < 0.1


def test_gaps_missing_imu_and_start_without_tags():
    """No tag pose for the first frames and for 3 s in flight, dropped frames and twists, a
    missing IMU block: no exception, None before the first tag pose, bounded errors."""
    sim = simulate_frames(tr.figure_eight(duration=12.0), seed=6, drop_tagpose=[(0.0, 0.3), (5.0, 8.0)],
                          drop_frame=0.05, drop_twist=0.1)
    frames = list(sim.frames)
    k = 200
    frames[k] = replace(frames[k], imu=None)  # IMU block lost
    ekf = ekf_filter.Ekf(Config())
    states, _ = feed(ekf, frames)
    n_wait = sum(1 for f in frames if f.t < 0.3)
    assert all(s is None for s in states[:n_wait]) and states[n_wait] is not None
    assert ekf.stats["imu_gaps"] >= 1 and ekf.stats["waiting"] == n_wait
    traj = ekf.trajectory()
    dp, _ = _errors(traj, sim)
    assert dp.max() < 0.15
    gap = (sim.t > 5.0) & (sim.t < 8.0) & traj.valid
    # the covariance grows while off the mat, and the errors respect it (3 sigma)
    sig_pos = np.sqrt(np.einsum("nii->n", traj.cov[gap][:, 3:6, 3:6]))
    err = np.linalg.norm(traj.p_world_body[gap] - sim.truth.p_world_body[gap], axis=1)
    assert sig_pos[-1] > 2 * sig_pos[0]
    assert np.all(err < 3 * sig_pos + 0.01)
