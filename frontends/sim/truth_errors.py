"""A truth as a real motion-capture system gives it: its world frame offset from the mat's by a
fixed transform (where the Vicon's origin was set against the mat), and white noise per sample.

    T_meas(t) = T_truth_world  T_world_body(t)  Exp(n),   n ~ N(0, diag(sigma_r^2 I3, sigma_p^2 I3))

with n in the right (body-frame) tangent [rotation, translation], the model the evaluation's NEES
with truth noise assumes (``graph.evaluation.truthnoise``). Velocities turn with the offset's
rotation (no noise: a differentiated Vicon velocity has its own, larger, noise); body rates stay.
"""
from __future__ import annotations

import numpy as np

from frontends.core.flight import Truth
from frontends.core.geometry import make_T, so3_exp

__all__ = ["offset_noisy_truth"]


def offset_noisy_truth(truth: Truth, T_truth_world=None, position_sigma: float = 0.0, rotation_sigma: float = 0.0,
                       seed: int = 0) -> Truth:
    """``truth`` seen by a motion-capture system offset by ``T_truth_world`` (4x4, default none)
    with per-sample noise (m, rad)."""
    T_off = np.eye(4) if T_truth_world is None else np.asarray(T_truth_world, float)
    rng = np.random.default_rng(seed)
    n = len(truth)
    noise = np.column_stack([rotation_sigma * rng.standard_normal((n, 3)), position_sigma * rng.standard_normal((n, 3))])
    T = T_off @ make_T(truth.R_world_body, truth.p_world_body) @ make_T(so3_exp(noise[:, :3]), noise[:, 3:])
    v = None if truth.v_world is None else truth.v_world @ T_off[:3, :3].T
    return Truth(truth.t.copy(), T[:, :3, 3].copy(), T[:, :3, :3].copy(), v,
                 None if truth.omega is None else truth.omega.copy())
