"""Self-calibration (issue 14) on simulated measurement-level flights, through the runner (start-up
offset, IMU re-cut, offline smoother with the calibration vector): noiseless flights recover a
known mount error and IMU offset exactly, noisy ones within the issue's bounds, a flight without
errors is no worse with calibration on, and a Monte Carlo of short flights says the calibration's
sigmas are honest (its NEES inside the chi-square interval).

Noise: the tag pose at 2 mm / 0.002 rad per axis and the flow twist at 0.01 (rad/s, m/s) per axis,
the size of the image-level frontends' covariances on the simulated course flights (the
measurement-level default, 1 cm / 0.01 rad, is five times that)."""
import dataclasses

import numpy as np
import pytest

from frontends.core.calib import Calibration
from frontends.core.geometry import se3_exp_batch
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.evaluation.metrics import metrics
from graph.evaluation.stats import chi2_interval
from graph.runner import run

CAL = Calibration.default()
# (mount error: rotation rad, translation m, in the mount's own tangent; IMU offset s)
ERRORS = {"A": (np.r_[np.radians([1.5, -1.0, 1.0]), 0.006, -0.005, 0.005], 0.025),
          "B": (np.r_[np.radians([-1.2, 0.8, -1.0]), -0.007, 0.004, -0.006], -0.030),
          "C": (np.r_[np.radians([0.0, 1.4, -1.4]), 0.0, 0.007, 0.007], 0.030)}     # 2 deg, 1 cm, +30 ms


def _config(on: bool = True, **selfcal) -> Config:
    """Calibration on or off; on, the mount too on these flights of one IMU sample a frame (the
    measurement-level simulator holds the sample that integrates to the interval's exact increment: no held-sample error)."""
    c = Config()
    selfcal.setdefault("mount_min_imu_per_frame", 0.0)
    return dataclasses.replace(c, selfcal=dataclasses.replace(c.selfcal, mount=on, imu_offset=on, **selfcal))


def _flight(dm, d, duration=30.0, seed=1, noiseless=False, sigma=0.002, yaw_rate=0.3, period=5.0, **kw):
    traj = tr.make("figure8", duration=duration, period=period, yaw_rate=yaw_rate)
    T_true = CAL.T_body_cam @ se3_exp_batch(np.asarray(dm, float))
    sim = simulate_frames(traj, CAL, seed=seed, noiseless=noiseless, T_body_cam_true=T_true, imu_time_offset_s=d,
                          tagpose_sigma=(sigma, sigma), twist_sigma=(5 * sigma, 5 * sigma), **kw)
    return sim, T_true


def _run(sim, config, estimators=("smoother",)):
    res = run(sim.flight(), config, estimators=list(estimators), frames=sim.frames)
    truth = sim.flight().truth
    return res, {n: metrics(e, truth.at(e.t)) for n, e in res.estimates.items()}


@pytest.mark.slow
@pytest.mark.parametrize("case", ["A", "B"])
def test_noiseless_flight_recovers_the_mount_and_the_offset(case):
    """Noiseless measurements declared at 0.1 mm / 1e-4 rad, the IMU at four samples a frame (its
    held samples' O(dt^3) model error shrinks with the cube) and loose priors (0.2 rad, 0.1 m:
    the issue's sigmas would pull a noiseless estimate by (sigma_post / sigma_prior)^2 of the
    error): the mount to 0.01 deg / 0.1 mm, the offset to 0.1 ms (measured: 0.0007 deg, 0.023 mm,
    0.005 ms)."""
    dm, d = ERRORS[case]
    sim, T_true = _flight(dm, d, duration=15.0, noiseless=True, sigma=1e-4, imu_per_frame=4)
    sim = dataclasses.replace(sim, frames=[_declared(f, 1e-3) for f in sim.frames])
    res, _ = _run(sim, _config(mount_rot_sigma=0.2, mount_pos_sigma=0.1, apply_p=0.0))
    err = res.calibration["estimates"]["smoother"].errors_to(T_true, imu_true=d)
    assert np.max(np.abs(err["rotation_deg"])) < 0.01
    assert np.max(np.abs(err["translation_m"])) < 1e-4
    assert abs(err["time_offset_imu_s"]) < 1e-4


def _declared(frame, twist_sigma):
    """The frame with its twist's covariance declared at twist_sigma (the simulator declares the
    tag pose's from tagpose_sigma, the twist's from twist_sigma)."""
    if frame.twist is None:
        return frame
    return dataclasses.replace(frame, twist=dataclasses.replace(frame.twist, cov=np.eye(6) * twist_sigma**2))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["A", "B", "C"])
def test_noisy_flight_recovers_the_calibration_within_the_issue_bounds(case):
    """30 s figure-eight (5 s period, slow yaw: the mount excited), mount errors up to 2 deg / 1 cm,
    IMU offsets up to +-30 ms: rotation <= 0.1 deg, translation <= 5 mm, offset <= 2 ms; the
    trajectory's NEES within 2x its dof (measured on seed 1: <= 0.06 deg, <= 1.2 mm, <= 0.4 ms,
    NEES 5-6)."""
    dm, d = ERRORS[case]
    sim, T_true = _flight(dm, d)
    res, m = _run(sim, _config())
    est = res.calibration["estimates"]["smoother"]
    err = est.errors_to(T_true, imu_true=d)
    assert np.max(np.abs(err["rotation_deg"])) < 0.1
    assert np.max(np.abs(err["translation_m"])) < 0.005
    assert abs(err["time_offset_imu_s"]) < 0.002
    assert m["smoother"]["nees_mean"] < 2 * 9
    sig = est.sigma()
    assert max(sig["rotation_deg"]) < 0.1 and max(sig["translation_m"]) < 0.005 and sig["time_offset_imu_s"] < 0.002


@pytest.mark.slow
def test_flight_without_errors_is_no_worse_with_calibration_on():
    """The same flight without calibration errors, calibration off and on: the smoothers' position
    and rotation errors within 1.1x (the parts that do not differ significantly from the given
    calibration leave the trajectory alone: [selfcal] apply_p), NEES still within 2x its dof
    (measured 1.00x for all three; with the mount in the EKF's state, [selfcal] ekf_mount, the
    EKF's rotation was 1.15x)."""
    sim, _ = _flight(np.zeros(6), 0.0)
    names = ("smoother", "smoother_online", "ekf")
    _, off = _run(sim, _config(on=False), names)
    _, on = _run(sim, _config(on=True), names)
    for name in names:
        assert on[name]["position_rmse_m"] <= 1.1 * off[name]["position_rmse_m"], name
        assert on[name]["rotation_rmse_deg"] <= 1.1 * off[name]["rotation_rmse_deg"], name
        assert on[name]["nees_mean"] < 2 * 9, name


@pytest.mark.slow
def test_errors_make_today_inconsistent_and_calibration_restores_it():
    """With a mount error and an IMU offset and calibration off, the smoother's NEES is in the
    thousands; with it on, within 2x its dof and the errors a fraction of the uncalibrated ones."""
    dm, d = ERRORS["A"]
    sim, _ = _flight(dm, d)
    _, off = _run(sim, _config(on=False))
    _, on = _run(sim, _config(on=True))
    assert off["smoother"]["nees_mean"] > 100
    assert on["smoother"]["nees_mean"] < 2 * 9
    assert on["smoother"]["position_rmse_m"] < 0.5 * off["smoother"]["position_rmse_m"]
    assert on["smoother"]["rotation_rmse_deg"] < 0.1 * off["smoother"]["rotation_rmse_deg"]


def mc_flights(n: int = 20, duration: float = 10.0, seed0: int = 100, config=None, name: str = "smoother", **kw):
    """n short figure-eights with random mount errors (<= 2 deg, <= 1 cm) and IMU offsets
    (+-30 ms): per flight estimator ``name``'s calibration NEES (mount 6, offset 1, all 7)
    against the truth."""
    rng = np.random.default_rng(seed0)
    out = []
    for k in range(n):
        rot = rng.normal(size=3)
        rot *= np.radians(rng.uniform(0.5, 2.0)) / np.linalg.norm(rot)
        pos = rng.normal(size=3)
        pos *= rng.uniform(0.002, 0.01) / np.linalg.norm(pos)
        d = float(rng.uniform(-0.03, 0.03))
        sim, T_true = _flight(np.r_[rot, pos], d, duration=duration, seed=seed0 + k,
                              period=float(rng.uniform(4.0, 6.0)), yaw_rate=float(rng.uniform(0.2, 0.5)), **kw)
        res, _ = _run(sim, config or _config(), (name,))
        est = res.calibration["estimates"][name]
        err = est.errors_to(T_true, imu_true=d)
        e7 = np.r_[np.radians(err["rotation_deg"]), err["translation_m"], err["time_offset_imu_s"]]
        out.append({"mount": err["mount_nees"], "offset": err["time_offset_imu_nees"], "err": e7,
                    "sigma_offset": est.sigma()["time_offset_imu_s"]})
    return out


def assert_honest(runs, p: float = 0.99) -> None:
    """The mean NEES over ``mc_flights`` runs of the mount (6 dof) and of the offset (1 dof)
    inside their chi-square intervals at p for that many samples."""
    for key, dof in (("mount", 6), ("offset", 1)):
        mean = float(np.mean([r[key] for r in runs]))
        lo, hi = chi2_interval(dof, len(runs), p)
        assert lo <= mean <= hi, (key, mean, lo, hi)


@pytest.mark.slow
def test_monte_carlo_calibration_sigmas_are_honest():
    """20 flights of 10 s: the mean NEES of the mount (6 dof) and of the offset (1 dof) inside
    their 99 % chi-square intervals for 20 samples."""
    assert_honest(mc_flights(20, 10.0))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["smoother_online", "ekf"])
def test_monte_carlo_online_calibration_sigmas_are_honest(name):
    """The same 20 random errors on flights of 12 s (the start-up window's 5 s seed and one
    window solve of the online smoother; the EKF: its own offset, the seed's mount): the online
    estimators' calibration at the last frame, mean NEES inside the 99 % chi-square intervals
    (measured: online smoother mount 5.70, offset 1.09; EKF 5.98, 1.21)."""
    assert_honest(mc_flights(20, 12.0, name=name))
