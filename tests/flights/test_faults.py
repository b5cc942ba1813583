"""Faults in flight: both estimators keep running, their errors stay bounded and recover.

Every scenario runs the EKF, the online smoother (iSAM2, causal) and the offline smoother
through ``graph.runner.run`` -- the runner of ``tagsmooth run`` -- on a simulated figure eight.
Measurement-level frames (``frontends.sim.frames``) where images are not needed; a course log
written by ``simulate`` and read back (``read_flight`` -> frontends) for the wrong-id and
duplicated-packet cases. The bounds were set from measured errors (printed with ``-s``; the
numbers are in each docstring, in cm, cm/s, deg) with a margin of about 1.5-2x.
"""
from dataclasses import replace

import numpy as np
import pytest
import scipy.io

from frontends.core.geometry import rotation_angle
from frontends.core.measurements import ImuSamples
from frontends.logs import read_flight
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import studentdata_dict, write_studentdata
from graph.config import Config
from graph.runner import run

pytestmark = pytest.mark.slow      # each scenario runs the estimators over a 10-13 s flight (0.5-3 s each here)

ESTIMATORS = ["ekf", "smoother_online", "smoother"]


def _run_frames(sim, frames):
    return run(sim.flight(), Config(), estimators=ESTIMATORS, frames=frames)


def _errors(res, t, truth):
    """name -> (t, position error m, rotation error deg, velocity error m/s), NaN where no estimate."""
    out = {}
    for name, est in res.estimates.items():
        sel = np.searchsorted(truth.t, est.t)            # truth rows of the estimate's frames
        assert np.allclose(truth.t[sel], est.t)
        dp = np.linalg.norm(est.p_world_body - truth.p_world_body[sel], axis=1)
        dr = np.degrees(rotation_angle(est.R_world_body, truth.R_world_body[sel]))
        dv = np.linalg.norm(est.v_world - truth.v_world[sel], axis=1)
        out[name] = (est.t, dp, dr, dv)
    return out


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def _window(e, a, b):
    t, dp, dr, dv = e
    m = (t >= a) & (t < b)
    return {"pos_rmse": 100 * _rms(dp[m]), "pos_max": 100 * np.max(dp[m]), "rot_max": float(np.max(dr[m])),
            "vel_rmse": 100 * _rms(dv[m]), "vel_max": 100 * np.max(dv[m])}


def _show(label, errs, windows):
    print(f"\n{label}")
    for name, e in errs.items():
        print(f"  {name:16s} " + " | ".join(
            f"[{a:g},{b:g}) " + " ".join(f"{k} {v:.2f}" for k, v in _window(e, a, b).items()) for a, b in windows))


def _all_valid(res):
    """Every estimator has an estimate at every frame (the raw vision one may lack some)."""
    for name, est in res.estimates.items():
        if name != "vision":
            assert est.valid.all(), (name, np.flatnonzero(~est.valid)[:5])


def _check(errs, a, b, bounds):
    """bounds: name -> {metric: upper bound} in the window [a, b)."""
    for name, bb in bounds.items():
        w = _window(errs[name], a, b)
        for k, hi in bb.items():
            assert w[k] < hi, (name, (a, b), k, w[k], hi)


# ---- measurement level --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fig8():
    return simulate_frames(tr.figure_eight(duration=10.0), seed=11)


def test_thirty_percent_of_frames_dropped(fig8):
    """30 % of the camera frames lost at random (their IMU samples go with the next frame).
    Measured (pos RMSE / max cm, vel RMSE cm/s): EKF 0.61 / 1.66, 2.24; online smoother
    0.60 / 1.65, 2.23; offline smoother 0.31 / 0.70, 1.01 (clean flight: 0.50 / 1.82, 2.02 and
    0.26 / 0.63, 1.05). Bounds: 1.0 / 3.0, 4.0 (causal) and 0.6 / 1.5, 2.0 (offline)."""
    sim = simulate_frames(tr.figure_eight(duration=10.0), seed=11, drop_frame=0.3)
    assert 0.6 < len(sim) / len(fig8) < 0.8
    res = _run_frames(sim, sim.frames)
    _all_valid(res)
    errs = _errors(res, sim.t, sim.truth)
    _show("30 % frames dropped", errs, [(0, 10)])
    causal = {"pos_rmse": 1.0, "pos_max": 3.0, "vel_rmse": 4.0, "rot_max": 3.0}
    _check(errs, 0, 10, {"ekf": causal, "smoother_online": causal,
                         "smoother": {"pos_rmse": 0.6, "pos_max": 1.5, "vel_rmse": 2.0, "rot_max": 0.6}})


def test_five_seconds_off_the_mat():
    """No tag pose from 3 s to 8 s (off the mat; IMU and flow twists go on). Measured: worst
    position error in [3, 9) s EKF 2.86, online 2.66, offline 1.50 cm; after 9 s RMSE 0.48 /
    0.48 / 0.31 cm (max 0.91 / 0.90 / 0.54), as before the gap. Bounds: 5 / 5 / 3 cm in the
    gap, after it RMSE 1.0 / 1.0 / 0.6 cm, max 2.0 / 2.0 / 1.2 cm; no frame without an estimate,
    and the online position covariance grows in the gap and shrinks back."""
    sim = simulate_frames(tr.figure_eight(duration=12.0), seed=11, drop_tagpose=[(3.0, 8.0)])
    assert not any(f.tag_pose for f in sim.frames if 3.0 <= f.t < 8.0)
    res = _run_frames(sim, sim.frames)
    _all_valid(res)
    errs = _errors(res, sim.t, sim.truth)
    _show("5 s off the mat", errs, [(0, 3), (3, 9), (9, 12)])
    _check(errs, 3, 9, {"ekf": {"pos_max": 5.0}, "smoother_online": {"pos_max": 5.0}, "smoother": {"pos_max": 3.0}})
    _check(errs, 9, 12, {"ekf": {"pos_rmse": 1.0, "pos_max": 2.0, "vel_rmse": 4.0},
                         "smoother_online": {"pos_rmse": 1.0, "pos_max": 2.0, "vel_rmse": 4.0},
                         "smoother": {"pos_rmse": 0.6, "pos_max": 1.2, "vel_rmse": 2.0}})
    for name in ("ekf", "smoother_online"):
        est = res.estimates[name]
        sig = np.sqrt(np.einsum("nii->n", est.cov[:, 3:6, 3:6]))
        at = lambda t: sig[np.searchsorted(est.t, t)]
        assert at(7.9) > 3 * at(2.9) and at(9.0) < 0.5 * at(7.9), (name, at(2.9), at(7.9), at(9.0))


def test_one_second_imu_gap(fig8):
    """No IMU samples for the frames of [4, 5) s. Measured in [4, 6): worst position 0.94 /
    0.98 / 0.74 cm, worst velocity 8.2 / 8.3 / 2.2 cm/s (EKF / online / offline); after 6 s
    RMSE 0.47 / 0.47 / 0.22 cm and 2.3 / 2.3 / 1.0 cm/s (clean: 0.48 / 0.47 / 0.22 cm).
    Bounds: 2 cm and 15 / 15 / 5 cm/s in the gap; after it 1.0 / 1.0 / 0.5 cm and
    4 / 4 / 2 cm/s; both online estimators count every frame without IMU as a gap."""
    frames = [replace(f, imu=None if 4.0 <= f.t < 5.0 else f.imu)
              for f in fig8.frames]
    res = _run_frames(fig8, frames)
    _all_valid(res)
    errs = _errors(res, fig8.t, fig8.truth)
    _show("1 s IMU gap", errs, [(0, 4), (4, 6), (6, 10)])
    _check(errs, 4, 6, {"ekf": {"pos_max": 2.0, "vel_max": 15.0}, "smoother_online": {"pos_max": 2.0, "vel_max": 15.0},
                        "smoother": {"pos_max": 2.0, "vel_max": 5.0}})
    after = {"pos_rmse": 1.0, "vel_rmse": 4.0}
    _check(errs, 6, 10, {"ekf": after, "smoother_online": after, "smoother": {"pos_rmse": 0.5, "vel_rmse": 2.0}})
    n_gap = sum(1 for f in frames if 4.0 <= f.t < 5.0)
    for name in ("ekf", "smoother_online"):                  # each frame without IMU is noticed
        assert res.stats[name]["imu_gaps"] == n_gap, (name, res.stats[name]["imu_gaps"], n_gap)


def test_sudden_bias_jump():
    """At 4 s the gyro bias jumps by (0.02, -0.02, 0.01) rad/s and the accelerometer bias by
    (0.2, -0.15, 0.1) m/s² (the model's bias walk would take hours to get there). Measured
    (velocity RMSE cm/s in [0, 4) / [4, 7) / [10, 13)): EKF 2.39 / 4.74 / 2.06, online 2.38 /
    4.82 / 2.08, offline 1.15 / 1.00 / 1.05; worst position in [4, 7) 1.42 / 1.41 / 0.46 cm;
    accelerometer bias estimate 0.28 m/s² from the new bias before the jump, 0.06 at 13 s.
    Bounds: 3 cm and 8 cm/s (causal), 1 cm and 2 cm/s (offline) in [4, 7); recovered in
    [10, 13): at most 1.5x the velocity RMSE before the jump, position RMSE below 1 cm; the
    accelerometer bias estimate ends at less than half its distance before the jump."""
    sim = simulate_frames(tr.figure_eight(duration=13.0), seed=11)
    dg, da = np.array([0.02, -0.02, 0.01]), np.array([0.2, -0.15, 0.1])

    def jump(f):
        if f.imu is None or f.t < 4.0:
            return f
        m = f.imu
        return replace(f, imu=ImuSamples(m.t0, m.t1, m.t, m.gyro + dg, m.accel + da))

    res = _run_frames(sim, [jump(f) for f in sim.frames])
    _all_valid(res)
    errs = _errors(res, sim.t, sim.truth)
    _show("bias jump at 4 s", errs, [(0, 4), (4, 7), (10, 13)])
    _check(errs, 4, 7, {"ekf": {"pos_max": 3.0, "vel_rmse": 8.0}, "smoother_online": {"pos_max": 3.0, "vel_rmse": 8.0},
                        "smoother": {"pos_max": 1.0, "vel_rmse": 2.0}})
    for name, e in errs.items():
        before, late = _window(e, 0, 4), _window(e, 10, 13)
        assert late["vel_rmse"] < 1.5 * before["vel_rmse"] and late["pos_rmse"] < 1.0, (name, before, late)
    new_bias = sim.bias[-1, 3:] + da
    for name in ("ekf", "smoother_online"):
        b = res.estimates[name].bias
        k4 = np.searchsorted(sim.t, 3.95)
        print(f"  {name} accel bias: before {b[k4, 3:].round(3)}, end {b[-1, 3:].round(3)}, true after {new_bias.round(3)}")
        assert np.linalg.norm(b[-1, 3:] - new_bias) < 0.5 * np.linalg.norm(b[k4, 3:] - new_bias)


def test_duplicated_frame_is_survived(fig8):
    """One frame fed twice (same time stamp, dt = 0): nothing escapes, and the errors are those
    of the clean flight (offline RMSE within 5 %, causal within 10 %)."""
    clean = _errors(_run_frames(fig8, fig8.frames), fig8.t, fig8.truth)
    frames = list(fig8.frames)
    frames.insert(201, frames[200])
    res = _run_frames(fig8, frames)
    t = np.array([f.t for f in frames])
    keep = np.r_[True, np.diff(t) > 0]                      # compare on the clean frame set
    for name, (tt, dp, dr, dv) in _errors(res, fig8.t, fig8.truth).items():
        assert np.all(np.isfinite(dp)), name
        a, b = _rms(dp[keep]), _rms(clean[name][1])
        print(f"  {name}: pos RMSE {100 * a:.3f} cm (clean {100 * b:.3f})")
        assert a < (1.05 if name == "smoother" else 1.10) * b + 1e-4, (name, a, b)


# ---- through the readers and the frontends ---------------------------------------------------------
@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A 10 s course log (corners given, no images) with 5 % wrong tag ids, and its clean twin."""
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for name, rate in (("clean", 0.0), ("wrong", 0.05)):
        fl = simulate(tr.figure_eight(duration=10.0), opts=SimOptions(images=False, wrong_id_rate=rate, seed=5))
        write_studentdata(fl, d / f"{name}.mat")
        out[name] = (fl, d / f"{name}.mat")
    out["dir"] = d
    return out


@pytest.fixture(scope="module")
def clean_run(logs):
    fl = read_flight(logs["clean"][1])
    return fl, run(fl, Config(), estimators=["vision", *ESTIMATORS])


def _truth_errors(res, flight):
    tr_ = flight.truth_at_packets()
    return {n: np.linalg.norm(e.p_world_body - tr_.p_world_body, axis=1) for n, e in res.estimates.items()}


def test_five_percent_wrong_tag_ids(logs, clean_run):
    """5 % of the detected tags carry a valid id of a tag not in view (127 in 116 of 489
    frames). Measured: 124 rejected by the tag-pose consensus, 1 frame left without a pose;
    position RMSE / max (cm): vision 0.92 / 3.52 (clean 0.85 / 2.50), EKF 0.31 / 1.00 (0.30 /
    1.01), online 0.32 / 1.02 (0.31 / 1.03), offline 0.18 / 0.57 (0.17 / 0.56). Bounds: >= 90 %
    rejected, <= 1 % frames without a pose, estimator RMSE <= 1.3x clean + 1 mm, max < 2 cm
    (vision < 6 cm)."""
    sim, path = logs["wrong"]
    n_wrong = sum(int(m.sum()) for m in sim.meta["wrong_id_mask"])
    fl = read_flight(path)
    res = run(fl, Config(), estimators=["vision", *ESTIMATORS])
    rejected = sum(f.tag_pose.n_rejected for f in res.frames if f.tag_pose is not None)
    no_pose = sum(f.tag_pose is None for f in res.frames)
    print(f"\nwrong ids {n_wrong}, rejected {rejected}, frames without pose {no_pose}/{len(res.frames)}")
    assert n_wrong > 50 and rejected >= 0.9 * n_wrong and no_pose <= 0.01 * len(res.frames)
    _all_valid(res)
    got, ref = _truth_errors(res, fl), _truth_errors(clean_run[1], clean_run[0])
    for name in got:
        a, b = got[name], ref[name]
        print(f"  {name:16s} pos RMSE {100 * _rms(a[np.isfinite(a)]):.2f} max {100 * np.nanmax(a):.2f} cm "
              f"(clean {100 * _rms(b):.2f} / {100 * np.max(b):.2f})")
        assert np.nanmax(a) < (0.06 if name == "vision" else 0.02), name
        if name != "vision":
            assert _rms(a) <= 1.3 * _rms(b) + 1e-3, name


def test_duplicated_packet_in_the_log(logs, clean_run):
    """A packet written twice, the copy with other content (its IMU sample and corners
    disturbed): the reader keeps the first, skips the copy ('duplicate time stamp', counted),
    and every estimate is exactly that of the clean log."""
    fl, path = logs["clean"]
    d = studentdata_dict(fl)
    k = 150
    dup = d["data"][:, k:k + 1].copy()
    dup["acc"][0, 0] = dup["acc"][0, 0] + 3.0
    dup["p1"][0, 0] = dup["p1"][0, 0] + 25.0
    d["data"] = np.concatenate([d["data"][:, :k + 1], dup, d["data"][:, k + 1:]], axis=1)
    p = logs["dir"] / "dup.mat"
    scipy.io.savemat(p, d)
    got = read_flight(p)
    assert got.skipped == [(k + 1, "duplicate time stamp")] and got.summary()["skipped_reasons"] == {"duplicate time stamp": 1}
    res = run(got, Config(), estimators=["vision", *ESTIMATORS])
    ref = clean_run[1]
    for name, est in res.estimates.items():
        np.testing.assert_array_equal(est.t, ref.estimates[name].t)
        np.testing.assert_allclose(est.p_world_body, ref.estimates[name].p_world_body, atol=1e-9, err_msg=name)
