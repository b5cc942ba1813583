"""The project's own flight format (.npz, no pickle).
"""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from frontends.core.calib import Calibration, Camera, TagMap
from frontends.core.errors import FlightError
from frontends.core.flight import Flight, Tags, Truth, VisionEstimates
from frontends.logs.matfile import MAX_LOAD_BYTES, _one_line

FORMAT_NAME = "tagsmooth-flight"


FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------------------
# the project's own format (.npz, no pickle)
# ---------------------------------------------------------------------------------------------
def _atomic_write(path: Path, write) -> None:
    """Write through ``write(fileobj)`` into a temp file beside ``path``, then rename over it."""
    path = Path(path)
    d = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)   # mkstemp makes 0600; give the file the usual mode
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _meta_encode(meta: dict, arrays: dict) -> str:
    """Meta -> JSON; numpy arrays go to ``arrays`` as ``meta/<key>``, lists of arrays (one per
    packet, ragged) as ``metar/<key>/data`` + ``/len``."""
    out = {}
    for k, v in meta.items():
        if isinstance(v, np.ndarray):
            if v.dtype.hasobject:
                raise TypeError(f"meta[{k!r}]: object arrays cannot be saved")
            arrays[f"meta/{k}"] = v
        elif isinstance(v, list) and v and all(isinstance(x, np.ndarray) and x.ndim >= 1 for x in v):
            if v[0].dtype.hasobject or len({x.shape[1:] for x in v}) != 1:
                raise TypeError(f"meta[{k!r}]: a list of arrays must share dtype and trailing shape")
            arrays[f"metar/{k}/data"] = np.concatenate(v)
            arrays[f"metar/{k}/len"] = np.array([len(x) for x in v], dtype=np.int64)
        else:
            out[k] = v
    return json.dumps(out, default=_json_default)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"meta value of type {type(o).__name__} cannot be saved as JSON")


def save_flight(flight: Flight, path) -> None:
    """Write ``flight`` in the project's own format (.npz, no pickle), atomically."""
    path = Path(path)
    n = len(flight)
    a: dict[str, np.ndarray] = {
        "format": np.array(FORMAT_NAME), "version": np.array(FORMAT_VERSION, dtype=np.int64),
        "name": np.array(flight.name), "t": np.asarray(flight.t, float),
        "tag_counts": np.array([len(g) for g in flight.tags], dtype=np.int64),
        "tag_ids": np.concatenate([g.ids for g in flight.tags]).astype(np.int64) if n else np.zeros(0, np.int64),
        "tag_corners_px": (np.concatenate([g.corners_px for g in flight.tags]) if n else np.zeros((0, 5, 2))).astype(float),
    }
    if flight.images is not None:
        cam = flight.calib.camera
        mask = np.array([im is not None for im in flight.images], dtype=bool)
        stack = np.zeros((n, cam.height_px, cam.width_px), np.uint8)
        for i in np.flatnonzero(mask):
            stack[i] = flight.images[i]
        a["images"], a["image_mask"] = stack, mask
    for k in ("gyro", "accel", "rpy"):
        v = getattr(flight, k)
        if v is not None:
            a[k] = np.asarray(v, float)
    if flight.truth is not None:
        tr = flight.truth
        a["truth_t"], a["truth_p_world_body"], a["truth_R_world_body"] = tr.t, tr.p_world_body, tr.R_world_body
        if tr.v_world is not None:
            a["truth_v_world"] = tr.v_world
        if tr.omega is not None:
            a["truth_omega"] = tr.omega
    if flight.vision is not None:
        a["vision_T_world_body"] = flight.vision.T_world_body
        a["vision_v_cam"], a["vision_omega_cam"] = flight.vision.v_cam, flight.vision.omega_cam
    a["skipped_index"] = np.array([int(i) for i, _ in flight.skipped], dtype=np.int64)
    a["skipped_reason"] = np.array([str(r) for _, r in flight.skipped], dtype=str) if flight.skipped else np.zeros(0, dtype="<U1")
    c = flight.calib
    a["calib_K"], a["calib_dist"] = c.camera.K, c.camera.dist
    a["calib_size_px"] = np.array([c.camera.width_px, c.camera.height_px], dtype=np.int64)
    a["calib_T_body_cam"] = c.T_body_cam
    tm = c.tagmap
    a["calib_tagmap"] = np.array(json.dumps({"rows": tm.rows, "cols": tm.cols, "tag_size": tm.tag_size,
                                             "spacing": tm.spacing, "col_gaps": [list(g) for g in tm.col_gaps],
                                             "family": tm.family, "first_id": tm.first_id}))
    a["meta"] = np.array(_meta_encode(flight.meta, a))
    _atomic_write(path, lambda f: _write_npz(f, a))


def _write_npz(f, arrays: dict) -> None:
    """An .npz (readable by np.load) with the images stored and everything else deflated:
    noisy images barely compress (111 -> 70 MB for the demo) but take 20x longer to write."""
    with zipfile.ZipFile(f, "w", allowZip64=True) as zf:
        for name, arr in arrays.items():
            arr = np.asanyarray(arr)
            method = zipfile.ZIP_STORED if name == "images" else zipfile.ZIP_DEFLATED
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, arr, allow_pickle=False)


def _npz_headers(path: Path, zf: zipfile.ZipFile) -> dict:
    """{name: (shape, dtype)} from the .npy headers, without reading any data; refuses arrays
    that claim more bytes than their zip member holds, object arrays, and huge totals."""
    out, total = {}, 0
    for info in zf.infolist():
        if not info.filename.endswith(".npy"):
            continue
        name = info.filename[:-4]
        with zf.open(info) as f:
            try:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                else:
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                header_len = f.tell()
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
                raise FlightError(f"{path}: {name}: bad array header ({_one_line(e)})") from None
        if dtype.hasobject:
            raise FlightError(f"{path}: {name}: object arrays are refused (no pickle)")
        nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if nbytes + header_len != info.file_size:
            raise FlightError(f"{path}: {name}: header claims shape {shape} ({nbytes} bytes) but the file holds "
                              f"{info.file_size - header_len} bytes")
        total += nbytes
        if total > MAX_LOAD_BYTES:
            raise FlightError(f"{path}: {name}: arrays claim more than {MAX_LOAD_BYTES / 2**30:.0f} GiB")
        out[name] = (tuple(shape), dtype)
    return out


def load_flight(path) -> Flight:
    """Read the project's own format (see ``save_flight``)."""
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise FlightError(f"{path}: file: no such file") from None
    except Exception as e:   # zipfile raises many types on a corrupt directory (struct, Unicode, ...)
        raise FlightError(f"{path}: file: not a tagsmooth flight (.npz): {_one_line(e)}") from None
    with zf:
        try:
            hdr = _npz_headers(path, zf)
        except FlightError:
            raise
        except Exception as e:
            raise FlightError(f"{path}: file: corrupt zip member headers: {_one_line(e)}") from None
    for k in ("format", "version", "t", "tag_counts", "tag_ids", "tag_corners_px", "calib_K", "meta"):
        if k not in hdr:
            raise FlightError(f"{path}: {k}: missing (not a tagsmooth flight file)")
    n = hdr["t"][0][0] if len(hdr["t"][0]) == 1 else -1
    expect = {"t": (n,), "tag_counts": (n,), "gyro": (n, 3), "accel": (n, 3), "rpy": (n, 3), "image_mask": (n,),
              "vision_T_world_body": (n, 4, 4), "vision_v_cam": (n, 3), "vision_omega_cam": (n, 3),
              "calib_K": (3, 3), "calib_T_body_cam": (4, 4), "calib_size_px": (2,)}
    for k, shp in expect.items():
        if k in hdr and hdr[k][0] != shp:
            raise FlightError(f"{path}: {k}: shape {hdr[k][0]}, expected {shp}")
    if "images" in hdr and (len(hdr["images"][0]) != 3 or hdr["images"][0][0] != n):
        raise FlightError(f"{path}: images: shape {hdr['images'][0]}, expected ({n}, H, W)")
    try:
        z = np.load(path, allow_pickle=False)
        with z:
            fmt, version = str(z["format"]), int(z["version"])
            if fmt != FORMAT_NAME:
                raise FlightError(f"{path}: format: {fmt!r}, expected {FORMAT_NAME!r}")
            if version > FORMAT_VERSION:
                raise FlightError(f"{path}: version: {version} is newer than this tagsmooth reads ({FORMAT_VERSION})")
            d = {k: z[k] for k in z.files}
    except FlightError:
        raise
    except Exception as e:
        raise FlightError(f"{path}: file: cannot read (truncated or corrupt?): {_one_line(e)}") from None
    try:
        return _flight_from_arrays(path, d, n)
    except FlightError:
        raise
    except Exception as e:   # arrays of the right shapes but inconsistent content or dtypes
        raise FlightError(f"{path}: file: inconsistent content: {_one_line(e)}") from None


def _flight_from_arrays(path: Path, d: dict, n: int) -> Flight:
    counts = d["tag_counts"]
    if np.any(counts < 0) or counts.sum() != len(d["tag_ids"]) or d["tag_corners_px"].shape != (len(d["tag_ids"]), 5, 2):
        raise FlightError(f"{path}: tag_counts: do not match tag_ids/tag_corners_px")
    if not np.all(np.diff(d["t"]) > 0):
        raise FlightError(f"{path}: t: packet times are not strictly increasing")
    splits = np.cumsum(counts)[:-1]
    tags = [Tags(i, c) for i, c in zip(np.split(d["tag_ids"].astype(int), splits), np.split(d["tag_corners_px"], splits))]
    try:
        tm = json.loads(str(d["calib_tagmap"])) if "calib_tagmap" in d else {}
        if "col_gaps" in tm:
            tm["col_gaps"] = tuple(tuple(g) for g in tm["col_gaps"])
        w, h = (int(x) for x in d.get("calib_size_px", (376, 240)))
        calib = Calibration(camera=Camera(K=d["calib_K"], dist=d.get("calib_dist"), width_px=w, height_px=h),
                            T_body_cam=d.get("calib_T_body_cam", np.eye(4)), tagmap=TagMap(**tm))
        meta = json.loads(str(d["meta"]))
    except (ValueError, TypeError) as e:
        raise FlightError(f"{path}: calib/meta: cannot decode: {_one_line(e)}") from None
    for k in list(d):
        if k.startswith("meta/"):
            meta[k[5:]] = d[k]
        elif k.startswith("metar/") and k.endswith("/data"):
            key = k[6:-5]
            lens = d[f"metar/{key}/len"]
            if lens.sum() != len(d[k]) or np.any(lens < 0):
                raise FlightError(f"{path}: meta {key!r}: lengths do not match its data")
            meta[key] = np.split(d[k], np.cumsum(lens)[:-1]) if len(lens) else []
    images = None
    if "images" in d:
        mask = d["image_mask"]
        images = [d["images"][i] if mask[i] else None for i in range(n)]
    truth = None
    if "truth_t" in d:
        m = d["truth_t"].shape
        if d["truth_p_world_body"].shape != m + (3,) or d["truth_R_world_body"].shape != m + (3, 3):
            raise FlightError(f"{path}: truth: shapes do not match truth_t {m}")
        truth = Truth(d["truth_t"], d["truth_p_world_body"], d["truth_R_world_body"], d.get("truth_v_world"), d.get("truth_omega"))
    vision = None
    if "vision_T_world_body" in d:
        vision = VisionEstimates(d["vision_T_world_body"], d["vision_v_cam"], d["vision_omega_cam"])
    skipped = [(int(i), str(r)) for i, r in zip(d.get("skipped_index", []), d.get("skipped_reason", []))]
    return Flight(name=str(d.get("name", path.stem)), t=d["t"], tags=tags, calib=calib, images=images,
                  gyro=d.get("gyro"), accel=d.get("accel"), rpy=d.get("rpy"), truth=truth, vision=vision,
                  skipped=skipped, meta=meta)
