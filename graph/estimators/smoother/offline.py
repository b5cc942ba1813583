"""The offline smoother: the whole flight's graph, batch Levenberg-Marquardt, and the
marginal covariances of a chain in O(n).
"""
from __future__ import annotations

import gtsam
import numpy as np

from frontends.core.progress import stage
from graph.config import Config
from graph.estimators.base import TrajectoryEstimate
from graph.estimators.smoother.factors import _state_at, _try_joint_cov
from graph.estimators.smoother.online import Smoother
from graph.estimators.smoother.arrow import arrow_hessian, arrow_solve
from graph.estimators.smoother.factors import batch_graph  # noqa: F401  (offline.batch_graph, as before)



def _chain_marginals(graph, values, n: int) -> np.ndarray | None:
    """9x9 [rot, pos, vel] marginal covariances of X(i), V(i) for i < n, exact at ``values``,
    for a graph whose factors only link the states of consecutive frames (the offline chain).

    gtsam.Marginals answers a two-key joint by a shortcut to the root of the Bayes tree, which
    is not cached: O(depth) per frame, ~4 ms per state at 6,000 frames and most of an offline
    run on long flights (0.1 s a minute of flight squared). The information matrix of a chain
    is block tridiagonal over the 15-dim states (X, V, B), so every diagonal block of its
    inverse follows in O(n) from the forward Schur complements and the backward (RTS-like)
    recursion ``Sigma_i = S_i^-1 + G_i Sigma_{i+1} G_i^T``, ``G_i = S_i^-1 H_{i,i+1}``.
    The Hessian is the same one gtsam.Marginals factorises: the graph linearised at values,
    each factor's whitened information (robust kernels reweighted there). Returns None when
    some factor is not of that shape (then the caller uses gtsam.Marginals). Computed by
    ``smoother.arrow`` (the border of the calibrated smoother's marginals empty): the Hessian
    from the graph's sparse Jacobian, the forward recursion as one banded Cholesky.
    """
    hess = arrow_hessian(graph.linearize(values), n, 0, ord("c"))
    if hess is None:
        return None
    out = arrow_solve(*hess)
    return None if out is None else out[0]


def smooth_offline(frames, config: Config | None = None, calib=None, has_imu: bool = True,
                   method: str = "batch", with_cov: bool = True, progress=None, plan=None) -> TrajectoryEstimate:
    """Smooth a whole recorded flight: ``method='batch'`` (Levenberg-Marquardt on the full graph,
    marginals from ``gtsam.Marginals``) or ``'isam2'`` (the online smoother run to the end, then
    iterated to convergence). Both build the same graph and agree to well under 1 mm / 0.05 deg.
    progress: optional ``progress(stage, done, total)`` of its stages (graph, optimize,
    covariances). plan: the run's self-calibration (``graph.estimators.calibration.plan``); when
    it estimates something, the batch smoother with the calibration (``smoother.calibrated``),
    whose estimate is the result's ``calibration``."""
    config = config or Config()
    frames = list(frames)
    if plan is not None and plan.active and method == "batch":
        from graph.estimators.smoother.calibrated import smooth_offline_calib
        with stage(progress, "offline optimize"):      # graph, Gauss-Newton rounds and marginals
            return smooth_offline_calib(frames, config, plan, has_imu, with_cov=with_cov)[0]
    if method == "isam2":
        sm = Smoother(config, calib, has_imu, mode="online", online_cov=False)
        for f in frames:
            sm.add(f)
        sm.finish()
        return sm.trajectory(with_cov=with_cov)
    if method != "batch":
        raise ValueError(f"smooth_offline: method must be 'batch' or 'isam2', got {method!r}")
    graph, init, key, n = batch_graph(frames, config, has_imu, progress)
    t = np.array([f.t for f in frames], float)
    out = TrajectoryEstimate.empty("smoother", t, with_cov=with_cov, with_bias=has_imu)
    if n == 0:
        return out
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    try:
        with stage(progress, "offline optimize"):     # one gtsam call: its length is unknown
            result = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    except RuntimeError:
        # An ill-conditioned flight: fall back on the incremental smoother, which recovers.
        return smooth_offline(frames, config, calib, has_imu, "isam2", with_cov)
    marg = chain = None
    if with_cov:
        if progress is not None:
            progress("offline covariances", 0, 0)
        try:
            chain = _chain_marginals(graph, result, n)
        except RuntimeError:
            chain = None
        if chain is None:
            try:
                marg = gtsam.Marginals(graph, result)
            except RuntimeError:
                marg = None
    for row in np.flatnonzero(key >= 0):
        i = int(key[row])
        cov = chain[i] if chain is not None else _try_joint_cov(marg, i) if marg is not None else None
        out.set(row, _state_at(result, i, t[row], has_imu, cov))
    if with_cov and progress is not None:
        progress("offline covariances", 1, 1)
    return out
