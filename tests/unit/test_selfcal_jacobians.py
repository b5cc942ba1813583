"""Self-calibration (issue 14): the Jacobians of the estimators' calibrated measurement rows
against central differences -- the EKF's augmented tag-pose and flow-twist rows (the state is a
plain vector: additive perturbations), the smoother's delayed vision-twist factors (the offset's
column through the bracket weight) -- and the O(n) arrow marginals against gtsam.Marginals."""
import gtsam
import numpy as np
import pytest

from frontends.core import geometry as g
from frontends.core.calib import Calibration
from frontends.core.measurements import TagPose, Twist
from graph.config import Config
from graph.estimators.calibration.models import CalibLayout
from graph.estimators.calibration.plan import plan_for
from graph.estimators.ekf.calibrated import CalibEkf
from graph.estimators.settings import SelfCalSettings
from tests.unit.numdiff import central

EPS = 1e-6


def _num(f, x0):
    return central(f, x0, EPS)


def _ekf(seed, delta=0.003):
    rng = np.random.default_rng(seed)
    calib = Calibration.default()
    plan = plan_for(SelfCalSettings(mount=True), calib, True, False, None)    # state: core, mount (6), offset
    ekf = CalibEkf(Config(), calib=calib, has_imu=True, plan=plan)
    x = np.zeros(ekf.layout.n)
    x[0:3] = rng.normal(size=3)
    x[3:6] = rng.uniform(-0.6, 0.6, 3)               # roll, pitch, yaw away from gimbal lock
    x[6:9] = rng.normal(size=3)
    x[9:12] = rng.normal(size=3) * 0.02
    x[12:15] = rng.normal(size=3) * 0.1
    x[15:21] = rng.normal(size=6) * 1e-3             # mount: near the given one (first-order columns)
    x[21] = delta
    ekf.x = x
    ekf.last_sample = (rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.81])
    ekf.last_hold = 0.02
    return ekf, rng


@pytest.mark.parametrize("seed", range(4))
def test_ekf_tag_pose_rows(seed):
    ekf, rng = _ekf(seed)
    x0 = ekf.x.copy()

    def e_of(x):
        ekf.x = x
        return -ekf._pose_part(tp)[1]

    # the measurement at the model's own prediction: the innovation is zero, J_r^-1(e) = I exactly
    tp = TagPose(0.0, np.eye(4), np.eye(6) * 1e-4)
    ekf.x = x0
    h_err = e_of(x0)                                  # Log(z^-1 h) with z = I: h's own log
    tp = TagPose(0.0, g.se3_exp_batch(h_err), np.eye(6) * 1e-4)
    ekf.x = x0
    _, r, H, _, _ = ekf._pose_part(tp)
    assert np.max(np.abs(r)) < 1e-9
    num = _num(e_of, x0)
    # J_r(delta xi) taken as the identity: an error of the order of |delta xi|^2 (measured ~5e-6)
    np.testing.assert_allclose(H, num, atol=1e-4 * np.max(np.abs(num)))
    np.testing.assert_allclose(H[:, 21], num[:, 21], rtol=1e-6, atol=1e-8)   # the offset's column is exact


@pytest.mark.parametrize("seed", range(4))
def test_ekf_flow_twist_rows(seed):
    ekf, rng = _ekf(seed, delta=0.004)
    tw = Twist(0.0, 0.02, rng.normal(size=3), rng.normal(size=3), np.eye(6) * 1e-3, n_inliers=50)
    a_last = rng.normal(size=3)
    x0 = ekf.x.copy()

    def h_of(x):
        ekf.x = x
        _, r, _, _, _ = ekf._twist_part(tw, 0.01, None, a_last)
        return np.r_[tw.omega_body, tw.v_body] - r

    ekf.x = x0
    _, _, H, _, _ = ekf._twist_part(tw, 0.01, None, a_last)
    num = _num(h_of, x0)
    np.testing.assert_allclose(H, num, atol=1e-5 * np.max(np.abs(num)))


def test_delayed_twist_factor_columns():
    """Vision logs: the rows of a twist stamped t describing t - d on the bracketing states, the
    offset's column (through the bracket weight) against a central difference in d."""
    from graph.estimators.smoother.calib_factors import delayed_twist_factors
    rng = np.random.default_rng(3)
    n = 8
    ts = np.arange(n) * 0.02
    v = rng.normal(size=(n, 3))
    bg = rng.normal(size=(n, 3)) * 0.3
    R = g.so3_exp_batch(rng.normal(size=(n, 3)))
    lay = CalibLayout(False, True)
    Ww, Wv = np.diag([3.0, 4.0, 5.0]), np.diag([2.0, 1.0, 6.0])
    tw = [(0.101, rng.normal(size=3), rng.normal(size=3), 5)]

    def rows(d):
        facs, cost = delayed_twist_factors(tw, ts, v, bg, R, d, lay, Ww, Wv, container=False)
        return facs, cost

    d0 = 0.047
    facs, _ = rows(d0)
    assert len(facs) == 2
    for k, f in enumerate(facs):
        A, b = f.jacobian()
        ac = A[:, -1]                        # the offset's column (keys: state j, state j+1, c)
        num = (-rows(d0 + EPS)[0][k].jacobian()[1] + rows(d0 - EPS)[0][k].jacobian()[1]) / (2 * EPS)
        np.testing.assert_allclose(ac, num, rtol=1e-5, atol=1e-7)
        # whitened error = -b; the state columns: a blend, checked against a change of the states
    # rate rows: -(1 - a) b_j - a b_{j+1} - omega, whitened
    j = int(np.searchsorted(ts, 0.101 - d0, side="right")) - 1
    a = (0.101 - d0 - ts[j]) / 0.02
    e_w = -(1 - a) * bg[j] - a * bg[j + 1] - tw[0][1]
    np.testing.assert_allclose(-facs[0].jacobian()[1], Ww @ e_w, atol=1e-12)


def test_arrow_marginals_match_gtsam():
    """The O(n) marginals of a chain with a global calibration vector equal gtsam.Marginals."""
    from frontends.sim import trajectory as tr
    from frontends.sim.frames import simulate_frames
    from graph.estimators.smoother import calibrated as sc

    traj = tr.make("figure8", duration=2.0, period=5.0, yaw_rate=0.3)
    calib = Calibration.default()
    sim = simulate_frames(traj, calib, seed=2)
    plan = plan_for(SelfCalSettings(mount=True), calib, True, False, None)
    frames = sim.frames
    graph, init, key, n, records = sc._batch(frames, Config(), True, plan.kind)
    prob = sc._Problem(frames, Config(), plan, True, np.array([f.t for f in frames])[key >= 0], records)
    graph.add(sc.cf.calib_prior(plan))
    init.insert(sc.cf.KEY_C, vector=np.asarray(plan.prior_mean, float))
    facs, _ = prob.factors(init, n)
    lin = graph.linearize(init)
    for f in facs:
        lin.push_back(f)
    cov9, cov_c, cross = sc.arrow_marginals(lin, init, n)
    # gtsam's marginals of the same linear system: a nonlinear graph whose linearisation it is
    nl = gtsam.NonlinearFactorGraph()
    nl.push_back(graph)
    for f in prob.factors(init, n, container=True)[0]:
        nl.add(f)
    M = gtsam.Marginals(nl, init)
    np.testing.assert_allclose(cov_c, M.marginalCovariance(sc.cf.KEY_C), rtol=1e-5, atol=1e-12)
    from gtsam.symbol_shorthand import X
    for i in (0, n // 2, n - 1):
        np.testing.assert_allclose(cov9[i, :6, :6], M.marginalCovariance(X(i)), rtol=1e-5, atol=1e-12)
        J = M.jointMarginalCovariance(gtsam.KeyVector([X(i), sc.cf.KEY_C])).at(X(i), sc.cf.KEY_C)
        np.testing.assert_allclose(cross[i, :6], J, rtol=1e-5, atol=1e-12)


def test_single_frame_shift_matches_the_batched_one():
    from graph.estimators.calibration.fast import shift_state1
    from graph.estimators.calibration.models import shift_state
    rng = np.random.default_rng(5)
    for _ in range(5):
        T = g.se3_exp_batch(rng.normal(size=6))
        v, om, a = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        A = rng.normal(size=(9, 9))
        cov = A @ A.T
        cross = rng.normal(size=9) * 0.01
        ref = shift_state(T, v, om, a, 0.004, cov, 1e-5, cross)
        got = shift_state1(T, v, om, a, 0.004, cov, 1e-5, cross)
        for r, x in zip(ref, got):
            np.testing.assert_allclose(x, r, rtol=1e-9, atol=1e-9)   # J_r to second order: |d xi|^3


@pytest.mark.parametrize("applied", [True, False])
def test_the_mount_consider_covariance_is_the_pose_jacobian_of_the_mount(applied):
    """``corrected.consider_pose_cov``: the body pose through the mount, X = z S(m)^-1, moves by
    the right perturbation xi(dm) = Log(X(m)^-1 X(m + dm)); its Jacobian (central differences)
    carries the window's mount covariance into the pose's, J C J^T; with the given mount used
    (not applied) the covariance is the second moment about it."""
    import dataclasses

    from graph.estimators.calibration.corrected import consider_pose_cov
    from graph.estimators.calibration.fast import exp6, inv4, log6
    rng = np.random.default_rng(7)
    calib = Calibration.default()
    plan = plan_for(SelfCalSettings(mount=True, imu_offset=True), calib, True, False, None)
    T0 = np.asarray(plan.T0, float)
    c = np.r_[np.radians([0.8, -0.5, 1.1]), 0.004, -0.006, 0.003, 0.0]
    A = rng.normal(size=(7, 7)) * 1e-3
    cov_c = A @ A.T + np.diag([1e-6] * 6 + [1e-8])
    m = c[:6] if applied else np.zeros(6)
    S = T0 @ exp6(m) @ inv4(T0)
    z = exp6(rng.normal(size=6))
    X = z @ inv4(S)

    def xi(dm):
        S2 = T0 @ exp6(m + dm) @ inv4(T0)
        return log6(inv4(X) @ z @ inv4(S2))
    J = _num(xi, np.zeros(6))
    C = cov_c[:6, :6] if applied else cov_c[:6, :6] + np.outer(c[:6], c[:6])
    want = J @ C @ J.T
    got = consider_pose_cov(dataclasses.replace(plan, reference=None), c, cov_c, m, S if applied else None, applied)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-12)
