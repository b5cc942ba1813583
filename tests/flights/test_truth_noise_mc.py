"""A truth as a motion-capture system gives it -- its frame offset from the mat's by the real
flight's (-7, -19, 8) mm / 0.45 deg, and 0.5 mm / 0.1 deg of white noise -- against the offline
smoother on Monte Carlo flights (measurement level, every measurement drawn from the covariance it
carries): the SE(3) alignment recovers the offset, and the NEES with the truth's noise, aligned,
lies inside its chi2 interval, where the NEES on P alone and the unaligned one do not."""
import numpy as np
import pytest

from frontends.core.flight import Truth
from frontends.core.geometry import make_T, so3_exp, so3_log
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from frontends.sim.truth_errors import offset_noisy_truth
from graph.config import Config
from graph.estimators.smoother.offline import smooth_offline
from graph.evaluation.against_truth import evaluate_against_truth
from graph.evaluation.align import alignment_errors
from graph.evaluation.errors import errors
from graph.evaluation.truthnoise import TruthSettings, nees_verdict, nees_with_truth_noise

pytestmark = pytest.mark.slow

T_OFFSET = make_T(so3_exp(np.radians([0.2, -0.3, 0.25])), [-0.007, -0.019, 0.008])
SIG_P, SIG_R = 0.0005, float(np.radians(0.1))
N_FLIGHTS, DURATION = 8, 12.0


@pytest.fixture(scope="module")
def monte_carlo():
    cfg = Config()
    out = {"offset": [], "aligned": [], "unaligned": [], "p_only": [], "exact": []}
    for m in range(N_FLIGHTS):
        # a 2 mm / 0.11 deg tag pose: the smoother's errors (~0.5 mm) are the size of the truth's noise
        sim = simulate_frames(tr.make("lawnmower", duration=DURATION), seed=3000 + m, tagpose_sigma=(0.002, 0.002),
                              bias0_sigma=(cfg.prior.gyro_bias_sigma, cfg.prior.accel_bias_sigma))
        est = smooth_offline(sim.frames, cfg)
        s = sim.truth
        exact = Truth(s.t, s.p_world_body, s.R_world_body, s.v_world, s.omega_body)
        truth = offset_noisy_truth(exact, T_OFFSET, SIG_P, SIG_R, seed=m)
        A, aligned = alignment_errors(est, truth)
        if m == 0:      # what metrics.json says of it is the same alignment
            per, top = evaluate_against_truth({"smoother": est}, truth, sim.flight(),
                                              TruthSettings(position_sigma=SIG_P, rotation_sigma=SIG_R))
            np.testing.assert_allclose(top["alignment"]["T_truth_est"], A.T_truth_est, atol=1e-12)
        T = A.T_truth_est
        out["offset"].append((np.linalg.norm(T[:3, 3] - T_OFFSET[:3, 3]),
                              np.degrees(np.linalg.norm(so3_log(T[:3, :3].T @ T_OFFSET[:3, :3])))))
        # NEES samples 1 s apart after the first 2 s (nearly independent, as tests/flights/test_consistency.py)
        k = np.flatnonzero((s.t >= 2.0) & (np.floor(s.t) != np.floor(np.r_[-1.0, s.t[:-1]])))
        out["aligned"] += list(nees_with_truth_noise(aligned, truth, SIG_R, SIG_P)["nees_pose"][k])
        out["unaligned"] += list(nees_with_truth_noise(est, truth, SIG_R, SIG_P)["nees_pose"][k])
        out["p_only"] += list(errors(aligned, truth).nees_pose[k])
        out["exact"] += list(errors(est, exact).nees_pose[k])
    return out


def test_alignment_recovers_the_mat_to_truth_offset(monte_carlo):
    off = np.array(monte_carlo["offset"])
    print(f"alignment error over {N_FLIGHTS} flights: worst {1e3 * off[:, 0].max():.2f} mm, {off[:, 1].max():.4f} deg")
    assert np.all(off[:, 0] <= 0.001), off          # <= 1 mm on every flight
    assert np.all(off[:, 1] <= 0.02), off           # <= 0.02 deg


def test_nees_with_the_truths_noise_lies_in_its_chi2_interval(monte_carlo):
    v = {k: nees_verdict(monte_carlo[k], 6) for k in ("aligned", "unaligned", "p_only", "exact")}
    for k, r in v.items():
        print(f"pose NEES {k}: {r['mean']:.2f} over {r['frames']} samples, interval {r['interval'][0]:.2f}-"
              f"{r['interval'][1]:.2f}: {r['verdict']}")
    assert v["exact"]["verdict"] == "consistent", v["exact"]           # the estimator itself is consistent
    assert v["aligned"]["verdict"] == "consistent", v["aligned"]       # P + R_truth after the alignment
    assert v["p_only"]["verdict"] == "overconfident" and v["p_only"]["mean"] > 20, v["p_only"]
    assert v["unaligned"]["verdict"] == "overconfident", v["unaligned"]   # the offset is not noise
