"""Compiled quaternion and rotation kernels (Hamilton, scalar first, ``q_b^n``: body to NED).

Each is the twin of the :mod:`vanav.geometry` function of the same name for one quaternion or
vector (a test runs every kernel against its twin).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["quat_to_rot", "quat_to_rot_into", "quat_mul", "quat_exp", "quat_log", "quat_retract_into", "ssa", "half_sinc"]


@njit(cache=True)
def half_sinc(a):
    """``sin(a/2) / a`` (the vector part's factor of ``exp`` of a rotation vector of angle ``a``),
    by its Taylor series below 1e-8."""
    return 0.5 - a * a / 48.0 if a < 1e-8 else math.sin(0.5 * a) / a


@njit(cache=True)
def quat_to_rot_into(q, R):
    """``R(q)`` (Hamilton, scalar first, body to NED) written into ``R`` (3x3) without allocation."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * w)
    R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w)
    R[2, 1] = 2 * (y * z + x * w)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=True)
def quat_to_rot(q):
    """``R(q)``."""
    R = np.empty((3, 3))
    quat_to_rot_into(q, R)
    return R


@njit(cache=True)
def quat_mul(p, q):
    """``p (x) q``."""
    out = np.empty(4)
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]
    return out


@njit(cache=True)
def quat_exp(th):
    """Unit quaternion of the rotation vector ``th``."""
    a = math.sqrt(th[0] * th[0] + th[1] * th[1] + th[2] * th[2])
    out = np.empty(4)
    out[0] = math.cos(0.5 * a)
    k = half_sinc(a)
    out[1] = k * th[0]
    out[2] = k * th[1]
    out[3] = k * th[2]
    return out


@njit(cache=True)
def quat_log(q):
    """Rotation vector of the unit quaternion ``q``, the shorter way round (angle in [0, pi]:
    ``q`` and ``-q`` give the same)."""
    s = math.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    w = q[0]
    sign = 1.0
    if w < 0.0:
        w, sign = -w, -1.0
    ang = 2.0 * math.atan2(s, w)
    k = sign * (ang / s if s > 1e-12 else 2.0)
    out = np.empty(3)
    out[0] = k * q[1]
    out[1] = k * q[2]
    out[2] = k * q[3]
    return out


@njit(cache=True)
def quat_retract_into(x, t0, t1, t2):
    """``q <- q (x) exp([t0, t1, t2])`` on ``x[9:13]``, normalised, without allocation."""
    q0, q1, q2, q3 = x[9], x[10], x[11], x[12]
    ang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    c = math.cos(0.5 * ang)
    k = half_sinc(ang)
    e1, e2, e3 = k * t0, k * t1, k * t2
    n0 = q0 * c - q1 * e1 - q2 * e2 - q3 * e3
    n1 = q0 * e1 + q1 * c + q2 * e3 - q3 * e2
    n2 = q0 * e2 - q1 * e3 + q2 * c + q3 * e1
    n3 = q0 * e3 + q1 * e2 - q2 * e1 + q3 * c
    nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    x[9], x[10], x[11], x[12] = n0 / nn, n1 / nn, n2 / nn, n3 / nn


@njit(cache=True)
def ssa(a):
    """Smallest signed angle: ``a`` wrapped to (-pi, pi]."""
    return math.pi - ((math.pi - a) % (2.0 * math.pi))
