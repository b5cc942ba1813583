"""The hostile-input corpus (issue 17), part two: command lines. Simulator and sweep options that
would hang or blow up memory, time ranges, truth files that do not belong to the flight, and the
process's own edges (a closed stderr, a closed pipe, a full disk, a path with a newline). Every
case: its exit code and one stderr line; never an internal error or a traceback.
"""
import errno
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import write_studentdata
from frontends.sim.trajectory import figure_eight, hover
from graph.app.cli import main

ROOT = Path(__file__).resolve().parents[2]
EST = ["--estimators", "vision", "ekf"]


pytestmark = pytest.mark.usefixtures("no_figures")      # tests/system/conftest.py


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    write_studentdata(simulate(figure_eight(duration=1.5), opts=SimOptions(images=False, seed=21)), d / "a.mat")
    # another flight, elsewhere on the mat: its Vicon is not a's truth
    write_studentdata(simulate(hover(duration=1.5, centre=(0.8, 0.8)), opts=SimOptions(images=False, seed=22)), d / "b.mat")
    return d


def _err(capsys, argv):
    rc = main(["-q", *map(str, argv)])
    return rc, capsys.readouterr().err.strip().splitlines()


def _expect(capsys, argv, rc, pattern):
    got, err = _err(capsys, argv)
    assert got == rc, (got, err)
    assert len(err) == 1 and re.search(pattern, err[0]), (pattern, err)
    assert "internal error" not in err[0]


# ---- simulate ----------------------------------------------------------------------------------
SIMULATE = {
    "duration_1e6": (["--duration", "1e6"], 1, r"duration must be in \(0, 86400\] s"),
    "duration_zero": (["--duration", "0"], 1, r"duration must be in"),
    "rate_1e7": (["--rate", "1e7"], 1, r"simulate\.rate_hz: must be <= 1000"),
    "rate_zero": (["--rate", "0"], 1, r"simulate\.rate_hz: must be > 0"),
    "long_with_images": (["--duration", "3600"], 1, r"rendered images .* GiB .*--no-images"),
    "many_packets": (["--duration", "86400", "--rate", "1000", "--no-images"], 1, r"packets \(at most"),
    "seed_negative": (["--seed", "-1"], 1, r"simulate\.seed: must be >= 0"),
    "drop_everything": (["--drop-rate", "1"], 1, r"simulate\.drop_rate: must be <= 0\.99"),
    "pixel_noise_nan": (["--pixel-noise", "nan"], 1, r"simulate\.pixel_noise_px: must be finite"),
    "pixel_noise_negative": (["--pixel-noise", "-1"], 1, r"simulate\.pixel_noise_px: must be >= 0"),
    "height_zero": (["--height", "0"], 1, r"height must be in \(0, 100\] m"),
    "height_negative": (["--height", "-1"], 1, r"height must be in"),
    "wrong_ids_above_one": (["--wrong-id-rate", "2"], 1, r"simulate\.wrong_id_rate: must be <= 1"),
    "off_mat_backwards": (["--off-mat", "5", "1"], 1, r"off_mat must be \(t0, t1\) with t0 <= t1"),
    "unknown_trajectory": (["--trajectory", "loop-the-loop"], 1, r"neither a preset"),
}


@pytest.mark.parametrize("case", sorted(SIMULATE))
def test_simulate_refuses_what_it_cannot_make(case, tmp_path, capsys):
    args, rc, pattern = SIMULATE[case]
    _expect(capsys, ["simulate", tmp_path / "x.mat", "--no-jitter", *args], rc, pattern)
    assert not (tmp_path / "x.mat").exists()


def test_simulate_needs_a_file_name_that_says_the_format(tmp_path, capsys):
    _expect(capsys, ["simulate", tmp_path / "foo.csv", "--duration", "1"], 2, r"\.mat \(course studentdata\), \.npz \(tagsmooth\), \.bag")
    assert not (tmp_path / "foo.csv").exists()


# ---- sweep -------------------------------------------------------------------------------------
SWEEP = {
    "seeds_a_billion": (["--scenario", "hover", "--seeds", "0-999999999"], 2, r"--seeds: '0-999999999' is 1,000,000,000 seeds"),
    "seeds_backwards": (["--scenario", "hover", "--seeds", "5-1"], 2, r"--seeds: '5-1' is not a seed"),
    "seeds_negative": (["--scenario", "hover", "--seeds", "-3"], 2, r"--seeds: '-3' is not a seed"),
    "samples_negative": (["--scenario", "hover", "--random", "imu.gyro_sigma=log:1e-4:1e-2", "--samples", "-3"], 2,
                         r"--samples: must be in \[1, 100,000\]"),
    "samples_a_billion": (["--scenario", "hover", "--random", "imu.gyro_sigma=log:1e-4:1e-2", "--samples", "1000000000"], 2,
                          r"--samples: must be in"),
    "grid_key_twice": (["--scenario", "hover", "--grid", "smoother.huber_k=1,2", "--grid", "smoother.huber_k=3"], 2,
                       r"--grid smoother\.huber_k: given twice"),
    "grid_too_big": (["--scenario", "hover", "--seeds", "0-9999", "--grid", "smoother.huber_k=" + ",".join(map(str, range(1, 201)))], 2,
                     r"more than 1,000,000 runs"),
    "drop_everything": (["--scenario", "hover", "--level", "images", "--sim", "drop_rate=1"], 1,
                        r"simulate\.drop_rate: must be <= 0\.99"),
    "workers_zero": (["--scenario", "hover", "--workers", "0"], 2, r"--workers: must be >= 1"),
    "unknown_setting": (["--scenario", "hover", "--grid", "smoother.hubr_k=1,2"], 1, r"'smoother\.hubr_k'"),
}


@pytest.mark.parametrize("case", sorted(SWEEP))
def test_sweep_refuses_what_would_not_end(case, tmp_path, capsys):
    args, rc, pattern = SWEEP[case]
    _expect(capsys, ["sweep", *args, "--serial", "--out", tmp_path / "sw"], rc, pattern)
    assert not (tmp_path / "sw").exists()


def test_sweep_never_writes_into_a_folder_of_other_files(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "summary.json").write_text("my own")
    _expect(capsys, ["sweep", "--scenario", "hover", "--seeds", "0", "--duration", "1", "--serial", "--out", out], 1,
            r"holds files that are not a sweep's \(summary\.json\)")
    assert (out / "summary.json").read_text() == "my own"


# ---- run: time ranges, truth that does not fit, estimators ---------------------------------------
def test_a_time_range_outside_the_flight_says_the_flight_s_span(logs, tmp_path, capsys):
    _expect(capsys, ["run", logs / "a.mat", "--t0", "100", "--out", tmp_path / "o"], 2,
            r"--t0/--t1 leave 0 packet\(s\) of .*a\.mat: the flight spans 0\.020-1\.\d{3} s")
    _expect(capsys, ["run", logs / "a.mat", "--t0", "1", "--t1", "0.5", "--out", tmp_path / "o"], 2,
            r"--t0 1 is after --t1 0\.5")


def test_a_truth_file_of_another_flight_is_named_in_a_warning(logs, tmp_path, capsys):
    rc = main(["-q", "run", str(logs / "a.mat"), "--truth", str(logs / "b.mat"), "--out", str(tmp_path / "o"), *EST])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0 and len(err) == 1, err
    assert re.search(r"b\.mat: the truth does not fit this flight: the tag poses of the first 3 s are \d+\.\d\d m from it", err[0])


def test_the_own_truth_gives_no_warning(logs, tmp_path, capsys):
    rc, err = _err(capsys, ["run", logs / "a.mat", "--out", tmp_path / "o", *EST])
    assert rc == 0 and err == []


@pytest.mark.parametrize("argv,pattern", [
    (["--estimators", "kalman"], r"unknown estimator 'kalman'"),
    (["--mode", "online", "--estimators", "smoother"], r"--mode online cannot run 'smoother'"),
    (["--mode", "sideways"], r"invalid choice: 'sideways'"),
])
def test_usage_errors_exit_2(argv, pattern, logs, tmp_path, capsys):
    rc, err = _err(capsys, ["run", logs / "a.mat", "--out", tmp_path / "o", *argv])
    assert rc == 2 and re.search(pattern, "\n".join(err)), err


# ---- the process's own edges ---------------------------------------------------------------------
def _cli(*argv, **kw):
    exe = Path(sys.executable).with_name("tagsmooth")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "graph.app.cli"]
    return subprocess.run([*cmd, *map(str, argv)], cwd=ROOT, timeout=300, **kw)


@pytest.mark.slow
def test_a_closed_pipe_on_stdout_is_not_an_error(logs, tmp_path):
    """``tagsmooth run ... | true``: the outputs are complete, the table has nowhere to go."""
    r, w = os.pipe()
    os.close(r)                                          # nobody reads: the first print gets EPIPE
    p = _cli("run", logs / "a.mat", "--out", tmp_path / "o", *EST, stdout=w, stderr=subprocess.PIPE, text=True)
    os.close(w)
    assert p.returncode == 0, p.stderr
    assert "Broken pipe" not in p.stderr and "Traceback" not in p.stderr and "Exception ignored" not in p.stderr
    assert (tmp_path / "o" / "metrics.json").is_file()


@pytest.mark.slow
def test_a_closed_stderr_still_gives_the_exit_code(tmp_path):
    p = _cli("-q", "run", tmp_path / "nope.mat", "--out", tmp_path / "o", stdout=subprocess.PIPE, text=True,
             preexec_fn=lambda: os.close(2))
    assert p.returncode == 1 and p.stdout == ""


def test_a_full_disk_names_the_output_folder(logs, tmp_path, capsys, monkeypatch):
    from graph.outputs import rundir
    real = rundir.os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rundir.os, "fsync", full)
    out = tmp_path / "o"
    _expect(capsys, ["run", logs / "a.mat", "--out", out, *EST], 1,
            re.escape(str(out)) + r": cannot write trajectories/vision\.csv: No space left on device")
    monkeypatch.setattr(rundir.os, "fsync", real)
    assert not out.exists()


def test_a_newline_in_the_output_path_keeps_the_message_on_one_line(logs, tmp_path, capsys):
    out = tmp_path / "a\nb"
    out.write_text("a file, not a folder")
    rc, err = _err(capsys, ["run", logs / "a.mat", "--out", out, *EST])
    assert rc == 1 and len(err) == 1 and "a\\nb: output folder exists and is not a folder" in err[0], err


def test_an_output_folder_that_cannot_be_made_is_one_line(logs, tmp_path, capsys):
    """--out under a regular file (mkdir fails as under a read-only folder would, also as root)."""
    (tmp_path / "file").write_text("x")
    rc, err = _err(capsys, ["run", logs / "a.mat", "--out", tmp_path / "file" / "o", *EST])
    assert rc == 1 and len(err) == 1 and "cannot create the output folder" in err[0], err


@pytest.mark.slow
def test_sigint_at_the_very_end_prints_no_traceback(logs, tmp_path):
    """Ctrl-C after the run has finished (during the interpreter's shutdown): no 'Exception
    ignored ... KeyboardInterrupt' traceback."""
    code = ("import os, signal, sys; from graph.app import cli; sys.argv = ['tagsmooth', *sys.argv[1:]]; "
            "rc = cli.main(); os.kill(os.getpid(), signal.SIGINT); sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, "-q", "run", str(logs / "a.mat"), "--out", str(tmp_path / "o"), *EST],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "Traceback" not in p.stderr and "Exception ignored" not in p.stderr, p.stderr


def test_the_corpus_reaches_150_cases():
    """The broken-input corpus as a whole: tests/system/test_corpus.py, test_hostile_inputs.py and this file."""
    import importlib
    old = importlib.import_module("tests.test_corpus") if (ROOT / "tests" / "test_corpus.py").exists() else \
        importlib.import_module("tests.system.test_corpus")
    inputs = importlib.import_module("tests.system.test_hostile_inputs")
    n_old = len(old.CASES) + 10                   # + its repaired-input tests and the process case
    n_inputs = len(inputs.NPZ) + len(inputs.MAT) + len(inputs.SPECIAL) + len(inputs.CONFIGS) + 4
    n_here = len(SIMULATE) + 1 + len(SWEEP) + 1 + 2 + 2 + 3 + 6
    assert n_old + n_inputs + n_here >= 150, (n_old, n_inputs, n_here)
