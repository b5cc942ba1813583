"""The texture of a tag board (the renderer's level 0): paper with every marker drawn where its
corners are, turned so that cv2.aruco's corner j lands on the board's ``p[aruco_order[j]]``.

Texture rows run along world x, columns along world y, ``texel_m`` per texel, origin
(``x_min``, ``y_min``) at the outer corner of texel (0, 0) (edge coordinates: texel (i, j) covers
rows [i, i + 1) and columns [j, j + 1)). Two ways to draw a marker:

- exact: a tag whose corners fall on texel corners and whose sides run along the texture's axes
  (the course mat, aprilgrids with whole-millimetre sizes at 1 mm texels) is
  ``cv2.aruco.generateImageMarker`` turned by a multiple of 90 degrees and pasted -- the marker's
  edges are the texels' edges, which the renderer's tests rely on;
- any other tag on the plane z = 0 (sizes or spacings off the texel grid, tags turned by any
  angle: TagSLAM boards) is warped from a fine marker image into a 4x supersampled patch and
  area-averaged: edges land within ~1/8 texel of where they are.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["paint_board"]

_SS = 4                    # supersampling of the general path
_CORNERS_CV = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])   # aruco TL, TR, BR, BL as (x, y) / side


def _texel_rc(p, x_min, y_min, texel_m):
    """World (x, y) -> texture edge coordinates (row, col)."""
    return np.column_stack([(p[:, 0] - x_min) / texel_m, (p[:, 1] - y_min) / texel_m])


def paint_board(tex: np.ndarray, board, x_min: float, y_min: float, texel_m: float, ink: int, paper: int) -> None:
    """Draw every tag of ``board`` into ``tex`` (uint8, rows along world x) in place."""
    d = board.dictionary()
    n_cells = d.markerSize + 2 * board.border_bits
    order = np.asarray(board.aruco_order) - 1           # aruco corner j -> index into p1..p4
    for tid, c in zip(board.ids, board.corners):
        rc = _texel_rc(c[1:], x_min, y_min, texel_m)    # p1..p4, (row, col) edge coordinates
        dst = rc[order][:, ::-1]                        # aruco TL, TR, BR, BL as (x = col, y = row)
        if not _paste_exact(tex, d, int(tid), board.border_bits, dst, ink, paper):
            _warp(tex, d, int(tid), board.border_bits, n_cells, dst, ink, paper)


def _paste_exact(tex, d, tid, border_bits, dst, ink, paper) -> bool:
    r = np.round(dst)
    if np.abs(r - dst).max() > 1e-6:
        return False
    side = int(round(np.linalg.norm(r[1] - r[0])))
    lo = r.min(axis=0).astype(int)
    if side < 1 or np.ptp(r[:, 0]) != side or np.ptp(r[:, 1]) != side:
        return False                                   # not axis-aligned
    if lo[1] < 0 or lo[0] < 0 or lo[1] + side > tex.shape[0] or lo[0] + side > tex.shape[1]:
        return False
    marker = cv2.aruco.generateImageMarker(d, tid, side, borderBits=int(border_bits))
    where = ((r - lo) / side).round().astype(int)       # each aruco corner's (x, y) in {0, 1}^2
    for k in range(4):
        # np.rot90(m, k) turns counter-clockwise: marker corner (x, y) -> (y, 1 - x), k times
        moved = _CORNERS_CV.astype(int)
        for _ in range(k):
            moved = np.column_stack([moved[:, 1], 1 - moved[:, 0]])
        if np.array_equal(moved, where):
            tex[lo[1]:lo[1] + side, lo[0]:lo[0] + side] = np.where(np.rot90(marker, k) > 127, paper, ink)
            return True
    return False                                       # a mirrored placement (Board refuses those)


def _warp(tex, d, tid, border_bits, n_cells, dst, ink, paper) -> None:
    """The marker image's corners (edge coordinates (0,0), (s,0), (s,s), (0,s)) -> ``dst`` (texel
    edge coordinates), drawn at _SS x and area-averaged into the texels it covers."""
    lo = np.floor(dst.min(axis=0)).astype(int) - 1
    hi = np.ceil(dst.max(axis=0)).astype(int) + 1
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [tex.shape[1], tex.shape[0]])
    if np.any(hi <= lo):
        return
    w, h = (hi - lo) * _SS
    cell_px = max(4, int(np.ceil(_SS * np.linalg.norm(dst[1] - dst[0]) / n_cells)))
    side = n_cells * cell_px
    marker = cv2.aruco.generateImageMarker(d, tid, side, borderBits=int(border_bits))
    marker = np.where(marker > 127, paper, ink).astype(np.float32)
    # OpenCV puts integer coordinates at pixel centres: edge coordinate e is e - 0.5 there
    src = _CORNERS_CV[:3] * side - 0.5
    dst_ss = (dst[:3] - lo) * _SS - 0.5
    M = cv2.getAffineTransform(src.astype(np.float32), dst_ss.astype(np.float32))
    img = cv2.warpAffine(marker, M, (int(w), int(h)), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0.0)
    alpha = cv2.warpAffine(np.ones_like(marker), M, (int(w), int(h)), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    img = cv2.resize(img, (hi[0] - lo[0], hi[1] - lo[1]), interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(alpha, (hi[0] - lo[0], hi[1] - lo[1]), interpolation=cv2.INTER_AREA)
    region = tex[lo[1]:hi[1], lo[0]:hi[0]].astype(np.float32)
    # img is premultiplied by alpha (the marker over a black border value)
    tex[lo[1]:hi[1], lo[0]:hi[0]] = np.clip(np.rint(region * (1.0 - alpha) + img), 0, 255).astype(np.uint8)
