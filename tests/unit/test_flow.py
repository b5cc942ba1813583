"""Optical-flow twist (frontends.flow).

What must hold: the motion-field matrix is the derivative of the projection of a static point
seen from a moving camera; an exact flow field gives the twist to 1e-6; the adjoint agrees with a
finite difference of a known rigid motion (lever arm included); finite-displacement tracks give
the twist to second order; RANSAC keeps the right twist with 30 % outlier tracks; with pixel noise
on the tracks the covariance is honest (mean NEES in its 95 % chi-square interval). The tracker on
the images `simulate` renders: tests/flights/test_flow_tracker.py.
"""
import numpy as np
import pytest
from scipy.stats import chi2

from frontends.config import FlowConfig
from frontends.core.calib import Calibration
from frontends.core.geometry import adjoint, euler_to_R, make_T, skew, so3_exp, so3_log
from frontends.flow.tracker import detect_corners
from frontends.flow.twist import (
    inverse_depth,
    motion_field_matrix,
    ransac,
    ransac_iterations,
    twist_from_tracks,
)

CALIB = Calibration()


def lstsq_twist(xy, flow, inv_depth):
    """The motion field solved by plain least squares (the reference the tests compare with)."""
    M = motion_field_matrix(xy, inv_depth)
    xi = np.linalg.lstsq(M.reshape(-1, 6), np.asarray(flow).reshape(-1), rcond=None)[0]
    return xi, M, (M.reshape(-1, 6) @ xi).reshape(-1, 2) - flow
CAM = CALIB.camera
F = 0.5 * (CAM.K[0, 0] + CAM.K[1, 1])


def se3_exp(xi):
    """[omega; v] -> 4x4 (closed form), for constant-twist motion."""
    w, v = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    th = np.linalg.norm(w)
    W = skew(w)
    if th < 1e-9:
        V = np.eye(3) + 0.5 * W
    else:
        V = np.eye(3) + (1 - np.cos(th)) / th**2 * W + (th - np.sin(th)) / th**3 * W @ W
    return make_T(so3_exp(w), V @ v)


def scene(rng):
    """A camera pose over the mat (body tilted, any yaw) and a camera twist [omega; v]."""
    p = np.array([rng.uniform(1, 2.5), rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.8)])
    R = euler_to_R([rng.normal(0, 0.15), rng.normal(0, 0.15), rng.uniform(-3, 3)])
    T_wc = make_T(R, p) @ CALIB.T_body_cam
    return T_wc, np.r_[rng.normal(0, 0.5, 3), rng.normal(0, 0.8, 3)]


def ground_points(T_wc, n, rng):
    """World points on z = 0 seen at random pixels."""
    px = np.column_stack([rng.uniform(10, CAM.width_px - 10, n), rng.uniform(10, CAM.height_px - 10, n)])
    xy = CAM.normalize(px)
    rho = inverse_depth(xy, T_wc)
    Pc = np.column_stack([xy, np.ones(n)]) / rho[:, None]
    return Pc @ T_wc[:3, :3].T + T_wc[:3, 3]


def observe(T_wc, Pw):
    Pc = (Pw - T_wc[:3, 3]) @ T_wc[:3, :3]
    return Pc[:, :2] / Pc[:, 2:], Pc


def tracks(T_wc, xi, Pw, dt):
    """Exact tracks of static points under a constant camera twist over dt."""
    T1 = T_wc @ se3_exp(xi * dt)
    return observe(T_wc, Pw)[0], observe(T1, Pw)[0], T1


def test_inverse_depth_is_the_ray_plane_intersection():
    rng = np.random.default_rng(0)
    T_wc, _ = scene(rng)
    Pw = ground_points(T_wc, 50, rng)
    assert np.abs(Pw[:, 2]).max() < 1e-12
    xy, Pc = observe(T_wc, Pw)
    np.testing.assert_allclose(inverse_depth(xy, T_wc), 1 / Pc[:, 2], rtol=1e-12)


def test_motion_field_matrix_is_the_derivative_of_the_projection():
    rng = np.random.default_rng(1)
    T_wc, xi = scene(rng)
    Pw = ground_points(T_wc, 40, rng)
    xy, Pc = observe(T_wc, Pw)
    h = 1e-6
    num = (observe(T_wc @ se3_exp(xi * h), Pw)[0] - observe(T_wc @ se3_exp(-xi * h), Pw)[0]) / (2 * h)
    M = motion_field_matrix(xy, 1 / Pc[:, 2])
    np.testing.assert_allclose(M @ xi, num, atol=1e-7)


def test_exact_flow_field_gives_the_twist():
    rng = np.random.default_rng(2)
    for _ in range(20):
        T_wc, xi = scene(rng)
        Pw = ground_points(T_wc, 60, rng)
        xy, Pc = observe(T_wc, Pw)
        Pd = -xi[3:] - np.cross(xi[:3], Pc)            # static point seen from the moving camera
        flow = (Pd[:, :2] * Pc[:, 2:] - Pc[:, :2] * Pd[:, 2:]) / Pc[:, 2:] ** 2
        est, M, res = lstsq_twist(xy, flow, 1 / Pc[:, 2])
        assert np.abs(est - xi).max() < 1e-6
        assert np.abs(res).max() < 1e-6
    assert np.linalg.matrix_rank(motion_field_matrix(xy[:2], 1 / Pc[:2, 2]).reshape(-1, 6)) == 4  # two points: rank 4


def test_adjoint_agrees_with_finite_differences_of_a_known_motion():
    """Body truth from the trajectory; camera twist from a central difference of
    T_world_cam(t) = T_world_body(t) T_body_cam; the adjoint must map one onto the other."""
    from frontends.sim import trajectory
    tr = trajectory.figure_eight()
    T_bc = CALIB.T_body_cam
    h = 1e-5
    for t in (3.0, 7.3, 11.1):
        s = tr.sample(np.array([t - h, t, t + h]))
        T_wc = make_T(s.R_world_body, s.p_world_body) @ T_bc
        omega_cam = so3_log(T_wc[0, :3, :3].T @ T_wc[2, :3, :3]) / (2 * h)
        v_cam = T_wc[1, :3, :3].T @ (T_wc[2, :3, 3] - T_wc[0, :3, 3]) / (2 * h)
        w_b = T_bc[:3, :3] @ omega_cam                          # the rigid-body relation, written out
        v_b = T_bc[:3, :3] @ v_cam + np.cross(T_bc[:3, 3], w_b)
        v_body_true = s.R_world_body[1].T @ s.v_world[1]
        np.testing.assert_allclose(w_b, s.omega_body[1], atol=1e-6)
        np.testing.assert_allclose(v_b, v_body_true, atol=1e-6)
        # the lever arm matters here: without it the error is |omega x p_bc| ~ cm/s
        assert np.linalg.norm(T_bc[:3, :3] @ v_cam - v_body_true) > 10 * np.linalg.norm(v_b - v_body_true)
        np.testing.assert_allclose(adjoint(T_bc) @ np.r_[omega_cam, v_cam], np.r_[w_b, v_b], atol=1e-12)


def test_finite_tracks_give_the_twist_to_second_order():
    """Tracks over one 20 ms frame of a fast constant-twist motion: the midpoint evaluation makes
    the finite difference second order (error ~1e-4 here, ~1e-2 when evaluated at t0)."""
    rng = np.random.default_rng(5)
    cfg = FlowConfig()
    for _ in range(10):
        T_wc, xi = scene(rng)
        x0, x1, T1 = tracks(T_wc, xi, ground_points(T_wc, 80, rng), 0.02)
        for T_now in (None, T1):
            est, cov, inl, info = twist_from_tracks(x0, x1, 0.02, T_wc, F, cfg, T_world_cam1=T_now)
            assert info["reason"] == "ok" and inl.all()
            assert np.abs(est - xi).max() < 1e-3, (est - xi)
        # first-order alternative for comparison: flow evaluated at the start of the tracks
        naive, _, _ = lstsq_twist(x0, (x1 - x0) / 0.02, inverse_depth(x0, T_wc))
        assert np.abs(naive - xi).max() > np.abs(est - xi).max()


def test_ransac_iterations_formula():
    assert ransac_iterations(0.99, 0.7, 3) == 11        # log(0.01) / log(1 - 0.343) = 10.6
    assert ransac_iterations(0.925, 0.7, 3) == 7         # the course report's p = 0.925
    assert ransac_iterations(0.99, 1.0, 3) == 1
    assert ransac_iterations(0.99, 0.1, 3, max_iters=300) == 300


def test_ransac_keeps_the_right_twist_with_30_percent_outliers():
    rng = np.random.default_rng(6)
    cfg = FlowConfig()
    for trial in range(20):
        T_wc, xi = scene(rng)
        x0, x1, T1 = tracks(T_wc, xi, ground_points(T_wc, 100, rng), 0.02)
        x0 = x0 + rng.normal(0, 0.1 / F, x0.shape)
        x1 = x1 + rng.normal(0, 0.1 / F, x1.shape)
        bad = rng.permutation(100) < 30
        x1[bad] += rng.normal(0, 8.0, (30, 2)) / F      # wrong tracks: several pixels off
        est, cov, inl, info = twist_from_tracks(x0, x1, 0.02, T_wc, F, cfg, np.random.default_rng(trial))
        assert est is not None, info
        # no outlier survives, nearly all good tracks are kept
        assert np.count_nonzero(inl & bad) <= 1
        assert np.count_nonzero(inl & ~bad) >= 65
        d = est - xi
        assert d @ np.linalg.solve(cov, d) < chi2.ppf(0.999, 6), d


def test_ransac_stage_alone():
    """The hypothesis stage on an exact motion field with a third of the tracks off: its best
    3-track hypothesis is the twist itself, and exactly the good tracks are within the radius."""
    rng = np.random.default_rng(7)
    T_wc, xi = scene(rng)
    Pw = ground_points(T_wc, 60, rng)
    xy, Pc = observe(T_wc, Pw)
    A = motion_field_matrix(xy, 1 / Pc[:, 2]).reshape(-1, 6)
    flow = (A @ xi).reshape(-1, 2)
    flow[:20] += rng.normal(0, 0.5, (20, 2))
    est, e2, n_hyp = ransac(A, flow.reshape(-1), 0.01**2, rng, 0.99, 0.7, 300)
    assert np.abs(est - xi).max() < 1e-9
    assert not (e2[:20] < 1e-4).any() and (e2[20:] < 1e-4).all() and n_hyp >= 11


@pytest.mark.slow
def test_nees_of_the_twist_with_pixel_noise_on_the_tracks():
    """Exact tracks + 0.3 px white noise on both ends (KLT would add its own errors): the mean
    NEES over 400 frames inside the 95 % interval, for the [omega, v] body twist."""
    rng = np.random.default_rng(8)
    cfg = FlowConfig()
    Ad = adjoint(CALIB.T_body_cam)
    nees = []
    for _ in range(400):
        T_wc, xi = scene(rng)
        x0, x1, T1 = tracks(T_wc, xi, ground_points(T_wc, 100, rng), 0.02)
        s = 0.3 / F
        est, cov, inl, info = twist_from_tracks(x0 + rng.normal(0, s, x0.shape), x1 + rng.normal(0, s, x1.shape),
                                                0.02, T_wc, F, cfg, rng)
        assert est is not None, info
        d = Ad @ (est - xi)
        nees.append(d @ np.linalg.solve(Ad @ cov @ Ad.T, d))
    lo, hi = chi2.ppf([0.025, 0.975], 6 * len(nees)) / len(nees)
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


def test_detect_corners_are_spread_over_the_grid():
    from frontends.sim.render import render_image
    T_wc = make_T(euler_to_R([0.05, -0.03, 0.4]), [1.7, 1.3, 1.0]) @ CALIB.T_body_cam
    img = render_image(CALIB, T_wc, seed=1)
    for det in ("fast", "shi-tomasi"):
        cfg = FlowConfig(detector=det, max_corners=96, grid=(4, 6))
        pts = detect_corners(img, cfg)
        assert 40 <= len(pts) <= 96 and pts.dtype == np.float32
        assert pts[:, 0].min() >= cfg.border_px and pts[:, 0].max() <= CAM.width_px - 1 - cfg.border_px
        cell = (pts[:, 1] * 4 // CAM.height_px).astype(int) * 6 + (pts[:, 0] * 6 // CAM.width_px).astype(int)
        counts = np.bincount(cell, minlength=24)
        assert counts.max() <= 4                       # ceil(96 / 24)
        assert np.count_nonzero(counts) >= 12          # spread, not piled into a few cells


# ----------------------------------------------------------------------------------------------
# The tracker on rendered images
