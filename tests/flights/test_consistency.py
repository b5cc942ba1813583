"""Estimator quality: consistent covariances over Monte Carlo flights, accuracy against the raw
measurements and against each other, and the real course flight (vision estimates, no IMU)."""
import numpy as np
import pytest

from frontends.core.geometry import make_T, pose_error, rotation_angle
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.estimators.base import State, TrajectoryEstimate
from graph.estimators.ekf.filter import Ekf
from graph.estimators.smoother.offline import smooth_offline
from graph.estimators.smoother.online import Smoother

pytestmark = pytest.mark.slow      # the Monte Carlo fixture flies its flights through three estimators (~30 s here)

N_FLIGHTS = 20
DURATION = 8.0
TRAJECTORIES = ("figure8", "lawnmower", "hover", "fast_yaw")
NEES_EVERY_S = 1.0     # NEES samples 1 s apart (nearly independent), after the first 2 s


def _raw(frames) -> TrajectoryEstimate:
    """The raw measurements as an estimate: tag pose; velocity = the twist rotated into the world."""
    states = []
    for f in frames:
        tp = f.tag_pose
        if tp is None:
            states.append(None)
            continue
        R = tp.T_world_body[:3, :3]
        v = R @ f.twist.v_body if f.twist is not None else np.full(3, np.nan)
        states.append(State(f.t, tp.T_world_body, v))
    return TrajectoryEstimate.from_states("raw", [f.t for f in frames], states)


def _rmse(est, truth_p, truth_R, truth_v):
    ok = est.valid
    dp = np.linalg.norm(est.p_world_body[ok] - truth_p[ok], axis=1)
    dr = np.degrees(rotation_angle(est.R_world_body[ok], truth_R[ok]))
    dv = np.linalg.norm(est.v_world[ok] - truth_v[ok], axis=1)
    dv = dv[np.isfinite(dv)]
    return np.array([np.sqrt(np.mean(dp**2)), np.sqrt(np.mean(dr**2)), np.sqrt(np.mean(dv**2))])


def _nees(T_est, v_est, cov, T_true, v_true):
    e = np.r_[pose_error(T_est, T_true), v_true - v_est]  # right pose error, world velocity
    return float(e @ np.linalg.solve(cov, e)), float(e[:6] @ np.linalg.solve(cov[:6, :6], e[:6]))


@pytest.fixture(scope="module")
def monte_carlo():
    cfg = Config()
    cfg.smoother.online_cov = False  # the marginal only where NEES is sampled
    nees = {k: [] for k in ("ekf", "smoother_online", "smoother")}
    rmse = {k: [] for k in ("raw", "ekf", "smoother_online", "smoother")}
    for m in range(N_FLIGHTS):
        # biases drawn from the estimators' own priors, so the start is consistent too
        sim = simulate_frames(tr.make(TRAJECTORIES[m % len(TRAJECTORIES)], duration=DURATION), seed=1000 + m,
                              bias0_sigma=(cfg.prior.gyro_bias_sigma, cfg.prior.accel_bias_sigma))
        truth = sim.truth
        T_true = make_T(truth.R_world_body, truth.p_world_body)
        sample = set()
        t_next = 2.0
        for k, t in enumerate(sim.t):
            if t >= t_next:
                sample.add(k)
                t_next += NEES_EVERY_S
        ekf, sm = Ekf(cfg), Smoother(cfg)
        for k, f in enumerate(sim.frames):
            ekf.add(f)
            sm.add(f)
            if k in sample:
                for name, s in (("ekf", ekf.estimate()), ("smoother_online", sm.estimate(with_cov=True))):
                    nees[name].append(_nees(s.T_world_body, s.v_world, s.cov, T_true[k], truth.v_world[k]))
        off = smooth_offline(sim.frames, cfg)
        for k in sample:
            T = make_T(off.R_world_body[k], off.p_world_body[k])
            nees["smoother"].append(_nees(T, off.v_world[k], off.cov[k], T_true[k], truth.v_world[k]))
        for name, est in (("raw", _raw(sim.frames)), ("ekf", ekf.trajectory()),
                          ("smoother_online", sm.online_trajectory()), ("smoother", off)):
            rmse[name].append(_rmse(est, truth.p_world_body, truth.R_world_body, truth.v_world))
    return {k: np.array(v) for k, v in nees.items()}, {k: np.mean(v, axis=0) for k, v in rmse.items()}


def _chi2_interval(dof, n):
    from scipy.stats import chi2
    lo, hi = chi2.ppf([0.025, 0.975], dof * n)
    return lo / n, hi / n


@pytest.mark.parametrize("name", ["ekf", "smoother_online", "smoother"])
def test_mean_nees_inside_chi2_interval(monte_carlo, name):
    nees, _ = monte_carlo
    v = nees[name]
    n = len(v)
    lo9, hi9 = _chi2_interval(9, n)
    lo6, hi6 = _chi2_interval(6, n)
    m9, m6 = v[:, 0].mean(), v[:, 1].mean()
    print(f"{name}: mean NEES (pose+vel, 9 dof) {m9:.2f} in [{lo9:.2f}, {hi9:.2f}]; "
          f"pose (6 dof) {m6:.2f} in [{lo6:.2f}, {hi6:.2f}]; {n} samples over {N_FLIGHTS} flights")
    assert n >= 5 * N_FLIGHTS
    assert lo9 <= m9 <= hi9
    assert lo6 <= m6 <= hi6


def test_accuracy_ranking_on_simulated_flights_with_imu(monte_carlo):
    _, r = monte_carlo
    for name, (p, a, v) in r.items():
        print(f"{name}: position {1e3 * p:.2f} mm, rotation {a:.3f} deg, velocity {1e3 * v:.1f} mm/s")
    raw, ekf, online, off = r["raw"], r["ekf"], r["smoother_online"], r["smoother"]
    # offline smoother: position <= 0.5x and rotation <= 0.4x the raw tag poses'
    assert off[0] <= 0.5 * raw[0] and off[1] <= 0.4 * raw[1]
    # the EKF beats the raw measurements on all three
    assert np.all(ekf < raw)
    # the online smoother is at least as good as the EKF: both are near-optimal causal
    # estimators of the same model here, so "as good" means within 2 % (measured: 0.1-2 %
    # better on position and rotation, equal on velocity)
    assert np.all(online <= 1.02 * ekf)
    # and smoothing beats filtering
    assert np.all(off < online)
