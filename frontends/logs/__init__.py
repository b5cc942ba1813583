"""Flight logs in: one reader per format, picked by content (``read_flight``).
"""
from __future__ import annotations

from pathlib import Path

from frontends.config import Config
from frontends.core.calib import Calibration
from frontends.core.errors import FlightError
from frontends.core.flight import Flight
from frontends.logs.matfile import _head, _loadmat
from frontends.logs.npz import load_flight
from frontends.logs.studentdata import read_studentdata
from frontends.logs.vicon import _resolve_truth
from frontends.logs.vision import VISION_KEYS, read_vision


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
