"""Compiled 3-vector and 3x3 algebra, and the Cholesky factor of a block.

Written out rather than with ``@``: numba sends ``@`` to BLAS, whose call costs more than these
products (the MEKF's update and the graphs' linearisation call them per measurement).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["skew", "mv3", "mm3", "cross3", "cholesky_into"]


@njit(cache=True)
def skew(v):
    """``S(v)`` with ``S(v) u = v x u``."""
    S = np.zeros((3, 3))
    S[0, 1] = -v[2]
    S[0, 2] = v[1]
    S[1, 0] = v[2]
    S[1, 2] = -v[0]
    S[2, 0] = -v[1]
    S[2, 1] = v[0]
    return S


@njit(cache=True)
def mv3(A, v):
    """``A v``."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
    return out


@njit(cache=True)
def mm3(A, B):
    """``A B``."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit(cache=True)
def cross3(a, b):
    """``a x b``."""
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def cholesky_into(A, o, d, L):
    """Lower Cholesky factor of the block ``A[o:o+d, o:o+d]`` into ``L[:d, :d]`` (only the lower
    triangle is written); False when the block is not positive definite (or holds a NaN)."""
    for i in range(d):
        for j in range(i + 1):
            acc = A[o + i, o + j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not (acc > 0.0):
                    return False
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    return True
