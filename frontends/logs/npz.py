"""The project's own flight format (.npz, no pickle).
"""
from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np

from frontends.config import FrontendConfig
from frontends.core.calib import PARTS, Calibration, resolve
from frontends.core.errors import ConfigError, FlightError
from frontends.core.files import atomic_write
from frontends.core.flight import Flight, ImuData, Tags, Truth, VisionEstimates
from frontends.logs.matfile import MAX_LOAD_BYTES, _one_line
from frontends.logs.vicon import _resolve_truth

FORMAT_NAME = "tagsmooth-flight"
FORMAT_VERSION = 2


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
    """Write ``flight`` in the project's own format (.npz, no pickle), atomically. Version 2: the
    calibration whole (``Calibration.to_dict``, so every part round-trips, new ones included) and
    the IMU as its own stream (``imu_t``, ``imu_gyro``, ``imu_accel``)."""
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
    if flight.rpy is not None:
        a["rpy"] = np.asarray(flight.rpy, float)
    if flight.imu is not None:
        a["imu_t"], a["imu_gyro"], a["imu_accel"] = flight.imu.t, flight.imu.gyro, flight.imu.accel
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
    a["calibration"] = np.array(json.dumps({"calibration": flight.calib.to_dict(), "sources": dict(flight.calib.sources)}))
    a["meta"] = np.array(_meta_encode(flight.meta, a))
    atomic_write(path, lambda f: _write_npz(f, a))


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


def load_flight(path, truth=None, config=None, calib_patches=()) -> Flight:
    """Read the project's own format (see ``save_flight``; version 1 files too). The file's own
    calibration, then ``calib_patches``; ``truth`` (a Vicon file or a Truth) replaces the file's."""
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
    for k in ("format", "version", "t", "tag_counts", "tag_ids", "tag_corners_px", "meta"):
        if k not in hdr:
            raise FlightError(f"{path}: {k}: missing (not a tagsmooth flight file)")
    n = hdr["t"][0][0] if len(hdr["t"][0]) == 1 else -1
    m = hdr["imu_t"][0][0] if "imu_t" in hdr and len(hdr["imu_t"][0]) == 1 else -1
    expect = {"t": (n,), "tag_counts": (n,), "gyro": (n, 3), "accel": (n, 3), "rpy": (n, 3), "image_mask": (n,),
              "imu_t": (m,), "imu_gyro": (m, 3), "imu_accel": (m, 3), "calibration": (),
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
            if version < 1:
                raise FlightError(f"{path}: version: {version} is not a format version (1-{FORMAT_VERSION})")
            d = {k: z[k] for k in z.files}
    except FlightError:
        raise
    except Exception as e:
        raise FlightError(f"{path}: file: cannot read (truncated or corrupt?): {_one_line(e)}") from None
    try:
        flight = _flight_from_arrays(path, d, n)
    except FlightError:
        raise
    except Exception as e:   # arrays of the right shapes but inconsistent content or dtypes
        raise FlightError(f"{path}: file: inconsistent content: {_one_line(e)}") from None
    if calib_patches:
        flight.calib = resolve(flight.calib, calib_patches)
    if truth is not None:
        flight.truth = _resolve_truth(truth, (config or FrontendConfig()).euler)
    return flight


def _stored_calibration(path: Path, d: dict) -> Calibration:
    """Version 2: the whole calibration as JSON. Version 1: field by field."""
    if "calibration" in d:
        rec = json.loads(str(d["calibration"]))
        calib = Calibration.from_dict(rec["calibration"], f"{path}: calibration")
        return dataclasses.replace(calib, sources=tuple((p, rec.get("sources", {}).get(p, str(path))) for p in PARTS))
    tm = json.loads(str(d["calib_tagmap"])) if "calib_tagmap" in d else {}
    table = {"camera": {"K": d["calib_K"].tolist(), "dist": d["calib_dist"].tolist() if "calib_dist" in d else [0.0] * 5}}
    if "calib_size_px" in d:
        table["camera"].update(width_px=int(d["calib_size_px"][0]), height_px=int(d["calib_size_px"][1]))
    if "calib_T_body_cam" in d:
        table["extrinsics"] = {"T_body_cam": d["calib_T_body_cam"].tolist()}
    if tm:
        table["tagmap"] = tm
    return Calibration.from_dict(table, f"{path}: calibration")


def _flight_from_arrays(path: Path, d: dict, n: int) -> Flight:
    counts = d["tag_counts"]
    if np.any(counts < 0) or counts.sum() != len(d["tag_ids"]) or d["tag_corners_px"].shape != (len(d["tag_ids"]), 5, 2):
        raise FlightError(f"{path}: tag_counts: do not match tag_ids/tag_corners_px")
    if not np.all(np.diff(d["t"]) > 0):
        raise FlightError(f"{path}: t: packet times are not strictly increasing")
    splits = np.cumsum(counts)[:-1]
    tags = [Tags(i, c) for i, c in zip(np.split(d["tag_ids"].astype(int), splits), np.split(d["tag_corners_px"], splits))]
    try:
        calib = _stored_calibration(path, d)
        meta = json.loads(str(d["meta"]))
    except ConfigError as e:
        raise FlightError(str(e)) from None
    except (ValueError, TypeError, KeyError) as e:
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
    imu = None
    if "imu_t" in d:
        imu = ImuData(d["imu_t"], d["imu_gyro"], d["imu_accel"])
    elif "gyro" in d:                    # version 1: one sample per packet
        imu = ImuData(d["t"], d["gyro"], d["accel"])
    return Flight(name=str(d.get("name", path.stem)), t=d["t"], tags=tags, calib=calib, images=images,
                  imu=imu, rpy=d.get("rpy"), truth=truth, vision=vision, skipped=skipped, meta=meta)
