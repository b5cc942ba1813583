"""Rebuilding a smoother's backend around its newest state (``Smoother.restart``): the
windowed self-calibration (``smoother.windowcal``) calls it when the mount correction of the
frames changes, so frames corrected before and after never meet in one graph."""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from graph.estimators.smoother import lagged as lagcov
from graph.estimators.smoother.factors import _Nav, _nav_values, _state_at

__all__ = ["freeze_all", "freeze_window", "restart"]


def freeze_all(sm, backend) -> None:
    """Online: every state not frozen yet keeps the backend's current estimate."""
    try:
        est = backend.calculateEstimate()
        for j in range(sm._n):
            if j not in sm._frozen and est.exists(X(j)):
                sm._frozen[j] = _state_at(est, j, sm._t[sm._row_of(j)], sm.has_imu)
    except RuntimeError:
        pass


def restart(sm, D=None) -> bool:
    """Rebuild the backend around the newest state -- its estimate, the pose moved by the
    right factor D (4x4, ``X D``) when given, with its joint X/V/B marginal information as
    one prior -- the earlier states keeping their current estimates (online: the smoothed
    ones; fixed-lag: the window's, as when they leave it, counted in ``lagged_early``; the
    lagged chain restarts at the newest state with that information). The windowed
    self-calibration (``smoother.windowcal``) calls it when the mount correction of the
    frames changes, so frames corrected before and after never meet in one graph (their
    conflict would be a step in the body pose the IMU factors resist). -> whether it did."""
    if sm._n == 0:
        return False
    i = sm._n - 1
    keys = lagcov.state_keys(i)
    try:
        nav = sm._read(i)
        F = sm._marginals().jointMarginalInformation(keys).fullMatrix()
        L = np.linalg.cholesky(0.5 * (F + F.T))
    except (RuntimeError, IndexError, np.linalg.LinAlgError):
        return False
    pose = nav.pose if D is None else nav.pose.compose(gtsam.Pose3(np.asarray(D, float)))
    vals = _nav_values(i, pose, nav.v, nav.gtsam_bias())
    # F = U^T U: the prior's whitened rows, zero residual (F is in the tangent at the old pose:
    # at X D it is Ad(D^-1) of it, the identity to the mount change's size, ~1e-2)
    U = L.T
    jf = gtsam.JacobianFactor(keys[0], U[:, :6], keys[1], U[:, 6:9], keys[2], U[:, 9:], np.zeros(15),
                              gtsam.noiseModel.Unit.Create(15))
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.LinearContainerFactor(jf, vals))
    backend = sm._new_backend()
    t_i = sm._t[sm._row_of(i)]
    try:
        if sm.mode == "online":
            backend.update(g, vals)
        else:
            backend.update(g, vals, {k: t_i for k in keys})
    except RuntimeError:
        return False
    if sm.mode == "online":
        freeze_all(sm, sm._backend)
    else:
        freeze_window(sm, i)
    sm._backend = backend
    if sm._lag is not None:
        sm._lag.start(i, vals, lagcov.lin_point(pose, nav.v, nav.bias), info=F)
    sm._last = _Nav(pose, nav.v, nav.bias, nav.cov, gbias=nav.gbias)
    sm.stats["restarts"] = sm.stats.get("restarts", 0) + 1
    return True


def freeze_window(sm, keep: int) -> None:
    """Fixed-lag: the window's states but ``keep`` leave it now, with the lagged chain's
    solution where it has one, else the backend's estimate."""
    chain = dict(sm._lag.window()) if sm._lag is not None else {}
    for j in sm._live:
        if j == keep:
            continue
        lg = chain.get(j)
        if lg is not None:
            sm._frozen[j] = sm._lagged_state(j, lg)
        else:
            try:
                sm._frozen[j] = sm._read(j).state(sm._t[sm._row_of(j)], sm.has_imu)
            except RuntimeError:
                sm._frozen[j] = sm._online[sm._row_of(j)]
        if sm._lag is not None:
            sm.stats["lagged_early"] += 1
    sm._live = [keep]
