"""The writer of a simulated flight, picked from the output path (``tagsmooth simulate OUT``):
``.mat`` a course studentdata log, ``.npz`` the project's own format, ``.bag`` a ROS 1 bag, any
other path a folder -- an EuRoC/ASL folder, or a ROS 2 bag folder with ``fmt='ros2'``.
"""
from __future__ import annotations

from pathlib import Path

from frontends.core.errors import UsageError

__all__ = ["FORMATS", "format_for", "write_flight"]

FORMATS = ("auto", "mat", "npz", "euroc", "ros1", "ros2")


def format_for(out, fmt: str = "auto") -> str:
    """The format a path asks for (``fmt`` 'auto'), or ``fmt`` checked against the path."""
    suffix = Path(out).suffix.lower()
    by_suffix = {".mat": "mat", ".npz": "npz", ".bag": "ros1"}.get(suffix)
    if fmt == "auto":
        if suffix and by_suffix is None:
            raise UsageError(f"simulate {out}: the name says which format to write: .mat (course studentdata), "
                             ".npz (tagsmooth), .bag (ROS 1), or a folder name without a suffix (EuRoC/ASL; "
                             "--format ros2 for a ROS 2 bag)")
        return by_suffix or "euroc"
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if (fmt in ("mat", "npz", "ros1")) != (by_suffix == fmt) or (fmt in ("euroc", "ros2") and by_suffix):
        want = {"mat": "a .mat file", "npz": "a .npz file", "ros1": "a .bag file", "euroc": "a folder",
                "ros2": "a folder"}[fmt]
        raise UsageError(f"--format {fmt} writes {want}, and {out} is not one")
    return fmt


def write_flight(flight, out, fmt: str = "auto", storage: str = "mcap", truth_type: str = "Odometry",
                 imu_noise=None) -> str:
    """Write ``flight`` to ``out`` in the format of ``format_for``; returns the format."""
    fmt = format_for(out, fmt)
    if fmt == "mat":
        from frontends.sim.studentdata import write_studentdata
        write_studentdata(flight, out)
    elif fmt == "npz":
        from frontends.logs.npz import save_flight
        save_flight(flight, out)
    elif fmt == "euroc":
        from frontends.sim.euroc_writer import write_euroc
        write_euroc(out, flight, imu_noise=imu_noise)
    else:
        from frontends.sim.bag_writer import write_bag
        write_bag(out, flight, version=1 if fmt == "ros1" else 2, storage=storage, truth_type=truth_type)
    return fmt
