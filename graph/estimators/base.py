"""What every estimator produces, and the one interface both implement.

``Estimator.add(frame)`` consumes one camera frame's measurements (``frontends.core.measurements.Frame``,
frames in time order, k = 0, 1, ...); ``estimate()`` returns the state at the latest frame as
known right then (the causal, online answer); ``trajectory()`` returns the best estimate of every
frame so far (for a smoother: smoothed over all frames; for a filter: its causal estimates).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from frontends.core.geometry import R_to_quat_wxyz


@dataclass(frozen=True, eq=False)
class State:
    """Estimate at one frame. cov: 9x9 [rotation, translation, velocity] -- pose part for a right
    perturbation of T_world_body (body frame, gtsam's Pose3 marginal), velocity in the world frame;
    None when the estimator has none. bias: [gyro (3), accel (3)] or None."""

    t: float
    T_world_body: np.ndarray
    v_world: np.ndarray
    bias: np.ndarray | None = None
    cov: np.ndarray | None = None


@dataclass(eq=False)
class TrajectoryEstimate:
    """One estimate over a flight's frames. Rows where the estimate does not exist hold NaN.

    t (N,), p_world_body (N, 3), R_world_body (N, 3, 3), v_world (N, 3), cov (N, 9, 9) or None,
    bias (N, 6) or None.
    """

    name: str
    t: np.ndarray
    p_world_body: np.ndarray
    R_world_body: np.ndarray
    v_world: np.ndarray
    cov: np.ndarray | None = None
    bias: np.ndarray | None = None
    calibration: object = None     # the estimator's CalibEstimate (graph.estimators.calibration), if it calibrated

    def __len__(self) -> int:
        return int(self.t.size)

    @classmethod
    def empty(cls, name: str, t, with_cov: bool = True, with_bias: bool = False) -> "TrajectoryEstimate":
        n = len(t)
        nan = lambda *s: np.full((n, *s), np.nan)
        return cls(name, np.asarray(t, float).copy(), nan(3), nan(3, 3), nan(3),
                   nan(9, 9) if with_cov else None, nan(6) if with_bias else None)

    @classmethod
    def from_states(cls, name: str, t, states: list) -> "TrajectoryEstimate":
        """States aligned with frame times t (None where no estimate)."""
        has_cov = any(s is not None and s.cov is not None for s in states)
        has_bias = any(s is not None and s.bias is not None for s in states)
        out = cls.empty(name, t, has_cov, has_bias)
        for k, s in enumerate(states):
            if s is not None:
                out.set(k, s)
        return out

    def set(self, k: int, s: State) -> None:
        self.p_world_body[k] = s.T_world_body[:3, 3]
        self.R_world_body[k] = s.T_world_body[:3, :3]
        self.v_world[k] = s.v_world
        if self.cov is not None and s.cov is not None:
            self.cov[k] = s.cov
        if self.bias is not None and s.bias is not None:
            self.bias[k] = s.bias

    @property
    def valid(self) -> np.ndarray:
        return np.all(np.isfinite(self.p_world_body), axis=1) & np.all(np.isfinite(self.R_world_body), axis=(1, 2))

    def quat_wxyz(self) -> np.ndarray:
        q = np.full((len(self), 4), np.nan)
        ok = self.valid
        if ok.any():
            q[ok] = R_to_quat_wxyz(self.R_world_body[ok])
        return q


class Estimator(Protocol):
    name: str

    def add(self, frame) -> None: ...

    def estimate(self) -> State | None: ...

    def trajectory(self) -> TrajectoryEstimate: ...


def step(estimator: Estimator, frame) -> tuple[State | None, float]:
    """Add one frame and read the online estimate right after: ``(state, seconds)`` for both."""
    t0 = time.perf_counter()
    estimator.add(frame)
    state = estimator.estimate()
    return state, time.perf_counter() - t0


def feed(estimator: Estimator, frames) -> tuple[list, list]:
    """``step`` over frames in order -> (the online states, the seconds of each step)."""
    states, seconds = [], []
    for f in frames:
        state, dt = step(estimator, f)
        states.append(state)
        seconds.append(dt)
    return states, seconds
