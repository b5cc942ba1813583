"""The marginals of a chain of 15-dim states with a dense border (a global vector variable c),
vectorised: the linearised graph's whitened Jacobian in one gtsam call, its Hessian by one sparse
product, the chain's block Cholesky factor by one banded LAPACK call; only the backward
covariance recursion stays a loop over the states (two 15x15 products each).

Why: ``calibrated.arrow_marginals`` used to walk every factor in Python (its keys, a
``gtsam.Symbol`` per key, ``information()``, blocks added one by one) and run the forward Schur
recursion with an explicit inverse per state: 0.2 s of the offline smoother on a 26 s flight
(1,178 states). The same Hessian and the same recursion, in fewer and larger calls
(tests/bench/bench_arrow.py)."""
from __future__ import annotations

import numpy as np
import scipy.linalg.lapack as lapack
import scipy.sparse as sp

from graph.estimators.smoother.blocks import _SLOT, _inv_spd

__all__ = ["arrow_hessian", "arrow_solve", "SD"]

SD = 15                                  # the state's dimension: X (6), V (3), B (6)
_MASK = np.uint64((1 << 56) - 1)
_SHIFT = np.uint64(56)


def _column_map(keys, n: int, gdim: int, global_chr: int):
    """The sparse Jacobian's columns (the graph's keys sorted, each its dimension wide) ->
    positions in the arrow ordering (state i's slot s at 15 i + s, c's component j at 15 n + j),
    or None when a key is neither a state of index < n nor c."""
    k = np.sort(np.asarray(keys, dtype=np.uint64))
    ch = (k >> _SHIFT).astype(np.int64)
    idx = (k & _MASK).astype(np.int64)
    off = np.full(len(k), -1, np.int64)
    dim = np.zeros(len(k), np.int64)
    for c, (o, d) in _SLOT.items():
        sel = ch == c
        if np.any(idx[sel] >= n):
            return None
        off[sel] = SD * idx[sel] + o
        dim[sel] = d
    sel = ch == global_chr
    if np.count_nonzero(sel) > 1 or (np.any(sel) and idx[sel][0] != 0):
        return None
    off[sel] = SD * n
    dim[sel] = gdim
    if np.any(off < 0):
        return None
    # column j of key q: off[q] + (j - start[q])
    start = np.concatenate(([0], np.cumsum(dim)[:-1]))
    ncol = int(dim.sum())
    q = np.repeat(np.arange(len(k)), dim)
    return off[q] + np.arange(ncol) - start[q], ncol


def arrow_hessian(gfg, n: int, gdim: int, global_chr: int):
    """(ab, Bd, G) of the Gauss-Newton Hessian ``A^T A`` of gfg (a GaussianFactorGraph: its
    factors' whitened Jacobians, robust kernels reweighted at the linearisation point, as
    ``f.information()``) in the arrow ordering: ab (30, 15 n) the chain's lower band
    (``ab[i - j, j] = H[i, j]``), Bd (15 n, gdim) = H[chain, c], G (gdim, gdim) = H[c, c]; or
    None when some key is not a state X/V/B of index < n or c (or not of its symbol's size:
    seen from where the right-hand side's column falls, so a graph whose every right-hand side is
    zero is refused too), or the Hessian links states more than one apart."""
    cmap = _column_map(gfg.keyVector(), n, gdim, global_chr)
    if cmap is None:
        return None
    col_of, ncol = cmap
    try:
        trip = gfg.sparseJacobian_()                 # 3 x nnz: rows, columns (1-based), values
    except RuntimeError:                             # a Hessian factor that is not positive definite
        return None
    r = trip[0].astype(np.int64) - 1
    c = trip[1].astype(np.int64) - 1
    if len(c) and c.max() != ncol:
        return None      # the right-hand side elsewhere: a key of another size than its symbol's
    keep = c < ncol                                  # the last column is the right-hand side
    r, c, v = r[keep], c[keep], trip[2][keep]
    N = SD * n
    m = int(r.max()) + 1 if len(r) else 0
    A = sp.csr_matrix((v, (r, col_of[c])), shape=(m, N + gdim))
    H = A.T.tocsr() @ A                              # CSR: a product has no duplicate entries
    row = np.repeat(np.arange(N + gdim, dtype=H.indices.dtype), np.diff(H.indptr))
    col = H.indices
    lo = row >= col
    row, col, h = row[lo], col[lo], H.data[lo]
    border = row >= N
    Bd = np.zeros((N, gdim))
    G = np.zeros((gdim, gdim))
    rb, cb, hb = row[border] - N, col[border], h[border]
    s = cb < N
    Bd[cb[s], rb[s]] = hb[s]
    G[rb[~s], cb[~s] - N] = hb[~s]
    G = G + np.tril(G, -1).T
    chain = ~border
    row, col, h = row[chain], col[chain], h[chain]
    if np.any(row // SD - col // SD > 1):
        return None
    ab = np.zeros((2 * SD, N))
    ab[row - col, col] = h
    return ab, Bd, G


def arrow_solve(ab, Bd, G, keep: int = 9):
    """The marginals of the arrow Hessian [[chain, Bd], [Bd^T, G]] (``arrow_hessian``): (cov
    (n, keep, keep) of each state's first keep components, cov_c, cross (n, keep, gdim)), or
    None when it is not positive definite. The chain's block Cholesky factor L (diagonal blocks
    L_i, sub-diagonal M_i) by one banded Cholesky (the forward Schur complements
    ``S_i = L_i L_i^T``); ``S_i^-1 = L_i^-T L_i^-1`` and ``G_i = S_i^-1 H[i, i+1] = L_i^-T
    M_i^T`` of the RTS-like recursion ``Sigma_i = S_i^-1 + G_i Sigma_{i+1} G_i^T`` batched; the
    border: ``Y = chain^-1 Bd`` by the banded solve, ``cov_c = (G - Bd^T Y)^-1``,
    ``Sigma_ii + Y_i cov_c Y_i^T``."""
    N = ab.shape[1]
    n, gdim = N // SD, G.shape[0]
    a = np.arange(SD)
    ii, jj = np.meshgrid(a, a, indexing="ij")
    base = SD * np.arange(n)[:, None]
    cb, info = lapack.dpbtrf(ab, lower=1)
    if info != 0:
        return None                                  # not positive definite
    # the factor's blocks: L[15 i + p, 15 i + q] = cb[p - q, 15 i + q] (p >= q),
    # M_i[p, q] = L[15 (i+1) + p, 15 i + q] = cb[15 + p - q, 15 i + q]
    # L_i^-1 of every block at once: the block-diagonal part of L (its band rows 0..14 without
    # the entries below a block) solved against the stacked identities
    diag = cb[:SD].copy()
    diag[a[:, None] + (np.arange(N) % SD)[None, :] >= SD] = 0.0
    Linv, info = lapack.dtbtrs(diag, np.tile(np.eye(SD), (n, 1)), uplo="L")
    if info != 0:
        return None
    Linv = Linv.reshape(n, SD, SD)
    Sinv = np.swapaxes(Linv, 1, 2) @ Linv
    if gdim:
        Y, info = lapack.dpbtrs(cb, Bd, lower=1)
        if info != 0:
            return None
        ok, Sg = _inv_spd(G - Bd.T @ Y)
        if not ok:
            return None
        Y = Y.reshape(n, SD, gdim)
    else:
        Y, Sg = np.zeros((n, SD, 0)), np.zeros((0, 0))
    out = np.empty((n, keep, keep))
    Sig = Sinv[n - 1]
    out[n - 1] = Sig[:keep, :keep]
    if n > 1:
        M = cb[(SD + ii - jj).ravel()[None, :], base[:-1] + jj.ravel()[None, :]].reshape(n - 1, SD, SD)
        Gt = M @ Linv[:-1]                           # G_i^T
        Gm = np.swapaxes(Gt, 1, 2)
        for i in range(n - 2, -1, -1):
            Sig = Sinv[i] + Gm[i] @ Sig @ Gt[i]
            out[i] = Sig[:keep, :keep]
    Yk = Y[:, :keep]
    out += Yk @ Sg @ np.swapaxes(Yk, 1, 2)
    cross = -Yk @ Sg
    return 0.5 * (out + np.swapaxes(out, 1, 2)), 0.5 * (Sg + Sg.T), cross
