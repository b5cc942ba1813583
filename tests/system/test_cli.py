"""The main job end to end: `tagsmooth run` writes exactly the output contract (on the real course
flight, with its metrics checked against an independent computation: tests/real/test_cli_real.py)."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import scipy.io

from graph.app import cli
from graph.outputs.contract import CSV_HEADER

CONTRACT = ("vision", "ekf", "smoother_online", "smoother")


def _check_contract(out, names=CONTRACT):
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) >= {"flight", "has_truth", "estimates", "timing"}
    assert isinstance(m["flight"], str) and isinstance(m["has_truth"], bool)
    for n in names:
        e = m["estimates"][n]
        for k in ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps"):
            assert isinstance(e[k], float)
        assert isinstance(e["frames"], int)
        lines = (out / "trajectories" / f"{n}.csv").read_text().splitlines()
        assert lines[0] == CSV_HEADER
    html = (out / "report.html").read_text()
    assert "<img" in html and "smoother_online" in html
    assert (out / "figures").is_dir() and any((out / "figures").glob("*.png"))
    return m


def _csv(path):
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return a[:, 0], a[:, 1:4], a[:, 4:8], a[:, 8:11]


@pytest.fixture(scope="module")
def simulated_log(tmp_path_factory):
    """`tagsmooth simulate`'s 4 s figure-eight log with images, made once for both runs below."""
    log = tmp_path_factory.mktemp("simulated") / "sim.mat"
    assert cli.main(["-q", "simulate", str(log), "--trajectory", "figure8", "--duration", "4", "--seed", "3"]) == 0
    return log


@pytest.mark.slow
@pytest.mark.parametrize("detect", [False, True], ids=["given-corners", "detected-from-images"])
def test_simulated_studentdata_log_with_images_through_the_whole_pipeline(tmp_path, detect, simulated_log):
    log = tmp_path / "sim.mat"
    shutil.copyfile(simulated_log, log)
    if detect:
        # the same log with its detections removed: the pipeline must find the tags in the images
        d = scipy.io.loadmat(log, squeeze_me=False)
        for k in range(d["data"].shape[1]):
            for f in ("id", "p0", "p1", "p2", "p3", "p4"):
                d["data"][0, k][f] = np.zeros((0, 0))
        scipy.io.savemat(log, {k: v for k, v in d.items() if not k.startswith("__")})
    out = tmp_path / "out"
    assert cli.main(["-q", "run", str(log), "--out", str(out)]) == 0
    m = _check_contract(out)
    E = m["estimates"]
    assert all(E[n]["frames"] > 150 for n in CONTRACT)
    assert E["vision"]["position_rmse_m"] < 0.03
    assert E["smoother"]["position_rmse_m"] < E["vision"]["position_rmse_m"]
    assert E["smoother"]["rotation_rmse_deg"] < E["vision"]["rotation_rmse_deg"]
    assert np.isfinite(E["vision"]["velocity_rmse_mps"])    # the flow twist ran


@pytest.mark.slow
def test_demo_flight_is_the_default(tmp_path):
    out = tmp_path / "demo"
    assert cli.main(["-q", "run", "--t1", "3", "--out", str(out)]) == 0
    m = _check_contract(out)
    assert m["flight"].startswith("demo")


def test_usage_errors_exit_2_and_version(capsys):
    """main returns the exit code (argparse's too: usage 2, --help and --version 0)."""
    assert cli.main(["run", "--mode", "sideways"]) == 2
    assert "invalid choice: 'sideways'" in capsys.readouterr().err
    assert cli.main(["-q", "run", "--estimators", "kalman"]) == 2
    assert "unknown estimator 'kalman'" in capsys.readouterr().err
    assert cli.main(["--version"]) == 0 and "tagsmooth" in capsys.readouterr().out
    for sub in ("run", "simulate", "bench", "sweep"):
        assert cli.main([sub, "--help"]) == 0
        assert "usage: tagsmooth " + sub in capsys.readouterr().out


@pytest.mark.slow
def test_internal_error_is_one_line_with_exit_3(monkeypatch, capsys, tmp_path):
    import graph.runner

    def boom(*a, **k):
        raise RuntimeError("something we did not foresee\nsecond line")

    monkeypatch.setattr(graph.runner, "run", boom)
    monkeypatch.delenv("TAGSMOOTH_DEBUG", raising=False)
    assert cli.main(["-q", "run", "--out", str(tmp_path / "o")]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error: RuntimeError: something we did not foresee" in err[0]
    assert not (tmp_path / "o" / "metrics.json").exists()


@pytest.mark.slow
def test_console_script_is_installed():
    r = subprocess.run([sys.executable, "-m", "graph.app.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("tagsmooth ")
