"""The command line over the new formats: `tagsmooth simulate OUT` picks its writer from OUT,
`tagsmooth run` reads each format by content and writes the outputs other tools read (TUM,
truth, covariances, --bag), a non-course board runs with --board, evo reproduces metrics.json,
and bad input in each new format gets one line naming the file and the problem."""
import io
import json
import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from frontends.logs.bagio import BagWriter
from graph.app.cli import main

pytestmark = [pytest.mark.system, pytest.mark.slow]

SIM = ["--trajectory", "lawnmower", "--duration", "6", "--rate", "25", "--no-jitter", "--seed", "2"]


def cli(capsys, *args):
    rc = main([*map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """One simulated flight per writer, through `tagsmooth simulate`."""
    d = tmp_path_factory.mktemp("logs")
    for out, extra in (("euroc", []), ("ros2", ["--format", "ros2"]), ("flight.bag", []), ("flight.mat", [])):
        assert main(["-q", "simulate", str(d / out), *SIM, *extra]) == 0
    return d


def test_simulate_picks_the_writer_from_out(logs):
    assert (logs / "euroc" / "mav0" / "imu0" / "data.csv").is_file()
    assert (logs / "ros2" / "metadata.yaml").is_file() and list((logs / "ros2").glob("*.mcap"))
    assert (logs / "flight.bag").read_bytes()[:12] == b"#ROSBAG V2.0"
    imu_rows = len((logs / "euroc" / "mav0" / "imu0" / "data.csv").read_text().splitlines()) - 1
    cam_rows = len((logs / "euroc" / "mav0" / "cam0" / "data.csv").read_text().splitlines()) - 1
    assert cam_rows == 150 and abs(imu_rows - (200 * 5.96 + 2)) < 1     # 25 Hz camera, 200 Hz IMU over its 5.96 s and more


@pytest.mark.parametrize("log", ["euroc", "ros2", "flight.bag"])
def test_run_reads_each_format_and_writes_what_tools_read(logs, tmp_path, capsys, log):
    out, bag = tmp_path / "out", tmp_path / "odometry"
    rc, stdout, stderr = cli(capsys, "run", logs / log, "--out", out, "--bag", bag)
    assert rc == 0, stderr
    m = json.loads((out / "metrics.json").read_text())
    names = ("vision", "ekf", "smoother_online", "smoother")
    files = {p.name for p in (out / "trajectories").iterdir()}
    assert files >= {f"{n}.{x}" for n in names for x in ("csv", "tum")} | {"truth.csv", "truth.tum"}
    assert {f"{n}.cov.npz" for n in ("ekf", "smoother")} <= files and "smoother.ov_eval.txt" in files
    e = m["estimates"]["smoother"]
    assert e["position_rmse_m"] < 0.002 and e["aligned"]["position_rmse_m"] <= e["position_rmse_m"]
    assert e["nees_truth_noise"]["pose"]["verdict"] in ("consistent", "overconfident", "conservative")
    assert m["truth"]["time_offset"]["signal"] == "gyro |omega|" and abs(m["truth"]["time_offset"]["offset_s"]) < 0.005
    # the console says it, with the chi2 verdict; so does the report
    assert "aligned (SE(3), Umeyama" in stdout and "[" in stdout and "truth time offset" in stdout
    assert any(w in stdout for w in ("consistent", "overconfident", "conservative"))
    assert "NEES with the truth" in (out / "report.html").read_text()
    from graph.outputs.odometry import read_odometry_bag
    got = read_odometry_bag(bag)
    assert set(got) == {f"/tagsmooth/{n}/odometry" for n in (*names, "truth")}
    np.testing.assert_allclose(got["/tagsmooth/smoother/odometry"]["p"],
                               np.loadtxt(out / "trajectories" / "smoother.tum")[:, 1:4], atol=2e-9)
    # a second run replaces the bag it wrote
    assert cli(capsys, "run", logs / log, "--out", out, "--bag", bag, "--estimators", "ekf")[0] == 0
    assert set(read_odometry_bag(bag)) == {"/tagsmooth/ekf/odometry", "/tagsmooth/truth/odometry"}


def test_bag_output_is_checked_before_any_work(logs, tmp_path, capsys):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    (theirs / "notes.txt").write_text("mine")
    rc, _, err = cli(capsys, "run", logs / "ros2", "--out", tmp_path / "out", "--bag", theirs)
    assert rc == 1 and "exists and is not a bag tagsmooth wrote" in err and not (tmp_path / "out").exists()
    rc, _, err = cli(capsys, "run", logs / "ros2", "--out", tmp_path / "out", "--bag", tmp_path / "out" / "odo")
    assert rc == 1 and "--bag inside --out" in err


APRILGRID = "target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n"


def test_a_non_course_board_end_to_end_with_board(tmp_path, capsys):
    (tmp_path / "april_6x6.yaml").write_text(APRILGRID)
    board = tmp_path / "april_6x6.yaml"
    assert main(["-q", "simulate", str(tmp_path / "grid"), "--board", str(board), "--trajectory", "figure8",
                 "--duration", "8", "--rate", "25", "--no-jitter"]) == 0
    rc, stdout, err = cli(capsys, "run", tmp_path / "grid", "--board", board, "--out", tmp_path / "out")
    assert rc == 0, err
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["estimates"]["smoother"]["position_rmse_m"] < 0.001
    assert m["summary"]["frames_with_tags"] == 0       # detected in the images, as a EuRoC folder has no tags
    rc, _, err = cli(capsys, "run", tmp_path / "grid", "--out", tmp_path / "out2")      # the course mat: no tag
    assert rc == 1 and "no frame gave a tag pose" in err


EVO = os.environ.get("TAGSMOOTH_EVO_BIN") or (str(Path(shutil.which("evo_ape")).parent) if shutil.which("evo_ape") else "")


def _evo_ape(tmp, ref, est, *args):
    out = tmp / f"res{len(list(tmp.glob('res*.zip')))}.zip"
    env = {**os.environ, "HOME": str(tmp), "MPLBACKEND": "Agg"}        # evo writes ~/.evo/settings.json
    r = subprocess.run([str(Path(EVO) / "evo_ape"), "tum", str(ref), str(est), *args, "--save_results", str(out),
                        "--no_warnings"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    with zipfile.ZipFile(out) as z:
        stats = json.loads(z.read("stats.json"))
        T = np.load(io.BytesIO(z.read("alignment_transformation_sim3.npy")), allow_pickle=False) \
            if "alignment_transformation_sim3.npy" in z.namelist() else None
    return stats, T


@pytest.mark.skipif(not EVO, reason="evo (GPL, never a dependency) not installed: set TAGSMOOTH_EVO_BIN to the bin "
                                    "folder of a test-only venv with evo")
@pytest.mark.parametrize("log", ["flight.mat", "euroc"])
def test_evo_ape_reproduces_the_metrics(logs, tmp_path, capsys, log):
    """evo_ape on truth.tum and <name>.tum as they are: its RMSE is metrics.json's position RMSE
    (1e-6), with -a the aligned one, and its alignment the one metrics.json reports."""
    out = tmp_path / "out"
    assert cli(capsys, "run", logs / log, "--out", out)[0] == 0
    m = json.loads((out / "metrics.json").read_text())
    tr = out / "trajectories"
    for name in ("smoother", "ekf"):
        stats, _ = _evo_ape(tmp_path, tr / "truth.tum", tr / f"{name}.tum")
        assert stats["rmse"] == pytest.approx(m["estimates"][name]["position_rmse_m"], abs=1e-6)
        stats, T = _evo_ape(tmp_path, tr / "truth.tum", tr / f"{name}.tum", "-a")
        al = m["estimates"][name]["aligned"]
        assert stats["rmse"] == pytest.approx(al["position_rmse_m"], abs=1e-6)
        np.testing.assert_allclose(np.array(al["alignment"]["T_truth_est"]), T, atol=1e-6)


# ---- bad input in each new format: one line naming the file and the problem, exit 1 -------------
def _two_imus(logs, tmp):
    from frontends.logs import read_flight
    fl = read_flight(logs / "ros2")
    p = tmp / "two_imus"
    with BagWriter(p) as bw:
        m = bw.msgs
        ci, a, b = (bw.add("/cam0/image_raw", "sensor_msgs/msg/Image"), bw.add("/imu0", "sensor_msgs/msg/Imu"),
                    bw.add("/mavros/imu/data", "sensor_msgs/msg/Imu"))
        for k in range(3):
            n = int(round(fl.t[k] * 1e9))
            bw.write(ci, n, m.image(n, "cam0", fl.images[k]))
            bw.write(a, n, m.imu(n, "imu0", fl.imu.gyro[k], fl.imu.accel[k]))
            bw.write(b, n, m.imu(n, "fcu", fl.imu.gyro[k], fl.imu.accel[k]))
    return [p], p, "2 IMU topics (/imu0, /mavros/imu/data): name one with --topics imu=TOPIC"


def _no_image(logs, tmp):
    p = tmp / "imu_only.bag"
    with BagWriter(p, version=1) as bw:
        c = bw.add("/imu0", "sensor_msgs/msg/Imu")
        bw.write(c, 1000, bw.msgs.imu(1000, "imu0", [0, 0, 0], [0, 0, 9.81]))
    return [p], p, "no image topic (sensor_msgs/Image or CompressedImage); topics: /imu0"


def _no_mav0(logs, tmp):
    (tmp / "folder").mkdir()
    (tmp / "folder" / "cam0.csv").write_text("x")
    return [tmp / "folder"], tmp / "folder", "neither an EuRoC/ASL log (no mav0/ inside) nor a ROS 2 bag"


def _sensor_yaml_key(logs, tmp):
    shutil.copytree(logs / "euroc", tmp / "euroc")
    y = tmp / "euroc" / "mav0" / "cam0" / "sensor.yaml"
    y.write_text(y.read_text().replace("intrinsics", "intrinsic"))
    return [tmp / "euroc"], y, "intrinsic: unknown key (did you mean 'intrinsics'?)"


def _calib_key(logs, tmp):
    from frontends.core.calib import Calibration
    from frontends.core.calibfiles import kalibr_camchain_text
    p = tmp / "camchain-imucam.yaml"
    p.write_text(kalibr_camchain_text(Calibration.default()).replace("intrinsics", "intrinsic"))
    return [logs / "ros2", "--calib", p], p, "cam0.intrinsic: unknown key (did you mean 'intrinsics'?)"


def _board_key(logs, tmp):
    p = tmp / "grid.yaml"
    p.write_text(APRILGRID.replace("tagCols", "tagColumns"))
    return [logs / "ros2", "--board", p], p, "tagColumns: unknown key (did you mean 'tagCols'?)"


def _bad_topic(logs, tmp):
    return [logs / "ros2", "--topics", "imu=/imu9"], logs / "ros2", "--topics imu=/imu9: no such topic"


@pytest.mark.parametrize("case", [_two_imus, _no_image, _no_mav0, _sensor_yaml_key, _calib_key, _board_key, _bad_topic],
                         ids=lambda c: c.__name__[1:])
def test_bad_input_in_each_new_format_is_one_line(logs, tmp_path, capsys, case):
    args, named, problem = case(logs, tmp_path)
    rc, _, err = cli(capsys, "-q", "run", *args, "--out", tmp_path / "out")
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1, err
    assert lines[0].startswith("tagsmooth: error: ") and str(named) in lines[0] and problem in lines[0], lines[0]
    assert not (tmp_path / "out").exists()


def test_topics_on_a_log_that_is_no_bag_is_a_usage_error(logs, tmp_path, capsys):
    rc, _, err = cli(capsys, "-q", "run", logs / "flight.mat", "--topics", "imu=/imu0", "--out", tmp_path / "out")
    assert rc == 2 and "--topics applies to ROS bags" in err
