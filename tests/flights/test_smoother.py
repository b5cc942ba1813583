"""The gtsam smoother on simulated flights: noiseless flights reproduce the truth, batch LM and
iSAM2-to-the-end agree, robust to wrong tag ids, gaps and failures, fixed-lag stays bounded, the
offline chain marginals are gtsam's (its IMU model: tests/unit/test_smoother_models.py)."""
from dataclasses import replace

import numpy as np
import pytest

from frontends.core.geometry import rotation_angle
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.estimators.base import feed
from graph.estimators.smoother.offline import smooth_offline
from graph.estimators.smoother.online import Smoother


def _err(est, sim, rows=None):
    ok = est.valid if rows is None else (est.valid & rows)
    dp = np.linalg.norm(est.p_world_body[ok] - sim.truth.p_world_body[ok], axis=1)
    dr = np.degrees(rotation_angle(est.R_world_body[ok], sim.truth.R_world_body[ok]))
    dv = np.linalg.norm(est.v_world[ok] - sim.truth.v_world[ok], axis=1)
    return dp, dr, dv


def _run(frames, cfg=None, has_imu=True, mode="online"):
    sm = Smoother(cfg or Config(), has_imu=has_imu, mode=mode)
    for f in frames:
        sm.add(f)
    return sm


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hover", "figure8", "lawnmower", "fast_yaw"])
def test_noiseless_flight_reproduces_truth(name, sim_frames):
    sim = sim_frames(name, 8.0, noiseless=True, seed=1)
    sm = _run(sim.frames)
    for est in (sm.online_trajectory(), sm.trajectory(with_cov=False),
                smooth_offline(sim.frames, Config(), with_cov=False)):
        dp, dr, _ = _err(est, sim)
        assert est.valid.all()
        assert dp.max() <= 1e-3 and dr.max() <= 0.05, (est.name, dp.max(), dr.max())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["figure8", "fast_yaw"])
def test_noiseless_flight_without_imu_reproduces_truth(name, sim_frames):
    """Without IMU the twists' relative poses are exact, so the smoothed trajectory is, too (the
    causal estimate is not: the constant-velocity model lags at the newest frame)."""
    sim = sim_frames(name, 8.0, noiseless=True, seed=1, imu=False)
    sm = _run(sim.frames, has_imu=False)
    for est in (sm.trajectory(with_cov=False), smooth_offline(sim.frames, Config(), has_imu=False, with_cov=False)):
        dp, dr, _ = _err(est, sim)
        assert dp.max() <= 1e-3 and dr.max() <= 0.05, (est.name, dp.max(), dr.max())
        assert est.bias is None


@pytest.mark.slow
def test_batch_and_isam2_to_the_end_agree():
    sim = simulate_frames(tr.lawnmower(duration=12.0), seed=2, tagpose_outlier=0.03, drop_tagpose=0.1,
                          drop_twist=0.1, drop_frame=0.02)
    cfg = Config()
    batch = smooth_offline(sim.frames, cfg, method="batch")
    isam = smooth_offline(sim.frames, cfg, method="isam2")
    assert batch.valid.all() and isam.valid.all()
    dp = np.linalg.norm(batch.p_world_body - isam.p_world_body, axis=1)
    dr = np.degrees(rotation_angle(batch.R_world_body, isam.R_world_body))
    assert dp.max() <= 1e-3 and dr.max() <= 0.05, (dp.max(), dr.max())
    # marginals of both: same covariance (both linearise the same graph at nearly the same point)
    np.testing.assert_allclose(batch.cov[100], isam.cov[100], rtol=0.05, atol=1e-9)
    # and symmetric positive definite everywhere
    np.linalg.cholesky(batch.cov)


@pytest.mark.slow
def test_wrong_tag_ids_do_not_drag_the_trajectory():
    kw = dict(seed=3, duration=10.0)
    clean = simulate_frames(tr.figure_eight(), **kw)
    dirty = simulate_frames(tr.figure_eight(), tagpose_outlier=0.05, outlier_m=0.3, **kw)
    n_out = int(dirty.tagpose_outlier.sum())
    assert n_out > 10
    e_clean = _err(smooth_offline(clean.frames, Config(), with_cov=False), clean)[0]
    e_dirty = _err(smooth_offline(dirty.frames, Config(), with_cov=False), dirty)[0]
    assert np.sqrt(np.mean(e_dirty**2)) < 1.5 * np.sqrt(np.mean(e_clean**2))
    assert e_dirty.max() < 0.02
    sm = _run(dirty.frames)
    assert sm.stats["downweighted"] >= 0.9 * n_out


@pytest.mark.slow
@pytest.mark.parametrize("has_imu", [True, False])
def test_off_the_mat_dropped_frames_and_late_start(has_imu):
    """No tag pose for the first 0.3 s and for 5 s in flight (off the mat), 5 % of the frames
    lost, 10 % of the twists missing: no exception, None before the first tag pose, errors
    bounded and inside the marginal covariance."""
    sim = simulate_frames(tr.figure_eight(duration=14.0), seed=4, imu=has_imu,
                          drop_tagpose=[(0.0, 0.3), (6.0, 11.0)], drop_frame=0.05, drop_twist=0.1)
    frames = list(sim.frames)
    if has_imu:
        k = 300
        frames[k] = replace(frames[k], imu=None)
    sm = Smoother(Config(), has_imu=has_imu)
    states, _ = feed(sm, frames)
    n_wait = sum(1 for f in frames if f.t < 0.3)
    assert all(s is None for s in states[:n_wait]) and states[n_wait] is not None
    assert sm.stats["waiting"] == n_wait and sm.stats["recovered"] == 0
    if has_imu:
        assert sm.stats["imu_gaps"] >= 1
    online = sm.online_trajectory()
    smoothed = sm.trajectory()
    assert not online.valid[:n_wait].any() and online.valid[n_wait:].all()
    gap = (sim.t > 6.0) & (sim.t < 11.0)
    for est in (online, smoothed):
        dp, _, _ = _err(est, sim)
        assert dp.max() < (0.1 if has_imu else 0.5), (est.name, dp.max())
        # inside 4 sigma of its own position marginal throughout the gap
        rows = gap & est.valid
        sig = np.sqrt(np.einsum("nii->n", est.cov[rows][:, 3:6, 3:6]))
        err = np.linalg.norm(est.p_world_body[rows] - sim.truth.p_world_body[rows], axis=1)
        assert np.all(err < 4 * sig), (est.name, np.max(err / sig))


@pytest.mark.slow
def test_failed_update_is_recovered_and_counted(fail_smoother_update):
    sim = simulate_frames(tr.figure_eight(duration=8.0), seed=5)
    sm = Smoother(Config())
    fail_smoother_update(200)
    for f in sim.frames:
        sm.add(f)
    assert sm.stats["recovered"] == 1
    for est in (sm.online_trajectory(), sm.trajectory()):
        assert est.valid.all()
        dp, dr, _ = _err(est, sim)
        assert dp.max() < 0.03 and dr.max() < 2.0


def test_duplicate_time_stamp_and_degenerate_covariance_do_not_escape():
    """A frame repeating the previous time stamp (dt = 0) and a tag pose whose covariance is
    nearly singular: whatever gtsam makes of it, add() never raises."""
    sim = simulate_frames(tr.hover(duration=4.0), seed=6, imu=False)
    frames = list(sim.frames)
    from frontends.core.measurements import TagPose
    f = frames[100]
    frames.insert(101, replace(f, imu=None))
    tp = frames[150].tag_pose
    frames[150] = replace(frames[150], tag_pose=TagPose(tp.t, tp.T_world_body, np.eye(6) * 1e-24), imu=None)
    sm = Smoother(Config(), has_imu=False)
    for f in frames:
        sm.add(f)
    est = sm.online_trajectory()
    assert est.valid.all()
    assert np.linalg.norm(est.p_world_body[-1] - sim.truth.p_world_body[-1]) < 0.05


@pytest.mark.slow
def test_fixed_lag_is_bounded_and_close_to_the_full_smoother():
    cfg = Config()
    cfg.smoother.lag_s = 1.0
    sim = simulate_frames(tr.lawnmower(duration=16.0), seed=7, drop_tagpose=0.05)
    fl = _run(sim.frames, cfg, mode="fixed_lag")
    n_keys = fl._backend.calculateEstimate().size()
    assert n_keys <= 3 * (1.0 * 60 + 5)   # X, V, B per frame of the last lag_s (jittered 50 Hz)
    assert fl.stats["recovered"] == 0
    lagged = fl.trajectory(with_cov=False)
    full = smooth_offline(sim.frames, cfg, with_cov=False)
    online = fl.online_trajectory()
    e_lag, e_full, e_on = (np.sqrt(np.mean(_err(e, sim)[0] ** 2)) for e in (lagged, full, online))
    assert lagged.valid.all()
    assert e_lag < 0.8 * e_on          # smoothing over the window helps ...
    assert e_lag < 1.3 * e_full        # ... nearly as much as smoothing over everything


@pytest.mark.slow
def test_fixed_lag_batch_backend_runs():
    cfg = Config()
    cfg.smoother.lag_s = 0.5
    cfg.smoother.fixed_lag = "batch"
    sim = simulate_frames(tr.hover(duration=3.0), seed=8)
    fl = _run(sim.frames, cfg, mode="fixed_lag")
    dp, _, _ = _err(fl.trajectory(with_cov=False), sim)
    assert dp.max() < 0.03
    assert fl.estimate().cov is not None


def test_state_conventions():
    """estimate(): pose cov = gtsam's Pose3 marginal (right perturbation), velocity world,
    bias [gyro, accel]; on request when online_cov is off."""
    sim = simulate_frames(tr.hover(duration=3.0), seed=9, bias0=[0.01, -0.02, 0.005, 0.1, -0.05, 0.08])
    cfg = Config()
    cfg.smoother.online_cov = False
    sm = _run(sim.frames, cfg)
    s = sm.estimate()
    assert s.cov is None
    s = sm.estimate(with_cov=True)
    assert s.cov.shape == (9, 9)
    np.linalg.cholesky(s.cov)
    isam = sm._backend
    i = sm._n - 1
    from gtsam.symbol_shorthand import V, X
    np.testing.assert_allclose(s.cov[:6, :6], isam.marginalCovariance(X(i)), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(s.cov[6:, 6:], isam.marginalCovariance(V(i)), rtol=1e-6, atol=1e-12)
    jm = isam.jointMarginalCovariance([X(i), V(i)])
    np.testing.assert_allclose(s.cov[:6, 6:], jm.at(X(i), V(i)), rtol=1e-9, atol=1e-15)
    np.testing.assert_array_equal(s.cov, s.cov.T)
    # the gyro bias is observable within 3 s (to a few sigma), in the project's order
    assert np.all(np.abs(s.bias[:3] - sim.bias[-1, :3]) < 0.005)


@pytest.mark.slow
@pytest.mark.parametrize("has_imu", [True, False])
def test_fixed_lag_survives_a_rough_flight(has_imu):
    """gtsam's incremental fixed-lag smoother has had marginalisation bugs (segfaults, map::at):
    a short lag (many marginalisations), frames lost, tag poses and twists missing for stretches
    and at random, wrong tag ids -- 2,500 frames without a failure, errors bounded.
    (tests/bench/bench_estimators.py runs 20,000 frames.)"""
    cfg = Config()
    cfg.smoother.lag_s = 0.3
    sim = simulate_frames(tr.lawnmower(duration=50.0), seed=10, imu=has_imu, drop_frame=0.05, drop_twist=0.2,
                          drop_tagpose=0.2, tagpose_outlier=0.02)
    frames = list(sim.frames)
    # a stretch with neither tag pose nor twist: the motion model alone carries the states
    for k in range(1200, 1260):
        frames[k] = replace(frames[k], tag_pose=None, twist=None)
    fl = _run(frames, cfg, mode="fixed_lag")
    assert fl.stats["recovered"] == 0
    est = fl.trajectory(with_cov=False)
    assert est.valid.all()
    dp, _, _ = _err(est, sim)
    assert np.sqrt(np.mean(dp**2)) < 0.01 and dp.max() < (0.1 if has_imu else 0.3)
    assert fl._backend.calculateEstimate().size() <= 3 * (0.3 * 60 + 5)


@pytest.mark.slow
def test_offline_chain_marginals_equal_gtsam_marginals():
    """The O(n) block-tridiagonal marginals of smooth_offline (the speed-up of issue 6) are the
    covariances gtsam.Marginals gives on the same graph, at the same linearisation point."""
    import gtsam
    import numpy as np

    import graph.estimators.smoother.factors as SF
    import graph.estimators.smoother.offline as S
    from frontends.sim import trajectory
    from frontends.sim.frames import simulate_frames
    from graph.config import Config

    frames = simulate_frames(trajectory.figure_eight(duration=8.0), seed=3, drop_tagpose=0.2).frames
    graph, init, _, n = S.batch_graph(frames, Config(), True)
    result = gtsam.LevenbergMarquardtOptimizer(graph, init, gtsam.LevenbergMarquardtParams()).optimize()
    fast = S._chain_marginals(graph, result, n)
    assert fast is not None and fast.shape == (n, 9, 9)
    marg = gtsam.Marginals(graph, result)
    for i in sorted({0, 1, n // 3, n // 2, n - 2, n - 1}):
        ref = SF._joint_cov(marg, i)
        sd = np.sqrt(np.diag(ref))
        assert np.max(np.abs(fast[i] - ref) / np.outer(sd, sd)) < 1e-8, i
    # and smooth_offline hands them out
    est = S.smooth_offline(frames, Config(), with_cov=True)
    rows = np.flatnonzero(np.isfinite(est.p_world_body[:, 0]))
    assert np.isfinite(est.cov[rows]).all()
