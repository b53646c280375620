"""The compiled INS mechanisation (eqs. (29)-(33)), shared by the MEKF and the factor graphs'
propagation.

``blk`` (``INS_NBLK x 3 x 3``) holds one step's rotation and the products its transition
``Ad = I + hA + (hA)^2/2`` (eq. (38)) is made of, at the offsets ``INS_*``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from vanav.models.kernels.rotation import quat_retract_into

__all__ = ["INS_R", "INS_RSF", "INS_RSFSW", "INS_SW", "INS_SW2", "INS_NBLK", "ins_blocks_into", "ins_mechanise_into"]

INS_R, INS_RSF, INS_RSFSW, INS_SW, INS_SW2 = 0, 1, 2, 3, 4
INS_NBLK = 5


@njit(cache=True)
def ins_blocks_into(blk, f, w):
    """From ``blk[INS_R] = R`` and the bias-compensated sample ``f``, ``w``: ``R S(f)``,
    ``R S(f) S(w)``, ``S(w)`` and ``S(w)^2`` into ``blk`` (no allocation)."""
    R, RSf, RSfSw, Sw, Sw2 = blk[INS_R], blk[INS_RSF], blk[INS_RSFSW], blk[INS_SW], blk[INS_SW2]
    w0, w1, w2 = w[0], w[1], w[2]
    Sw[0, 0], Sw[0, 1], Sw[0, 2] = 0.0, -w2, w1
    Sw[1, 0], Sw[1, 1], Sw[1, 2] = w2, 0.0, -w0
    Sw[2, 0], Sw[2, 1], Sw[2, 2] = -w1, w0, 0.0
    for i in range(3):  # R S(f), column by column
        RSf[i, 0] = R[i, 1] * f[2] - R[i, 2] * f[1]
        RSf[i, 1] = R[i, 2] * f[0] - R[i, 0] * f[2]
        RSf[i, 2] = R[i, 0] * f[1] - R[i, 1] * f[0]
    for i in range(3):
        for j in range(3):
            Sw2[i, j] = Sw[i, 0] * Sw[0, j] + Sw[i, 1] * Sw[1, j] + Sw[i, 2] * Sw[2, j]
            RSfSw[i, j] = RSf[i, 0] * Sw[0, j] + RSf[i, 1] * Sw[1, j] + RSf[i, 2] * Sw[2, j]


@njit(cache=True)
def ins_mechanise_into(x, R, f, w, h, g):
    """One INS step of length ``h`` in place (eqs. (29)-(33)), without allocation: ``a = R f + g_n``,
    ``p += h v + h^2/2 a``, ``v += h a``, ``q <- q (x) exp(w h)`` normalised. ``R``, ``f``, ``w`` are
    given (rotation and bias-compensated sample of the step's start) so that a caller can hold
    them from before a measurement update, as MSS does; biases are left as they are."""
    a0 = R[0, 0] * f[0] + R[0, 1] * f[1] + R[0, 2] * f[2]
    a1 = R[1, 0] * f[0] + R[1, 1] * f[1] + R[1, 2] * f[2]
    a2 = R[2, 0] * f[0] + R[2, 1] * f[1] + R[2, 2] * f[2] + g
    hh = 0.5 * h * h
    x[0] += h * x[3] + hh * a0
    x[1] += h * x[4] + hh * a1
    x[2] += h * x[5] + hh * a2
    x[3] += h * a0
    x[4] += h * a1
    x[5] += h * a2
    quat_retract_into(x, w[0] * h, w[1] * h, w[2] * h)
