"""An online estimator fed measurements corrected by a fixed calibration estimate: the online
smoother's self-calibration (issue 14), numpy only.

The online smoother does not carry the calibration as a variable (a global variable in iSAM2 is
re-eliminated at every update and its back-substitution touches every clique: measured O(n) per
frame, 4.8x today's median cost over 30 s; /work/scratch/calib/NOTES.md section 5.1). It gets
instead what the runner's start-up found before the estimators start: the IMU samples re-cut with
the start-up offset (every estimator gets those frames), and the mount of the offline smoother
over the start-up window (``CalibPlan.seeded``), applied here to each frame when it differs
significantly from the given one (the plan's gate):

- tag pose: the frontend's ``z = X S`` (``S = T0 Exp(m) T0^-1``) becomes ``z S^-1``, its right
  perturbation ``Ad(S)`` e, so its covariance ``Ad(S) C Ad(S)^T``;
- flow twist: the frontend's ``Ad(S^-1) xi`` becomes ``Ad(S) meas``, covariance likewise.

The estimate it reports (``calibration()``) is that start-up estimate with its sigmas, the same at
every frame; the trajectory's covariance does not carry the mount's uncertainty (the price of a
constant correction: its NEES says how much that matters).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from graph.estimators.calibration.fast import adj6, exp6, inv4
from graph.estimators.calibration.plan import CalibHistory

__all__ = ["MountCorrected", "corrected_frame"]


def corrected_frame(frame, S, Si=None, Ad=None):
    """The frame's tag pose and flow twist seen through the mount S (see the module docstring);
    Si, Ad: S^-1 and Ad(S) when the caller has them."""
    Si = inv4(S) if Si is None else Si
    Ad = adj6(S) if Ad is None else Ad
    tp, tw = frame.tag_pose, frame.twist
    changes = {}
    if tp is not None:
        changes["tag_pose"] = dataclasses.replace(tp, T_world_body=tp.T_world_body @ Si, cov=Ad @ tp.cov @ Ad.T)
    if tw is not None:
        xi = Ad @ np.r_[tw.omega_body, tw.v_body]
        changes["twist"] = dataclasses.replace(tw, omega_body=xi[:3], v_body=xi[3:], cov=Ad @ tw.cov @ Ad.T)
    return dataclasses.replace(frame, **changes) if changes else frame


class MountCorrected:
    """``inner`` (an online estimator) fed frames corrected by the seeded plan's mount (none when
    the plan has no seed: then only the calibration it reports, the given mount and the start-up's
    offset with the prior's sigmas); every other attribute is the inner estimator's."""

    def __init__(self, inner, plan):
        self.inner = inner
        self.plan = plan
        seed = plan.seed or {}
        est = seed.get("estimate")
        if est is None:                   # no window: the given mount and the start-up's offset (re-cut)
            est = plan.prior_estimate()
            used = abs(plan.applied_imu_offset_s - float(plan.given.get("time_offset_imu_s", 0.0))) > 0
            est = dataclasses.replace(est, applied={"time_offset": bool(used)})
        self._estimate = est
        c = np.asarray(seed.get("c", np.zeros(plan.layout.dim)), float)
        cov = seed.get("cov_c")
        sig = plan.significance(c, cov) if cov is not None else {}
        self.applied = bool(sig.get("rotation", (0, False))[1] or sig.get("translation", (0, False))[1])
        m = c[:6].copy()
        if cov is not None and self.applied:         # the parts that are not significant: at the given mount
            c_used, _, _, _ = plan.conditioned(c, cov)
            m = c_used[:6]
        T0 = np.asarray(plan.T0, float)
        self.S = T0 @ exp6(m) @ inv4(T0) if self.applied else None
        self._Si_Ad = None if self.S is None else (inv4(self.S), adj6(self.S))
        self._t: list = []

    def add(self, frame) -> None:
        self.inner.add(frame if self.S is None else corrected_frame(frame, self.S, *self._Si_Ad))
        self._t.append(float(frame.t))

    def estimate(self):
        return self.inner.estimate()

    def calibration(self):
        """The start-up window's mount; the time offset the inner estimator's own when it
        estimates one (the EKF's augmented state), else the window's."""
        own = getattr(self.inner, "calibration", None)
        if own is None:
            return self._estimate
        e = own()
        if e.time_offset_imu_s is None:
            return self._estimate
        return dataclasses.replace(self._estimate, time_offset_imu_s=e.time_offset_imu_s,
                                   var_time_offset_imu=e.var_time_offset_imu,
                                   applied={**self._estimate.applied, **{k: v for k, v in e.applied.items()
                                                                          if k == "time_offset"}})

    def calibration_history(self) -> CalibHistory:
        """At every frame: the window's mount (constant) and the offset -- the inner estimator's
        history of it where it has one, else the window's."""
        h = CalibHistory()
        for t in self._t:
            h.append(t, self._estimate, self.plan.T0)
        own = getattr(self.inner, "calibration_history", None)
        if own is not None and self.calibration().time_offset_imu_s is not self._estimate.time_offset_imu_s:
            ti, vi, si = own().arrays()
            if len(ti) == len(h.t):
                for k in range(len(h.t)):
                    h.values[k][6], h.sigmas[k][6] = vi[k, 6], si[k, 6]
        return h

    def __getattr__(self, name):
        return getattr(self.inner, name)
