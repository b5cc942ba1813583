"""Trajectories named on the command line: presets with overrides, or replay files.
"""
from __future__ import annotations

import math
from pathlib import Path

from frontends.core.calib import TagMap
from frontends.core.errors import ConfigError, FlightError
from frontends.sim.trajectory import PRESETS, Trajectory, make, replay

MAX_DURATION_S = 86400.0            # a day
# the course mat's tag area (m) that the presets' sizes are made for
_MAT_SIZE = tuple(float(v) for v in TagMap().bounds[1][:2])


# ---------------------------------------------------------------------------------------------
# trajectories from the command line
# ---------------------------------------------------------------------------------------------
def board_fit(name: str, board) -> dict:
    """The keyword arguments that fly preset ``name`` over ``board`` instead of the course mat:
    centred on it, its sizes scaled by the board's size over the mat's, at a height from which
    the board fills about the image's short side."""
    lo, hi = board.bounds
    size = hi[:2] - lo[:2]
    s = float(min(size[0] / _MAT_SIZE[0], size[1] / _MAT_SIZE[1]))
    kw = {"centre": tuple(float(c) for c in 0.5 * (lo[:2] + hi[:2])),
          "height": float(min(1.0, max(0.3, 1.2 * min(size))))}
    if name == "figure8":
        kw["size"] = (0.9 * s, 0.6 * s)
    elif name == "lawnmower":
        kw.update(width=2.2 * s, span=1.6 * s)
    elif name == "hover":
        kw["sway"] = 0.02 * max(s, 0.25)
    return kw


def parse_trajectory(spec: str, duration: float | None = None, height: float | None = None,
                     board=None) -> Trajectory:
    """A preset name (``figure8``), a preset with overrides (``figure8:duration=10,height=1.5``),
    or the path of a replay file (``t x y z roll pitch yaw`` per row).

    ``duration``/``height`` (when not None) override the preset's (and the spec's) values; a
    replay can be shortened but not lengthened, and its height is the recorded one. ``board``:
    a board that is not the course mat, which a preset is fitted to (``board_fit``).
    """
    spec = str(spec).strip()
    name, _, args = spec.partition(":")
    if name in PRESETS:
        kw = board_fit(name, board) if board is not None else {}
        for item in filter(None, (a.strip() for a in args.split(","))):
            key, eq, val = item.partition("=")
            if not eq:
                raise FlightError(f"trajectory: {spec!r}: expected key=value, got {item!r}")
            try:
                kw[key.strip()] = float(val)
            except ValueError:
                raise FlightError(f"trajectory: {spec!r}: {key.strip()}: not a number: {val!r}") from None
        if duration is not None:
            kw["duration"] = float(duration)
        if height is not None:
            kw["height"] = float(height)
        if not 0 < kw.get("duration", 1.0) <= MAX_DURATION_S:
            raise ConfigError(f"trajectory: {spec!r}: duration must be in (0, {MAX_DURATION_S:g}] s, got {kw['duration']}")
        numbers = [v for v in kw.values() if isinstance(v, (int, float))]
        if not 0 < kw.get("height", 1.0) <= 100.0 or not all(math.isfinite(v) for v in numbers):
            raise ConfigError(f"trajectory: {spec!r}: height must be in (0, 100] m and every value finite, "
                              f"got {kw}")
        try:
            return make(name, **kw)
        except TypeError as e:
            raise FlightError(f"trajectory: {spec!r}: {_first_line(e)}") from None
    if Path(spec).is_file():
        traj = replay(spec)
        if height is not None:
            raise FlightError(f"trajectory: {spec}: a replay flies at its recorded height (no height override)")
        if duration is not None:
            if not 0 < duration <= traj.duration + 1e-9:
                raise FlightError(f"trajectory: {spec}: duration {duration} s outside the recording (0, {traj.duration:.3f}] s")
            traj.duration = float(duration)
        return traj
    raise FlightError(f"trajectory: {spec!r} is neither a preset ({', '.join(PRESETS)}) nor an existing file")


def _first_line(e) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__
