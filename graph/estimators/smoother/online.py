"""The factor-graph smoother (gtsam): online iSAM2, offline batch / iSAM2-to-the-end, fixed-lag.

States per camera frame i (counted from the first frame with a tag pose): ``X(i)`` Pose3
world<-body, ``V(i)`` world velocity, ``B(i)`` ``imuBias.ConstantBias``. Factors, read top to
bottom like the maths:

- priors on X(0), V(0), B(0): they fix the start (X(0) at the first tag pose, loose:
  ``[prior] rot_sigma`` / ``pos_sigma``; V(0) from the first twist rotated into the world
  with its covariance, else zero with ``vel_sigma``; biases at zero with
  ``*_bias_sigma``; without IMU the body rate from the first twist);
- every tag pose: ``PriorFactorPose3`` with the frontend covariance ([rotation, translation],
  right perturbation -- gtsam's own convention) under a Huber kernel, so a wrong tag id cannot
  drag the trajectory;
- every twist: ``BetweenFactorPose3(X(i-1), X(i), Exp([omega, v] dt))`` with covariance
  dt² Sigma_twist (a native factor; a Python CustomFactor on the body velocity costs 7-100x
  more to linearise). dt = t_i - t_{i-1}, also for instantaneous twists (t0 == t1);
- every frame interval: a ``CombinedImuFactor`` (IMU preintegration with the bias random walk),
  or, for a log without IMU, the same factor fed zero measurements without gravity: a native
  constant-velocity / constant-rate motion model (see ``graph.estimators.smoother.models.pim_params``). The motion
  factor is always there, so every new X/V/B is constrained in the update that adds it (frames
  without a tag pose or twist are carried by it).

Initial values come from the IMU (or motion-model) prediction ``pim.predict`` from the previous
estimate (batch: each frame's own tag pose). Online: one ``ISAM2.update`` per frame; the estimate
right after it is the causal answer (``estimate()``, ``online_trajectory()``), with its latency
in ``stats['latency_s']``. An update that fails (ill-conditioned system: gtsam raises
RuntimeError) never escapes: the backend is rebuilt from the last good estimate and the frame
re-added (``stats['recovered']``). Offline: ``smooth_offline`` (``smoother.offline``: batch LM,
marginals by the O(n) recursion of the chain's block-tridiagonal information matrix, falling back
on ``gtsam.Marginals``; or iSAM2 run to the end and converged). Fixed-lag: gtsam's ``IncrementalFixedLagSmoother``
(or ``BatchFixedLagSmoother``) over ``lag_s``; ``trajectory()`` keeps each frame as it was last
smoothed before it left the window (20,000 frames run without a failure: tests/bench/bench_estimators.py).
With ``lagged=True`` each of those states also gets its marginal covariance at that moment
(``graph.estimators.smoother.lagged``): ``lagged_trajectory()``, the ``smoother_lagged`` estimate.
"""
from __future__ import annotations

import time

import cv2
import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from frontends.core.measurements import Frame
from graph.config import Config
from graph.estimators.base import State, TrajectoryEstimate
from graph.estimators.smoother import lagged as lagcov
from graph.estimators.smoother import models as noise
from graph.estimators.smoother import rebuild
from graph.estimators.smoother.factors import (
    _Builder,
    _joint_cov,
    _Nav,
    _nav_values,
    _state_at,
    _try_joint_cov,
)


def _isam_params(config: Config, relin_threshold: float | None = None) -> gtsam.ISAM2Params:
    """Online: the configured threshold, and the relinearisation check limited to the part of
    the tree an update touches (the full check visits every variable: half of the update's
    growth with the flight length). relin_threshold given (finish): check and relinearise all.
    The rest of that growth, ~0.1 us per state per update, is inside gtsam's update (with or
    without relinearisation): perf puts most of it in ``BayesTree::~BayesTree``, whose
    breadth-first destruction (gtsam#1441) walks the tree below the re-eliminated top;
    gtsam-develop with gtsam#2800 grows the same. Fixed-lag windows bound it."""
    p = gtsam.ISAM2Params()
    if relin_threshold is None:
        p.setRelinearizeThreshold(config.smoother.relinearize_threshold)
        p.relinearizeSkip = int(config.smoother.relinearize_skip)
        p.enablePartialRelinearizationCheck = True
    else:
        p.setRelinearizeThreshold(relin_threshold)
        p.relinearizeSkip = 1
    return p


class Smoother:
    """Online (iSAM2) or fixed-lag smoother; see the module docstring.

    ``add(frame)``; ``estimate(with_cov=None)`` -> State at the latest frame, right after its
    update (None before the first tag pose); ``online_trajectory()`` -> those causal estimates;
    ``trajectory()`` -> the smoothed estimate of every frame so far (fixed-lag: each frame as
    last smoothed before it left the window). ``stats``: per-frame ``latency_s`` (update and
    estimate) and ``cov_s`` (marginal covariance), ``recovered`` updates, ``downweighted`` tag
    poses (Huber), ``imu_gaps``, ``gaps`` (intervals longer than ``[motion] max_gap_s`` without a
    motion measurement, taken as unmeasured), ``frames``, ``waiting`` (frames before the first tag pose).

    ``lagged=True`` (fixed-lag only): the states leaving the window keep their marginal
    covariance then, too; ``lagged_trajectory()`` -> the ``smoother_lagged`` estimate; stats
    ``lag_s``, ``lagged_full_lag`` (states that left the window, lag_s after their frame),
    ``lagged_early`` (states a recovery froze before that), ``lagged_no_cov`` (states that left
    without a covariance: a failed step), ``lagged_in_window`` (the states still in the
    window at the last ``lagged_trajectory()``: the end of the flight) and ``lagged_step_s``
    (per frame, the seconds spent on the lagged output: the chain's step and the states leaving).
    """

    def __init__(self, config: Config | None = None, calib=None, has_imu: bool = True, mode: str = "online",
                 online_cov: bool | None = None, lagged: bool = False):
        if mode not in ("online", "fixed_lag"):
            raise ValueError(f"Smoother: mode must be 'online' or 'fixed_lag', got {mode!r}")
        if lagged and mode != "fixed_lag":
            raise ValueError("Smoother: lagged=True needs mode='fixed_lag' (the states leaving its window)")
        self.config = config or Config()
        self.calib = calib  # twists arrive in the body frame; kept for interface symmetry
        self.has_imu, self.mode = has_imu, mode
        self.name = "smoother_online" if mode == "online" else "smoother_fixed_lag"
        # the newest state's marginal after each update (default: [smoother] online_cov)
        self.online_cov = self.config.smoother.online_cov if online_cov is None else bool(online_cov)
        self._b = _Builder(self.config, has_imu)
        self._backend = self._new_backend()
        self._t: list[float] = []          # frame time per row
        self._key: list[int] = []          # state index per row (-1 before the first tag pose)
        self._online: list[State | None] = []
        self._n = 0                        # number of states
        self._last: _Nav | None = None
        self._frozen: dict[int, State] = {}  # states no longer in the backend (left the window, rebuilt)
        self._live: list[int] = []         # fixed-lag: state indices in the window, oldest first
        self.stats = {"latency_s": [], "cov_s": [], "recovered": 0, "downweighted": 0, "imu_gaps": 0,
                      "frames": 0, "waiting": 0}
        self._lag = lagcov.LaggedChain() if lagged else None
        # state index -> its motion factor (CombinedImuFactor from i-1), kept when a caller sets a
        # dict here (the windowed self-calibration, smoother.windowcal, reads and pops them)
        self.motion_factors: dict | None = None
        if lagged:       # a long flight's lagged states in arrays, not as State objects
            self._frozen = lagcov.FrozenRows(has_imu)
            self.stats.update(lag_s=float(self.config.smoother.lag_s), lagged_full_lag=0, lagged_early=0,
                              lagged_no_cov=0, lagged_in_window=0, lagged_step_s=[])

    # --- backend ---------------------------------------------------------------------------
    def _new_backend(self):
        if self.mode == "online":
            return gtsam.ISAM2(_isam_params(self.config))
        lag = self.config.smoother.lag_s
        if self.config.smoother.fixed_lag == "batch":
            return gtsam.BatchFixedLagSmoother(lag, gtsam.LevenbergMarquardtParams())
        p = _isam_params(self.config)
        # reuse the slots of marginalised factors: without it the factor list grows by ~4 null
        # slots a frame (75,000 after 20,000 frames) -- memory that is not bounded
        p.findUnusedFactorSlots = True
        return gtsam.IncrementalFixedLagSmoother(lag, p)

    def _isam(self):
        b = self._backend
        return b if self.mode == "online" else (b.getISAM2() if hasattr(b, "getISAM2") else None)

    def _update(self, g, vals, stamps: dict):
        if self.mode == "online":
            self._backend.update(g, vals)
        else:
            self._backend.update(g, vals, stamps)

    def _read(self, i: int) -> _Nav:
        be = self._backend
        gbias = be.calculateEstimateConstantBias(B(i))
        return _Nav(be.calculateEstimatePose3(X(i)), np.asarray(be.calculateEstimateVector(V(i)), float),
                    noise.from_gtsam_bias(gbias), gbias=gbias)

    def _marginals(self):
        """What answers marginal queries on the current graph: iSAM2 itself, or (batch
        fixed-lag) gtsam.Marginals of its window's graph."""
        isam = self._isam()
        if isam is not None:
            return isam
        be = self._backend
        graph = gtsam.NonlinearFactorGraph()
        factors = be.getFactors()
        for j in range(factors.size()):
            if factors.exists(j):
                graph.add(factors.at(j))
        return gtsam.Marginals(graph, be.calculateEstimate())

    def _cov(self, i: int) -> np.ndarray | None:
        try:
            return _joint_cov(self._marginals(), i)
        except (RuntimeError, IndexError):
            return None

    # --- the interface ---------------------------------------------------------------------
    def add(self, frame: Frame) -> None:
        t_start = time.perf_counter()
        self.stats["frames"] += 1
        self._t.append(float(frame.t))
        if self._n == 0:
            built = self._b.first(frame)
            if built is None:
                self._key.append(-1)
                self._online.append(None)
                self.stats["waiting"] += 1
                return
            i = 0
            g, vals, guess = built
        else:
            i = self._n
            g, vals, guess = self._b.next(i, frame, self._t[self._row_of(i - 1)], self._last)
            if self.motion_factors is not None:
                self.motion_factors[i] = g.at(0)
        stamps = {X(i): frame.t, V(i): frame.t, B(i): frame.t}
        t_lag = time.perf_counter()
        if self.mode == "fixed_lag":
            self._freeze_leaving(frame.t)
        t_lag = time.perf_counter() - t_lag
        try:
            self._update(g, vals, stamps)
            nav = self._read(i)
        except RuntimeError:
            nav = self._recover(i, frame, g, vals, stamps, guess)
        else:
            if self._lag is not None:
                t0 = time.perf_counter()
                self._lag_add(i, g, vals, guess, first=i == 0)
                t_lag += time.perf_counter() - t0
        if self._lag is not None:
            self.stats["lagged_step_s"].append(t_lag)
        self._n = i + 1
        self._key.append(i)
        if self.mode == "fixed_lag":
            self._live.append(i)
        latency = time.perf_counter() - t_start
        self.stats["latency_s"].append(latency)
        if self.online_cov:
            t_cov = time.perf_counter()
            # lagged: the chain holds the newest state's marginal already (what iSAM2's marginal
            # query costs, ~0.1 ms, is saved; they agree to 1e-6: tests/flights/test_lagged.py)
            nav.cov = self._lag.newest_covariance(i) if self._lag is not None else None
            if nav.cov is None:
                nav.cov = self._cov(i)
            self.stats["cov_s"].append(time.perf_counter() - t_cov)
        self._last = nav
        self._count_downweighted(frame, nav)
        self.stats["imu_gaps"] = self._b.imu_gaps
        self.stats["gaps"] = self._b.gaps
        self._online.append(nav.state(frame.t, self.has_imu))

    def estimate(self, with_cov: bool | None = None) -> State | None:
        """The state at the latest frame, as known right after its update. with_cov=True
        computes the marginal covariance now if the update did not (``online_cov`` off)."""
        if not self._online or self._online[-1] is None:
            return None
        s = self._online[-1]
        if with_cov and s.cov is None:
            cov = self._lag.newest_covariance(self._n - 1) if self._lag is not None else None
            cov = self._cov(self._n - 1) if cov is None else cov
            s = State(s.t, s.T_world_body, s.v_world, s.bias, cov)
            self._online[-1] = s
        return s

    def online_trajectory(self) -> TrajectoryEstimate:
        return TrajectoryEstimate.from_states("smoother_online", self._t, self._online)

    def trajectory(self, with_cov: bool = True) -> TrajectoryEstimate:
        """Smoothed estimates of all frames so far (iSAM2's current solution; fixed-lag: the
        window's current solution and, before it, each frame as it left the window)."""
        name = "smoother" if self.mode == "online" else "smoother_fixed_lag"
        states: list[State | None] = []
        try:
            est = self._backend.calculateEstimate()
        except RuntimeError:
            est = None
        marg = None
        if with_cov and est is not None and self.mode == "online":
            try:
                marg = gtsam.Marginals(self._backend.getFactorsUnsafe(), est)
            except RuntimeError:
                marg = None
        for row, i in enumerate(self._key):
            if i < 0:
                states.append(None)
            elif i in self._frozen:
                states.append(self._frozen[i])
            elif est is not None and est.exists(X(i)):
                cov = None
                if marg is not None:
                    cov = _try_joint_cov(marg, i)
                elif with_cov and self.mode == "fixed_lag":
                    cov = self._cov(i)
                states.append(_state_at(est, i, self._t[row], self.has_imu, cov))
            else:
                states.append(self._online[row])
        return TrajectoryEstimate.from_states(name, self._t, states)

    def lagged_trajectory(self) -> TrajectoryEstimate:
        """``smoother_lagged``: every frame as smoothed when its state left the window, lag_s
        after the frame, with its marginal covariance at that moment; the states still in the
        window (the last lag_s of the flight, at its end) as the window's current solution, with
        their marginals given every frame so far."""
        if self._lag is None:
            raise ValueError("Smoother.lagged_trajectory needs Smoother(mode='fixed_lag', lagged=True)")
        live = set(self._live)
        window = {i: self._lagged_state(i, lg) for i, lg in self._lag.window() if i in live}
        for i in self._live:              # after a failure of the chain: the backend's window
            if i not in window:
                row = self._row_of(i)
                try:
                    window[i] = self._read(i).state(self._t[row], self.has_imu)
                except RuntimeError:
                    window[i] = self._online[row]
        self.stats["lagged_in_window"] = len(window)
        est = TrajectoryEstimate.empty("smoother_lagged", self._t, with_cov=True, with_bias=self.has_imu)
        key = np.asarray(self._key, int)
        held = self._frozen.held(key)
        self._frozen.into(est, np.flatnonzero(held), key[held])
        for row in np.flatnonzero((key >= 0) & ~held):
            s = window.get(int(key[row])) or self._online[row]
            if s is not None:
                est.set(int(row), s)
        return est

    def finish(self, iterations: int = 10, tol: float = 1e-6) -> None:
        """Converge iSAM2 at the end of a flight (offline use). Online, a variable is
        relinearised only when its delta exceeds ``relinearize_threshold`` (that is what keeps an
        update cheap), so its final solution carries the linearisation errors of up to that
        delta (and Huber weights from older linearisation points): ~0.05 deg here. Run to the end,
        the same factors go into an iSAM2 that relinearises everything, updated until the
        solution stops moving -- then it agrees with batch Levenberg-Marquardt."""
        if self.mode != "online" or self._n == 0:
            return
        try:
            graph = self._backend.getFactorsUnsafe()
            est = self._backend.calculateEstimate()
            isam = gtsam.ISAM2(_isam_params(self.config, relin_threshold=0.0))
            isam.update(graph, est)
            for _ in range(iterations):
                isam.update()
                delta = isam.getDelta()
                if np.max(np.abs(delta.vector())) < tol:
                    break
        except RuntimeError:
            return
        self._backend = isam

    # --- internals -------------------------------------------------------------------------
    def _freeze_leaving(self, t_now: float) -> None:
        """Fixed-lag: record the last smoothed value of the states about to be marginalised."""
        lag = self.config.smoother.lag_s
        while self._live and self._t[self._row_of(self._live[0])] < t_now - lag:
            i = self._live.pop(0)
            row = self._row_of(i)
            lagged = self._lag.pop(i) if self._lag is not None else None
            if lagged is not None:          # the chain's exact window solution
                self._frozen[i] = self._lagged_state(i, lagged)
                self.stats["lagged_full_lag"] += 1
                continue
            if self._lag is not None:
                self.stats["lagged_no_cov"] += 1
            try:   # iSAM2's own estimate (its deepest states can be stale by ~1e-3: see lagged.py)
                self._frozen[i] = self._read(i).state(self._t[row], self.has_imu)
            except RuntimeError:
                self._frozen[i] = self._online[row]

    def _lagged_state(self, i: int, lg) -> State:
        return State(self._t[self._row_of(i)], lg.T_world_body, lg.v_world, lg.bias if self.has_imu else None, lg.cov)

    def _lag_add(self, i: int, g, vals, guess: _Nav, first: bool = False) -> None:
        """Lagged: frame i's factors into the chain, linearised where iSAM2 linearises them when
        they are added (the initial values of states i-1 and i; first: i starts the chain, g
        holds its own factors only). A step that fails restarts the chain at state i from the
        backend's estimate and joint marginal information of X(i), V(i), B(i) (the newest
        state: cheap); the states before it then leave with iSAM2's estimate and no covariance."""
        point = lagcov.lin_point(guess.pose, guess.v, guess.bias)    # = vals
        ok = self._lag.start(i, vals, point, graph=g) if first else self._lag.add(i, g, vals, point)
        if ok:
            return
        try:
            nav = self._read(i)
            F = self._marginals().jointMarginalInformation(lagcov.state_keys(i)).fullMatrix()
            self._lag.start(i, _nav_values(i, nav.pose, nav.v, nav.gtsam_bias()),
                            lagcov.lin_point(nav.pose, nav.v, nav.bias), info=F)
        except (RuntimeError, IndexError):
            self._lag.start(i, vals, point)   # no information: answers None until a start succeeds

    def _freeze_all(self, backend) -> None:
        rebuild.freeze_all(self, backend)

    def restart(self, D=None) -> bool:
        """``smoother.rebuild.restart``: the backend rebuilt around the newest state (its pose
        moved by the right factor D), the earlier states frozen. -> whether it did."""
        return rebuild.restart(self, D)

    def _row_of(self, i: int) -> int:
        # rows and state indices differ only by the frames before the first tag pose
        return i + self.stats["waiting"]

    def _recover(self, i: int, frame: Frame, g, vals, stamps, guess: _Nav) -> _Nav:
        """The update failed. Rebuild the backend around the last good state (its estimate and
        covariance as a prior) and re-add this frame; if even that fails, restart from this
        frame's own measurements."""
        self.stats["recovered"] += 1
        old = self._backend
        if self._lag is not None:  # the window's states, as the chain has them now (delay < lag_s)
            live = set(self._live)
            self._frozen.update({j: self._lagged_state(j, lg) for j, lg in self._lag.window() if j in live})
        if self.mode == "online":
            self._freeze_all(old)
        for j in range(self._n):
            if j not in self._frozen and self._online[self._row_of(j)] is not None:
                self._frozen[j] = self._online[self._row_of(j)]
        if self._lag is not None:
            self.stats["lagged_early"] += len(self._live)
        self._live = []
        self._backend = self._new_backend()
        if i > 0 and self._last is not None:
            p = self._last
            cov = p.cov if p.cov is not None else np.diag(np.r_[[0.05**2] * 6, [0.5**2] * 3])
            cov = 4.0 * cov + 1e-8 * np.eye(9)  # inflate: the failure says the old state was shaky
            pg = gtsam.NonlinearFactorGraph()
            pg.add(gtsam.PriorFactorPose3(X(i - 1), p.pose, noise.gaussian(cov[:6, :6])))
            pg.add(gtsam.PriorFactorVector(V(i - 1), p.v, noise.gaussian(cov[6:, 6:])))
            pg.add(gtsam.PriorFactorConstantBias(B(i - 1), noise.to_gtsam_bias(p.bias), self._b.prior_bias))
            pv = _nav_values(i - 1, p.pose, p.v, noise.to_gtsam_bias(p.bias))
            pg.push_back(g)
            pv.insert(vals)
            t_prev = self._t[self._row_of(i - 1)]
            st = dict(stamps)
            st.update({X(i - 1): t_prev, V(i - 1): t_prev, B(i - 1): t_prev})
            try:
                self._update(pg, pv, st)
                self._live = [i - 1]
                nav = self._read(i)
            except RuntimeError:
                self._backend = self._new_backend()
            else:
                if self._lag is not None:   # the chain restarts at i-1, its priors in frame i's factors
                    self._lag.start(i - 1, _nav_values(i - 1, p.pose, p.v, noise.to_gtsam_bias(p.bias)),
                                    lagcov.lin_point(p.pose, p.v, p.bias))
                    self._lag_add(i, pg, vals, guess)
                return nav
        # Last resort: this frame alone, as a first frame (prior on the guess if no tag pose).
        fg = gtsam.NonlinearFactorGraph()
        fg.add(gtsam.PriorFactorPose3(X(i), guess.pose, self._b.prior_pose))
        fg.add(gtsam.PriorFactorVector(V(i), guess.v, gtsam.noiseModel.Isotropic.Sigma(3, self._b.prior_vel_sigma)))
        fg.add(gtsam.PriorFactorConstantBias(B(i), noise.to_gtsam_bias(guess.bias), self._b.prior_bias))
        fv = _nav_values(i, guess.pose, guess.v, noise.to_gtsam_bias(guess.bias))
        try:
            self._update(fg, fv, {X(i): frame.t, V(i): frame.t, B(i): frame.t})
            nav = self._read(i)
        except RuntimeError:
            self._backend = self._new_backend()
            nav = guess
            if self._lag is not None:
                self._lag.start(i, fv, lagcov.lin_point(guess.pose, guess.v, guess.bias))   # answers None
        else:
            if self._lag is not None:
                self._lag_add(i, fg, fv, guess, first=True)
        return nav

    def _count_downweighted(self, frame: Frame, nav: _Nav) -> None:
        tp = frame.tag_pose
        if tp is None:
            return
        e = gtsam.Pose3.Logmap(noise.pose3(tp.T_world_body).between(nav.pose))
        # cv2's 6x6 solve: a tenth of numpy.linalg.solve's call overhead (this runs every frame)
        ok, x = cv2.solve(tp.cov, e.reshape(6, 1), flags=cv2.DECOMP_CHOLESKY)
        if not ok:
            return
        if float(e @ x[:, 0]) > self._b.huber_k**2:
            self.stats["downweighted"] += 1
