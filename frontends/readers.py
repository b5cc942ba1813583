"""Flight logs in and out: course ``studentdata*.mat``, course vision-estimate files, own format.

``read_flight(path)`` looks at the content, not the name:

- a MAT file with ``data`` -> a course log (``read_studentdata``); its ``vicon``/``time`` become
  the truth unless ``truth`` (a Vicon file path or a ``Truth``) is given;
- a MAT file with ``time position angle linearVel angVel`` -> a vision-estimate file
  (``read_vision``), measurement level; ``truth`` is then the Vicon file beside it;
- a zip (``.npz``) -> the project's own format (``load_flight``).

Quirks of DATA.md handled by the course reader, and what happens to each:

- empty ``id``/``p*`` (0x0): a packet without tags; one tag: scalar ``id``, 2-vector ``p*``;
- ``drpy`` instead of ``omg`` (a log line); ``acc`` in g: detected from the median norm
  (~1 -> g, ~9.81 -> m/s²), converted, logged; ``config.imu.accel_unit`` 'g'/'mps2' forces it;
- RGB (H, W, 3) images -> grayscale; float images in [0, 1] -> uint8; empty ``img`` -> None;
- ``is_ready`` false -> the packet is skipped, recorded in ``Flight.skipped`` as 'not ready'
  (its content is not validated);
- unsorted time stamps -> sorted (a log line); packets with exactly the time stamp of an earlier
  one -> skipped as 'duplicate time stamp';
- tag ids outside the mat -> those tags dropped (the packet stays), listed in
  ``meta['dropped_tags']`` as [file packet index, id];
- packets before the Vicon starts are kept; the truth there is NaN (``Truth.at``); counted in
  ``meta['packets_before_truth']``;
- tags with a point more than ``IMAGE_MARGIN_PX`` outside the image -> those tags dropped (they
  were not seen in it: broken corners give a confidently wrong pose), listed in
  ``meta['tags_outside_image']`` as [file packet index, id];
- non-finite Vicon samples and repeated Vicon time stamps -> dropped, counted in
  ``meta['truth_samples_dropped']``.
The flight summary counts all of these (``skipped_reasons``, ``tags_dropped``,
``truth_samples_dropped``).

Broken files raise ``FlightError`` with one line: ``<file>: packet <k> (data(<k+1>)): <problem>``
or ``<file>: <variable>: <problem>``. NaN/Inf in an IMU sample, a time stamp, corners or the
on-board attitude of a ready packet is an error, not a skip: a logger that writes NaN into a
packet it marks ready is broken, and silently dropping such packets would hide it.
Packet indices are zero-based positions in the file (MATLAB's ``data(k+1)``). Also errors: a
packet more than ``MAX_PACKET_GAP_S`` from all others (a broken clock), IMU values beyond any
sensor's range, text or complex values in numeric fields, images of other sizes or with values
outside 0..255, and MAT headers that claim more than the file holds or that scipy's reader would
crash on (checked by a walk over the headers before scipy reads anything, ``_check_mat_sizes``).
"""
from __future__ import annotations

import json
import logging
import os
import tempfile
import zipfile
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from . import FlightError
from .calib import Calibration, Camera, TagMap
from .config import Config
from .flight import Flight, Tags, Truth, VisionEstimates
from .geometry import euler_to_R, make_T

log = logging.getLogger(__name__)

VISION_KEYS = ("time", "position", "angle", "linearVel", "angVel")
TAG_FIELDS = ("p0", "p1", "p2", "p3", "p4")
FORMAT_NAME = "tagsmooth-flight"
FORMAT_VERSION = 1
MAX_LOAD_BYTES = 16 * 2**30   # refuse own-format files whose arrays claim more than this
MAX_PACKET_GAP_S = 60.0       # packets further apart than this: a broken time stamp (or two logs)
MAX_GYRO = 100.0              # rad/s: beyond any MEMS gyroscope's range (~35 rad/s at +-2000 deg/s)
MAX_ACC = 2000.0              # m/s² (or g): beyond any accelerometer's range
IMAGE_MARGIN_PX = 2.0         # a tag point further outside the image than this was not seen in it


# ---------------------------------------------------------------------------------------------
# entry point
# ---------------------------------------------------------------------------------------------
def read_flight(path, truth=None, calib: Calibration | None = None, config: Config | None = None) -> Flight:
    """Read any supported flight log (see the module docstring). ``truth``: None, a path to a
    Vicon file (``time`` + ``vicon`` 9xN or 12xN) or a ``Truth``; it replaces the log's own."""
    path = Path(path)
    head = _head(path)
    if head.startswith(b"PK"):
        flight = load_flight(path)
        if truth is not None:
            flight.truth = _resolve_truth(truth, (config or Config()).euler)
        return flight
    mat = _loadmat(path, head)
    if "data" in mat:
        return read_studentdata(path, truth=truth, calib=calib, config=config, _mat=mat)
    if all(k in mat for k in VISION_KEYS):
        return read_vision(path, truth, calib=calib, config=config, _mat=mat)
    found = ", ".join(sorted(k for k in mat if not k.startswith("__"))) or "none"
    raise FlightError(f"{path}: data: no 'data' variable and not a vision-estimate file "
                      f"(variables found: {found})")


# ---------------------------------------------------------------------------------------------
# MAT loading
# ---------------------------------------------------------------------------------------------
def _head(path: Path, n: int = 1024) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except FileNotFoundError:
        raise FlightError(f"{path}: file: no such file") from None
    except IsADirectoryError:
        raise FlightError(f"{path}: file: is a directory, not a flight log") from None
    except OSError as e:
        raise FlightError(f"{path}: file: cannot read: {e.strerror or e}") from None


def _one_line(e: BaseException) -> str:
    s = str(e).strip().splitlines()
    return (s[0] if s else type(e).__name__)[:200]


def _loadmat(path: Path, head: bytes | None = None) -> dict:
    """scipy.io.loadmat with the course options, or a one-line FlightError."""
    head = _head(path) if head is None else head
    if len(head) >= 520 and head[512:520] == b"\x89HDF\r\n\x1a\n":
        raise FlightError(f"{path}: file: MATLAB v7.3 (HDF5) files are not supported; save it with -v7")
    if len(head) < 128 or head[126:128] not in (b"IM", b"MI"):
        raise FlightError(f"{path}: file: not a MATLAB v5 MAT file (no MAT header)")
    _check_mat_sizes(path, "<" if head[126:128] == b"IM" else ">")
    try:
        return scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    except Exception as e:  # scipy raises many types on corrupt input; all mean the same here
        key = _broken_variable(path)
        where = f"variable {key!r}" if key else "file"
        raise FlightError(f"{path}: {where}: cannot read (truncated or corrupt file?): {_one_line(e)}") from None


# MAT v5 element and array-class codes (MATLAB "MAT-File Format", tables 1-1 and 1-3)
_MI_INT8, _MI_INT32, _MI_UINT32, _MI_MATRIX, _MI_COMPRESSED = 1, 5, 6, 14, 15
_MI_SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8}   # numeric element types
_MI_TEXT = {16, 17, 18}                                                     # miUTF8/16/32 (char only)
_MX_CELL, _MX_STRUCT, _MX_OBJECT, _MX_CHAR, _MX_SPARSE = 1, 2, 3, 4, 5      # 6..15: numeric classes


class _MatStream:
    """Sequential reader over a MAT element stream (raw or zlib-inflated), that can skip
    without keeping the bytes: the structure check below never holds more than one chunk."""

    def __init__(self, f, nbytes: int, compressed: bool):
        import zlib
        self.f, self.left, self.pos, self.buf = f, nbytes, 0, bytearray()
        self.z = zlib.decompressobj() if compressed else None

    def _fill(self, n: int) -> None:
        while len(self.buf) < n:
            if self.z is not None and self.z.unconsumed_tail:
                chunk = self.z.unconsumed_tail
            else:
                if self.left <= 0:
                    raise EOFError("element ends early")
                chunk = self.f.read(min(self.left, 1 << 16))
                if not chunk:
                    raise EOFError("file ends early")
                self.left -= len(chunk)
            self.buf += self.z.decompress(chunk, 1 << 20) if self.z is not None else chunk

    def read(self, n: int) -> bytes:
        self._fill(n)
        out = bytes(self.buf[:n])
        del self.buf[:n]
        self.pos += n
        return out

    def skip(self, n: int) -> None:
        while n > 0:
            k = min(n, 1 << 20)
            self._fill(k)
            del self.buf[:k]
            self.pos += k
            n -= k


def _check_mat_sizes(path: Path, bo: str) -> None:
    """Walk the array headers of a MAT v5 file (nested structs and cells included) before scipy
    reads it, and refuse what scipy cannot read safely:

    - headers claiming more elements than their bytes can hold: scipy makes
      ``np.empty(dims, object)`` for cell and struct arrays from the header alone (a 200-byte
      file claiming a 25000x20000 cell array costs 4 GB and 4 s before it fails). Each
      cell/struct element needs at least an 8-byte tag, each numeric element its bytes;
    - numeric data of a wrong element type, size or count, a complex flag without its
      imaginary part, unknown array classes: scipy 1.17 reads past the element and crashes the
      process (a segmentation fault, found by the byte-flip property test).

    Short or truncated files are left to scipy, which reports them."""
    import struct as st

    def bad(name, what):
        raise FlightError(f"{path}: {name}: {what}: corrupt file, refused before reading it")

    def head(s, end, name):
        """(type, nbytes, inline bytes or None) of the next element, checked to end by ``end``."""
        tag = s.read(8)
        typ, nb = st.unpack(bo + "II", tag)
        if typ >> 16:                              # small data element: its bytes in the tag
            typ, nb, inline = typ & 0xFFFF, typ >> 16, tag[4:4 + (typ >> 16)]
            if nb > 4:
                bad(name, "small data element longer than 4 bytes")
        else:
            inline = None
            if s.pos + nb > end:
                bad(name, f"a data element of {nb} bytes runs past its array")
        return typ, nb, inline

    def payload(s, nb, inline):
        if inline is not None:
            return inline
        data = s.read(nb)
        s.skip(-nb % 8)
        return data

    def matrix(s, nbytes, name):
        if nbytes == 0:
            return                                 # an empty cell / struct-field element
        end = s.pos + nbytes
        typ, nb, inl = head(s, end, name)
        flags = payload(s, nb, inl)
        if typ != _MI_UINT32 or len(flags) != 8:
            bad(name, "array flags missing")
        word = st.unpack(bo + "I", flags[:4])[0]
        cls, is_complex = word & 0xFF, bool(word & 0x800)
        typ, nb, inl = head(s, end, name)
        dims_raw = payload(s, nb, inl)
        if typ != _MI_INT32 or len(dims_raw) < 8 or len(dims_raw) % 4:
            bad(name, "array dimensions missing")
        dims = st.unpack(bo + f"{len(dims_raw) // 4}i", dims_raw)
        typ, nb, inl = head(s, end, name)
        vname = payload(s, nb, inl)
        if typ != _MI_INT8:
            bad(name, "array name missing")
        name = name or vname.decode("latin-1", "replace") or "?"
        n = 1
        for d in dims:
            n *= d
        shape = "x".join(map(str, dims))
        if any(d < 0 for d in dims) or (cls != _MX_SPARSE and n > end - s.pos):
            raise FlightError(f"{path}: {name}: header claims a {shape} array ({n} elements) in {nbytes} "
                              "bytes: corrupt file, refused before allocating it")
        if cls == _MX_CHAR or 6 <= cls <= 15:
            for part in ("real", "imaginary")[: 1 + is_complex]:
                typ, nb, inl = head(s, end, name)
                if typ in _MI_SIZE:
                    if nb != n * _MI_SIZE[typ]:
                        bad(name, f"{part} part of a {shape} array holds {nb} bytes of {_MI_SIZE[typ]}-byte values")
                elif not (cls == _MX_CHAR and typ in _MI_TEXT):
                    bad(name, f"{part} part of element type {typ}")
                if inl is None:
                    s.skip(nb + (-nb % 8))
        elif cls in (_MX_CELL, _MX_STRUCT, _MX_OBJECT):
            nfields = 1
            if cls != _MX_CELL:
                if cls == _MX_OBJECT:
                    payload(s, *head(s, end, name)[1:])        # class name
                typ, nb, inl = head(s, end, name)
                fl = payload(s, nb, inl)
                typ2, nb2, inl2 = head(s, end, name)
                names = payload(s, nb2, inl2)
                if typ != _MI_INT32 or len(fl) != 4 or typ2 != _MI_INT8:
                    bad(name, "struct field names missing")
                flen = st.unpack(bo + "i", fl)[0]
                if flen <= 0 or len(names) % flen:
                    bad(name, f"struct field names of length {flen} in {len(names)} bytes")
                nfields = len(names) // flen
            if n * nfields * 8 > end - s.pos:
                raise FlightError(f"{path}: {name}: header claims {n} x {nfields} cell/struct elements in "
                                  f"{end - s.pos} bytes: corrupt file, refused before allocating it")
            for _ in range(n * nfields):
                typ, nb, inl = head(s, end, name)
                if typ != _MI_MATRIX or inl is not None:
                    bad(name, f"cell or struct element of type {typ}")
                matrix(s, nb, name)
        elif cls != _MX_SPARSE:
            bad(name, f"array class {cls} is not supported")
        if s.pos < end:
            s.skip(end - s.pos)

    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            f.seek(128)
            while f.tell() + 8 <= size:
                typ, nb = st.unpack(bo + "II", f.read(8))
                nxt = f.tell() + nb
                if typ in (_MI_MATRIX, _MI_COMPRESSED):
                    s = _MatStream(f, min(nb, size - f.tell()), typ == _MI_COMPRESSED)
                    if typ == _MI_COMPRESSED:
                        ityp, inb = st.unpack(bo + "II", s.read(8))
                        if ityp != _MI_MATRIX:
                            return
                        if inb > MAX_LOAD_BYTES:
                            raise FlightError(f"{path}: file: a variable claims {inb} bytes uncompressed "
                                              f"(more than {MAX_LOAD_BYTES / 2**30:.0f} GiB)")
                        matrix(s, inb, None)
                    else:
                        matrix(s, nb, None)
                f.seek(nxt)
    except FlightError:
        raise
    except Exception:        # short, truncated or odd files: scipy gives the reading error
        return


def _broken_variable(path: Path):
    """Name of the first variable that fails to load (error path only)."""
    try:
        names = [w[0] for w in scipy.io.whosmat(path)]
    except Exception:
        return None
    for name in names:
        try:
            scipy.io.loadmat(path, variable_names=[name])
        except Exception:
            return name
    return None


# ---------------------------------------------------------------------------------------------
# truth (Vicon)
# ---------------------------------------------------------------------------------------------
def truth_from_vicon(time, vicon, euler: str = "ZYX", source: str = "vicon", counts: dict | None = None) -> Truth:
    """Vicon ``time`` (M,) and ``vicon`` (9 or 12, M) = x y z roll pitch yaw vx vy vz [wx wy wz]
    -> Truth (sorted, duplicate time stamps and non-finite samples dropped; their number goes
    to ``counts['truth_samples_dropped']`` when a dict is given)."""
    t = np.asarray(time, dtype=float).ravel()
    V = np.asarray(vicon, dtype=float)
    if V.ndim == 1:
        V = V.reshape(-1, 1)
    if V.ndim != 2:
        raise FlightError(f"{source}: vicon: expected a 9xM or 12xM matrix, got shape {V.shape}")
    if V.shape[0] not in (9, 12) and V.shape[1] in (9, 12):
        V = V.T  # stored M x 12: unambiguous unless M is 9 or 12
    if V.shape[0] not in (9, 12):
        raise FlightError(f"{source}: vicon: expected 9 or 12 rows (x y z roll pitch yaw vx vy vz [wx wy wz]), got shape {V.shape}")
    if V.shape[1] != t.size:
        raise FlightError(f"{source}: time: {t.size} Vicon time stamps for {V.shape[1]} Vicon samples")
    # a sample needs a finite time, position and attitude; velocity / rate rows that are NaN
    # throughout mean "not recorded" (None), NaN in some samples stays NaN there
    good = np.isfinite(t) & np.all(np.isfinite(V[:6]), axis=0)
    if not np.any(good):
        raise FlightError(f"{source}: vicon: no finite Vicon sample")
    if not np.all(good):
        log.info("%s: %d non-finite Vicon samples dropped", source, int(np.sum(~good)))
    t, V = t[good], V[:, good]
    order = np.argsort(t, kind="stable")
    t, V = t[order], V[:, order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, V = t[keep], V[:, keep]
    if counts is not None:
        counts["truth_samples_dropped"] = int(good.size - t.size)
    def rows(a, b):
        if V.shape[0] < b or np.all(np.isnan(V[a:b])):
            return None
        return V[a:b].T.copy()

    return Truth(t=t, p_world_body=V[0:3].T.copy(), R_world_body=euler_to_R(V[3:6].T, euler),
                 v_world=rows(6, 9), omega=rows(9, 12))


def _vicon_arrays(path: Path):
    mat = _loadmat(path)
    for k in ("vicon", "time"):
        if k not in mat:
            raise FlightError(f"{path}: {k}: missing (a Vicon file has 'time' and 'vicon')")
    return mat["time"], mat["vicon"]


def read_vicon(path, euler: str = "ZYX", counts: dict | None = None) -> Truth:
    """A Vicon file (``time`` 1xM, ``vicon`` 9xM or 12xM; a studentdata file works too)."""
    path = Path(path)
    t, V = _vicon_arrays(path)
    return truth_from_vicon(t, V, euler, str(path), counts)


def _resolve_truth(truth, euler, counts: dict | None = None):
    if truth is None or isinstance(truth, Truth):
        return truth
    return read_vicon(truth, euler, counts)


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
        a = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY if a.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
        mode = "rgb"
    if a.shape != (cam.height_px, cam.width_px):
        raise FlightError(f"{where}: img has shape {a.shape}, the camera is {cam.height_px}x{cam.width_px}")
    return np.ascontiguousarray(a), mode


def read_studentdata(path, truth=None, calib: Calibration | None = None, config: Config | None = None, *,
                     _mat: dict | None = None) -> Flight:
    """A course log ``studentdata*.mat`` (DATA.md) -> Flight, every quirk handled (module docstring)."""
    path = Path(path)
    cfg = config if config is not None else Config()
    calib = calib if calib is not None else cfg.calibration_obj()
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
    vicon_vars = (mat.get("time"), mat.get("vicon"))
    del mat, data, _mat
    if not ts:
        raise FlightError(f"{path}: data: no ready packet ({len(skipped)} packets, all is_ready false)")

    t = np.asarray(ts)
    file_idx = np.asarray(file_idx)
    order = np.argsort(t, kind="stable")
    was_sorted = bool(np.all(order == np.arange(t.size)))
    _check_gaps(t[order], file_idx[order], lambda i: f"{path}: packet {i} (data({i + 1}))")
    if not was_sorted:
        log.info("%s: packet time stamps out of order: sorted", path)
    t_sorted = t[order]
    dup = np.concatenate([[False], np.diff(t_sorted) == 0])
    skipped.extend((int(file_idx[i]), "duplicate time stamp") for i in order[dup])
    sel = order[~dup]
    if dropped_tags:
        log.info("%s: %d tag detections with ids outside the mat dropped", path, len(dropped_tags))
    if outside_tags:
        log.info("%s: %d tag detections with corners outside the image dropped", path, len(outside_tags))

    gyro_a = acc_a = None
    unit = None
    if gyro_field is not None:
        gyro_a = np.asarray(gyro)[sel]
        acc_a, unit = _accel_to_mps2(np.asarray(acc)[sel], cfg, str(path))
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
        gyro=gyro_a, accel=acc_a, rpy=None if not has_rpy else np.asarray(rpy)[sel],
        truth=truth_obj, skipped=sorted(skipped), meta=meta,
    )
    return flight


def _check_gaps(t_sorted: np.ndarray, file_idx: np.ndarray, where) -> None:
    """Refuse packets more than MAX_PACKET_GAP_S away from the others (a broken time stamp:
    estimators would integrate over it); the packet named is the first of the smaller side."""
    gaps = np.diff(t_sorted)
    if gaps.size and gaps.max() > MAX_PACKET_GAP_S:
        j = int(np.argmax(gaps))
        i = 0 if j + 1 <= t_sorted.size - j - 1 else j + 1
        raise FlightError(f"{where(int(file_idx[i]))}: t = {t_sorted[i]:.6g} s is {gaps[j]:.3g} s away from the "
                          f"other packets (more than {MAX_PACKET_GAP_S:g} s): a broken time stamp?")


def _accel_to_mps2(acc: np.ndarray, cfg: Config, source: str):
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


# ---------------------------------------------------------------------------------------------
# course vision-estimate files
# ---------------------------------------------------------------------------------------------
def _rows3(a, name: str, n: int, source: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 2 and a.shape == (3, n) and n != 3:
        a = a.T
    if a.shape != (n, 3):
        raise FlightError(f"{source}: {name}: expected shape ({n}, 3) for {n} time stamps, got {a.shape}")
    bad = ~np.all(np.isfinite(a), axis=1)
    if np.any(bad):
        raise FlightError(f"{source}: packet {int(np.flatnonzero(bad)[0])}: {name} is not finite")
    return a


def read_vision(path, vicon_path=None, calib: Calibration | None = None, config: Config | None = None, *,
                _mat: dict | None = None) -> Flight:
    """A course vision-estimate file (``proj2_datasetN.mat``: time, position, angle (ZYX),
    linearVel, angVel) -> a measurement-level Flight: ``vision`` holds the per-packet body poses
    and the camera-frame twists, tags are empty and there is no IMU.

    ``vicon_path``: the Vicon file beside it (or a ``Truth``). A 9-row Vicon file is the truth *at
    the packet times* (as handed out): it must have one sample per packet at the same times,
    otherwise the files do not belong together. A 12-row (100 Hz) Vicon stream may differ.
    """
    path = Path(path)
    cfg = config if config is not None else Config()
    calib = calib if calib is not None else cfg.calibration_obj()
    mat = _mat if _mat is not None else _loadmat(path)
    missing = [k for k in VISION_KEYS if k not in mat]
    if missing:
        raise FlightError(f"{path}: {missing[0]}: missing (a vision-estimate file has {', '.join(VISION_KEYS)})")
    t = np.asarray(mat["time"], dtype=float).ravel()
    n = t.size
    if n == 0:
        raise FlightError(f"{path}: time: empty")
    if not np.all(np.isfinite(t)):
        raise FlightError(f"{path}: packet {int(np.flatnonzero(~np.isfinite(t))[0])}: time is not finite")
    pos, ang, vel, omg = (_rows3(mat[k], k, n, str(path)) for k in VISION_KEYS[1:])
    order = np.argsort(t, kind="stable")
    dup = np.concatenate([[False], np.diff(t[order]) == 0])
    skipped = sorted((int(i), "duplicate time stamp") for i in order[dup])
    sel = order[~dup]
    _check_gaps(t[order], order, lambda i: f"{path}: packet {i}")
    if not np.array_equal(order, np.arange(n)):
        log.info("%s: time stamps out of order: sorted", path)

    truth, counts = None, {}
    if isinstance(vicon_path, Truth):
        truth = vicon_path
    elif vicon_path is not None:
        vp = Path(vicon_path)
        vt, V = _vicon_arrays(vp)
        vt = np.asarray(vt, float).ravel()
        rows = np.asarray(V).shape[0] if np.ndim(V) == 2 else None
        if rows == 9 or (np.ndim(V) == 2 and np.asarray(V).shape[1] == 9 and rows not in (9, 12)):
            if vt.size != n:
                raise FlightError(f"{vp}: time: {vt.size} Vicon samples for the {n} packets of {path} "
                                  "(a 9-row Vicon file must be at the packet times)")
            off = np.max(np.abs(np.sort(vt) - np.sort(t)))
            if off > 1e-3:
                raise FlightError(f"{vp}: time: Vicon time stamps differ from those of {path} by up to {off:.3g} s")
        truth = truth_from_vicon(vt, V, cfg.euler, str(vp), counts)

    t_s = t[sel]
    T = make_T(euler_to_R(ang[sel], cfg.euler), pos[sel])
    return Flight(
        name=path.stem, t=t_s, tags=[Tags.empty() for _ in range(sel.size)], calib=calib,
        truth=truth, vision=VisionEstimates(T, vel[sel].copy(), omg[sel].copy()), skipped=skipped,
        meta={"format": "vision", "path": str(path), "euler": cfg.euler,
              "vicon_path": None if vicon_path is None or isinstance(vicon_path, Truth) else str(vicon_path),
              **counts},
    )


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
