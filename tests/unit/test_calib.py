"""Calibration, geometry, trajectories and the Flight/Truth containers (frontends/calib.py,
geometry.py, trajectory.py, flight.py)."""
import numpy as np
import pytest

from frontends.core.calib import (
    Calibration,
    Camera,
    TagMap,
    _eval_angle,
    course_T_body_cam,
)
from frontends.core.errors import ConfigError, FlightError
from frontends.core.flight import Flight, ImuData, Tags, Truth
from frontends.core.geometry import (
    R_to_euler,
    R_to_quat_wxyz,
    euler_to_R,
    inv_T,
    make_T,
    pose_error,
    quat_wxyz_to_R,
    rotation_angle,
    so3_exp,
    so3_log,
)
from frontends.sim import trajectory as trj

C = np.cos(np.pi / 4)
K_DATA_MD = np.array([[311.0520, 0, 201.8724], [0, 311.3885, 113.6210], [0, 0, 1]])
R_BODY_CAM_DATA_MD = np.array([[C, -C, 0], [-C, -C, 0], [0, 0, -1]])
DISTORTED = dict(K=np.array([[314.18, 0, 199.5], [0, 314.5, 113.5], [0, 0, 1]]),
                 dist=[-0.4386, 0.2486, 0.00072, -0.00048, -0.0911])


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ---- parameters.txt ---------------------------------------------------------------------------


def test_parameters_txt_errors(tmp_path):
    with pytest.raises(ConfigError, match="calibration: no such file"):
        Calibration.from_parameters_txt(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("hello world\n")
    with pytest.raises(ConfigError, match="not a course parameters file"):
        Calibration.from_parameters_txt(bad)
    rowmajor = tmp_path / "rowmajor.txt"
    rowmajor.write_text("[1 0 2; 0 1 3; 0 0 1]\nXYZ = [0, 0, 0];\nYaw = pi/2;\n[0, 1, 2; 3, 4, 5]\n")
    with pytest.raises(ConfigError, match="column-major"):
        Calibration.from_parameters_txt(rowmajor)
    ok = tmp_path / "ok.txt"
    ok.write_text("[300 0 200; 0 300 120; 0 0 1]\nXYZ = [0.01, 0.02, -0.03];\nYaw = -pi/2;\n[0, 2; 1, 3]\n")
    cal = Calibration.from_parameters_txt(ok)
    assert (cal.tagmap.rows, cal.tagmap.cols) == (2, 2)
    np.testing.assert_allclose(cal.T_body_cam, course_T_body_cam([0.01, 0.02, -0.03], -np.pi / 2))


@pytest.mark.parametrize("expr,value", [("pi/4", np.pi / 4), ("-pi/2", -np.pi / 2), ("3*pi/4", 0.75 * np.pi),
                                        ("0.785", 0.785), ("pi", np.pi), ("-0.5", -0.5)])
def test_eval_angle(expr, value):
    assert _eval_angle(expr) == pytest.approx(value)


@pytest.mark.parametrize("expr", ["", "-", "import os", "pi/", "2**8"])
def test_eval_angle_rejects(expr):
    with pytest.raises(ValueError):
        _eval_angle(expr)


# ---- the mat -------------------------------------------------------------------------------
def test_tagmap_corners_follow_data_md():
    tm = TagMap()
    assert tm.n_tags == 108
    s = 0.152
    for tag_id in range(108):
        col, row = divmod(tag_id, 12)                        # id = 12 col + row
        x0 = row * 0.304
        y0 = col * 0.304 + (0.026 if col >= 3 else 0) + (0.026 if col >= 6 else 0)
        c = tm.corners_world([tag_id])[0]
        np.testing.assert_allclose(c[4, :2], [x0, y0], atol=1e-12)            # p4 top-left
        np.testing.assert_allclose(c[3, :2], [x0, y0 + s], atol=1e-12)        # p3 top-right
        np.testing.assert_allclose(c[1, :2], [x0 + s, y0], atol=1e-12)        # p1 bottom-left
        np.testing.assert_allclose(c[2, :2], [x0 + s, y0 + s], atol=1e-12)    # p2 bottom-right
        np.testing.assert_allclose(c[0, :2], [x0 + s / 2, y0 + s / 2], atol=1e-12)
        np.testing.assert_allclose(c[:, 2], 0.0)
    # the wider gaps: between columns 3-4 and 6-7 (1-based) the edge-to-edge distance is 0.178
    c = tm.corners_world(np.arange(108))
    y_left = c[::12, 4, 1]
    np.testing.assert_allclose(np.diff(y_left), [0.304, 0.304, 0.330, 0.304, 0.304, 0.330, 0.304, 0.304])
    assert tm.extent == pytest.approx((11 * 0.304 + s, 8 * 0.304 + 0.052 + s))
    assert tm.contains([0, 107]).all() and not tm.contains([-1, 108]).any()
    with pytest.raises(KeyError):
        tm.corners_world([108])


def test_tagmap_custom_layout_and_errors():
    tm = TagMap(rows=2, cols=3, tag_size=0.1, spacing=0.05, col_gaps=(), first_id=10)
    c = tm.corners_world([10, 11, 12, 15])
    np.testing.assert_allclose(c[:, 4, :2], [[0, 0], [0.15, 0], [0, 0.15], [0.15, 0.3]], atol=1e-12)
    with pytest.raises(KeyError):
        tm.corners_world([0])
    with pytest.raises(ConfigError):
        TagMap(rows=0)


# ---- camera ------------------------------------------------------------------------------
def test_camera_pinhole_projection_and_back():
    cam = Camera()
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-0.5, 0.5, 50), rng.uniform(-0.3, 0.3, 50), rng.uniform(0.5, 2, 50)])
    px = cam.project(p)
    np.testing.assert_allclose(px[:, 0], K_DATA_MD[0, 0] * p[:, 0] / p[:, 2] + K_DATA_MD[0, 2])
    np.testing.assert_allclose(px[:, 1], K_DATA_MD[1, 1] * p[:, 1] / p[:, 2] + K_DATA_MD[1, 2])
    np.testing.assert_allclose(cam.normalize(px), p[:, :2] / p[:, 2:], atol=1e-12)
    assert cam.in_image([[0, 0], [375, 239]]).all()
    assert not cam.in_image([[-0.1, 5], [376, 5], [5, 239.5]]).any()
    assert not cam.in_image([[1, 1]], margin_px=2).any()


def test_camera_distortion_round_trip():
    cam = Camera(**DISTORTED)
    # inside the part of the image where the course's distortion polynomial is invertible
    u, v = np.meshgrid(np.linspace(40, 335, 15), np.linspace(25, 215, 9))
    px = np.column_stack([u.ravel(), v.ravel()])
    np.testing.assert_allclose(cam.distort_normalized(cam.normalize(px)), px, atol=1e-3)
    # distortion moves off-centre points (barrel: towards the centre)
    xy = np.array([[0.5, 0.3]])
    d = cam.distort_normalized(xy)[0] - cam.K[:2, 2]
    ideal = cam.K[:2, :2] @ xy[0]
    assert np.linalg.norm(d) < np.linalg.norm(ideal)


# ---- geometry -------------------------------------------------------------------------------
def test_euler_conventions():
    r, p, y = 0.3, -0.2, 1.1
    np.testing.assert_allclose(euler_to_R([r, p, y]), Rz(y) @ Ry(p) @ Rx(r), atol=1e-12)
    np.testing.assert_allclose(euler_to_R([r, p, y], "ZXY"), Rz(y) @ Rx(r) @ Ry(p), atol=1e-12)
    rng = np.random.default_rng(1)
    rpy = rng.uniform([-1, -1.2, -3], [1, 1.2, 3], (100, 3))
    for conv in ("ZYX", "ZXY"):
        np.testing.assert_allclose(R_to_euler(euler_to_R(rpy, conv), conv), rpy, atol=1e-9)


def test_rotation_helpers():
    rng = np.random.default_rng(2)
    w = rng.normal(size=(20, 3))
    w *= (rng.uniform(0.1, 3.0, 20) / np.linalg.norm(w, axis=1))[:, None]
    R = so3_exp(w)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-9)
    q = R_to_quat_wxyz(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quat_wxyz_to_R(q), R, atol=1e-12)
    np.testing.assert_allclose(rotation_angle(R, np.eye(3)), np.linalg.norm(w, axis=1), atol=1e-9)
    T = make_T(R, rng.normal(size=(20, 3)))
    np.testing.assert_allclose(T @ inv_T(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)


def test_pose_error_is_the_right_perturbation():
    rng = np.random.default_rng(3)
    T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    xi = np.array([0.01, -0.02, 0.015, 0.03, 0.01, -0.02])
    # T_true = T_est * Exp(xi) with a small xi: the error recovers xi to first order
    dT = make_T(so3_exp(xi[:3]), xi[3:])
    err = pose_error(T, T @ dT)
    np.testing.assert_allclose(err, xi, atol=1e-3)
    np.testing.assert_allclose(pose_error(T, T), 0, atol=1e-12)


# ---- trajectories --------------------------------------------------------------------------
PRESET_ARGS = {"hover": {}, "figure8": {}, "lawnmower": {}, "fast_yaw": {}}


@pytest.mark.parametrize("name", sorted(trj.PRESETS))
def test_trajectory_derivatives_are_consistent(name):
    tr = trj.make(name)
    t = np.linspace(0.3, tr.duration - 0.3, 40)
    h = 1e-4
    s, sm, sp = tr.sample(t), tr.sample(t - h), tr.sample(t + h)
    np.testing.assert_allclose(s.v_world, (sp.p_world_body - sm.p_world_body) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(s.a_world, (sp.v_world - sm.v_world) / (2 * h), atol=1e-5)
    omega_fd = so3_log(np.einsum("nji,njk->nik", sm.R_world_body, sp.R_world_body)) / (2 * h)
    np.testing.assert_allclose(s.omega_body, omega_fd, atol=1e-5)
    f_world = s.a_world + [0, 0, tr.gravity]
    np.testing.assert_allclose(s.accel_body, np.einsum("nji,nj->ni", s.R_world_body, f_world), atol=1e-12)
    # a quadrotor: thrust along body z, so the specific force has no body x/y component
    np.testing.assert_allclose(s.accel_body[:, :2], 0, atol=1e-9)
    R = s.R_world_body
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # over the mat, at a sensible height
    assert np.all((s.p_world_body[:, 2] > 0.3) & (s.p_world_body[:, 2] < 2.5))
    x_max, y_max = TagMap().extent
    assert np.all((s.p_world_body[:, 0] > 0) & (s.p_world_body[:, 0] < x_max))
    assert np.all((s.p_world_body[:, 1] > 0) & (s.p_world_body[:, 1] < y_max))


@pytest.mark.parametrize("name", sorted(trj.PRESETS))
def test_trajectory_body_rate_is_continuous(name):
    """No steps in the body rate (a gyro would see them), e.g. where a start-up blend ends."""
    tr = trj.make(name)
    t = np.arange(0.0, min(tr.duration, 8.0), 1e-3)
    w = tr.sample(t).omega_body
    assert np.max(np.abs(np.diff(w, axis=0))) < 0.01       # rad/s per ms: < 10 rad/s²


@pytest.mark.parametrize("name", ["figure8", "lawnmower"])
def test_moving_trajectories_start_from_rest(name):
    s = trj.make(name).sample([0.0])
    assert np.linalg.norm(s.v_world) < 0.05
    assert np.abs(s.accel_body[0, 2] - 9.81) < 0.2


@pytest.mark.slow
def test_replay_recovers_a_recorded_trajectory(tmp_path):
    src = trj.figure_eight(duration=12.0)
    t = np.arange(0, 12.0, 0.02)
    s = src.sample(t)
    rng = np.random.default_rng(4)
    rows = np.column_stack([t, s.p_world_body + 0.0005 * rng.normal(size=(t.size, 3)),
                            R_to_euler(s.R_world_body) + 0.0005 * rng.normal(size=(t.size, 3))])
    rows = np.vstack([rows[:300], rows[300:301], rows[300:]])   # a duplicated row is tolerated
    f = tmp_path / "rec.txt"
    np.savetxt(f, rows, header="t x y z roll pitch yaw")
    rep = trj.replay(f)
    assert rep.duration == pytest.approx(t[-1])
    tt = np.linspace(1, 11, 50)
    a, b = rep.sample(tt), src.sample(tt)
    np.testing.assert_allclose(a.p_world_body, b.p_world_body, atol=2e-3)
    np.testing.assert_allclose(a.v_world, b.v_world, atol=0.03)
    assert np.max(np.linalg.norm(a.a_world - b.a_world, axis=1)) < 0.5
    assert np.max(rotation_angle(a.R_world_body, b.R_world_body)) < 2e-3
    w_err = np.linalg.norm(a.omega_body - b.omega_body, axis=1)
    print("replay omega error rms", np.sqrt(np.mean(w_err**2)), "max", w_err.max(), "signal rms", np.sqrt(np.mean(np.sum(b.omega_body**2, 1))))
    assert np.sqrt(np.mean(w_err**2)) < 0.05 and w_err.max() < 0.2


def test_replay_errors(tmp_path):
    f = tmp_path / "short.txt"
    np.savetxt(f, np.zeros((3, 7)))
    with pytest.raises(FlightError, match="7 columns"):
        trj.replay(f)
    g = tmp_path / "nan.txt"
    a = np.tile(np.arange(10.0)[:, None], (1, 7))
    a[4, 2] = np.nan
    np.savetxt(g, a)
    with pytest.raises(FlightError, match="row 4"):
        trj.replay(g)
    with pytest.raises(FlightError, match="cannot read"):
        trj.replay(tmp_path / "nope.txt")
    with pytest.raises(FlightError, match="unknown preset"):
        trj.make("loop")


# ---- Truth and Flight ----------------------------------------------------------------------
def test_truth_at_interpolates():
    t = np.array([0.0, 1.0, 2.0])
    p = np.array([[0, 0, 0], [1, 2, 3], [2, 4, 6.0]])
    R = so3_exp(np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]]))
    v = np.ones((3, 3))
    tr = Truth(t, p, R, v_world=v, omega=None)
    q = tr.at([0.5, 1.25, -0.1, 2.1, 2.0])
    np.testing.assert_allclose(q.p_world_body[:2], [[0.5, 1, 1.5], [1.25, 2.5, 3.75]])
    np.testing.assert_allclose(so3_log(q.R_world_body[:2]), [[0, 0, 0.5], [0, 0, 1.25]], atol=1e-12)
    assert np.all(np.isnan(q.p_world_body[2:4])) and np.all(np.isnan(q.R_world_body[2:4]))
    assert np.all(np.isnan(q.v_world[2:4])) and q.omega is None
    np.testing.assert_allclose(q.p_world_body[4], p[2])
    one = Truth(t[:1], p[:1], R[:1]).at([0.0, 0.5])
    np.testing.assert_allclose(one.p_world_body[0], 0)
    assert np.isnan(one.p_world_body[1]).all()


def _tiny_flight(n=6):
    t = np.arange(n) * 0.02
    tags = [Tags(np.arange(k % 3), np.full((k % 3, 5, 2), float(k))) for k in range(n)]
    return Flight("tiny", t, tags, imu=ImuData(t, np.zeros((n, 3)), np.tile([0, 0, 9.81], (n, 1))),
                  skipped=[(2, "not ready")], meta={"per": np.arange(n), "lst": list(range(n)),
                                                     "packet_arrays": ["per", "lst"], "other": np.arange(3)})


def test_flight_subset_keeps_per_packet_meta_aligned():
    f = _tiny_flight()
    g = f.slice_time(0.03, 0.09)
    np.testing.assert_array_equal(g.t, f.t[2:5])
    assert [len(x) for x in g.tags] == [2, 0, 1]
    np.testing.assert_array_equal(g.meta["per"], [2, 3, 4])
    assert g.meta["lst"] == [2, 3, 4]
    np.testing.assert_array_equal(g.meta["other"], np.arange(3))   # not per packet: untouched
    assert f.meta["lst"] == list(range(6))                          # the original is not changed


def test_flight_summary():
    f = _tiny_flight()
    s = f.summary()
    assert s["packets"] == 6 and s["duration_s"] == pytest.approx(0.1)
    assert s["frames_with_tags"] == 4
    assert s["longest_gap_without_tags_s"] == pytest.approx(0.04)
    assert s["skipped_reasons"] == {"not ready": 1}
    assert "skipped 1 packets (not ready: 1)" in f.summary_text()
