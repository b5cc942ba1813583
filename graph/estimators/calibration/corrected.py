"""An online estimator fed measurements corrected by a calibration estimate (issue 14), numpy
only: the EKF's start-up window mount (``[selfcal] startup_mount``) and the base of the online
smoother's windowed mount (``graph.estimators.smoother.windowcal``, which updates the estimate
every window).

Neither carries the mount as a variable of its own graph or state (the EKF can, ``ekf_mount``; a
global variable in iSAM2 is re-eliminated at every update and its back-substitution touches every
clique: measured O(n) per frame, 4.8x today's median cost over 30 s). They get instead what the
runner's start-up found before the estimators start: the IMU samples re-cut with the start-up
offset (every estimator gets those frames), and the mount of the offline smoother over the
start-up window (``CalibPlan.seeded``), applied here to each frame when it differs significantly
from the given one (the plan's gate):

- tag pose: the frontend's ``z = X S`` (``S = T0 Exp(m) T0^-1``) becomes ``z S^-1``, its right
  perturbation ``Ad(S)`` e, so its covariance ``Ad(S) C Ad(S)^T``;
- flow twist: the frontend's ``Ad(S^-1) xi`` becomes ``Ad(S) meas``, covariance likewise.

The estimate it reports (``calibration()``) is that start-up estimate with its sigmas, the same at
every frame (the windowed smoother: the estimate fused so far). The trajectory's covariance
carries the mount's uncertainty as a consider parameter
(Schmidt): the body pose is the tag's through the mount, ``X = z S^-1``, so a mount error dm
(``S_true = S Exp(J dm)``) moves every pose by the right perturbation ``-Ad(S) J dm``: the window's
mount covariance ``Sigma_m`` adds ``Ad(S) J Sigma_m J^T Ad(S)^T`` to each state's pose block (one
constant 6x6; when the window's mount was not significant and the given one is used, its second
moment about the given one, ``Sigma_m + (m - m0)(m - m0)^T``). Measured on the 30 s flights of
tests/flights/test_selfcal_online.py (mount errors 1.5-2 deg, 1 cm): the online smoother's NEES
22 / 69 -> 3.8 / 5.2, the EKF's 19 / 59 -> 4.6 / 6.0 (9 dof), the estimates unchanged.
"""
from __future__ import annotations

import copy
import dataclasses

import numpy as np

from graph.estimators.calibration.fast import adj6, exp6, inv4, jr6_small
from graph.estimators.calibration.plan import CalibHistory

__all__ = ["MountCorrected", "consider_pose_cov", "corrected_frame", "mount_gate"]


def _replaced(obj, **changes):
    """``dataclasses.replace`` of a frozen measurement without its ``__post_init__`` checks, for
    values derived here from a checked one (a congruence ``Ad C Ad^T`` of a positive definite
    covariance stays one; made exactly symmetric): the checks were 60 % of a corrected frame's
    cost. Arrays are made read-only as the checks would."""
    new = copy.copy(obj)
    for k, v in changes.items():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
        object.__setattr__(new, k, v)
    return new


def _congruent(Ad, C):
    out = Ad @ C @ Ad.T
    return 0.5 * (out + out.T)


def corrected_frame(frame, S, Si=None, Ad=None):
    """The frame's tag pose and flow twist seen through the mount S (see the module docstring);
    Si, Ad: S^-1 and Ad(S) when the caller has them."""
    Si = inv4(S) if Si is None else Si
    Ad = adj6(S) if Ad is None else Ad
    tp, tw = frame.tag_pose, frame.twist
    changes = {}
    if tp is not None:
        changes["tag_pose"] = _replaced(tp, T_world_body=tp.T_world_body @ Si, cov=_congruent(Ad, tp.cov))
    if tw is not None:
        xi = Ad @ np.concatenate((tw.omega_body, tw.v_body))
        changes["twist"] = _replaced(tw, omega_body=xi[:3].copy(), v_body=xi[3:].copy(), cov=_congruent(Ad, tw.cov))
    return _replaced(frame, **changes) if changes else frame


def consider_pose_cov(plan, c, cov_c, m, S, applied: bool) -> np.ndarray:
    """The 6x6 a pose's covariance gains from the mount's uncertainty (the module docstring): c,
    cov_c the window's estimate, m the mount used (``S = T0 Exp(m) T0^-1``; S None: the given
    one, when ``applied`` is False)."""
    C = np.asarray(cov_c, float)[:6, :6]
    if not applied:                       # the given mount used: the error's second moment about it
        ref = plan.prior_mean if plan.reference is None else plan.reference
        dev = np.asarray(c, float)[:6] - np.asarray(ref, float)[:6]
        C = C + np.outer(dev, dev)
        m = np.zeros(6)
    J = adj6(np.eye(4) if S is None else S) @ adj6(np.asarray(plan.T0, float)) @ jr6_small(np.asarray(m, float))
    out = J @ C @ J.T
    return 0.5 * (out + out.T)


def mount_gate(plan, gate, c, cov) -> dict:
    """{part: used}: the mount's rotation and translation at ``gate``'s level, the offset at the
    plan's own (the gate is stricter for the mount alone: its window sigma is what a wrong switch
    costs the trajectory)."""
    used = {k: v[1] for k, v in plan.significance(c, cov).items()}
    if gate is not plan:
        sig = gate.significance(c, cov)
        used.update({k: sig[k][1] for k in ("rotation", "translation") if k in sig})
    return used


class MountCorrected:
    """``inner`` (an online estimator) fed frames corrected by the seeded plan's mount (none when
    the plan has no seed: then only the calibration it reports, the given mount and the start-up's
    offset with the prior's sigmas); every other attribute is the inner estimator's. apply_p:
    the gate's level for the window's mount (``[selfcal] online_apply_p`` for the EKF: a 5 s
    window's sigma is several times the flight's)."""

    def __init__(self, inner, plan, apply_p: float | None = None):
        self.inner = inner
        self.plan = plan
        # the gate of the window's mount (None: the plan's apply_p)
        self._gate = plan if apply_p is None else dataclasses.replace(plan, apply_p=float(apply_p))
        seed = plan.seed or {}
        est = seed.get("estimate")
        if est is None:                   # no window: the given mount and the start-up's offset (re-cut)
            est = plan.prior_estimate()
            used = abs(plan.applied_imu_offset_s - float(plan.given.get("time_offset_imu_s", 0.0))) > 0
            est = dataclasses.replace(est, applied={"time_offset": bool(used)})
        c = np.asarray(seed.get("c", np.zeros(plan.layout.dim)), float)
        self._use(est, c, seed.get("cov_c"))
        self._t: list = []

    def _use(self, est, c, cov, used: dict | None = None) -> None:
        """From now on: report est, correct the frames by the mount of (c, cov) where the plan's
        gate finds it significant (used: {part: bool}, the caller's decision instead; the parts
        not used: at the given mount), and carry its uncertainty in the trajectory's covariance."""
        plan = self.plan
        self._estimate = est
        if used is None:
            used = mount_gate(self.plan, self._gate, c, cov) if cov is not None else {}
        self.used = dict(used)
        self.applied = bool(used.get("rotation", False) or used.get("translation", False))
        m = c[:6].copy()
        if cov is not None and self.applied:         # the parts that are not significant: at the given mount
            c_used, _, _, _ = plan.conditioned(c, cov, used=used)
            m = c_used[:6]
        T0 = np.asarray(plan.T0, float)
        self.S = T0 @ exp6(m) @ inv4(T0) if self.applied else None
        self._Si_Ad = None if self.S is None else (inv4(self.S), adj6(self.S))
        self.consider = (None if cov is None or not plan.layout.mount
                         else consider_pose_cov(plan, c, cov, m, self.S, self.applied))

    def add(self, frame) -> None:
        self.inner.add(frame if self.S is None else corrected_frame(frame, self.S, *self._Si_Ad))
        self._t.append(float(frame.t))

    def estimate(self):
        return self._considered(self.inner.estimate())

    def _considered(self, state):
        if state is None or state.cov is None or self.consider is None:
            return state
        cov = state.cov.copy()
        cov[:6, :6] += self.consider
        return dataclasses.replace(state, cov=cov)

    def trajectory(self):
        return self._considered_trajectory(self.inner.trajectory())

    def lagged_trajectory(self):
        return self._considered_trajectory(self.inner.lagged_trajectory())

    def _considered_trajectory(self, est):
        if est.cov is None or self.consider is None:
            return est
        cov = est.cov.copy()
        cov[:, :6, :6] += self.consider
        return dataclasses.replace(est, cov=cov)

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
