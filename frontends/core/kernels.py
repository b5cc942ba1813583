"""The measurement checks (finite, symmetric, positive definite) in numpy, OpenCV and LAPACK:
the default implementation (``frontends.core.backend``; the compiled one is
``frontends.core.kernels_numba``, with the same functions and results).

Every measurement is checked when it is built, on matrices of 3 to 9 rows, where the wrappers
around the arithmetic are the cost: OpenCV's ``checkRange`` tells finiteness in one C loop (a
third of ``np.isfinite(a).all()``), the bytes of a matrix against those of its transpose tell
exact symmetry (the usual case) at a fifth of ``(a == a.T).all()``, and LAPACK's dpotrf, the
routine behind ``numpy.linalg.cholesky``, is called without numpy's wrapper.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.linalg.lapack import dpotrf

__all__ = ["all_finite", "covariance_status"]


def all_finite(a: np.ndarray) -> bool:
    """True when every entry of the float array a is finite."""
    if a.size == 0:
        return True
    if a.ndim <= 2 and a.flags.c_contiguous:
        # checkRange returns (ok, position): the tuple itself is always truthy
        return bool(cv2.checkRange(a)[0])
    return bool(np.isfinite(a).all())


def covariance_status(a: np.ndarray) -> int:
    """Of a square float matrix: 0 a covariance, 1 not finite, 2 not symmetric (some
    ``|a_ij - a_ji| > 1e-12 + 1e-6 |a_ji|``), 3 not positive definite (the Cholesky factor of
    its lower triangle does not exist: LAPACK's dpotrf fails).

    Not OpenCV's Cholesky for the last test: it refuses pivots below DBL_EPSILON in absolute
    terms, which would call a covariance of 1e-9 m sigmas not positive definite."""
    if not all_finite(a):
        return 1
    if a.tobytes() != a.T.tobytes() and np.tril(np.abs(a - a.T) > 1e-12 + 1e-6 * np.abs(a.T), -1).any():
        return 2     # (i > j: the lower entry against the upper one, as the compiled check)
    return 3 if dpotrf(a, lower=1)[1] != 0 else 0
