"""Course ``studentdata*.mat`` logs (DATA.md), every quirk handled.
"""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from frontends.config import FrontendConfig
from frontends.core.calib import Camera, resolve
from frontends.core.errors import FlightError
from frontends.core.flight import Flight, ImuData, Tags
from frontends.logs.checks import MAX_ACC, MAX_GYRO, check_gaps, packet_order
from frontends.logs.matfile import _loadmat
from frontends.logs.vicon import _resolve_truth, truth_from_vicon

log = logging.getLogger(__name__)


TAG_FIELDS = ("p0", "p1", "p2", "p3", "p4")


IMAGE_MARGIN_PX = 2.0         # a tag point further outside the image than this was not seen in it


# ---------------------------------------------------------------------------------------------
# course studentdata logs
# ---------------------------------------------------------------------------------------------
def _real(v, what: str, where: str) -> np.ndarray:
    """A numeric field as float; text ('1.5' would convert), complex (its imaginary part would
    be dropped), cells and structs are refused."""
    a = np.asarray(v)
    if a.dtype.kind not in "biuf":
        raise FlightError(f"{where}: {what} is not numeric (dtype {a.dtype})")
    return a.astype(float)


def _scalar(v, what: str, where: str) -> float:
    a = _real(v, what, where)
    if a.size != 1:
        raise FlightError(f"{where}: {what} must be a scalar, got shape {a.shape}")
    return float(a.ravel()[0])


def _vec3(v, what: str, where: str, limit: float | None = None) -> np.ndarray:
    a = _real(v, what, where).ravel()
    if a.size != 3:
        raise FlightError(f"{where}: {what} must have 3 elements, got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise FlightError(f"{where}: {what} is not finite ({a.tolist()})")
    if limit is not None and np.max(np.abs(a)) > limit:
        raise FlightError(f"{where}: {what} = {np.round(a, 3).tolist()} is beyond any sensor's range (|value| > {limit:g})")
    return a


def _packet_tags(pk, where: str):
    """(ids (n,) int, corners (n, 5, 2)) of one packet, every squeeze_me shape accepted."""
    ids = _real(pk.id, "id", where).ravel()
    ps = [_real(getattr(pk, f), f, where) for f in TAG_FIELDS]
    n = ids.size
    if n == 0:
        for f, p in zip(TAG_FIELDS, ps):
            if p.size:
                raise FlightError(f"{where}: {f} has shape {p.shape} but id is empty")
        return np.zeros(0, int), np.zeros((0, 5, 2))
    if not np.all(np.isfinite(ids)) or np.any(ids != np.round(ids)):
        raise FlightError(f"{where}: id holds non-integer values {ids.tolist()[:5]}")
    cols = []
    for f, p in zip(TAG_FIELDS, ps):
        if n == 1 and p.size == 2:
            p = p.reshape(2, 1)   # squeeze_me turns 2x1 into a 2-vector
        if p.shape != (2, n):
            raise FlightError(f"{where}: {f} has shape {p.shape}, expected 2x{n} for {n} tag ids")
        if not np.all(np.isfinite(p)):
            raise FlightError(f"{where}: {f} is not finite")
        cols.append(p.T)
    return ids.astype(int), np.stack(cols, axis=1)


def _packet_image(img, cam: Camera, where: str):
    a = np.asarray(img)
    if a.size == 0:
        return None, "none"
    mode = "gray"
    if a.dtype != np.uint8:
        if a.dtype.kind == "f":
            if not np.all(np.isfinite(a)):
                raise FlightError(f"{where}: img is not finite")
            if a.min() < 0 or a.max() > 255:
                raise FlightError(f"{where}: img has {a.dtype} values outside 0..255 ({a.min():.3g}..{a.max():.3g})")
            scale = 255.0 if a.max(initial=0.0) <= 1.0 else 1.0
            a = np.clip(np.rint(a * scale), 0, 255).astype(np.uint8)
        elif a.dtype.kind in "iu" and a.size and a.min() >= 0 and a.max() <= 255:
            a = a.astype(np.uint8)
        else:
            raise FlightError(f"{where}: img has dtype {a.dtype} with values outside 0..255")
    if a.ndim == 3 and a.shape[2] in (3, 4):
        code = cv2.COLOR_RGB2GRAY if a.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        if a.flags.f_contiguous and not a.flags.c_contiguous:
            # MATLAB's order (as scipy reads it): the gray of the transposed image, transposed
            # back -- the same pixels (the conversion is per pixel), without numpy's strided copy
            a = cv2.transpose(cv2.cvtColor(cv2.merge(list(a.T)), code))
        else:
            a = cv2.cvtColor(np.ascontiguousarray(a), code)
        mode = "rgb"
    if a.shape != (cam.height_px, cam.width_px):
        raise FlightError(f"{where}: img has shape {a.shape}, the camera is {cam.height_px}x{cam.width_px}")
    return _c_order(a), mode


def _c_order(a: np.ndarray) -> np.ndarray:
    """``np.ascontiguousarray(a)``; a 2-D uint8 image in MATLAB's column order (as scipy reads it)
    transposed by OpenCV, several times faster than numpy's strided copy."""
    if a.ndim == 2 and a.dtype == np.uint8 and a.flags.f_contiguous and not a.flags.c_contiguous:
        return cv2.transpose(a.T)
    return np.ascontiguousarray(a)


def read_studentdata(path, truth=None, config: FrontendConfig | None = None, calib_patches=(), *,
                     _mat: dict | None = None) -> Flight:
    """A course log ``studentdata*.mat`` (DATA.md) -> Flight, every quirk handled (module docstring).
    The log stores no calibration: the defaults, then ``calib_patches`` (frontends.logs)."""
    path = Path(path)
    cfg = config if config is not None else FrontendConfig()
    calib = resolve(None, calib_patches)
    mat = _mat if _mat is not None else _loadmat(path)
    if "data" not in mat:
        raise FlightError(f"{path}: data: missing (a course log holds a 'data' struct array)")
    data = np.atleast_1d(mat["data"]).ravel()
    if data.size == 0:
        raise FlightError(f"{path}: data: no packets")
    if not all(isinstance(pk, scipy.io.matlab.mat_struct) for pk in data[:1]) or data.dtype != object:
        raise FlightError(f"{path}: data: not a struct array (got {data.dtype})")
    fields = set(data[0]._fieldnames)
    for f in ("t", "id") + TAG_FIELDS:
        if f not in fields:
            raise FlightError(f"{path}: data: missing field {f!r} (fields: {', '.join(sorted(fields))})")
    gyro_field = "omg" if "omg" in fields else "drpy" if "drpy" in fields else None
    if (gyro_field is None) != ("acc" not in fields):
        have = gyro_field or "acc"
        raise FlightError(f"{path}: data: has field {have!r} but not its IMU partner ('omg'/'drpy' with 'acc')")
    if gyro_field == "drpy":
        log.info("%s: gyroscope read from field 'drpy' (no 'omg')", path)
    has_rpy, has_img, has_ready = "rpy" in fields, "img" in fields, "is_ready" in fields
    cam, tagmap = calib.camera, calib.tagmap

    kind = (path, gyro_field, has_rpy, has_img, has_ready, cam, tagmap)
    packets = _packets_fast(data, *kind)
    if packets is None:                   # a quirk the fast path leaves alone: packet by packet
        packets = _packets(data, *kind)
    file_idx, ts, tag_list, imgs, gyro, acc, rpy, skipped, dropped_tags, outside_tags, img_modes = packets
    vicon_vars = (mat.get("time"), mat.get("vicon"))
    del mat, data, _mat
    if not len(ts):
        raise FlightError(f"{path}: data: no ready packet ({len(skipped)} packets, all is_ready false)")

    t = np.asarray(ts)
    file_idx = np.asarray(file_idx)
    sel, dropped = packet_order(t)        # time glitches dropped, mild disorder sorted, duplicates out
    skipped.extend((int(file_idx[i]), why) for i, why in dropped)
    was_sorted = bool(np.all(np.diff(t) > 0))
    check_gaps(t[sel], lambda i: f"{path}: packet {file_idx[sel[i]]} (data({file_idx[sel[i]] + 1}))")
    if not was_sorted:
        log.info("%s: packet time stamps out of order: %s", path,
                 "sorted" if not dropped else f"sorted, {len(dropped)} packets dropped ({', '.join(sorted({w for _, w in dropped}))})")
    if dropped_tags:
        log.info("%s: %d tag detections with ids outside the mat dropped", path, len(dropped_tags))
    if outside_tags:
        log.info("%s: %d tag detections with corners outside the image dropped", path, len(outside_tags))

    imu = None
    unit = None
    if gyro_field is not None:       # one IMU sample per packet, at the packet time
        acc_a, unit = _accel_to_mps2(np.asarray(acc)[sel], cfg, str(path))
        imu = ImuData(t[sel], np.asarray(gyro)[sel], acc_a)
    meta = {
        "format": "studentdata", "path": str(path), "gyro_field": gyro_field,
        "accel_unit_in_file": unit, "euler": cfg.euler, "time_sorted_in_file": was_sorted,
        "image_mode": "+".join(sorted(img_modes)) if img_modes else "none",
        "dropped_tags": dropped_tags, "tags_outside_image": outside_tags,
    }
    images = None
    if has_img and any(im is not None for im in imgs):
        images = [imgs[i] for i in sel]

    if truth is not None:
        truth_obj = _resolve_truth(truth, cfg.euler, meta)
    elif vicon_vars[1] is not None:
        if vicon_vars[0] is None:
            raise FlightError(f"{path}: time: missing ('vicon' needs its 'time' stamps)")
        truth_obj = truth_from_vicon(vicon_vars[0], vicon_vars[1], cfg.euler, str(path), meta)
    else:
        truth_obj = None
    if truth_obj is not None:
        before = int(np.sum(t[sel] < truth_obj.t[0]))
        meta["packets_before_truth"] = before
        if before:
            log.info("%s: %d packets before the Vicon starts (their truth is NaN)", path, before)
    flight = Flight(
        name=path.stem, t=t[sel], tags=[tag_list[i] for i in sel], calib=calib, images=images,
        imu=imu, rpy=None if not has_rpy else np.asarray(rpy)[sel],
        truth=truth_obj, skipped=sorted(skipped), meta=meta,
    )
    return flight


def _packets(data, path, gyro_field, has_rpy, has_img, has_ready, cam, tagmap) -> tuple:
    """The packets of a course log one by one, every quirk handled and the first broken one
    named: (file_idx, ts, tag_list, imgs, gyro, acc, rpy, skipped, dropped_tags, outside_tags,
    img_modes) of the ready packets, in file order."""
    file_idx, ts, tag_list, imgs, gyro, acc, rpy = [], [], [], [], [], [], []
    skipped, dropped_tags, outside_tags, img_modes = [], [], [], set()
    for k, pk in enumerate(data):
        where = f"{path}: packet {k} (data({k + 1}))"
        if not isinstance(pk, scipy.io.matlab.mat_struct):
            raise FlightError(f"{where}: not a struct")
        if has_ready:
            ready = _scalar(pk.is_ready, "is_ready", where)
            if not np.isfinite(ready):
                raise FlightError(f"{where}: is_ready is not finite")
            if not ready:
                skipped.append((k, "not ready"))
                continue
        t = _scalar(pk.t, "t", where)
        if not np.isfinite(t):
            raise FlightError(f"{where}: t is not finite")
        ids, corners = _packet_tags(pk, where)
        if ids.size:
            on = tagmap.contains(ids)
            if not np.all(on):
                dropped_tags.extend([k, int(i)] for i in ids[~on])
                ids, corners = ids[on], corners[on]
            # a tag with a point outside the image cannot have been detected in it: its corners
            # are broken (and would give a confidently wrong pose), the packet stays
            inside = cam.in_image(corners.reshape(-1, 2), -IMAGE_MARGIN_PX).reshape(-1, 5).all(axis=1)
            if not np.all(inside):
                outside_tags.extend([k, int(i)] for i in ids[~inside])
                ids, corners = ids[inside], corners[inside]
        if gyro_field is not None:
            gyro.append(_vec3(getattr(pk, gyro_field), gyro_field, where, MAX_GYRO))
            acc.append(_vec3(pk.acc, "acc", where, MAX_ACC))
        if has_rpy:
            rpy.append(_vec3(pk.rpy, "rpy", where))
        if has_img:
            im, mode = _packet_image(pk.img, cam, where)
            img_modes.add(mode)
            imgs.append(im)
        file_idx.append(k)
        ts.append(t)
        tag_list.append(Tags(ids, corners))
    return file_idx, ts, tag_list, imgs, gyro, acc, rpy, skipped, dropped_tags, outside_tags, img_modes


def _same_kind(vals) -> bool:
    """All of one Python type, and of one dtype when arrays: ``np.array(vals)`` then converts
    each value as ``np.asarray(value).astype(float)`` would."""
    kinds = {(type(v), getattr(v, "dtype", None)) for v in vals}
    return len(kinds) == 1


def _bulk(vals, shape: tuple):
    """float array (len(vals), *shape) of numeric values all of one kind, each of that shape,
    else None."""
    if not vals or not _same_kind(vals):
        return None
    try:
        a = np.array(vals)
    except (ValueError, TypeError):
        return None
    if a.shape != (len(vals), *shape) or a.dtype.kind not in "biuf":
        return None
    return a.astype(float)


def _packets_fast(data, path, gyro_field, has_rpy, has_img, has_ready, cam, tagmap):
    """``_packets`` across all packets at once (numpy over the fields), for logs whose fields
    are all of the common shapes; None when one is not (or is broken): ``_packets`` then goes
    packet by packet and names the first broken one. The same result, value for value; a
    broken image is named here, after every other field of every packet passed."""
    if not all(type(pk) is scipy.io.matlab.mat_struct for pk in data):
        return None
    try:
        if has_ready:
            ready = _bulk([pk.is_ready for pk in data], ())
            if ready is None or not np.all(np.isfinite(ready)):
                return None
            keep = np.flatnonzero(ready != 0)
            packets = [data[k] for k in keep]
        else:
            keep, packets = np.arange(data.size), list(data)
        t = _bulk([pk.t for pk in packets], ())
        if t is None or not np.all(np.isfinite(t)):
            return None
        vecs = {}
        for f, limit in ((gyro_field, MAX_GYRO), ("acc", MAX_ACC), ("rpy", None)):
            if (f == "rpy" and has_rpy) or (f != "rpy" and gyro_field is not None):
                v = _bulk([getattr(pk, f) for pk in packets], (3,))
                if v is None or not np.all(np.isfinite(v)) or (limit is not None and np.any(np.abs(v) > limit)):
                    return None
                vecs[f] = v
        tags = _tags_fast(packets, keep, cam, tagmap)
        if tags is None:
            return None
        if has_img:
            for pk in packets:
                pk.img                        # noqa: B018  (every packet has one: else the loop's error)
    except AttributeError:                # a packet without a field the first one has
        return None
    tag_list, dropped_tags, outside_tags = tags
    imgs, img_modes = [], set()
    for k, pk in zip(keep, packets) if has_img else ():
        # each packet's image (MATLAB's order) let go once its C-ordered copy is made: the next
        # copy reuses its memory (warm pages, and one copy of the images at the peak, not two)
        img, pk.img = pk.img, None
        im, mode = _packet_image(img, cam, f"{path}: packet {k} (data({k + 1}))")
        del img
        img_modes.add(mode)
        imgs.append(im)
    skipped = [(int(k), "not ready") for k in np.flatnonzero(ready == 0)] if has_ready else []
    gyro = vecs.get(gyro_field, [])
    return (keep.tolist(), t.tolist(), tag_list, imgs, gyro, vecs.get("acc", []), vecs.get("rpy", []),
            skipped, dropped_tags, outside_tags, img_modes)


def _tags_fast(packets, keep, cam, tagmap):
    """(tag_list, dropped_tags, outside_tags) of the packets as ``_packets`` makes them, all
    tags checked at once; None where a packet's id or p0..p4 is not of the common shapes, or is
    broken."""
    counts = np.empty(len(packets), np.int64)
    ids_in, ps_in = [], [[] for _ in TAG_FIELDS]
    for j, pk in enumerate(packets):
        a = np.asarray(pk.id)
        if a.dtype.kind not in "biuf":
            return None
        n = counts[j] = a.size
        for f, col in zip(TAG_FIELDS, ps_in):
            p = np.asarray(getattr(pk, f))
            if p.dtype.kind not in "biuf" or (n == 0 and p.size):
                return None
            if n:
                if n == 1 and p.size == 2:
                    p = p.reshape(2, 1)       # squeeze_me turns 2x1 into a 2-vector
                if p.shape != (2, n):
                    return None
                col.append(p if p.dtype == np.float64 else p.astype(float))
        if n:
            ids_in.append(a.ravel() if a.dtype == np.float64 else a.ravel().astype(float))
    if not ids_in:
        return [Tags(np.zeros(0, int), np.zeros((0, 5, 2))) for _ in packets], [], []
    ids = np.concatenate(ids_in)
    corners = np.stack([np.concatenate(col, axis=1).T for col in ps_in], axis=1)
    if not (np.all(np.isfinite(ids)) and np.all(ids == np.round(ids)) and np.all(np.isfinite(corners))):
        return None
    ids = ids.astype(int)
    on = tagmap.contains(ids)
    inside = cam.in_image(corners.reshape(-1, 2), -IMAGE_MARGIN_PX).reshape(-1, 5).all(axis=1)
    of = np.repeat(keep, counts)              # the file index of each tag
    dropped = [[int(k), int(i)] for k, i in zip(of[~on], ids[~on])]
    outside = [[int(k), int(i)] for k, i in zip(of[on & ~inside], ids[on & ~inside])]
    used = on & inside
    kept = np.bincount(np.repeat(np.arange(len(packets)), counts)[used], minlength=len(packets))
    ends = np.cumsum(kept)
    starts = ends - kept
    ids, corners = ids[used], corners[used]
    return [Tags(ids[a:b], corners[a:b]) for a, b in zip(starts.tolist(), ends.tolist())], dropped, outside


def _accel_to_mps2(acc: np.ndarray, cfg: FrontendConfig, source: str):
    """Accelerometer samples -> m/s². 'auto' decides from the median norm: ~1 (0.5-2) is g,
    ~9.81 (5-20) is m/s²; anything else is refused rather than guessed."""
    g = cfg.imu.gravity
    unit = cfg.imu.accel_unit
    med = float(np.median(np.linalg.norm(acc, axis=1))) if len(acc) else g
    if unit == "auto":
        if 0.5 <= med <= 2.0:
            unit = "g"
        elif 5.0 <= med <= 20.0:
            unit = "mps2"
        else:
            raise FlightError(f"{source}: acc: median norm {med:.3g} is neither ~1 (g) nor ~{g:.2f} (m/s²); "
                              "set imu.accel_unit to 'g' or 'mps2'")
    if unit == "g":
        log.info("%s: acc is in g (median norm %.3f): converted to m/s² (x %.2f)", source, med, g)
        return acc * g, "g"
    return acc, "mps2"
