"""The calibration's measurement models: every analytic Jacobian against a central difference on
the manifold (poses perturbed as ``X Exp(eps e_i)``, vectors additively), the models against
their defining identities, and the SE(3) helpers against gtsam."""
import gtsam
import numpy as np
import pytest

from frontends.core import geometry as g
from frontends.core.calib import course_T_body_cam
from graph.estimators.calibration.models import CalibLayout, mount_cov_body, mount_S, shift_state, tag_model, twist_model

T0 = course_T_body_cam()
EPS = 1e-6


def _num(f, x0, dim, perturb):
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = EPS
        cols.append((f(perturb(x0, d)) - f(perturb(x0, -d))) / (2 * EPS))
    return np.stack(cols, axis=-1)


def _pose(rng, scale=1.0):
    return g.se3_exp_batch(rng.normal(size=6) * scale)


def _right(T, d):
    return T @ g.se3_exp_batch(d)


def _add(x, d):
    return x + d


@pytest.mark.parametrize("scale", [1e-5, 0.3, 2.0])
def test_se3_helpers_match_gtsam(scale):
    rng = np.random.default_rng(1)
    for _ in range(20):
        xi = rng.normal(size=6) * scale
        xi[:3] *= min(1.0, 3.0 / max(np.linalg.norm(xi[:3]), 1e-12))      # |phi| < pi: Log's branch
        P = gtsam.Pose3.Expmap(xi)
        H_exp, H_log = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
        gtsam.Pose3.Expmap(xi, H_exp)
        gtsam.Pose3.Logmap(P, H_log)
        np.testing.assert_allclose(g.se3_exp_batch(xi), P.matrix(), atol=1e-12)
        np.testing.assert_allclose(g.se3_log_batch(P.matrix()), xi, atol=1e-10)
        np.testing.assert_allclose(g.se3_jr_batch(xi), H_exp, atol=1e-10)
        np.testing.assert_allclose(g.se3_jr_inv_batch(xi), H_log, atol=1e-9)
        np.testing.assert_allclose(g.adjoint_batch(P.matrix()), P.AdjointMap(), atol=1e-12)


def _tag_case(seed, delta=0.025):
    rng = np.random.default_rng(seed)
    X = _pose(rng)
    v = rng.normal(size=3)
    omega = rng.normal(size=3)
    m = rng.normal(size=6) * 0.03
    z = X @ g.se3_exp_batch(rng.normal(size=6) * 0.02) @ mount_S(T0, m)[0]
    return X, v, omega, m, np.linalg.inv(z), delta


def _tag_e(X, v, omega, z_inv, m, delta):
    xi = np.r_[omega, X[:3, :3].T @ v]
    return tag_model(X[None], xi[None], z_inv[None], T0, m, delta)


@pytest.mark.parametrize("seed", range(4))
def test_tag_model_jacobians(seed):
    X, v, omega, m, z_inv, delta = _tag_case(seed)
    e, H_X, H_xi, H_m, H_d = (a[0] for a in _tag_e(X, v, omega, z_inv, m, delta))
    f_X = lambda Xp: _tag_e(Xp, v, omega, z_inv, m, delta)[0][0]
    np.testing.assert_allclose(H_X, _num(f_X, X, 6, _right), atol=1e-7)
    xi = np.r_[omega, X[:3, :3].T @ v]
    f_xi = lambda x: tag_model(X[None], x[None], z_inv[None], T0, m, delta)[0][0]
    np.testing.assert_allclose(H_xi, _num(f_xi, xi, 6, _add), atol=1e-7)
    f_m = lambda mp: _tag_e(X, v, omega, z_inv, mp, delta)[0][0]
    np.testing.assert_allclose(H_m, _num(f_m, m, 6, _add), atol=1e-7)
    f_d = lambda d: _tag_e(X, v, omega, z_inv, m, d[0])[0][0]
    np.testing.assert_allclose(H_d[:, None], _num(f_d, np.array([delta]), 1, _add), atol=1e-7)


def test_tag_model_is_exact_for_a_constant_twist():
    """z = X(t + delta) S when the body moves with a constant twist: the model's residual is 0."""
    rng = np.random.default_rng(5)
    X = _pose(rng)
    xi = rng.normal(size=6)
    m = rng.normal(size=6) * 0.03
    delta = 0.03
    z = X @ g.se3_exp_batch(delta * xi) @ mount_S(T0, m)[0]
    e = tag_model(X[None], xi[None], np.linalg.inv(z)[None], T0, m, delta)[0][0]
    np.testing.assert_allclose(e, 0.0, atol=1e-12)


def _twist_case(seed):
    rng = np.random.default_rng(10 + seed)
    X0 = _pose(rng)
    X1 = X0 @ g.se3_exp_batch(rng.normal(size=6) * 0.05)
    v0, v1, w0, w1 = (rng.normal(size=3) for _ in range(4))
    m = rng.normal(size=6) * 0.03
    meas = g.se3_exp_batch(rng.normal(size=6) * 0.05)
    return X0, X1, v0, v1, w0, w1, m, np.linalg.inv(meas), 0.02


def _tw(X0, X1, v0, v1, w0, w1, m, meas_inv, delta):
    xi0, xi1 = np.r_[w0, X0[:3, :3].T @ v0], np.r_[w1, X1[:3, :3].T @ v1]
    return twist_model(X0[None], X1[None], xi0[None], xi1[None], meas_inv[None], T0, m, delta)


@pytest.mark.parametrize("seed", range(4))
def test_twist_model_jacobians(seed):
    X0, X1, v0, v1, w0, w1, m, mi, d = _twist_case(seed)
    e, H_X0, H_X1, H_xi0, H_xi1, H_m, H_d = (a[0] for a in _tw(X0, X1, v0, v1, w0, w1, m, mi, d))
    np.testing.assert_allclose(H_X0, _num(lambda X: _tw(X, X1, v0, v1, w0, w1, m, mi, d)[0][0], X0, 6, _right), atol=1e-7)
    np.testing.assert_allclose(H_X1, _num(lambda X: _tw(X0, X, v0, v1, w0, w1, m, mi, d)[0][0], X1, 6, _right), atol=1e-7)
    xi0, xi1 = np.r_[w0, X0[:3, :3].T @ v0], np.r_[w1, X1[:3, :3].T @ v1]
    f0 = lambda x: twist_model(X0[None], X1[None], x[None], xi1[None], mi[None], T0, m, d)[0][0]
    f1 = lambda x: twist_model(X0[None], X1[None], xi0[None], x[None], mi[None], T0, m, d)[0][0]
    np.testing.assert_allclose(H_xi0, _num(f0, xi0, 6, _add), atol=1e-7)
    np.testing.assert_allclose(H_xi1, _num(f1, xi1, 6, _add), atol=1e-7)
    np.testing.assert_allclose(H_m, _num(lambda mm: _tw(X0, X1, v0, v1, w0, w1, mm, mi, d)[0][0], m, 6, _add), atol=1e-7)
    f_d = lambda dd: _tw(X0, X1, v0, v1, w0, w1, m, mi, dd[0])[0][0]
    np.testing.assert_allclose(H_d[:, None], _num(f_d, np.array([d]), 1, _add), atol=1e-7)


def test_twist_model_is_exact_for_a_constant_twist():
    """Frames moving with a constant twist, seen through a wrong mount d later: residual 0."""
    rng = np.random.default_rng(7)
    X0 = _pose(rng)
    xi = rng.normal(size=6)
    m = rng.normal(size=6) * 0.03
    dt, d = 0.02, 0.03
    X1 = X0 @ g.se3_exp_batch(xi * dt)
    S = mount_S(T0, m)[0]
    Y0, Y1 = X0 @ g.se3_exp_batch(d * xi) @ S, X1 @ g.se3_exp_batch(d * xi) @ S
    meas = np.linalg.inv(Y0) @ Y1
    e = twist_model(X0[None], X1[None], xi[None], xi[None], np.linalg.inv(meas)[None], T0, m, d)[0][0]
    np.testing.assert_allclose(e, 0.0, atol=1e-12)


def test_shift_state_jacobian():
    rng = np.random.default_rng(3)
    T, v, w, a = _pose(rng), rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    d = 0.02
    L = rng.normal(size=(10, 10)) * 0.1
    C = L @ L.T
    _, _, cov = shift_state(T, v, w, a, d, C[:9, :9], C[9, 9], C[:9, 9])
    # the linear map against a central difference of the shift itself, column by column
    T2, v2, _ = shift_state(T, v, w, a, d)

    def f(x):
        Tk2, vk2, _ = shift_state(T @ g.se3_exp_batch(x[:6]), v + x[6:9], w, a, d + x[9])
        return np.r_[g.se3_log_batch(np.linalg.inv(T2) @ Tk2), vk2 - v2]
    J = _num(f, np.zeros(10), 10, _add)
    np.testing.assert_allclose(cov, J @ C @ J.T, atol=1e-8)


def test_layout_and_mount_covariance_frames():
    lay = CalibLayout(True, True)
    c = lay.vector(np.arange(6.0), 0.5)
    assert lay.dim == 7 and lay.i_d == 6
    m, d = lay.split(c)
    assert d == 0.5 and np.array_equal(m, np.arange(6.0))
    assert CalibLayout(False, True).dim == 1 and CalibLayout(False, True).i_d == 0
    # a rotation error about the camera's optical axis is one about -z of the body (course mount)
    C = np.zeros((6, 6))
    C[2, 2] = 1.0
    Cb = mount_cov_body(T0, C)
    assert Cb[2, 2] == pytest.approx(1.0) and abs(Cb[0, 0]) < 1e-12


def test_the_mount_is_estimated_only_where_the_imu_runs_at_its_own_rate():
    """[selfcal] mount_min_imu_per_frame: one IMU sample held a packet (the course .mat) leaves the
    mount out of the plan (the held sample's model error biased it: README), the IMU at its own
    rate keeps it; 0 keeps it always, mount = false never; without the count (None) the setting
    alone decides."""
    from frontends.core.calib import Calibration
    from graph.estimators.calibration.plan import plan_for
    from graph.estimators.settings import SelfCalSettings

    cal = Calibration.default()
    on = lambda s, n: plan_for(s, cal, True, False, None, n).layout.mount
    assert not on(SelfCalSettings(), 1.0)
    assert on(SelfCalSettings(), 4.0)
    assert on(SelfCalSettings(), None)
    assert on(SelfCalSettings(mount_min_imu_per_frame=0.0), 1.0)
    assert not on(SelfCalSettings(mount=False), 8.0)
    assert plan_for(SelfCalSettings(), cal, True, False, None, 1.0).layout.offset     # the offset stays
