"""``Smoother.restart``: the online backend rebuilt around its newest state (its estimate and
joint X/V/B marginal information as one prior), the earlier states frozen. With no correction it
must change the causal estimates by a small fraction of their own sigma (what is lost: the
relinearisation of the past); with a right factor D the newest pose moves by exactly D."""
import numpy as np
import pytest

from frontends.core.calib import Calibration
from frontends.core.geometry import make_T, so3_exp, so3_log
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.estimators.smoother.online import Smoother


def _flight():
    traj = tr.make("figure8", duration=8.0, period=5.0, yaw_rate=0.3)
    return simulate_frames(traj, Calibration.default(), seed=4, tagpose_sigma=(0.002, 0.002),
                           twist_sigma=(0.01, 0.01)).frames


@pytest.mark.parametrize("mode,lagged", [("online", False), ("fixed_lag", False), ("fixed_lag", True)])
def test_a_restart_without_a_correction_keeps_the_online_estimates(mode, lagged):
    frames = _flight()
    cfg = Config()
    a, b = Smoother(cfg, mode=mode, lagged=lagged), Smoother(cfg, mode=mode, lagged=lagged)
    k = len(frames) // 2
    for j, f in enumerate(frames):
        a.add(f)
        b.add(f)
        if j == k:
            assert b.restart()
    assert b.stats["restarts"] == 1
    ta, tb_ = a.online_trajectory(), b.online_trajectory()
    for j in range(k + 1, len(frames)):
        sig = np.sqrt(np.diag(ta.cov[j]))
        dp = np.abs(ta.p_world_body[j] - tb_.p_world_body[j])
        assert np.all(dp < 0.2 * sig[3:6] + 1e-5)
        dr = np.linalg.norm(so3_log(ta.R_world_body[j].T @ tb_.R_world_body[j]))
        assert dr < 0.2 * np.max(sig[:3]) + 1e-5
        np.testing.assert_allclose(np.sqrt(np.diag(tb_.cov[j])), sig, rtol=0.2)
    # the states before the restart keep their estimates in the smoothed trajectory
    tb = b.trajectory(with_cov=False)
    assert np.all(np.isfinite(tb.p_world_body[:k]))
    if lagged:                      # and the lagged output keeps a covariance for every frame
        lg = b.lagged_trajectory()
        assert np.all(np.isfinite(lg.cov[:, 0, 0]))
        assert b.stats["lagged_early"] > 0


def test_a_restart_moves_the_newest_pose_by_its_right_factor():
    frames = _flight()
    sm = Smoother(Config())
    for f in frames[:100]:
        sm.add(f)
    before = sm._read(sm._n - 1).pose.matrix()
    D = make_T(so3_exp(np.radians([0.5, -0.3, 0.2])), [0.004, -0.002, 0.003])
    assert sm.restart(D)
    after = sm._read(sm._n - 1).pose.matrix()
    np.testing.assert_allclose(after, before @ D, atol=1e-12)


def test_a_window_that_fails_leaves_the_run_and_the_calibration_as_they_were():
    """A window solve that raises (a recovered backend, a singular window) is counted in
    ``stats_windows['failed']``; the flight goes on with the estimate it had (here the prior)."""
    from graph.estimators.calibration.plan import plan_for
    from graph.estimators.settings import SelfCalSettings
    from graph.estimators.smoother.windowcal import WindowCalibrated

    frames = _flight()
    cfg = Config()
    plan = plan_for(SelfCalSettings(mount=True), Calibration.default(), True, False, None)
    w = WindowCalibrated(Smoother(cfg), plan, cfg, 2.0)

    def fail(win, mf):
        raise RuntimeError("Indeterminant linear system")
    w._window = fail
    for f in frames:
        w.add(f)
        assert w.estimate() is not None or f is frames[0]
    assert w.stats_windows["failed"] >= 3 and w.stats_windows["solved"] == 0
    np.testing.assert_allclose(w.calibration().T_body_cam, Calibration.default().T_body_cam)
    assert not w.inner.motion_factors or min(w.inner.motion_factors) > len(frames) // 2   # not kept
