"""The offline smoother with self-calibration: the camera mount and the time offset as one
calibration vector ``C(0) = c`` (``graph.estimators.calibration``) in the whole flight's graph.

The graph is today's (``factors.batch_graph``: priors, IMU / motion factors, initial values from
each frame's tag pose) with the measurement factors replaced:

- image + IMU logs: every frame's tag pose and flow twist become one linear factor on
  (X(k-1), X(k), c) (``calib_factors``): ``z = X Exp(delta xi) S(m)`` and the twist through the
  same S, the states on the IMU's clock (true time t_k - delta); the trajectory written out is
  moved back to the stamps, ``X(t_k) = X_k Exp(delta xi_k)``, ``v + delta a`` (``shift_state``),
  with the cross-covariance of the state and delta;
- vision-estimate logs: the tag pose stays native; each twist is attached to the two states that
  bracket ``t - d`` (``calib_factors.delayed_twist_factors``); the mount is not observable.

Solving: Levenberg-Marquardt on the native factors plus the linear ones; the linear ones are then
relinearised at the solution and LM runs again, until c moves by less than ``tol`` times its
prior sigma (each round's LM starts from the last solution: a few iterations). Marginals:
``arrow_marginals``, the O(n) recursion of the chain's block-tridiagonal information with the
border of the global c (``offline._chain_marginals`` generalised), exact at the solution.
"""
from __future__ import annotations

import dataclasses
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B

from frontends.core.geometry import se3_exp_batch
from graph.config import Config
from graph.estimators.base import TrajectoryEstimate
from graph.estimators.calibration.models import shift_state
from graph.estimators.calibration.startup import held_samples
from graph.estimators.smoother import calib_factors as cf
from graph.estimators.smoother import models as noise
from graph.estimators.smoother.factors import _Builder, batch_graph
from graph.estimators.smoother.arrow import arrow_hessian, arrow_solve

__all__ = ["smooth_offline_calib", "arrow_marginals", "rate_function"]


class _RecordingBuilder(_Builder):
    """Today's builder, but the frame's measurements are recorded (IMU logs: all of them;
    vision logs: the twist) for the calibration factors instead of being added."""

    def __init__(self, config, has_imu, kind: str):
        super().__init__(config, has_imu)
        self.kind = kind
        self.records: list = []          # (state index, frame, dt)

    def _measurements(self, g, i, frame, dt):
        self.records.append((i, frame, dt))
        if self.kind == "twist" and frame.tag_pose is not None:
            super()._measurements(g, i, dataclasses.replace(frame, twist=None), dt)


def _batch(frames, config, has_imu, kind):
    """``factors.batch_graph`` with the recording builder: also each frame's tag / twist records."""
    b = _RecordingBuilder(config, has_imu, kind)
    graph, init, key, n = batch_graph(frames, config, has_imu, builder=b)
    return graph, init, key, n, b.records


# The rate fit (rate_function): a parabola over +-140 ms of time, whatever the IMU's rate.
RATE_HALF_WIDTH_S = 0.14
RATE_ORDER = 2
RATE_NODES_PER_WIDTH = 20       # the fitted rate is kept at nodes at least half_width / 20 apart (7 ms)


def rate_function(frames, field: str = "gyro", half_width_s: float = RATE_HALF_WIDTH_S, order: int = RATE_ORDER):
    """A rate of the frames' held IMU samples at any time (the frames' stamps): piecewise linear
    through nodes at the samples' midpoints (every sample, or every few at a fast IMU: at least
    half_width_s / 20 apart) of a local polynomial fit over the 2 half_width_s around each
    (``_moving_line``: a time, not a number of samples; order 2: a parabola).
    Why smoothed: the offset's columns hold the body rate (the tag pose's ``X Exp(d xi)``, the flow
    twist's change of it over one frame), and white gyro noise in that regressor pulls the offset
    towards zero (errors in variables). Measured over 20 simulated 10 s figure-eights at one IMU
    sample a 50 Hz frame (tests/flights/test_selfcal_offline.py, ``mc_flights``; 99 % interval
    [0.37, 2.0]), mean NEES of the offset with straight lines over 1 / 3 / 5 / 7 held samples:
    18.3 / 3.8 / 2.3 / 1.8. It is the span that counts (the regressor's noise is the gyro's
    density averaged over it, whatever the rate): seven samples at 8 a frame (17.5 ms) gave 3.03
    over 12 such flights (interval [0.26, 2.36]), now 1.10; one sample a frame 0.99; an image-less
    200 Hz flight whose IMU stamps are 20 ms late found 14.1 ms (NEES 147), now 19.1 ms. Why a
    parabola: a straight line over +-70 ms (as noisy as this one) flattened the curved rate of
    the simulator's figure-eight by 2.6 %, so the offset came out 2.6 % too large on noiseless
    flights (0.39 ms of 15 ms); the parabola's residual 0.03 ms (README, self-calibration)."""
    t0, t1, val = held_samples(frames, field)
    if not len(t0):
        return None
    tm = 0.5 * (t0 + t1)
    if not (half_width_s > 0 and t1[-1] - t0[0] > 2 * half_width_s):
        return lambda t: np.column_stack([np.interp(t, tm, val[:, j]) for j in range(3)])
    at = _nodes(tm, half_width_s / RATE_NODES_PER_WIDTH)
    fit = _moving_line(t0, t1, val, half_width_s, order, at)
    tn = tm[at]
    return lambda t: np.column_stack([np.interp(t, tn, fit[:, j]) for j in range(3)])


def _nodes(tm, spacing: float) -> np.ndarray:
    """Indices of the midpoints tm kept as nodes: the first, the last, and in between each one at
    least spacing after the last kept (all of them at a slow IMU)."""
    if len(tm) < 3 or np.min(np.diff(tm)) >= spacing:
        return np.arange(len(tm))
    keep = np.unique(np.searchsorted(tm, np.arange(tm[0], tm[-1], spacing)))
    return np.unique(np.concatenate((keep, [len(tm) - 1])))


def _moving_line(t0, t1, x, h: float, order: int = 1, at=None) -> np.ndarray:
    """The value at held samples' midpoints (those of the indices ``at``; all by default) of the
    polynomial (order 1: a straight line; 2: a parabola) fitted by weighted least squares to the
    samples (at their midpoints) over the window [c - h, c + h], c the midpoint (moved inside the
    data at the ends: there the fit over the first / last 2h). A sample's weight is how much of its
    interval lies in the window (white noise of density q: a held sample's variance is q / dt), so
    the window is a time, its edges cut samples smoothly, and a rate polynomial in time of at most
    that order comes out exact. With equal intervals dt, h = (m + 1/2) dt and order 1 the interior
    value is the mean of the 2m + 1 samples around. Sums in the window's own scaled time, one
    offset at a time (cumulative sums of t^4 over a flight would lose the window's digits)."""
    a, b = t0 - t0[0], t1 - t0[0]
    tm = 0.5 * (a + b)
    n, k = len(tm), x.shape[1]
    idx = np.arange(n) if at is None else np.asarray(at, int)
    c = np.clip(tm[idx], a[0] + h, b[-1] - h)
    first = np.searchsorted(b, c - h, side="right")           # the samples whose interval meets the window
    last = np.searchsorted(a, c + h, side="left") - 1
    p = order + 1
    mom = np.zeros((2 * p - 1, len(idx)))                      # sum of w s^q
    r = np.zeros((p, len(idx), k))                             # sum of w s^q x
    for off in range(int(np.min(first - idx)), int(np.max(last - idx)) + 1):
        jo = idx + off
        j = np.clip(jo, 0, n - 1)
        w = np.where((jo >= first) & (jo <= last), np.minimum(b[j], c + h) - np.maximum(a[j], c - h), 0.0) / h
        s = (tm[j] - c) / h                                    # about the centre, in units of h
        xj = x[j]
        for q in range(2 * p - 1):
            mom[q] += w
            if q < p:
                r[q] += w[:, None] * xj
            w = w * s
    M = np.stack([np.stack([mom[i + m] for m in range(p)], axis=-1) for i in range(p)], axis=-2)   # (N, p, p)
    beta = np.linalg.solve(M + 1e-12 * np.eye(p), np.moveaxis(r, 0, 1))                           # (N, p, k)
    pw = ((tm[idx] - c) / h)[:, None] ** np.arange(p)
    return np.einsum("np,npk->nk", pw, beta)


def _states(values, n):
    P = gtsam.utilities.extractPose3(values)[:n]
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = P[:, :9].reshape(n, 3, 3)
    T[:, :3, 3] = P[:, 9:]
    T[:, 3, 3] = 1.0
    v = gtsam.utilities.extractVectors(values, "v")[:n]
    at = values.atConstantBias
    # gtsam's bias vector is [accel, gyro]: ours [gyro, accel] (models.from_gtsam_bias)
    b = np.array([at(B(i)).vector() for i in range(n)]).reshape(n, 6)[:, [3, 4, 5, 0, 1, 2]]
    return T, np.ascontiguousarray(v), b


def _lm(graph, init, iters: int, rel_tol: float, info: dict | None = None):
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(iters)
    p.setRelativeErrorTol(rel_tol)
    p.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, p)
    out = opt.optimize()
    if info is not None:
        info.setdefault("lm_iterations", []).append(int(opt.iterations()))
    return out


def _with(native, factors) -> gtsam.NonlinearFactorGraph:
    """native's factors (shared, not copied) and the given ones."""
    g = gtsam.NonlinearFactorGraph()
    g.push_back(native)
    for f in factors:
        g.add(f)
    return g


class _Problem:
    """The calibration factors of one flight, rebuilt at any linearisation point."""

    def __init__(self, frames, config, plan, has_imu, state_t, records):
        self.plan, self.lay, self.has_imu = plan, plan.layout, has_imu
        self.T0 = plan.T0
        self.huber_k = config.smoother.huber_k
        self.state_t = np.asarray(state_t, float)
        self.gyro = rate_function(frames, "gyro") if has_imu else None
        self.accel = rate_function(frames, "accel") if has_imu else None
        self.g_world = np.array([0.0, 0.0, -config.imu.gravity])
        if plan.kind == "imu":
            self.rec = cf.FrameRecords.build(records, config.smoother.use_twist)
        else:
            self.twists = [(f.twist.t1, f.twist.omega_body, f.twist.v_body, i) for i, f, _ in records
                           if f.twist is not None and config.smoother.use_twist]
            cov = next((f.twist.cov for _, f, _ in records if f.twist is not None), np.eye(6))
            self.W_w = cf.whiteners(cov[None, :3, :3])[0]
            self.W_v = cf.whiteners(cov[None, 3:, 3:])[0]

    def xi(self, T, v, bias, delta):
        """Body twists of the states over the shift delta to the image: ``[omega; R^T v]`` at the
        shift's midpoint -- omega from the smoothed gyro there, the velocity moved there by the
        accelerometer (``v + a delta / 2``: the shift's position then errs by O(delta³), not by
        a delta² / 2, ~0.02 mm at 3 m/s² and 4 ms)."""
        tm = self.state_t + 0.5 * delta
        om = self.gyro(tm) - bias[:, :3]
        R = T[:, :3, :3]
        a_w = np.einsum("nij,nj->ni", R, self.accel(tm) - bias[:, 3:]) + self.g_world
        return np.concatenate((om, np.einsum("nji,nj->ni", R, v + 0.5 * delta * a_w)), axis=1)

    def factors(self, values, n, container: bool = False):
        """The calibration factors at values -> (factors, their cost there): JacobianFactors (a
        Gauss-Newton step) or, with container, LinearContainerFactors (for LM)."""
        c = np.asarray(values.atVector(cf.KEY_C), float)
        T, v, bias = _states(values, n)
        if self.plan.kind == "imu":
            _, d = self.lay.split(c)
            rows = cf.frame_rows(self.rec, T, self.xi(T, v, bias, d), self.lay, self.T0, c, self.huber_k)
            cost = cf.rows_cost(rows, self.huber_k)
            return cf.jacobian_factors(rows, values if container else None), cost
        d = float(c[self.lay.i_d])
        # no IMU: the gyro-bias slot is minus the body rate
        return cf.delayed_twist_factors(self.twists, self.state_t, v, bias[:, :3], T[:, :3, :3], d, self.lay,
                                        self.W_w, self.W_v, container)


def _gauss_newton(native, prob, values, n, sig, tol: float, max_iters: int, info):
    """Gauss-Newton on the whole problem, every factor linearised anew at each iterate (the
    calibration factors by us, the native ones by gtsam): -> (values, the linearised graph at
    them) when it converged, or (values, None) when a step raised the cost (the caller then
    falls back on Levenberg-Marquardt from there)."""
    cost_prev, converged, prev = np.inf, False, values
    for it in range(max_iters + 1):
        facs, cost_c = prob.factors(values, n)
        gfg = native.linearize(values)
        for f in facs:
            gfg.push_back(f)
        cost = native.error(values) + cost_c
        if info is not None:
            info.setdefault("cost", []).append(float(cost))
        # (the calibration rows leave out the held twist's velocity and bias columns, so a step
        # near the optimum can raise the cost by a few 1e-6 of it: that is convergence too)
        if cost > cost_prev * (1.0 + 1e-4) + 1e-9:
            return prev, None                      # a step that raised the cost: not converging
        if it == max_iters or (converged and cost > cost_prev * (1.0 - 1e-6) - 1e-9):
            break                                  # the last step moved nothing the cost can see
        delta = gfg.optimize()
        converged = bool(np.all(np.abs(np.asarray(delta.at(cf.KEY_C))) / sig < tol)
                         and float(np.max(np.abs(delta.vector()))) < 1e-4)
        prev, cost_prev = values, cost
        values = values.retract(delta)
        if info is not None:
            info["gn_iterations"] = it + 1
    return values, gfg


def smooth_offline_calib(frames, config: Config | None = None, plan=None, has_imu: bool = True,
                         with_cov: bool = True, tol: float = 0.02, max_rounds: int = 12, info: dict | None = None):
    """The whole flight with the calibration -> (TrajectoryEstimate at the frame stamps,
    CalibEstimate). tol: stop when no component of c moves by more than tol times its prior
    sigma in a Gauss-Newton step (and no state by more than 1e-4); max_rounds: of those steps.
    info (optional dict): gn_iterations, cost per iterate, lm_iterations (a fallback), solve_s,
    cov_s."""
    config = config or Config()
    frames = list(frames)
    t0 = time.perf_counter()
    t_all = np.array([f.t for f in frames], float)
    graph, init, key, n, records = _batch(frames, config, has_imu, plan.kind)
    out = TrajectoryEstimate.empty("smoother", t_all, with_cov=with_cov, with_bias=has_imu)
    if n == 0:
        out.calibration = plan.prior_estimate()
        return out, out.calibration
    state_t = t_all[key >= 0]
    prob = _Problem(frames, config, plan, has_imu, state_t, records)
    graph.add(cf.calib_prior(plan))
    init.insert(cf.KEY_C, vector=np.asarray(plan.prior_mean, float))
    native = graph
    sig = np.asarray(plan.prior_sigma, float)
    values, lin = _gauss_newton(native, prob, init, n, sig, tol, max_rounds, info)
    if lin is None:
        # a Gauss-Newton step raised the cost (a poor start): Levenberg-Marquardt on the native
        # factors and the calibration factors linearised at the last point, relinearised between
        # rounds, then Gauss-Newton again from the result
        for r in range(max_rounds):
            facs, _ = prob.factors(values, n, container=True)
            new = _lm(_with(native, facs), values, 100 if r == 0 else 5, 1e-6, info)
            step = np.abs(np.asarray(new.atVector(cf.KEY_C)) - np.asarray(values.atVector(cf.KEY_C))) / sig
            values = new
            if np.all(step < tol):
                break
        values, lin = _gauss_newton(native, prob, values, n, sig, tol, 2, info)
        if lin is None:
            facs, _ = prob.factors(values, n)
            lin = native.linearize(values)
            for f in facs:
                lin.push_back(f)
    t_solve = time.perf_counter() - t0
    marg = arrow_marginals(lin, values, n) if with_cov else None
    c = np.asarray(values.atVector(cf.KEY_C), float)
    calib = plan.estimate(c, marg[1] if marg is not None else None)
    if info is not None:
        info.update(solve_s=t_solve, cov_s=time.perf_counter() - t0 - t_solve, c=c.copy(),
                    cov_c=None if marg is None else marg[1])
    T, v, bias = _states(values, n)
    cov = marg[0] if marg is not None else None
    if marg is not None:
        # the parts not significantly different from the given calibration: the trajectory
        # conditioned on the given values (plan.conditioned), the joint covariance kept
        c, b, w, _ = plan.conditioned(c, marg[1])
        if len(b):
            dx = marg[2][:, :, b] @ w
            T = T @ se3_exp_batch(dx[:, :6])
            v = v + dx[:, 6:9]
    _, delta = plan.layout.split(c)
    if plan.kind == "imu" and plan.layout.offset:
        om = prob.gyro(state_t + 0.5 * delta) - bias[:, :3]
        a_w = np.einsum("nij,nj->ni", T[:, :3, :3], prob.accel(state_t + 0.5 * delta) - bias[:, 3:]) + prob.g_world
        i_d = plan.layout.i_d
        T, v, cov = shift_state(T, v, om, a_w, delta, cov, None if marg is None else marg[1][i_d, i_d],
                                None if marg is None else marg[2][:, :, i_d])
    rows = np.flatnonzero(key >= 0)
    idx = key[rows]
    out.p_world_body[rows] = T[idx, :3, 3]
    out.R_world_body[rows] = T[idx, :3, :3]
    out.v_world[rows] = v[idx]
    if cov is not None and out.cov is not None:
        out.cov[rows] = cov[idx]
    if has_imu and out.bias is not None:
        out.bias[rows] = bias[idx]
    out.calibration = calib
    return out, calib


_GLOBAL = ord("c")


def arrow_marginals(gfg, values, n: int):
    """Marginals of a chain of 15-dim states (X, V, B; factors on consecutive states) with a
    global vector variable c linked to any of them: the Hessian is block tridiagonal with a
    dense border. Forward Schur complements of the chain carry the border along, the Schur
    complement onto c gives its marginal, and the backward (RTS-like) recursion of the chain is
    corrected by the border: ``Sigma_ii = (A^-1)_ii + Y_i S^-1 Y_i^T``, ``Y = A^-1 B``
    (``smoother.arrow``: the Hessian from the graph's sparse Jacobian, the chain's Cholesky
    factor banded).

    Returns (cov9 (n, 9, 9) [rot, pos, vel], cov_c, cross (n, 9, dim c)), or None when the graph
    is not of that shape. gfg: the graph linearised at values (a GaussianFactorGraph)."""
    gdim = int(np.asarray(values.atVector(cf.KEY_C)).size)
    hess = arrow_hessian(gfg, n, gdim, _GLOBAL)
    return None if hess is None else arrow_solve(*hess)
