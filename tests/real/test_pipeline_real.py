"""The real course flight through the frontends (frontends.pipeline): the course vision estimates
as measurement-level frames."""
import numpy as np

from frontends.pipeline import FramePipeline


def test_real_course_flight(rob6213):
    """The course vision estimates for flight 1: body velocities from the camera-frame ones
    agree with Vicon (DATA.md: ~5 cm/s per axis, which confirms the frame and the adjoint)."""
    from frontends.logs.vision import read_vision
    fl = read_vision(rob6213 / "dataset1_vision.mat", rob6213 / "dataset1_vicon.mat",
                     calib_patches=[("parameters.txt", {"parameters_txt": str(rob6213 / "parameters.txt")})])
    frames = list(FramePipeline(fl).frames())
    assert len(frames) == len(fl) and all(f.tag_pose is not None and f.twist is not None for f in frames)
    truth = fl.truth_at_packets()
    ok = np.all(np.isfinite(truth.v_world), axis=1)
    v_body_truth = np.einsum("nji,nj->ni", truth.R_world_body[ok], truth.v_world[ok])
    v_body = np.array([f.twist.v_body for f in frames])[ok]
    rmse = np.sqrt(np.mean((v_body - v_body_truth) ** 2, axis=0))
    assert np.all(rmse < 0.08), rmse
    # without the extrinsic rotation the agreement is lost
    v_cam = fl.vision.v_cam[ok]
    assert np.sqrt(np.mean((v_cam - v_body_truth) ** 2)) > 2 * rmse.max()
