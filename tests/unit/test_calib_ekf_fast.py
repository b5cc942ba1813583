"""The calibrated EKF's scalar fast path for its default layout (image + IMU, the IMU offset
alone; graph/estimators/ekf/calibrated_fast.py) against the generic rows it replaces
(``CalibEkf._fast = False``): the tag-pose and twist rows and the state handed out at random
states, their Jacobians against central differences, and a whole simulated flight with an IMU
time offset -- states, covariances and the calibration's estimates and history equal to
round-off."""
import dataclasses

import numpy as np
import pytest

from frontends.core import geometry as g
from frontends.core.calib import Calibration
from frontends.core.measurements import TagPose, Twist
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.estimators.calibration.plan import plan_for
from graph.estimators.ekf.calibrated import CalibEkf
from graph.estimators.settings import SelfCalSettings
from tests.unit.numdiff import central

EPS = 1e-6
TOL = 1e-12            # relative to the largest entry of each compared quantity


def _close(a, b, tol=TOL):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=0, atol=tol * max(np.max(np.abs(b)), 1e-300))


def _pair(config=None, apply_p=0.2, sigma=0.05):
    calib = Calibration.default()
    plan = plan_for(SelfCalSettings(mount=False, apply_p=apply_p, imu_offset_sigma=sigma), calib, True, False, None)
    fast = CalibEkf(config or Config(), calib=calib, has_imu=True, plan=plan)
    generic = CalibEkf(config or Config(), calib=calib, has_imu=True, plan=plan)
    generic._fast = False
    assert fast.layout == generic.layout and fast.layout.n == 16 and fast._offset_only
    return fast, generic


def _random_state(ekfs, rng, delta):
    x = np.zeros(16)
    x[0:3] = rng.normal(size=3)
    x[3:6] = rng.uniform(-0.6, 0.6, 3)
    x[6:9] = rng.normal(size=3)
    x[9:12] = rng.normal(size=3) * 0.02
    x[12:15] = rng.normal(size=3) * 0.1
    x[15] = delta
    A = rng.normal(size=(16, 16)) * 0.05
    A[15] *= 0.01                       # delta's sigma ~4 ms: 4 ms is not significant, 30 ms is
    P = A @ A.T + np.diag(np.r_[np.full(15, 1e-4), 1e-5])
    sample = (rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.81])
    for e in ekfs:
        e.x, e.P = x.copy(), P.copy()
        e.last_sample = sample
        e.last_hold = 0.02
        e._gyro_mean = None
    return x


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("omega", [True, False])
def test_fast_rows_equal_the_generic_ones(seed, omega):
    cfg = Config()
    cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, use_twist_omega=omega))
    fast, generic = _pair(cfg)
    rng = np.random.default_rng(seed)
    _random_state((fast, generic), rng, delta=rng.normal() * 0.02)
    tp = TagPose(0.0, g.se3_exp_batch(rng.normal(size=6)), np.eye(6) * 1e-4)
    tw = Twist(0.0, 0.02, rng.normal(size=3), rng.normal(size=3), np.eye(6) * 1e-3, n_inliers=50)
    a_last = tuple(rng.normal(size=3).tolist())
    gm = tuple(rng.normal(size=3).tolist())
    for mean in (None, gm):
        fast._gyro_mean, generic._gyro_mean = mean, None if mean is None else np.array(mean)
        for part in (lambda e: e._pose_part(tp), lambda e: e._twist_part(tw, 0.01, None, a_last)):
            a, b = part(fast), part(generic)
            assert a[0] == b[0] and a[4] is b[4]
            for u, v in zip(a[1:4], b[1:4]):
                _close(u, v)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("delta", [0.0, 0.004, 0.03])
def test_fast_state_equals_the_generic_one(seed, delta):
    """Both branches: delta significant (shifted by it) or not (conditioned on the given one)."""
    fast, generic = _pair()
    rng = np.random.default_rng(seed)
    x = _random_state((fast, generic), rng, delta)
    gyro, accel = rng.normal(size=3), rng.normal(size=3)
    for args in ((), (gyro, accel)):
        a, b = fast._state(0.5, x, fast.P, *args), generic._state(0.5, x, generic.P, *args)
        assert a.t == b.t
        for u, v in ((a.T_world_body, b.T_world_body), (a.v_world, b.v_world), (a.bias, b.bias), (a.cov, b.cov)):
            _close(u, v)
    # the significance test is the plan's: both branches are reached over these deltas
    sig = generic.plan.significance(x[15:], fast.P[15:, 15:])["time_offset"][1]
    assert sig == (delta == 0.03)


def _num(f, x0):
    return central(f, x0, EPS)


@pytest.mark.parametrize("seed", range(4))
def test_fast_tag_pose_rows_against_central_differences(seed):
    fast, _ = _pair()
    rng = np.random.default_rng(seed)
    x0 = _random_state((fast,), rng, delta=0.003)

    def e_of(x):
        fast.x = x
        return -fast._pose_part(tp)[1]

    tp = TagPose(0.0, np.eye(4), np.eye(6) * 1e-4)
    tp = TagPose(0.0, g.se3_exp_batch(e_of(x0)), np.eye(6) * 1e-4)   # at the model's own prediction
    fast.x = x0
    _, r, H, _, _ = fast._pose_part(tp)
    assert np.max(np.abs(r)) < 1e-9
    num = _num(e_of, x0)
    np.testing.assert_allclose(H, num, atol=1e-4 * np.max(np.abs(num)))   # J_r(delta xi) ~ I: |delta xi|^2
    np.testing.assert_allclose(H[:, 15], num[:, 15], rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("seed", range(4))
def test_fast_twist_rows_against_central_differences(seed):
    fast, _ = _pair()
    rng = np.random.default_rng(seed)
    x0 = _random_state((fast,), rng, delta=0.004)
    tw = Twist(0.0, 0.02, rng.normal(size=3), rng.normal(size=3), np.eye(6) * 1e-3, n_inliers=50)
    a_last = rng.normal(size=3)

    def h_of(x):
        fast.x = x
        return np.r_[tw.omega_body, tw.v_body] - fast._twist_part(tw, 0.01, None, a_last)[1]

    fast.x = x0
    H = fast._twist_part(tw, 0.01, None, a_last)[2]
    num = _num(h_of, x0)
    np.testing.assert_allclose(H, num, atol=1e-5 * np.max(np.abs(num)))


def test_fast_path_equals_the_generic_one_on_a_flight():
    """8 s figure-eight, two IMU samples a frame, the IMU 20 ms late: every frame's filter state
    and covariance, the state handed out, and the calibration's estimate and history."""
    calib = Calibration.default()
    traj = tr.make("figure8", duration=8.0, period=4.0, yaw_rate=0.3)
    sim = simulate_frames(traj, calib, seed=3, imu_per_frame=2, imu_time_offset_s=0.02)
    fast, generic = _pair()
    applied = set()
    for f in sim.frames:
        fast.add(f)
        generic.add(f)
        a, b = fast.estimate(), generic.estimate()
        assert (a is None) == (b is None)
        if a is None:
            continue
        _close(fast.x, generic.x)
        _close(fast.P, generic.P)
        for u, v in ((a.T_world_body, b.T_world_body), (a.v_world, b.v_world), (a.bias, b.bias), (a.cov, b.cov)):
            _close(u, v)
        applied.add(generic.plan.significance(generic.x[15:], generic.P[15:, 15:])["time_offset"][1])
    assert applied == {False, True}             # both branches of the state handed out ran
    ca, cb = fast.calibration(), generic.calibration()
    assert ca.applied == cb.applied
    _close(ca.time_offset_imu_s, cb.time_offset_imu_s)
    _close(ca.var_time_offset_imu, cb.var_time_offset_imu)
    assert abs(cb.time_offset_imu_s - 0.02) < 0.002          # and it is an estimate of the offset
    for u, v in zip(fast.calibration_history().arrays(), generic.calibration_history().arrays()):
        _close(np.nan_to_num(u), np.nan_to_num(v))
    ta, tb = fast.trajectory(), generic.trajectory()
    for name in ("p_world_body", "R_world_body", "v_world", "cov", "bias"):
        _close(getattr(ta, name), getattr(tb, name))


@pytest.mark.parametrize("n, m", [(16, 12), (94, 6), (94, 12)])
def test_low_rank_joseph_form_is_the_product_form(n, m):
    """The large-state update's (I - KH) P (I - KH)^T + K R K^T through its rank-m factors, for
    the optimal gain and for any other."""
    from graph.estimators.ekf.update import joseph_lowrank
    rng = np.random.default_rng(n + m)
    A = rng.normal(size=(n, n))
    P = A @ A.T / n
    H = rng.normal(size=(m, n))
    B = rng.normal(size=(m, m))
    Rm = B @ B.T / m + np.eye(m) * 0.1
    PHt = P @ H.T
    for K in (np.linalg.solve(H @ PHt + Rm, PHt.T).T, rng.normal(size=(n, m)) * 0.1):
        IKH = np.eye(n) - K @ H
        _close(joseph_lowrank(P, PHt, K, H, Rm), IKH @ P @ IKH.T + K @ Rm @ K.T)


def test_vision_log_history_equals_the_per_frame_estimates():
    """A vision-estimate log (no IMU, the twist 20 ms late: the clones): the history built at
    once equals the one of a plan.estimate per frame."""
    calib = Calibration.default()
    traj = tr.make("figure8", duration=3.0, period=4.0, yaw_rate=0.3)
    sim = simulate_frames(traj, calib, seed=2, imu=False, twist_instant=True, twist_time_offset_s=0.02)
    plan = plan_for(SelfCalSettings(), calib, False, True, None)
    ekf = CalibEkf(Config(), calib=calib, has_imu=False, plan=plan)
    assert ekf.kind == "twist" and ekf.layout.n_clones > 0
    for f in sim.frames:
        ekf.add(f)
    fast = ekf.calibration_history().arrays()
    ekf._fast = False
    for u, v in zip(fast, ekf.calibration_history().arrays()):
        np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("dm, delta", [(0.0, 0.0), (0.05, 0.0), (0.0, 0.03), (0.05, 0.03)])
def test_fast_state_with_the_mount_equals_the_generic_one(seed, dm, delta):
    """[selfcal] ekf_mount: the state handed out (the rows stay the generic ones) with none, some
    or all of the mount's rotation, translation and the offset significant."""
    calib = Calibration.default()
    plan = plan_for(SelfCalSettings(mount=True), calib, True, False, None)
    fast, generic = (CalibEkf(Config(), calib=calib, has_imu=True, plan=plan) for _ in range(2))
    generic._fast = False
    assert fast.layout.n == 22 and fast._state_fast and not fast._offset_only
    rng = np.random.default_rng(seed)
    x = np.zeros(22)
    x[0:3], x[3:6], x[6:9] = rng.normal(size=3), rng.uniform(-0.6, 0.6, 3), rng.normal(size=3)
    x[9:15] = rng.normal(size=6) * 0.05
    x[15:18] = dm * rng.choice([-1.0, 1.0], 3)          # rotation: 0.05 rad against a ~5 mrad sigma
    x[18:21] = rng.normal(size=3) * 1e-4                  # translation: never significant
    x[21] = delta
    A = rng.normal(size=(22, 22)) * 0.05
    A[15:] *= 0.01
    P = A @ A.T + np.diag(np.r_[np.full(15, 1e-4), np.full(6, 1e-6), 1e-5])
    for e in (fast, generic):
        e.last_sample = (rng.normal(size=3), rng.normal(size=3) + [0, 0, 9.81])
    generic.last_sample = fast.last_sample
    sig = plan.significance(x[15:], P[15:, 15:])
    assert sig["rotation"][1] == (dm > 0) and not sig["translation"][1] and sig["time_offset"][1] == (delta > 0)
    a, b = fast._state(0.5, x, P), generic._state(0.5, x, P)
    for u, v in ((a.T_world_body, b.T_world_body), (a.v_world, b.v_world), (a.bias, b.bias), (a.cov, b.cov)):
        _close(u, v)
