"""Writing flights in the course ``studentdata`` MAT format (DATA.md), quirks included.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import scipy.io

from frontends.core.errors import FlightError
from frontends.core.files import atomic_write
from frontends.core.flight import Flight, Tags
from frontends.core.geometry import R_to_euler

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# writing the course format
# ---------------------------------------------------------------------------------------------
def _mat_tags(tags: Tags):
    """id 1xn and p0..p4 2xn (double), or 0x0 [] when there are none, as MATLAB stores them."""
    n = len(tags)
    if n == 0:
        e = np.zeros((0, 0))
        return e, [e] * 5
    return tags.ids.astype(float).reshape(1, n), [np.ascontiguousarray(tags.corners_px[:, i, :].T) for i in range(5)]


def imu_at_packets(flight: Flight):
    """The IMU as the course format stores it, one sample per packet: the flight's own samples
    when they are at the packet times, else the sample holding at each packet time (a faster IMU
    loses its other samples: the format has no place for them; the writers of formats that do are
    the better choice then)."""
    imu = flight.imu
    if len(imu) == len(flight) and np.array_equal(imu.t, flight.t):
        return imu.gyro, imu.accel
    i = np.clip(np.searchsorted(imu.t, flight.t, side="right") - 1, 0, len(imu) - 1)
    log.info("%s: the IMU at %.0f Hz is written as one sample per packet (%.0f Hz): the course format "
             "holds no more", flight.name, imu.rate_hz, len(flight) / max(flight.duration, 1e-9))
    return imu.gyro[i], imu.accel[i]


def studentdata_dict(flight: Flight, *, acc_in_g: bool | None = None, gyro_field: str | None = None,
                     rgb: bool | None = None, euler: str | None = None) -> dict:
    """The variables of a course log for ``scipy.io.savemat``: ``data`` (1xN struct array with
    is_ready, t, img, id, p0..p4, rpy, omg|drpy, acc), ``vicon`` (12xM or 9xM) and ``time`` (1xM).

    File quirks default to ``flight.meta['studentdata']`` (set by ``simulate``), else to those the
    reader recorded (``gyro_field``, ``accel_unit_in_file``, ``image_mode``). Packets in
    ``flight.skipped`` are written back at their file index as ``is_ready = 0`` placeholders, so
    that reading the file gives the same packets and the same skipped list.
    """
    meta = flight.meta
    sd = meta.get("studentdata", {})
    # defaults: the simulator's quirks, else those of the file the flight was read from
    if acc_in_g is None:
        acc_in_g = sd.get("acc_in_g", meta.get("accel_unit_in_file") == "g")
    if gyro_field is None:
        gyro_field = sd.get("gyro_field") or meta.get("gyro_field") or "omg"
    if rgb is None:
        rgb = sd.get("rgb", "rgb" in str(meta.get("image_mode", "")))
    euler = flight.meta.get("euler", "ZYX") if euler is None else euler
    g = sd.get("gravity", 9.81)
    fields = ["is_ready", "t", "img", "id", "p0", "p1", "p2", "p3", "p4"]
    if flight.rpy is not None:
        fields.append("rpy")
    if flight.has_imu:
        fields += [gyro_field, "acc"]
    n = len(flight)
    gyro = accel = None
    if flight.has_imu:
        gyro, accel = imu_at_packets(flight)
    placeholders = sorted(int(i) for i, _ in flight.skipped)
    n_file = n + len(placeholders)
    is_placeholder = np.zeros(n_file, bool)
    is_placeholder[[i for i in placeholders if i < n_file]] = True
    if len(placeholders) and (placeholders[-1] >= n_file or len(set(placeholders)) != len(placeholders)):
        raise FlightError(f"{flight.name}: skipped: packet indices {placeholders[:5]}... do not fit {n_file} packets")
    data = np.empty((1, n_file), dtype=[(f, object) for f in fields])
    empty = np.zeros((0, 0))
    pos = np.flatnonzero(~is_placeholder)                 # file index of each flight packet
    for k, i in enumerate(pos):
        rec = {"is_ready": np.uint8(1), "t": float(flight.t[k])}
        im = None if flight.images is None else flight.images[k]
        rec["img"] = empty if im is None else (np.repeat(im[:, :, None], 3, axis=2) if rgb else im)
        rec["id"], ps = _mat_tags(flight.tags[k])
        for j in range(5):
            rec[f"p{j}"] = ps[j]
        if flight.rpy is not None:
            rec["rpy"] = flight.rpy[k].reshape(3, 1)
        if flight.has_imu:
            rec[gyro_field] = gyro[k].reshape(3, 1)
            rec["acc"] = (accel[k] / g if acc_in_g else accel[k]).reshape(3, 1)
        data[0, i] = tuple(rec[f] for f in fields)
    for i in np.flatnonzero(is_placeholder):
        # a placeholder's time: between its neighbours (the reader never looks at it)
        before = flight.t[np.searchsorted(pos, i) - 1] if np.searchsorted(pos, i) > 0 else flight.t[0]
        rec = {f: empty for f in fields}
        rec["is_ready"], rec["t"] = np.uint8(0), float(before)
        for f in ("rpy", gyro_field, "acc"):
            if f in rec:
                rec[f] = np.zeros((3, 1))
        data[0, i] = tuple(rec[f] for f in fields)
    out = {"data": data}
    tr = flight.truth
    if tr is not None:
        rows = [tr.p_world_body.T, R_to_euler(tr.R_world_body, euler).T,
                (tr.v_world if tr.v_world is not None else np.full((len(tr), 3), np.nan)).T]
        if tr.omega is not None:
            rows.append(tr.omega.T)
        out["vicon"] = np.vstack(rows)
        out["time"] = tr.t.reshape(1, -1)
    return out


def write_studentdata(flight: Flight, path, **quirks) -> None:
    """Write ``flight`` as a course ``studentdata`` MAT file (exactly DATA.md), atomically
    (temp file beside ``path`` + rename). ``quirks``: see ``studentdata_dict``."""
    path = Path(path)
    d = studentdata_dict(flight, **quirks)
    try:
        atomic_write(path, lambda f: scipy.io.savemat(f, d, format="5", oned_as="row"))
    except OSError as e:
        raise FlightError(f"{path}: file: cannot write: {e.strerror or e}") from None
