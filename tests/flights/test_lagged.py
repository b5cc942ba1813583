"""The lagged output of the fixed-lag smoother (``smoother_lagged``, issue 18) on simulated
flights: against gtsam's own marginals and fully back-substituted estimates, lag 0 against the
online smoother, accuracy and NEES over Monte Carlo flights, failures, and memory that stays the
window's (the chain's algebra against a dense solve: tests/unit/test_lagged_chain.py)."""
import dataclasses
import numpy as np
import pytest
from gtsam.symbol_shorthand import V, X

from graph.config import Config
from frontends.core.geometry import make_T, pose_error, rotation_angle
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.estimators.base import feed
from graph.estimators.smoother.lagged import kernels
from graph.estimators.smoother.offline import smooth_offline
from graph.estimators.smoother.online import Smoother
from graph.evaluation.metrics import metrics

pytestmark = pytest.mark.slow      # the lagged smoother over whole flights, a Monte Carlo fixture (0.3-11 s each here)


def _cfg(lag):
    cfg = Config()
    cfg.smoother.lag_s = lag
    return cfg


def _lagged(frames, lag, has_imu=True, **kw):
    sm = Smoother(_cfg(lag), has_imu=has_imu, mode="fixed_lag", lagged=True, **kw)
    feed(sm, frames)
    return sm


# --- against gtsam ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def flight12():
    return simulate_frames(tr.figure_eight(duration=12.0), seed=3)


def test_lagged_equals_gtsam_marginal_and_exact_estimate(flight12, monkeypatch):
    """Covariance: gtsam's jointMarginalCovariance of the state about to leave, read from the
    fixed-lag smoother's iSAM2 just before (6.8 ms a query at 2 s: what the chain avoids).
    Estimate: the same smoother with a wildfire threshold of 0 (every delta back-substituted);
    the default threshold (1e-3) leaves iSAM2's deepest states stale, which the chain is not."""
    import gtsam

    import graph.estimators.smoother.online as online
    frames, lag = flight12.frames, 1.0
    ref_cov = {}
    freeze = Smoother._freeze_leaving

    def hooked(self, t_now):
        if self._live and self._t[self._row_of(self._live[0])] < t_now - lag and self._live[0] % 37 == 5:
            i = self._live[0]
            ref_cov[i] = self._backend.getISAM2().jointMarginalCovariance([X(i), V(i)]).fullMatrix()
        return freeze(self, t_now)
    monkeypatch.setattr(Smoother, "_freeze_leaving", hooked)
    sm = _lagged(frames, lag)
    monkeypatch.setattr(Smoother, "_freeze_leaving", freeze)
    est = sm.lagged_trajectory()
    assert sm.stats["lagged_full_lag"] + sm.stats["lagged_in_window"] == len(frames)
    assert sm.stats["lagged_no_cov"] == sm.stats["lagged_early"] == 0
    assert len(ref_cov) >= 10
    for i, C in ref_cov.items():   # the first second: iSAM2 relinearises (deltas > 0.05), the chain does not
        sd = np.sqrt(np.diag(C))
        assert np.max(np.abs(sm._frozen[i].cov - C) / np.outer(sd, sd)) < (1e-3 if i < 50 else 2e-5), i

    isam_params = online._isam_params

    def exact(config, relin_threshold=None):
        p = isam_params(config, relin_threshold)
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(0.0))
        return p
    monkeypatch.setattr(online, "_isam_params", exact)
    ref = Smoother(_cfg(lag), mode="fixed_lag")
    feed(ref, frames)
    monkeypatch.setattr(online, "_isam_params", isam_params)
    stale = Smoother(_cfg(lag), mode="fixed_lag")
    feed(stale, frames)
    r, s = ref.trajectory(with_cov=False), stale.trajectory(with_cov=False)
    d_chain = np.linalg.norm(est.p_world_body - r.p_world_body, axis=1)
    d_stale = np.linalg.norm(s.p_world_body - r.p_world_body, axis=1)
    print(f"lagged vs exact iSAM2: {1e6 * d_chain[:50].max():.2f} um in the first second, {1e6 * d_chain[50:].max():.3f} um "
          f"after; iSAM2's own (wildfire 1e-3) {1e6 * d_stale.max():.1f} um")
    assert d_chain[:50].max() < 5e-5 and d_chain[50:].max() < 2e-6
    assert np.degrees(rotation_angle(est.R_world_body, r.R_world_body)).max() < 1e-3
    assert d_stale.max() > 20 * d_chain[50:].max()


@pytest.mark.parametrize("name", ["figure8", "lawnmower"])
def test_lag_zero_equals_smoother_online(name):
    """With lag 0 each state leaves the window at the next frame: its lagged estimate is the
    causal one, so smoother_lagged equals smoother_online (full iSAM2) to rounding."""
    sim = simulate_frames(tr.make(name, duration=10.0), seed=4)
    on = Smoother(Config(), mode="online")
    feed(on, sim.frames)
    sm = _lagged(sim.frames, 0.0)
    a, b = on.online_trajectory(), sm.lagged_trajectory()
    assert b.valid.all() and sm.stats["lagged_full_lag"] == len(sim.frames) - 1
    assert np.linalg.norm(a.p_world_body - b.p_world_body, axis=1).max() < 5e-5
    assert np.degrees(rotation_angle(a.R_world_body, b.R_world_body)).max() < 1e-3
    ma, mb = metrics(a, sim.truth), metrics(b, sim.truth)
    for k in ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps"):
        assert mb[k] == pytest.approx(ma[k], rel=2e-3), k
    sd = np.sqrt(np.einsum("nii->ni", a.cov[20:]))
    assert np.max(np.abs(a.cov[20:] - b.cov[20:]) / (sd[:, :, None] * sd[:, None, :])) < 1e-3


# --- Monte Carlo: accuracy between online and offline, consistent covariances ------------------

N_FLIGHTS, DURATION, LAG = 12, 10.0, 2.0


@pytest.fixture(scope="module")
def monte_carlo():
    cfg = Config()
    rmse = {k: [] for k in ("smoother_online", "smoother_lagged", "smoother")}
    nees = []
    for m in range(N_FLIGHTS):
        sim = simulate_frames(tr.make(("figure8", "lawnmower", "hover", "fast_yaw")[m % 4], duration=DURATION),
                              seed=2000 + m,
                              bias0_sigma=(cfg.prior.gyro_bias_sigma, cfg.prior.accel_bias_sigma))
        on = Smoother(cfg, mode="online")
        on.online_cov = False
        feed(on, sim.frames)
        sm = _lagged(sim.frames, LAG)
        lag = sm.lagged_trajectory()
        for name, est in (("smoother_online", on.online_trajectory()), ("smoother_lagged", lag),
                          ("smoother", smooth_offline(sim.frames, cfg, with_cov=False))):
            mm = metrics(est, sim.truth)
            rmse[name].append([mm["position_rmse_m"], mm["rotation_rmse_deg"]])
        T_true = make_T(sim.truth.R_world_body, sim.truth.p_world_body)
        for k in np.searchsorted(sim.t, np.arange(2.0, DURATION, 1.0)):   # ~independent, 1 s apart
            e = np.r_[pose_error(make_T(lag.R_world_body[k], lag.p_world_body[k]), T_true[k]),
                      sim.truth.v_world[k] - lag.v_world[k]]
            C = lag.cov[k]
            nees.append((e @ np.linalg.solve(C, e), e[:6] @ np.linalg.solve(C[:6, :6], e[:6]),
                         sim.t[k] <= sim.t[-1] - LAG))
    return {k: np.mean(v, axis=0) for k, v in rmse.items()}, np.array(nees)


def test_lagged_2s_is_nearly_offline_on_simulated_flights_with_imu(monte_carlo):
    """2 s lag: within 1.3x of the offline smoother's position and rotation RMSE, and most of
    the offline smoother's gain over the online one. (The issue also asks for <= 0.5x the
    online smoother's RMSE; on these flights the offline smoother itself is 0.55-0.61x online,
    so that is not asserted -- the README gives the figures.)"""
    r, _ = monte_carlo
    on, lag, off = r["smoother_online"], r["smoother_lagged"], r["smoother"]
    print(f"MC {N_FLIGHTS} flights: online {1e3 * on[0]:.2f} mm {on[1]:.3f} deg; lagged {LAG:g} s "
          f"{1e3 * lag[0]:.2f} mm {lag[1]:.3f} deg; offline {1e3 * off[0]:.2f} mm {off[1]:.3f} deg")
    assert np.all(lag <= 1.3 * off)
    assert np.all(on - lag >= 0.8 * (on - off))


def test_lagged_nees_inside_chi2_interval(monte_carlo):
    from scipy.stats import chi2
    _, nees = monte_carlo
    n = len(nees)
    assert n >= 6 * N_FLIGHTS and nees[:, 2].sum() >= 4 * N_FLIGHTS     # most at the full lag
    for col, dof in ((0, 9), (1, 6)):
        lo, hi = chi2.ppf([0.025, 0.975], dof * n) / n
        print(f"lagged NEES ({dof} dof): {nees[:, col].mean():.2f} in [{lo:.2f}, {hi:.2f}], {n} samples")
        assert lo <= nees[:, col].mean() <= hi


# --- failures, other models, memory -----------------------------------------------------------

def test_failed_update_is_recovered_with_the_lagged_output(flight12, fail_smoother_update):
    frames = flight12.frames[:400]
    fail_smoother_update(200)
    sm = _lagged(frames, 1.0)
    assert sm.stats["recovered"] == 1 and sm.stats["lagged_early"] > 0
    est = sm.lagged_trajectory()
    assert est.valid.all() and np.isfinite(est.cov[250:]).all()
    assert np.linalg.norm(est.p_world_body - flight12.truth.p_world_body[:400], axis=1).max() < 0.03


def test_failed_chain_step_restarts_from_gtsam(flight12, monkeypatch):
    """A step of the chain that fails (only non-finite input does) costs the window's states
    their covariances; the chain restarts from iSAM2's marginal of the newest state, and the
    covariances after it agree with those of a run without the failure."""
    frames = flight12.frames[:300]
    clean = _lagged(frames, 0.5).lagged_trajectory()
    calls = {"n": 0}
    K = kernels()                      # the kernels the chain runs on (numpy, or numba when selected)
    push = K.push

    def failing(*a):
        calls["n"] += 1
        return False if calls["n"] == 100 else push(*a)
    monkeypatch.setattr(K, "push", failing)
    sm = _lagged(frames, 0.5)
    est = sm.lagged_trajectory()
    assert 0 < sm.stats["lagged_no_cov"] <= 0.5 * 60
    assert est.valid.all()
    no_cov = ~np.isfinite(est.cov[:, 0, 0])
    assert no_cov.sum() == sm.stats["lagged_no_cov"] and not no_cov[150:].any()
    sd = np.sqrt(np.einsum("nii->ni", clean.cov[200:]))
    assert np.max(np.abs(est.cov[200:] - clean.cov[200:]) / (sd[:, :, None] * sd[:, None, :])) < 0.05
    assert np.linalg.norm(est.p_world_body - clean.p_world_body, axis=1).max() < 1e-3


def test_lagged_without_imu_and_with_the_batch_backend():
    sim = simulate_frames(tr.figure_eight(duration=8.0), seed=5, imu=False)
    on = Smoother(Config(), has_imu=False)
    feed(on, sim.frames)
    sm = _lagged(sim.frames, 1.0, has_imu=False)
    est = sm.lagged_trajectory()
    assert est.bias is None and est.valid.all() and np.isfinite(est.cov).all()
    assert metrics(est, sim.truth)["position_rmse_m"] < 0.8 * metrics(on.online_trajectory(), sim.truth)["position_rmse_m"]
    cfg = _cfg(0.5)
    cfg.smoother.fixed_lag = "batch"
    short = simulate_frames(tr.hover(duration=3.0), seed=6)
    batch = Smoother(cfg, mode="fixed_lag", lagged=True)
    feed(batch, short.frames)
    inc = _lagged(short.frames, 0.5)
    a, b = batch.lagged_trajectory(), inc.lagged_trajectory()
    assert a.valid.all() and np.isfinite(a.cov).all()
    assert np.linalg.norm(a.p_world_body - b.p_world_body, axis=1).max() < 5e-4


def test_lagged_memory_is_the_window_and_the_output_only():
    """Over a flight 4x longer the chain's arrays do not grow: they hold the window (lag_s of
    frames), and what grows is the output rows."""
    sim = simulate_frames(tr.lawnmower(duration=40.0), seed=7, drop_frame=0.02)
    sm = Smoother(_cfg(1.0), mode="fixed_lag", lagged=True)
    cap = []
    for k, f in enumerate(sim.frames):
        sm.add(f)
        if k in (len(sim.frames) // 4, len(sim.frames) - 1):
            cap.append((sm._lag.capacity, len(sm._lag)))
    assert cap[0][0] == cap[1][0] <= 128
    assert all(40 <= n <= 1.0 * 60 + 5 for _, n in cap)


def test_lagged_needs_fixed_lag_and_the_online_trajectory_is_unchanged(flight12):
    with pytest.raises(ValueError, match="fixed_lag"):
        Smoother(Config(), mode="online", lagged=True)
    with pytest.raises(ValueError, match="lagged=True"):
        Smoother(Config(), mode="fixed_lag").lagged_trajectory()
    frames = flight12.frames[:200]
    plain = Smoother(_cfg(1.0), mode="fixed_lag")
    feed(plain, frames)
    sm = _lagged(frames, 1.0)
    a, b = plain.online_trajectory(), sm.online_trajectory()
    np.testing.assert_array_equal(a.p_world_body, b.p_world_body)      # the same causal estimate
    sd = np.sqrt(np.einsum("nii->ni", a.cov[20:]))    # its covariance from the chain instead of iSAM2
    assert np.max(np.abs(a.cov[20:] - b.cov[20:]) / (sd[:, :, None] * sd[:, None, :])) < 1e-3
    # a frame without a tag pose or a twist (the motion model alone) is no special case
    frames = list(frames)
    for k in range(100, 110):
        frames[k] = dataclasses.replace(frames[k], tag_pose=None, twist=None)
    assert _lagged(frames, 1.0).lagged_trajectory().valid.all()
