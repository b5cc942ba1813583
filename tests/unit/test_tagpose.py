"""Tag pose from homography (frontends.tags.pose) and AprilTag detection (frontends.tags.detect).

What must hold: exact corners give the true pose (1e-6 m, 1e-6 rad); the reprojection Jacobian
matches a central difference on the manifold; with pixel noise the covariance is honest (mean
NEES inside its 95 % chi-square interval); wrong ids are caught; degenerate input gives None and
a reason; the detector finds the tags of rendered images with corners within 1 px.
"""
import numpy as np
import pytest
from scipy.stats import chi2

from frontends.config import TagPoseConfig
from frontends.core.calib import Calibration, Camera
from frontends.core.geometry import euler_to_R, inv_T, make_T, pose_error, so3_exp
from frontends.tags.detect import detect_tags, diagonal_centre
from frontends.tags.pose import (
    estimate_tag_pose,
    homography_dlt,
    pose_from_homography,
    refine_pose,
    reprojection,
)

CALIB = Calibration()


def random_pose(rng, tilt=0.15):
    """A body pose over the mat: 0.6-2 m up, roll/pitch ~ tilt, any yaw."""
    p = np.array([rng.uniform(0.5, 3.0), rng.uniform(0.4, 2.2), rng.uniform(0.6, 2.0)])
    R = euler_to_R([rng.normal(0, tilt), rng.normal(0, tilt), rng.uniform(-np.pi, np.pi)])
    return make_T(R, p)


def project_tags(T_world_body, calib=CALIB, margin=2.0):
    """ids and exact pixels (n, 5, 2) of the tags fully in view."""
    T_cam_world = inv_T(T_world_body @ calib.T_body_cam)
    ids = np.arange(calib.tagmap.n_tags)
    Xw = calib.tagmap.corners_world(ids).reshape(-1, 3)
    pc = Xw @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    front = (pc[:, 2] > 0.05).reshape(-1, 5).all(axis=1)
    px = np.full((len(pc), 2), np.nan)
    ok = pc[:, 2] > 0.05
    px[ok] = calib.camera.project(pc[ok])
    px = px.reshape(-1, 5, 2)
    inside = front & calib.camera.in_image(np.nan_to_num(px.reshape(-1, 2), nan=-1e9), margin).reshape(-1, 5).all(axis=1)
    if calib.camera.has_distortion:
        # strong distortion folds: points far outside the view can land inside the image; keep
        # the tags whose pixels undistort back to their own rays
        xy = np.where(ok[:, None], pc[:, :2] / np.where(ok, pc[:, 2], 1.0)[:, None], np.nan)
        back = calib.camera.normalize(np.nan_to_num(px.reshape(-1, 2)))
        inside &= (np.linalg.norm(back - xy, axis=1) < 1e-9).reshape(-1, 5).all(axis=1)
    return ids[inside], px[inside]


def frames_with_tags(rng, n, min_tags=1, **kw):
    out = []
    while len(out) < n:
        T = random_pose(rng, **kw)
        ids, px = project_tags(T)
        if len(ids) >= min_tags:
            out.append((T, ids, px))
    return out


def test_noiseless_corners_give_the_true_pose():
    rng = np.random.default_rng(0)
    for refine in (True, False):
        for use_centre in (True, False):
            cfg = TagPoseConfig(refine=refine, use_centre=use_centre)
            for T, ids, px in frames_with_tags(rng, 30):
                tp, why = estimate_tag_pose(1.0, ids, px, CALIB, cfg)
                assert tp is not None, why
                e = pose_error(tp.T_world_body, T)
                assert np.abs(e[:3]).max() < 1e-6 and np.abs(e[3:]).max() < 1e-6, (e, refine, use_centre)
                assert tp.n_rejected == 0 and tp.tag_ids == tuple(ids) and tp.reproj_rmse_px < 1e-5
                assert tp.t == 1.0


def test_noiseless_with_distortion_and_a_single_tag():
    """Corners of a distorted camera (the second course calibration) and frames of one tag."""
    cam = Camera(K=np.array([[314.18, 0, 199.0], [0, 314.5, 113.0], [0, 0, 1.0]]),
                 dist=np.array([-0.4386, 0.2486, 0.00072, -0.00048, -0.0911]))
    calib = Calibration(camera=cam)
    rng = np.random.default_rng(1)
    n = 0
    while n < 15:
        T = random_pose(rng)
        ids, px = project_tags(T, calib, margin=5)
        if len(ids) == 0:
            continue
        for sel in (slice(None), slice(0, 1)):
            tp, why = estimate_tag_pose(0.0, ids[sel], px[sel], calib)
            assert tp is not None, why
            e = pose_error(tp.T_world_body, T)
            assert np.abs(e).max() < 1e-6, e
        n += 1


def test_reprojection_jacobian_matches_central_difference():
    rng = np.random.default_rng(2)
    T, ids, px = frames_with_tags(rng, 1, min_tags=3)[0]
    Xw = CALIB.tagmap.corners_world(ids).reshape(-1, 3)
    xy = CALIB.camera.normalize(px.reshape(-1, 2)) + rng.normal(0, 1e-3, (len(Xw), 2))
    f = np.array([CALIB.camera.K[0, 0], CALIB.camera.K[1, 1]])
    _, J, _ = reprojection(T, Xw, xy, CALIB.T_body_cam, f)

    def retract(d):  # the right perturbation the Jacobian is defined for
        Tn = T.copy()
        Tn[:3, :3] = T[:3, :3] @ so3_exp(d[:3])
        Tn[:3, 3] = T[:3, 3] + T[:3, :3] @ d[3:]
        return Tn

    h = 1e-6
    Jn = np.stack([(reprojection(retract(h * e), Xw, xy, CALIB.T_body_cam, f)[0]
                    - reprojection(retract(-h * e), Xw, xy, CALIB.T_body_cam, f)[0]) / (2 * h)
                   for e in np.eye(6)], axis=-1)
    assert np.abs(J - Jn).max() < 1e-5 * np.abs(J).max()


def test_homography_dlt_batched_and_exact():
    rng = np.random.default_rng(3)
    H_true = np.array([[1.1, 0.2, 0.3], [-0.1, 0.9, -0.2], [0.05, -0.02, 1.0]])
    src = rng.uniform(-1, 3, (4, 12, 2))
    d = np.concatenate([src, np.ones((4, 12, 1))], axis=-1) @ H_true.T
    dst = d[..., :2] / d[..., 2:]
    H, quality = homography_dlt(src, dst)
    assert H.shape == (4, 3, 3) and np.all(quality > 1e-6)
    for k in range(4):
        Hk, _ = homography_dlt(src[k], dst[k])
        np.testing.assert_allclose(Hk / Hk[2, 2], H_true, atol=1e-9)
        np.testing.assert_allclose(H[k] / H[k, 2, 2], H_true, atol=1e-9)
    # collinear points: quality collapses
    line = np.column_stack([np.linspace(0, 1, 8), 2 * np.linspace(0, 1, 8)])
    _, q = homography_dlt(line, line + 0.1)
    assert q < 1e-9


def test_pose_from_homography_sign_and_rotation():
    """The sign of H is fixed by the points in front, whatever sign the SVD returned."""
    rng = np.random.default_rng(4)
    T, ids, px = frames_with_tags(rng, 1, min_tags=2)[0]
    src = CALIB.tagmap.corners_world(ids)[..., :2].reshape(-1, 2)
    H, _ = homography_dlt(src, CALIB.camera.normalize(px.reshape(-1, 2)))
    T_cw = inv_T(T @ CALIB.T_body_cam)
    for s in (1.0, -3.0):
        R, p, ok = pose_from_homography(s * H, src)
        assert ok
        np.testing.assert_allclose(R, T_cw[:3, :3], atol=1e-9)
        np.testing.assert_allclose(p, T_cw[:3, 3], atol=1e-9)
        assert abs(np.linalg.det(R) - 1) < 1e-12


def _mean_nees_interval(n, dof=6, p=0.95):
    lo, hi = chi2.ppf([(1 - p) / 2, (1 + p) / 2], dof * n) / n
    return lo, hi


@pytest.mark.slow
def test_nees_with_pixel_noise_is_inside_chi2_bounds():
    """0.5 px white noise on every corner (the configured pixel_sigma_px): the covariance must
    describe the error, frame by frame: mean NEES over 400 frames inside the 95 % interval."""
    rng = np.random.default_rng(5)
    nees = []
    for T, ids, px in frames_with_tags(rng, 400):
        tp, why = estimate_tag_pose(0.0, ids, px + rng.normal(0, 0.5, px.shape), CALIB)
        assert tp is not None, why
        e = pose_error(tp.T_world_body, T)
        nees.append(e @ np.linalg.solve(tp.cov, e))
    lo, hi = _mean_nees_interval(len(nees))
    assert lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


def test_covariance_follows_a_larger_noise_when_the_residual_shows_it():
    """With 1.5 px noise (3x the assumed sigma) and many tags, the residual dominates the pooled
    sigma: the NEES stays near its dof instead of the ~9x a fixed 0.5 px would give."""
    rng = np.random.default_rng(6)
    nees = []
    for T, ids, px in frames_with_tags(rng, 200, min_tags=8):
        tp, _ = estimate_tag_pose(0.0, ids, px + rng.normal(0, 1.5, px.shape), CALIB)
        e = pose_error(tp.T_world_body, T)
        nees.append(e @ np.linalg.solve(tp.cov, e))
    assert 4.0 < np.mean(nees) < 9.0, np.mean(nees)


def test_refinement_lowers_the_reprojection_error():
    rng = np.random.default_rng(7)
    for T, ids, px in frames_with_tags(rng, 20, min_tags=2):
        noisy = px + rng.normal(0, 0.5, px.shape)
        a, _ = estimate_tag_pose(0.0, ids, noisy, CALIB, TagPoseConfig(refine=False))
        b, _ = estimate_tag_pose(0.0, ids, noisy, CALIB, TagPoseConfig(refine=True))
        assert b.reproj_rmse_px <= a.reproj_rmse_px + 1e-12


@pytest.mark.slow
def test_wrong_id_is_caught_and_removed():
    rng = np.random.default_rng(8)
    caught = 0
    frames = frames_with_tags(rng, 60, min_tags=3)
    for T, ids, px in frames:
        noisy = px + rng.normal(0, 0.5, px.shape)
        bad = ids.copy()
        j = rng.integers(len(ids))
        bad[j] = rng.choice(np.setdiff1d(np.arange(108), ids))
        tp, why = estimate_tag_pose(0.0, bad, noisy, CALIB)
        assert tp is not None, why
        assert bad[j] not in tp.tag_ids and tp.n_rejected == 1, why
        assert [w.reason for w in why] == ["wrong ids rejected"] and str(bad[j]) in why[0].detail
        e = pose_error(tp.T_world_body, T)
        assert e @ np.linalg.solve(tp.cov, e) < chi2.ppf(0.9999, 6)
        caught += 1
    assert caught == len(frames)


def test_neighbour_id_swap_is_caught():
    """The hardest wrong id: the neighbouring tag's id (one tag pitch off)."""
    rng = np.random.default_rng(9)
    for T, ids, px in frames_with_tags(rng, 30, min_tags=4):
        bad = ids.copy()
        j = int(rng.integers(len(ids)))
        bad[j] = ids[j] + 1 if (ids[j] + 1) % 12 and ids[j] + 1 not in ids else ids[j] - 1
        if bad[j] in ids or bad[j] < 0:
            continue
        tp, why = estimate_tag_pose(0.0, bad, px + rng.normal(0, 0.5, px.shape), CALIB)
        assert tp is not None and tp.n_rejected == 1 and bad[j] not in tp.tag_ids, why


def test_two_tags_that_disagree_give_no_pose_but_one_tag_works():
    rng = np.random.default_rng(10)
    T, ids, px = frames_with_tags(rng, 1, min_tags=2)[0]
    ids2, px2 = ids[:2].copy(), px[:2]
    tp, why = estimate_tag_pose(0.0, ids2[:1], px2[:1], CALIB)
    assert tp is not None and np.abs(pose_error(tp.T_world_body, T)).max() < 1e-6
    ids2[1] = np.setdiff1d(np.arange(108), ids)[0]
    tp, why = estimate_tag_pose(0.0, ids2, px2, CALIB)
    assert tp is None and "disagree" in why.reason


@pytest.mark.parametrize("case", ["empty", "nan", "collinear", "three_points", "off_mat_only",
                                  "shape", "non_integer", "min_tags"])
def test_degenerate_input_gives_none_and_a_reason(case):
    rng = np.random.default_rng(11)
    T, ids, px = frames_with_tags(rng, 1, min_tags=2)[0]
    cfg = TagPoseConfig()
    if case == "empty":
        ids, px = np.zeros(0, int), np.zeros((0, 5, 2))
    elif case == "nan":
        px = np.full_like(px, np.nan)
    elif case == "collinear":
        ids, px = ids[:1], px[:1].copy()
        px[0, :, 0] = np.linspace(50, 150, 5)
        px[0, :, 1] = 100.0
    elif case == "three_points":
        ids, px = ids[:1], px[:1].copy()
        px[0, :2] = np.nan
        cfg = TagPoseConfig(use_centre=False)
    elif case == "off_mat_only":
        ids = ids + 1000
    elif case == "shape":
        px = px[:, :3]
    elif case == "non_integer":
        ids = ids + 0.5
    elif case == "min_tags":
        cfg = TagPoseConfig(min_tags=len(ids) + 1)
    tp, why = estimate_tag_pose(0.0, ids, px, CALIB, cfg)
    assert tp is None
    assert tp is None and why.stage == "tagpose" and why.reason


def test_off_mat_ids_and_missing_points_are_dropped_not_fatal():
    rng = np.random.default_rng(12)
    T, ids, px = frames_with_tags(rng, 1, min_tags=3)[0]
    ids2 = np.append(ids, 5000)
    px2 = np.concatenate([px, px[:1]], axis=0).copy()
    px2[0, 2] = np.nan                     # one corner of the first tag lost
    tp, why = estimate_tag_pose(0.0, ids2, px2, CALIB)
    assert tp is not None, why
    assert tp.n_rejected == 1 and 5000 not in tp.tag_ids and why[0].reason == "ids not on the mat dropped"
    assert np.abs(pose_error(tp.T_world_body, T)).max() < 1e-6


def test_refine_pose_converges_from_a_perturbed_start():
    rng = np.random.default_rng(13)
    T, ids, px = frames_with_tags(rng, 1, min_tags=3)[0]
    Xw = CALIB.tagmap.corners_world(ids).reshape(-1, 3)
    xy = CALIB.camera.normalize(px.reshape(-1, 2))
    f = np.array([CALIB.camera.K[0, 0], CALIB.camera.K[1, 1]])
    T0 = T.copy()
    T0[:3, :3] = T[:3, :3] @ so3_exp([0.03, -0.02, 0.05])
    T0[:3, 3] += [0.05, -0.03, 0.04]
    Tr, r, J = refine_pose(T0, Xw, xy, CALIB.T_body_cam, f)
    assert np.abs(pose_error(Tr, T)).max() < 1e-7 and np.abs(r).max() < 1e-4


def test_one_frame_and_batched_paths_agree():
    """homography_dlt and pose_from_homography take a leaner path for one point set; it must
    give what the batched path gives (H up to scale and sign, quality, pose, ok)."""
    rng = np.random.default_rng(16)
    frames = frames_with_tags(rng, 6, min_tags=2)
    for T, ids, px in frames:
        src = CALIB.tagmap.corners_world(ids)[..., :2].reshape(-1, 2)
        dst = CALIB.camera.normalize(px.reshape(-1, 2)) + rng.normal(0, 1e-3, (len(src), 2))
        H1, q1 = homography_dlt(src, dst)
        Hb, qb = homography_dlt(src[None], dst[None])
        H1n, Hbn = H1 / np.linalg.norm(H1), Hb[0] / np.linalg.norm(Hb[0])
        np.testing.assert_allclose(H1n * np.sign(H1n[2, 2]), Hbn * np.sign(Hbn[2, 2]), atol=1e-12)
        assert abs(q1 - qb[0]) <= 1e-9 * qb[0]
        for s in (1.0, -2.0):                      # either sign of H
            R1, p1, ok1 = pose_from_homography(s * H1, src)
            Rb, pb, okb = pose_from_homography(s * H1[None], src[None])
            assert ok1 and okb[0]
            np.testing.assert_allclose(R1, Rb[0], atol=1e-12)
            np.testing.assert_allclose(p1, pb[0], atol=1e-12)
    # a point set behind the camera for either sign: not ok on both paths
    src = CALIB.tagmap.corners_world(frames[0][1])[..., :2].reshape(-1, 2)
    H = np.array([[1.0, 0, 0], [0, 1, 0], [1.0, 0, -float(np.median(src[:, 0]))]])
    assert not pose_from_homography(H, src)[2] and not pose_from_homography(H[None], src[None])[2][0]


def test_pixel_path_and_normalize_path_agree():
    """Without distortion, pixels go straight into the fit (K^-1 folded into the DLT and the
    Jacobian map); with distortion, through Camera.normalize. A camera with a negligible
    distortion takes the second path: both must give the same pose and covariance."""
    cam = CALIB.camera
    almost = Calibration(camera=Camera(K=cam.K, dist=np.array([1e-14, 0, 0, 0, 0])))
    assert almost.camera.has_distortion and not cam.has_distortion
    rng = np.random.default_rng(17)
    for T, ids, px in frames_with_tags(rng, 20):
        noisy = px + rng.normal(0, 0.5, px.shape)
        a, why_a = estimate_tag_pose(0.0, ids, noisy, CALIB)
        b, why_b = estimate_tag_pose(0.0, ids, noisy, almost)
        assert why_a == why_b and (a is None) == (b is None)
        if a is None:
            continue
        assert np.abs(pose_error(a.T_world_body, b.T_world_body)).max() < 1e-9
        assert np.abs(a.cov - b.cov).max() < 1e-6 * np.abs(a.cov).max()


def test_ids_of_any_integer_type_negative_ids_and_a_mat_not_starting_at_zero():
    from frontends.core.calib import TagMap
    rng = np.random.default_rng(18)
    T, ids, px = frames_with_tags(rng, 1, min_tags=3)[0]
    noisy = px + rng.normal(0, 0.5, px.shape)
    ref, _ = estimate_tag_pose(0.0, ids, noisy, CALIB)
    for dtype in (np.int32, np.uint16, np.int64, float):
        tp, why = estimate_tag_pose(0.0, ids.astype(dtype), noisy, CALIB)
        assert why == () and np.array_equal(tp.T_world_body, ref.T_world_body), dtype
    tp, why = estimate_tag_pose(0.0, np.append(ids, -3), np.concatenate([noisy, noisy[:1]]), CALIB)
    assert tp.n_rejected == 1 and why[0].detail == "[-3]" and np.array_equal(tp.T_world_body, ref.T_world_body)
    shifted = Calibration(tagmap=TagMap(first_id=100))
    tp, why = estimate_tag_pose(0.0, ids + 100, noisy, shifted)
    assert why == () and tp.tag_ids == tuple(ids + 100)
    assert np.abs(pose_error(tp.T_world_body, ref.T_world_body)).max() < 1e-12
    tp, why = estimate_tag_pose(0.0, ids, noisy, shifted)     # ids below the first: off the mat
    assert tp is None or tp.n_rejected > 0


def test_alternating_calibrations_use_their_own_constants():
    """Per-calibration constants are cached by object: alternating two calibrations must give
    each its own (exact) pose."""
    from frontends.core.calib import course_T_body_cam
    other = Calibration(T_body_cam=course_T_body_cam((0.02, 0.01, -0.05), yaw=-np.pi / 3))
    rng = np.random.default_rng(19)
    for T, _, _ in frames_with_tags(rng, 6, min_tags=2):
        for calib in (CALIB, other, CALIB):
            ids, px = project_tags(T, calib)
            if len(ids) == 0:
                continue
            tp, why = estimate_tag_pose(0.0, ids, px, calib)
            assert tp is not None, why
            assert np.abs(pose_error(tp.T_world_body, T)).max() < 1e-6


def test_gauss_newton_step_is_the_right_perturbation_of_the_jacobian():
    """The Gauss-Newton steps (both kernel implementations) by R' = R Exp(dtheta), p' = p + R
    drho (kernels.so3_exp), the retraction the reprojection Jacobian is defined for
    (geometry.so3_exp); a step that is below tol is applied without a new evaluation, its
    residual moved by J delta."""
    from frontends.core.backend import numba_available
    from frontends.tags import kernels
    impls = [kernels]
    if numba_available():
        from frontends.tags import kernels_numba
        impls.append(kernels_numba)
    rng = np.random.default_rng(20)
    for d in (rng.normal(0, 0.3, 3), rng.normal(0, 1e-9, 3), np.r_[0, 0, 1e-20], np.zeros(3)):
        for k in impls:
            np.testing.assert_allclose(k.so3_exp(*d), so3_exp(d), atol=1e-15)
    # one GN call from the exact pose with a 1 px bias: the single step is tiny, so it is the last
    T, ids, px = frames_with_tags(rng, 1, min_tags=3)[0]
    X = CALIB.tagmap.corners_world(ids).reshape(-1, 3)
    xy = CALIB.camera.normalize(px.reshape(-1, 2) + 1e-7)
    focal = np.array([CALIB.camera.K[0, 0], CALIB.camera.K[1, 1]])
    r0, J0, _ = reprojection(T, X, xy, CALIB.T_body_cam, focal)
    Tn, r, _ = refine_pose(T, X, xy, CALIB.T_body_cam, focal)
    delta = np.linalg.lstsq(J0.reshape(-1, 6), -r0.ravel(), rcond=None)[0]
    np.testing.assert_allclose(Tn[:3, :3], T[:3, :3] @ so3_exp(delta[:3]), atol=1e-12)
    np.testing.assert_allclose(Tn[:3, 3], T[:3, 3] + T[:3, :3] @ delta[3:], atol=1e-12)
    np.testing.assert_allclose(r, (r0.ravel() + J0.reshape(-1, 6) @ delta).reshape(-1, 2), atol=1e-9)


def test_tag_poses_fitted_in_threads_at_once_equal_the_sequential_ones():
    """The numpy kernels keep their buffers per point count and thread: frames of the same tag
    count fitted by four threads at once (the interpreter switches threads inside a fit) give
    the very poses and covariances of one thread alone."""
    import sys
    import threading
    rng = np.random.default_rng(22)
    frames = [(ids, px + rng.normal(0, 0.5, px.shape)) for _, ids, px in frames_with_tags(rng, 40, min_tags=3)]
    alone = [estimate_tag_pose(1.0, ids, px, CALIB)[0] for ids, px in frames]
    got, interval = {}, sys.getswitchinterval()

    def work(j):
        got[j] = [[estimate_tag_pose(1.0, ids, px, CALIB)[0] for ids, px in frames] for _ in range(5)]

    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=work, args=(j,)) for j in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    for runs in got.values():
        for poses in runs:
            for a, b in zip(alone, poses):
                assert (a is None) == (b is None)
                if a is not None:
                    assert np.array_equal(a.T_world_body, b.T_world_body) and np.array_equal(a.cov, b.cov)


def test_tag_pose_rejects_a_covariance_that_is_not_symmetric_positive_definite():
    from frontends.core.measurements import TagPose
    T = np.eye(4)
    M = np.random.default_rng(21).normal(size=(6, 6))
    C = M @ M.T + np.eye(6)
    C[0, 1] *= 1 + 1e-8                                     # asymmetric within the tolerance
    TagPose(0.0, T, C.copy())
    C[0, 1] *= 1 + 1e-3
    with pytest.raises(ValueError, match="not symmetric"):
        TagPose(0.0, T, C)
    for bad in (np.diag([1, 1, 1, 1, 1, -1.0]), np.diag([1, 1, 1, 1, 1, 0.0]), np.ones((6, 6))):
        with pytest.raises(ValueError, match="positive definite"):
            TagPose(0.0, T, bad)


# ----------------------------------------------------------------------------------------------
# AprilTag detection on rendered images

def test_diagonal_centre_is_the_projective_centre():
    quad = np.array([[[0, 10], [10, 10], [8, 0], [1, 0]]], float)  # a trapezoid
    c = diagonal_centre(quad)[0]
    # on both diagonals
    for a, b in ((quad[0, 0], quad[0, 2]), (quad[0, 1], quad[0, 3])):
        d = b - a
        assert abs(d[0] * (c[1] - a[1]) - d[1] * (c[0] - a[0])) < 1e-9


def _truth_px(T_world_body, ids):
    T_cw = inv_T(T_world_body @ CALIB.T_body_cam)
    Xw = CALIB.tagmap.corners_world(ids).reshape(-1, 3)
    return CALIB.camera.project(Xw @ T_cw[:3, :3].T + T_cw[:3, 3]).reshape(-1, 5, 2)


def test_detector_finds_the_tags_with_corners_within_one_pixel():
    from frontends.sim.render import render_image
    rng = np.random.default_rng(14)
    errs, found, expected = [], 0, 0
    for i, (T, ids, _) in enumerate(frames_with_tags(rng, 12, min_tags=2, tilt=0.1)):
        img = render_image(CALIB, T @ CALIB.T_body_cam, seed=i)
        tags = detect_tags(img, CALIB)
        assert set(tags.ids.tolist()) <= set(ids.tolist())     # no id that is not in view
        found += len(tags)
        expected += len(project_tags(T, margin=8)[0])
        if len(tags):
            errs.append(np.linalg.norm(tags.corners_px - _truth_px(T, tags.ids), axis=-1).ravel())
    e = np.concatenate(errs)
    assert found >= 0.9 * expected, (found, expected)
    assert e.max() < 1.0 and np.median(e) < 0.3, (np.median(e), e.max())


def test_detector_output_matches_given_corners_order_and_rejects_off_mat():
    """RGB input, p0..p4 order (a pose from detected corners agrees with the truth)."""
    from frontends.core.calib import TagMap
    from frontends.sim.render import render_image
    rng = np.random.default_rng(15)
    T, ids, _ = frames_with_tags(rng, 1, min_tags=4, tilt=0.05)[0]
    img = render_image(CALIB, T @ CALIB.T_body_cam, seed=3)
    tags = detect_tags(np.dstack([img] * 3), CALIB)
    assert len(tags) >= 3
    tp, why = estimate_tag_pose(0.0, tags.ids, tags.corners_px, CALIB)
    assert tp is not None and tp.n_rejected == 0, why
    e = pose_error(tp.T_world_body, T)
    assert np.linalg.norm(e[3:]) < 0.01 and np.linalg.norm(e[:3]) < 0.01
    # a smaller mat: ids beyond it are dropped
    small = Calibration(tagmap=TagMap(rows=12, cols=2))
    tags_small = detect_tags(img, small)
    assert np.all(tags_small.ids < 24)
    assert set(tags_small.ids.tolist()) == {i for i in tags.ids.tolist() if i < 24}
