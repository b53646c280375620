"""Compiled measurement kernels: the one implementation of every aid's prediction and Jacobian.

The aid classes of :mod:`vanav.models.aids` call :func:`eval_aid` from Python; the MEKF's
compiled loop calls the same function from inside numba. The state vector is the
16-vector ``x = [p_n(3), v_n(3), b_acc(3), q(4), b_gyro(3)]`` of Algorithm 2, the error
state the 15-vector ``[dp_n, dv_n, db_acc, dtheta, db_gyro]`` of :mod:`vanav.models.state`.

Aid type codes (``AID_*``) are part of the packed-event format the filter reads.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["AID_POSITION", "AID_VELOCITY", "AID_DVL", "AID_GRAVITY", "AID_HEADING", "AID_DIMS", "eval_aid", "dvl_body_velocity",
           "k_skew", "k_quat_to_rot", "k_quat_mul", "k_quat_exp", "k_ssa", "rot_into", "ins_blocks", "ins_mechanise", "quat_rotate_body",
           "mv3", "mm3", "cross3", "k_cholesky",
           "INS_R", "INS_RSF", "INS_RSFSW", "INS_SW", "INS_SW2", "INS_NBLK"]

AID_POSITION, AID_VELOCITY, AID_DVL, AID_GRAVITY, AID_HEADING = 0, 1, 2, 3, 4
AID_DIMS = np.array([3, 3, 3, 3, 1], dtype=np.int64)


@njit(cache=True)
def k_skew(v):
    S = np.zeros((3, 3))
    S[0, 1] = -v[2]
    S[0, 2] = v[1]
    S[1, 0] = v[2]
    S[1, 2] = -v[0]
    S[2, 0] = -v[1]
    S[2, 1] = v[0]
    return S


@njit(cache=True)
def k_quat_to_rot(q):
    R = np.empty((3, 3))
    rot_into(q, R)
    return R


@njit(cache=True)
def k_quat_mul(p, q):
    out = np.empty(4)
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3]
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2]
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1]
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0]
    return out


@njit(cache=True)
def k_quat_exp(th):
    a = math.sqrt(th[0] * th[0] + th[1] * th[1] + th[2] * th[2])
    out = np.empty(4)
    out[0] = math.cos(0.5 * a)
    k = 0.5 - a * a / 48.0 if a < 1e-8 else math.sin(0.5 * a) / a
    out[1] = k * th[0]
    out[2] = k * th[1]
    out[3] = k * th[2]
    return out


@njit(cache=True)
def k_ssa(a):
    return math.pi - ((math.pi - a) % (2.0 * math.pi))


# The INS mechanisation (eqs. (29)-(33)), shared by the MEKF and the factor graphs' propagation.
# ``blk`` (INS_NBLK x 3 x 3) holds one step's rotation and the products its transition
# ``Ad = I + hA + (hA)^2/2`` (eq. (38)) is made of.
INS_R, INS_RSF, INS_RSFSW, INS_SW, INS_SW2 = 0, 1, 2, 3, 4
INS_NBLK = 5


@njit(cache=True)
def rot_into(q, R):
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
def ins_blocks(blk, f, w):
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
def ins_mechanise(x, R, f, w, h, g):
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
    quat_rotate_body(x, w[0] * h, w[1] * h, w[2] * h)


@njit(cache=True)
def quat_rotate_body(x, t0, t1, t2):
    """``q <- q (x) exp([t0, t1, t2])`` on ``x[9:13]``, normalised, without allocation."""
    q0, q1, q2, q3 = x[9], x[10], x[11], x[12]
    ang = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    c = math.cos(0.5 * ang)
    k = 0.5 - ang * ang / 48.0 if ang < 1e-8 else math.sin(0.5 * ang) / ang
    e1, e2, e3 = k * t0, k * t1, k * t2
    n0 = q0 * c - q1 * e1 - q2 * e2 - q3 * e3
    n1 = q0 * e1 + q1 * c + q2 * e3 - q3 * e2
    n2 = q0 * e2 - q1 * e3 + q2 * c + q3 * e1
    n3 = q0 * e3 + q1 * e2 - q2 * e1 + q3 * c
    nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    x[9], x[10], x[11], x[12] = n0 / nn, n1 / nn, n2 / nn, n3 / nn


@njit(cache=True)
def k_cholesky(A, o, d, L):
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


# 3-vector and 3x3 products written out: numba sends '@' to BLAS, whose call costs more than
# these products (the MEKF's update and the graphs' linearisation call them per measurement).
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
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def dvl_body_velocity(z, R_d, w_ins, lever):
    """Eq. (4) with vanav's lever-arm sign: the body-origin velocity ``v_b = R_d z - w_ins x l``
    implied by a DVL-frame sample ``z`` (``w_ins``: bias-corrected body rate)."""
    return mv3(R_d, z) - cross3(w_ins, lever)


@njit(cache=True)
def _yaw_exact_row(R, H):
    r11, r21 = R[0, 0], R[1, 0]
    den = r11 * r11 + r21 * r21
    # d yaw / d dtheta for R Exp(dtheta): dR11 = R12 dth3 - R13 dth2, dR21 = R22 dth3 - R23 dth2
    H[0, 9] = 0.0
    H[0, 10] = (r11 * (-R[1, 2]) - r21 * (-R[0, 2])) / den
    H[0, 11] = (r11 * R[1, 1] - r21 * R[0, 1]) / den


@njit(cache=True)
def _yaw_paper_row(a, H):
    a1, a2, a3 = a[0], a[1], a[2]
    u_y = 2.0 * (a1 * a2 + 2.0 * a3)
    u_x = 4.0 + a1 * a1 - a2 * a2 - a3 * a3
    s = 1.0 / (u_x * u_x + u_y * u_y)  # eq. (27)'s (1/(1+u^2)) / u_x^2 without dividing by u_x
    H[0, 9] = s * -2.0 * ((a1 * a1 + a3 * a3 - 4.0) * a2 + a2**3 + 4.0 * a1 * a3)
    H[0, 10] = s * 2.0 * ((a2 * a2 - a3 * a3 + 4.0) * a1 + a1**3 + 4.0 * a2 * a3)
    H[0, 11] = s * 4.0 * (a3 * a3 + a1 * a2 * a3 + a1 * a1 - a2 * a2 + 4.0)


@njit(cache=True)
def eval_aid(typ, x, f_imu, w_imu, z, lever, R_d, flag, h, r, H):
    """Prediction ``h``, residual ``r = z - h`` and Jacobian ``H`` (rows 0..dim-1) of one aid.

    ``f_imu``, ``w_imu``: body-frame IMU sample of the instant (biases not removed).
    ``flag``: DVL -- 1 to include the lever-arm rate term; heading -- 1 for eq. (27)'s gradient.
    For the gravity aid ``z`` is an output: ``-f_ins / |f_ins|``. Returns the dimension.

    Equations (Volden et al. 2023): position (18) with a lever arm ``h = p + R l``; NED
    velocity (19); DVL (4)-(5) ``h = R_d^T (R^T v + (w - b_g) x l)``; gravity reference
    (20)-(22) ``h = R^T [0,0,1]``; heading (23)-(27) ``h = atan2(u_y, u_x)``.
    """
    q = x[9:13]
    R = k_quat_to_rot(q)
    for i in range(H.shape[0]):
        for j in range(15):
            H[i, j] = 0.0
    if typ == AID_POSITION:
        Rl = mv3(R, lever)
        Hth = -mm3(R, k_skew(lever))
        for i in range(3):
            h[i] = x[i] + Rl[i]
            H[i, i] = 1.0
            for j in range(3):
                H[i, 9 + j] = Hth[i, j]
        dim = 3
    elif typ == AID_VELOCITY:
        for i in range(3):
            h[i] = x[3 + i]
            H[i, 3 + i] = 1.0
        dim = 3
    elif typ == AID_DVL:
        Rt, Rdt = R.T, R_d.T
        vb0 = mv3(Rt, x[3:6])  # R' v_n
        vb = vb0
        if flag == 1:
            wr = w_imu - x[13:16]
            vb = vb0 + cross3(wr, lever)
        hv = mv3(Rdt, vb)
        Hv = mm3(Rdt, Rt)
        Hth = mm3(Rdt, k_skew(vb0))
        Hbg = mm3(Rdt, k_skew(lever))
        for i in range(3):
            h[i] = hv[i]
            for j in range(3):
                H[i, 3 + j] = Hv[i, j]
                H[i, 9 + j] = Hth[i, j]
                if flag == 1:
                    H[i, 12 + j] = Hbg[i, j]
        dim = 3
    elif typ == AID_GRAVITY:
        fi = f_imu - x[6:9]
        nf = math.sqrt(fi[0] ** 2 + fi[1] ** 2 + fi[2] ** 2)
        for i in range(3):
            z[i] = -fi[i] / nf if nf > 1e-6 else (1.0 if i == 2 else 0.0)
            h[i] = R[2, i]  # R^T [0, 0, 1]
        S = k_skew(h[0:3].copy())
        for i in range(3):
            for j in range(3):
                H[i, 9 + j] = S[i, j]
        dim = 3
    else:  # AID_HEADING
        qq = q if q[0] >= 0.0 else -q
        if abs(qq[0]) < 1e-9:
            h[0] = math.atan2(R[1, 0], R[0, 0])
        else:
            a = 2.0 * qq[1:4] / qq[0]
            h[0] = math.atan2(2.0 * (a[0] * a[1] + 2.0 * a[2]), 4.0 + a[0] ** 2 - a[1] ** 2 - a[2] ** 2)
        if flag == 1:
            _yaw_paper_row(2.0 * qq[1:4] / qq[0], H)
        else:
            _yaw_exact_row(R, H)
        r[0] = k_ssa(z[0] - h[0])
        return 1
    for i in range(dim):
        r[i] = z[i] - h[i]
    return dim
