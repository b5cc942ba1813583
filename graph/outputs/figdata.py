"""The report's figures' inputs as plain data (issue 16).

``graph.outputs.report.figure_jobs`` hands ``graph.outputs.plots`` what it reads of the estimates,
the truth, the errors and the tag map as ``SimpleNamespace`` objects of numpy arrays (the Euler
angles computed here, in the main process, where scipy is loaded anyway). A figure worker
(``graph.outputs.figworkers``) unpickles them with numpy alone: no project module, scipy or
OpenCV to import there, ~0.7 s of CPU per worker, spent while the estimators run on the same two
cores. The plots functions take the full objects as well (library callers, notebooks).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

__all__ = ["euler", "euler_of", "trajectory", "truth", "errors", "tagmap"]


def euler(R) -> np.ndarray:
    """[roll, pitch, yaw] (rad, unwrapped along the flight) of rotation matrices (N, 3, 3); NaN
    where a matrix is not finite."""
    from frontends.core.geometry import R_to_euler
    out = np.full((len(R), 3), np.nan)
    ok = np.all(np.isfinite(R), axis=(1, 2))
    if ok.any():
        out[ok] = np.unwrap(R_to_euler(R[ok]), axis=0)
    return out


def euler_of(x) -> np.ndarray:
    """``x.euler`` when it carries them (the plain data of this module), else from its
    ``R_world_body``."""
    e = getattr(x, "euler", None)
    return e if e is not None else euler(x.R_world_body)


def trajectory(e) -> SimpleNamespace:
    """A ``TrajectoryEstimate`` as the figures read it."""
    return SimpleNamespace(t=e.t, p_world_body=e.p_world_body, v_world=e.v_world, cov=e.cov,
                           euler=euler(e.R_world_body))


def truth(tr) -> SimpleNamespace | None:
    """A ``Truth`` (or None) as the figures read it."""
    if tr is None:
        return None
    return SimpleNamespace(t=tr.t, p_world_body=tr.p_world_body, v_world=tr.v_world, omega=tr.omega,
                           euler=euler(tr.R_world_body))


def errors(e) -> SimpleNamespace:
    """An ``Errors`` as the figures read it."""
    return SimpleNamespace(t=e.t, xi=e.xi, nees_pose=e.nees_pose)


def tagmap(m) -> SimpleNamespace:
    """A ``TagMap`` as the figures read it (the tags' corners)."""
    return SimpleNamespace(corners=m.corners)
