"""Both implementations of the frontends' kernels (frontends/*/kernels.py: numpy, the default;
frontends/*/kernels_numba.py: compiled, the [fast] extra) against plain numpy/LAPACK references on
the same problems, and against each other (tests/flights/test_kernel_backends.py: whole flights)."""
import importlib

import numpy as np
import pytest

from frontends.core.backend import numba_available
from frontends.flow.twist import motion_field_matrix

IMPLS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not numba_available(), reason="numba not installed"))]


def _kernels(pkg, impl):
    return importlib.import_module(f"frontends.{pkg}.kernels" + ("_numba" if impl == "numba" else ""))


@pytest.fixture(params=IMPLS)
def K(request):
    """The flow kernels of one implementation."""
    return _kernels("flow", request.param)


@pytest.fixture(params=IMPLS)
def core_kernels(request):
    return _kernels("core", request.param)


def _system(rng, n=60, outliers=0.2, noise=1e-3):
    xy = rng.uniform(-0.6, 0.6, (n, 2))
    rho = rng.uniform(0.5, 2.0, n)
    xi = rng.normal(0, 0.5, 6)
    A = motion_field_matrix(xy, rho).reshape(-1, 6)
    b = A @ xi + rng.normal(0, noise, 2 * n)
    bad = rng.random(n) < outliers
    b.reshape(n, 2)[bad] += rng.normal(0, 0.3, (int(bad.sum()), 2))
    return A, b, xi, ~bad


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_lu_solve6_matches_numpy_and_flags_singular():
    K = _kernels("flow", "numba")
    rng = np.random.default_rng(0)
    for _ in range(50):
        H = rng.normal(size=(6, 6))
        g = rng.normal(size=6)
        x = np.empty(6)
        det = K._lu_solve6(H.copy(), g.copy(), x)
        assert det == pytest.approx(abs(np.linalg.det(H)), rel=1e-9)
        np.testing.assert_allclose(x, np.linalg.solve(H, g), rtol=1e-8, atol=1e-10)
    assert K._lu_solve6(H.copy(), g.copy(), x) > 1e-3    # a regular one is not flagged
    H[5] = H[0] + H[1]                                    # rank 5: |det| at rounding level
    assert K._lu_solve6(H.copy(), g.copy(), x) <= K.DET_MIN


def test_lstsq_masked_matches_numpy_and_detects_rank_deficiency(K):
    rng = np.random.default_rng(1)
    A, b, _, _ = _system(rng)
    mask = rng.random(len(A) // 2) < 0.5
    x = np.empty(6)
    assert K.lstsq_masked(A, b, mask, x)
    rows = np.repeat(mask, 2)
    np.testing.assert_allclose(x, np.linalg.lstsq(A[rows], b[rows], rcond=None)[0], rtol=1e-9, atol=1e-12)
    # two tracks (4 equations) cannot fix 6 unknowns
    two = np.zeros(len(mask), bool)
    two[:2] = True
    assert not K.lstsq_masked(A, b, two, x)


def test_ransac_batch_keeps_the_first_best_msac_hypothesis(K):
    rng = np.random.default_rng(2)
    A, b, _, _ = _system(rng)
    n = len(A) // 2
    idx = rng.integers(0, n, size=(40, 3))
    idx[3] = [5, 5, 7]                                  # repeated track: skipped
    th2 = 0.01 ** 2
    best_x = np.empty(6)
    cost, improved, solved = K.ransac_batch(A, b, idx, th2, np.inf, best_x)
    # numpy reference: every sample solved, MSAC cost, first minimum
    ref_cost, ref_x, ref_solved = np.inf, None, 0
    M = A.reshape(n, 2, 6)
    for s in idx:
        if len(set(s.tolist())) < 3:
            continue
        H = M[s].reshape(6, 6)
        if abs(np.linalg.det(H)) <= K.DET_MIN:
            continue
        ref_solved += 1
        x = np.linalg.solve(H, b.reshape(n, 2)[s].reshape(6))
        c = np.minimum(((A @ x - b).reshape(n, 2) ** 2).sum(1), th2).sum()
        if c < ref_cost:
            ref_cost, ref_x = c, x
    assert improved and solved == ref_solved
    assert cost == pytest.approx(ref_cost, rel=1e-9)
    np.testing.assert_allclose(best_x, ref_x, rtol=1e-8, atol=1e-12)
    # a batch that cannot beat the best so far leaves it alone
    kept = best_x.copy()
    cost2, improved2, _ = K.ransac_batch(A, b, idx[:10], th2, cost, best_x)
    assert not improved2 and cost2 == cost and (best_x == kept).all()
    # given an array, the winner's squared residuals fill it (and only on an improvement)
    e2 = np.full(n, -1.0)
    x3 = np.empty(6)
    cost3, _, _ = K.ransac_batch(A, b, idx, th2, np.inf, x3, e2)
    np.testing.assert_allclose(e2, ((A @ x3 - b).reshape(n, 2) ** 2).sum(1), rtol=1e-9, atol=1e-15)
    assert cost3 == pytest.approx(np.minimum(e2, th2).sum(), rel=1e-12)
    e2_kept = e2.copy()
    K.ransac_batch(A, b, idx[:10], th2, cost3, x3, e2)
    assert (e2 == e2_kept).all()


def test_refit_twist_matches_a_numpy_loop(K):
    rng = np.random.default_rng(3)
    A, b, xi_true, good = _system(rng, n=80, noise=2e-3)
    n = len(A) // 2
    chi2, s2_min = 13.815510557964274, 1e-8
    inl0 = good.copy()
    inl0[:5] = True                                    # start with a few outliers in
    inl = inl0.copy()
    status, x, s2, Ninv = K.refit_twist(A, b, inl, s2_min, chi2, 5)
    # numpy reference of the same loop
    ref = inl0.copy()
    n_w = ref.sum()
    for it in range(5):
        rows = np.repeat(ref, 2)
        xr = np.linalg.lstsq(A[rows], b[rows], rcond=None)[0]
        e2 = ((A @ xr - b).reshape(n, 2) ** 2).sum(1)
        s2r = max(e2[ref].sum() / max(2 * n_w - 8, 1), s2_min)
        new = e2 < chi2 * s2r
        if it == 4 or new.sum() < 3 or (new.sum() == n_w and (new == ref).all()):
            break
        ref, n_w = new, new.sum()
    assert status == 0
    assert (inl == ref).all()
    np.testing.assert_allclose(x, xr, rtol=1e-8, atol=1e-12)
    assert s2 == pytest.approx(s2r, rel=1e-9)
    rows = np.repeat(ref, 2)
    np.testing.assert_allclose(Ninv, np.linalg.inv(A[rows].T @ A[rows]), rtol=1e-7)
    assert (Ninv == Ninv.T).all()
    # the outliers put in at the start are gone, the twist is the true one to the noise
    assert not inl[:5][~good[:5]].any()
    assert np.abs(x - xi_true).max() < 0.05


def test_predict_pixels_matches_the_numpy_motion_field(K):
    from frontends.core.calib import Calibration
    from frontends.core.geometry import euler_to_R, make_T
    from frontends.flow.twist import inverse_depth
    rng = np.random.default_rng(4)
    cam = Calibration().camera
    p0 = rng.uniform([0, 0], [376, 240], (50, 2)).astype(np.float32)
    T_wc = make_T(euler_to_R([np.pi + 0.1, -0.05, 0.3]), [1.0, 1.2, 0.9])
    xi = rng.normal(0, 0.5, 6)
    pred = K.predict_pixels(p0, cam.K_inv, cam.K, T_wc, xi, 0.02, 0.02)
    xy0 = cam.normalize(p0.astype(float))
    rho = inverse_depth(xy0, T_wc)
    assert (rho > 0.02).all()                               # all on the mat ahead
    ref = cam.distort_normalized(xy0 + (motion_field_matrix(xy0, rho) @ xi) * 0.02)
    assert pred.dtype == np.float32
    np.testing.assert_allclose(pred, ref, atol=1e-3)
    # a point whose ray misses the mat moves with the rotation only; a non-finite one stays
    T_up = make_T(np.eye(3), [1.0, 1.2, 0.9])              # looking up: every ray misses
    rot_only = K.predict_pixels(p0[:3], cam.K_inv, cam.K, T_up, np.r_[xi[:3], 0, 0, 0], 0.02, 0.02)
    np.testing.assert_array_equal(K.predict_pixels(p0[:3], cam.K_inv, cam.K, T_up, xi, 0.02, 0.02), rot_only)
    bad = xi.copy()
    bad[0] = np.nan
    np.testing.assert_array_equal(K.predict_pixels(p0[:3], cam.K_inv, cam.K, T_wc, bad, 0.02, 0.02), p0[:3])


def test_klt_found_is_status_inside_and_the_median_of_their_errors(K):
    rng = np.random.default_rng(5)
    p1 = rng.uniform(-20, 400, (40, 2)).astype(np.float32)
    p1[3] = np.nan
    st = (rng.random(40) < 0.8).astype(np.uint8)
    err = rng.uniform(0, 10, 40).astype(np.float32)
    ok, med = K.klt_found(p1, st, err, 376, 240)
    ref = (st == 1) & (p1[:, 0] >= 0) & (p1[:, 0] <= 375) & (p1[:, 1] >= 0) & (p1[:, 1] <= 239)
    assert (ok == ref).all() and not ok[3]
    assert med == pytest.approx(float(np.median(err[ref])), rel=1e-6)
    ok, med = K.klt_found(p1, np.zeros(40, np.uint8), err, 376, 240)
    assert not ok.any() and med == np.inf


def test_covariance_status_agrees_with_numpy_and_lapack(core_kernels):
    from scipy.linalg.lapack import dpotrf
    rng = np.random.default_rng(6)
    for _ in range(200):
        M = rng.normal(size=(6, 6))
        C = M @ M.T * 10.0 ** rng.uniform(-8, 2)
        kind = rng.integers(0, 5)
        if kind == 1:
            C[2, 4] *= 1 + 1e-8                       # asymmetric within the tolerance
        elif kind == 2:
            C[2, 4] *= 1 + 1e-3                       # beyond it
        elif kind == 3:
            C -= (np.linalg.eigvalsh(C)[2] + 1e-9) * np.eye(6)   # indefinite
        elif kind == 4:
            C[rng.integers(6), rng.integers(6)] = rng.choice([np.nan, np.inf])
        finite = np.isfinite(C).all()
        sym = finite and not np.tril(np.abs(C - C.T) > 1e-12 + 1e-6 * np.abs(C.T), -1).any()
        pd = sym and dpotrf(C, lower=1)[1] == 0
        expect = 1 if not finite else 2 if not sym else 3 if not pd else 0
        assert core_kernels.covariance_status(C) == expect, (kind, C)
    assert core_kernels.covariance_status(np.diag([1.0, 1, 1, 1, 1, 0])) == 3
    assert core_kernels.all_finite(np.eye(4)[:3, 3]) and not core_kernels.all_finite(np.array([0.0, np.nan]))


# --- the tag pose's kernels: numpy's against the compiled ones, and both against the truth ------

def _tag_problem(rng, n_tags=4, noise_px=0.5):
    """World points of n_tags tags (corners and centres) seen from ~1 m, their normalised image
    points with noise, the true body pose, and the camera as tags.pose keeps it."""
    from frontends.core.calib import Calibration
    from frontends.core.geometry import euler_to_R, inv_T, make_T
    from frontends.tags.pose import _cam_body
    calib = Calibration()
    ids = rng.choice(np.arange(calib.tagmap.first_id, calib.tagmap.first_id + 30), n_tags, replace=False)
    X = calib.tagmap.corners_world(ids).reshape(-1, 3)
    c = X[:, :2].mean(axis=0)
    T_wc = make_T(euler_to_R([np.pi + rng.normal(0, 0.1), rng.normal(0, 0.1), rng.uniform(-3, 3)]),
                  [c[0], c[1], rng.uniform(0.6, 1.5)])
    T_wb = T_wc @ inv_T(calib.T_body_cam)
    p_cam = (inv_T(T_wc) @ np.c_[X, np.ones(len(X))].T).T[:, :3]
    K = calib.camera.K
    xy = p_cam[:, :2] / p_cam[:, 2:] + rng.normal(0, noise_px / K[0, 0], (len(X), 2))
    R_cb, t_cb = _cam_body(calib.T_body_cam)
    return X, xy, T_wb, R_cb, t_cb, float(K[0, 0]), float(K[1, 1])


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_tag_kernels_numpy_and_numba_agree():
    from frontends.core.geometry import pose_error
    P, N = _kernels("tags", "numpy"), _kernels("tags", "numba")
    rng = np.random.default_rng(8)
    for trial in range(40):
        X, xy, T_true, R_cb, t_cb, fx, fy = _tag_problem(rng, n_tags=int(rng.integers(1, 7)))
        for refine in (True, False):
            a, b = P.tag_fit(X, xy, R_cb, t_cb, fx, fy, refine, 10, 1e-5), N.tag_fit(X, xy, R_cb, t_cb, fx, fy, refine, 10, 1e-5)
            assert a[0] == b[0] == 0
            assert np.abs(pose_error(a[1], b[1])).max() < 1e-11
            if len(X) >= 15:                           # three tags or more fix the pose well
                assert np.abs(pose_error(a[1], T_true)).max() < 0.05
            np.testing.assert_allclose(a[2], b[2], atol=1e-8)
            np.testing.assert_allclose(a[3], b[3], rtol=1e-9, atol=1e-9 * np.abs(b[3]).max())
            assert a[4] == pytest.approx(b[4], rel=1e-8, abs=1e-12)
        src, dst = X[:, :2].copy(), xy.copy()
        (Ha, qa), (Hb, qb) = P.dlt(src, dst), N.dlt(src, dst)
        np.testing.assert_allclose(Ha / Ha[2, 2], Hb / Hb[2, 2], rtol=1e-9, atol=1e-12)
        assert qa == pytest.approx(qb, rel=1e-8)
        Ra, pa, oka = P.pose_from_h(Hb, src)
        Rb, pb, okb = N.pose_from_h(Hb, src)
        assert oka == okb
        np.testing.assert_allclose(Ra, Rb, atol=1e-12)
        np.testing.assert_allclose(pa, pb, atol=1e-12)
        R, p = T_true[:3, :3].copy(), T_true[:3, 3].copy()
        outs = []
        for k in (P, N):
            r, J, z = np.empty(2 * len(X)), np.empty((2 * len(X), 6)), np.empty(len(X))
            zmin = k.reproject(R, p, X, xy, R_cb, t_cb, fx, fy, r, J, z, True)
            r2 = np.empty_like(r)
            k.reproject(R, p, X, xy, R_cb, t_cb, fx, fy, r2, J.copy(), z.copy(), False)
            np.testing.assert_allclose(r2, r, atol=1e-9)
            Rn, pn = k.gauss_newton(R, p, X, xy, R_cb, t_cb, fx, fy, 10, 1e-5, r.copy(), J.copy())
            outs.append((zmin, r, J, z, Rn, pn))
        (za, ra, Ja, zza, Rna, pna), (zb, rb, Jb, zzb, Rnb, pnb) = outs
        assert za == pytest.approx(zb, rel=1e-12)
        np.testing.assert_allclose(ra, rb, atol=1e-9)
        np.testing.assert_allclose(Ja, Jb, rtol=1e-9, atol=1e-9 * np.abs(Jb).max())
        np.testing.assert_allclose(Rna, Rnb, atol=1e-11)
        np.testing.assert_allclose(pna, pnb, atol=1e-11)


@pytest.mark.parametrize("impl", IMPLS)
def test_tag_fit_says_why_it_cannot(impl):
    """Degenerate points (collinear) and points on both sides of the camera: the status codes
    tags.pose turns into reasons, in both implementations."""
    T = _kernels("tags", impl)
    rng = np.random.default_rng(9)
    X, xy, _, R_cb, t_cb, fx, fy = _tag_problem(rng, n_tags=3)
    line = X.copy()
    line[:, 1] = 0.0                                   # every point on one line of the mat
    assert T.tag_fit(line, xy, R_cb, t_cb, fx, fy, True, 10, 1e-5)[0] == 1
    split = xy.copy()
    split[::2] *= -50.0                                # half the points flipped through the centre
    assert T.tag_fit(X, split, R_cb, t_cb, fx, fy, True, 10, 1e-5)[0] in (1, 2)


# --- the lagged chain's kernels (graph.estimators.smoother.kernels) against numpy ----------------

def _spd(rng, n, scale=1.0):
    M = rng.normal(size=(n, n + 3))
    return scale * (M @ M.T) + 1e-3 * np.eye(n)


@pytest.fixture(params=IMPLS)
def lagged_kernels(request):
    """The lagged chain's kernels, numpy's and (when installed) the compiled twin."""
    return importlib.import_module("graph.estimators.smoother.kernels" + ("_numba" if request.param == "numba" else ""))


def test_lagged_information_spd_inverse_and_condition_match_numpy(lagged_kernels):
    L = lagged_kernels
    rng = np.random.default_rng(7)
    A, b = rng.normal(size=(27, 30)), rng.normal(size=27)
    A[15:21, 6:15] = A[15:21, 21:] = A[21:, :15] = A[21:, 21:] = 0.0       # a frame's sparsity
    P, r = L.information(A, b)
    np.testing.assert_allclose(P, A.T @ A, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r, A.T @ b, rtol=1e-12, atol=1e-12)
    assert (P == P.T).all()
    M, out = _spd(rng, 15, 1e6), np.empty((15, 15))
    assert L.spd_inverse(M, out)
    np.testing.assert_allclose(out @ M, np.eye(15), atol=1e-8)
    assert (out == out.T).all()
    assert not L.spd_inverse(M - 2 * np.linalg.eigvalsh(M)[-1] * np.eye(15), out)
    assert not L.spd_inverse(np.full((15, 15), np.nan), out)
    # one frame: the backward map of s_{j-1} and the forward information on s_j
    F, h = _spd(rng, 15), rng.normal(size=15)
    G, Q, c, Fn, hn, Sn = (np.empty((15, 15)), np.empty((15, 15)), np.empty(15), np.empty((15, 15)),
                           np.empty(15), np.empty((15, 15)))
    assert L.condition(A, b, F, h, G, Q, c, Fn, hn, Sn)
    J = F + P[:15, :15]
    np.testing.assert_allclose(Q, np.linalg.inv(J), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(G, -np.linalg.solve(J, P[:15, 15:]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(c, np.linalg.solve(J, h + r[:15]), rtol=1e-9, atol=1e-12)
    # the dense joint (s_{j-1}, s_j) marginalised onto s_j is the forward information
    Lj = P.copy()
    Lj[:15, :15] += F
    eta = r.copy()
    eta[:15] += h
    Sig = np.linalg.inv(Lj)
    np.testing.assert_allclose(Sn, Sig[15:, 15:], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(Sn @ hn, (Sig @ eta)[15:], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(Fn, np.linalg.inv(Sig[15:, 15:]), rtol=1e-6, atol=1e-8)


def test_lagged_compositions_match_numpy(lagged_kernels):
    L = lagged_kernels
    rng = np.random.default_rng(8)
    maps = [(0.3 * rng.normal(size=(15, 15)), _spd(rng, 15), rng.normal(size=15)) for _ in range(5)]

    def apply(f, mu, S):
        G, Q, c = f
        return G @ mu + c, G @ S @ G.T + Q
    S, mu = _spd(rng, 15), rng.normal(size=15)
    # compose(f1, f2) applied = f1(f2(.))
    out = np.empty((15, 15)), np.empty((15, 15)), np.empty(15)
    L.compose(*maps[0], *maps[1], *out)
    m_ref, S_ref = apply(maps[0], *apply(maps[1], mu, S))
    m, C = L.apply(*out, S, mu, 15)
    np.testing.assert_allclose(m, m_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(C, S_ref, rtol=1e-10, atol=1e-10)
    assert (C == C.T).all()
    m9 = L.apply(*out, S, mu, 9)[1]
    np.testing.assert_allclose(m9, S_ref[:9, :9], rtol=1e-10, atol=1e-10)
    # composing onto an aggregate in place (outputs aliasing f1)
    agg = [x.copy() for x in maps[0]]
    L.compose(*agg, *maps[1], *agg)
    for a, b in zip(agg, out):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # suffix scan and the backward pass against applying the maps one by one
    G, Q, c = (np.array([f[k] for f in maps]) for k in range(3))
    sG, sQ, sc = np.empty_like(G), np.empty_like(Q), np.empty_like(c)
    L.suffix_scan(G, Q, c, 5, sG, sQ, sc)
    mu_b, S_b = np.empty((6, 15)), np.empty((6, 15, 15))
    h = np.linalg.solve(S, mu)                       # the newest state's information vector
    L.backward(G, Q, c, 5, S, h, mu_b, S_b)
    ref = [(mu, S)]
    for f in maps[::-1]:
        ref.insert(0, apply(f, *ref[0]))
    for i in range(6):
        np.testing.assert_allclose(mu_b[i], ref[i][0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(S_b[i], ref[i][1], rtol=1e-9, atol=1e-9)
        if i < 5:
            m, C = L.apply(sG[i], sQ[i], sc[i], S, mu, 15)
            np.testing.assert_allclose(m, ref[i][0], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(C, ref[i][1], rtol=1e-9, atol=1e-9)
    # oldest: a front suffix over the back aggregate over the newest
    back = [x.copy() for x in maps[3]]
    L.compose(*back, *maps[4], *back)
    m, C = L.oldest(sG[0], sQ[0], sc[0], *back, S, h, True, 9)   # maps 0..4, then the back (3, 4) again
    m_ref, S_ref = apply((sG[0], sQ[0], sc[0]), *apply(back, mu, S))
    np.testing.assert_allclose(m, m_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(C, S_ref[:9, :9], rtol=1e-9, atol=1e-9)
    m, C = L.oldest(sG[0], sQ[0], sc[0], *back, S, h, False, 9)
    np.testing.assert_allclose(m, ref[0][0], rtol=1e-9, atol=1e-9)


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_lagged_warm_up_compiles_every_kernel_a_flight_uses():
    """After warm_up (LaggedChain calls it), a lagged fixed-lag flight compiles nothing more."""
    from frontends.core import backend
    from graph.config import Config
    from frontends.sim import trajectory
    from frontends.sim.frames import simulate_frames
    from graph.estimators.smoother import kernels_numba as L
    from graph.estimators.smoother.online import Smoother

    def signatures():
        return {n: len(getattr(L, n).signatures) for n in L.__all__ if hasattr(getattr(L, n), "signatures")}
    L.warm_up()
    before = signatures()
    assert before["push"] and before["oldest"] and before["backward"]
    cfg = Config()
    cfg.smoother.lag_s = 0.2
    was = backend.active()
    backend.select("numba")
    try:
        sm = Smoother(cfg, mode="fixed_lag", lagged=True)
        for f in simulate_frames(trajectory.hover(duration=2.0), seed=1).frames:
            sm.add(f)
    finally:
        backend.select(was or "numpy")
    assert sm._lag.K is L                      # the compiled kernels ran
    assert sm.lagged_trajectory().valid.all() and sm.stats["lagged_full_lag"] > 50
    assert signatures() == before


@pytest.mark.slow
def test_lagged_retract_is_gtsams(lagged_kernels):
    import gtsam

    L = lagged_kernels
    rng = np.random.default_rng(9)
    for scale in (0.0, 1e-9, 1e-4, 0.3, 2.5):
        T = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3))
        v, b, mu = rng.normal(size=3), rng.normal(size=6), scale * rng.normal(size=15)
        T2, v2, b2 = L.retract(T.matrix(), v, b, mu)
        np.testing.assert_allclose(T2, T.retract(mu[:6]).matrix(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(v2, v + mu[6:9], rtol=0, atol=1e-15)
        moved = gtsam.imuBias.ConstantBias(b[3:], b[:3]).retract(mu[9:])    # the tangent in gtsam's order
        np.testing.assert_allclose(b2, np.r_[moved.gyroscope(), moved.accelerometer()], rtol=0, atol=1e-15)
