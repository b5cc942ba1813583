"""Board files (``--board FILE``, ``[calibration] board = {file = ...}``), picked by content:

- **Kalibr aprilgrid** YAML (kalibr ``ConfigReader.py``): ``target_type: 'aprilgrid'``,
  ``tagCols``, ``tagRows`` (ints), ``tagSize`` (m, the outer black square), ``tagSpacing`` (the
  gap as a *ratio* of tagSize: 0.3 = 30 %); layout in ``Board.aprilgrid``;
- **TagSLAM** YAML (berndpfrommer/tagslam ``tagslam.yaml``, ``tag.cpp``, ``board.cpp``):
  ``bodies:`` a list of ``- name: {is_static, default_tag_size, pose, type: simple|board, tags |
  board}``; a pose is ``position {x, y, z}`` (m) and ``rotation {x, y, z}`` (an angle-axis vector,
  rad); a tag's frame is at its centre, its corners at ``(-s/2,-s/2), (s/2,-s/2), (s/2,s/2),
  (-s/2,s/2)`` = p1..p4; world corners = T_world_body T_body_tag corner. ``type: board`` is a grid
  ``{tag_start_id, tag_size, tag_spacing (ratio), tag_rows, tag_columns, pose}`` of centres at
  ``(col, row) * s * (1 + spacing)``. The static body named by ``default_body`` (or the only static
  body with tags) is the board;
- **a plain list**: ``{family, border_bits, aruco_order, default_tag_size, tags: [{id, size, pose}
  | {id, corners: [12 numbers: p1, p2, p3, p4]}]}``.

Optional top-level keys in the TagSLAM and plain forms: ``family`` (a cv2.aruco family,
``frontends.core.board.ARUCO_FAMILIES``), ``border_bits``, ``aruco_order``. Errors are one line,
``<file>: <key path>: <problem>`` (ConfigError).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from frontends.core.board import Board, tag_frame_corners
from frontends.core.errors import ConfigError
from frontends.core.geometry import make_T, so3_exp
from frontends.core.yamlfiles import as_float, as_floats, as_int, check_keys, load_yaml, need

__all__ = ["read_board_file"]

KALIBR_TARGET_KEYS = {"target_type", "tagCols", "tagRows", "tagSize", "tagSpacing", "family"}
TAGSLAM_TOP_KEYS = {"tagslam_parameters", "body_defaults", "default_body", "bodies", "family", "border_bits",
                    "aruco_order"}
TAGSLAM_BODY_KEYS = {"is_static", "default_tag_size", "pose", "type", "tags", "board", "odom_frame_id",
                     "odom_topic", "odom_acceleration", "odom_angular_acceleration", "odom_translation_noise",
                     "odom_rotation_noise", "T_body_odom", "max_hamming_distance", "ignore_tags",
                     "override_tag_rotation_noise", "override_tag_position_noise", "fake_odom_translation_noise",
                     "fake_odom_rotation_noise"}
POSE_KEYS = {"position", "rotation", "position_noise", "rotation_noise"}
TAG_KEYS = {"id", "size", "bits", "pose", "corners"}
GRID_KEYS = {"tag_start_id", "tag_size", "tag_spacing", "tag_rows", "tag_columns", "tag_bits",
             "tag_rotation_noise", "tag_position_noise", "pose"}
PLAIN_TOP_KEYS = {"family", "border_bits", "aruco_order", "default_tag_size", "tags", "name"}


def _xyz(v, where, path) -> np.ndarray:
    if isinstance(v, dict):
        check_keys(v, {"x", "y", "z"}, where, path)
        return np.array([as_float(v.get(k, 0.0), f"{where}.{k}", path) for k in "xyz"])
    return as_floats(v, 3, where, path)


def _pose(v, where, path) -> np.ndarray:
    check_keys(v, POSE_KEYS, where, path)
    return make_T(so3_exp(_xyz(v.get("rotation", [0, 0, 0]), f"{where}.rotation", path)),
                  _xyz(v.get("position", [0, 0, 0]), f"{where}.position", path))


def _size(v, where, path) -> float:
    s = as_float(v, where, path)
    if not 0 < s <= 10:
        raise ConfigError(f"{path}: {where}: a tag side in metres must be in (0, 10], got {s}")
    return s


def _tag_list(tags, default_size, T_world_body, where, path) -> list:
    if not isinstance(tags, list):
        raise ConfigError(f"{path}: {where}: expected a list of tags")
    out = []
    for i, t in enumerate(tags):
        w = f"{where}[{i}]"
        check_keys(t, TAG_KEYS, w, path)
        tid = as_int(need(t, "id", w, path), f"{w}.id", path, 0, 10**6)
        if "corners" in t:
            c = as_floats(t["corners"], 12, f"{w}.corners", path).reshape(4, 3)
            c = c @ T_world_body[:3, :3].T + T_world_body[:3, 3]
            out.append((tid, np.vstack([c.mean(axis=0), c])))
            continue
        size = t.get("size", default_size)
        if size is None:
            raise ConfigError(f"{path}: {w}.size: missing (and no default_tag_size)")
        size = _size(size, f"{w}.size", path)
        T = T_world_body @ _pose(need(t, "pose", w, path), f"{w}.pose", path)
        out.append((tid, tag_frame_corners(size) @ T[:3, :3].T + T[:3, 3]))
    return out


def _grid_body(b, T_world_body, where, path) -> list:
    check_keys(b, GRID_KEYS, where, path)
    start = as_int(need(b, "tag_start_id", where, path), f"{where}.tag_start_id", path, 0, 10**6)
    size = _size(need(b, "tag_size", where, path), f"{where}.tag_size", path)
    sp = as_float(need(b, "tag_spacing", where, path), f"{where}.tag_spacing", path)
    rows = as_int(need(b, "tag_rows", where, path), f"{where}.tag_rows", path, 1, 1000)
    cols = as_int(need(b, "tag_columns", where, path), f"{where}.tag_columns", path, 1, 1000)
    P = _pose(b["pose"], f"{where}.pose", path) if "pose" in b else np.eye(4)
    out, corners = [], tag_frame_corners(size)
    for k in range(rows * cols):       # TagSLAM board.cpp: centres on a row-major grid
        r, c = divmod(k, cols)
        T = T_world_body @ np.linalg.inv(P) @ make_T(np.eye(3), [c * size * (1 + sp), r * size * (1 + sp), 0.0])
        out.append((start + k, corners @ T[:3, :3].T + T[:3, 3]))
    return out


def _style(d, path) -> dict:
    kw = {}
    if "family" in d:
        kw["family"] = d["family"]
    if "border_bits" in d:
        kw["border_bits"] = as_int(d["border_bits"], "border_bits", path, 1, 4)
    if "aruco_order" in d:
        kw["aruco_order"] = tuple(as_floats(d["aruco_order"], 4, "aruco_order", path).astype(int))
    return kw


def _board(tags, path, **kw) -> Board:
    try:
        return Board(np.array([t[0] for t in tags]), np.array([t[1] for t in tags]).reshape(-1, 5, 3), **kw)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def _kalibr(d, path) -> Board:
    check_keys(d, KALIBR_TARGET_KEYS, "", path)
    if d["target_type"] != "aprilgrid":
        raise ConfigError(f"{path}: target_type: {d['target_type']!r} is not a tag board (only 'aprilgrid')")
    rows = as_int(need(d, "tagRows", "", path), "tagRows", path, 1, 1000)
    cols = as_int(need(d, "tagCols", "", path), "tagCols", path, 1, 1000)
    size = _size(need(d, "tagSize", "", path), "tagSize", path)
    spacing = as_float(need(d, "tagSpacing", "", path), "tagSpacing", path)
    if not 0 < spacing <= 1.0:
        raise ConfigError(f"{path}: tagSpacing: {spacing} is a ratio of tagSize in Kalibr (0.3 = 30 %)"
                          f"{'; a value above 1 looks like metres' if spacing > 1 else ''}")
    try:
        return Board.aprilgrid(rows, cols, size, spacing, family=d.get("family", "tag36h11"), name=path.stem)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def _tagslam(d, path) -> Board:
    check_keys(d, TAGSLAM_TOP_KEYS, "", path)
    bodies = d["bodies"]
    if not isinstance(bodies, list):
        raise ConfigError(f"{path}: bodies: expected a list")
    found = {}
    for i, item in enumerate(bodies):
        if not (isinstance(item, dict) and len(item) == 1):
            raise ConfigError(f"{path}: bodies[{i}]: expected one 'name: {{...}}' entry")
        (name, b), = item.items()
        w = f"bodies.{name}"
        check_keys(b, TAGSLAM_BODY_KEYS, w, path)
        if not b.get("is_static", False):
            continue                       # the rig, or a moving object: not the board
        T_wb = _pose(b["pose"], f"{w}.pose", path) if "pose" in b else np.eye(4)
        if b.get("type", "simple") == "board":
            tags = _grid_body(need(b, "board", w, path), T_wb, f"{w}.board", path)
        else:
            tags = _tag_list(b.get("tags", []), b.get("default_tag_size"), T_wb, f"{w}.tags", path)
        if tags:
            found[str(name)] = tags
    if not found:
        raise ConfigError(f"{path}: bodies: no static body with tags")
    name = d.get("default_body") if d.get("default_body") in found else None
    if name is None:
        if len(found) > 1:
            raise ConfigError(f"{path}: bodies: {len(found)} static bodies with tags ({', '.join(found)}) "
                              "and no default_body naming one")
        name = next(iter(found))
    return _board(found[name], path, name=name, **_style(d, path))


def read_board_file(path) -> Board:
    """``--board FILE`` by content: Kalibr aprilgrid, TagSLAM, or a plain tag list (see above)."""
    path = Path(path)
    d = load_yaml(path, "board file")
    if "target_type" in d:
        return _kalibr(d, path)
    if "bodies" in d:
        return _tagslam(d, path)
    if "tags" in d:
        check_keys(d, PLAIN_TOP_KEYS, "", path)
        tags = _tag_list(d["tags"], d.get("default_tag_size"), np.eye(4), "tags", path)
        if not tags:
            raise ConfigError(f"{path}: tags: empty")
        return _board(tags, path, name=str(d.get("name", path.stem)), **_style(d, path))
    raise ConfigError(f"{path}: file: not a board file (a Kalibr aprilgrid with target_type, TagSLAM bodies, "
                      f"or a tags list); top-level keys: {', '.join(map(str, d)) or 'none'}")
