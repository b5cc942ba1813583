"""Flight logs in: one reader per format behind one interface, picked by content, not by name.

A format is a ``LogFormat``: ``sniff(path, head)`` says from the path and its first bytes whether
the log is of this format (cheap, no parsing), ``read(path, truth=, config=, calib_patches=)``
reads it into a ``Flight``. ``read_flight`` tries the formats of ``FORMATS`` in order.

- course MAT files (``studentdata``: a ``data`` struct array; course vision-estimate files:
  ``time position angle linearVel angVel``), one MAT load shared by both;
- the project's own ``.npz`` (``frontends.logs.npz``);
- EuRoC/ASL folders (``frontends.logs.euroc``: a folder holding ``mav0/``, or ``mav0/`` itself);
- ROS 2 bag folders (``metadata.yaml``) and ROS 1 ``.bag`` files (their ``#ROSBAG V2.0`` magic),
  ``frontends.logs.rosbag``; ``topics`` (``--topics``) names topics by role.

A format that takes reader options (``LogFormat.options``) gets them from ``read_flight(...,
options=)``; an option given for a format that has none of that name is a UsageError.

The calibration of the flight is resolved once, here, in the order of ``frontends.core.calib.
resolve``: the defaults, the log's own (formats that store one), then ``calib_patches`` -- by
default the ``[calibration]`` table of ``config``. A new format: a module in this package with
its sniff and read, and an entry in ``FORMATS``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from frontends.config import FrontendConfig
from frontends.core.calib import Calibration
from frontends.core.errors import FlightError, UsageError
from frontends.core.flight import Flight
from frontends.logs.checks import check_flight
from frontends.logs.euroc import read_euroc, sniff_euroc
from frontends.logs.matfile import _head, _loadmat, mat_variables
from frontends.logs.npz import load_flight
from frontends.logs.rosbag import read_bag, sniff_ros1, sniff_ros2
from frontends.logs.studentdata import read_studentdata
from frontends.logs.vision import VISION_KEYS, read_vision


@dataclass(frozen=True)
class LogFormat:
    name: str
    sniff: Callable[[Path, bytes], bool]
    read: Callable[..., Flight]
    options: tuple = field(default=())       # reader options it takes (``read_flight(options=)``)


def _read_mat(path, truth=None, config=None, calib_patches=()) -> Flight:
    """The course MAT family: which one from the variables' headers, then only the variables that
    reader uses are checked and loaded."""
    names = mat_variables(path)
    if "data" in names:
        mat = _loadmat(path, variables=["data", "vicon", "time"])
        return read_studentdata(path, truth=truth, config=config, calib_patches=calib_patches, _mat=mat)
    if all(k in names for k in VISION_KEYS):
        mat = _loadmat(path, variables=list(VISION_KEYS))
        return read_vision(path, truth, config=config, calib_patches=calib_patches, _mat=mat)
    found = ", ".join(sorted(names)) or "none"
    raise FlightError(f"{path}: data: no 'data' variable and not a vision-estimate file (variables found: {found})")


def _unknown_folder(path, **_):
    inside = sorted(p.name for p in Path(path).iterdir())[:8]
    raise FlightError(f"{path}: is a directory, but neither an EuRoC/ASL log (no mav0/ inside) nor a ROS 2 bag "
                      f"(no metadata.yaml); found: {', '.join(inside) or 'nothing'}")


FORMATS: list[LogFormat] = [
    LogFormat("tagsmooth .npz", lambda p, head: head.startswith(b"PK"), load_flight),
    LogFormat("EuRoC/ASL folder", sniff_euroc, read_euroc),
    LogFormat("ROS 2 bag", sniff_ros2, read_bag, ("topics",)),
    LogFormat("ROS 1 bag", sniff_ros1, read_bag, ("topics",)),
    LogFormat("a folder", lambda p, head: p.is_dir(), _unknown_folder),
    # the course format is the default: anything no other format claims is read as a MAT file,
    # whose reader says what is wrong with it (no MAT header, MATLAB v7.3, ...)
    LogFormat("course MAT (studentdata, vision estimates)", lambda p, head: True, _read_mat),
]


def calibration_patches(config: FrontendConfig | None, extra=(), source: str | None = None) -> list:
    """The calibration sources of a run after the log's own: ``[calibration]`` of the
    configuration (named ``source``), then ``extra`` ((source, table) pairs such as ``--calib FILE``)."""
    out = []
    if config is not None and config.calibration:
        out.append((source or "config [calibration]", config.calibration))
    return out + list(extra)


def read_flight(path, truth=None, config: FrontendConfig | None = None, calib_patches=None,
                calib: Calibration | None = None, options: dict | None = None) -> Flight:
    """Read any supported flight log. ``truth``: None, a Vicon file path or a ``Truth``; it
    replaces the log's own. ``calib_patches``: the calibration sources after the log's own
    (default: ``calibration_patches(config)``); ``calib``: a whole calibration to use instead of
    the log's (tests, library callers), applied last. ``options``: reader options (``topics``
    for bags), None values ignored."""
    path = Path(path)
    patches = calibration_patches(config) if calib_patches is None else list(calib_patches)
    if calib is not None:
        patches.append(("given", calib.to_dict()))
    head = b"" if path.is_dir() else _head(path)      # only regular files (a FIFO would hang)
    options = {k: v for k, v in (options or {}).items() if v is not None}
    for fmt in FORMATS:
        if fmt.sniff(path, head):
            extra = set(options) - set(fmt.options)
            if extra:
                raise UsageError(f"--{sorted(extra)[0]} applies to ROS bags, and {path} is read as {fmt.name}")
            flight = fmt.read(path, truth=truth, config=config, calib_patches=patches, **options)
            return check_flight(flight, str(path))
    raise FlightError(f"{path}: file: not a flight log this version reads "
                      f"(formats: {'; '.join(f.name for f in FORMATS)})")
