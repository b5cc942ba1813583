"""The course calibration file ../shared/data/rob6213/parameters.txt: it gives the calibration
DATA.md states, alone and under the patches of a calibration table."""
import numpy as np
import pytest

from frontends.core.calib import Calibration, Camera
from frontends.core.errors import ConfigError
from tests.unit.test_calib import K_DATA_MD, R_BODY_CAM_DATA_MD


def test_parameters_txt_gives_the_data_md_calibration(rob6213):
    cal = Calibration.from_parameters_txt(rob6213 / "parameters.txt")
    np.testing.assert_allclose(cal.camera.K, K_DATA_MD, atol=1e-12)
    np.testing.assert_allclose(cal.T_body_cam[:3, :3], R_BODY_CAM_DATA_MD, atol=1e-12)
    np.testing.assert_allclose(cal.T_body_cam[:3, 3], [-0.04, 0.0, -0.03], atol=1e-12)
    assert (cal.tagmap.rows, cal.tagmap.cols) == (12, 9)
    assert not cal.camera.has_distortion
    assert (cal.camera.width_px, cal.camera.height_px) == (376, 240)
    # the camera looks down when the body is level: optical axis = -z of the body/world
    np.testing.assert_allclose(cal.T_body_cam[:3, :3] @ [0, 0, 1], [0, 0, -1])
    assert np.linalg.det(cal.T_body_cam[:3, :3]) == pytest.approx(1.0)


def test_calibration_from_dict(tmp_path, rob6213):
    cal = Calibration.from_dict({"parameters_txt": str(rob6213 / "parameters.txt"),
                                 "camera": {"dist": [0.1, 0, 0, 0, 0]}, "extrinsics": {"yaw": 0.0},
                                 "tagmap": {"rows": 3, "cols": 2, "col_gaps": [[1, 0.05]]}})
    np.testing.assert_allclose(cal.camera.K, K_DATA_MD)
    assert cal.camera.has_distortion
    np.testing.assert_allclose(cal.T_body_cam[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    assert cal.tagmap.n_tags == 6 and cal.tagmap.col_gaps == ((1, 0.05),)
    with pytest.raises(ConfigError, match="'focal'"):
        Calibration.from_dict({"camera": {"focal": 3}})
    with pytest.raises(ConfigError, match="calibration"):
        Calibration.from_dict({"lens": {}})
    with pytest.raises(ConfigError):
        Calibration(T_body_cam=np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ConfigError):
        Camera(K=np.zeros((3, 3)))
