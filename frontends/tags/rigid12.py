"""Rigid transforms as 12-tuples of Python floats (R row-major, then p): the 3x3 and 4x4 algebra
of the numpy tag kernels' Gauss-Newton loop (``frontends.tags.kernels``), where a numpy call on a
4x4 would cost as much as the arithmetic."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["rigid", "rigid_array", "compose", "inverse", "increment", "step", "cam_world"]


def rigid(R, p) -> tuple:
    """(R, p) -> 12-tuple."""
    return tuple(np.asarray(R, dtype=float).ravel().tolist() + np.asarray(p, dtype=float).ravel().tolist())


def rigid_array(T: tuple) -> np.ndarray:
    """12-tuple -> 4x4 array."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22, p0, p1, p2 = T
    return np.array((r00, r01, r02, p0, r10, r11, r12, p1, r20, r21, r22, p2,
                     0.0, 0.0, 0.0, 1.0)).reshape(4, 4)


def compose(A: tuple, B: tuple) -> tuple:
    """A @ B of 12-tuples."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22, a0, a1, a2 = A
    b00, b01, b02, b10, b11, b12, b20, b21, b22, b0, b1, b2 = B
    return (a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21,
            a00 * b02 + a01 * b12 + a02 * b22,
            a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21,
            a10 * b02 + a11 * b12 + a12 * b22,
            a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21,
            a20 * b02 + a21 * b12 + a22 * b22,
            a00 * b0 + a01 * b1 + a02 * b2 + a0, a10 * b0 + a11 * b1 + a12 * b2 + a1,
            a20 * b0 + a21 * b1 + a22 * b2 + a2)


def inverse(T: tuple) -> tuple:
    """inv(T) of a rigid 12-tuple: [R^T, -R^T p]."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22, p0, p1, p2 = T
    return (r00, r10, r20, r01, r11, r21, r02, r12, r22,
            -(r00 * p0 + r10 * p1 + r20 * p2), -(r01 * p0 + r11 * p1 + r21 * p2),
            -(r02 * p0 + r12 * p1 + r22 * p2))


def increment(d0, d1, d2, d3, d4, d5) -> tuple:
    """[Exp(dtheta), drho] as a 12-tuple: right-multiplied, R' = R Exp(dtheta), p' = p + R drho.
    Exp is Rodrigues' formula (the identity below DBL_EPSILON)."""
    theta = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if theta < 2.220446049250313e-16:
        return (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, d3, d4, d5)
    c, s = math.cos(theta), math.sin(theta)
    c1, it = 1.0 - c, 1.0 / theta
    x, y, z = d0 * it, d1 * it, d2 * it
    return (c + c1 * x * x, c1 * x * y - s * z, c1 * x * z + s * y,
            c1 * x * y + s * z, c + c1 * y * y, c1 * y * z - s * x,
            c1 * x * z - s * y, c1 * y * z + s * x, c + c1 * z * z, d3, d4, d5)


def cam_world(T: tuple, Tbc: tuple) -> np.ndarray:
    """``inv(T @ Tbc)`` as a 4x4 array: T_cam_world of the body pose T, the camera at Tbc."""
    return rigid_array(inverse(compose(T, Tbc)))


def step(T: tuple, d0, d1, d2, d3, d4, d5) -> tuple:
    """``T @ [Exp(dtheta), drho]``: a Gauss-Newton step on T."""
    return compose(T, increment(d0, d1, d2, d3, d4, d5))
