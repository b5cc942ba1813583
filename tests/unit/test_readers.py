"""Readers (frontends/readers.py): every DATA.md quirk on generated files, broken files, and the
project's own format (the real course files: tests/real/test_readers_real.py)."""
import io
import json
import zipfile

import numpy as np
import pytest
import scipy.io

from frontends.core.errors import FlightError
from frontends.core.geometry import rotation_angle
from frontends.logs import read_flight
from frontends.logs.npz import load_flight, save_flight
from frontends.logs.studentdata import read_studentdata
from frontends.logs.vicon import read_vicon, truth_from_vicon
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import studentdata_dict, write_studentdata
from frontends.sim.trajectory import figure_eight, hover
from graph.config import Config
from tests.unit.same_flight import assert_same_packets


# ---- generated files ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def base():
    """A 2.5 s figure-eight start, no images (fast), with IMU, truth and several tags per frame."""
    return simulate(figure_eight(duration=2.5), opts=SimOptions(images=False, seed=21))


@pytest.fixture(scope="module")
def with_images():
    return simulate(hover(duration=0.4), opts=SimOptions(images=True, seed=22))


def _save(tmp_path, d, name="studentdata1.mat"):
    path = tmp_path / name
    scipy.io.savemat(path, d)
    return path


def _fields(data, drop=(), rename=None):
    """A copy of a 1xN struct array with fields dropped or renamed."""
    rename = rename or {}
    names = [n for n in data.dtype.names if n not in drop]
    out = np.empty(data.shape, dtype=[(rename.get(n, n), object) for n in names])
    for n in names:
        out[rename.get(n, n)] = data[n]
    return out


def _set(d, k, field, value):
    d["data"][field][0, k] = value


def test_one_tag_and_empty_packets(tmp_path, base):
    d = studentdata_dict(base)
    _set(d, 0, "id", np.zeros((0, 0)))
    for f in ("p0", "p1", "p2", "p3", "p4"):
        _set(d, 0, f, np.zeros((0, 0)))
    _set(d, 1, "id", np.zeros((1, 0)))                          # 1x0: empty too
    for f in ("p0", "p1", "p2", "p3", "p4"):
        _set(d, 1, f, np.zeros((2, 0)))
    _set(d, 2, "id", np.array([[float(base.tags[2].ids[0])]]))   # 1x1 -> scalar after squeeze_me
    for j, f in enumerate(("p0", "p1", "p2", "p3", "p4")):
        _set(d, 2, f, base.tags[2].corners_px[:1, j].T.copy())  # 2x1 -> 2-vector
    _set(d, 3, "id", base.tags[3].ids.astype(float).reshape(-1, 1))   # n x 1 ids are accepted
    f = read_flight(_save(tmp_path, d))
    assert len(f.tags[0]) == 0 and len(f.tags[1]) == 0
    np.testing.assert_array_equal(f.tags[2].ids, base.tags[2].ids[:1])
    np.testing.assert_array_equal(f.tags[2].corners_px, base.tags[2].corners_px[:1])
    np.testing.assert_array_equal(f.tags[3].ids, base.tags[3].ids)
    assert f.tags[2].ids.dtype.kind == "i"


def test_single_packet_file(tmp_path, base):
    d = studentdata_dict(base.subset([4]))
    f = read_flight(_save(tmp_path, d))
    assert len(f) == 1 and f.duration == 0.0
    np.testing.assert_array_equal(f.tags[0].ids, base.tags[4].ids)


def test_drpy_instead_of_omg(tmp_path, base, caplog):
    d = studentdata_dict(base)
    d["data"] = _fields(d["data"], rename={"omg": "drpy"})
    with caplog.at_level("INFO"):
        f = read_flight(_save(tmp_path, d))
    np.testing.assert_array_equal(f.imu.gyro, base.imu.gyro)
    assert f.meta["gyro_field"] == "drpy" and "drpy" in caplog.text


@pytest.mark.slow
def test_acc_in_g_detected_converted_and_logged(tmp_path, base, caplog):
    p = tmp_path / "g.mat"
    write_studentdata(base, p, acc_in_g=True)
    with caplog.at_level("INFO", logger="frontends.logs"):
        f = read_flight(p)
    np.testing.assert_allclose(f.imu.accel, base.imu.accel, rtol=1e-12)
    assert f.meta["accel_unit_in_file"] == "g"
    assert any("in g" in r.getMessage() for r in caplog.records)
    # forced by the configuration
    forced = read_flight(p, config=Config.from_dict({"imu": {"accel_unit": "mps2"}}))
    np.testing.assert_allclose(forced.imu.accel, base.imu.accel / 9.81, rtol=1e-12)
    q = tmp_path / "mps2.mat"
    write_studentdata(base, q)
    assert read_flight(q).meta["accel_unit_in_file"] == "mps2"
    as_g = read_flight(q, config=Config.from_dict({"imu": {"accel_unit": "g"}}))
    np.testing.assert_allclose(as_g.imu.accel, base.imu.accel * 9.81)


def test_acc_of_unknown_unit_is_refused(tmp_path, base):
    d = studentdata_dict(base)
    for k in range(len(base)):
        _set(d, k, "acc", d["data"]["acc"][0, k] * 0.35)      # median norm ~3.4: g or m/s²?
    with pytest.raises(FlightError, match="neither ~1"):
        read_flight(_save(tmp_path, d))


def test_rgb_float_and_missing_images(tmp_path, with_images):
    fl = with_images
    d = studentdata_dict(fl)
    _set(d, 0, "img", np.repeat(fl.images[0][:, :, None], 3, axis=2))       # RGB
    _set(d, 1, "img", fl.images[1] / 255.0)                                 # double in [0, 1]
    _set(d, 2, "img", np.zeros((0, 0)))                                     # missing
    f = read_flight(_save(tmp_path, d))
    np.testing.assert_array_equal(f.images[0], fl.images[0])
    np.testing.assert_array_equal(f.images[1], fl.images[1])
    assert f.images[2] is None and f.images[3] is not None
    assert f.images[0].flags.c_contiguous and f.images[0].dtype == np.uint8
    assert f.meta["image_mode"] == "gray+none+rgb"
    # no image at all: images is None
    for k in range(len(fl)):
        _set(d, k, "img", np.zeros((0, 0)))
    assert read_flight(_save(tmp_path, d, "noimg.mat")).images is None
    # no img field at all
    d["data"] = _fields(d["data"], drop=("img",))
    assert read_flight(_save(tmp_path, d, "nofield.mat")).images is None


def test_not_ready_packets_are_skipped_and_counted(tmp_path, base):
    d = studentdata_dict(base)
    for k in (0, 5, 6):
        _set(d, k, "is_ready", np.bool_(False))
    _set(d, 6, "acc", np.full((3, 1), np.nan))           # a not-ready packet is not validated
    f = read_flight(_save(tmp_path, d))
    assert len(f) == len(base) - 3
    assert f.skipped == [(0, "not ready"), (5, "not ready"), (6, "not ready")]
    np.testing.assert_array_equal(f.t, np.delete(base.t, [0, 5, 6]))
    assert f.summary()["skipped_reasons"] == {"not ready": 3}
    assert "not ready: 3" in f.summary_text()


def test_packets_before_vicon_are_kept_with_nan_truth(tmp_path, base):
    d = studentdata_dict(base)
    keep = d["time"][0] >= base.t[10]
    d["vicon"], d["time"] = d["vicon"][:, keep], d["time"][:, keep]
    f = read_flight(_save(tmp_path, d))
    assert len(f) == len(base)
    n_before = int(np.sum(base.t < d["time"][0, 0]))
    assert n_before >= 10 and f.meta["packets_before_truth"] == n_before
    tr = f.truth_at_packets()
    assert np.isnan(tr.p_world_body[:n_before]).all() and np.isnan(tr.R_world_body[:n_before]).all()
    assert np.isfinite(tr.p_world_body[n_before:]).all()


def test_unsorted_and_duplicate_time_stamps(tmp_path, base, caplog):
    d = studentdata_dict(base)
    data = d["data"]
    order = np.arange(data.shape[1])
    order[[3, 4]] = order[[4, 3]]                         # two packets swapped
    data = data[:, order]
    dup = data[:, 7:8].copy()                             # packet 7 written twice (index 8 in the file)
    data = np.concatenate([data[:, :8], dup, data[:, 8:]], axis=1)
    d["data"] = data
    with caplog.at_level("INFO"):
        f = read_flight(_save(tmp_path, d))
    np.testing.assert_array_equal(f.t, base.t)
    np.testing.assert_array_equal(f.tags[3].ids, base.tags[3].ids)
    np.testing.assert_array_equal(f.imu.gyro, base.imu.gyro)
    assert f.skipped == [(8, "duplicate time stamp")]
    assert f.meta["time_sorted_in_file"] is False and "sorted" in caplog.text


def test_ids_outside_the_mat_are_dropped(tmp_path, base):
    d = studentdata_dict(base)
    ids = base.tags[4].ids.astype(float).copy()
    ids[0], ids[-1] = 108, -3
    _set(d, 4, "id", ids.reshape(1, -1))
    f = read_flight(_save(tmp_path, d))
    np.testing.assert_array_equal(f.tags[4].ids, base.tags[4].ids[1:-1])
    np.testing.assert_array_equal(f.tags[4].corners_px, base.tags[4].corners_px[1:-1])
    assert f.meta["dropped_tags"] == [[4, 108], [4, -3]]


@pytest.mark.slow
def test_vicon_variants(tmp_path, base):
    d = studentdata_dict(base)
    V, t = d["vicon"], d["time"]
    f9 = read_flight(_save(tmp_path, dict(d, vicon=V[:9]), "v9.mat"))
    assert f9.truth.omega is None
    np.testing.assert_allclose(f9.truth.p_world_body, base.truth.p_world_body)
    fT = read_flight(_save(tmp_path, dict(d, vicon=V.T.copy()), "vT.mat"))         # M x 12
    np.testing.assert_allclose(fT.truth.p_world_body, base.truth.p_world_body)
    Vn = V.copy()
    Vn[:, 5] = np.nan                                                               # a lost sample
    fn = read_flight(_save(tmp_path, dict(d, vicon=Vn), "vnan.mat"))
    assert len(fn.truth) == len(base.truth) - 1
    Vv = V.copy()
    Vv[6:] = np.nan                                                                 # no velocities recorded
    fv = read_flight(_save(tmp_path, dict(d, vicon=Vv), "vnovel.mat"))
    assert fv.truth.v_world is None and fv.truth.omega is None and len(fv.truth) == len(base.truth)
    nov = {"data": d["data"]}
    assert read_flight(_save(tmp_path, nov, "novicon.mat")).truth is None
    # a separate Vicon file overrides
    vf = _save(tmp_path, {"time": t, "vicon": V[:9]}, "vicon.mat")
    fs = read_flight(_save(tmp_path, nov, "novicon2.mat"), truth=vf)
    np.testing.assert_allclose(fs.truth.p_world_body, base.truth.p_world_body)
    tr = read_vicon(vf)
    np.testing.assert_allclose(tr.v_world, base.truth.v_world)


def test_read_write_read_keeps_the_file_quirks(tmp_path, base):
    p = tmp_path / "quirky.mat"
    write_studentdata(base, p, acc_in_g=True, gyro_field="drpy")
    first = read_flight(p)
    q = tmp_path / "again.mat"
    write_studentdata(first, q)
    pk = scipy.io.loadmat(q, squeeze_me=True, struct_as_record=False)["data"][0]
    assert "drpy" in pk._fieldnames and abs(np.linalg.norm(pk.acc) - 1) < 0.1
    again = read_flight(q)
    np.testing.assert_allclose(again.imu.accel, base.imu.accel, rtol=1e-9)
    np.testing.assert_array_equal(again.imu.gyro, base.imu.gyro)


@pytest.mark.slow
def test_zxy_euler_option(tmp_path, sim_flight):
    fl = sim_flight("figure8", 5.0, images=False, euler="ZXY", seed=3)
    p = tmp_path / "zxy.mat"
    write_studentdata(fl, p)
    good = read_flight(p, config=Config.from_dict({"euler": "ZXY"}))
    assert np.max(rotation_angle(good.truth.R_world_body, fl.truth.R_world_body)) < 1e-6
    bad = read_flight(p)
    assert np.max(rotation_angle(bad.truth.R_world_body, fl.truth.R_world_body)) > 1e-3


def test_truth_from_vicon_sorts_and_checks():
    t = np.array([0.02, 0.01, 0.03, 0.03])
    V = np.zeros((9, 4))
    V[0] = [2, 1, 3, 4]
    tr = truth_from_vicon(t, V)
    np.testing.assert_array_equal(tr.t, [0.01, 0.02, 0.03])
    np.testing.assert_array_equal(tr.p_world_body[:, 0], [1, 2, 3])
    with pytest.raises(FlightError, match="9 or 12 rows"):
        truth_from_vicon(t, np.zeros((7, 4)))
    with pytest.raises(FlightError, match="time stamps"):
        truth_from_vicon(t[:3], V)


# ---- broken files: one line naming the file, the packet or key, and the problem ------------------
def _one_line_error(path, call=None, **kw):
    with pytest.raises(FlightError) as ei:
        (call or read_flight)(path, **kw)
    msg = str(ei.value)
    assert "\n" not in msg and str(path) in msg
    assert ei.value.__suppress_context__ or ei.value.__context__ is None    # no chained traceback
    return msg


def test_broken_not_a_mat_file(tmp_path):
    p = tmp_path / "notes.mat"
    p.write_text("these are my notes, not a MAT file\n" * 10)
    assert "not a MATLAB v5 MAT file" in _one_line_error(p)
    e = tmp_path / "empty.mat"
    e.write_bytes(b"")
    assert "not a MATLAB" in _one_line_error(e)
    h = tmp_path / "v73.mat"
    h.write_bytes(b"MATLAB 7.3 MAT-file".ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + bytes(100))
    assert "v7.3" in _one_line_error(h)
    assert "no such file" in _one_line_error(tmp_path / "missing.mat")
    assert "is a directory" in _one_line_error(tmp_path)


def test_broken_truncated_file(tmp_path, base):
    p = tmp_path / "full.mat"
    write_studentdata(base, p)
    raw = p.read_bytes()
    cut = tmp_path / "cut.mat"
    cut.write_bytes(raw[: len(raw) // 2])
    msg = _one_line_error(cut)
    assert "truncated or corrupt" in msg and "'data'" in msg


@pytest.mark.slow
def test_broken_missing_data_and_fields(tmp_path, base):
    msg = _one_line_error(_save(tmp_path, {"x": np.ones(3)}, "nodata.mat"))
    assert "no 'data'" in msg and "x" in msg
    d = studentdata_dict(base)
    msg = _one_line_error(_save(tmp_path, dict(d, data=_fields(d["data"], drop=("t",))), "not.mat"))
    assert "missing field 't'" in msg
    msg = _one_line_error(_save(tmp_path, dict(d, data=_fields(d["data"], drop=("acc",))), "noacc.mat"))
    assert "'omg'" in msg and "acc" in msg
    msg = _one_line_error(_save(tmp_path, dict(d, data=np.ones((1, 3))), "notstruct.mat"))
    assert "not a struct array" in msg
    msg = _one_line_error(_save(tmp_path, dict(d, vicon=np.ones((7, 5)), time=np.ones((1, 5))), "badvicon.mat"))
    assert "vicon" in msg and "rows" in msg
    msg = _one_line_error(_save(tmp_path, dict(d, time=d["time"][:, :-3]), "badtime.mat"))
    assert "time" in msg
    nr = studentdata_dict(base)
    nr["data"]["is_ready"][0, :] = np.uint8(0)
    assert "no ready packet" in _one_line_error(_save(tmp_path, nr, "noready.mat"))


@pytest.mark.parametrize("k,field,value,problem", [
    (5, "acc", np.array([[0.1], [np.nan], [9.8]]), "acc is not finite"),
    (7, "omg", np.array([[np.inf], [0], [0]]), "omg is not finite"),
    (3, "omg", np.zeros((2, 1)), "omg must have 3 elements"),
    (4, "t", np.nan, "t is not finite"),
    (2, "t", np.array([[1.0, 2.0]]), "t must be a scalar"),
    (2, "t", "noon", "t is not numeric"),
    (3, "is_ready", np.nan, "is_ready is not finite"),
    (6, "p1", np.zeros((3, 2)), "p1 has shape (3, 2)"),
    (8, "p2", "bad", "not numeric"),
    (9, "id", np.array([[1.5, 2]]), "non-integer"),
    (1, "img", np.zeros((100, 100), np.uint8), "img has shape (100, 100)"),
    (1, "img", np.full((240, 376), 300, np.uint16), "img has dtype"),
    (10, "rpy", np.array([[np.nan], [0], [0]]), "rpy is not finite"),
])
def test_broken_packet(tmp_path, base, k, field, value, problem):
    d = studentdata_dict(base)
    if field == "p1":
        value = np.zeros((3, len(base.tags[k])))
        problem = f"p1 has shape (3, {len(base.tags[k])})"
    _set(d, k, field, value)
    msg = _one_line_error(_save(tmp_path, d))
    assert f"packet {k} (data({k + 1})): " in msg and problem in msg




# ---- own format ----------------------------------------------------------------------------------
def _same(a, b):
    assert_same_packets(a, b, images=False)          # the images: compared by each test
    assert a.calib.to_dict() == b.calib.to_dict() and a.name == b.name


def test_own_format_round_trip(tmp_path, with_images):
    fl = simulate(hover(duration=0.5), opts=SimOptions(drop_rate=0.2, drop_mode="empty", seed=5))
    fl.skipped = [(3, "not ready")]
    p = tmp_path / "f.npz"
    save_flight(fl, p)
    back = load_flight(p)
    _same(fl, back)
    for x, y in zip(fl.images, back.images):
        assert (x is None) == (y is None)
        if x is not None:
            np.testing.assert_array_equal(x, y)
    assert any(im is None for im in back.images)
    np.testing.assert_array_equal(back.truth.R_world_body, fl.truth.R_world_body)
    np.testing.assert_array_equal(back.truth.omega, fl.truth.omega)
    for k in fl.meta["packet_arrays"]:
        if isinstance(fl.meta[k], list):
            assert len(back.meta[k]) == len(fl.meta[k])
            for x, y in zip(fl.meta[k], back.meta[k]):
                np.testing.assert_array_equal(x, y)
        else:
            np.testing.assert_array_equal(back.meta[k], fl.meta[k])
    assert back.meta["sim_options"] == json.loads(json.dumps(fl.meta["sim_options"]))
    np.testing.assert_array_equal(back.calib.camera.K, fl.calib.camera.K)
    np.testing.assert_array_equal(back.calib.T_body_cam, fl.calib.T_body_cam)
    assert back.calib.tagmap == fl.calib.tagmap
    # read_flight dispatches on content, not on the name
    q = tmp_path / "flight.bin"
    q.write_bytes(p.read_bytes())
    _same(fl, read_flight(q))
    with zipfile.ZipFile(p) as z:
        assert "format.npy" in z.namelist() and "version.npy" in z.namelist()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.npz", "flight.bin"]    # atomic: no temp left


def _rewrite(src, dst, replace):
    """Copy an npz, replacing members (name -> raw bytes)."""
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for info in zi.infolist():
            zo.writestr(info.filename, replace.get(info.filename, zi.read(info.filename)))


def _npy(arr, header_shape=None):
    buf = io.BytesIO()
    if arr.dtype.hasobject:
        # an object-array member as an attacker would write it: the header says '|O' and the
        # payload is whatever; no pickle is made here, and the reader must refuse it unread
        np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": arr.shape})
        return buf.getvalue() + b"\x80\x04not a pickle the reader may ever load."
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    raw = buf.getvalue()
    if header_shape is not None:
        hdr = {"descr": np.lib.format.dtype_to_descr(arr.dtype), "fortran_order": False, "shape": header_shape}
        h = io.BytesIO()
        np.lib.format.write_array_header_1_0(h, hdr)
        raw = h.getvalue() + arr.tobytes()
    return raw


def test_own_format_refuses_broken_files(tmp_path, base):
    p = tmp_path / "ok.npz"
    save_flight(base.subset(range(10)), p)
    huge = tmp_path / "huge.npz"
    _rewrite(p, huge, {"t.npy": _npy(np.zeros(10), header_shape=(10**12,))})
    msg = _one_line_error(huge, load_flight)
    assert "t: header claims shape (1000000000000,)" in msg
    obj = tmp_path / "obj.npz"
    _rewrite(p, obj, {"meta.npy": _npy(np.array([{"a": 1}], dtype=object))})
    assert "object arrays are refused" in _one_line_error(obj, load_flight)
    fmt = tmp_path / "fmt.npz"
    _rewrite(p, fmt, {"format.npy": _npy(np.array("something-else"))})
    assert "format" in _one_line_error(fmt, load_flight)
    ver = tmp_path / "ver.npz"
    _rewrite(p, ver, {"version.npy": _npy(np.array(99, dtype=np.int64))})
    assert "version: 99 is newer" in _one_line_error(ver, load_flight)
    shp = tmp_path / "shape.npz"
    m = len(base.subset(range(10)).imu)
    _rewrite(p, shp, {"imu_gyro.npy": _npy(np.zeros((m, 4)))})
    assert f"imu_gyro: shape ({m}, 4), expected ({m}, 3)" in _one_line_error(shp, load_flight)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(p.read_bytes()[:-200])
    assert "not a tagsmooth flight" in _one_line_error(cut, load_flight)
    assert "not a MATLAB" in _one_line_error(p, read_studentdata)      # an npz is no course log


def test_flight_error_stays_one_line_whatever_the_file_quotes():
    """A flipped byte can put a newline into a field name that the message quotes (found by
    tests/unit/test_properties.py): the message escapes what does not print."""
    e = FlightError("broken.mat: data: missing field 'p3' (fields: \n3, acc\x00, id)")
    assert "\n" not in str(e) and "\x00" not in str(e)
    assert str(e) == "broken.mat: data: missing field 'p3' (fields: \\n3, acc\\x00, id)"
    assert str(FlightError("plain message")) == "plain message"
