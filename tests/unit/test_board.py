"""Boards: the course mat and any other board through one interface (tag pose, detector,
renderer, simulator, the [calibration] round trip), Kalibr aprilgrids, TagSLAM tag poses, the
cv2.aruco corner order of prints, and board files' one-line errors."""
import cv2
import numpy as np
import pytest

from frontends.core.board import Board, aruco_dictionary, measure_aruco_order
from frontends.core.boardfiles import read_board_file
from frontends.core.calib import Calibration, TagMap
from frontends.core.errors import ConfigError
from frontends.core.geometry import euler_to_R, inv_T, make_T, pose_error, so3_exp, so3_log
from frontends.sim.render import MatRenderer
from frontends.tags.detect import detect_tags
from frontends.tags.pose import estimate_tag_pose

KALIBR_APRILGRID = """target_type: 'aprilgrid' #gridtype
tagCols: 6               #number of apriltags
tagRows: 6               #number of apriltags
tagSize: 0.088           #size of apriltag, edge to edge [m]
tagSpacing: 0.3          #ratio of space between tags to tagSize
"""

TAGSLAM = """tagslam_parameters:
  optimizer_mode: fast
body_defaults:
  position_noise: 0.05
  rotation_noise: 0.01
default_body: lab
bodies:
 - lab:
     is_static: true
     default_tag_size: 0.12
     pose:
       position: {x: 1.0, y: 0.0, z: 0.0}
       rotation: {x: 0.0, y: 0.0, z: 0.0}
     type: simple
     tags:
     - id: 3
       size: 0.16
       pose:
         position: {x: 0.5, y: 0.25, z: 0.0}
         rotation: {x: 0.0, y: 0.0, z: 1.5707963267948966}
         position_noise: {x: 0.0001, y: 0.0001, z: 0.0001}
         rotation_noise: {x: 1.0e-05, y: 1.0e-05, z: 1.0e-05}
     - id: 9
       pose:
         position: {x: 0, y: 0, z: 0}
         rotation: {x: 0, y: 0, z: 0}
 - rig:
     is_static: false
     type: simple
     odom_frame_id: body_rig
"""


def test_course_mat_as_a_board_is_the_same_board():
    tm = TagMap()
    b = Board.from_board(tm)
    ids = np.array([0, 11, 12, 50, 107])
    np.testing.assert_array_equal(b.corners_world(ids), tm.corners_world(ids))
    assert b.contains([107, 108]).tolist() == tm.contains([107, 108]).tolist() == [True, False]
    assert b.extent == pytest.approx(tm.extent) and b.aruco_order == tm.aruco_order == (4, 3, 2, 1)
    # its tag frame: x along p1->p2 = world y, y along p1->p4 = -world x, z up
    np.testing.assert_allclose(b.T_world_tag(0)[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # as a list of tag poses it is the same board again
    b2 = Board.from_tag_poses([(i, tm.tag_size, b.T_world_tag(i)) for i in b.ids])
    np.testing.assert_allclose(b2.corners, b.corners, atol=1e-12)


def test_aprilgrid_matches_kalibrs_grid_points():
    """Kalibr createGridPoints: point (r, c) of the 2R x 2C grid at x = (c // 2)(1 + spacing) size
    + (c % 2) size, y likewise with r; tag id's corners are the grid indices base, base + 1,
    base + 2C + 1, base + 2C with base = (id // C) 4C + (id % C) 2."""
    R, C, s, sp = 6, 6, 0.088, 0.3
    g = Board.aprilgrid(R, C, s, sp)
    pts = np.array([[(c // 2) * (1 + sp) * s + (c % 2) * s, (r // 2) * (1 + sp) * s + (r % 2) * s, 0.0]
                    for r in range(2 * R) for c in range(2 * C)])
    for tid in (0, 1, 5, 6, 35):
        base = (tid // C) * 4 * C + (tid % C) * 2
        np.testing.assert_allclose(g.corners_world([tid])[0, 1:], pts[[base, base + 1, base + 2 * C + 1, base + 2 * C]],
                                   atol=1e-12)
    assert g.extent == pytest.approx((6 * s + 5 * sp * s, 6 * s + 5 * sp * s))
    assert g.tag_size_of(7) == pytest.approx(s) and g.border_bits == 2
    np.testing.assert_allclose(g.T_world_tag(7)[:3, :3], np.eye(3), atol=1e-12)


def _kalibr_printed_tag(cell=20):
    """Tag 0 drawn as kalibr_create_target_pdf draws it: a 2-bit border, code bit (6i + j) clear ->
    black, the 6x6 matrix turned by 180 degrees, row 0 at the top of the page. Kalibr's t36h11[0]
    is 0xd5d628584."""
    code = 0xd5d628584
    M = np.array([[0 if code & (1 << (6 * i + j)) else 1 for j in range(6)] for i in range(6)])
    tag = np.zeros((10, 10), np.uint8)
    tag[2:8, 2:8] = np.where(np.rot90(M, 2) == 1, 0, 255)
    img = np.full((14 * cell, 14 * cell), 255, np.uint8)
    img[2 * cell:12 * cell, 2 * cell:12 * cell] = np.kron(tag, np.ones((cell, cell), np.uint8))
    return img


def test_aruco_corner_order_of_a_kalibr_print_and_of_opencvs_marker():
    assert measure_aruco_order(_kalibr_printed_tag(), 0, border_bits=2) == Board.aprilgrid(6, 6, 0.088, 0.3).aruco_order \
        == (2, 1, 4, 3)
    marker = cv2.aruco.generateImageMarker(aruco_dictionary("tag36h11"), 7, 200, borderBits=1)
    marker = cv2.copyMakeBorder(marker, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    assert measure_aruco_order(marker, 7) == TagMap().aruco_order == (4, 3, 2, 1)


def test_kalibrs_code_is_opencvs_apriltag_36h11_code():
    img = cv2.aruco.generateImageMarker(aruco_dictionary("tag36h11"), 0, 8, borderBits=1)
    bits = (np.rot90(img[1:7, 1:7], 2) > 127).astype(int).ravel()
    assert int("".join(map(str, bits)), 2) == 0xd5d628584


def test_read_kalibr_aprilgrid_file(tmp_path):
    (tmp_path / "april_6x6.yaml").write_text(KALIBR_APRILGRID)
    b = read_board_file(tmp_path / "april_6x6.yaml")
    np.testing.assert_allclose(b.corners, Board.aprilgrid(6, 6, 0.088, 0.3).corners)
    assert b.n_tags == 36 and b.aruco_order == (2, 1, 4, 3) and b.name == "april_6x6"


def test_read_tagslam_file(tmp_path):
    (tmp_path / "tagslam.yaml").write_text(TAGSLAM)
    b = read_board_file(tmp_path / "tagslam.yaml")
    assert b.ids.tolist() == [3, 9] and b.name == "lab"
    c3 = b.corners_world([3])[0]
    np.testing.assert_allclose(c3[0], [1.5, 0.25, 0.0], atol=1e-12)                 # body pose + tag pose
    np.testing.assert_allclose(c3[1], [1.5 + 0.08, 0.25 - 0.08, 0.0], atol=1e-12)   # Rz(90) (-h, -h)
    assert b.tag_size_of(9) == pytest.approx(0.12)                                   # default_tag_size
    np.testing.assert_allclose(so3_log(b.T_world_tag(3)[:3, :3]), [0, 0, np.pi / 2], atol=1e-12)


def test_tagslam_board_body_is_an_aprilgrid_layout(tmp_path):
    (tmp_path / "b.yaml").write_text("bodies:\n - grid:\n     is_static: true\n     type: board\n     board:\n"
                                     "       tag_start_id: 0\n       tag_size: 0.088\n       tag_spacing: 0.3\n"
                                     "       tag_rows: 6\n       tag_columns: 6\n")
    b = read_board_file(tmp_path / "b.yaml")
    g = Board.aprilgrid(6, 6, 0.088, 0.3)
    np.testing.assert_allclose(b.corners - b.corners[0, 1], g.corners - g.corners[0, 1], atol=1e-12)


@pytest.mark.parametrize("text, expect", [
    (KALIBR_APRILGRID.replace("tagSpacing: 0.3", "tagSpacing: 26.4"), "tagSpacing: 26.4 is a ratio of tagSize"),
    (KALIBR_APRILGRID.replace("tagCols", "tagColumns"), "tagColumns: unknown key"),
    (KALIBR_APRILGRID.replace("'aprilgrid'", "checkerboard"), "target_type: 'checkerboard' is not a tag board"),
    (KALIBR_APRILGRID.replace("tagRows: 6", "tagRows: 6.5"), "tagRows: expected an integer"),
    (KALIBR_APRILGRID + "family: tag99h1\n", "tag family 'tag99h1' is not one cv2.aruco knows"),
    (TAGSLAM.replace("     default_tag_size: 0.12\n", ""), "bodies.lab.tags[1].size: missing"),
    (TAGSLAM.replace("     - id: 9", "     - id: 3"), "tag id 3 appears 2 times"),
    (TAGSLAM.replace("position_noise: {x", "positon_noise: {x"), "bodies.lab.tags[0].pose.positon_noise: unknown key"),
    (TAGSLAM.replace("rotation: {x: 0.0, y: 0.0, z: 1.57", "rotation: {x: 0.3, y: 0.0, z: 1.57"),
     "tag 3 is not on the world plane z = 0"),
    ("camera: 1\n", "not a board file"),
])
def test_board_file_errors_are_one_line(tmp_path, text, expect):
    p = tmp_path / "board.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        read_board_file(p)
    assert expect in str(e.value) and "\n" not in str(e.value) and str(e.value).startswith(str(p)), str(e.value)


def test_boards_refuse_what_no_detector_reads():
    with pytest.raises(ConfigError, match="beyond the 30 codes of tag16h5"):
        Board.aprilgrid(6, 6, 0.1, 0.3, family="tag16h5")
    b = Board.aprilgrid(1, 1, 0.1, 0.3)
    mirrored = b.corners[:, [0, 2, 1, 4, 3]]
    with pytest.raises(ConfigError, match="run clockwise seen from \\+z"):
        Board(b.ids, mirrored)


def test_calibration_round_trip_covers_the_board(tmp_path):
    from frontends.logs.npz import load_flight, save_flight
    from frontends.core.flight import Flight, Tags
    g = Board.aprilgrid(3, 4, 0.088, 0.25, first_id=5)
    cal = Calibration.default().patched({"board": g.to_table()}, "test")
    back = Calibration.from_dict(cal.to_dict())
    np.testing.assert_array_equal(back.tagmap.corners, g.corners)
    np.testing.assert_array_equal(back.tagmap.ids, g.ids)
    assert (back.tagmap.family, back.tagmap.border_bits, back.tagmap.aruco_order) == (g.family, 2, (2, 1, 4, 3))
    assert "tagmap" not in cal.to_dict() and "board" in cal.to_dict()
    f = Flight("x", np.array([0.0, 0.1]), [Tags.empty(), Tags.empty()], calib=cal)
    save_flight(f, tmp_path / "f.npz")
    np.testing.assert_array_equal(load_flight(tmp_path / "f.npz").calib.tagmap.corners, g.corners)
    (tmp_path / "g.yaml").write_text(KALIBR_APRILGRID)
    by_file = Calibration.default().patched({"board": {"file": str(tmp_path / "g.yaml")}}, "cfg")
    assert by_file.tagmap.n_tags == 36 and dict(by_file.sources)["tagmap"] == "cfg"
    with pytest.raises(ConfigError, match="give tagmap .* or board, not both"):
        Calibration.default().patched({"board": g.to_table(), "tagmap": {"rows": 2}}, "x")


BOARDS = {
    "aprilgrid, exact texels": Board.aprilgrid(6, 6, 0.088, 0.25),
    "aprilgrid, Kalibr's 0.3 spacing": Board.aprilgrid(6, 6, 0.088, 0.3),
    "tags turned by any angle": Board.from_tag_poses(
        [(i, 0.12, make_T(so3_exp([0, 0, 0.3 * i]), [0.3 * (i % 3), 0.3 * (i // 3), 0])) for i in range(9)]),
    "course mat": TagMap(),
}


@pytest.mark.parametrize("name", BOARDS)
def test_render_detect_pose_close_the_loop_on_any_board(name):
    """Rendered as the board says (markers turned by aruco_order, its border width), detected with
    its family, border and corner order: the corners are the projections of the board's own, and
    the tag pose is the camera's to within its covariance."""
    board = BOARDS[name]
    cal = Calibration(tagmap=board)
    c = board.centre
    T_world_body = make_T(euler_to_R([0.02, -0.03, 0.3]), [c[0], c[1], 0.7 if board.n_tags < 50 else 1.0])
    T_world_cam = T_world_body @ cal.T_body_cam
    img = MatRenderer(cal).render(T_world_cam, noise_sigma=0.0)
    tags = detect_tags(img, cal)
    assert len(tags) >= (3 if board.n_tags < 50 else 5)
    T = inv_T(T_world_cam)
    px = cal.camera.project(board.corners_world(tags.ids).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]).reshape(-1, 5, 2)
    assert np.abs(px - tags.corners_px).max() < 0.4
    pose, why = estimate_tag_pose(0.0, tags.ids, tags.corners_px, cal)
    assert pose is not None, why
    e = pose_error(pose.T_world_body, T_world_body)
    assert e @ np.linalg.solve(pose.cov, e) < 22.5                     # chi2(6) 99.9 %: the pose and its covariance


def test_tag_pose_on_a_board_with_id_holes():
    ids = np.array([3, 40, 41, 200])
    b = Board.from_tag_poses([(i, 0.1, make_T(np.eye(3), [0.25 * k, 0.1 * (k % 2), 0])) for k, i in enumerate(ids)])
    cal = Calibration(tagmap=b)
    T_world_body = make_T(euler_to_R([0.0, 0.0, 0.2]), [0.4, 0.05, 0.8])
    T = inv_T(T_world_body @ cal.T_body_cam)
    use = np.array([3, 40, 200, 41, 150])                  # 150 is in a hole of the ids
    known = use[b.contains(use)]
    px = cal.camera.project(b.corners_world(known).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]).reshape(-1, 5, 2)
    px = np.concatenate([px, px[:1] + 5.0])
    pose, why = estimate_tag_pose(0.0, use, px, cal)
    assert pose is not None and [(w.reason, w.detail) for w in why] == [("ids not on the mat dropped", "[150]")], why
    np.testing.assert_allclose(pose.T_world_body, T_world_body, atol=1e-6)
