"""Calibration: pinhole camera (optional distortion), camera-IMU extrinsics, AprilTag mat layout.

Defaults are the course calibration of DATA.md (the rectified camera of the NYU ROB-GY 6213 logs,
the Nano+ extrinsics and the 12x9 mat with wider gaps after columns 3 and 6).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from frontends.core.errors import FlightError
from frontends.core.geometry import make_T

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
K_COURSE = np.array([[311.0520, 0.0, 201.8724], [0.0, 311.3885, 113.6210], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Camera:
    """Pinhole camera. Pixels are zero-indexed; ``dist`` is OpenCV's (k1, k2, p1, p2, k3)."""

    K: np.ndarray = field(default_factory=lambda: K_COURSE.copy())
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width_px: int = 376
    height_px: int = 240

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FlightError(f"camera: K must be a finite 3x3 matrix with positive focal lengths, got {K.tolist()}")
        dist = np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=float).ravel()
        if dist.size not in (4, 5, 8) or not np.all(np.isfinite(dist)):
            raise FlightError(f"camera: distortion must have 4, 5 or 8 finite coefficients, got {dist.tolist()}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "K_inv", np.linalg.inv(K))
        # normalize/distort run several times a frame: what they ask of K and dist, found once
        object.__setattr__(self, "_distorted", bool(np.any(dist != 0)))
        object.__setattr__(self, "_to_normalized", (self.K_inv[:2, :2].T.copy(), self.K_inv[:2, 2].copy()))

    @property
    def has_distortion(self) -> bool:
        return self._distorted

    def normalize(self, px) -> np.ndarray:
        """Pixels (N, 2) -> normalised image coordinates (N, 2) (undistorted, z = 1 plane)."""
        px = np.asarray(px)
        px = (px if px.dtype.kind == "f" else px.astype(float)).reshape(-1, 2)   # float32 too: @ widens
        if self._distorted:
            # OpenCV's default is 5 fixed-point iterations without a convergence test (~0.05 px
            # off with the course's strong k1); iterate to convergence instead.
            return cv2.undistortPoints(px.astype(float).reshape(-1, 1, 2), self.K, self.dist,
                                       criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
        A, c = self._to_normalized
        return px @ A + c

    def distort_normalized(self, xy) -> np.ndarray:
        """Normalised coordinates (N, 2) -> pixels (N, 2), applying distortion."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if not self.has_distortion:
            return xy @ self.K[:2, :2].T + self.K[:2, 2]
        pts = np.column_stack([xy, np.ones(len(xy))])
        px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(-1, 2)

    def project(self, p_cam) -> np.ndarray:
        """Points in the camera frame (N, 3) -> pixels (N, 2). Points must have z > 0."""
        p_cam = np.asarray(p_cam, dtype=float).reshape(-1, 3)
        return self.distort_normalized(p_cam[:, :2] / p_cam[:, 2:3])

    def in_image(self, px, margin_px: float = 0.0) -> np.ndarray:
        px = np.asarray(px, dtype=float).reshape(-1, 2)
        return (
            (px[:, 0] >= margin_px)
            & (px[:, 0] <= self.width_px - 1 - margin_px)
            & (px[:, 1] >= margin_px)
            & (px[:, 1] <= self.height_px - 1 - margin_px)
        )


def course_T_body_cam(xyz=(-0.04, 0.0, -0.03), yaw: float = np.pi / 4) -> np.ndarray:
    """The course extrinsics as DATA.md reads them: camera position in the body frame and the
    camera's orientation in the body (camera z = optical axis looking down, x right, y down)."""
    c, s = np.cos(yaw), np.sin(yaw)
    R_body_cam = np.array([[c, -s, 0.0], [-s, -c, 0.0], [0.0, 0.0, -1.0]])
    return make_T(R_body_cam, np.asarray(xyz, dtype=float))


@dataclass(frozen=True)
class TagMap:
    """A rectangular mat of square tags, ``id = rows * col + row`` (column-major).

    World frame: origin at the top-left corner of tag 0, x down a column of tags, y across the
    columns, z up. ``col_gaps`` adds extra spacing (m) before the given zero-based columns.
    """

    rows: int = 12
    cols: int = 9
    tag_size: float = 0.152
    spacing: float = 0.152
    col_gaps: tuple = ((3, 0.026), (6, 0.026))
    family: str = "tag36h11"
    first_id: int = 0

    def __post_init__(self):
        if self.rows < 1 or self.cols < 1 or not self.tag_size > 0 or not self.spacing >= 0:
            raise FlightError(f"tag map: impossible layout rows={self.rows} cols={self.cols} "
                              f"tag_size={self.tag_size} spacing={self.spacing}")
        object.__setattr__(self, "col_gaps", tuple((int(c), float(g)) for c, g in self.col_gaps))
        object.__setattr__(self, "_corners", self._all_corners())

    @property
    def n_tags(self) -> int:
        return self.rows * self.cols

    def contains(self, ids) -> np.ndarray:
        ids = np.asarray(ids)
        return (ids >= self.first_id) & (ids < self.first_id + self.n_tags)

    def _all_corners(self) -> np.ndarray:
        idx = np.arange(self.n_tags)
        col, row = idx // self.rows, idx % self.rows
        x0 = row * (self.tag_size + self.spacing)
        y0 = col * (self.tag_size + self.spacing)
        for c, gap in self.col_gaps:
            y0 = y0 + np.where(col >= c, gap, 0.0)
        s = self.tag_size
        out = np.zeros((self.n_tags, 5, 3))
        out[:, 1, :2] = np.column_stack([x0 + s, y0])  # p1 bottom-left
        out[:, 2, :2] = np.column_stack([x0 + s, y0 + s])  # p2 bottom-right
        out[:, 3, :2] = np.column_stack([x0, y0 + s])  # p3 top-right
        out[:, 4, :2] = np.column_stack([x0, y0])  # p4 top-left
        out[:, 0] = out[:, 1:].mean(axis=1)  # p0 centre
        return out

    def corners_world(self, ids) -> np.ndarray:
        """Tag ids (n,) -> world points (n, 5, 3) in the order p0 (centre), p1, p2, p3, p4."""
        ids = np.asarray(ids, dtype=int).ravel()
        bad = ~self.contains(ids)
        if np.any(bad):
            raise KeyError(f"tag ids not on the mat: {ids[bad].tolist()}")
        return self._corners[ids - self.first_id]

    @property
    def extent(self) -> tuple[float, float]:
        """(x_max, y_max) of the mat's tag area in metres."""
        c = self._corners[:, 1:, :2].reshape(-1, 2)
        return float(c[:, 0].max()), float(c[:, 1].max())


@dataclass(frozen=True)
class Calibration:
    camera: Camera = field(default_factory=Camera)
    T_body_cam: np.ndarray = field(default_factory=course_T_body_cam)
    tagmap: TagMap = field(default_factory=TagMap)

    def __post_init__(self):
        T = np.asarray(self.T_body_cam, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise FlightError("calibration: T_body_cam must be a finite 4x4 rigid transform")
        object.__setattr__(self, "T_body_cam", T)

    @classmethod
    def default(cls) -> "Calibration":
        return cls()

    @classmethod
    def from_parameters_txt(cls, path) -> "Calibration":
        """Parse the course ``parameters.txt`` (camera matrix, XYZ, Yaw, tag-id layout)."""
        path = Path(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise FlightError(f"{path}: cannot read calibration: {e}") from None
        blocks = re.findall(r"\[([^\]]*)\]", text)
        def _matrix(s):
            rows = [r for r in re.split(r";", s) if r.strip()]
            return np.array([[float(v) for v in re.split(r"[,\s]+", r.strip()) if v] for r in rows])
        try:
            K = _matrix(blocks[0])
            xyz = np.array([float(v) for v in re.split(r"[,\s]+", re.search(r"XYZ\s*=\s*\[([^\]]*)\]", text).group(1).strip())])
            yaw_expr = re.search(r"Yaw\s*=\s*([^;\n]+)", text).group(1).strip()
            yaw = _eval_angle(yaw_expr)
            ids = _matrix(blocks[2]).astype(int) if len(blocks) > 2 else None
        except (AttributeError, IndexError, ValueError) as e:
            raise FlightError(f"{path}: not a course parameters file ({e})") from None
        if K.shape != (3, 3) or xyz.shape != (3,):
            raise FlightError(f"{path}: camera matrix must be 3x3 and XYZ a 3-vector")
        tagmap = TagMap()
        if ids is not None:
            rows, cols = ids.shape
            expected = np.arange(rows * cols).reshape(cols, rows).T
            if not np.array_equal(ids, expected):
                raise FlightError(f"{path}: tag-id layout is not column-major 0..{rows * cols - 1}")
            tagmap = TagMap(rows=rows, cols=cols)
        return cls(camera=Camera(K=K), T_body_cam=course_T_body_cam(xyz, yaw), tagmap=tagmap)

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "Calibration":
        """Build from a config section: ``{camera: {K, dist, width_px, height_px},
        extrinsics: {xyz, yaw} | {T_body_cam}, tagmap: {rows, cols, tag_size, spacing, col_gaps}}``."""
        from frontends.config import check_keys
        check_keys(d, {"camera", "extrinsics", "tagmap", "parameters_txt"}, f"{source}: calibration")
        base = cls.from_parameters_txt(d["parameters_txt"]) if "parameters_txt" in d else cls()
        cam, T, tm = base.camera, base.T_body_cam, base.tagmap
        if "camera" in d:
            c = d["camera"]
            check_keys(c, {"K", "dist", "width_px", "height_px"}, f"{source}: calibration.camera")
            cam = Camera(K=np.asarray(c.get("K", cam.K), float), dist=np.asarray(c.get("dist", cam.dist), float),
                         width_px=int(c.get("width_px", cam.width_px)), height_px=int(c.get("height_px", cam.height_px)))
        if "extrinsics" in d:
            e = d["extrinsics"]
            check_keys(e, {"xyz", "yaw", "T_body_cam"}, f"{source}: calibration.extrinsics")
            T = np.asarray(e["T_body_cam"], float) if "T_body_cam" in e else course_T_body_cam(e.get("xyz", (-0.04, 0.0, -0.03)), float(e.get("yaw", np.pi / 4)))
        if "tagmap" in d:
            t = d["tagmap"]
            check_keys(t, {"rows", "cols", "tag_size", "spacing", "col_gaps", "family", "first_id"}, f"{source}: calibration.tagmap")
            kw = dict(t)
            if "col_gaps" in kw:
                kw["col_gaps"] = tuple(tuple(g) for g in kw["col_gaps"])
            tm = TagMap(**kw)
        return cls(camera=cam, T_body_cam=T, tagmap=tm)


def _eval_angle(expr: str) -> float:
    """'pi/4', '0.785', '-pi/2', '3*pi/4' -> radians, without eval."""
    m = re.fullmatch(r"\s*([-+]?\d*\.?\d*)\s*\*?\s*(pi)?\s*(?:/\s*(\d+\.?\d*))?\s*", expr)
    if not m or (not m.group(1) and not m.group(2)) or m.group(1) in ("+", "-") and not m.group(2):
        raise ValueError(f"cannot parse angle {expr!r}")
    num = m.group(1)
    coef = -1.0 if num == "-" else 1.0 if num in ("", "+") else float(num)
    val = coef * (np.pi if m.group(2) else 1.0)
    return val / float(m.group(3)) if m.group(3) else val
