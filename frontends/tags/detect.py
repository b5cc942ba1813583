"""AprilTag detection in camera images, for logs that carry images but no detections.

``cv2.aruco`` with the board's dictionary (the course mat: AprilTag 36h11) and border width, and
sub-pixel corner refinement. Its corners come in the marker's own order top-left, top-right,
bottom-right, bottom-left (as the marker is drawn); the board says which of p1..p4 each is
(``aruco_order``, ``frontends.core.board``). The mat's tags are drawn upright with their top edge
at x0 (DATA.md), so marker top-left = p4, top-right = p3, bottom-right = p2, bottom-left = p1;
p0 is the intersection of the diagonals (the projective centre: the image of the tag centre,
unlike the corner mean).
"""
from __future__ import annotations

import cv2
import numpy as np

from frontends.core.board import aruco_dictionary
from frontends.core.flight import Tags

__all__ = ["detect_tags", "make_detector", "diagonal_centre"]

_DETECTORS: dict = {}

# The detector's parameters and why (measured): docs/tuning.md.
_THRESH_WIN_PX = 13
_FALLBACK_WIN_PX = 23
_MIN_PERIMETER_RATE = 0.15
_BIT_MARGIN_RATE = 0.3


def make_detector(refine: str = "subpix", thresh_win_px: int = _THRESH_WIN_PX, family: str = "tag36h11",
                  border_bits: int = 1) -> cv2.aruco.ArucoDetector:
    """An ArucoDetector for a tag family (a board's ``family`` and ``border_bits``). refine:
    'subpix' (cornerSubPix on the detected corners), 'apriltag' (aruco's AprilTag-style edge
    refinement) or 'none'. thresh_win_px: the one adaptive threshold window (odd, >= 3; see the
    notes above)."""
    params = cv2.aruco.DetectorParameters()
    params.markerBorderBits = int(border_bits)
    params.adaptiveThreshWinSizeMin = thresh_win_px
    params.adaptiveThreshWinSizeMax = thresh_win_px
    params.minMarkerPerimeterRate = _MIN_PERIMETER_RATE
    params.perspectiveRemoveIgnoredMarginPerCell = _BIT_MARGIN_RATE
    params.cornerRefinementMethod = {"subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                                     "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
                                     "none": cv2.aruco.CORNER_REFINE_NONE}[refine]
    # cornerSubPix window: one module (a black border cell) wide, capped at 8 px. On rendered
    # 36h11 mats (frontends.sim.render, as in tests/unit/test_tagpose.py) OpenCV's default 0.3 module pulls the
    # corners ~0.23 px inwards (the blurred tip of an L-corner) and lets the inner data-bit edges
    # pull some corners by ~1.4 px; one module gives a median error of ~0.12 px, max ~0.2 px;
    # wider windows reach the data bits again.
    params.relativeCornerRefinmentWinSize = 1.0
    params.cornerRefinementWinSize = 8
    params.cornerRefinementMaxIterations = 30
    params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(aruco_dictionary(family), params)


def diagonal_centre(p1234: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals p1-p3 and p2-p4 of quadrilaterals (n, 4, 2) -> (n, 2)."""
    p1234 = np.asarray(p1234, dtype=float)
    a, b, c, d = p1234[:, 0], p1234[:, 1], p1234[:, 2], p1234[:, 3]
    r, q, w = c - a, d - b, b - a
    # a + s r = b + u q  ->  s = (w x q) / (r x q), 2-D cross products in plain arithmetic
    # (np.cross and its 3-D homogeneous lines cost ~0.1 ms a frame, a tenth of the detection)
    den = r[:, 0] * q[:, 1] - r[:, 1] * q[:, 0]
    num = w[:, 0] * q[:, 1] - w[:, 1] * q[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = a + (num / den)[:, None] * r
    if not np.isfinite(centre).all():
        # parallel diagonals cannot happen for a convex quad; fall back to the mean anyway
        centre = np.where(np.isfinite(centre), centre, p1234.mean(axis=1))
    return centre


def detect_tags(image, calib, detector: cv2.aruco.ArucoDetector | None = None) -> Tags:
    """Detect the board's tags in one image -> ``Tags`` (ids (n,), corners_px (n, 5, 2) p0..p4).

    image: (H, W) uint8 grey (RGB and other dtypes are converted). Ids that are not on the mat
    (``calib.tagmap``) are dropped; so are duplicate ids (both copies: one of them is wrong and
    nothing tells which). detector: one pass of that detector; None: ``make_detector()``, and
    when it finds no tag of the mat a second pass with a ``_FALLBACK_WIN_PX`` threshold window.
    """
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if img.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if detector is not None:
        return _tags(*detector.detectMarkers(img)[:2], calib)
    board = calib.tagmap
    key = (board.family, board.border_bits)
    if key not in _DETECTORS:      # one pair per tag family and border width
        _DETECTORS[key] = (make_detector(family=board.family, border_bits=board.border_bits),
                           make_detector(thresh_win_px=_FALLBACK_WIN_PX, family=board.family,
                                         border_bits=board.border_bits))
    default, fallback = _DETECTORS[key]
    tags = _tags(*default.detectMarkers(img)[:2], calib)
    if len(tags) == 0:
        tags = _tags(*fallback.detectMarkers(img)[:2], calib)
    return tags


def _tags(corners, ids, calib) -> Tags:
    """detectMarkers output -> Tags of the mat: sorted ids, duplicates dropped, p0..p4."""
    if ids is None or len(ids) == 0:
        return Tags.empty()
    ids = ids.ravel().astype(int)
    quads = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    order = np.argsort(ids, kind="stable")
    ids, quads = ids[order], quads[order]
    # duplicate ids are neighbours once sorted (cheaper than np.unique + np.isin for a few tags)
    same = ids[1:] == ids[:-1]
    dup = np.zeros(ids.size, bool)
    dup[1:] |= same
    dup[:-1] |= same
    keep = np.asarray(calib.tagmap.contains(ids), bool) & ~dup
    if not keep.any():
        return Tags.empty()
    ids, quads = ids[keep], quads[keep]
    p1234 = quads[:, calib.tagmap.p_index_of_aruco]
    out = np.empty((len(ids), 5, 2))
    out[:, 0] = diagonal_centre(p1234)
    out[:, 1:] = p1234
    return Tags(ids, out)
