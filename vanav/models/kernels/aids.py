"""Compiled measurement kernels: the one implementation of every aid's prediction and Jacobian.

The aid classes of :mod:`vanav.models.aids` call :func:`eval_aid_into` from Python; the MEKF's
compiled loop and the graphs' linearisation call the same function from inside numba. The state
vector is the 16-vector ``x = [p_n(3), v_n(3), b_acc(3), q(4), b_gyro(3)]`` of Algorithm 2, the
error state the 15-vector ``[dp_n, dv_n, db_acc, dtheta, db_gyro]`` of :mod:`vanav.models.state`.

Aid type codes (``AID_*``) are part of the packed-event format the backends read.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vanav.models.kernels.linalg import cross3, mm3, mv3, skew
from vanav.models.kernels.rotation import quat_to_rot, ssa

__all__ = ["AID_POSITION", "AID_VELOCITY", "AID_DVL", "AID_GRAVITY", "AID_HEADING", "AID_BEAM", "AID_CORNERS", "AID_POSE", "AID_DIMS", "eval_aid_into", "pose_rows_into",
           "dvl_body_velocity", "yaw_exact_row_into", "yaw_paper_row_into"]

AID_POSITION, AID_VELOCITY, AID_DVL, AID_GRAVITY, AID_HEADING, AID_BEAM = 0, 1, 2, 3, 4, 5
#: the factor graphs' tag factors (not :func:`eval_aid_into`'s): one tag's four corners
#: (:func:`vanav.models.kernels.camera.corner_rows_into`), a 6-DoF body pose (:func:`pose_rows_into`)
AID_CORNERS, AID_POSE = 6, 7
AID_DIMS = np.array([3, 3, 3, 3, 1, 1, 8, 6], dtype=np.int64)


@njit(cache=True)
def dvl_body_velocity(z, R_d, w_ins, lever):
    """Eq. (4) with vanav's lever-arm sign: the body-origin velocity ``v_b = R_d z - w_ins x l``
    implied by a DVL-frame sample ``z`` (``w_ins``: bias-corrected body rate)."""
    return mv3(R_d, z) - cross3(w_ins, lever)


@njit(cache=True)
def yaw_exact_row_into(R, H):
    """Row 0, columns 9:12 of ``H``: the yaw's exact derivative by the body-frame attitude error."""
    r11, r21 = R[0, 0], R[1, 0]
    den = r11 * r11 + r21 * r21
    # d yaw / d dtheta for R Exp(dtheta): dR11 = R12 dth3 - R13 dth2, dR21 = R22 dth3 - R23 dth2
    H[0, 9] = 0.0
    H[0, 10] = (r11 * (-R[1, 2]) - r21 * (-R[0, 2])) / den
    H[0, 11] = (r11 * R[1, 1] - r21 * R[0, 1]) / den


@njit(cache=True)
def yaw_paper_row_into(a, H):
    """Row 0, columns 9:12 of ``H``: eq. (27), the yaw's derivative by the Gibbs vector ``a``."""
    a1, a2, a3 = a[0], a[1], a[2]
    u_y = 2.0 * (a1 * a2 + 2.0 * a3)
    u_x = 4.0 + a1 * a1 - a2 * a2 - a3 * a3
    s = 1.0 / (u_x * u_x + u_y * u_y)  # eq. (27)'s (1/(1+u^2)) / u_x^2 without dividing by u_x
    H[0, 9] = s * -2.0 * ((a1 * a1 + a3 * a3 - 4.0) * a2 + a2**3 + 4.0 * a1 * a3)
    H[0, 10] = s * 2.0 * ((a2 * a2 - a3 * a3 + 4.0) * a1 + a1**3 + 4.0 * a2 * a3)
    H[0, 11] = s * 4.0 * (a3 * a3 + a1 * a2 * a3 + a1 * a1 - a2 * a2 + 4.0)


@njit(cache=True)
def eval_aid_into(typ, x, f_imu, w_imu, z, lever, R_d, flag, h, r, H):
    """Prediction ``h``, residual ``r = z - h`` and Jacobian ``H`` (rows 0..dim-1) of one aid.

    ``f_imu``, ``w_imu``: body-frame IMU sample of the instant (biases not removed).
    ``flag``: DVL, beam -- 1 to include the lever-arm rate term; heading -- 1 for eq. (27)'s gradient.
    For the gravity aid ``z`` is an output: ``-f_ins / |f_ins|``. Returns the dimension.

    Equations (Volden et al. 2023): position (18) with a lever arm ``h = p + R l``; NED
    velocity (19); DVL (4)-(5) ``h = R_d^T (R^T v + (w - b_g) x l)``; gravity reference
    (20)-(22) ``h = R^T [0,0,1]``; heading (23)-(27) ``h = atan2(u_y, u_x)``. One DVL beam
    (``AID_BEAM``, 1-D): ``h = d_b . (R^T v + (w - b_g) x l)``, the DVL computation with ``R_d``
    the beam matrix whose first column is the beam's direction in the body frame ``d_b = R_d d``
    (the others zero): the velocity of the DVL point along the beam.
    """
    q = x[9:13]
    R = quat_to_rot(q)
    for i in range(H.shape[0]):
        for j in range(15):
            H[i, j] = 0.0
    if typ == AID_POSITION:
        Rl = mv3(R, lever)
        Hth = -mm3(R, skew(lever))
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
    elif typ == AID_DVL or typ == AID_BEAM:
        Rt, Rdt = R.T, R_d.T
        vb0 = mv3(Rt, x[3:6])  # R' v_n
        vb = vb0
        if flag == 1:
            wr = w_imu - x[13:16]
            vb = vb0 + cross3(wr, lever)
        hv = mv3(Rdt, vb)
        Hv = mm3(Rdt, Rt)
        Hth = mm3(Rdt, skew(vb0))
        Hbg = mm3(Rdt, skew(lever))
        for i in range(3):
            h[i] = hv[i]
            for j in range(3):
                H[i, 3 + j] = Hv[i, j]
                H[i, 9 + j] = Hth[i, j]
                if flag == 1:
                    H[i, 12 + j] = Hbg[i, j]
        dim = 1 if typ == AID_BEAM else 3
    elif typ == AID_GRAVITY:
        fi = f_imu - x[6:9]
        nf = math.sqrt(fi[0] ** 2 + fi[1] ** 2 + fi[2] ** 2)
        for i in range(3):
            z[i] = -fi[i] / nf if nf > 1e-6 else (1.0 if i == 2 else 0.0)
            h[i] = R[2, i]  # R^T [0, 0, 1]
        S = skew(h[0:3].copy())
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
            yaw_paper_row_into(2.0 * qq[1:4] / qq[0], H)
        else:
            yaw_exact_row_into(R, H)
        r[0] = ssa(z[0] - h[0])
        return 1
    for i in range(dim):
        r[i] = z[i] - h[i]
    return dim


@njit(cache=True)
def pose_rows_into(x, z, R_z, r, H):
    """Residual ``r`` (6) and Jacobian ``H`` (rows 0..5, error-state columns) of a body pose
    measured as position ``z`` (NED) and attitude ``R_z`` (body to NED): ``r = [z - p,
    Log(R^T R_z)]``, the attitude part in the body frame, so that with ``R = R_hat Exp(dtheta)``
    ``r ~ r_hat - H dtheta`` for ``H = Jl^-1(r_hat)`` (the inverse left Jacobian of SO(3))."""
    R = quat_to_rot(x[9:13])
    for i in range(6):
        for j in range(15):
            H[i, j] = 0.0
    E = mm3(R.T.copy(), R_z)
    # rotation vector of E
    c = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    a = math.acos(c)
    w = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    s = math.sin(a)
    k = 0.5 if a < 1e-6 else 0.5 * a / s
    phi = k * w
    for i in range(3):
        r[i] = z[i] - x[i]
        r[3 + i] = phi[i]
        H[i, i] = 1.0
    S = skew(phi)
    S2 = mm3(S, S)
    if a < 1e-4:
        coef = 1.0 / 12.0
    else:
        coef = (1.0 - a * s / (2.0 * (1.0 - math.cos(a)))) / (a * a)
    for i in range(3):
        for j in range(3):
            H[3 + i, 9 + j] = (1.0 if i == j else 0.0) - 0.5 * S[i, j] + coef * S2[i, j]
    return 6
