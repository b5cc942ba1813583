"""AprilTag (36h11) detection in camera images, for logs that carry images but no detections.

``cv2.aruco`` with its AprilTag 36h11 dictionary and sub-pixel corner refinement. Its corners
come in the marker's own order top-left, top-right, bottom-right, bottom-left (as the marker is
drawn). The mat's tags are drawn upright with their top edge at x0 (DATA.md), so marker
top-left = p4, top-right = p3, bottom-right = p2, bottom-left = p1; p0 is the intersection of the
diagonals (the projective centre: the image of the tag centre, unlike the corner mean).
"""
from __future__ import annotations

import cv2
import numpy as np

from .flight import Tags

__all__ = ["detect_tags", "make_detector", "diagonal_centre"]

# aruco corner index for p1..p4 (p1 = bottom-left = aruco 3, ..., p4 = top-left = aruco 0)
_P1_TO_P4 = np.array([3, 2, 1, 0])

_DETECTORS: dict = {}


def make_detector(refine: str = "subpix") -> cv2.aruco.ArucoDetector:
    """An ArucoDetector for tag36h11. refine: 'subpix' (cornerSubPix on the detected corners),
    'apriltag' (aruco's AprilTag-style edge refinement) or 'none'."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = {"subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                                     "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
                                     "none": cv2.aruco.CORNER_REFINE_NONE}[refine]
    # cornerSubPix window: one module (a black border cell) wide, capped at 8 px. On rendered
    # 36h11 mats (frontends.render, as in tests/test_tagpose.py) OpenCV's default 0.3 module pulls the
    # corners ~0.23 px inwards (the blurred tip of an L-corner) and lets the inner data-bit edges
    # pull some corners by ~1.4 px; one module gives a median error of ~0.12 px, max ~0.2 px;
    # wider windows reach the data bits again.
    params.relativeCornerRefinmentWinSize = 1.0
    params.cornerRefinementWinSize = 8
    params.cornerRefinementMaxIterations = 30
    params.cornerRefinementMinAccuracy = 0.01
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.ArucoDetector(dictionary, params)


def diagonal_centre(p1234: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals p1-p3 and p2-p4 of quadrilaterals (n, 4, 2) -> (n, 2)."""
    h = np.concatenate([p1234, np.ones(p1234.shape[:-1] + (1,))], axis=-1)
    line_a = np.cross(h[:, 0], h[:, 2])
    line_b = np.cross(h[:, 1], h[:, 3])
    c = np.cross(line_a, line_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        centre = c[:, :2] / c[:, 2:3]
    # parallel diagonals cannot happen for a convex quad; fall back to the mean anyway
    return np.where(np.isfinite(centre), centre, p1234.mean(axis=1))


def detect_tags(image, calib, detector: cv2.aruco.ArucoDetector | None = None) -> Tags:
    """Detect the mat's tags in one image -> ``Tags`` (ids (n,), corners_px (n, 5, 2) p0..p4).

    image: (H, W) uint8 grey (RGB and other dtypes are converted). Ids that are not on the mat
    (``calib.tagmap``) are dropped; so are duplicate ids (both copies: one of them is wrong and
    nothing tells which).
    """
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if img.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if detector is None:
        detector = _DETECTORS.get("default")
        if detector is None:
            detector = _DETECTORS["default"] = make_detector()
    corners, ids, _ = detector.detectMarkers(img)
    if ids is None or len(ids) == 0:
        return Tags.empty()
    ids = ids.ravel().astype(int)
    quads = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    keep = np.asarray(calib.tagmap.contains(ids), bool)
    uniq, counts = np.unique(ids, return_counts=True)
    keep &= ~np.isin(ids, uniq[counts > 1])
    ids, quads = ids[keep], quads[keep]
    if ids.size == 0:
        return Tags.empty()
    order = np.argsort(ids, kind="stable")
    ids, quads = ids[order], quads[order]
    p1234 = quads[:, _P1_TO_P4]
    out = np.empty((len(ids), 5, 2))
    out[:, 0] = diagonal_centre(p1234)
    out[:, 1:] = p1234
    return Tags(ids, out)
