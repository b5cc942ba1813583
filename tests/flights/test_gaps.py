"""Gaps: a stretch longer than ``[motion] max_gap_s`` without a motion measurement (a logger that
paused: no frames and no IMU samples for 5 s) is not dead-reckoned by holding the last IMU sample.
Both estimators take its motion as unknown -- the covariance grows by the gap densities -- and the
first tag pose after it decides (the EKF starts again there, biases kept). What must hold: right
after the gap every estimate is back within centimetres, and the whole flight's pose NEES stays
near its dof; holding the sample across the gap (the old behaviour, max_gap_s huge) is what made
the online smoother metres off and every NEES explode (asserted too: it is why the setting exists).
"""
import numpy as np
import pytest

from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.evaluation.errors import errors
from graph.runner import run

pytestmark = pytest.mark.slow      # three estimators over flights with gaps (3-4 s each here)

EST = ["ekf", "smoother_online", "smoother"]


def _paused(imu: bool):
    """20 s figure eight whose frames (and their IMU samples) stop for 5 s at t = 8 s."""
    sim = simulate_frames(tr.figure_eight(duration=20.0), seed=5, imu=imu)
    keep = np.array([not 8.0 <= f.t < 13.0 for f in sim.frames])
    frames = [f for f, k in zip(sim.frames, keep) if k]
    return sim.flight().subset(np.flatnonzero(keep)), frames


@pytest.fixture(scope="module", params=[True, False], ids=["imu", "no-imu"])
def paused(request):
    return _paused(request.param)


def _run(paused, max_gap_s=None):
    flight, frames = paused
    cfg = Config()
    if max_gap_s is not None:
        cfg.motion.max_gap_s = max_gap_s
    res = run(flight, cfg, estimators=EST, frames=frames)
    t = res.estimates["ekf"].t
    truth = flight.truth.at(t)
    k = int(np.searchsorted(t, 13.0))           # the first frame after the gap
    return res, {n: errors(e, truth) for n, e in res.estimates.items()}, k


def test_after_a_gap_the_estimates_are_back_and_honest(paused):
    res, errs, k = _run(paused)
    for n, e in errs.items():
        pos = np.linalg.norm(e.dp, axis=1)
        assert pos[k] < 0.03 and np.nanmax(pos[k:]) < 0.05, (n, pos[k], np.nanmax(pos[k:]))
        assert np.nanmean(e.nees_pose) < 12.0, (n, np.nanmean(e.nees_pose))      # 2x the dof
        assert e.nees_pose[k] < 30.0, (n, e.nees_pose[k])
    assert res.stats["ekf"]["gaps"] >= 1 and res.stats["ekf"]["restarts"] == 1
    assert res.stats["smoother_online"]["gaps"] >= 1


def test_holding_the_last_imu_sample_across_the_gap_is_what_fails():
    """With an IMU the old hold is dishonest (without one, the constant-velocity model is the
    motion model either way, and holding it over 5 s stayed consistent here)."""
    _, errs, k = _run(_paused(True), max_gap_s=1e3)
    worst = max(np.nanmean(e.nees_pose) for e in errs.values())
    assert worst > 50.0, worst
    assert max(np.linalg.norm(e.dp[k]) for e in errs.values()) > 1.0
