"""AprilTag detection (frontends.tags.detect) on drawn markers: duplicate and off-mat ids are
dropped; the diagonal centre equals the intersection of the homogeneous diagonal lines (on
rendered flights: tests/flights/test_detect.py)."""
import cv2
import numpy as np

from frontends.core.calib import Calibration
from frontends.sim.render import aruco_dictionary
from frontends.tags.detect import detect_tags, diagonal_centre, make_detector


def _canvas_with_markers(ids, side=64):
    img = np.full((240, 376), 230, np.uint8)
    d = aruco_dictionary()
    for j, i in enumerate(ids):
        m = cv2.aruco.generateImageMarker(d, int(i), side, borderBits=1)
        r, c = 40 + (j // 4) * (side + 40), 20 + (j % 4) * (side + 26)
        img[r:r + side, c:c + side] = np.where(m > 128, 230, 25)
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def test_duplicate_and_off_mat_ids_are_dropped():
    calib = Calibration()
    n = calib.tagmap.n_tags
    img = _canvas_with_markers([5, 9, 5, n + 3, 2])
    everything = make_detector().detectMarkers(img)[1].ravel()
    assert sorted(everything.tolist()) == sorted([5, 9, 5, n + 3, 2])   # all drawn tags are seen
    tags = detect_tags(img, calib)
    assert tags.ids.tolist() == [2, 9]                 # both copies of 5 and the off-mat id gone
    assert tags.corners_px.shape == (2, 5, 2)
    # no tag at all, and only duplicates: empty
    assert len(detect_tags(np.full((240, 376), 230, np.uint8), calib)) == 0
    assert len(detect_tags(_canvas_with_markers([7, 7]), calib)) == 0


def test_diagonal_centre_equals_the_homogeneous_line_intersection():
    rng = np.random.default_rng(3)
    # random convex quads: corners at increasing angles around a centre
    ang = np.sort(rng.uniform(0, 2 * np.pi, (200, 4)), axis=1)
    rad = rng.uniform(5, 60, (200, 4))
    q = rng.uniform(0, 300, (200, 1, 2)) + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    h = np.concatenate([q, np.ones((200, 4, 1))], axis=-1)
    c = np.cross(np.cross(h[:, 0], h[:, 2]), np.cross(h[:, 1], h[:, 3]))
    ok = np.abs(c[:, 2]) > 1e-6 * np.abs(c[:, :2]).max(axis=1)
    np.testing.assert_allclose(diagonal_centre(q)[ok], c[ok, :2] / c[ok, 2:], rtol=0, atol=1e-7)
    # a degenerate quad (all corners at one point): the mean, not nan
    deg = np.full((1, 4, 2), 7.0)
    np.testing.assert_array_equal(diagonal_centre(deg), [[7.0, 7.0]])
