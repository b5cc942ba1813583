"""Detection + tag pose (frontends.tags) on the images of a simulated flight: accurate, with a
covariance that is not overconfident (the tag pose from given corners: tests/unit/test_tagpose.py)."""
import numpy as np
import pytest
from scipy.stats import chi2

from frontends.core.geometry import make_T, pose_error
from frontends.tags.detect import detect_tags
from frontends.tags.pose import estimate_tag_pose


@pytest.mark.slow
def test_pose_from_simulated_images_is_accurate_and_its_nees_is_reported():
    """Detection + tag pose on the images `simulate` renders (blur, sensor noise)."""
    from frontends.sim import trajectory
    from frontends.sim.simulate import SimOptions, simulate
    fl = simulate(trajectory.figure_eight(duration=3.0), opts=SimOptions(seed=4, jitter=False))
    T_true = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
    pos, rot, nees = [], [], []
    for k in range(0, len(fl), 2):
        tags = detect_tags(fl.images[k], fl.calib)
        tp, why = estimate_tag_pose(fl.t[k], tags.ids, tags.corners_px, fl.calib)
        assert tp is not None, why
        e = pose_error(tp.T_world_body, T_true[k])
        pos.append(np.linalg.norm(e[3:]))
        rot.append(np.linalg.norm(e[:3]))
        nees.append(e @ np.linalg.solve(tp.cov, e))
    print(f"\n[detected corners] position RMSE {1e3 * np.sqrt(np.mean(np.square(pos))):.1f} mm, "
          f"rotation RMSE {np.degrees(np.sqrt(np.mean(np.square(rot)))):.3f} deg, "
          f"mean NEES {np.mean(nees):.2f} over {len(nees)} frames")
    assert np.sqrt(np.mean(np.square(pos))) < 0.01
    assert np.degrees(np.sqrt(np.mean(np.square(rot)))) < 0.5
    # the detector is better than the 0.5 px the covariance assumes: conservative, not overconfident
    assert np.mean(nees) < chi2.ppf(0.975, 6 * len(nees)) / len(nees)
