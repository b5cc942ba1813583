"""The windowed self-calibration's algebra (``graph.estimators.smoother.windowcal``): each window's
posterior, found with the plan's prior, less that prior is the window's own information, and the
prior plus the windows' informations is the posterior of all the windows' data at once -- exact for
a linear Gaussian model, which these tests build with random observation matrices; and the
excitation measure of the plan (``CalibPlan.excitation``) against its definition."""
import numpy as np
import pytest

from frontends.core.calib import Calibration
from graph.estimators.calibration.plan import plan_for
from graph.estimators.settings import SelfCalSettings
from graph.estimators.smoother.windowcal import fuse, window_information


def _posterior(c0, sig0, H, R, y):
    """The Gaussian posterior of c with prior N(c0, diag(sig0^2)) and y = H c + e, e ~ N(0, R)."""
    P0i = np.diag(1.0 / sig0**2)
    Ri = np.linalg.inv(R)
    Lam = P0i + H.T @ Ri @ H
    cov = np.linalg.inv(Lam)
    return cov @ (P0i @ c0 + H.T @ Ri @ y), cov


@pytest.mark.parametrize("seed", range(5))
def test_fused_windows_are_the_posterior_of_all_their_data(seed):
    rng = np.random.default_rng(seed)
    dim = 7
    c0 = rng.normal(size=dim) * 0.01
    sig0 = rng.uniform(0.005, 0.05, dim)
    c_true = c0 + sig0 * rng.normal(size=dim)
    Hs, Rs, ys, infos = [], [], [], []
    for w in range(int(rng.integers(2, 6))):
        m = int(rng.integers(2, 12))                 # a window may see fewer rows than c has: rank-deficient
        H = rng.normal(size=(m, dim)) * rng.uniform(1.0, 50.0)
        A = rng.normal(size=(m, m))
        R = A @ A.T * 1e-4 + 1e-6 * np.eye(m)
        y = H @ c_true + np.linalg.cholesky(R) @ rng.normal(size=m)
        cw, covw = _posterior(c0, sig0, H, R, y)
        infos.append(window_information(cw, covw, c0, sig0))
        Hs.append(H), Rs.append(R), ys.append(y)
    R_all = np.zeros((sum(len(y) for y in ys),) * 2)
    o = 0
    for R in Rs:
        R_all[o:o + len(R), o:o + len(R)] = R
        o += len(R)
    c_all, cov_all = _posterior(c0, sig0, np.vstack(Hs), R_all, np.concatenate(ys))
    c, cov = fuse(c0, sig0, infos)
    np.testing.assert_allclose(cov, cov_all, rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(c, c_all, rtol=1e-6, atol=1e-10)


def test_a_window_that_saw_nothing_adds_nothing():
    c0, sig0 = np.zeros(3), np.array([0.01, 0.02, 0.03])
    L, l = window_information(c0, np.diag(sig0**2), c0, sig0)
    np.testing.assert_allclose(L, 0.0, atol=1e-6 * np.max(1 / sig0**2))
    c, cov = fuse(c0, sig0, [(L, l)] * 4)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), sig0, rtol=1e-6)
    np.testing.assert_allclose(c, c0, atol=1e-12)


def test_excitation_is_the_worst_direction_of_the_posterior_against_the_prior():
    plan = plan_for(SelfCalSettings(mount=True), Calibration.default(), True, False, None)
    sig = np.asarray(plan.prior_sigma)
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    ratios = np.array([0.05, 0.3, 0.9])
    cov = np.diag(sig**2) * 1e-4
    D = np.diag(sig[3:6])
    cov[3:6, 3:6] = D @ Q @ np.diag(ratios**2) @ Q.T @ D       # translation: known in two directions, not in one
    exc = plan.excitation(cov)
    assert exc["translation"] == pytest.approx(0.9, rel=1e-9)
    assert exc["rotation"] == pytest.approx(0.01, rel=1e-9)
    assert exc["time_offset"] == pytest.approx(0.01, rel=1e-9)
    c = np.zeros(plan.layout.dim)
    c[3:6] = 5 * np.sqrt(np.diag(cov[3:6, 3:6]))                # far off the given mount: significant...
    c[:3] = 5 * np.sqrt(np.diag(cov[:3, :3]))
    sig_used = plan.significance(c, cov)
    assert sig_used["rotation"][1]
    assert not sig_used["translation"][1]                        # ...but not excited: not applied
