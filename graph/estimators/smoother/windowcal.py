"""The online smoother's self-calibration as the flight goes (issue 14): a two-rate scheme.

A calibration variable inside iSAM2 sits in every clique's separator, so each update's
back-substitution visits the whole tree (measured O(n) per frame, 4.8x today's cost over 30 s:
``calibration.corrected``). Here iSAM2 keeps today's native factors on frames corrected by the
current mount estimate (``MountCorrected``, seeded by the start-up window), and every
``[selfcal] online_window_s`` of flight the calibration's information in the frames of that
window is computed once and fused with what came before:

- the window's graph: the motion factors iSAM2 already holds (``Smoother.motion_factors``,
  re-keyed to the window), weak priors on its first state, the plan's prior on ``c = [m; d]`` and
  each frame's tag pose and flow twist as the calibrated smoother's linear factors
  (``calibrated._Problem``: ``z = X Exp(d xi) S(m)``), linearised at the online smoother's own
  estimates of the window's states and the current calibration; Gauss-Newton on the window alone
  (one or two steps: the states start at a solution for the current c) and the window's marginal
  of c (``arrow_marginals``, O(window));
- fusion: each window's posterior ``(c_w, Sigma_w)`` was found with the plan's prior
  ``(c0, P0)``, so its own information is ``Sigma_w^-1 - P0^-1`` (clipped to be positive
  semidefinite); windows share no factor (the interval between two windows is left out), so their
  informations add: ``Lambda = P0^-1 + sum_w (Sigma_w^-1 - P0^-1)``, the mean likewise. The start-up
  window's seed is the first of them.

After each window the frames are corrected by the fused mount where the plan's gate finds it
significant; the change between windows is a fraction of the fused sigma, so iSAM2 sees small
steps, not a jump. The reported calibration and its history are the fused estimate at each frame.
The time offset is reported too (iSAM2's frames keep the start-up's re-cut). Cost: one window solve
per ``online_window_s`` (~0.1 ms a frame amortised: tests/bench/bench_windowcal.py).
"""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from graph.estimators.calibration.corrected import MountCorrected
from graph.estimators.smoother import calib_factors as cf
from graph.estimators.smoother import models as noise
from graph.estimators.smoother.calibrated import _Problem

__all__ = ["WindowCalibrated", "fuse", "window_information"]

VAGUE = 100.0          # the window's first-state priors: this times the run's
# a changed correction restarts iSAM2 when a part is switched on or off, or when it moves by more
# than these (rad, m): smaller steps are far below a tag pose's own noise (course: >= 2 mm,
# 0.1 deg), which iSAM2 absorbs, and a restart costs O(n) (the earlier states frozen)
RESTART_ROT = 1e-3
RESTART_POS = 1e-3


def _psd(A) -> np.ndarray:
    A = 0.5 * (A + A.T)
    w, U = np.linalg.eigh(A)
    return (U * np.clip(w, 0.0, None)) @ U.T


def window_information(c_w, cov_w, prior_mean, prior_sigma):
    """A window's own information on c (its posterior less the prior it was found with):
    ``(L, l)`` with ``L = Sigma_w^-1 - P0^-1`` (positive semidefinite) and ``l = L c_w`` --
    the likelihood ``exp(-(c - c_w)^T L (c - c_w) / 2)`` up to a constant."""
    P0i = np.diag(1.0 / np.asarray(prior_sigma, float) ** 2)
    Lw = np.linalg.inv(np.asarray(cov_w, float))
    Lw = 0.5 * (Lw + Lw.T)
    eta = Lw @ np.asarray(c_w, float) - P0i @ np.asarray(prior_mean, float)
    L = _psd(Lw - P0i)
    return L, eta


def fuse(prior_mean, prior_sigma, infos) -> tuple[np.ndarray, np.ndarray]:
    """The prior and independent windows' informations ``(L, l)`` -> (mean, covariance)."""
    P0i = np.diag(1.0 / np.asarray(prior_sigma, float) ** 2)
    Lam = P0i.copy()
    eta = P0i @ np.asarray(prior_mean, float)
    for L, l in infos:
        Lam = Lam + L
        eta = eta + l
    cov = np.linalg.inv(Lam)
    cov = 0.5 * (cov + cov.T)
    return cov @ eta, cov


class WindowCalibrated(MountCorrected):
    """``inner`` (``Smoother``, online or fixed-lag) with its calibration estimated as the flight
    goes (the module docstring). plan: the run's online plan (seeded by the start-up window, or
    not); window_s: seconds of flight per window solve."""

    def __init__(self, inner, plan, config, window_s: float):
        super().__init__(inner, plan, apply_p=config.selfcal.online_apply_p)
        self.base = (plan.seed or {}).get("base", plan)      # the plan with the given prior
        self.config = config
        self.window_s = float(window_s)
        inner.motion_factors = {}
        pr = config.prior
        self._vague = (gtsam.noiseModel.Diagonal.Sigmas(VAGUE * np.r_[[pr.rot_sigma] * 3, [pr.pos_sigma] * 3]),
                       gtsam.noiseModel.Isotropic.Sigma(3, VAGUE * pr.vel_sigma),
                       gtsam.noiseModel.Diagonal.Sigmas(VAGUE * noise.bias_prior_sigmas(config, True)))
        self._win: list = []                                  # (raw frame, state index) of this window
        self._infos: list = []
        self._c = np.asarray(self.base.prior_mean, float).copy()
        seed = plan.seed
        self._t_seed = -np.inf        # the seed's frames: their information is in it already
        if seed is not None and seed.get("cov_c") is not None:
            if seed.get("t_end") is not None:
                self._t_seed = seed["t_end"]
            self._infos.append(window_information(seed["c"], seed["cov_c"], self.base.prior_mean,
                                                  self.base.prior_sigma))
            self._c = np.asarray(seed["c"], float).copy()
        self._history: list = []                              # per frame: the estimate then
        self.windows: list = []                               # (t first, t last, c_w, Sigma_w) per window solved
        self.stats_windows = {"solved": 0, "failed": 0, "gn_steps": []}

    def add(self, frame) -> None:
        super().add(frame)
        key = self.inner._key[-1] if self.inner._key else -1
        if key >= 0 and frame.t > self._t_seed:
            self._win.append((frame, int(key)))
        if self._win and frame.t - self._win[0][0].t >= self.window_s:
            win, self._win = self._win, []
            self._solve(win)
        self._history.append(self._estimate)

    # --- one window ------------------------------------------------------------------------
    def _state(self, i: int):
        """State i as the inner smoother has it now: (pose, v, gtsam bias)."""
        sm = self.inner
        if i in sm._frozen:
            s = sm._frozen[i]
            return gtsam.Pose3(s.T_world_body), np.asarray(s.v_world, float), noise.to_gtsam_bias(s.bias)
        be = sm._backend
        return be.calculateEstimatePose3(X(i)), be.calculateEstimateVector(V(i)), be.calculateEstimateConstantBias(B(i))

    def _solve(self, win) -> None:
        sm = self.inner
        mf = sm.motion_factors
        idx = [i for _, i in win]
        try:
            if len(win) < 10 or np.any(np.diff(idx) != 1):
                raise RuntimeError("window not contiguous")
            c_w, cov_w, steps = self._window(win, mf)
        except (RuntimeError, IndexError, KeyError, ValueError, np.linalg.LinAlgError):
            # (a window the smoother could not give: a recovered backend, a singular window)
            self.stats_windows["failed"] += 1
            c_w = None
        finally:
            for k in [k for k in mf if k <= idx[-1]]:      # this window's (and any older) factors
                mf.pop(k, None)
        if c_w is None:
            return
        self.stats_windows["solved"] += 1
        self.stats_windows["gn_steps"].append(steps)
        self.windows.append((win[0][0].t, win[-1][0].t, c_w, cov_w))
        self._infos.append(window_information(c_w, cov_w, self.base.prior_mean, self.base.prior_sigma))
        c, cov = fuse(self.base.prior_mean, self.base.prior_sigma, self._infos)
        self._c = c
        self._use(self.base.estimate(c, cov), c, cov)

    def _window(self, win, mf, max_steps: int = 3, tol: float = 3.0):
        """The window's Gauss-Newton from the online estimates -> (c, its covariance, steps).
        It stops after a step within tol times the window's own sigma of c in every component:
        the states started at the smoother's solution for the current c, so such a step leaves
        an error of second order in it (measured on the 30 s flights A / B: one step against three,
        the fused mount within 0.05 mm / 0.001 deg, its sigmas 2 mm / 0.04 deg)."""
        base = self.base
        n = len(win)
        values = gtsam.Values()
        native = gtsam.NonlinearFactorGraph()
        records = []
        for j, (f, i) in enumerate(win):
            pose, v, bias = self._state(i)
            values.insert(X(j), pose3=pose)
            values.insert(V(j), vector=v)
            values.insert(B(j), constant_bias=bias)
            if j == 0:
                # vague priors (100x the run's first-state priors) at the online estimate: they
                # keep the window's system regular without telling it anything (a prior there
                # would be information on c, counted again in every window)
                native.add(gtsam.PriorFactorPose3(X(0), pose, self._vague[0]))
                native.add(gtsam.PriorFactorVector(V(0), v, self._vague[1]))
                native.add(gtsam.PriorFactorConstantBias(B(0), bias, self._vague[2]))
                records.append((0, f, None))
            else:
                native.add(mf[i].rekey([X(j - 1), V(j - 1), X(j), V(j), B(j - 1), B(j)]))
                records.append((j, f, f.t - win[j - 1][0].t))
        native.add(cf.calib_prior(base))
        values.insert(cf.KEY_C, vector=self._c)
        frames = [f for f, _ in win]
        prob = _Problem(frames, self.config, base, True, np.array([f.t for f in frames]), records)
        order = gtsam.Ordering()                 # the chain in time order, c last: a band with a border
        for j in range(n):
            order.push_back(X(j))
            order.push_back(V(j))
            order.push_back(B(j))
        order.push_back(cf.KEY_C)
        for step in range(1, max_steps + 1):
            facs, _ = prob.factors(values, n)
            gfg = native.linearize(values)
            for fac in facs:
                gfg.push_back(fac)
            bn = gfg.eliminateSequential(order)
            delta = bn.optimize()
            dc = np.asarray(delta.at(cf.KEY_C), float)
            values = values.retract(delta)
            # c's marginal: the last conditional of the elimination is p(c) alone, information R^T R
            R = np.asarray(bn.back().R(), float)
            cov = np.linalg.inv(R.T @ R)
            if np.all(np.abs(dc) <= tol * np.sqrt(np.diag(cov))):
                break
        return np.asarray(values.atVector(cf.KEY_C), float), 0.5 * (cov + cov.T), step

    def _use(self, est, c, cov, used: dict | None = None) -> None:
        """``MountCorrected._use``, and a restart of the inner smoother when the correction
        changes. Each window's gate decides anew, the mount's parts at ``[selfcal]
        online_apply_p`` (``corrected.mount_gate``; 0.05: stricter
        than the offline smoother's one test at apply_p, 0.2, because the online decision is
        taken on the windows so far, whose sigma is several times the flight's, and a part
        switched on wrongly costs the trajectory about that much; measured: on the 26 s course
        flight at 200 Hz without a mount error the largest window statistic of the rotation was
        5.4 (limit 7.8 at 0.05, 4.6 at 0.2: switched on, 0.075 -> 0.32 deg); flights A / B with a
        mount error: rotation 430-2000, translation 8-29, switched on at the seed or the first
        window)."""
        S_old = getattr(self, "S", None)
        used_old = getattr(self, "used", None)
        super()._use(est, c, cov, used)                       # (the gate: corrected.mount_gate)
        switched = used_old is not None and used_old != self.used
        if S_old is None and self.S is None:
            return
        D = (np.eye(4) if S_old is None else S_old) @ (np.eye(4) if self.S is None else self._Si_Ad[0])
        step = np.abs(D - np.eye(4))
        if self.inner._n and (switched or np.max(step[:3, :3]) > RESTART_ROT or np.max(step[:3, 3]) > RESTART_POS):
            # the frames from now on are corrected anew: X_new = z S_new^-1 = X_old S_old S_new^-1
            self.inner.restart(D)

    # --- what it reports -------------------------------------------------------------------
    def calibration(self):
        return self._estimate

    def calibration_history(self):
        from graph.estimators.calibration.plan import CalibHistory
        h = CalibHistory()
        for t, est in zip(self._t, self._history):
            h.append(t, est, self.plan.T0)
        return h
