"""The classic EKF's model: analytic Jacobians against central differences, conventions of its
output covariance (its flights: tests/flights/test_ekf_flights.py)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frontends.core.geometry import (
    make_T,
    pose_error,
    rodrigues9,
    se3_exp,
    so3_left_jacobian,
)
from frontends.core.measurements import TagPose
from graph.config import Config
from graph.estimators.ekf import filter as ekf_filter
from graph.estimators.ekf import model as E

RNG = np.random.default_rng(7)


def num_jac(f, x, h=1e-6):
    """Central difference of f at x (columns = components of x)."""
    x = np.asarray(x, float)
    f0 = np.asarray(f(x))
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = h
        J[:, i] = (np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * h)
    return J


def random_state():
    x = np.zeros(15)
    x[E.P_] = RNG.normal(0, 1, 3)
    x[E.Q_] = [RNG.uniform(-0.6, 0.6), RNG.uniform(-0.6, 0.6), RNG.uniform(-np.pi, np.pi)]
    x[E.V_] = RNG.normal(0, 1, 3)
    x[E.BG] = RNG.normal(0, 0.05, 3)
    x[E.BA] = RNG.normal(0, 0.3, 3)
    return x


def so3_exp(w):
    return Rotation.from_rotvec(w).as_matrix()


@pytest.mark.parametrize("trial", range(5))
def test_process_jacobian_matches_central_difference(trial):
    x = random_state()
    gyro, accel = RNG.normal(0, 1, 3), RNG.normal([0, 0, 9.81], 2, 3)
    g = np.array([0.0, 0.0, -9.81])
    A = E.A_continuous(x, gyro, accel)
    A_num = num_jac(lambda y: E.f_continuous(y, gyro, accel, g), x)
    np.testing.assert_allclose(A, A_num, atol=1e-6)


@pytest.mark.parametrize("trial", range(5))
def test_fast_transition_is_I_plus_A_dt(trial):
    """The hot path builds F in scalar math from the cross-product identities
    (dR/droll = R [e_x]x, ...); it must equal I + A dt."""
    x = random_state()
    gyro, accel, dt = RNG.normal(0, 1, 3), RNG.normal([0, 0, 9.81], 2, 3), 0.02
    F = ekf_filter.Ekf(Config())._transition(x, gyro, accel, dt)
    np.testing.assert_allclose(F, np.eye(15) + E.A_continuous(x, gyro, accel) * dt, atol=1e-12)


@pytest.mark.parametrize("trial", range(5))
def test_twist_jacobian_matches_central_difference(trial):
    x = random_state()
    np.testing.assert_allclose(E.H_twist(x), num_jac(E.h_twist, x), atol=1e-7)
    dR = E.euler_dR(x[E.Q_])
    J = num_jac(lambda q: E.euler_R(q).ravel(), x[E.Q_])
    for j in range(3):
        np.testing.assert_allclose(dR[j], J[:, j].reshape(3, 3), atol=1e-7)
    np.testing.assert_allclose(E.euler_G_inv_dq(x[E.Q_], x[E.BG]),
                               num_jac(lambda q: E.euler_G_inv(q) @ x[E.BG], x[E.Q_]), atol=1e-7)


@pytest.mark.parametrize("tau", [0.0, 0.01])
def test_midpoint_twist_model_jacobian(tau):
    """The filter's twist part h(x) = Exp(w tau) R^T (v - a tau): its H against a central
    difference (w, a held fixed, as the model says)."""
    ekf = ekf_filter.Ekf(Config(), has_imu=True)
    ekf.x = random_state()
    ekf.last_sample, ekf.last_hold = (RNG.normal(0, 1, 3), np.zeros(3)), 0.02
    w, a = RNG.normal(0, 1, 3), RNG.normal(0, 1, 3)

    class Tw:
        omega_body = np.zeros(3)
        v_body = np.zeros(3)
        cov = np.eye(6)

    def h(x):
        ekf.x = x.copy()
        return -ekf._twist_part(Tw, tau, w, a)[1]  # residual = z - h with z = 0

    x0 = ekf.x.copy()
    H = ekf._twist_part(Tw, tau, w, a)[2]
    np.testing.assert_allclose(H, num_jac(h, x0), atol=1e-7)


def test_euler_rate_matrix_is_the_right_perturbation():
    """R(q + dq) = R(q) Exp(G(q) dq) to first order, and G^-1 really is G's inverse."""
    for _ in range(5):
        q = random_state()[E.Q_]
        J = num_jac(lambda dq: Rotation.from_matrix(E.euler_R(q).T @ E.euler_R(q + dq)).as_rotvec(), np.zeros(3))
        np.testing.assert_allclose(J, E.euler_G(q), atol=1e-7)
        np.testing.assert_allclose(E.euler_G_inv(q) @ E.euler_G(q), np.eye(3), atol=1e-12)
        np.testing.assert_allclose(E.R_euler(E.euler_R(q)), q, atol=1e-12)


@pytest.mark.slow
def test_rodrigues_exp_and_left_jacobian():
    for phi in [np.zeros(3), np.array([1e-7, -2e-7, 0]), RNG.normal(0, 0.5, 3), RNG.normal(0, 2, 3)]:
        Ex, Jl = (np.array(m).reshape(3, 3) for m in rodrigues9(*phi, True))
        np.testing.assert_allclose(Ex, so3_exp(phi), atol=1e-12)
        np.testing.assert_allclose(Jl, so3_left_jacobian(phi), atol=1e-12)
        u = np.linspace(0, 1, 2001)
        integral = np.trapezoid(np.stack([so3_exp(s * phi) for s in u]), u, axis=0)
        np.testing.assert_allclose(Jl, integral, atol=1e-6)


def test_pose_part_covariance_is_the_converted_one():
    ekf = ekf_filter.Ekf(Config())
    ekf.x = random_state()
    x = random_state()
    C = np.diag(RNG.uniform(0.5, 2, 6)) * 1e-4
    tp = TagPose(0.0, make_T(E.euler_R(x[E.Q_]), x[E.P_]), C)
    kind, r, H, Rm, _ = ekf._pose_part(tp)
    np.testing.assert_allclose(Rm, E.pose_meas_cov(E.euler_R(x[E.Q_]), x[E.Q_], C), atol=1e-15)
    np.testing.assert_allclose(r[:3], x[E.P_] - ekf.x[E.P_])
    np.testing.assert_allclose(r[3:], E.wrap(x[E.Q_] - ekf.x[E.Q_]), atol=1e-12)
    assert np.all(np.abs(r[3:]) <= np.pi)


def test_pose_measurement_covariance_conversion():
    """TagPose [dphi_body, dp_body] -> [dp_world, dq]: the Jacobian of z(T Exp(xi)) at xi = 0."""
    x = random_state()
    R, p = E.euler_R(x[E.Q_]), x[E.P_]
    q = x[E.Q_]

    def z(xi):
        T = make_T(R, p) @ _se3_exp(xi)
        return np.r_[T[:3, 3], E.R_euler(T[:3, :3])]

    J = num_jac(z, np.zeros(6))
    C = np.diag(RNG.uniform(0.5, 2, 6)) + 0.1
    np.testing.assert_allclose(E.pose_meas_cov(R, q, C), J @ C @ J.T, atol=1e-8)


def test_state_covariance_is_the_project_convention():
    """state_cov9 maps [dp_world, dq, dv] to [dphi_body, dp_body, dv_world]: the Jacobian of
    pose_error(T(x), T(x + dx)) and of the velocity difference."""
    x = random_state()

    def err(d):
        y = x.copy()
        y[:9] += d
        Ta = make_T(E.euler_R(x[E.Q_]), x[E.P_])
        Tb = make_T(E.euler_R(y[E.Q_]), y[E.P_])
        return np.r_[pose_error(Ta, Tb), y[E.V_] - x[E.V_]]

    M = num_jac(err, np.zeros(9))
    A = RNG.normal(0, 1, (15, 15))
    P = A @ A.T
    np.testing.assert_allclose(E.state_cov9(x, P), M @ P[:9, :9] @ M.T, atol=1e-7)


def _se3_exp(xi):
    return se3_exp(xi[None])[0]
