"""Accuracy against delay (issue 18): ``tagsmooth run --lag-sweep`` on the demo flight falls from
the online smoother to the offline one; ``smoother_lagged`` and ``--lag`` through the command
line into the output contract."""
import dataclasses
import json

import numpy as np
import pytest

from frontends.core.errors import FlightError
from graph.app import cli
from graph.lagsweep import lag_sweep, parse_lags
from graph.outputs.contract import CSV_HEADER, read_trajectory_csv

LAGS = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0)


def test_parse_lags():
    assert parse_lags("2, 0,0.25,0.1,2") == (0.0, 0.1, 0.25, 2.0)
    for bad, what in (("0,x", "'x' is not a number"), ("-1", "must be >= 0"), ("inf", "must be >= 0"),
                      ("nan", "must be >= 0"), ("", "not a number")):
        with pytest.raises(ValueError, match=what):
            parse_lags(bad)


@pytest.fixture(scope="module")
def demo_sweep():
    from frontends.sim.demo import demo_flight
    from graph.runner import run
    flight = demo_flight()
    # self-calibration off: the sweep compares one model at different delays (with it, the offline
    # smoother estimates the mount from the whole flight, the lagged ones take the start-up window's)
    import dataclasses
    from graph.config import Config
    c = Config()
    config = dataclasses.replace(c, selfcal=dataclasses.replace(c.selfcal, mount=False, imu_offset=False))
    result = run(flight, config, estimators=("smoother_online", "smoother"))
    return lag_sweep(result.frames, flight, config, lags=LAGS, known=result.estimates)


@pytest.mark.slow
def test_accuracy_against_delay_falls_from_online_to_offline_on_the_demo_flight(demo_sweep):
    """Position and rotation RMSE: lag 0 is the online smoother (to rounding); each longer lag
    no worse than the one before (within 2 %: one flight's noise); a tenth of a second already
    buys a tenth; the longest within 5 % of the offline smoother."""
    s = demo_sweep
    print(s.text())
    assert list(s.lags_s) == list(LAGS)
    for key in ("position_rmse_m", "rotation_rmse_deg"):
        y, on, off = s.column(key), s.online[key], s.offline[key]
        assert y[0] == pytest.approx(on, rel=1e-3), key
        assert np.all(y[1:] <= 1.02 * y[:-1]), (key, y)
        assert y[1] < 0.9 * on, key
        assert off <= 1.02 * y.min() and y[-1] <= 1.05 * off, (key, y, off)
    full = s.column("frames_full_lag")
    assert np.all(np.diff(full) < 0) and full[0] == s.rows[0]["frames"] - 1   # longer lags: more of the end


@pytest.mark.slow
def test_lag_sweep_figure_and_dict(demo_sweep):
    from graph.outputs import plots
    d = demo_sweep.to_dict()
    assert json.loads(json.dumps(d)) == d                   # plain JSON
    png = plots.png_bytes(plots.lag_sweep(d))
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_lag_sweep_needs_truth(tmp_path):
    from frontends.sim import trajectory as tr
    from frontends.sim.frames import simulate_frames
    from frontends.sim.simulate import SimOptions, simulate
    flight = simulate(tr.hover(duration=1.0), None, SimOptions(seed=0, images=False))
    with pytest.raises(FlightError, match="needs a flight with truth"):
        lag_sweep(simulate_frames(tr.hover(duration=1.0)).frames, dataclasses.replace(flight, truth=None), lags=(0.5,))


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("lagged") / "fig8.npz"
    assert cli.main(["-q", "simulate", str(path), "--trajectory", "figure8", "--duration", "6", "--seed", "5",
                     "--no-images"]) == 0
    return path


@pytest.mark.slow
def test_run_with_smoother_lagged_lag_and_sweep_writes_the_contract(small_log, tmp_path, capsys):
    out = tmp_path / "out"
    rc = cli.main(["run", str(small_log), "--estimators", "vision", "smoother_online", "smoother_lagged", "smoother",
                   "--lag", "0.5", "--lag-sweep", "0,0.5,1", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "smoother_lagged" in printed and "accuracy against delay" in printed
    m = json.loads((out / "metrics.json").read_text())
    lagged = m["estimates"]["smoother_lagged"]
    assert lagged["lag_s"] == 0.5 and lagged["stats"]["lagged_full_lag"] + lagged["stats"]["lagged_in_window"] == \
        lagged["frames_total"]
    assert lagged["position_rmse_m"] < m["estimates"]["smoother_online"]["position_rmse_m"]
    assert 3 < lagged["nees_pose_mean"] < 12
    assert json.loads((out / "config.json").read_text())["smoother"]["lag_s"] == 0.5
    traj = (out / "trajectories" / "smoother_lagged.csv").read_text().splitlines()
    assert traj[0] == CSV_HEADER and len(traj) == lagged["frames_total"] + 1
    csv = read_trajectory_csv(out / "trajectories" / "smoother_lagged.csv")
    assert np.isfinite(csv["p"]).all() and np.isfinite(csv["v"]).all()
    sweep = m["lag_sweep"]
    assert sweep["lags_s"] == [0.0, 0.5, 1.0] and [r["lag_s"] for r in sweep["rows"]] == [0.0, 0.5, 1.0]
    # the run's own smoother_lagged (lag 0.5) and the sweep's 0.5 s are the same computation
    assert sweep["rows"][1]["position_rmse_m"] == pytest.approx(lagged["position_rmse_m"], rel=1e-9)
    assert sweep["online"]["position_rmse_m"] == m["estimates"]["smoother_online"]["position_rmse_m"]
    assert sweep["offline"]["position_rmse_m"] == m["estimates"]["smoother"]["position_rmse_m"]
    assert (out / "figures" / "lag_sweep.png").is_file()
    html = (out / "report.html").read_text()
    assert "Accuracy against delay" in html and "lag_sweep.png" in html and "smoother_lagged" in html


@pytest.mark.slow
def test_run_without_a_sweep_has_no_sweep_outputs(small_log, tmp_path):
    out = tmp_path / "plain"
    assert cli.main(["-q", "run", str(small_log), "--mode", "online", "--estimators", "smoother_lagged",
                     "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert "lag_sweep" not in m and m["estimates"]["smoother_lagged"]["lag_s"] == 2.0
    assert not (out / "figures" / "lag_sweep.png").exists()


@pytest.mark.parametrize("args, code, message", [
    (["--lag", "-1"], 2, "--lag -1.0: must be >= 0"),
    (["--lag", "nan"], 2, "--lag nan: must be >= 0"),
    (["--lag-sweep", "0,soon"], 2, "'soon' is not a number"),
    (["--mode", "offline", "--estimators", "smoother_lagged"], 2, "cannot run 'smoother_lagged'"),
])
def test_lag_usage_errors(small_log, tmp_path, capsys, args, code, message):
    assert cli.main(["-q", "run", str(small_log), "--out", str(tmp_path / "o"), *args]) == code
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_lag_sweep_on_a_flight_without_truth_is_bad_input(tmp_path, capsys):
    from frontends.logs.npz import load_flight, save_flight
    src = tmp_path / "t.npz"
    assert cli.main(["-q", "simulate", str(src), "--duration", "2", "--no-images"]) == 0
    bare = tmp_path / "bare.npz"
    save_flight(dataclasses.replace(load_flight(src), truth=None), bare)
    assert cli.main(["-q", "run", str(bare), "--lag-sweep", "0,1", "--out", str(tmp_path / "o")]) == 1
    assert "--lag-sweep needs a flight with truth" in capsys.readouterr().err
