"""The outputs other tools read (TUM, truth.csv/.tum, ov_eval, covariance .npz) and the evaluation
beyond the unaligned RMSE (Umeyama alignment, NEES with the truth's noise, the truth's time
offset), on a synthetic run whose numbers are known: an estimate whose errors are drawn from its
own covariance, against a truth with a known mat-to-truth offset and white noise."""
import io
import zipfile

import numpy as np
import pytest

from frontends.core.flight import Truth
from frontends.core.geometry import make_T, pose_error, so3_exp, so3_log
from frontends.sim.imu import imu_times, simulate_imu
from frontends.sim.trajectory import make
from frontends.sim.truth_errors import offset_noisy_truth
from frontends.config import ImuNoise
from graph.estimators.base import TrajectoryEstimate
from graph.evaluation.against_truth import evaluate_against_truth
from graph.evaluation.align import umeyama
from graph.evaluation.errors import errors
from graph.evaluation.metrics import metrics
from graph.evaluation.timeoffset import estimate_offset, truth_time_offset
from graph.evaluation.truthnoise import TruthSettings, nees_verdict, nees_with_truth_noise
from graph.outputs.contract import read_trajectory_csv
from graph.outputs.exports import OV_EVAL_HEADER, export_files, ov_eval_text, tum_text, world_covariance

T_OFFSET = make_T(so3_exp(np.radians([0.2, -0.3, 0.25])), [-0.007, -0.019, 0.008])   # as on real flight 1
SIG_P, SIG_R = 0.0005, float(np.radians(0.1))


class _Flight:
    """What the evaluation reads of a flight: truth, IMU (none), calibration."""
    def __init__(self, truth):
        self.truth, self.imu, self.has_imu = truth, None, False


def make_run(L_diag=(0.002, 0.002, 0.004, 0.003, 0.003, 0.002, 0.02, 0.02, 0.01), offset=True, seed=7,
             duration=20.0, rate=50.0):
    """Frame times of a 50 Hz lawnmower; an estimate = the exact state with errors drawn from its
    covariance P = L L^T, independently per frame (T_true = T_est Exp(xi)); a truth with the known
    offset and white noise of 0.5 mm / 0.1 deg."""
    traj = make("lawnmower", duration=duration)
    t = np.arange(0.02, duration, 1.0 / rate)
    s = traj.sample(t)
    exact = Truth(t, s.p_world_body, s.R_world_body, s.v_world, s.omega_body)
    rng = np.random.default_rng(seed)
    L = np.diag(L_diag)
    L[4, 0] = 0.5 * L_diag[0]
    P = L @ L.T
    xi = rng.standard_normal((len(t), 9)) @ L.T
    T_est = make_T(s.R_world_body, s.p_world_body) @ np.linalg.inv(make_T(so3_exp(xi[:, :3]), xi[:, 3:6]))
    est = TrajectoryEstimate("smoother", t.copy(), T_est[:, :3, 3].copy(), T_est[:, :3, :3].copy(),
                             s.v_world + xi[:, 6:9], np.repeat(P[None], len(t), axis=0))
    est.p_world_body[:5] = np.nan                        # a start without estimates
    truth = offset_noisy_truth(exact, T_OFFSET if offset else None, SIG_P, SIG_R, seed=seed + 1)
    return {"est": est, "exact": exact, "truth": truth, "P": P, "traj": traj}


@pytest.fixture(scope="module")
def run():
    return make_run()


# ---- files ----------------------------------------------------------------------------------
def test_tum_is_what_evo_reads(run):
    est = run["est"]
    text = tum_text(est.t, est.p_world_body, est.R_world_body)
    lines = text.splitlines()
    assert len(lines) == len(est) - 5 and text.endswith("\n") and "\n\n" not in text
    for ln in lines:
        f = ln.split(" ")
        assert len(f) == 8 and all(f) and "nan" not in ln
    back = np.loadtxt(io.StringIO(text))
    ok = est.valid
    np.testing.assert_allclose(back[:, 1:4], est.p_world_body[ok], atol=1e-9)
    q = back[:, [7, 4, 5, 6]]
    assert np.all(q[:, 0] >= 0)
    from frontends.core.geometry import quat_wxyz_to_R
    np.testing.assert_allclose(quat_wxyz_to_R(q), est.R_world_body[ok], atol=1e-8)
    assert tum_text(est.t[:3], est.p_world_body[:3], est.R_world_body[:3]) == ""


@pytest.mark.slow
def test_export_files_of_a_run(run):
    est, truth = run["est"], run["truth"]
    files = export_files({"smoother": est, "vision": TrajectoryEstimate.empty("vision", est.t)}, truth)
    assert set(files) == {"trajectories/smoother.tum", "trajectories/smoother.ov_eval.txt",
                          "trajectories/smoother.cov.npz", "trajectories/truth.csv", "trajectories/truth.tum"}
    assert "trajectories/vision.tum" not in files        # an estimate without a pose gets no (empty) file
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "truth.csv").write_text(files["trajectories/truth.csv"])
        back = read_trajectory_csv(Path(d) / "truth.csv")    # the contract's CSV layout
    np.testing.assert_allclose(back["p"], truth.p_world_body, atol=1e-15)
    np.testing.assert_allclose(back["v"], truth.v_world, atol=1e-15)


@pytest.mark.slow
def test_ov_eval_layout_and_frames(run):
    est, exact = run["est"], run["exact"]
    lines = ov_eval_text(est.t, est.p_world_body, est.R_world_body, est.cov).splitlines()
    assert lines[0] == OV_EVAL_HEADER and all(len(ln.split(" ")) == 20 for ln in lines[1:])
    a = np.loadtxt(io.StringIO("\n".join(lines[1:])))
    iu = np.triu_indices(3)
    k = 10
    R = est.R_world_body[5 + k]
    np.testing.assert_allclose(a[k, 8:14], run["P"][:3, :3][iu], rtol=1e-12)
    np.testing.assert_allclose(a[k, 14:20], (R @ run["P"][3:6, 3:6] @ R.T)[iu], rtol=1e-9, atol=1e-15)
    # ov_eval's NEES (ResultTrajectory::calculate_nees) on the file's numbers, its JPL reading
    # (quat_2_Rot(q_file) = R_world_body^T): e_R = -Log(R_gt_ItoG R_est_ItoG^T), e_p = p_gt - p_est;
    # against the exact truth their means are 3 each
    def sym(v):
        M = np.zeros((3, 3))
        M[iu] = v
        return M + np.triu(M, 1).T
    nees_r, nees_p = [], []
    for j in range(len(a)):
        Rg, Re = exact.R_world_body[5 + j].T, est.R_world_body[5 + j].T
        e_R, e_p = -so3_log(Rg @ Re.T), exact.p_world_body[5 + j] - a[j, 1:4]
        nees_r.append(e_R @ np.linalg.solve(sym(a[j, 8:14]), e_R))
        nees_p.append(e_p @ np.linalg.solve(sym(a[j, 14:20]), e_p))
    assert np.mean(nees_r) == pytest.approx(3.0, rel=0.1) and np.mean(nees_p) == pytest.approx(3.0, rel=0.1)
    xi = pose_error(make_T(est.R_world_body[5], est.p_world_body[5]), make_T(exact.R_world_body[5], exact.p_world_body[5]))
    np.testing.assert_allclose(xi[:3], -so3_log(exact.R_world_body[5].T @ est.R_world_body[5]), atol=1e-12)


@pytest.mark.slow
def test_covariance_npz(run):
    est = run["est"]
    z = np.load(io.BytesIO(export_files({"smoother": est}, None)["trajectories/smoother.cov.npz"]), allow_pickle=False)
    assert z["cov"].shape == (len(est), 9, 9) and "right" in str(z["convention"])
    np.testing.assert_array_equal(z["valid"], est.valid)
    k = 20
    R = est.R_world_body[k]
    np.testing.assert_allclose(z["cov_world"][k][3:6, 3:6], R @ est.cov[k][3:6, 3:6] @ R.T)
    np.testing.assert_allclose(z["cov_world"][k], world_covariance(R[None], est.cov[k][None])[0])
    assert zipfile.is_zipfile(io.BytesIO(export_files({"smoother": est}, None)["trajectories/smoother.cov.npz"]))


# ---- alignment, NEES with truth noise --------------------------------------------------------
def test_umeyama_exact_scaled_and_degenerate():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((50, 3))
    R, t = so3_exp([0.3, -1.0, 2.0]), np.array([1.0, -2.0, 0.5])
    R2, t2, c = umeyama(x, 2.0 * x @ R.T + t, with_scale=True)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    assert c == pytest.approx(2.0)
    y = x.copy()
    y[:, 2] *= -1
    assert np.linalg.det(umeyama(x, y)[0]) == pytest.approx(1.0)          # never a reflection
    with pytest.raises(ValueError, match="collinear"):
        umeyama(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))


@pytest.mark.slow
def test_the_evaluation_recovers_the_offset_and_judges_the_nees(run):
    """metrics.json's additions on the synthetic run: the alignment is the known mat-to-truth
    offset (<= 1 mm, <= 0.02 deg); the NEES with the truth's noise after alignment lies inside its
    chi2 interval; without alignment the offset makes it overconfident, and without the truth's
    noise too."""
    est, truth = run["est"], run["truth"]
    truth_at = truth.at(est.t)
    per, top = evaluate_against_truth({"smoother": est}, truth_at, _Flight(truth),
                                      TruthSettings(position_sigma=SIG_P, rotation_sigma=SIG_R))
    al = per["smoother"]["aligned"]
    T = np.array(al["alignment"]["T_truth_est"])
    assert np.linalg.norm(T[:3, 3] - T_OFFSET[:3, 3]) < 0.001
    assert np.degrees(np.linalg.norm(so3_log(T[:3, :3].T @ T_OFFSET[:3, :3]))) < 0.02
    assert top["alignment"]["estimate"] == "smoother" and top["alignment"]["frames"] == len(est) - 5
    assert al["nees_truth_noise"]["pose"]["verdict"] == "consistent", al
    assert per["smoother"]["nees_truth_noise"]["pose"]["verdict"] == "overconfident"      # the offset is not noise
    assert al["position_rmse_m"] < 0.6 * metrics(est, truth_at)["position_rmse_m"]
    assert top["time_offset"]["signal"] == "velocity of smoother"


@pytest.mark.slow
def test_nees_with_truth_noise_is_consistent_and_without_it_is_not():
    """A smoother-sized P (~0.3-0.5 mm, ~0.03 deg) against a truth with 0.5 mm / 0.1 deg noise (the
    issue: NEES ~200 against a noisy truth, 7.5 against the exact one)."""
    r = make_run(L_diag=(5e-4, 5e-4, 5e-4, 3e-4, 3e-4, 3e-4, 0.01, 0.01, 0.01), offset=False)
    est, exact, truth = r["est"], r["exact"], r["truth"]
    on_exact = nees_verdict(errors(est, exact.at(est.t)).nees_pose, 6)
    naive = nees_verdict(errors(est, truth.at(est.t)).nees_pose, 6)
    fixed = nees_verdict(nees_with_truth_noise(est, truth.at(est.t), SIG_R, SIG_P)["nees_pose"], 6)
    assert on_exact["verdict"] == "consistent", on_exact
    assert naive["verdict"] == "overconfident" and naive["mean"] > 20, naive
    assert fixed["verdict"] == "consistent", fixed
    np.testing.assert_allclose(nees_with_truth_noise(est, exact.at(est.t), 0.0, 0.0)["nees_pose"],
                               errors(est, exact.at(est.t)).nees_pose, rtol=1e-9)     # the zero-noise limit
    full = nees_with_truth_noise(est, exact.at(est.t), 0.0, 0.0, velocity_sigma=1e-9)["nees"]
    assert nees_verdict(full, 9)["verdict"] == "consistent"


# ---- the truth's time offset ------------------------------------------------------------------
def _late_truth(traj, d, omega=True, pos_noise=0.0, seed=0):
    """A 100 Hz Vicon whose stamps are d late: the sample stamped t is the state at t - d."""
    t = np.arange(0.5, 19.5, 0.01)
    s = traj.sample(t)
    p = s.p_world_body + pos_noise * np.random.default_rng(seed).standard_normal(s.p_world_body.shape)
    return Truth(t + d, p, s.R_world_body, s.v_world, s.omega_body if omega else None)


@pytest.mark.parametrize("d", [0.023, -0.0137, 0.0])
@pytest.mark.parametrize("omega", [True, False])
def test_truth_offset_from_the_gyro(d, omega):
    traj = make("figure8", duration=20.0)
    imu = simulate_imu(traj, imu_times(0.0, 20.0, 200.0), ImuNoise(), (0.004, -0.003, 0.002), (0.05, -0.03, 0.04),
                       np.random.default_rng(1))                    # a noisy, biased gyro
    r = truth_time_offset(_late_truth(traj, d, omega=omega), imu=imu)
    assert r.offset_s == pytest.approx(d, abs=0.002), r.to_dict()
    assert r.peak > 0.95 and r.signal == "gyro |omega|"


@pytest.mark.slow
def test_truth_offset_from_an_estimates_velocity():
    traj = make("figure8", duration=20.0)
    d = 0.031
    t = np.arange(0.1, 19.9, 0.02)
    s = traj.sample(t)
    rng = np.random.default_rng(3)
    est = TrajectoryEstimate("smoother", t, s.p_world_body, s.R_world_body, s.v_world + 0.02 * rng.standard_normal((t.size, 3)))
    truth = _late_truth(traj, d, omega=False, pos_noise=0.0005)
    r = truth_time_offset(Truth(truth.t, truth.p_world_body, truth.R_world_body, None, None), estimate=est)
    assert r.offset_s == pytest.approx(d, abs=0.003), r.to_dict()


def test_offset_needs_an_overlap():
    with pytest.raises(ValueError, match="too short"):
        estimate_offset(np.arange(10) * 0.1, np.arange(10.0), np.arange(10) * 0.1, np.arange(10.0), max_lag_s=0.2)


def test_tum_rows_are_written_value_by_value_as_f_writes_them_also_past_1e6():
    """The row-at-a-time format of tum_text is ``_f`` of each value (9 decimals below 1e6, the
    shortest round trip above), row for row, on rows mixing both."""
    from frontends.core.geometry import so3_exp
    from graph.outputs import exports
    rng = np.random.default_rng(3)
    n = 300
    t = np.cumsum(rng.uniform(0.01, 0.03, n))
    t[::50] += 2e6                                       # stamps past 1e6 (epoch-like seconds)
    p = rng.normal(0, 2, (n, 3))
    p[::37] *= 1e7
    R = np.array([so3_exp(w) for w in rng.normal(0, 1, (n, 3))])
    q = exports.R_to_quat_wxyz(R)
    want = "".join(" ".join(exports._f(v) for v in (tt, *pp, *qq[1:], qq[0])) + "\n" for tt, pp, qq in zip(t, p, q))
    got = exports.tum_text(t, p, R)
    assert got == want
    assert any("e+" in ln or len(ln.split()[0].split(".")[1]) != 9 for ln in got.splitlines()[::50])


def test_ov_eval_rows_are_the_value_by_value_format_with_and_without_covariances():
    from frontends.core.geometry import so3_exp
    from graph.outputs import exports
    rng = np.random.default_rng(4)
    n = 200
    t = np.cumsum(rng.uniform(0.01, 0.03, n))
    t[::40] += 3e6
    p = rng.normal(0, 1, (n, 3))
    p[::33] *= 1e7
    R = np.array([so3_exp(w) for w in rng.normal(0, 1, (n, 3))])
    C = rng.normal(0, 1e-3, (n, 9, 9))
    C = C @ np.swapaxes(C, 1, 2)
    C[::7, 0, 0] = np.nan                               # rows without a pose covariance: 8 columns
    q = exports.R_to_quat_wxyz(R)
    iu = np.triu_indices(3)
    for cov in (C, None):
        want = [exports.OV_EVAL_HEADER]
        for k in range(n):
            row = [exports._f(v) for v in (t[k], *p[k], *q[k, 1:], q[k, 0])]
            if cov is not None and np.all(np.isfinite(cov[k, :6, :6])):
                Pt = R[k] @ cov[k, 3:6, 3:6] @ R[k].T
                row += [repr(float(v)) for v in (*cov[k, :3, :3][iu], *Pt[iu])]
            want.append(" ".join(row))
        got = exports.ov_eval_text(t, p, R, cov).splitlines()
        assert got[0] == want[0] and len(got) == len(want)
        for g, w in zip(got[1:], want[1:]):              # the batched world covariance: to 1e-15
            g, w = g.split(), w.split()
            assert g[:8] == w[:8] and len(g) == len(w)
            np.testing.assert_allclose(np.array(g[8:], float), np.array(w[8:], float), rtol=1e-12, atol=1e-20)
