"""The 15-dim state's blocks in a linearised system and the SPD inverse of the O(n) marginals
(``smoother.arrow``: the offline chain's marginals and the calibrated smoother's arrow
marginals both go through it)."""
from __future__ import annotations

import numpy as np

__all__ = ["_SLOT", "_inv_spd"]

_SLOT = {ord("x"): (0, 6), ord("v"): (6, 3), ord("b"): (9, 6)}   # symbol -> (offset, dim) in a 15-dim state


def _inv_spd(S: np.ndarray):
    """(ok, S^-1) of a symmetric positive definite matrix through its Cholesky factor (False
    when S is not positive definite: the caller falls back on gtsam.Marginals)."""
    try:
        L = np.linalg.cholesky(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        return False, S
    Li = np.linalg.solve(L, np.eye(len(S)))
    return True, Li.T @ Li
