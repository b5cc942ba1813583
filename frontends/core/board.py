"""Tag boards: any set of square tags on the world plane z = 0, by id, with the facts a detector
and a renderer need. ``TagMap`` (the course mat, ``frontends.core.calib``) and ``Board`` (any
other: a Kalibr aprilgrid, TagSLAM tag poses, a list of corners) share one interface,
``BoardGeometry``: what the tag pose, the detector, the simulator and the renderer read.

Corner order (the project's, DATA.md): p0 centre, p1 bottom-left, p2 bottom-right, p3 top-right,
p4 top-left, "bottom/top/left/right" as the tag is drawn upright. This is the AprilTag libraries'
order (ethz apriltag ``p[0..3]`` as Kalibr stores them; TagSLAM's object corners ``(-s/2,-s/2),
(s/2,-s/2), (s/2,s/2), (-s/2,s/2)`` in the tag frame, x right, y up, z out of the tag).

What the detector and the renderer need besides the geometry:
- ``family``: a cv2.aruco dictionary (``ARUCO_FAMILIES``: AprilTag 16h5/25h9/36h10/36h11, ArUco);
- ``border_bits``: the printed black border in bits (1: AprilTag's own drawing, the course mat;
  2: Kalibr's aprilgrids, ``kalibr_create_target_pdf``): cv2.aruco's ``markerBorderBits``;
- ``aruco_order``: which of p1..p4 each of cv2.aruco's four returned corners is (its corners come
  in the marker image's top-left, top-right, bottom-right, bottom-left order). (4, 3, 2, 1) for
  tags drawn as ``cv2.aruco.generateImageMarker`` draws them, upright (the course mat);
  (2, 1, 4, 3) for Kalibr's printed aprilgrids under OpenCV 4.8-5.1 (Kalibr draws each code
  rotated 180 degrees from OpenCV's marker image; ``measure_aruco_order`` on its drawing recipe,
  tests/unit/test_board.py). OpenCV has changed its AprilTag orientation before
  (opencv/opencv#28823): check a print of any other tool once with ``measure_aruco_order``.

The tag pose is a homography of the plane z = 0 (DESIGN.md), so every corner must lie on it.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from frontends.core.errors import ConfigError

__all__ = ["BoardGeometry", "Board", "aruco_dictionary", "ARUCO_FAMILIES", "tag_frame_corners",
           "measure_aruco_order", "MAX_BOARD_TAGS"]

MAX_BOARD_TAGS = 100000

# family name -> cv2.aruco predefined dictionary (AprilTag names as the apriltag libraries spell them)
ARUCO_FAMILIES = {
    "tag16h5": "DICT_APRILTAG_16h5", "tag25h9": "DICT_APRILTAG_25h9", "tag36h10": "DICT_APRILTAG_36h10",
    "tag36h11": "DICT_APRILTAG_36h11", "aruco_original": "DICT_ARUCO_ORIGINAL",
    "aruco_mip_36h12": "DICT_ARUCO_MIP_36h12",
    **{f"aruco_{n}x{n}_{k}": f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)},
}
_DICTS: dict = {}


def aruco_dictionary(family: str):
    """cv2.aruco dictionary of a family name; an unknown name is a ConfigError listing the known."""
    d = _DICTS.get(family)
    if d is None:
        name = ARUCO_FAMILIES.get(family) if isinstance(family, str) else None
        if name is None or not hasattr(cv2.aruco, name):
            raise ConfigError(f"board: tag family {family!r} is not one cv2.aruco knows "
                              f"(known: {', '.join(ARUCO_FAMILIES)})")
        d = _DICTS[family] = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return d


def tag_frame_corners(size: float) -> np.ndarray:
    """(5, 3) p0..p4 in the tag's own frame (centre origin, x right, y up, z out of the tag)."""
    h = 0.5 * float(size)
    return np.array([[0, 0, 0], [-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)


class BoardGeometry:
    """The board interface, from ``ids`` (n,) sorted and ``corners`` (n, 5, 3) world p0..p4 in id
    order, plus ``family``, ``border_bits``, ``aruco_order`` and ``name`` (each class gives them)."""

    @property
    def n_tags(self) -> int:
        return int(self.ids.size)

    def contains(self, ids) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        i = np.clip(np.searchsorted(self.ids, ids), 0, self.n_tags - 1)
        return self.ids[i] == ids

    def corners_world(self, ids) -> np.ndarray:
        """Tag ids (n,) -> world points (n, 5, 3) p0..p4; KeyError for ids not on the board."""
        ids = np.asarray(ids, dtype=np.int64).ravel()
        bad = ~self.contains(ids)
        if np.any(bad):
            raise KeyError(f"tag ids not on the board: {ids[bad].tolist()}")
        return self.corners[np.searchsorted(self.ids, ids)]

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3): the smallest and largest corner coordinates."""
        c = self.corners[:, 1:].reshape(-1, 3)
        return np.stack([c.min(axis=0), c.max(axis=0)])

    @property
    def extent(self) -> tuple[float, float]:
        """(x_max, y_max) of the tag area in metres."""
        hi = self.bounds[1]
        return float(hi[0]), float(hi[1])

    @property
    def centre(self) -> np.ndarray:
        return self.bounds.mean(axis=0)

    def tag_size_of(self, tag_id) -> float:
        c = self.corners_world([tag_id])[0]
        return float(np.linalg.norm(c[2] - c[1]))

    def T_world_tag(self, tag_id) -> np.ndarray:
        """Pose of a tag's own frame (centre, x along p1->p2, y along p1->p4, z out of the tag)."""
        c = self.corners_world([tag_id])[0]
        x, y = c[2] - c[1], c[4] - c[1]
        x = x / np.linalg.norm(x)
        y = y - x * (x @ y)
        y = y / np.linalg.norm(y)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, y, np.cross(x, y)])
        T[:3, 3] = c[0]
        return T

    @property
    def p_index_of_aruco(self) -> np.ndarray:
        """For p1..p4, the index of cv2.aruco's returned corner that is it."""
        return np.argsort(np.asarray(self.aruco_order))

    def dictionary(self):
        return aruco_dictionary(self.family)

    def describe(self) -> str:
        s = self.tag_size_of(self.ids[0])
        lo, hi = self.bounds
        return (f"{self.name}: {self.n_tags} {self.family} tags ({1e3 * s:.0f} mm, border {self.border_bits} bit), "
                f"ids {int(self.ids[0])}-{int(self.ids[-1])}, {hi[0] - lo[0]:.3f} x {hi[1] - lo[1]:.3f} m")


@dataclass(frozen=True, eq=False)
class Board(BoardGeometry):
    """Tags by id. ids (n,) unique ints; corners (n, 5, 3) world p0..p4 (m), all on z = 0;
    family, border_bits, aruco_order: see the module docstring. Rows are kept in id order."""

    ids: np.ndarray
    corners: np.ndarray
    family: str = "tag36h11"
    border_bits: int = 1
    aruco_order: tuple = (4, 3, 2, 1)
    name: str = "board"

    def __post_init__(self):
        ids = np.asarray(self.ids)
        c = np.asarray(self.corners, dtype=float)
        if ids.ndim != 1 or ids.size == 0 or ids.size > MAX_BOARD_TAGS:
            raise ConfigError(f"board {self.name}: needs 1 to {MAX_BOARD_TAGS} tags, got {ids.size}")
        if ids.dtype.kind not in "iu" and not (ids.dtype.kind == "f" and np.all(ids == np.round(ids))):
            raise ConfigError(f"board {self.name}: tag ids must be integers")
        ids = ids.astype(np.int64)
        if c.shape != (ids.size, 5, 3) or not np.all(np.isfinite(c)) or np.abs(c).max() > 1000:
            raise ConfigError(f"board {self.name}: corners must be finite, within 1 km, shape ({ids.size}, 5, 3); "
                              f"got shape {c.shape}")
        u, cnt = np.unique(ids, return_counts=True)
        if np.any(cnt > 1):
            raise ConfigError(f"board {self.name}: tag id {int(u[cnt > 1][0])} appears {int(cnt.max())} times")
        if np.any(ids < 0):
            raise ConfigError(f"board {self.name}: negative tag id {int(ids.min())}")
        off = np.abs(c[..., 2]).max(axis=1) > 1e-9
        if np.any(off):
            k = int(np.flatnonzero(off)[0])
            raise ConfigError(f"board {self.name}: tag {int(ids[k])} is not on the world plane z = 0 "
                              f"(z up to {np.abs(c[k, :, 2]).max():.4g} m): the tag pose is a homography of that plane")
        side = np.linalg.norm(c[:, 2] - c[:, 1], axis=1)
        if np.any(side <= 1e-6):
            raise ConfigError(f"board {self.name}: tag {int(ids[np.argmin(side)])} has no size")
        a, b = c[:, 2, :2] - c[:, 1, :2], c[:, 4, :2] - c[:, 1, :2]
        mirrored = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0] <= 0
        if np.any(mirrored):
            raise ConfigError(f"board {self.name}: tag {int(ids[np.flatnonzero(mirrored)[0]])}: its corners p1, p2, "
                              "p3, p4 run clockwise seen from +z (a mirrored tag, or one seen from below)")
        n_codes = aruco_dictionary(self.family).bytesList.shape[0]
        if ids.max() >= n_codes:
            raise ConfigError(f"board {self.name}: tag id {int(ids.max())} is beyond the {n_codes} codes of {self.family}")
        if isinstance(self.border_bits, bool) or not isinstance(self.border_bits, (int, np.integer)) \
                or not 1 <= self.border_bits <= 4:
            raise ConfigError(f"board {self.name}: border_bits must be 1-4, got {self.border_bits!r}")
        try:
            order = tuple(int(a) for a in self.aruco_order)
        except (TypeError, ValueError):
            order = ()
        if sorted(order) != [1, 2, 3, 4]:
            raise ConfigError(f"board {self.name}: aruco_order must be a permutation of 1, 2, 3, 4, "
                              f"got {self.aruco_order!r}")
        o = np.argsort(ids)
        object.__setattr__(self, "ids", ids[o])
        object.__setattr__(self, "corners", c[o])
        object.__setattr__(self, "aruco_order", order)
        object.__setattr__(self, "border_bits", int(self.border_bits))
        object.__setattr__(self, "name", str(self.name))

    # ---- the [calibration] table form -----------------------------------------------------
    table_key = "board"

    def to_table(self) -> dict:
        return {"name": self.name, "family": self.family, "border_bits": self.border_bits,
                "aruco_order": list(self.aruco_order), "ids": self.ids.tolist(), "corners": self.corners.tolist()}

    @classmethod
    def from_table(cls, t: dict) -> "Board":
        return cls(np.asarray(t["ids"]), np.asarray(t["corners"], float), family=t.get("family", "tag36h11"),
                   border_bits=t.get("border_bits", 1), aruco_order=tuple(t.get("aruco_order", (4, 3, 2, 1))),
                   name=t.get("name", "board"))

    def key(self) -> tuple:
        """What a renderer built for this board depends on (hashable)."""
        return ("board", self.ids.tobytes(), self.corners.tobytes(), self.family, self.border_bits, self.aruco_order)

    # ---- constructors ----------------------------------------------------------------------
    @classmethod
    def aprilgrid(cls, tag_rows: int, tag_cols: int, tag_size: float, tag_spacing: float, first_id: int = 0,
                  family: str = "tag36h11", border_bits: int = 2, name: str = "aprilgrid") -> "Board":
        """Kalibr's aprilgrid (kalibr GridCalibrationTargetAprilgrid.cpp, kalibr_create_target_pdf):
        target frame at the bottom-left corner of tag 0, x to the right along a row, y up, z out
        of the board; ids row-major from the bottom-left, ``id = row * tagCols + col``; tag (row,
        col) has its p1 at ``(col, row) * (1 + tagSpacing) * tagSize``, tagSpacing being the gap
        as a fraction of tagSize and tagSize the outer side of the black square."""
        if not (tag_rows >= 1 and tag_cols >= 1 and tag_size > 0 and tag_spacing >= 0):
            raise ConfigError(f"board {name}: impossible aprilgrid {tag_rows}x{tag_cols}, size {tag_size}, "
                              f"spacing {tag_spacing}")
        i = np.arange(int(tag_rows) * int(tag_cols))
        row, col = i // tag_cols, i % tag_cols
        pitch = (1.0 + tag_spacing) * tag_size
        x0, y0, s = col * pitch, row * pitch, tag_size
        c = np.zeros((i.size, 5, 3))
        c[:, 1, :2] = np.column_stack([x0, y0])            # p1 bottom-left  (Kalibr corner 0)
        c[:, 2, :2] = np.column_stack([x0 + s, y0])        # p2 bottom-right (corner 1)
        c[:, 3, :2] = np.column_stack([x0 + s, y0 + s])    # p3 top-right    (corner 2)
        c[:, 4, :2] = np.column_stack([x0, y0 + s])        # p4 top-left     (corner 3)
        c[:, 0] = c[:, 1:].mean(axis=1)
        return cls(first_id + i, c, family=family, border_bits=border_bits, aruco_order=(2, 1, 4, 3), name=name)

    @classmethod
    def from_tag_poses(cls, tags, family: str = "tag36h11", border_bits: int = 1, name: str = "tags",
                       aruco_order=(4, 3, 2, 1)) -> "Board":
        """tags: iterable of (id, size_m, T_world_tag 4x4); corners at T_world_tag (+-s/2, +-s/2, 0)."""
        ids, corners = [], []
        for tid, size, T in tags:
            T = np.asarray(T, float)
            ids.append(int(tid))
            corners.append(tag_frame_corners(size) @ T[:3, :3].T + T[:3, 3])
        return cls(np.array(ids), np.array(corners).reshape(-1, 5, 3), family=family, border_bits=border_bits,
                   aruco_order=aruco_order, name=name)

    @classmethod
    def from_board(cls, b: BoardGeometry) -> "Board":
        """Any board (a TagMap too) as a Board with the same tags."""
        return cls(b.ids.copy(), b.corners.copy(), family=b.family, border_bits=b.border_bits,
                   aruco_order=b.aruco_order, name=b.name)


def measure_aruco_order(image, tag_id: int, family: str = "tag36h11", border_bits: int = 1) -> tuple:
    """Which of p1..p4 cv2.aruco's corners are, on an image of one tag *as printed, upright*
    (p1 at the bottom-left of the image, p4 at the top-left). Run it once on a tool's output."""
    p = cv2.aruco.DetectorParameters()
    p.markerBorderBits = int(border_bits)
    corners, ids, _ = cv2.aruco.ArucoDetector(aruco_dictionary(family), p).detectMarkers(image)
    if ids is None or int(tag_id) not in ids.ravel():
        raise ConfigError(f"board: tag {tag_id} ({family}, {border_bits}-bit border) not detected in the image")
    c = np.asarray(corners[list(ids.ravel()).index(int(tag_id))], float).reshape(4, 2)
    centre = c.mean(axis=0)
    quadrant = {(True, True): 1, (False, True): 2, (False, False): 3, (True, False): 4}
    return tuple(quadrant[(bool(q[0] < centre[0]), bool(q[1] > centre[1]))] for q in c)   # image y is down
