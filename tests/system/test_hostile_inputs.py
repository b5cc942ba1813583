"""The hostile-input corpus (issue 17), part one: files and settings a careless or hostile user
hands ``tagsmooth run``. Each case builds its input and states the exit code and the one stderr
line it must give (regex); none may end in an internal error (3), a traceback, a hang or a crash.

Parity of the formats: the project's own .npz goes through the checks the course .mat goes through
(finite values, plausible ranges, monotonic time, sizes). Bombs: a cell nested 30,000 deep (scipy
would recurse into a segmentation fault), an unused 3 GiB compressed variable (only the variables a
reader uses are decompressed: peak memory asserted), /dev/zero, FIFOs.
"""
import json
import os
import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from frontends.logs.npz import save_flight
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import studentdata_dict, write_studentdata
from frontends.sim.trajectory import figure_eight
from graph.app.cli import main

ROOT = Path(__file__).resolve().parents[2]
EST = ["--estimators", "vision", "ekf"]
PEAK_RSS_LIMIT_MB = 1536


pytestmark = pytest.mark.usefixtures("no_figures")      # tests/system/conftest.py


@pytest.fixture(scope="module")
def base():
    return simulate(figure_eight(duration=1.5), opts=SimOptions(images=False, seed=17))


@pytest.fixture(scope="module")
def files(base, tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    write_studentdata(base, d / "ok.mat")
    save_flight(base, d / "ok.npz")
    return d


def one_line(capsys, argv):
    rc = main(["-q", *map(str, argv)])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def expect(capsys, argv, rc, pattern):
    got, err = one_line(capsys, argv)
    assert got == rc, (got, err)
    assert len(err) == 1 and re.search(pattern, err[0]), (pattern, err)
    assert "Traceback" not in err[0] and "internal error" not in err[0]


# ---- the project's own .npz: the same checks as the .mat -------------------------------------------
def _npz_with(files, tmp, **changes):
    z = dict(np.load(files / "ok.npz", allow_pickle=False))
    for k, f in changes.items():
        z[k] = f(z[k].copy())
    p = tmp / "bad.npz"
    np.savez(p, **z)
    return p


def _row(a, i, v):
    a[i] = v
    return a


NPZ = {
    "accel_1e300": (dict(imu_accel=lambda a: _row(a, 5, 1e300)), r"IMU sample 5 .*accel .*beyond any sensor's range"),
    "gyro_nan": (dict(imu_gyro=lambda a: _row(a, 3, np.nan)), r"IMU sample 3 .*gyro .*not finite"),
    "imu_time_back": (dict(imu_t=lambda a: _row(a, 4, a[2])), r"IMU: sample times are not finite and strictly increasing"),
    "gap_1e9": (dict(t=lambda a: _row(a, len(a) - 1, a[-1] + 1e9)), r"packet \d+: t = .* away from the other packets"),
    "t_not_increasing": (dict(t=lambda a: _row(a, 5, a[3])), r"t: packet times are not strictly increasing"),
    "corners_nan": (dict(tag_corners_px=lambda a: _row(a, 2, np.nan)), r"packet \d+: tag corners are not finite"),
    "corners_1e300": (dict(tag_corners_px=lambda a: _row(a, 2, 1e300)), r"packet \d+: tag corners are not finite"),
    "version_minus_5": (dict(version=lambda a: np.array(-5, np.int64)), r"version: -5 is not a format version"),
    "version_0": (dict(version=lambda a: np.array(0, np.int64)), r"version: 0 is not a format version"),
    "version_99": (dict(version=lambda a: np.array(99, np.int64)), r"version: 99 is newer than this tagsmooth reads"),
    "truth_1e300": (dict(truth_p_world_body=lambda a: _row(a, 1, 1e300)), r"truth sample 1: position .* beyond"),
    "rpy_nan": (dict(rpy=lambda a: _row(a, 7, np.nan)), r"packet 7: rpy is not finite"),
    "format_other": (dict(format=lambda a: np.array("somebody-else")), r"format: 'somebody-else', expected"),
    "calibration_garbage": (dict(calibration=lambda a: np.array("{not json")), r"calib/meta: cannot decode"),
    "calibration_bad_K": (dict(calibration=lambda a: np.array(json.dumps({"calibration": {"camera": {"K": [[0, 0, 0]] * 3}}}))),
                          r"calibration.*K must be a finite 3x3"),
}


@pytest.mark.parametrize("case", sorted(NPZ))
def test_npz_gets_the_checks_of_the_mat(case, files, tmp_path, capsys):
    changes, pattern = NPZ[case]
    p = _npz_with(files, tmp_path, **changes)
    expect(capsys, ["run", p, "--out", tmp_path / "out", *EST], 1, re.escape(str(p)) + r": .*" + pattern)
    assert not (tmp_path / "out").exists()


# ---- course MAT files whose content is wrong in ways a reader can be told ------------------------
def _mat(tmp, d, name="bad.mat"):
    p = tmp / name
    scipy.io.savemat(p, d)
    return p


def _vision(base):
    tr = base.truth_at_packets()
    from frontends.core.geometry import R_to_euler
    return {"time": base.t.reshape(1, -1), "position": tr.p_world_body, "angle": R_to_euler(tr.R_world_body),
            "linearVel": np.zeros((len(base), 3)), "angVel": np.zeros((len(base), 3))}


def _cell_of_mixed(base):
    c = np.empty((1, 3), dtype=object)
    c[0, 0], c[0, 1], c[0, 2] = np.ones(3), "text", np.zeros((2, 2))
    return {"data": c}


MAT = {
    "data_cell_of_mixed_types": (_cell_of_mixed, r"data: not a struct array"),
    "data_a_string": (lambda b: {"data": "hello"}, r"data: not a struct array"),
    "data_a_matrix": (lambda b: {"data": np.eye(3)}, r"data: not a struct array"),
    "vicon_1e300": (lambda b: {**studentdata_dict(b), "vicon": studentdata_dict(b)["vicon"] * 1e300},
                    r"vicon: sample 0 = .*beyond"),
    "vicon_text": (lambda b: {**studentdata_dict(b), "vicon": np.array(["abc"])}, r"could not convert|vicon|numeric"),
    "vision_position_1e300": (lambda b: {**_vision(b), "position": _vision(b)["position"] * 1e300},
                              r"packet 0: vision position beyond"),
    "vision_velocity_1e300": (lambda b: {**_vision(b), "linearVel": np.full((len(b), 3), 1e300)},
                              r"packet 0: vision velocity beyond"),
    "vision_position_text": (lambda b: {**_vision(b), "position": np.array(["a"] * 3)}, r"position"),
    "vision_time_nan": (lambda b: {**_vision(b), "time": np.full(len(b), np.nan)}, r"time is not finite"),
    "vision_wrong_rows": (lambda b: {**_vision(b), "angle": np.zeros((4, 3))}, r"angle: expected shape"),
}


@pytest.mark.parametrize("case", sorted(MAT))
def test_course_mat_with_wrong_content(case, base, tmp_path, capsys):
    build, pattern = MAT[case]
    p = _mat(tmp_path, build(base))
    expect(capsys, ["run", p, "--out", tmp_path / "out", *EST], 1, re.escape(str(p)) + r": .*" + pattern)


def _nested_cell(depth: int) -> bytes:
    """A MAT v5 file whose 'data' is a 1x1 cell nested ``depth`` deep (written by hand: scipy's
    writer recurses too)."""
    def tag(t, n):
        return struct.pack("<II", t, n)

    def pad(b):
        return b + bytes(-len(b) % 8)

    def header(cls, name=b""):
        flags = tag(6, 8) + struct.pack("<II", cls, 0)
        dims = tag(5, 8) + struct.pack("<ii", 1, 1)
        nm = tag(1, len(name)) + pad(name) if name else tag(1, 0)
        return flags + dims + nm

    inner = tag(14, 0)                            # an empty element at the bottom
    for level in range(depth):
        body = header(1, b"data" if level == depth - 1 else b"") + inner
        inner = tag(14, len(body)) + body
    return b"MATLAB 5.0 MAT-file, nested".ljust(116, b" ") + bytes(8) + struct.pack("<H", 0x0100) + b"IM" + inner


def _run_process(argv, timeout=120, stderr_closed=False):
    """``tagsmooth`` in a child process; returns (rc, stderr lines, peak RSS MB of the child)."""
    code = ("import resource, sys; from graph.app.cli import main; rc = main(sys.argv[1:]); "
            "sys.stderr.write('PEAK %d\\n' % resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, *map(str, argv)], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)
    lines = p.stderr.strip().splitlines()
    peak = [int(x.split()[1]) for x in lines if x.startswith("PEAK ")]
    return p.returncode, [x for x in lines if not x.startswith("PEAK ")], (peak[0] / 1024 if peak else None)


@pytest.mark.slow
@pytest.mark.parametrize("depth", [100, 30000])
def test_cells_nested_deep_are_refused_not_a_crash(depth, tmp_path):
    p = tmp_path / "deep.mat"
    p.write_bytes(_nested_cell(depth))
    rc, err, _ = _run_process(["-q", "run", p, "--out", tmp_path / "out"])
    assert rc == 1 and len(err) == 1 and "nested more than 32 levels deep" in err[0], (rc, err)


def _append_compressed_junk(path: Path, gib: float) -> None:
    """Append a variable 'junk' of ``gib`` GiB of zeros, zlib-compressed, to a MAT v5 file."""
    n = int(gib * 2**30) // 1024 * 1024
    name = b"junk"
    flags = struct.pack("<IIII", 6, 8, 9, 0)                       # uint8 class
    dims = struct.pack("<IIii", 5, 8, 1024, n // 1024)
    nm = struct.pack("<II", 1, len(name)) + name + bytes(-len(name) % 8)
    data_tag = struct.pack("<II", 2, n)                            # miUINT8
    body_len = len(flags) + len(dims) + len(nm) + len(data_tag) + n + (-n % 8)
    z = zlib.compressobj(1)
    parts = [z.compress(struct.pack("<II", 14, body_len) + flags + dims + nm + data_tag)]
    chunk = bytes(1 << 24)
    left = n + (-n % 8)
    while left:
        k = min(left, len(chunk))
        parts.append(z.compress(chunk[:k]))
        left -= k
    parts.append(z.flush())
    blob = b"".join(parts)
    with open(path, "ab") as f:
        f.write(struct.pack("<II", 15, len(blob)) + blob)


@pytest.mark.slow
def test_an_unused_3_gib_variable_costs_no_memory(files, tmp_path):
    p = tmp_path / "bomb.mat"
    p.write_bytes((files / "ok.mat").read_bytes())
    _append_compressed_junk(p, 3.0)
    assert p.stat().st_size < 30 * 2**20
    rc, err, peak = _run_process(["-q", "run", p, "--out", tmp_path / "out", *EST])
    assert rc == 0, err
    assert peak is not None and peak < PEAK_RSS_LIMIT_MB, peak


@pytest.mark.slow
def test_a_used_variable_claiming_more_than_a_flight_can_hold_is_refused(files, tmp_path):
    """A 'data' header that claims 20 GiB in a few bytes: refused from the header."""
    raw = bytearray((files / "ok.mat").read_bytes())
    i = 128
    typ, nb = struct.unpack("<II", raw[i:i + 8])
    assert typ == 14
    raw[i + 4:i + 8] = struct.pack("<I", 2**32 - 8)                # claims 4 GiB; the file holds less
    p = tmp_path / "claims.mat"
    p.write_bytes(bytes(raw))
    rc, err, peak = _run_process(["-q", "run", p, "--out", tmp_path / "out", *EST])
    assert rc == 1 and len(err) == 1 and str(p) in err[0], err
    assert peak < PEAK_RSS_LIMIT_MB


# ---- paths that are not regular files ------------------------------------------------------------
SPECIAL = {
    "flight_dev_zero": (lambda t, f: ["run", "/dev/zero"], r"/dev/zero: file: is a device, not a regular file"),
    "flight_dev_null": (lambda t, f: ["run", "/dev/null"], r"/dev/null: file: is a device, not a regular file"),
    "flight_fifo": (lambda t, f: ["run", _fifo(t)], r"fifo: file: is a FIFO, not a regular file"),
    "flight_symlink_to_dev_zero": (lambda t, f: ["run", _link(t, "/dev/zero")], r"zero\.mat: file: is a device"),
    "flight_missing": (lambda t, f: ["run", t / "nope.mat"], r"nope\.mat: file: no such file"),
    "config_dev_zero": (lambda t, f: ["run", f / "ok.mat", "--config", "/dev/zero"], r"/dev/zero: configuration: is a device"),
    "config_fifo": (lambda t, f: ["run", f / "ok.mat", "--config", _fifo(t)], r"fifo: configuration: is a FIFO"),
    "config_folder": (lambda t, f: ["run", f / "ok.mat", "--config", t], r"configuration: is a folder"),
    "config_huge": (lambda t, f: ["run", f / "ok.mat", "--config", _big(t)], r"big\.toml: configuration: .* MiB, more than"),
    "calib_dev_zero": (lambda t, f: ["run", f / "ok.mat", "--calib", "/dev/zero"], r"/dev/zero: calibration: is a device"),
    "calib_fifo": (lambda t, f: ["run", f / "ok.mat", "--calib", _fifo(t)], r"fifo: calibration: is a FIFO"),
    "truth_dev_zero": (lambda t, f: ["run", f / "ok.mat", "--truth", "/dev/zero"], r"/dev/zero: file: is a device"),
    "truth_fifo": (lambda t, f: ["run", f / "ok.mat", "--truth", _fifo(t)], r"fifo: file: is a FIFO"),
}


def _fifo(t):
    p = t / "fifo"
    if not p.exists():
        os.mkfifo(p)
    return p


def _link(t, target):
    p = t / "zero.mat"
    p.symlink_to(target)
    return p


def _big(t):
    p = t / "big.toml"
    p.write_text("\n".join(f"key{i} = {i}" for i in range(400_000)))
    return p


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(SPECIAL))
def test_only_regular_files_are_read(case, files, tmp_path):
    """In a child process with a timeout: a FIFO must not hang, /dev/zero must not fill memory."""
    argv, pattern = SPECIAL[case]
    rc, err, peak = _run_process(["-q", *argv(tmp_path, files), "--out", tmp_path / "out"], timeout=60)
    assert rc == 1 and len(err) == 1 and re.search(pattern, err[0]), (rc, err)
    assert peak < PEAK_RSS_LIMIT_MB


# ---- settings that would hang, explode or crash ---------------------------------------------------
CONFIGS = {
    "ransac_iters_1e9": ("[flow]\nransac_max_iters = 1000000000\nransac_eps = 0.01\n",
                         r"flow\.ransac_max_iters: must be <= 100000|flow\.ransac_eps: must be >= 0\.05"),
    "ransac_iters_alone_1e9": ("[flow]\nransac_max_iters = 1000000000\n", r"flow\.ransac_max_iters: must be <= 100000"),
    "ransac_eps_tiny": ("[flow]\nransac_eps = 0.01\n", r"flow\.ransac_eps: must be >= 0\.05"),
    "klt_window_huge": ("[flow]\nklt_win_px = 100000\n", r"flow\.klt_win_px: must be <= 101"),
    "klt_levels_huge": ("[flow]\nklt_levels = 40\n", r"flow\.klt_levels: must be <= 8"),
    "grid_zero": ("[flow]\ngrid = [0, 5]\n", r"flow\.grid: must be >= 1"),
    "grid_huge": ("[flow]\ngrid = [1000000, 1]\n", r"flow\.grid: must be <= 64"),
    "max_corners_huge": ("[flow]\nmax_corners = 10000000\n", r"flow\.max_corners: must be <= 5000"),
    "seed_negative": ("[flow]\nseed = -1\n", r"flow\.seed: must be >= 0"),
    "min_distance_negative": ("[flow]\nmin_distance_px = -3\n", r"flow\.min_distance_px: must be >= 0"),
    "relinearize_huge": ("[smoother]\nrelinearize_threshold = 1e30\n", r"smoother\.relinearize_threshold: must be <= 10"),
    "gravity_huge": ("[imu]\ngravity = 1e30\n", r"imu\.gravity: must be <= 30"),
    "gravity_zero": ("[imu]\ngravity = 0\n", r"imu\.gravity: must be >= 1"),
    "huber_negative": ("[smoother]\nhuber_k = -1\n", r"smoother\.huber_k: must be > 0"),
    "lag_negative": ("[smoother]\nlag_s = -1\n", r"smoother\.lag_s: must be >= 0"),
    "fixed_lag_unknown": ("[smoother]\nfixed_lag = 'fast'\n", r"smoother\.fixed_lag: must be one of"),
    "variant_unknown": ("[ekf]\nvariant = 'filter3'\n", r"ekf\.variant: must be one of"),
    "gate_one": ("[ekf]\ngate_chi2_p = 1.0\n", r"ekf\.gate_chi2_p: must be <= 0\.5"),
    "max_gap_zero": ("[motion]\nmax_gap_s = 0\n", r"motion\.max_gap_s: must be > 0"),
    "euler_unknown": ("euler = 'XYZ'\n", r"euler: must be one of 'ZYX', 'ZXY'"),
    "moved_key": ("[smoother]\nprior_vel_sigma = 0.3\n", r"smoother\.prior_vel_sigma: moved to \[prior\] vel_sigma"),
    "unknown_section": ("[smoothr]\nhuber_k = 3\n", r"unknown key 'smoothr'"),
    "string_for_number": ("[imu]\ngyro_sigma = 'small'\n", r"imu\.gyro_sigma: must be a number"),
    "bool_for_number": ("[imu]\ngyro_sigma = true\n", r"imu\.gyro_sigma: must be a number"),
    "table_for_number": ("[imu.gyro_sigma]\na = 1\n", r"imu\.gyro_sigma: must be a number"),
    "array_for_number": ("[imu]\ngyro_sigma = [1, 2]\n", r"imu\.gyro_sigma: must be a number"),
    "section_a_number": ("imu = 3\n", r"imu: must be a table"),
    "nested_deep": ("x = " + "[" * 5000 + "]" * 5000 + "\n", r"nested too deep|unknown key 'x'"),
    "not_utf8": (b"\xff\xfe[imu]\n", r"configuration: not UTF-8 text"),
    "tagmap_huge": ("[calibration.tagmap]\nrows = 1000000\ncols = 1000000\n", r"tag map: impossible layout"),
    "tagmap_size_huge": ("[calibration.tagmap]\ntag_size = 1e9\n", r"tag map: impossible layout"),
    "distortion_huge": ("[calibration.camera]\ndist = [1e30, 0, 0, 0, 0]\n", r"distortion must have 4, 5 or 8 finite coefficients"),
    "parameters_txt_number": ("[calibration]\nparameters_txt = 5\n", r"calibration\.parameters_txt: must be a path"),
    "parameters_txt_missing": ("[calibration]\nparameters_txt = 'nowhere.txt'\n", r"nowhere\.txt: calibration: no such file"),
    "extrinsics_not_rigid": ("[calibration.extrinsics]\nT_body_cam = [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n",
                             r"T_body_cam must be a finite 4x4 rigid transform"),
    "time_offset_huge": ("[calibration]\ntime_offset_imu_s = 5.0\n", r"time_offset_imu_s: must be a number of seconds within"),
    "camera_width_zero": ("[calibration.camera]\nwidth_px = 0\n", r"camera\.width_px: must be an integer in"),
    "calibration_unknown": ("[calibration]\nlens = 3\n", r"unknown key 'lens'"),
}


@pytest.mark.parametrize("case", sorted(CONFIGS))
def test_impossible_settings_are_refused_by_name(case, files, tmp_path, capsys):
    text, pattern = CONFIGS[case]
    cfg = tmp_path / "bad.toml"
    cfg.write_bytes(text if isinstance(text, bytes) else text.encode())
    expect(capsys, ["run", files / "ok.mat", "--config", cfg, "--out", tmp_path / "out", *EST], 1,
           re.escape(str(cfg)) + r".*" + pattern)
    assert not (tmp_path / "out").exists()


def test_the_corpus_is_big_enough():
    """Issue 17: >= 150 cases with the older corpus (tests/system/test_corpus.py) and the CLI part."""
    here = len(NPZ) + len(MAT) + len(SPECIAL) + len(CONFIGS) + 2 + 1 + 1
    assert here >= 60, here
