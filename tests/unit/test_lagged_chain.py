"""The lagged output's algebra alone (graph.estimators.smoother.lagged): the chain over a random
linear-Gaussian window against one dense solve, its failure and restart, and the rows that hold
the states that left (its flights: tests/flights/test_lagged.py)."""
import numpy as np
import pytest

from frontends.core.geometry import make_T
from graph.estimators.smoother import kernels as K
from graph.estimators.smoother.lagged import LaggedChain

D = 15


def _random_chain(rng, n):
    """Frame 0's system on s_0 and frames 1..n on (s_{j-1}, s_j), shaped like the smoother's
    (15 IMU-like rows over both states, 6 rows on the new one)."""
    A0, b0 = rng.normal(size=(2 * D, D)), rng.normal(size=2 * D)
    frames = []
    for _ in range(n):
        A = np.zeros((21, 2 * D))
        A[:15] = rng.normal(size=(15, 2 * D))
        A[15:, D:D + 6] = rng.normal(size=(6, 6))
        frames.append((A, rng.normal(size=21)))
    return (A0, b0), frames


def _dense(sys0, frames, n):
    """Means and covariances of s_0..s_n given frames 0..n, by one dense solve."""
    N = D * (n + 1)
    Lam, eta = np.zeros((N, N)), np.zeros(N)
    A0, b0 = sys0
    Lam[:D, :D] += A0.T @ A0
    eta[:D] += A0.T @ b0
    for j in range(1, n + 1):
        A, b = frames[j - 1]
        s = slice(D * (j - 1), D * (j + 1))
        Lam[s, s] += A.T @ A
        eta[s] += A.T @ b
    Sig = np.linalg.inv(Lam)
    return (Sig @ eta).reshape(n + 1, D), np.array([Sig[D * k:D * k + 9, D * k:D * k + 9] for k in range(n + 1)])


@pytest.mark.slow
@pytest.mark.parametrize("capacity", [128, 3])
def test_chain_equals_the_dense_solution_of_its_window(capacity):
    """Windows that grow, shrink, empty (lag 0) and lose several states at once; a small
    capacity makes the stacks grow and flip often."""
    rng = np.random.default_rng(0)
    n = 60
    sys0, frames = _random_chain(rng, n)
    lengths = rng.choice([1, 1, 2, 4, 7, 12], size=n + 1)        # window length wanted after frame j
    chain = LaggedChain(capacity=capacity)
    assert chain.start_system(0, None, *K.information(*sys0))
    checked = 0
    for j in range(n + 1):
        if j:
            while len(chain) >= lengths[j]:          # states leave before frame j, as in the smoother
                k = chain.first
                mu, cov = chain.pop_tangent(k)
                ref_mu, ref_cov = _dense(sys0, frames, j - 1)
                np.testing.assert_allclose(mu, ref_mu[k], rtol=1e-7, atol=1e-9)
                np.testing.assert_allclose(cov, ref_cov[k], rtol=1e-7, atol=1e-11)
                checked += 1
            assert chain.add_system(j, *frames[j - 1], None)
    ref_mu, ref_cov = _dense(sys0, frames, n)
    window = chain.window_tangents()
    assert [i for i, _, _ in window] == list(range(chain.first, n + 1))
    for i, mu, cov in window:
        np.testing.assert_allclose(mu, ref_mu[i], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(cov, ref_cov[i], rtol=1e-7, atol=1e-11)
    np.testing.assert_allclose(chain.newest_covariance(n), ref_cov[n], rtol=1e-7, atol=1e-11)
    assert checked >= n - 15
    assert chain.pop_tangent(chain.first - 1) is None         # already left: no answer, no error
    with pytest.raises(ValueError):
        chain.pop_tangent(chain.first + 1)                    # not the oldest
    with pytest.raises(ValueError):
        chain.add_system(n + 2, *frames[0], None)             # a frame skipped


def test_chain_failure_answers_none_until_restarted():
    rng = np.random.default_rng(1)
    sys0, frames = _random_chain(rng, 5)
    chain = LaggedChain()
    chain.start_system(0, None, *K.information(*sys0))
    chain.add_system(1, *frames[0], None)
    A, b = frames[1]
    assert not chain.add_system(2, A * np.nan, b, None)
    assert not chain.ok and chain.pop_tangent(0) is None and chain.window_tangents() == []
    assert chain.newest_covariance(2) is None
    assert chain.start_system(2, None, np.eye(D))            # a restart from a prior
    assert chain.add_system(3, *frames[2], None) and chain.pop_tangent(2) is not None


def test_frozen_rows_hold_states_as_a_dict_would():
    from graph.estimators.base import State, TrajectoryEstimate
    from graph.estimators.smoother.lagged import FrozenRows
    rng = np.random.default_rng(11)
    rows, ref = FrozenRows(has_imu=True, capacity=2), {}
    for i in (0, 1, 2, 7, 3):                                # past the capacity, with a gap
        C = rng.normal(size=(9, 9))
        ref[i] = State(0.1 * i, make_T(np.eye(3), rng.normal(size=3)), rng.normal(size=3), rng.normal(size=6),
                       None if i == 2 else C @ C.T)
        rows[i] = ref[i]
    assert len(rows) == 5 and 7 in rows and 5 not in rows and -1 not in rows and 10**6 not in rows
    assert rows.get(5) is None and rows.held([0, 5, 7, -1]).tolist() == [True, False, True, False]
    for i, s in ref.items():
        got = rows[i]
        assert got.t == s.t and (got.T_world_body == s.T_world_body).all() and (got.bias == s.bias).all()
        assert (got.cov is None) if s.cov is None else (got.cov == s.cov).all()
    with pytest.raises(KeyError):
        rows[5]
    est = TrajectoryEstimate.empty("x", np.arange(4.0), with_cov=True, with_bias=True)
    rows.into(est, np.array([0, 1, 3]), np.array([7, 2, 0]))
    assert (est.p_world_body[0] == ref[7].T_world_body[:3, 3]).all() and (est.cov[3] == ref[0].cov).all()
    assert np.isnan(est.cov[1]).all() and np.isnan(est.p_world_body[2]).all()      # no cov; not filled
    no_imu = FrozenRows(has_imu=False)
    no_imu[0] = State(0.0, np.eye(4), np.zeros(3))
    assert no_imu[0].bias is None and no_imu[0].cov is None
