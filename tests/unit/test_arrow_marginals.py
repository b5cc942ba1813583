"""The vectorised arrow marginals (graph/estimators/smoother/arrow.py) against the dense inverse
of the same Gaussian factor graph's Hessian, and the graphs they must refuse (None: the caller
then has no O(n) marginals)."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, C, L, V, X

from graph.estimators.smoother import calibrated as sc
from graph.estimators.smoother.arrow import arrow_hessian, arrow_solve

DIMS = {"x": 6, "v": 3, "b": 6}
SYM = {"x": X, "v": V, "b": B}


def _jf(rng, keys, rows=None):
    """A random whitened JacobianFactor on keys [(symbol function, index, dim)]."""
    m = rows or sum(d for _, _, d in keys) + 2
    args = []
    for f, i, d in keys:
        args += [f(i), rng.normal(size=(m, d))]
    return gtsam.JacobianFactor(*args, rng.normal(size=m), gtsam.noiseModel.Unit.Create(m))


def _chain_graph(rng, n: int, gdim: int):
    """A chain of n states (X, V, B) with a global C(0) of dimension gdim: priors on each
    variable, factors on consecutive states' variables (three keys at most: the wrapper's
    limit), factors on a state's variable and c -- the shapes of the calibrated smoother."""
    g = gtsam.GaussianFactorGraph()
    for i in range(n):
        for s in "xvb":
            g.push_back(_jf(rng, [(SYM[s], i, DIMS[s])]))
        if i:
            g.push_back(_jf(rng, [(X, i - 1, 6), (V, i - 1, 3), (X, i, 6)]))
            g.push_back(_jf(rng, [(V, i, 3), (B, i - 1, 6), (B, i, 6)], rows=4))
        if gdim and i % 3 == 0:
            g.push_back(_jf(rng, [(X, i, 6), (C, 0, gdim)], rows=6))
    if gdim:
        g.push_back(_jf(rng, [(C, 0, gdim)]))
    return g


def _dense(g, n: int, gdim: int):
    """(state covariances 9x9, cov_c, cross) from the dense inverse of the graph's Hessian."""
    order = gtsam.Ordering()
    for i in range(n):
        for f in (X, V, B):
            order.push_back(f(i))
    if gdim:
        order.push_back(C(0))
    H, _ = g.hessian(order)
    S = np.linalg.inv(H)
    N = 15 * n
    cov = np.array([S[15 * i:15 * i + 9, 15 * i:15 * i + 9] for i in range(n)])
    cross = np.array([S[15 * i:15 * i + 9, N:] for i in range(n)])
    return cov, S[N:, N:], cross


def _values(gdim):
    v = gtsam.Values()
    v.insert(C(0), np.zeros(gdim))
    return v


@pytest.mark.parametrize("n, gdim", [(1, 1), (2, 7), (9, 1), (12, 7)])
def test_arrow_marginals_equal_the_dense_inverse(n, gdim):
    rng = np.random.default_rng(n * 10 + gdim)
    g = _chain_graph(rng, n, gdim)
    got = sc.arrow_marginals(g, _values(gdim), n)
    want = _dense(g, n, gdim)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.max(np.abs(b)))


def test_the_chain_alone_equals_the_dense_inverse():
    """No border (gdim 0): the chain's diagonal blocks of the inverse."""
    rng = np.random.default_rng(3)
    n = 7
    g = _chain_graph(rng, n, 0)
    hess = arrow_hessian(g, n, 0, ord("c"))
    cov, cov_c, cross = arrow_solve(*hess)
    want = _dense(g, n, 0)[0]
    np.testing.assert_allclose(cov, want, rtol=1e-9, atol=1e-12 * np.max(np.abs(want)))
    assert cov_c.shape == (0, 0) and cross.shape == (n, 9, 0)


def test_a_factor_on_states_two_apart_is_refused():
    rng = np.random.default_rng(4)
    g = _chain_graph(rng, 5, 1)
    g.push_back(_jf(rng, [(X, 1, 6), (X, 3, 6)]))
    assert sc.arrow_marginals(g, _values(1), 5) is None
    # the same through another variable of the states: V(0) and B(2)
    g = _chain_graph(rng, 5, 1)
    g.push_back(_jf(rng, [(V, 0, 3), (B, 2, 6)]))
    assert sc.arrow_marginals(g, _values(1), 5) is None


def test_unknown_keys_and_states_beyond_n_are_refused():
    rng = np.random.default_rng(5)
    g = _chain_graph(rng, 4, 1)
    g.push_back(_jf(rng, [(X, 1, 6), (L, 0, 3)]))          # a landmark: not a chain variable
    assert sc.arrow_marginals(g, _values(1), 4) is None
    g = _chain_graph(rng, 4, 1)
    assert sc.arrow_marginals(g, _values(1), 3) is None     # X(3) is no state of a 3-state chain
    g = _chain_graph(rng, 4, 1)
    g.push_back(_jf(rng, [(C, 1, 1)]))                      # a second global vector
    assert sc.arrow_marginals(g, _values(1), 4) is None


def test_a_singular_hessian_is_refused():
    """A state without any factor on its bias: the chain's information is singular."""
    rng = np.random.default_rng(6)
    g = gtsam.GaussianFactorGraph()
    for i in range(3):
        g.push_back(_jf(rng, [(X, i, 6)]))
        g.push_back(_jf(rng, [(V, i, 3)]))
        if i != 1:
            g.push_back(_jf(rng, [(B, i, 6)]))
    g.push_back(_jf(rng, [(X, 0, 6), (C, 0, 1)]))
    g.push_back(_jf(rng, [(C, 0, 1)]))
    g.push_back(_jf(rng, [(V, 1, 3), (B, 2, 6)]))           # B(1) appears in no factor
    assert sc.arrow_marginals(g, _values(1), 3) is None


def test_a_key_of_another_size_than_its_symbol_is_refused():
    """V(i) is 3-dim in the chain: a 6-dim one would shift every column after it."""
    rng = np.random.default_rng(7)
    g = gtsam.GaussianFactorGraph()
    for i in range(2):
        g.push_back(_jf(rng, [(X, i, 6), (V, i, 6)]))
        g.push_back(_jf(rng, [(B, i, 6)]))
    g.push_back(_jf(rng, [(X, 0, 6), (X, 1, 6), (C, 0, 1)]))
    assert sc.arrow_marginals(g, _values(1), 2) is None
