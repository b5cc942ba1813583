"""A corpus of broken inputs, generated here, run through the real command line.

Every case goes through ``graph.app.cli.main(["run", ...])`` (in-process; a few through a
``tagsmooth run`` subprocess too) and must end in one of two ways:

- exit code 1 and ONE stderr line ``tagsmooth: error: <file>: <packet or key>: <problem>``
  (the file named, the distinctive part of the problem matched by a regex), nothing written,
  no traceback;
- or, where the data is usable without the broken part, exit code 0 with the skip counted in
  the flight summary of metrics.json (``summary`` -> ``skipped_reasons`` for dropped packets,
  ``tags_dropped`` for dropped detections, ``truth_samples_dropped``, ``measurements_skipped``
  for frames whose frontend gave nothing) and shown in report.html, and the estimates of the
  usable part exactly those of the clean file (no silent wrong answer).

Flights are 1.5 s without images, estimators ``vision ekf`` (the smoother is not the point here).
"""
import json
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from frontends.core.geometry import R_to_euler
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import studentdata_dict, write_studentdata
from frontends.sim.trajectory import figure_eight, hover
from graph.app.cli import main
from graph.outputs.contract import read_trajectory_csv

EST = ["--estimators", "vision", "ekf"]
TAG_FIELDS = ("p0", "p1", "p2", "p3", "p4")


# ---- the clean flight and its files --------------------------------------------------------------
pytestmark = pytest.mark.usefixtures("no_figures")      # tests/system/conftest.py


@pytest.fixture(scope="module")
def base():
    """1.5 s of a figure eight, IMU, Vicon truth, several tags per frame, no images."""
    return simulate(figure_eight(duration=1.5), opts=SimOptions(images=False, seed=71))


@pytest.fixture(scope="module")
def clean(base, tmp_path_factory):
    """The clean file and its outputs (the reference of the 'usable' cases)."""
    d = tmp_path_factory.mktemp("clean")
    path = d / "clean.mat"
    write_studentdata(base, path)
    rc = main(["-q", "run", str(path), "--out", str(d / "out"), *EST])
    assert rc == 0
    return path, d / "out"


def _sd(base):
    return studentdata_dict(base)


def _set(d, k, field, value):
    d["data"][field][0, k] = value


def _get(d, k, field):
    return np.asarray(d["data"][field][0, k])


def _fields(data, drop=()):
    names = [n for n in data.dtype.names if n not in drop]
    out = np.empty(data.shape, dtype=[(n, object) for n in names])
    for n in names:
        out[n] = data[n]
    return out


def _mat(tmp_path, d, name="studentdata1.mat"):
    p = tmp_path / name
    scipy.io.savemat(p, d)
    return p


def _vision_dict(fl):
    """The flight as a course vision-estimate file (time, position, angle, linearVel, angVel)."""
    tr = fl.truth_at_packets()
    R_wc = tr.R_world_body @ fl.calib.T_body_cam[:3, :3]
    return {"time": fl.t.reshape(1, -1), "position": tr.p_world_body, "angle": R_to_euler(tr.R_world_body),
            "linearVel": np.einsum("nji,nj->ni", R_wc, tr.v_world), "angVel": np.zeros((len(fl), 3))}


def _vicon9(fl):
    tr = fl.truth_at_packets()
    return {"time": fl.t.reshape(1, -1),
            "vicon": np.vstack([tr.p_world_body.T, R_to_euler(tr.R_world_body).T, tr.v_world.T])}


def run_cli(capsys, *args):
    rc = main(["-q", "run", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# ---- the broken files: (tmp_path, base) -> (argv after 'run', file named, problem regex) -----------
def c_not_a_mat(tmp, base):
    p = tmp / "notes.mat"
    p.write_text("my flight notes, not a MAT file\n" * 20)
    return [p], p, r"not a MATLAB v5 MAT file"


def c_empty_file(tmp, base):
    p = tmp / "empty.mat"
    p.write_bytes(b"")
    return [p], p, r"not a MATLAB v5 MAT file"


def c_truncated(tmp, base):
    full = tmp / "full.mat"
    write_studentdata(base, full)
    p = tmp / "cut.mat"
    p.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    return [p], p, r"'data': cannot read \(truncated or corrupt file\?\)"


def c_hdf5(tmp, base):
    p = tmp / "v73.mat"
    p.write_bytes(b"MATLAB 7.3 MAT-file".ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + bytes(64))
    return [p], p, r"v7\.3 \(HDF5\) files are not supported"


def c_directory(tmp, base):
    return [tmp], tmp, r"is a directory, but neither an EuRoC/ASL log"


def c_no_such_file(tmp, base):
    return [tmp / "nope.mat"], tmp / "nope.mat", r"no such file"


def c_no_data(tmp, base):
    p = _mat(tmp, {"position": np.ones((3, 3))})
    return [p], p, r"no 'data' variable and not a vision-estimate file \(variables found: position\)"


def c_missing_field_t(tmp, base):
    d = _sd(base)
    d["data"] = _fields(d["data"], drop=("t",))
    p = _mat(tmp, d)
    return [p], p, r"data: missing field 't'"


def c_missing_acc(tmp, base):
    d = _sd(base)
    d["data"] = _fields(d["data"], drop=("acc",))
    p = _mat(tmp, d)
    return [p], p, r"has field 'omg' but not its IMU partner"


def c_data_not_struct(tmp, base):
    p = _mat(tmp, {"data": np.ones((1, 5))})
    return [p], p, r"data: not a struct array"


def c_omg_wrong_shape(tmp, base):
    d = _sd(base)
    _set(d, 3, "omg", np.zeros((2, 1)))
    p = _mat(tmp, d)
    return [p], p, r"packet 3 \(data\(4\)\): omg must have 3 elements"


def c_corners_wrong_shape(tmp, base):
    d = _sd(base)
    _set(d, 6, "p2", np.zeros((3, len(base.tags[6]))))
    p = _mat(tmp, d)
    return [p], p, rf"packet 6 \(data\(7\)\): p2 has shape \(3, {len(base.tags[6])}\)"


def c_t_wrong_dtype(tmp, base):
    d = _sd(base)
    _set(d, 2, "t", "noon")
    p = _mat(tmp, d)
    return [p], p, r"packet 2 \(data\(3\)\): t is not numeric"


def c_t_text_that_looks_like_a_number(tmp, base):
    d = _sd(base)
    _set(d, 2, "t", "1.5")                                   # char data, not a time stamp
    p = _mat(tmp, d)
    return [p], p, r"packet 2 \(data\(3\)\): t is not numeric \(dtype <U3\)"


def c_acc_complex(tmp, base):
    d = _sd(base)
    _set(d, 6, "acc", np.array([[0.1 + 2j], [0.0], [9.8]]))  # the imaginary part would be dropped
    p = _mat(tmp, d)
    return [p], p, r"packet 6 \(data\(7\)\): acc is not numeric \(dtype complex128\)"


def c_id_not_integer(tmp, base):
    d = _sd(base)
    ids = _get(d, 9, "id").astype(float)
    ids[0, 0] += 0.5
    _set(d, 9, "id", ids)
    p = _mat(tmp, d)
    return [p], p, r"packet 9 \(data\(10\)\): id holds non-integer values"


def c_acc_nan(tmp, base):
    d = _sd(base)
    _set(d, 5, "acc", np.array([[0.1], [np.nan], [9.8]]))
    p = _mat(tmp, d)
    return [p], p, r"packet 5 \(data\(6\)\): acc is not finite"


def c_gyro_inf(tmp, base):
    d = _sd(base)
    _set(d, 7, "omg", np.array([[np.inf], [0.0], [0.0]]))
    p = _mat(tmp, d)
    return [p], p, r"packet 7 \(data\(8\)\): omg is not finite"


def c_acc_out_of_range(tmp, base):
    d = _sd(base)
    _set(d, 4, "acc", np.array([[1e30], [0.0], [9.8]]))
    p = _mat(tmp, d)
    return [p], p, r"packet 4 \(data\(5\)\): acc = .* is beyond any sensor's range"


def c_corners_nan(tmp, base):
    d = _sd(base)
    p3 = _get(d, 8, "p3").astype(float).copy()
    p3[1, 0] = np.nan
    _set(d, 8, "p3", p3)
    p = _mat(tmp, d)
    return [p], p, r"packet 8 \(data\(9\)\): p3 is not finite"


def c_rpy_nan(tmp, base):
    d = _sd(base)
    _set(d, 10, "rpy", np.array([[np.nan], [0.0], [0.0]]))
    p = _mat(tmp, d)
    return [p], p, r"packet 10 \(data\(11\)\): rpy is not finite"


def c_t_nan(tmp, base):
    d = _sd(base)
    _set(d, 4, "t", np.nan)
    p = _mat(tmp, d)
    return [p], p, r"packet 4 \(data\(5\)\): t is not finite"


def c_all_equal_t(tmp, base):
    d = _sd(base)
    for k in range(len(base)):
        _set(d, k, "t", 0.5)
    p = _mat(tmp, d)
    return [p], p, rf"fewer than 2 usable packets \(1 left; skipped duplicate time stamp: {len(base) - 1}\)"


def c_one_packet(tmp, base):
    p = _mat(tmp, studentdata_dict(base.subset([4])))
    return [p], p, r"fewer than 2 usable packets \(1 left\)"


def c_empty_flight(tmp, base):
    d = _sd(base)
    d["data"] = d["data"][:, :0]
    p = _mat(tmp, d)
    return [p], p, r"data: no packets"


def c_none_ready(tmp, base):
    d = _sd(base)
    d["data"]["is_ready"][0, :] = np.uint8(0)
    p = _mat(tmp, d)
    return [p], p, rf"data: no ready packet \({len(base)} packets, all is_ready false\)"


def c_ids_all_off_mat(tmp, base):
    d = _sd(base)
    for k in range(len(base)):
        _set(d, k, "id", _get(d, k, "id") + 1000)
    p = _mat(tmp, d)
    n = int(base.n_tags.sum())
    return [p], p, rf"data: no packet has a usable tag \(dropped id not on the mat: {n}\)"


def c_corners_all_outside_image(tmp, base):
    d = _sd(base)
    for k in range(len(base)):
        for f in TAG_FIELDS:
            _set(d, k, f, _get(d, k, f) + np.array([[900.0], [0.0]]))   # 900 px right of the image
    p = _mat(tmp, d)
    n = int(base.n_tags.sum())
    return [p], p, rf"data: no packet has a usable tag \(dropped corners outside the image: {n}\)"


def c_image_wrong_size(tmp, base):
    d = _sd(base)
    _set(d, 1, "img", np.zeros((100, 120), np.uint8))
    p = _mat(tmp, d)
    return [p], p, r"packet 1 \(data\(2\)\): img has shape \(100, 120\), the camera is 240x376"


def c_image_wrong_type(tmp, base):
    d = _sd(base)
    _set(d, 2, "img", np.full((240, 376), 1000, np.uint16))
    p = _mat(tmp, d)
    return [p], p, r"packet 2 \(data\(3\)\): img has dtype uint16 with values outside 0\.\.255"


def c_image_float_out_of_range(tmp, base):
    d = _sd(base)
    _set(d, 2, "img", np.full((240, 376), -3.0))
    p = _mat(tmp, d)
    return [p], p, r"packet 2 \(data\(3\)\): img has float64 values outside 0\.\.255"


def c_image_text(tmp, base):
    d = _sd(base)
    _set(d, 0, "img", np.array(["a picture"]))
    p = _mat(tmp, d)
    return [p], p, r"packet 0 \(data\(1\)\): img has dtype <U9"


def c_images_without_tags(tmp, base):
    """Images but no tag anywhere (off the mat throughout): detection finds nothing."""
    fl = simulate(hover(duration=0.3), opts=SimOptions(images=True, off_mat=(0.0, 10.0), seed=3))
    p = tmp / "floor.mat"
    write_studentdata(fl, p)
    return [p], p, r"no frame gave a tag pose \(tagpose: no tags: \d+\): nothing written"


def c_huge_mat_header(tmp, base):
    """A 200-byte MAT file whose cell-array header claims 10^12 elements."""
    c = np.empty((1, 2), dtype=object)
    c[0, 0], c[0, 1] = np.ones(3), np.ones(2)
    p = _mat(tmp, {"data": c}, "huge.mat")
    raw = bytearray(p.read_bytes())
    # element tag (8) + array flags (16) + dims tag (8): the two int32 dims follow
    assert struct.unpack("<ii", raw[160:168]) == (1, 2)
    raw[160:168] = struct.pack("<ii", 10**6, 10**6)
    p.write_bytes(raw)
    return [p], p, r"data: header claims a 1000000x1000000 array \(1000000000000 elements\) in 192 bytes.*refused before allocating"


def x_array_header_scipy_crashes_on(tmp, base):
    """The complex flag set on a packet's real 1x1 field, no imaginary part: scipy 1.17 reads the
    next field's tag as the imaginary data and dies of a segmentation fault. Run in a process
    only (a regression would take the test runner down with it)."""
    d = _sd(base.subset(range(3)))
    p = tmp / "crashes_scipy.mat"
    scipy.io.savemat(p, d)
    raw = bytearray(p.read_bytes())
    i = raw.find(struct.pack("<IIBB", 6, 8, 9, 0), 200)       # flags of data(1).is_ready (uint8 class 9)
    assert i > 0
    raw[i + 9] |= 0x08                                        # the complex bit
    p.write_bytes(raw)
    return [p], p, r"data: a data element of \d+ bytes runs past its array: corrupt file, refused before reading it"


def c_vicon_wrong_rows(tmp, base):
    d = _sd(base)
    d["vicon"] = d["vicon"][:7]
    p = _mat(tmp, d)
    return [p], p, r"vicon: expected 9 or 12 rows"


def c_vicon_all_nan(tmp, base):
    d = _sd(base)
    d["vicon"] = np.full_like(d["vicon"], np.nan)
    p = _mat(tmp, d)
    return [p], p, r"vicon: no finite Vicon sample"


def c_vision_position_nan(tmp, base):
    v = _vision_dict(base)
    v["position"][4, 2] = np.nan
    p = _mat(tmp, v, "proj2_dataset1.mat")
    return [p], p, r"packet 4: position is not finite"


def c_vision_angle_inf(tmp, base):
    v = _vision_dict(base)
    v["angle"][11, 0] = -np.inf
    p = _mat(tmp, v, "proj2_dataset1.mat")
    return [p], p, r"packet 11: angle is not finite"


def c_vision_wrong_shape(tmp, base):
    v = _vision_dict(base)
    v["linearVel"] = v["linearVel"][:-2]
    p = _mat(tmp, v, "proj2_dataset1.mat")
    return [p], p, rf"linearVel: expected shape \({len(base)}, 3\)"


def c_vision_vicon_lengths(tmp, base):
    p = _mat(tmp, _vision_dict(base), "proj2_dataset1.mat")
    vic = _vicon9(base.subset(range(len(base) - 5)))
    q = _mat(tmp, vic, "vicon1.mat")
    return [p, "--truth", q], q, rf"time: {len(base) - 5} Vicon samples for the {len(base)} packets of .*proj2_dataset1\.mat"


def c_vision_vicon_times(tmp, base):
    p = _mat(tmp, _vision_dict(base), "proj2_dataset1.mat")
    vic = _vicon9(base)
    vic["time"] = vic["time"] + 0.25
    q = _mat(tmp, vic, "vicon1.mat")
    return [p, "--truth", q], q, r"time: Vicon time stamps differ from those of .* by up to 0\.25 s"


def c_truth_file_without_vicon(tmp, base):
    p = _mat(tmp, _vision_dict(base), "proj2_dataset1.mat")
    q = _mat(tmp, {"time": base.t.reshape(1, -1)}, "vicon1.mat")
    return [p, "--truth", q], q, r"vicon: missing \(a Vicon file has 'time' and 'vicon'\)"


def c_own_format_truncated(tmp, base):
    from frontends.logs.npz import save_flight
    full = tmp / "f.npz"
    save_flight(base, full)
    p = tmp / "cut.npz"
    p.write_bytes(full.read_bytes()[:-300])
    return [p], p, r"file: not a tagsmooth flight \(\.npz\)"


def c_calib_not_parameters(tmp, base):
    flight = tmp / "ok.mat"
    write_studentdata(base, flight)
    q = tmp / "parameters.txt"
    q.write_text("no camera matrix here\n")
    return [flight, "--calib", q], q, r"not a course parameters file"


def _cfg(tmp, base, text):
    flight = tmp / "ok.mat"
    if not flight.exists():
        write_studentdata(base, flight)
    q = tmp / "tagsmooth.toml"
    q.write_text(text)
    return [flight, "--config", q], q


def c_config_unknown_key(tmp, base):
    return [*_cfg(tmp, base, "[ekf]\ngate_chi2 = 0.01\n"), r"ekf: unknown key 'gate_chi2' \(allowed: .*gate_chi2_p"]


def c_config_unknown_section(tmp, base):
    return [*_cfg(tmp, base, "[kalman]\nq = 1\n"), r"unknown key 'kalman' \(allowed: calibration, ekf"]


def c_config_negative_sigma(tmp, base):
    return [*_cfg(tmp, base, "[imu]\ngyro_sigma = -0.002\n"), r"imu\.gyro_sigma: must be > 0, got -0\.002"]


def c_config_infinite(tmp, base):
    return [*_cfg(tmp, base, "[noise]\ncov_scale_tagpose = inf\n"), r"noise\.cov_scale_tagpose: must be finite, got inf"]


def c_config_probability(tmp, base):
    return [*_cfg(tmp, base, "[flow]\nransac_eps = 1.5\n"), r"flow\.ransac_eps: must be <= 0\.999, got 1\.5"]


def c_config_not_integer(tmp, base):
    return [*_cfg(tmp, base, "[flow]\nmax_corners = 150.5\n"), r"flow\.max_corners: must be an integer, got 150\.5"]


def c_config_wrong_type(tmp, base):
    return [*_cfg(tmp, base, "[flow]\ngrid = 4\n"), r"flow\.grid: must be a list like \[4, 6\], got 4"]


def c_config_bad_choice(tmp, base):
    return [*_cfg(tmp, base, "[imu]\naccel_unit = 'furlongs'\n"), r"imu\.accel_unit: must be one of 'auto', 'mps2', 'g', got 'furlongs'"]


def c_config_bad_calibration(tmp, base):
    return [*_cfg(tmp, base, "[calibration.camera]\nK = [[1, 0], [0, 1]]\n"), r"calibration: camera: K must be a finite 3x3"]


def c_config_not_toml(tmp, base):
    return [*_cfg(tmp, base, "[ekf\nvariant = 'filter1'\n"), r"not valid TOML"]


def c_config_missing(tmp, base):
    flight = tmp / "ok.mat"
    write_studentdata(base, flight)
    q = tmp / "nope.toml"
    return [flight, "--config", q], q, r"configuration: no such file"


CASES = [v for k, v in sorted(globals().items()) if k.startswith("c_")]


@pytest.mark.parametrize("case", CASES, ids=[c.__name__[2:] for c in CASES])
def test_broken_input_is_one_line_exit_1(case, tmp_path, base, capsys):
    args, named, pattern = case(tmp_path, base)
    out = tmp_path / "out"
    rc, stdout, stderr = run_cli(capsys, *args, "--out", out, *EST)
    lines = stderr.strip().splitlines()
    assert rc == 1, stderr
    assert len(lines) == 1, stderr                                   # one line, no traceback
    line = lines[0]
    assert line.startswith("tagsmooth: error: "), line
    assert str(named) in line, line                                  # names the file
    assert re.search(pattern, line), (pattern, line)                 # and the problem
    assert not out.exists()                                          # nothing written


def test_corpus_is_big_enough():
    assert len(CASES) + 1 >= 25                                     # + the process-only case


@pytest.mark.slow
@pytest.mark.parametrize("which", ["c_not_a_mat", "c_acc_nan", "c_config_unknown_key", "x_array_header_scipy_crashes_on"])
def test_broken_input_through_the_installed_command(which, tmp_path, base):
    """The same, through a real ``tagsmooth run`` process: no traceback reaches stderr."""
    args, named, pattern = globals()[which](tmp_path, base)
    exe = Path(sys.executable).with_name("tagsmooth")               # the installed console script
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "graph.app.cli"]
    cmd += ["run", *map(str, args), "--out", str(tmp_path / "out"), *EST]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("tagsmooth: error: ")]
    assert len(err) == 1 and str(named) in err[0] and re.search(pattern, err[0]), p.stderr
    assert p.stderr.strip().splitlines()[-1] == err[0]               # the last word is the error
    assert not (tmp_path / "out").exists()


# ---- usable data: a documented skip, counted, and the rest exactly as in the clean file -----------
def _run_ok(capsys, path, out, *extra):
    rc, stdout, stderr = run_cli(capsys, path, "--out", out, *EST, *extra)
    assert rc == 0, stderr
    assert "Traceback" not in stderr
    m = json.loads((out / "metrics.json").read_text())
    return m, (out / "report.html").read_text()


def _csv(out, name):
    return read_trajectory_csv(out / "trajectories" / f"{name}.csv")


def _same_rows(a, b, rows_a=None, rows_b=None):
    for k in ("t", "p", "q_wxyz", "v"):
        x = a[k] if rows_a is None else a[k][rows_a]
        y = b[k] if rows_b is None else b[k][rows_b]
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_unsorted_and_duplicated_packets_give_the_clean_answer(tmp_path, base, clean, capsys):
    d = _sd(base)
    order = np.arange(len(base))
    order[[3, 4]] = order[[4, 3]]
    order[[20, 27]] = order[[27, 20]]
    data = d["data"][:, order]
    d["data"] = np.concatenate([data[:, :11], data[:, 10:11], data[:, 11:]], axis=1)   # packet 10 twice
    m, html = _run_ok(capsys, _mat(tmp_path, d), tmp_path / "out")
    s = m["summary"]
    assert s["skipped_reasons"] == {"duplicate time stamp": 1} and s["skipped_packets"] == 1
    assert "duplicate time stamp: 1" in html
    for name in ("vision", "ekf"):
        _same_rows(_csv(tmp_path / "out", name), _csv(clean[1], name))


@pytest.mark.slow
@pytest.mark.parametrize("shift_s", [-1e9, -5.0, 5.0], ids=["reset-clock", "5s-early", "5s-late"])
def test_a_clock_glitch_is_dropped_and_counted_not_sorted_in(shift_s, tmp_path, base, capsys):
    """One packet's stamp far off (a clock glitch): the packet is dropped and counted ('time stamp
    out of place'); the estimates are those of the log without that packet, row for row (sorted
    into place it would open a gap of seconds for the estimators to dead-reckon across)."""
    d = _sd(base)
    _set(d, 30, "t", float(base.t[30]) + shift_s)
    m, html = _run_ok(capsys, _mat(tmp_path, d), tmp_path / "out", "--estimators", "vision", "ekf", "smoother_online")
    s = m["summary"]
    assert s["skipped_reasons"] == {"time stamp out of place": 1} and "time stamp out of place: 1" in html
    ref = tmp_path / "ref"
    ref.mkdir()
    without = base.subset([k for k in range(len(base)) if k != 30])
    write_studentdata(without, ref / "ref.mat")
    m_ref, _ = _run_ok(capsys, ref / "ref.mat", tmp_path / "out_ref", "--estimators", "vision", "ekf", "smoother_online")
    for name in ("vision", "ekf", "smoother_online"):
        _same_rows(_csv(tmp_path / "out", name), _csv(tmp_path / "out_ref", name))
        assert m["estimates"][name]["position_rmse_m"] < 0.05


@pytest.mark.slow
def test_not_ready_packets_are_skipped_and_counted(tmp_path, base, clean, capsys):
    d = _sd(base)
    gone = [0, 9, 10, 40]
    for k in gone:
        _set(d, k, "is_ready", np.uint8(0))
        _set(d, k, "acc", np.full((3, 1), np.nan))          # content of a not-ready packet is not looked at
    m, html = _run_ok(capsys, _mat(tmp_path, d), tmp_path / "out")
    assert m["summary"]["skipped_reasons"] == {"not ready": 4} and "not ready: 4" in html
    keep = np.setdiff1d(np.arange(len(base)), gone)
    _same_rows(_csv(tmp_path / "out", "vision"), _csv(clean[1], "vision"), None, keep)
    assert m["estimates"]["ekf"]["frames"] == len(keep)


@pytest.mark.slow
def test_tags_off_the_mat_or_outside_the_image_are_dropped_and_counted(tmp_path, base, clean, capsys):
    d = _sd(base)
    k_id, k_px = 5, 12
    ids = _get(d, k_id, "id").astype(float).copy()
    ids[0, 0] = 500                                           # not on the mat
    _set(d, k_id, "id", ids)
    for f in TAG_FIELDS:                                      # one tag 400 px below the image
        p = _get(d, k_px, f).astype(float).copy()
        p[1, 1] += 400.0
        _set(d, k_px, f, p)
    m, html = _run_ok(capsys, _mat(tmp_path, d), tmp_path / "out")
    s = m["summary"]
    assert s["tags_dropped"] == {"id not on the mat": 1, "corners outside the image": 1}
    assert "id not on the mat: 1" in html and "corners outside the image: 1" in html
    assert s["skipped_packets"] == 0 and s["frames_with_tags"] == len(base)
    got, ref = _csv(tmp_path / "out", "vision"), _csv(clean[1], "vision")
    other = np.setdiff1d(np.arange(len(base)), [k_id, k_px])
    _same_rows(got, ref, other, other)
    # the two frames keep a pose from their other tags, close to the clean one (not metres off)
    assert np.max(np.abs(got["p"][[k_id, k_px]] - ref["p"][[k_id, k_px]])) < 0.02


@pytest.mark.slow
def test_collinear_corners_leave_frames_without_a_pose_counted(tmp_path, base, clean, capsys):
    d = _sd(base)
    bad = [3, 4, 30]
    for k in bad:
        for f in TAG_FIELDS:                                  # every point of every tag on one image row
            p = _get(d, k, f).astype(float).copy()
            p[1] = 100.0
            _set(d, k, f, p)
    m, html = _run_ok(capsys, _mat(tmp_path, d), tmp_path / "out")
    skips = {k: v for k, v in m["summary"]["measurements_skipped"].items() if k.startswith("tagpose")}
    assert sum(skips.values()) == len(bad), skips
    assert "frames without a measurement, why" in html and list(skips)[0] in html
    got, ref = _csv(tmp_path / "out", "vision"), _csv(clean[1], "vision")
    assert np.all(np.isnan(got["p"][bad]))                    # no pose rather than a wrong one
    other = np.setdiff1d(np.arange(len(base)), bad)
    _same_rows(got, ref, other, other)
    assert m["estimates"]["vision"]["frames"] == len(base) - len(bad)
    assert m["estimates"]["ekf"]["frames"] == len(base)       # the EKF carries on through them


@pytest.mark.slow
def test_nan_vicon_samples_are_dropped_and_counted(tmp_path, base, clean, capsys):
    d = _sd(base)
    d["vicon"] = d["vicon"].copy()
    d["vicon"][:3, 40:50] = np.nan
    m, html = _run_ok(capsys, _mat(tmp_path, d), tmp_path / "out")
    assert m["summary"]["truth_samples_dropped"] == 10
    assert "truth samples dropped" in html
    ref = json.loads((clean[1] / "metrics.json").read_text())
    # the estimates are those of the clean file; only the (interpolated) truth lost 10 samples
    _same_rows(_csv(tmp_path / "out", "ekf"), _csv(clean[1], "ekf"))
    for name in ("vision", "ekf"):
        a, b = m["estimates"][name]["position_rmse_m"], ref["estimates"][name]["position_rmse_m"]
        assert a == pytest.approx(b, rel=0.05)


def test_vision_file_with_a_repeated_time_stamp(tmp_path, base, capsys):
    v = _vision_dict(base)
    v["time"] = v["time"].copy()
    v["time"][0, 7] = v["time"][0, 6]
    p = _mat(tmp_path, v, "proj2_dataset1.mat")
    vic = _vicon9(base)
    vic["time"] = v["time"]                                  # the Vicon file at the same packet times
    q = _mat(tmp_path, vic, "vicon1.mat")
    m, html = _run_ok(capsys, p, tmp_path / "out", "--truth", q)
    assert m["summary"]["skipped_reasons"] == {"duplicate time stamp": 1}
    assert m["summary"]["truth_samples_dropped"] == 1        # its repeated sample too
    assert m["summary"]["measurement_level"] and m["estimates"]["vision"]["frames"] == len(base) - 1
    # the vision estimates are the truth here: the vision row errors are ~0
    assert m["estimates"]["vision"]["position_rmse_m"] < 1e-9
