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
from scipy.spatial.transform import Rotation

from frontends.core.board import Board, BoardGeometry, aruco_dictionary
from frontends.core.errors import ConfigError
from frontends.core.files import read_text
from frontends.core.geometry import make_T
from frontends.core.settings import check_keys

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
MAX_TAGS = 100000            # a board with more tags is not a board a camera reads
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
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K).max() > 1e6 \
                or not np.allclose(K[2], [0, 0, 1]):
            raise ConfigError(f"camera: K must be a finite 3x3 camera matrix (positive focal lengths, last row 0 0 1), "
                              f"got {K.tolist()}")
        dist = np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=float).ravel()
        if dist.size not in (4, 5, 8) or not np.all(np.isfinite(dist)) or np.abs(dist).max() > 1e3:
            raise ConfigError(f"camera: distortion must have 4, 5 or 8 finite coefficients (|k| <= 1000), got {dist.tolist()}")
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
class TagMap(BoardGeometry):
    """A rectangular mat of square tags, ``id = rows * col + row`` (column-major).

    World frame: origin at the top-left corner of tag 0, x down a column of tags, y across the
    columns, z up. ``col_gaps`` adds extra spacing (m) before the given zero-based columns.
    The board interface (``frontends.core.board.BoardGeometry``): tags drawn as cv2.aruco draws
    them, upright, with a 1-bit border; any other board is a ``frontends.core.board.Board``.
    """

    rows: int = 12
    cols: int = 9
    tag_size: float = 0.152
    spacing: float = 0.152
    col_gaps: tuple = ((3, 0.026), (6, 0.026))
    family: str = "tag36h11"
    first_id: int = 0

    def __post_init__(self):
        ok = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (self.rows, self.cols, self.first_id))
        ok = ok and all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in (self.tag_size, self.spacing))
        if not ok or not (1 <= self.rows <= 1000 and 1 <= self.cols <= 1000 and self.rows * self.cols <= MAX_TAGS
                          and 0 < self.tag_size <= 10 and 0 <= self.spacing <= 10 and 0 <= self.first_id <= 10**6):
            raise ConfigError(f"tag map: impossible layout rows={self.rows!r} cols={self.cols!r} tag_size={self.tag_size!r} "
                              f"spacing={self.spacing!r} first_id={self.first_id!r} (rows, cols 1-1000 and at most "
                              f"{MAX_TAGS} tags; sizes in (0, 10] m)")
        try:
            gaps = tuple((int(c), float(g)) for c, g in self.col_gaps)
        except (TypeError, ValueError):
            raise ConfigError(f"tag map: col_gaps must be [[column, gap_m], ...], got {self.col_gaps!r}") from None
        if len(gaps) > 64 or not all(0 <= c <= 1000 and 0 <= g <= 10 for c, g in gaps):
            raise ConfigError(f"tag map: col_gaps: at most 64 [column, gap_m] pairs with gaps in [0, 10] m, got {gaps!r}")
        if not isinstance(self.family, str):
            raise ConfigError(f"tag map: family must be a name like 'tag36h11', got {self.family!r}")
        n_codes = aruco_dictionary(self.family).bytesList.shape[0]
        if self.first_id + self.n_tags > n_codes:
            raise ConfigError(f"tag map: ids {self.first_id}-{self.first_id + self.n_tags - 1} go beyond the "
                              f"{n_codes} codes of {self.family}")
        object.__setattr__(self, "col_gaps", gaps)
        object.__setattr__(self, "_corners", self._all_corners())

    @property
    def n_tags(self) -> int:
        return self.rows * self.cols

    # the board interface (frontends.core.board)
    border_bits = 1
    aruco_order = (4, 3, 2, 1)
    name = "course mat"
    table_key = "tagmap"

    @property
    def ids(self) -> np.ndarray:
        return self.first_id + np.arange(self.n_tags)

    @property
    def corners(self) -> np.ndarray:
        return self._corners

    def to_table(self) -> dict:
        return {"rows": self.rows, "cols": self.cols, "tag_size": self.tag_size, "spacing": self.spacing,
                "col_gaps": [list(g) for g in self.col_gaps], "family": self.family, "first_id": self.first_id}

    def key(self) -> tuple:
        return ("tagmap", self.rows, self.cols, self.tag_size, self.spacing, self.col_gaps, self.family, self.first_id)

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


PARTS = ("camera", "T_body_cam", "tagmap", "time_offset_imu_s", "time_offset_twist_s")
MAX_TIME_OFFSET_S = 1.0      # an offset beyond this is not a clock offset but two logs


@dataclass(frozen=True, eq=False)
class Calibration:
    """Everything the frontends and estimators assume about the sensors, resolved once per run.

    camera: the pinhole model. T_body_cam: the camera mount (camera in the body = IMU frame).
    tagmap: the board (the course ``TagMap`` or any ``frontends.core.board.Board``: one interface,
    ``BoardGeometry``). time_offset_imu_s = d: the IMU sample stored with stamp t was measured at
    t - d (images and truth are at their stamps). time_offset_twist_s = d: a twist stored with
    stamp t describes the motion at t - d (vision-estimate logs). ``sources``: which source gave
    each part (``resolve``), for the start-up log.
    """

    camera: Camera = field(default_factory=Camera)
    T_body_cam: np.ndarray = field(default_factory=course_T_body_cam)
    tagmap: BoardGeometry = field(default_factory=TagMap)
    time_offset_imu_s: float = 0.0
    time_offset_twist_s: float = 0.0
    sources: tuple = ()

    def __post_init__(self):
        T = np.asarray(self.T_body_cam, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) \
                or not np.allclose(T[3], [0, 0, 0, 1]) or np.linalg.det(T[:3, :3]) < 0 or np.abs(T[:3, 3]).max() > 10.0:
            raise ConfigError("calibration: T_body_cam must be a finite 4x4 rigid transform (rotation, "
                              "translation within 10 m)")
        object.__setattr__(self, "T_body_cam", T)
        if not isinstance(self.tagmap, BoardGeometry):
            raise ConfigError(f"calibration: tagmap must be a TagMap or a Board, got {type(self.tagmap).__name__}")
        for k in ("time_offset_imu_s", "time_offset_twist_s"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not abs(v) <= MAX_TIME_OFFSET_S:
                raise ConfigError(f"calibration: {k}: must be a number of seconds within "
                                  f"+-{MAX_TIME_OFFSET_S:g}, got {v!r}")
            object.__setattr__(self, k, float(v))

    @classmethod
    def default(cls) -> "Calibration":
        return cls(sources=tuple((p, "default") for p in PARTS))

    # --- one dict form for every source and every file format --------------------------------
    def to_dict(self) -> dict:
        """The whole calibration as a ``[calibration]`` table (JSON- and TOML-able); ``from_dict``
        gives it back exactly (every format that stores a calibration stores this)."""
        c, tm = self.camera, self.tagmap
        return {"camera": {"K": c.K.tolist(), "dist": c.dist.tolist(), "width_px": c.width_px, "height_px": c.height_px},
                "extrinsics": {"T_body_cam": self.T_body_cam.tolist()},
                tm.table_key: tm.to_table(),          # "tagmap" (the course mat's layout) or "board"
                "time_offset_imu_s": self.time_offset_imu_s, "time_offset_twist_s": self.time_offset_twist_s}

    @classmethod
    def from_dict(cls, d: dict, source: str = "calibration") -> "Calibration":
        """The defaults patched with a ``[calibration]`` table (``patched``)."""
        return cls.default().patched(d, source)

    def patched(self, d: dict, source: str) -> "Calibration":
        """This calibration with the parts a table gives replaced: ``{parameters_txt: PATH,
        camera: {K, dist, width_px, height_px}, extrinsics: {xyz, yaw} | {T_body_cam},
        tagmap: {rows, cols, tag_size, spacing, col_gaps, family, first_id},
        board: {file: PATH} | {ids, corners, family, border_bits, aruco_order, name},
        file: PATH, time_offset_imu_s, time_offset_twist_s}`` (each optional; a course
        parameters.txt first, then a calibration ``file`` of any format ``calibration_file``
        reads, the rest on top). ConfigError names ``source`` and the key."""
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: must be a table")
        check_keys(d, {"camera", "extrinsics", "tagmap", "board", "file", "parameters_txt", "time_offset_imu_s",
                       "time_offset_twist_s"}, source)
        if "tagmap" in d and "board" in d:
            raise ConfigError(f"{source}: give tagmap (the course mat's layout) or board, not both")
        base = self
        for key, read in (("parameters_txt", parameters_txt_dict), ("file", calibration_file)):
            if key in d:             # a file first, the table's own parts on top
                if not isinstance(d[key], str):
                    raise ConfigError(f"{source}.{key}: must be a path (a string), got {d[key]!r}")
                try:
                    table = read(d[key])
                except ConfigError as e:
                    raise ConfigError(f"{source}.{key}: {e}") from None
                base = base.patched(table, d[key])
        parts = dict(camera=base.camera, T_body_cam=base.T_body_cam, tagmap=base.tagmap,
                     time_offset_imu_s=base.time_offset_imu_s, time_offset_twist_s=base.time_offset_twist_s)
        given = set()
        try:
            if "camera" in d:
                c = _table(d["camera"], f"{source}.camera", {"K", "dist", "width_px", "height_px"})
                cam = parts["camera"]
                parts["camera"] = Camera(K=np.asarray(c.get("K", cam.K), float), dist=np.asarray(c.get("dist", cam.dist), float),
                                         width_px=_int(c.get("width_px", cam.width_px), f"{source}.camera.width_px", 1, 20000),
                                         height_px=_int(c.get("height_px", cam.height_px), f"{source}.camera.height_px", 1, 20000))
                given.add("camera")
            if "extrinsics" in d:
                e = _table(d["extrinsics"], f"{source}.extrinsics", {"xyz", "yaw", "T_body_cam"})
                if "T_body_cam" in e:
                    if {"xyz", "yaw"} & set(e):
                        raise ConfigError(f"{source}.extrinsics: give T_body_cam or xyz/yaw, not both")
                    parts["T_body_cam"] = np.asarray(e["T_body_cam"], float)
                else:
                    parts["T_body_cam"] = course_T_body_cam(np.asarray(e.get("xyz", (-0.04, 0.0, -0.03)), float),
                                                            float(e.get("yaw", np.pi / 4)))
                given.add("T_body_cam")
            if "tagmap" in d:
                t = _table(d["tagmap"], f"{source}.tagmap", {"rows", "cols", "tag_size", "spacing", "col_gaps", "family", "first_id"})
                tm = parts["tagmap"] if isinstance(parts["tagmap"], TagMap) else TagMap()
                kw = {k: getattr(tm, k) for k in ("rows", "cols", "tag_size", "spacing", "col_gaps", "family", "first_id")}
                kw.update(t)
                kw["col_gaps"] = tuple(tuple(g) for g in kw["col_gaps"])
                parts["tagmap"] = TagMap(**kw)
                given.add("tagmap")
            if "board" in d:
                parts["tagmap"] = board_from_table(d["board"], f"{source}.board")
                given.add("tagmap")
            for k in ("time_offset_imu_s", "time_offset_twist_s"):
                if k in d:
                    parts[k] = d[k]
                    given.add(k)
            sources = dict(self.sources) if self.sources else {p: "default" for p in PARTS}
            sources.update(dict(base.sources) if base is not self else {})
            sources.update({p: source for p in given})
            return Calibration(**parts, sources=tuple((p, sources.get(p, "default")) for p in PARTS))
        except ConfigError as e:
            msg = str(e)
            raise ConfigError(msg if msg.startswith(source) else f"{source}: {msg}") from None
        except (TypeError, ValueError, KeyError, OverflowError) as e:
            raise ConfigError(f"{source}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None

    @classmethod
    def from_parameters_txt(cls, path) -> "Calibration":
        """The course ``parameters.txt`` (camera matrix, XYZ, Yaw, tag-id layout) over the defaults."""
        return cls.default().patched(parameters_txt_dict(path), str(path))

    def describe(self) -> str:
        """One line: what the run assumes and where each part came from."""
        src = dict(self.sources)
        c, tm = self.camera, self.tagmap
        board = (f"{tm.rows}x{tm.cols} {tm.family} {tm.tag_size * 1e3:.0f} mm" if isinstance(tm, TagMap)
                 else tm.describe())
        ypr = np.degrees(Rotation.from_matrix(self.T_body_cam[:3, :3]).as_euler("ZYX"))
        return (f"calibration: camera fx {c.K[0, 0]:.1f} {c.width_px}x{c.height_px}"
                f"{' with distortion' if c.has_distortion else ''} ({src.get('camera', '?')}); "
                f"T_body_cam xyz {np.round(self.T_body_cam[:3, 3], 4).tolist()} m, yaw/pitch/roll "
                f"{np.round(ypr, 2).tolist()} deg ({src.get('T_body_cam', '?')}); board {board} "
                f"({src.get('tagmap', '?')}); time offsets imu "
                f"{self.time_offset_imu_s * 1e3:.1f} ms ({src.get('time_offset_imu_s', '?')}), twist "
                f"{self.time_offset_twist_s * 1e3:.1f} ms ({src.get('time_offset_twist_s', '?')})")


def resolve(base: "Calibration | None", patches=()) -> Calibration:
    """The calibration of a run, resolved once, in this order (later wins): the defaults, the
    log's own (``base``, when its format stores one), then each ``(source, table)`` of
    ``patches`` -- the ``[calibration]`` table of ``--config``, then ``--calib FILE``."""
    calib = base if base is not None else Calibration.default()
    for source, table in patches:
        if table:
            calib = calib.patched(table, source)
    return calib


def _table(v, where: str, keys) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: must be a table, got {v!r}")
    check_keys(v, keys, where)
    return v


def _int(v, where: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer)) or not float(v).is_integer() or not lo <= v <= hi:
        raise ConfigError(f"{where}: must be an integer in [{lo}, {hi}], got {v!r}")
    return int(v)


def calibration_file(path) -> dict:
    """A calibration file (``--calib FILE``, ``[calibration] file = ...``) as a ``[calibration]``
    table, the format picked by content: a course ``parameters.txt`` (its ``[...]`` camera matrix,
    ``XYZ`` and ``Yaw``), a Kalibr camchain-imucam YAML or an EuRoC camera ``sensor.yaml``
    (``frontends.core.calibfiles``)."""
    from frontends.core.calibfiles import yaml_calibration_table
    from frontends.core.yamlfiles import load_yaml
    text = read_text(path, "calibration", ConfigError, 2**20)
    if re.search(r"XYZ\s*=\s*\[", text) and re.search(r"Yaw\s*=", text) and not re.search(r"^\s*cam\d+\s*:", text, re.M):
        return parameters_txt_dict(path)
    try:
        data = load_yaml(path, "calibration file")
    except ConfigError as e:
        why = str(e)[len(f"{path}: "):] if str(e).startswith(f"{path}: ") else str(e)
        raise ConfigError(f"{path}: not a course parameters file (a [...] camera matrix, XYZ = [...], Yaw = ...) "
                          f"nor a Kalibr or EuRoC calibration YAML ({why})") from None
    return yaml_calibration_table(path, data=data)


def board_from_table(t, where: str = "board") -> BoardGeometry:
    """The ``board`` table of a ``[calibration]`` section: ``{file = PATH}`` (a board file,
    ``frontends.core.boardfiles``) or the explicit form ``Board.to_table`` writes."""
    if not isinstance(t, dict):
        raise ConfigError(f"{where}: must be a table, got {t!r}")
    if "file" in t:
        check_keys(t, {"file"}, where)
        from frontends.core.boardfiles import read_board_file
        if not isinstance(t["file"], str):
            raise ConfigError(f"{where}.file: must be a path (a string), got {t['file']!r}")
        return read_board_file(t["file"])
    check_keys(t, {"ids", "corners", "family", "border_bits", "aruco_order", "name"}, where)
    for k in ("ids", "corners"):
        if k not in t:
            raise ConfigError(f"{where}.{k}: missing (or give file = PATH)")
    try:
        return Board.from_table(t)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None


def parameters_txt_dict(path) -> dict:
    """A course ``parameters.txt`` as a ``[calibration]`` table (camera matrix, extrinsics, tag
    layout): the one parser of that format, whichever way it is named (--calib, parameters_txt)."""
    path = Path(path)
    text = read_text(path, "calibration", ConfigError, 2**20)
    blocks = re.findall(r"\[([^\]]*)\]", text)

    def _matrix(s):
        rows = [r for r in re.split(r";", s) if r.strip()]
        return np.array([[float(v) for v in re.split(r"[,\s]+", r.strip()) if v] for r in rows])
    try:
        K = _matrix(blocks[0])
        xyz = np.array([float(v) for v in re.split(r"[,\s]+", re.search(r"XYZ\s*=\s*\[([^\]]*)\]", text).group(1).strip())])
        yaw = _eval_angle(re.search(r"Yaw\s*=\s*([^;\n]+)", text).group(1).strip())
        ids = _matrix(blocks[2]).astype(int) if len(blocks) > 2 else None
    except (AttributeError, IndexError, ValueError, OverflowError) as e:
        raise ConfigError(f"{path}: not a course parameters file ({e})") from None
    if K.shape != (3, 3) or xyz.shape != (3,):
        raise ConfigError(f"{path}: camera matrix must be 3x3 and XYZ a 3-vector")
    out = {"camera": {"K": K.tolist()}, "extrinsics": {"xyz": xyz.tolist(), "yaw": float(yaw)}}
    if ids is not None:
        rows, cols = ids.shape
        expected = np.arange(rows * cols).reshape(cols, rows).T
        if not np.array_equal(ids, expected):
            raise ConfigError(f"{path}: tag-id layout is not column-major 0..{rows * cols - 1}")
        out["tagmap"] = {"rows": int(rows), "cols": int(cols)}
    return out


def _eval_angle(expr: str) -> float:
    """'pi/4', '0.785', '-pi/2', '3*pi/4' -> radians, without eval."""
    m = re.fullmatch(r"\s*([-+]?\d*\.?\d*)\s*\*?\s*(pi)?\s*(?:/\s*(\d+\.?\d*))?\s*", expr)
    if not m or (not m.group(1) and not m.group(2)) or m.group(1) in ("+", "-") and not m.group(2):
        raise ValueError(f"cannot parse angle {expr!r}")
    num = m.group(1)
    coef = -1.0 if num == "-" else 1.0 if num in ("", "+") else float(num)
    val = coef * (np.pi if m.group(2) else 1.0)
    return val / float(m.group(3)) if m.group(3) else val
