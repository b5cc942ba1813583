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

# Speed (issue 6). detectMarkers costs one adaptive threshold + findContours per threshold window
# (~0.35 ms each here), then polygon fitting, bit sampling and the dictionary look-up per candidate
# quad, then cornerSubPix (~0.1 ms). Measured with tests/bench_detect.py (old and new alternately
# on each image, one core) on rendered 376x240 flights: the 60 s figure-eight at 1.0-1.1 m,
# figure-eights at 0.5, 1.2-1.4 and 1.5-1.9 m, a faster one with larger tilts, a fast yaw; and on
# images degraded on purpose (vignetting, a lighting ramp, 1.5 px blur, 7 px motion blur, 3x
# darker, low contrast, noise sigma 8, a shadow edge). Median per image on the 60 s flight
# 2.7 -> 0.9 ms on the shared machine (0.6 ms when quiet), ~3x; 2.3-3.5x on the others.
# - One threshold window of 13 px instead of OpenCV's 3, 13 and 23 px: on every frame of the clean
#   flights it finds the tags the three found (plus a few at the image border; one frame of 396 at
#   1.5-1.9 m lost one), the same corners, at ~1/3 of the cost. 13 px spans ~1 (0.5 m up) to ~4
#   (1.8 m up) tag modules, where a local mean separates a black border from the paper. No single
#   window is best on every degraded image: 3 px alone found nothing on blurred images; 7 px lost
#   most tags on blurred + low-contrast + noisy ones; 23 px lost ~20 % under 7 px motion blur at
#   1.2-1.9 m, where 13 px lost 0-3 %; 13 px lost 5-14 % on a mix of low contrast, a lighting ramp,
#   vignetting, motion blur and noise, where 23 px lost 0-10 % -- and at 0.5 m, where a frame holds
#   one tag, that lost whole frames. Hence the second pass: when the 13 px window finds no tag of the
#   mat, detect_tags tries a 23 px one (only frames without a tag pay it: ~1/3 of a 0.5 m flight,
#   off-mat frames); with it every degraded frame keeps a tag where the three windows found one, but
#   across a hard shadow edge: there ~10 % of the tags are lost (the 3 px window caught those), and
#   3-7 % of the 0.5 m frames (a 5 or 7 px window caught even more than the three there, but fails on
#   blur). The threshold constant stays OpenCV's 7 grey levels: a larger one cut the contours of
#   noise (the cost on noisy images) but lost dark and low-contrast images.
# - minMarkerPerimeterRate 0.15 of the larger image side instead of 0.03: drops the contours of
#   noise and of the data bits (large at low altitude) before they are fitted and sampled: at
#   0.5 m the median time falls ~40 % (0.1: ~10 %, 0.2: 45 %), at 1.0-1.4 m ~10 %. aruco compares
#   the contour's pixel count (56 here), which for a tag at 45 deg in the image is 0.71 of its
#   perimeter: a 152 mm tag seen straight down (perimeter ~190 px / altitude[m]) is kept up to
#   ~2.4 m at any yaw (0.2: ~1.8 m, the top of the real course flight 1).
# - perspectiveRemoveIgnoredMarginPerCell 0.3 instead of 0.13: each module is sampled at 4 px,
#   and int(4 * 0.13) = 0 px of its edge was ignored; 0.3 ignores 1 px, where blur mixes the
#   neighbouring modules. Free; on 1.5 px extra blur at 1.2-1.4 m it reads 423 of the 424 tags in
#   view instead of 401 (tests/test_detect.py); no change on the clean flights.
# - Kept at OpenCV's values: perspectiveRemovePixelPerCell 4 (2 px a module lost ~1 % of the
#   tags, 3 px saved < 0.05 ms); the cornerSubPix settings below (without refinement the median
#   corner error is ~0.65 px); useAruco3Detection off (its downscaled pass lost ~2 % of the tags
#   and left the corners unrefined, ~0.6 px).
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
    # 36h11 mats (frontends.sim.render, as in tests/test_tagpose.py) OpenCV's default 0.3 module pulls the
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
