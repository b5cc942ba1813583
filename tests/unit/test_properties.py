"""Property-based tests (hypothesis) of the readers and the frontends, and the safe-by-construction
checks.

- random valid flights round-trip: ``save_flight``/``load_flight`` exactly, ``write_studentdata``/
  ``read_flight`` (file quirks included) to the last bit or to the unit conversion;
- random corruptions (byte flips and truncations of a valid .mat or .npz, field deletions and
  odd values in the studentdata dict) are rejected with a one-line ``FlightError`` or read into a
  flight that keeps its invariants -- never another exception;
- tag pose from exact corners of random views reproduces the pose; random garbage detections
  give a pose or a reason, never an exception; so does the IMU stream on random samples;
- no pickle, no network module in the package; a MAT header claiming a huge array is refused
  before anything is allocated.
"""
import io
import re
import struct
import tempfile
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from frontends.core.calib import Calibration
from frontends.core.errors import FlightError
from frontends.core.flight import Flight, ImuData, Tags, Truth
from frontends.core.geometry import euler_to_R, make_T, rotation_angle
from frontends.core.measurements import Skip
from frontends.imu import ImuStream
from frontends.logs import read_flight
from frontends.logs.npz import load_flight, save_flight
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import studentdata_dict, write_studentdata
from frontends.sim.trajectory import figure_eight
from frontends.tags.pose import estimate_tag_pose
from tests.conftest import ROOT
from tests.unit.same_flight import assert_same_packets

CALIB = Calibration.default()
W, H = CALIB.camera.width_px, CALIB.camera.height_px
N_TAGS = CALIB.tagmap.n_tags

FAST = settings(max_examples=40, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _one_line(e: FlightError) -> str:
    msg = str(e)
    assert msg and "\n" not in msg, msg
    assert e.__suppress_context__ or e.__context__ is None      # no chained traceback for the CLI
    return msg


# ---- random valid flights ----------------------------------------------------------------------------
finite = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def flights(draw, images=True):
    n = draw(st.integers(1, 6))
    t0 = draw(finite(-50.0, 5000.0))
    # packet periods of one log (10-100 Hz with jitter): wilder gaps are time glitches, which the
    # readers drop on purpose (frontends.logs.checks.packet_order, tested on its own)
    gaps = draw(st.lists(finite(0.01, 0.06), min_size=n - 1, max_size=n - 1))
    t = t0 + np.concatenate([[0.0], np.cumsum(gaps)])
    assume(np.all(np.diff(t) > 0))
    tags = []
    for _ in range(n):
        k = draw(st.integers(0, 3))
        ids = np.array(draw(st.lists(st.integers(0, N_TAGS - 1), min_size=k, max_size=k, unique=True)), dtype=int)
        u = np.array(draw(st.lists(finite(0.0, W - 1), min_size=5 * k, max_size=5 * k)))
        v = np.array(draw(st.lists(finite(0.0, H - 1), min_size=5 * k, max_size=5 * k)))
        tags.append(Tags(ids, np.stack([u, v], axis=-1).reshape(k, 5, 2)))
    arr = lambda lo, hi: np.array(draw(st.lists(finite(lo, hi), min_size=3 * n, max_size=3 * n))).reshape(n, 3)
    has_imu = draw(st.booleans())
    gyro = arr(-30, 30) if has_imu else None
    accel = (np.array([0.0, 0.0, 9.81]) + arr(-3, 3)) if has_imu else None
    rpy = arr(-3, 3) if draw(st.booleans()) else None
    ims = None
    if images and draw(st.booleans()):
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        ims = [rng.integers(0, 256, (H, W), dtype=np.uint8) if draw(st.booleans()) else None for _ in range(n)]
        assume(any(im is not None for im in ims))
    truth = None
    if draw(st.booleans()):
        m = draw(st.integers(1, 8))
        tt = draw(finite(-50.0, 5000.0)) + np.concatenate([[0.0], np.cumsum(draw(st.lists(finite(1e-3, 0.5), min_size=m - 1, max_size=m - 1)))])
        assume(np.all(np.diff(tt) > 0))
        ang = np.column_stack([np.array(draw(st.lists(finite(-1.4, 1.4), min_size=2 * m, max_size=2 * m))).reshape(m, 2),
                               np.array(draw(st.lists(finite(-3.1, 3.1), min_size=m, max_size=m)))])
        p = np.array(draw(st.lists(finite(-5, 5), min_size=3 * m, max_size=3 * m))).reshape(m, 3)
        vel = np.array(draw(st.lists(finite(-5, 5), min_size=3 * m, max_size=3 * m))).reshape(m, 3) if draw(st.booleans()) else None
        om = np.array(draw(st.lists(finite(-5, 5), min_size=3 * m, max_size=3 * m))).reshape(m, 3) if draw(st.booleans()) else None
        truth = Truth(tt, p, euler_to_R(ang), vel, om)
    n_skip = draw(st.integers(0, 2))
    skip_at = sorted(draw(st.lists(st.integers(0, n + n_skip - 1), min_size=n_skip, max_size=n_skip, unique=True)))
    imu = None if gyro is None else ImuData(t, gyro, accel)
    return Flight(name="prop", t=t, tags=tags, calib=CALIB, images=ims, imu=imu, rpy=rpy,
                  truth=truth, skipped=[(i, "not ready") for i in skip_at], meta={"format": "prop"})


def _same_flight(a: Flight, b: Flight, accel_rtol=0.0):
    assert_same_packets(a, b, accel_rtol=accel_rtol)


@pytest.mark.slow
@FAST
@given(flights())
def test_own_format_round_trips_exactly(fl):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "f.npz"
        save_flight(fl, p)
        back = load_flight(p)
        assert sorted(x.name for x in Path(d).iterdir()) == ["f.npz"]        # no temp file left
    _same_flight(fl, back)
    assert back.name == fl.name and back.meta["format"] == "prop"
    assert (back.truth is None) == (fl.truth is None)
    if fl.truth is not None:
        for k in ("t", "p_world_body", "R_world_body", "v_world", "omega"):
            x, y = getattr(fl.truth, k), getattr(back.truth, k)
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x, y)


@pytest.mark.slow
@FAST
@given(flights(), st.sampled_from(["omg", "drpy"]), st.booleans(), st.booleans())
def test_course_format_round_trips(fl, gyro_field, acc_in_g, rgb):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "studentdata.mat"
        write_studentdata(fl, p, gyro_field=gyro_field, acc_in_g=acc_in_g, rgb=rgb)
        back = read_flight(p)
    _same_flight(fl, back, accel_rtol=1e-12 if acc_in_g else 0.0)
    if fl.has_imu:
        assert back.meta["gyro_field"] == gyro_field and back.meta["accel_unit_in_file"] == ("g" if acc_in_g else "mps2")
    assert (back.truth is None) == (fl.truth is None)
    if fl.truth is not None:
        np.testing.assert_array_equal(back.truth.t, fl.truth.t)
        np.testing.assert_array_equal(back.truth.p_world_body, fl.truth.p_world_body)
        np.testing.assert_allclose(back.truth.R_world_body, fl.truth.R_world_body, atol=1e-12)   # via Euler angles
        for k in ("v_world", "omega"):
            x, y = getattr(fl.truth, k), getattr(back.truth, k)
            assert (x is None) == (y is None), k
            if x is not None:
                np.testing.assert_array_equal(x, y)


# ---- random corruptions ------------------------------------------------------------------------------
def _invariants(fl: Flight):
    """What every flight a reader returns must satisfy."""
    n = len(fl)
    assert n >= 1 and fl.t.shape == (n,) and np.all(np.isfinite(fl.t)) and np.all(np.diff(fl.t) > 0)
    assert len(fl.tags) == n
    for g in fl.tags:
        assert g.corners_px.shape == (len(g), 5, 2) and np.all(np.isfinite(g.corners_px))
        assert np.all(CALIB.tagmap.contains(g.ids))
    assert fl.rpy is None or (fl.rpy.shape == (n, 3) and np.all(np.isfinite(fl.rpy)))
    if fl.imu is not None:
        m = len(fl.imu)
        assert np.all(np.diff(fl.imu.t) > 0) and fl.imu.gyro.shape == fl.imu.accel.shape == (m, 3)
        assert np.all(np.isfinite(fl.imu.gyro)) and np.all(np.isfinite(fl.imu.accel))
    if fl.images is not None:
        assert len(fl.images) == n and all(im is None or (im.shape == (H, W) and im.dtype == np.uint8) for im in fl.images)
    if fl.truth is not None:
        assert np.all(np.diff(fl.truth.t) > 0) and np.all(np.isfinite(fl.truth.p_world_body))


def _read_or_reject(path, reader=read_flight):
    """A clean FlightError (one line, naming the file) or a flight that keeps its invariants."""
    try:
        fl = reader(path)
    except FlightError as e:
        assert str(path) in _one_line(e)
        return None
    _invariants(fl)
    return fl


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("valid")
    fl = simulate(figure_eight(duration=0.3), opts=SimOptions(images=True, seed=4))
    fl = fl.subset(range(4))
    out = {}
    out["mat"] = d / "plain.mat"
    scipy.io.savemat(out["mat"], studentdata_dict(fl))
    out["matz"] = d / "compressed.mat"
    scipy.io.savemat(out["matz"], studentdata_dict(fl), do_compression=True)
    out["npz"] = d / "own.npz"
    save_flight(fl.subset(range(2)), out["npz"])
    return {k: v.read_bytes() for k, v in out.items()}


@pytest.mark.slow
@settings(max_examples=50, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["mat", "matz", "npz"]), data=st.data())
def test_flipped_bytes_and_truncations_are_rejected_cleanly(valid_files, kind, data):
    raw = bytearray(valid_files[kind])
    if data.draw(st.booleans(), label="truncate"):
        raw = raw[: data.draw(st.integers(0, len(raw) - 1), label="length")]
    else:
        # flips biased towards the headers (first 4 kB), where they change the structure
        for _ in range(data.draw(st.integers(1, 8), label="flips")):
            hi = len(raw) - 1 if data.draw(st.booleans()) else min(len(raw) - 1, 4096)
            raw[data.draw(st.integers(0, hi), label="at")] = data.draw(st.integers(0, 255), label="byte")
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"broken.{'npz' if kind == 'npz' else 'mat'}"
        p.write_bytes(bytes(raw))
        _read_or_reject(p)


ODD_VALUES = [
    np.zeros((0, 0)), np.zeros((2, 7)), np.zeros((3, 1, 2)), np.full((3, 1), np.nan), np.full((2, 1), np.inf),
    np.array([["text"]]), np.array([[1 + 2j, 0, 0]]), np.array([[True, False, True]]), np.uint8(7),
    np.int64(-3), np.array([[1e300]]), np.array([[-1e12]]), np.full((240, 376), 300, np.uint16),
    np.ones((240, 376, 2)), np.ones((5, 5)), np.empty((1, 1), dtype=object),
]


@pytest.mark.slow
@settings(max_examples=50, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_studentdata_dict_mutations_are_rejected_cleanly(small_log, data):
    d = studentdata_dict(small_log)
    n = d["data"].shape[1]
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        what = data.draw(st.sampled_from(["drop_field", "odd_value", "drop_var", "vicon_shape"]), label="what")
        names = list(d["data"].dtype.names)
        if what == "drop_field" and len(names) > 1:
            gone = data.draw(st.sampled_from(names), label="field")
            keep = [x for x in names if x != gone]
            new = np.empty(d["data"].shape, dtype=[(x, object) for x in keep])
            for x in keep:
                new[x] = d["data"][x]
            d["data"] = new
        elif what == "odd_value":
            field = data.draw(st.sampled_from(names), label="field")
            k = data.draw(st.integers(0, n - 1), label="packet")
            d["data"][field][0, k] = ODD_VALUES[data.draw(st.integers(0, len(ODD_VALUES) - 1), label="value")]
        elif what == "drop_var":
            var = data.draw(st.sampled_from(sorted(d)), label="var")
            if var != "data":
                del d[var]
        elif "vicon" in d:
            rows = data.draw(st.sampled_from([1, 3, 9, 12, 13]), label="rows")
            cols = data.draw(st.integers(0, 5), label="cols")
            d["vicon"] = np.ones((rows, cols))
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "mutated.mat"
        try:
            scipy.io.savemat(p, d)
        except Exception:                                       # not even writable: nothing to read
            assume(False)
        _read_or_reject(p)


@pytest.fixture(scope="module")
def small_log():
    return simulate(figure_eight(duration=0.2), opts=SimOptions(images=False, seed=8))


# ---- frontends ---------------------------------------------------------------------------------------
@st.composite
def views(draw):
    """A body pose over the mat with the camera looking down, and the ids of some tags fully in view."""
    x, y = draw(finite(-0.3, 3.8)), draw(finite(-0.3, 2.9))
    h = draw(finite(0.4, 2.5))
    roll, pitch = draw(finite(-0.35, 0.35)), draw(finite(-0.35, 0.35))
    yaw = draw(finite(-np.pi, np.pi))
    T_wb = make_T(euler_to_R(np.array([roll, pitch, yaw])), np.array([x, y, h]))
    T_cw = np.linalg.inv(T_wb @ CALIB.T_body_cam)
    ids = np.arange(N_TAGS)
    P = CALIB.tagmap.corners_world(ids).reshape(-1, 3)
    pc = P @ T_cw[:3, :3].T + T_cw[:3, 3]
    assume(np.all(pc[:, 2] > 0.05))
    px = CALIB.camera.project(pc)
    vis = CALIB.camera.in_image(px, 1.0).reshape(N_TAGS, 5).all(axis=1)
    assume(vis.any())
    seen = ids[vis]
    pick = draw(st.lists(st.sampled_from(list(seen)), min_size=1, max_size=min(len(seen), 8), unique=True))
    sel = np.array(pick)
    return T_wb, sel, px.reshape(N_TAGS, 5, 2)[sel]


@FAST
@given(views())
def test_tag_pose_from_exact_corners_is_the_pose(view):
    T_wb, ids, corners = view
    pose, why = estimate_tag_pose(0.0, ids, corners, CALIB)
    assert pose is not None, why
    assert why == () and pose.n_rejected == 0
    assert np.linalg.norm(pose.T_world_body[:3, 3] - T_wb[:3, 3]) < 1e-6
    assert rotation_angle(pose.T_world_body[:3, :3], T_wb[:3, :3]) < 1e-6
    assert pose.reproj_rmse_px < 1e-6
    np.linalg.cholesky(pose.cov)                                 # a real covariance


@pytest.mark.slow
@FAST
@given(st.integers(0, 12).flatmap(lambda n: st.tuples(
    st.lists(st.one_of(st.integers(-5, 200), st.floats(allow_nan=True, allow_infinity=True)), min_size=n, max_size=n),
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=10 * n, max_size=10 * n))))
def test_tag_pose_on_garbage_gives_a_pose_or_a_reason(det):
    ids, flat = det
    corners = np.array(flat, dtype=float).reshape(len(ids), 5, 2)
    with np.errstate(all="ignore"):
        pose, why = estimate_tag_pose(0.0, np.array(ids, dtype=float), corners, CALIB)
    assert (pose is None and isinstance(why, Skip) and why.stage == "tagpose" and why.reason) or \
        (pose is not None and all(isinstance(w, Skip) for w in why))
    if pose is not None:
        assert np.all(np.isfinite(pose.T_world_body)) and np.all(np.isfinite(pose.cov))


@pytest.mark.parametrize("impl", ["numpy", pytest.param("numba", marks=pytest.mark.skipif(
    not __import__("frontends.core.backend", fromlist=["x"]).numba_available(), reason="numba not installed"))])
def test_tag_pose_on_corners_that_overflow_is_a_reason_in_both_kernels(impl):
    """The example the property above found in CI: one tag whose corners overflow the homography
    (1e26 px). The compiled kernels raised ZeroDivisionError (numba's default error model); with
    numpy's error model both implementations give a reason, never an exception."""
    from frontends.core import backend
    was = backend.active() or "numpy"
    backend.select(impl)
    try:
        flat = [0.0] * 7 + [9.284549925004623e+26, 9.284549925004625e+26, 1.475739490228696e+21]
        with np.errstate(all="ignore"):
            pose, why = estimate_tag_pose(0.0, np.array([0.0]), np.array(flat).reshape(1, 5, 2), CALIB)
    finally:
        backend.select(was)
    assert pose is None and isinstance(why, Skip) and why.stage == "tagpose" and why.reason


@pytest.mark.slow
@FAST
@given(st.integers(1, 30).flatmap(lambda n: st.tuples(
    st.lists(st.one_of(st.floats(-1.0, 3.0), st.just(np.nan)), min_size=n, max_size=n),
    st.lists(st.one_of(st.floats(-50, 50), st.sampled_from([np.nan, np.inf, -np.inf])), min_size=6 * n, max_size=6 * n))),
    st.floats(-1.0, 3.0), st.floats(0.0, 2.0))
def test_imu_stream_on_random_samples_never_raises(samples, t0, span):
    t, g = samples
    g = np.array(g).reshape(-1, 6)
    s = ImuStream(np.array(t), g[:, :3], g[:, 3:])
    out, info = s.between(t0, t0 + span)
    if out is None:
        assert info["reason"]
    else:
        assert out.t[0] == t0 and np.all(np.isfinite(out.gyro)) and np.all(np.isfinite(out.accel))


# ---- safe by construction ------------------------------------------------------------------------------
def _sources():
    # graph/sweep/ may use dask's networking (a local cluster) for parameter sweeps: excluded
    # from the network check, on purpose and only there
    return [p for d in ("frontends", "graph") for p in sorted((ROOT / d).rglob("*.py"))]


def test_no_pickle_anywhere():
    bad = []
    for p in _sources():
        text = p.read_text()
        for pat in (r"^\s*(import|from)\s+(c?pickle|dill|joblib|shelve)\b", r"allow_pickle\s*=\s*True",
                    r"\bpickle\.loads?\(", r"np\.load\((?![^)]*allow_pickle\s*=\s*False)"):
            for m in re.finditer(pat, text, flags=re.M):
                bad.append(f"{p.relative_to(ROOT)}: {m.group(0).strip()}")
    assert bad == []


def test_no_network_modules():
    bad = []
    for p in _sources():
        if p.relative_to(ROOT).parts[:2] == ("graph", "sweep"):
            continue
        for m in re.finditer(r"^\s*(import|from)\s+(socket|urllib|requests|http\.client|httpx|aiohttp|ftplib|"
                             r"smtplib|xmlrpc|paramiko)\b", p.read_text(), flags=re.M):
            bad.append(f"{p.relative_to(ROOT)}: {m.group(0).strip()}")
    assert bad == []


def _mat_bytes(d, compress=False) -> bytes:
    b = io.BytesIO()
    scipy.io.savemat(b, d, do_compression=compress)
    return b.getvalue()


def _claim(raw: bytes, old_dims, new_dims) -> bytes:
    """Rewrite the first array header with dimensions old_dims into new_dims (int32 pairs)."""
    old = struct.pack("<IIii", 5, 8, *old_dims)
    i = raw.find(old)
    assert i > 0
    return raw[:i] + struct.pack("<IIii", 5, 8, *new_dims) + raw[i + 16:]


def _compress_variables(raw: bytes) -> bytes:
    """Re-wrap every top-level element of an uncompressed MAT file in miCOMPRESSED."""
    out, i = [raw[:128]], 128
    while i + 8 <= len(raw):
        typ, nb = struct.unpack("<II", raw[i:i + 8])
        z = zlib.compress(raw[i:i + 8 + nb])
        out.append(struct.pack("<II", 15, len(z)) + z)
        i += 8 + nb
    return b"".join(out)


@pytest.mark.parametrize("where", ["top-level cell", "struct field", "compressed"])
def test_mat_claiming_a_huge_array_is_refused_before_allocation(where, tmp_path):
    """A small MAT file whose header claims 10^12 elements (a 7 TiB object array for scipy): the
    reader refuses it from the header, with the variable named, allocating next to nothing."""
    c = np.empty((1, 2), dtype=object)
    c[0, 0], c[0, 1] = np.ones(3), np.ones(2)
    if where == "struct field":
        data = np.empty((1, 1), dtype=[("t", object), ("id", object)])
        data["t"][0, 0], data["id"][0, 0] = 0.5, c
        raw = _claim(_mat_bytes({"data": data}), (1, 2), (10**6, 10**6))
    else:
        raw = _claim(_mat_bytes({"data": c}), (1, 2), (10**6, 10**6))
        if where == "compressed":
            raw = _compress_variables(raw)
    p = tmp_path / "claims.mat"
    p.write_bytes(raw)
    assert p.stat().st_size < 1000
    tracemalloc.start()
    try:
        with pytest.raises(FlightError) as ei:
            read_flight(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = _one_line(ei.value)
    assert re.search(rf"^{re.escape(str(p))}: data: header claims .*1000000x1000000.* refused before allocating", msg), msg
    assert peak < 20 * 2**20, peak


def test_size_check_accepts_every_valid_course_file(tmp_path):
    """The header walk knows MAT v5: compressed and plain files, structs, cells, empty fields,
    images, one-packet files all pass it (and read as before)."""
    fl = simulate(figure_eight(duration=0.2), opts=SimOptions(images=True, seed=2))
    for compress in (False, True):
        for sub in (range(len(fl)), [0]):
            p = tmp_path / f"ok-{compress}-{len(sub)}.mat"
            p.write_bytes(_mat_bytes(studentdata_dict(fl.subset(sub)), compress))
            back = read_flight(p)
            np.testing.assert_array_equal(back.t, fl.t[list(sub)])
            assert back.has_images
