"""The files of the output contract (DESIGN.md): trajectory CSVs and JSON; atomic single-file writes.

A run's folder as a whole (staged, then switched by one rename, owning only what it wrote) is
``graph.outputs.rundir.RunDir``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from graph.estimators.base import TrajectoryEstimate

CSV_HEADER = "t,x,y,z,qw,qx,qy,qz,vx,vy,vz"


def trajectory_csv(est: TrajectoryEstimate) -> str:
    q = est.quat_wxyz()
    rows = np.column_stack([est.t, est.p_world_body, q, est.v_world])
    rows = np.where(np.isfinite(rows), rows, np.nan)        # inf is written as nan too
    lines = [CSV_HEADER]
    lines.extend(",".join(map(repr, r)) for r in rows.tolist())   # repr: the shortest round trip
    return "\n".join(lines) + "\n"


def read_trajectory_csv(path) -> dict:
    """Read a contract CSV back: {'t', 'p', 'q_wxyz', 'v'} arrays (NaN where absent)."""
    path = Path(path)
    with open(path) as f:
        header = f.readline().strip()
    if header != CSV_HEADER:
        raise ValueError(f"{path}: header {header!r} is not {CSV_HEADER!r}")
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {"t": a[:, 0], "p": a[:, 1:4], "q_wxyz": a[:, 4:8], "v": a[:, 8:11]}


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def to_json(obj) -> str:
    def clean(o):
        if isinstance(o, float) and not np.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, np.generic):
            return clean(o.item())
        return o
    return json.dumps(clean(obj), indent=2, default=_json_default, allow_nan=False)
