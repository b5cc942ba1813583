"""The main job on the real course flight: `tagsmooth run` on the course vision estimates and
Vicon writes the output contract, its metrics agree with an independent computation from the
CSVs and the raw truth files; the README's configuration example (it points at the course's
parameters.txt) is valid."""
import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from graph.app import cli
from tests.system.test_cli import CONTRACT, _check_contract, _csv


@pytest.mark.slow
@pytest.mark.system
def test_real_flight_metrics_agree_with_an_independent_computation(rob6213, tmp_path):
    out = tmp_path / "real"
    rc = cli.main(["-q", "run", str(rob6213 / "dataset1_vision.mat"), "--truth", str(rob6213 / "dataset1_vicon.mat"),
                   "--out", str(out)])
    assert rc == 0
    m = _check_contract(out)
    assert m["has_truth"] is True
    # Independent truth: the Vicon file as scipy reads it, x y z roll pitch yaw vx vy vz (ZYX)
    vicon = scipy.io.loadmat(rob6213 / "dataset1_vicon.mat")
    tv, vv = vicon["time"].ravel(), vicon["vicon"]
    R_true = Rotation.from_euler("ZYX", vv[5::-1][:3].T)  # rows yaw, pitch, roll
    for n in CONTRACT:
        t, p, q, v = _csv(out / "trajectories" / f"{n}.csv")
        assert len(t) == len(tv) == 864
        np.testing.assert_allclose(t, tv, atol=1e-9)
        ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
        pos = np.sqrt(np.mean(np.sum((p[ok] - vv[0:3].T[ok]) ** 2, axis=1)))
        ang = (Rotation.from_quat(q[ok], scalar_first=True).inv() * R_true[ok]).magnitude()
        rot = np.degrees(np.sqrt(np.mean(ang**2)))
        okv = ok & np.all(np.isfinite(v), axis=1)
        vel = np.sqrt(np.mean(np.sum((v[okv] - vv[6:9].T[okv]) ** 2, axis=1)))
        e = m["estimates"][n]
        assert e["frames"] == int(ok.sum())
        assert e["position_rmse_m"] == pytest.approx(pos, rel=1e-6)
        assert e["rotation_rmse_deg"] == pytest.approx(rot, rel=1e-5)
        assert e["velocity_rmse_mps"] == pytest.approx(vel, rel=1e-6)
    # what issue 4 asks of the real flight (no IMU)
    E = m["estimates"]
    assert E["smoother"]["velocity_rmse_mps"] <= 0.6 * E["vision"]["velocity_rmse_mps"]
    assert E["smoother"]["position_rmse_m"] <= E["vision"]["position_rmse_m"]
    assert E["smoother"]["rotation_rmse_deg"] <= E["vision"]["rotation_rmse_deg"]
    for k in ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps"):
        assert E["smoother"][k] < E["ekf"][k]


def test_readme_config_example_is_valid(rob6213, monkeypatch, tmp_path):
    """The TOML example in the README parses, and the config it describes is the one used."""
    import re

    from graph.config import Config
    from tests.conftest import ROOT

    toml = re.search(r"```toml\n(.*?)```", (ROOT / "README.md").read_text(), re.S).group(1)
    (tmp_path / "ex.toml").write_text(toml)
    monkeypatch.chdir(ROOT)       # its parameters_txt path is relative to the repository
    c = Config.load(tmp_path / "ex.toml")
    assert c.ekf.variant == "filter1" and c.smoother.lag_s == 2.0
    from frontends.core.calib import Calibration
    cal = Calibration.from_dict(c.calibration)
    assert cal.camera.has_distortion and cal.tagmap.n_tags == 108
