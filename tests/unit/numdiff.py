"""One central-difference Jacobian for the tests that hold analytic Jacobians to numerical ones
(imported as ``tests.unit.numdiff``; not a test module)."""
import numpy as np


def central(f, x0, eps: float = 1e-6) -> np.ndarray:
    """d f / d x at x0 by central differences: the columns (last axis) are x0's components, f
    may return a vector or an array of any shape."""
    x0 = np.asarray(x0, float)
    cols = []
    for i in range(x0.size):
        d = np.zeros(x0.size)
        d[i] = eps
        cols.append((np.asarray(f(x0 + d)) - np.asarray(f(x0 - d))) / (2 * eps))
    return np.stack(cols, axis=-1)
