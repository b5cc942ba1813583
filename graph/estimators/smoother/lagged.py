"""The lagged output of the fixed-lag smoother: each frame's state and marginal covariance at the
moment it leaves the window (``lag_s`` after the frame), exact for the linearised window, in
amortised O(1) per frame.

Why not read them from gtsam. ``IncrementalFixedLagSmoother`` keeps the window in one iSAM2
Bayes tree whose ordering eliminates the oldest states first, so the state about to leave is its
deepest leaf (tests/bench/bench_lagged.py measures both):
- its marginal needs the shortcut from the root down the whole window, and every update
  invalidates the cached shortcuts below the re-eliminated top: ``jointMarginalCovariance`` of
  the oldest state of a 2 s window (~100 states) costs 2.9 ms, 2.5x the smoother's whole step;
- its estimate is stale: iSAM2 back-substitutes only while a clique's delta changes by more
  than the wildfire threshold (1e-3), so smaller changes never reach the deep states and add up
  there -- up to 1.0 mm (rms 0.13 mm) from the exact window solution on a 60 s figure-eight;
  on the demo flight 0.99 mm position RMSE at a 2 s lag against 0.86 mm exact. (A wildfire
  threshold of 0 fixes the estimate for ~1.07x the step, not the covariance.)

What is computed instead -- the Rauch-Tung-Striebel form of the window, which DESIGN.md's
factors make a Markov chain of 15-dim states s_j = [X_j, V_j, B_j] (tangent at each state's
linearisation point, order [rotation, position, velocity, accel bias, gyro bias]):

- frame j's factors (IMU, twist, tag pose), linearised where iSAM2 linearises them when they
  are added (the initial values of s_{j-1} and s_j), give ``A x ~ b`` (whitened, Huber weights
  included), with information (P, r) = (A^T A, A^T b) on (s_{j-1}, s_j);
- forward, (F_j, h_j) is the information on s_j of every factor of the frames <= j (frame 0:
  its priors and measurements). ``p(s_{j-1} | s_j)`` -- which no later frame changes: given
  s_j, s_{j-1} is independent of them -- has covariance ``Q = (F_{j-1} + P_aa)^-1`` and mean
  ``G s_j + c`` with ``G = -Q P_ab``, ``c = Q (h_{j-1} + r_a)``; then ``F_j = P_bb + P_ab^T G``,
  ``h_j = r_b - P_ab^T c``;
- so, with the newest state n's marginal (``S_n = F_n^-1``, mean ``S_n h_n``), every older
  state's marginal given the frames <= n is ``f_k(f_{k+1}(... f_{n-1}(S_n h_n, S_n)))``,
  ``f_j(mu, S) = (G_j mu + c_j, G_j S G_j^T + Q_j)`` -- the recursion of the offline smoother's
  chain marginals (``offline._chain_marginals``), restricted to the window, with the means;
- compositions of such maps are maps, ``f o g = (G_f G_g, Q_f + G_f Q_g G_f^T, G_f c_g + c_f)``,
  and associative, so the composition over the sliding window is kept with two stacks (the
  classic sliding-window aggregation): new maps are composed onto a running "back" aggregate;
  the oldest state is its "front" suffix composition applied to the back aggregate applied to
  the newest state; when the front runs empty, the back's maps move over as suffix compositions.
  Every map is composed two or three times in its life: O(1) amortised per frame (a flip of
  O(window) once per window length), memory O(window).

That is the solution of the window's graph linearised at those points: what iSAM2 gives with a
wildfire threshold of 0 where it has not relinearised (it relinearises a variable whose delta
exceeds ``relinearize_threshold``, 0.05 here; the states' deltas from their predicted initial
values are ~1e-3). tests/flights/test_lagged.py compares both, estimate and covariance.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from graph.estimators.smoother import kernels as _numpy_kernels

D = _numpy_kernels.D                    # state tangent dimension
ROWS = 9                    # covariance handed out: [rotation, position, velocity]


def state_keys(i: int) -> list:
    return [X(i), V(i), B(i)]


def frame_system(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys) -> tuple[np.ndarray, np.ndarray]:
    """``A x ~ b``: the whitened linear system (m, 15 * len(keys)) of graph at values, columns
    in the order of keys (X 6, V 3, B 6 each); gtsam's dense Jacobian has the noise models (and
    the robust kernels' weights at values) baked in."""
    A, b = graph.linearize(values).jacobian(gtsam.Ordering(keys))
    return np.ascontiguousarray(A), np.ascontiguousarray(b)


def lin_point(pose: gtsam.Pose3, v, bias_gyro_accel) -> tuple:
    """A state's linearisation point as the chain keeps it: (T_world_body 4x4, v_world,
    bias [gyro, accel]), float arrays."""
    return (np.ascontiguousarray(pose.matrix()), np.asarray(v, float).copy(), np.asarray(bias_gyro_accel, float).copy())


@dataclass(frozen=True, eq=False)
class Lagged:
    """One state of the chain: T_world_body (4x4), v_world, bias [gyro, accel] and the 9x9
    covariance [rotation, position, velocity] (right perturbation of the pose, world velocity)."""

    T_world_body: np.ndarray
    v_world: np.ndarray
    bias: np.ndarray
    cov: np.ndarray


class LaggedChain:
    """Means and marginal covariances of the states of a sliding window over the chain (module
    docstring).

    ``start(i, values, point, graph=None, info=None)``: state i is the first, linearised at
    values (X(i), V(i), B(i); the same as ``point``, ``lin_point``), with the information of
    graph (its own factors), or info (a 15x15 prior centred at values), or none (its priors come
    with the next frame's graph); ``add(j, graph, values, point)``: frame j's factors,
    j = newest + 1, values / point the initial values of state j; ``pop(i)``: the oldest state i given every frame added, and i leaves the window
    (None for a state before the last ``start``, or after a failure); ``window()``: every state
    in the window; ``newest_covariance(i)``. A failure (a matrix that is not positive definite:
    only non-finite input gives one) makes the answers None until the next ``start``.
    ``start_system``, ``add_system``, ``pop_tangent`` and ``window_tangents`` are the same on the
    linear systems and tangents themselves (no gtsam: what the unit tests drive).
    """

    def __init__(self, capacity: int = 128):
        self.K = kernels()
        self.K.warm_up()                   # compiled or loaded now (numba), not inside a frame's time
        self.first = self.newest = -1      # state indices: the window is first..newest
        self.ok = False
        self._F, self._h, self._S = np.zeros((D, D)), np.zeros(D), np.zeros((D, D))   # newest state
        self._b = [np.empty((capacity, D, D)), np.empty((capacity, D, D)), np.empty((capacity, D))]  # back maps
        self._nb = 0
        self._a = [np.eye(D), np.zeros((D, D)), np.zeros(D)]      # composition of the back's maps
        self._f = [np.empty((capacity, D, D)), np.empty((capacity, D, D)), np.empty((capacity, D))]  # front
        self._f0 = self._nf = 0            # front entries f0..nf-1, oldest state first
        self._lin: deque = deque()         # linearisation points (lin_point) of the states first..newest
        self._lin_newest: gtsam.Values | None = None   # the newest's, for the next frame's factors
        self._has_S = False                # _S holds the newest state's covariance

    def __len__(self) -> int:
        """States in the window."""
        return len(self._lin)

    @property
    def capacity(self) -> int:
        return len(self._b[0])

    def start(self, i: int, values: gtsam.Values, point, graph=None, info: np.ndarray | None = None) -> bool:
        self._lin_newest = values
        if graph is not None:
            try:
                return self.start_system(i, point, *self.K.information(*frame_system(graph, values, state_keys(i))))
            except RuntimeError:
                return self.start_system(i, point, np.full((D, D), np.nan))
        return self.start_system(i, point, np.zeros((D, D)) if info is None else info)

    def start_system(self, i: int, point, F: np.ndarray, h: np.ndarray | None = None) -> bool:
        """State i first, at linearisation point ``point``, with information (F, h) (h = 0: its
        mean at the point)."""
        self.first = self.newest = int(i)
        self._nb = self._f0 = self._nf = 0
        self._a = [np.eye(D), np.zeros((D, D)), np.zeros(D)]
        self._lin = deque([point])
        self._F = np.ascontiguousarray(0.5 * (F + F.T), dtype=float)
        self._h = np.zeros(D) if h is None else np.array(h, float)
        self.ok = bool(np.all(np.isfinite(self._F)) and np.all(np.isfinite(self._h)))
        self._S = np.full((D, D), np.nan)  # no information of its own yet: a prior comes with frame i+1
        self._has_S = False
        if self.ok and self._F.any():
            self.ok = self._has_S = self.K.spd_inverse(self._F, self._S)
        return self.ok

    def add(self, j: int, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, point) -> bool:
        A = b = None
        if self.ok:
            lin = gtsam.Values(values)
            lin.insert(self._lin_newest)
            try:
                A, b = frame_system(graph, lin, state_keys(j - 1) + state_keys(j))
            except RuntimeError:
                self.ok = False
        self._lin_newest = values
        return self.add_system(j, A, b, point)

    def add_system(self, j: int, A, b, point) -> bool:
        """Frame j's whitened linear system ``A x ~ b`` (m, 30) over (s_{j-1}, s_j) at their
        linearisation points; point: s_j's."""
        if j != self.newest + 1:
            raise ValueError(f"LaggedChain.add: frame {j} after state {self.newest}")
        keep = self.first <= j - 1         # s_{j-1} still in the window: keep its map
        if keep and self._nb == self.capacity:
            self._grow()
        self.newest = j
        if self.ok:
            nb, (bG, bQ, bc), (aG, aQ, ac) = self._nb, self._b, self._a
            self.ok = self._has_S = self.K.push(A, b, self._F, self._h, self._S, bG[nb], bQ[nb], bc[nb], aG, aQ, ac, keep)
        if not keep:                       # the window had run empty (lag 0): j alone
            self.first = j
            self._lin.clear()
        self._lin.append(point)
        if self.ok and keep:
            self._nb += 1
        return self.ok

    def pop(self, i: int) -> Lagged | None:
        lin = self._lin[0] if i == self.first and self._lin else None
        t = self.pop_tangent(i)
        return None if t is None else _retract(lin, *t)

    def pop_tangent(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``pop`` as (mean tangent (15,) at the linearisation point, 9x9 covariance)."""
        if i < self.first:                 # before the last start: not in this chain
            return None
        if i != self.first or not self._lin:
            raise ValueError(f"LaggedChain.pop: state {i} is not the oldest ({self.first})")
        self.first += 1
        self._lin.popleft()
        if not self.ok:
            return None
        if i == self.newest:               # the newest itself (lag 0)
            return (self._S @ self._h, self._S[:ROWS, :ROWS].copy()) if self._has_S else None
        if self._f0 == self._nf:
            self._flip()
        f, a, k = self._f, self._a, self._f0
        self._f0 = k + 1
        return self.K.oldest(f[0][k], f[1][k], f[2][k], a[0], a[1], a[2], self._S, self._h, self._nb > 0, ROWS)

    def newest_covariance(self, i: int) -> np.ndarray | None:
        """The 9x9 covariance of the newest state i given every frame added (None when i is not
        the newest or the chain has failed)."""
        if not (self.ok and self._has_S) or i != self.newest:
            return None
        return self._S[:ROWS, :ROWS].copy()        # exactly symmetric: the kernels make it so

    def window(self) -> list:
        """[(i, Lagged)] of every state in the window, oldest first, given every frame added
        (empty after a failure): at the end of a flight, what the last lag_s of it gets."""
        return [(i, _retract(lin, mu, cov)) for (i, mu, cov), lin in zip(self.window_tangents(), self._lin)]

    def window_tangents(self) -> list:
        """``window`` as [(i, mean tangent (15,), 9x9 covariance)]."""
        if not (self.ok and self._has_S) or not self._lin:
            return []
        nb = self._nb
        mu_b, S_b = np.empty((nb + 1, D)), np.empty((nb + 1, D, D))
        self.K.backward(*self._b, nb, self._S, self._h, mu_b, S_b)
        f = self._f
        front = [self.K.apply(f[0][k], f[1][k], f[2][k], S_b[0], mu_b[0], ROWS) for k in range(self._f0, self._nf)]
        states = front + [(mu_b[k], S_b[k][:ROWS, :ROWS].copy()) for k in range(nb + 1)]
        return [(self.first + n, mu, cov) for n, (mu, cov) in enumerate(states)]

    def _flip(self) -> None:
        n = self._nb
        if len(self._f[0]) < n:
            self._f = [np.empty_like(x) for x in self._b]
        self.K.suffix_scan(*self._b, n, *self._f)
        self._f0, self._nf, self._nb = 0, n, 0
        self._a = [np.eye(D), np.zeros((D, D)), np.zeros(D)]

    def _grow(self) -> None:
        self._b = [np.concatenate([x, np.empty_like(x)]) for x in self._b]


def kernels():
    """The lagged chain's kernels: the compiled ones when the frontends' are (``TAGSMOOTH_KERNELS``,
    ``frontends.core.backend.select``), numpy otherwise."""
    from frontends.core import backend
    if backend.active() == "numba":
        from graph.estimators.smoother import kernels_numba
        return kernels_numba
    return _numpy_kernels


def _retract(lin: tuple, mu: np.ndarray, cov: np.ndarray) -> Lagged:
    """The state at its linearisation point moved by the tangent mu (gtsam's retractions)."""
    return Lagged(*_numpy_kernels.retract(*lin, mu), cov)


class FrozenRows:
    """The states a fixed-lag smoother has handed out (left the window), by state index, as a
    dict of ``State`` would hold them -- ``rows[i] = state``, ``rows[i]``, ``i in rows``, ``get``,
    ``update`` -- but in growing arrays: 107 floats a state (its time, T_world_body, v_world,
    bias, 9x9 covariance) and no per-state objects, so that a 20-minute flight's lagged output
    is its bytes (0.86 KB a frame) and not ~1.5 KB of numpy headers and State objects more.
    ``into(est, rows, idx)`` copies states idx into rows of a TrajectoryEstimate at once."""

    def __init__(self, has_imu: bool = True, capacity: int = 1024):
        self.has_imu = has_imu
        self._t = np.empty(capacity)       # empty, not filled: pages become resident as rows are written
        self._T = np.empty((capacity, 4, 4))
        self._v = np.empty((capacity, 3))
        self._b = np.empty((capacity, 6))
        self._cov = np.empty((capacity, ROWS, ROWS))
        self._has = np.zeros(capacity, bool)
        self._has_cov = np.zeros(capacity, bool)

    def __contains__(self, i) -> bool:
        return 0 <= i < len(self._has) and bool(self._has[i])

    def __len__(self) -> int:
        return int(self._has.sum())

    def __setitem__(self, i: int, s) -> None:
        if i >= len(self._has):
            self._grow(i + 1)
        self._t[i] = s.t
        self._T[i] = s.T_world_body
        self._v[i] = s.v_world
        if s.bias is not None:
            self._b[i] = s.bias
        self._has_cov[i] = s.cov is not None
        if s.cov is not None:
            self._cov[i] = s.cov
        self._has[i] = True

    def __getitem__(self, i: int):
        from graph.estimators.base import State
        if i not in self:
            raise KeyError(i)
        return State(float(self._t[i]), self._T[i].copy(), self._v[i].copy(),
                     self._b[i].copy() if self.has_imu else None, self._cov[i].copy() if self._has_cov[i] else None)

    def get(self, i: int, default=None):
        return self[i] if i in self else default

    def update(self, states: dict) -> None:
        for i, s in states.items():
            self[i] = s

    def held(self, idx: np.ndarray) -> np.ndarray:
        """Which of the state indices idx are held (bool array)."""
        idx = np.asarray(idx, int)
        out = (idx >= 0) & (idx < len(self._has))
        out[out] = self._has[idx[out]]
        return out

    def into(self, est, rows: np.ndarray, idx: np.ndarray) -> None:
        """est.<field>[rows] = the states idx (all of them held)."""
        est.p_world_body[rows] = self._T[idx, :3, 3]
        est.R_world_body[rows] = self._T[idx, :3, :3]
        est.v_world[rows] = self._v[idx]
        if est.bias is not None and self.has_imu:
            est.bias[rows] = self._b[idx]
        if est.cov is not None:
            c = self._cov[idx]
            c[~self._has_cov[idx]] = np.nan
            est.cov[rows] = c

    def _grow(self, n: int) -> None:
        n = max(n, 2 * len(self._has))
        for name in ("_t", "_T", "_v", "_b", "_cov", "_has", "_has_cov"):
            a = getattr(self, name)
            b = np.empty((n, *a.shape[1:])) if a.dtype != bool else np.zeros(n, bool)
            b[:len(a)] = a
            setattr(self, name, b)
