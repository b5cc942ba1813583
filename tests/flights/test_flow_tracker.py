"""The optical-flow tracker (frontends.flow.tracker) on the images `simulate` renders: the twist
it measures against the truth with an honest covariance, and why it gives none when it gives
none (the twist's maths: tests/unit/test_flow.py)."""
import numpy as np
import pytest
from scipy.stats import chi2

from frontends.config import FlowConfig
from frontends.core.geometry import make_T, so3_exp, so3_log
from frontends.flow.tracker import FlowTracker

pytestmark = pytest.mark.slow      # its fixture renders a flight (~0.7 s here); KLT on every image


@pytest.fixture(scope="module")
def sim_flight():
    from frontends.sim import trajectory
    from frontends.sim.simulate import SimOptions, simulate
    return simulate(trajectory.figure_eight(duration=4.0), opts=SimOptions(seed=11, imu=False))


def interval_twist(T0, T1, dt):
    """The body twist that moves T0 to T1 over dt (what the flow over a frame measures)."""
    w = so3_log(T0[:3, :3].T @ T1[:3, :3]) / dt
    Rm = T0[:3, :3] @ so3_exp(w * dt / 2)
    return w, Rm.T @ (T1[:3, 3] - T0[:3, 3]) / dt


@pytest.mark.parametrize("fb_check", [False, True], ids=["one-way", "forward-backward"])
def test_tracker_on_simulated_images(sim_flight, fb_check):
    fl = sim_flight
    T = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
    tr = FlowTracker(fl.calib, FlowConfig(fb_check=fb_check))
    errs, nees, n_none = [], [], 0
    for k in range(len(fl)):
        tw, info = tr.step(fl.t[k], fl.images[k], T[k - 1] if k else None, T[k])
        if k == 0:
            assert tw is None and info["reason"] == "first frame"
            continue
        if tw is None:
            n_none += 1
            continue
        assert tw.t0 == fl.t[k - 1] and tw.t1 == fl.t[k] and tw.n_inliers >= 10
        w, v = interval_twist(T[k - 1], T[k], fl.t[k] - fl.t[k - 1])
        d = np.r_[tw.omega_body - w, tw.v_body - v]
        errs.append(d)
        nees.append(d @ np.linalg.solve(tw.cov, d))
    errs = np.array(errs)
    v_rmse = np.sqrt(np.mean(np.sum(errs[:, 3:] ** 2, axis=1)))
    w_rmse = np.sqrt(np.mean(np.sum(errs[:, :3] ** 2, axis=1)))
    print(f"\n[rendered images] body velocity RMSE {v_rmse:.4f} m/s, angular rate RMSE {w_rmse:.4f} rad/s, "
          f"mean NEES {np.mean(nees):.2f} (median {np.median(nees):.2f}) over {len(nees)} frames")
    assert n_none == 0
    assert v_rmse < 0.05 and w_rmse < 0.05
    # KLT errors are not white; the covariance (floored at min_sigma_px) must not be overconfident
    assert np.mean(nees) < chi2.ppf(0.975, 6 * len(nees)) / len(nees)


def test_tracker_without_pose_gap_reset_and_bad_input(sim_flight):
    fl = sim_flight
    T = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
    tr = FlowTracker(fl.calib)
    assert tr.step(fl.t[0], fl.images[0], None)[0] is None
    tw, info = tr.step(fl.t[1], fl.images[1], None)
    assert tw is None and "no pose" in info["reason"] and info["n_tracked"] > 0
    tw, info = tr.step(fl.t[2], fl.images[2], T[1])
    assert tw is not None, info
    tw, info = tr.step(fl.t[2], fl.images[3], T[2])            # time did not advance
    assert tw is None and "time" in info["reason"]
    tw, info = tr.step(fl.t[3] + 1.0, fl.images[4], T[3])      # frames 1 s apart
    assert tw is None and "max_dt" in info["reason"]
    tr.reset()
    tw, info = tr.step(fl.t[5], np.dstack([fl.images[5]] * 3), T[4])   # RGB accepted
    assert tw is None and info["reason"] == "first frame"
    tw, info = tr.step(fl.t[6], fl.images[6], T[5])
    assert tw is not None, info
    strict = FlowTracker(fl.calib, FlowConfig(min_inliers=10_000))
    strict.step(fl.t[0], fl.images[0], None)
    tw, info = strict.step(fl.t[1], fl.images[1], T[0])
    assert tw is None and info["reason"]
    blank = np.full_like(fl.images[0], 128)
    tr.reset()
    tr.step(fl.t[0], blank, None)
    tw, info = tr.step(fl.t[1], blank, T[0])
    assert tw is None and "corners" in info["reason"]


@pytest.mark.parametrize("fb_check", [False, True], ids=["one-way", "forward-backward"])
def test_klt_prediction_falls_back_to_the_full_pyramid_when_wrong(sim_flight, fb_check):
    """A wildly wrong predicted motion must not cost the twist: KLT retries without it."""
    fl = sim_flight
    T = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
    tr = FlowTracker(fl.calib, FlowConfig(fb_check=fb_check))
    for k in range(3):
        tr.step(fl.t[k], fl.images[k], T[k - 1] if k else None, T[k])
    tr._last_xi = np.array([3.0, -3.0, 2.0, 2.0, 2.0, 0.0])      # ~20 px off everywhere
    tw, info = tr.step(fl.t[3], fl.images[3], T[2], T[3])
    assert tw is not None, info
    w, v = interval_twist(T[2], T[3], fl.t[3] - fl.t[2])
    assert np.linalg.norm(tw.v_body - v) < 0.05 and np.linalg.norm(tw.omega_body - w) < 0.05
