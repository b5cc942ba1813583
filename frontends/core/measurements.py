"""Measurements: frozen, time-stamped values that carry their covariance.

Covariance conventions (written once, here):
- A pose covariance is 6x6 in GTSAM's Pose3 tangent order **[rotation, translation]**, for a
  **right** perturbation of ``T_world_body``: ``T_true = T_est * Exp(xi)``, i.e. both parts are
  expressed in the body frame (see ``geometry.pose_error``).
- A twist covariance is 6x6 in the order **[omega_body, v_body]** (rotation first, like Pose3).
- A state covariance (estimators) is 9x9 **[rotation, translation, velocity]**: the pose part as
  above, the velocity part in the world frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from frontends.core.backend import core as kernels

_COV_PROBLEM = {1: "not finite", 2: "covariance is not symmetric", 3: "covariance is not positive definite"}


def _check(name: str, value, shape, *, spd: bool = False) -> np.ndarray:
    """value as a read-only float array of the given shape, finite; with spd, a covariance:
    symmetric (to 1e-6 relative, 1e-12 absolute) and positive definite (its Cholesky factor
    exists). The checks are kernels (``frontends.core.backend.core``): every measurement is checked
    when it is built, and at these sizes numpy's wrappers cost several times the arithmetic."""
    a = np.asarray(value, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if spd:
        status = kernels.covariance_status(a)
        if status:
            raise ValueError(f"{name}: {_COV_PROBLEM[status]}")
    elif not kernels.all_finite(a):
        raise ValueError(f"{name}: not finite")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class TagPose:
    """Body pose from the tags of one camera frame.

    t: frame time (s). T_world_body: 4x4. cov: 6x6 [rotation, translation] (right, body frame).
    tag_ids: ids used. reproj_rmse_px: reprojection RMSE of the used corners (px).
    n_rejected: tags dropped as wrong ids.
    """

    t: float
    T_world_body: np.ndarray
    cov: np.ndarray
    tag_ids: tuple = ()
    reproj_rmse_px: float = float("nan")
    n_rejected: int = 0

    def __post_init__(self):
        object.__setattr__(self, "T_world_body", _check("TagPose.T_world_body", self.T_world_body, (4, 4)))
        object.__setattr__(self, "cov", _check("TagPose.cov", self.cov, (6, 6), spd=True))
        object.__setattr__(self, "tag_ids", tuple(map(int, self.tag_ids)))


@dataclass(frozen=True, eq=False)
class Twist:
    """Body twist between frames t0 and t1 (or instantaneous at t1 when t0 == t1).

    omega_body: angular velocity of body w.r.t. world, in body (rad/s).
    v_body: velocity of the body origin w.r.t. world, in body (m/s).
    cov: 6x6 [omega_body, v_body]. n_inliers: flow tracks that support it.
    """

    t0: float
    t1: float
    omega_body: np.ndarray
    v_body: np.ndarray
    cov: np.ndarray
    n_inliers: int = 0

    def __post_init__(self):
        object.__setattr__(self, "omega_body", _check("Twist.omega_body", self.omega_body, (3,)))
        object.__setattr__(self, "v_body", _check("Twist.v_body", self.v_body, (3,)))
        object.__setattr__(self, "cov", _check("Twist.cov", self.cov, (6, 6), spd=True))
        if not self.t1 >= self.t0:
            raise ValueError(f"Twist: t1 ({self.t1}) before t0 ({self.t0})")


@dataclass(frozen=True, eq=False)
class ImuSamples:
    """IMU samples covering [t0, t1), zero-order held: sample i holds from t[i] to t[i+1]
    (the last one to t1). ``t[0] == t0``. gyro: rad/s, body. accel: specific force, m/s², body."""

    t0: float
    t1: float
    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float).ravel()
        n = t.size
        object.__setattr__(self, "t", _check("ImuSamples.t", t, (n,)))
        object.__setattr__(self, "gyro", _check("ImuSamples.gyro", self.gyro, (n, 3)))
        object.__setattr__(self, "accel", _check("ImuSamples.accel", self.accel, (n, 3)))
        if n == 0:
            raise ValueError("ImuSamples: need t0 <= t[0] < ... < t[-1] < t1 and at least one sample")
        dt = np.empty(n)                 # hold time of each sample, also what the check reads
        dt[:-1] = t[1:] - t[:-1]
        dt[-1] = self.t1 - t[-1]
        if not self.t1 > self.t0 or t[0] < self.t0 or not (dt > 0).all():
            raise ValueError("ImuSamples: need t0 <= t[0] < ... < t[-1] < t1 and at least one sample")
        dt.setflags(write=False)
        object.__setattr__(self, "_dt", dt)

    @property
    def dt(self) -> np.ndarray:
        """Hold time of each sample (s)."""
        return self._dt


@dataclass(frozen=True)
class Skip:
    """Why a frame lacks a measurement (or what was dropped from one): the stage (``tagpose``,
    ``twist``, ``imu``), the reason -- a fixed text, what the reports count -- and this frame's
    particulars (numbers, ids) in ``detail``."""

    stage: str
    reason: str
    detail: str = ""

    @property
    def kind(self) -> str:
        """``stage: reason``: the key the reports count by."""
        return f"{self.stage}: {self.reason}"

    def __str__(self) -> str:
        return self.kind + (f" ({self.detail})" if self.detail else "")


@dataclass(frozen=True, eq=False, kw_only=True)
class Frame:
    """Everything one camera frame k contributes: what both estimators ``add``. Built by keyword.

    imu covers [t_{k-1}, t_k) (None for k == 0 or a log without IMU); tag_pose and twist may be
    None (no tags, too few flow inliers, dropped frame). ``skipped``: ``Skip`` records, why.

    A new kind of measurement: its value class here (frozen, time-stamped, with its covariance), a
    field below, its producer in ``frontends.pipeline``, and its factor / update in each estimator
    (``graph.estimators.smoother.factors``, ``graph.estimators.ekf.filter``).
    """

    k: int
    t: float
    tag_pose: TagPose | None = None
    twist: Twist | None = None
    imu: ImuSamples | None = None
    skipped: tuple = field(default_factory=tuple)
