"""Course vision-estimate files (``proj2_datasetN.mat``): measurement-level flights.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from frontends.config import FrontendConfig
from frontends.core.calib import resolve
from frontends.core.errors import FlightError
from frontends.core.flight import Flight, Tags, Truth, VisionEstimates
from frontends.core.geometry import euler_to_R, make_T
from frontends.logs.checks import check_gaps, numeric, packet_order
from frontends.logs.matfile import _loadmat
from frontends.logs.vicon import _vicon_arrays, truth_from_vicon

log = logging.getLogger(__name__)


VISION_KEYS = ("time", "position", "angle", "linearVel", "angVel")


# ---------------------------------------------------------------------------------------------
# course vision-estimate files
# ---------------------------------------------------------------------------------------------
def _rows3(a, name: str, n: int, source: str) -> np.ndarray:
    a = numeric(a, name, source)
    if a.ndim == 2 and a.shape == (3, n) and n != 3:
        a = a.T
    if a.shape != (n, 3):
        raise FlightError(f"{source}: {name}: expected shape ({n}, 3) for {n} time stamps, got {a.shape}")
    bad = ~np.all(np.isfinite(a), axis=1)
    if np.any(bad):
        raise FlightError(f"{source}: packet {int(np.flatnonzero(bad)[0])}: {name} is not finite")
    return a


def read_vision(path, vicon_path=None, config: FrontendConfig | None = None, calib_patches=(), *,
                _mat: dict | None = None) -> Flight:
    """A course vision-estimate file (``proj2_datasetN.mat``: time, position, angle (ZYX),
    linearVel, angVel) -> a measurement-level Flight: ``vision`` holds the per-packet body poses
    and the camera-frame twists, tags are empty and there is no IMU.

    ``vicon_path``: the Vicon file beside it (or a ``Truth``). A 9-row Vicon file is the truth *at
    the packet times* (as handed out): it must have one sample per packet at the same times,
    otherwise the files do not belong together. A 12-row (100 Hz) Vicon stream may differ.
    """
    path = Path(path)
    cfg = config if config is not None else FrontendConfig()
    calib = resolve(None, calib_patches)
    mat = _mat if _mat is not None else _loadmat(path)
    missing = [k for k in VISION_KEYS if k not in mat]
    if missing:
        raise FlightError(f"{path}: {missing[0]}: missing (a vision-estimate file has {', '.join(VISION_KEYS)})")
    t = numeric(mat["time"], "time", str(path)).ravel()
    n = t.size
    if n == 0:
        raise FlightError(f"{path}: time: empty")
    if not np.all(np.isfinite(t)):
        raise FlightError(f"{path}: packet {int(np.flatnonzero(~np.isfinite(t))[0])}: time is not finite")
    pos, ang, vel, omg = (_rows3(mat[k], k, n, str(path)) for k in VISION_KEYS[1:])
    sel, skipped = packet_order(t)        # time glitches dropped, mild disorder sorted, duplicates out
    check_gaps(t[sel], lambda i: f"{path}: packet {sel[i]}")
    if not np.all(np.diff(t) > 0):
        log.info("%s: time stamps out of order: sorted%s", path, f", {len(skipped)} packets dropped" if skipped else "")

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
