"""Ground truth from Vicon arrays and files.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from frontends.core.errors import FlightError
from frontends.core.flight import Truth
from frontends.core.geometry import euler_to_R
from frontends.logs.checks import MAX_POSITION_M, numeric
from frontends.logs.matfile import _loadmat

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# truth (Vicon)
# ---------------------------------------------------------------------------------------------
def truth_from_vicon(time, vicon, euler: str = "ZYX", source: str = "vicon", counts: dict | None = None) -> Truth:
    """Vicon ``time`` (M,) and ``vicon`` (9 or 12, M) = x y z roll pitch yaw vx vy vz [wx wy wz]
    -> Truth (sorted, duplicate time stamps and non-finite samples dropped; their number goes
    to ``counts['truth_samples_dropped']`` when a dict is given)."""
    t = numeric(time, "time", source).ravel()
    V = numeric(vicon, "vicon", source)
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
    with np.errstate(invalid="ignore"):
        wild = np.isfinite(V[:6]).all(axis=0) & ((np.abs(V[:3]).max(axis=0) > MAX_POSITION_M)
                                                 | (np.abs(V[3:6]).max(axis=0) > 1e3))
    if wild.any():
        i = int(np.flatnonzero(wild)[0])
        raise FlightError(f"{source}: vicon: sample {i} = {np.round(V[:6, i], 3).tolist()}: position beyond "
                          f"{MAX_POSITION_M:g} m or angles beyond 1000 rad (a broken file)")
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
    mat = _loadmat(path, variables=["vicon", "time"])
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
