"""Evaluation and output writing: metrics equal an independent computation; NEES of samples drawn
from the stated covariance is chi-square; outputs are replaced as a whole, never mixed."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frontends.core.flight import Truth
from frontends.core.geometry import make_T, so3_exp
from graph.estimators.base import State, TrajectoryEstimate
from graph.evaluation.errors import errors
from graph.evaluation.metrics import metrics
from graph.evaluation.stats import chi2_interval
from graph.outputs.contract import CSV_HEADER, read_trajectory_csv, trajectory_csv


def _truth(n=200, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 4, n)
    p = np.column_stack([np.sin(t), np.cos(t), 1 + 0.1 * t])
    R = Rotation.from_rotvec(0.3 * rng.standard_normal((n, 3))).as_matrix()
    v = np.column_stack([np.cos(t), -np.sin(t), 0.1 * np.ones(n)])
    return Truth(t, p, R, v)


def test_perfect_estimate_has_zero_error():
    tr = _truth()
    est = TrajectoryEstimate("x", tr.t, tr.p_world_body.copy(), tr.R_world_body.copy(), tr.v_world.copy())
    m = metrics(est, tr)
    assert m["frames"] == len(tr)
    assert m["position_rmse_m"] < 1e-12 and m["rotation_rmse_deg"] < 1e-6 and m["velocity_rmse_mps"] < 1e-12


def test_known_offsets_give_known_rmse_and_nan_rows_are_excluded():
    tr = _truth()
    dp = np.array([0.03, -0.04, 0.0])           # 5 cm
    ang = np.radians(2.0)
    R = tr.R_world_body @ so3_exp([0, 0, ang])
    est = TrajectoryEstimate("x", tr.t, tr.p_world_body + dp, R, tr.v_world + [0.1, 0, 0])
    est.p_world_body[:10] = np.nan              # an estimate that does not exist there
    m = metrics(est, tr)
    assert m["frames"] == len(tr) - 10
    assert m["position_rmse_m"] == pytest.approx(0.05, rel=1e-9)
    assert m["rotation_rmse_deg"] == pytest.approx(2.0, rel=1e-6)
    assert m["velocity_rmse_mps"] == pytest.approx(0.1, rel=1e-9)


@pytest.mark.slow
def test_nees_of_consistent_estimate_is_inside_chi2_interval():
    rng = np.random.default_rng(3)
    tr = _truth(n=2000)
    n = len(tr)
    A = rng.standard_normal((9, 9)) * 0.02
    C = A @ A.T + np.diag([1e-4] * 3 + [4e-4] * 3 + [1e-3] * 3)
    L = np.linalg.cholesky(C)
    e = rng.standard_normal((n, 9)) @ L.T          # the truth = est (+) e
    states = []
    for k in range(n):
        # est = truth (-) e, so that T_true = T_est Exp(xi) with xi = e[:6]
        R_est = tr.R_world_body[k] @ so3_exp(e[k, :3]).T
        p_est = tr.p_world_body[k] - R_est @ e[k, 3:6] + 0.0
        # pose_error is first order in xi; use small errors so linearisation holds
        states.append(State(tr.t[k], make_T(R_est, p_est), tr.v_world[k] - e[k, 6:], None, C))
    est = TrajectoryEstimate.from_states("x", tr.t, states)
    err = errors(est, tr)
    lo, hi = chi2_interval(9, n)
    assert lo < np.nanmean(err.nees) < hi
    lo6, hi6 = chi2_interval(6, n)
    assert lo6 < np.nanmean(err.nees_pose) < hi6
    # an overconfident covariance is caught
    est.cov[:] = C / 4
    assert np.nanmean(errors(est, tr).nees) > hi


def test_nees_of_a_stack_is_each_frames_own_and_nan_where_it_cannot_be():
    """The NEES of every frame (computed for all frames at once) equals e^T C^-1 e of that frame
    alone; a frame whose covariance is not positive definite, or not finite, or whose error does
    not exist, gets NaN, and the others keep their values."""
    rng = np.random.default_rng(4)
    tr = _truth(n=60)
    n = len(tr)
    covs = []
    for k in range(n):
        A = rng.standard_normal((9, 9)) * 0.02
        covs.append(A @ A.T + 1e-4 * np.eye(9))
    covs = np.array(covs)
    covs[5] = -covs[5]                                  # not positive definite
    covs[7, 6:, 6:] = np.nan                            # velocity part missing: the pose NEES still exists
    covs[9, 0, 0] = np.inf
    R = tr.R_world_body @ so3_exp([0.01, -0.02, 0.005])
    est = TrajectoryEstimate("x", tr.t, tr.p_world_body + 0.01, R, tr.v_world + 0.02, cov=covs)
    est.p_world_body[11] = np.nan                       # no estimate there
    err = errors(est, tr)
    for k in range(n):
        e9 = np.r_[err.xi[k], -err.dv[k]]
        for val, C, e in ((err.nees_pose[k], covs[k, :6, :6], e9[:6]), (err.nees[k], covs[k], e9)):
            if k in (5, 9, 11) or (k == 7 and len(e) == 9):
                assert np.isnan(val), k
            else:
                assert val == pytest.approx(float(e @ np.linalg.solve(C, e)), rel=1e-9), k


@pytest.mark.slow
@pytest.mark.system
def test_chi2_quantiles_are_scipy_stats_without_importing_it():
    """chi2_ppf (scipy.special's inverse incomplete gamma) is scipy.stats.chi2.ppf to the bit;
    the report's modules do not import scipy.stats (a second of every run)."""
    import subprocess
    import sys

    from scipy.stats import chi2

    from graph.evaluation.stats import chi2_ppf
    q = np.array([1e-6, 0.001, 0.025, 0.5, 0.975, 0.999])
    for dof in (1, 2, 3, 6, 9, 600, 60000):
        assert (chi2_ppf(q, dof) == chi2.ppf(q, dof)).all(), dof
    code = ("import sys, graph.outputs.report, graph.estimators.ekf.filter, graph.evaluation.stats; "
            "print([m for m in sys.modules if m.startswith('scipy.stats')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_csv_round_trip_and_header(tmp_path):
    tr = _truth(n=50)
    est = TrajectoryEstimate("x", tr.t, tr.p_world_body, tr.R_world_body, tr.v_world)
    est.v_world[5] = np.nan
    p = tmp_path / "a.csv"
    p.write_text(trajectory_csv(est))
    assert p.read_text().splitlines()[0] == CSV_HEADER
    back = read_trajectory_csv(p)
    np.testing.assert_allclose(back["p"], tr.p_world_body, atol=1e-15)
    assert np.isnan(back["v"][5]).all()
    q = back["q_wxyz"]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    R = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(R, tr.R_world_body, atol=1e-12)


def test_csv_values_are_exact_and_non_finite_ones_nan():
    """Every value is written as its shortest exact decimal (it reads back to the bit), inf and
    NaN both as ``nan``, -0.0 as itself."""
    tr = _truth(n=40)
    est = TrajectoryEstimate("x", tr.t, tr.p_world_body.copy(), tr.R_world_body, tr.v_world.copy())
    est.v_world[3, 0] = np.inf
    est.v_world[4, 1] = -np.inf
    est.p_world_body[6] = np.nan
    est.v_world[7, 2] = -0.0
    lines = trajectory_csv(est).splitlines()
    assert len(lines) == 41
    rows = [line.split(",") for line in lines[1:]]
    assert rows[3][8] == "nan" and rows[4][9] == "nan" and rows[6][1:4] == ["nan"] * 3
    assert rows[7][10] == "-0.0"
    assert [float(x) for x in rows[0][1:4]] == tr.p_world_body[0].tolist()
    assert float(rows[10][0]) == tr.t[10]
