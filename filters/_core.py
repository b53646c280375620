"""The compiled core of the MEKF: one pass of Algorithm 2 for one IMU sample.

Both the streaming :class:`vanav.filters.Mekf` and the batch replay loop call
:func:`step_core`, so there is one implementation of the filter. Measurements come in as
packed events (type code, z, R, lever arm, DVL rotation, flag, absolute?, gate) and are
evaluated by the shared kernel :func:`vanav.models.kernels.eval_aid_into`.

Ordering (Algorithm 2 leaves it open; vanav follows MSS ``ins_mekf_psi.m``, Aug. 2022):
``R(q)``, ``f_ins = f - b_acc`` and ``w_ins = w - b_gyro`` are computed from the prior state,
then the stacked update (Joseph form, Gibbs reset ``q <- q (x) dq``, normalisation), then
the covariance prediction ``P = Ad P Ad' + Ed Qd Ed'`` and the INS propagation, both with
the *prior* ``R``, ``f_ins`` and ``w_ins``.

Modes (``st[0]``): 0 = INS (accelerometer-driven, eqs. (29)-(33), covariance propagated);
1 = DVL dead reckoning (Algorithm 2 lines 24-26: position from the held DVL body velocity
rotated by the gyro-driven attitude). In dead reckoning the velocity slot of the error state
holds the error of the held body velocity ``dvb`` (see ``_dr_predict``).

The held velocity (``vhold``, :data:`N_HOLD` numbers): the body velocity in use ``[0:3]``; with
the constant-acceleration model (``DR_CONST_ACCEL``, the paper's proposal) also the body
acceleration ``[3:6]`` -- the differences of consecutive pings, exponentially smoothed
(:data:`CA_SMOOTHING`: one ping's difference alone is too noisy to extrapolate) -- the last
ping's velocity ``[6:9]`` and the variance of that acceleration per axis ``[9:12]``; the
velocity is extrapolated up to :data:`CA_HORIZON_S` after a ping, then held.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vanav.models.kernels import (AID_BEAM, AID_DVL, INS_NBLK, INS_R, INS_RSF, INS_RSFSW, INS_SW, INS_SW2, cholesky_into,
                                  cross3, dvl_body_velocity, eval_aid_into, ins_blocks_into, ins_mechanise_into, mm3, quat_mul,
                                  quat_retract_into, quat_to_rot, quat_to_rot_into, skew)
from vanav.models.kernels import drop_stale_caches

drop_stale_caches(__file__)  # before any of the kernels below loads from the cache

# cfg indices
C_DROPOUT_AFTER, C_DR_MODE, C_RESET, C_DR_ACCEL_PSD, C_Q_IS_PSD, C_T_ACC, C_T_GYRO, C_G, C_Q_DIAG, \
    C_DVL_SCALE_VAR, C_DVL_MIS_VAR, C_DR_MAX_BG_VAR, C_BIAS_DECAY = range(13)
N_CFG = 13
# st indices
S_MODE, S_LAST_ABS, S_HAVE_DVL, S_HOLD_T, S_N_RESETS, S_N_REPAIRS, S_TAU, S_DR_T = range(8)  # S_DR_T: dead reckoning since
# the DVL calibration's consider term since the last absolute aid: D = int R diag(v_b) dt and
# M = int R S(v_b) dt (3x3 each, row-major; see _dvl_calibration_noise)
S_CAL_D, S_CAL_M = 8, 17
S_HOLD_DV = 26  # the body velocity's change since the ping the hold holds (3; _dr_predict)
S_HOLD_LAG = 29  # the position the hold has lost since that ping, int R dv dt (3, NED; _dr_predict)
S_LAG_SUM = 32  # the lags no ping made good, less what absolute aids measured of them (3, NED; _refresh_hold)
N_ST = 35
N_HB = 20  # columns of record_heading_bias
N_HOLD = 12
# dead-reckoning modes: covariance off / propagated / frozen (all with the held velocity), and
# propagated with the constant-acceleration velocity
DR_OFF, DR_PROPAGATE, DR_FREEZE, DR_CONST_ACCEL = 0, 1, 2, 3
#: constant acceleration: pings further apart give no acceleration; extrapolation ends this long after a ping
CA_MAX_PING_GAP_S = 1.0
CA_HORIZON_S = 1.0
CA_SMOOTHING = 0.2  # weight of the newest ping difference: a time constant of about five pings
#: the held velocity's lag is made good at the next ping (trapezoid rule) for pings this close
TRAPEZOID_MAX_GAP_S = 5.0
#: a gap longer than this carries the lag the IMU measures in the covariance until the next ping
LAG_GRACE_S = 1.0
# event status
EV_UNUSED, EV_ACCEPTED, EV_GATED, EV_HOLD = 0, 1, 2, 3


@njit(cache=True, error_model="numpy")
def _noise(P, R, Qc, q_scale, h, with_accel, diagonal):
    """Add ``Ed Qd Ed'`` (eq. (40), ``Ed = h E``) with ``Qd = q_scale Qc``; fast for a diagonal ``Qc``."""
    h2 = h * h * q_scale
    Qd = Qc
    if diagonal:
        if with_accel:  # v block: h^2 R diag(q_acc) R'
            for i in range(3):
                for j in range(3):
                    acc = 0.0
                    for k in range(3):
                        acc += R[i, k] * Qd[k, k] * R[j, k]
                    P[3 + i, 3 + j] += h2 * acc
        for i in range(3):
            P[6 + i, 6 + i] += h2 * Qd[3 + i, 3 + i]
            P[9 + i, 9 + i] += h2 * Qd[6 + i, 6 + i]
            P[12 + i, 12 + i] += h2 * Qd[9 + i, 9 + i]
        return
    # E: v <- -R (accel noise 0:3), ba <- I (3:6), th <- -I (gyro 6:9), bg <- I (9:12)
    E = np.zeros((15, 12))
    if with_accel:
        E[3:6, 0:3] = -R
    for i in range(3):
        E[6 + i, 3 + i] = 1.0
        E[9 + i, 6 + i] = -1.0
        E[12 + i, 9 + i] = 1.0
    P += h2 * ((E @ Qc) @ np.ascontiguousarray(E.T))


# Workspace (allocated once per filter / replay, so that a step allocates nothing):
# ``ws15`` (2x15x15): the update's 15x15 products; ``wsf``
# (flat): the covariance prediction (see _propagate_cov); ``ws3`` (N_W3x3x3): the INS
# blocks of the step (``vanav.models.kernels.INS_*``, from the prior state), the general 3x3
# blocks of ``Ad`` (W3_G ...), the bias-compensated sample (row 0 ``f_ins``, row 1 ``w_ins``) and a scratch.
W3_G = INS_NBLK
W3_NG = 8
W3_FW = W3_G + W3_NG
W3_TMP = W3_FW + 1
W3_LAG = W3_TMP + 1  # rows: the hold's mean dv over a step, the lag before it (_dr_predict)
N_W3 = W3_LAG + 1


WF_ROW = 16  # row length of the flat prediction workspace: 15 and a zero pad (two AVX-512 vectors)
WF_X, WF_M, WF_N = 0, 15 * WF_ROW, 30 * WF_ROW  # P, Ad P and (Ad P)' in the flat workspace
N_WF = 45 * WF_ROW


@njit(cache=True)
def workspace():
    """A fresh ``(ws15, ws3, wsf)`` for :func:`step_core`; ``wsf`` is flat (its rows at constant
    offsets in one buffer, which lets the compiler vectorise the INS covariance prediction)."""
    return np.zeros((2, 15, 15)), np.zeros((N_W3, 3, 3)), np.zeros(N_WF)


# Ad = diag(1, 1, ca, 1, cg) (blocks of 3: p, v, b_acc, theta, b_gyro) plus general 3x3 blocks G[g]:
# INS (eq. (38)): G0 (p,v), G1 (p,ba), G2 (p,th), G3 (v,ba), G4 (v,th), G5 (v,bg), G6 (th,th) - I,
# G7 (th,bg); dead reckoning: G0 (p,v), G1 (p,th), G2 (p,bg), G3 (th,th) - I, G4 (th,bg).
PATTERN_INS, PATTERN_DR = 0, 1

# The kernels below allow fused multiply-add ("contract") and ignore the sign of zero, but not
# reassociation: with full fastmath a cold compile and a load from numba's cache gave results
# 1e-15 apart, and a Monte Carlo on Dask workers no longer equalled the serial one bit for bit.
_FM = {"contract", "nsz"}


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _rows3(W, xo, oo, row, G, ga, ka, gb, kb, gc, kc):
    """Rows of block ``row`` of ``out = Ad X`` on the flat workspace ``W`` (``X`` at offset ``xo``,
    ``out`` at ``oo``, rows of ``WF_ROW``): ``X_row + G[ga] X_ka + G[gb] X_kb + G[gc] X_kc`` (``k*``:
    column blocks), each output row in one pass."""
    n = WF_ROW
    for r in range(3):
        a0, a1, a2 = G[ga, r, 0], G[ga, r, 1], G[ga, r, 2]
        b0, b1, b2 = G[gb, r, 0], G[gb, r, 1], G[gb, r, 2]
        c0, c1, c2 = G[gc, r, 0], G[gc, r, 1], G[gc, r, 2]
        o = oo + (3 * row + r) * n
        x = xo + (3 * row + r) * n
        xa, xb, xc = xo + 3 * ka * n, xo + 3 * kb * n, xo + 3 * kc * n
        for j in range(n):
            W[o + j] = (W[x + j] + a0 * W[xa + j] + a1 * W[xa + n + j] + a2 * W[xa + 2 * n + j]
                        + b0 * W[xb + j] + b1 * W[xb + n + j] + b2 * W[xb + 2 * n + j]
                        + c0 * W[xc + j] + c1 * W[xc + n + j] + c2 * W[xc + 2 * n + j])


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _rows2(W, xo, oo, row, G, ga, ka, gb, kb):
    """:func:`_rows3` with two general blocks."""
    n = WF_ROW
    for r in range(3):
        a0, a1, a2 = G[ga, r, 0], G[ga, r, 1], G[ga, r, 2]
        b0, b1, b2 = G[gb, r, 0], G[gb, r, 1], G[gb, r, 2]
        o = oo + (3 * row + r) * n
        x = xo + (3 * row + r) * n
        xa, xb = xo + 3 * ka * n, xo + 3 * kb * n
        for j in range(n):
            W[o + j] = (W[x + j] + a0 * W[xa + j] + a1 * W[xa + n + j] + a2 * W[xa + 2 * n + j]
                        + b0 * W[xb + j] + b1 * W[xb + n + j] + b2 * W[xb + 2 * n + j])


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _rows_scaled(W, xo, oo, row, c):
    """Rows of block ``row``: ``out = c X_row`` (a diagonal block of ``Ad``, nothing else in its row)."""
    n = WF_ROW
    for i in range(3 * row * n, (3 * row + 3) * n):
        W[oo + i] = c * W[xo + i]


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _ins_left(G, ca, cg, W, xo, oo):
    """``out = Ad X`` for the INS pattern (see ``PATTERN_INS``). Rows at constant offsets in one
    buffer let the compiler prove they do not overlap, so the loops vectorise."""
    _rows3(W, xo, oo, 0, G, 0, 1, 1, 2, 2, 3)  # p: X_p + G0 X_v + G1 X_ba + G2 X_th
    _rows3(W, xo, oo, 1, G, 3, 2, 4, 3, 5, 4)  # v: X_v + G3 X_ba + G4 X_th + G5 X_bg
    _rows_scaled(W, xo, oo, 2, ca)  # ba
    _rows2(W, xo, oo, 3, G, 6, 3, 7, 4)  # th: X_th + G6 X_th + G7 X_bg
    _rows_scaled(W, xo, oo, 4, cg)  # bg


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _dr_left(G, ca, cg, W, xo, oo):
    """:func:`_ins_left` for the dead-reckoning pattern (``PATTERN_DR``)."""
    _rows3(W, xo, oo, 0, G, 0, 1, 1, 3, 2, 4)  # p: X_p + G0 X_v + G1 X_th + G2 X_bg
    _rows_scaled(W, xo, oo, 1, 1.0)  # v: the held body velocity, unchanged
    _rows_scaled(W, xo, oo, 2, ca)  # ba
    _rows2(W, xo, oo, 3, G, 3, 3, 4, 4)  # th: X_th + G3 X_th + G4 X_bg
    _rows_scaled(W, xo, oo, 4, cg)  # bg


@njit(cache=True, error_model="numpy")
def _ad_left(G, ca, cg, W, xo, oo, pattern):
    """``out = Ad X`` for the step's sparsity pattern."""
    if pattern == PATTERN_INS:
        _ins_left(G, ca, cg, W, xo, oo)
    else:
        _dr_left(G, ca, cg, W, xo, oo)


@njit(cache=True, error_model="numpy")
def _propagate_cov(P, G, ca, cg, W, pattern):
    """``P <- Ad P Ad'`` (P symmetric) through the flat workspace ``W``: P copied in (pad column
    zero), ``M = Ad P``, ``N = M'``, ``Ad N``, whose upper triangle is copied back to both
    triangles of P (exactly symmetric)."""
    n = WF_ROW
    for i in range(15):
        for j in range(15):
            W[WF_X + i * n + j] = P[i, j]
        W[WF_X + i * n + 15] = 0.0
    _ad_left(G, ca, cg, W, WF_X, WF_M, pattern)
    for i in range(15):
        for j in range(15):
            W[WF_N + i * n + j] = W[WF_M + j * n + i]
        W[WF_N + i * n + 15] = 0.0
    _ad_left(G, ca, cg, W, WF_N, WF_X, pattern)
    for i in range(15):
        for j in range(i, 15):
            a = W[WF_X + i * n + j]
            P[i, j] = a
            P[j, i] = a


@njit(cache=True, error_model="numpy")
def _decay(h, tau):
    """Diagonal of ``I + hA + (hA)^2/2`` for a first-order Gauss-Markov bias, ``A = -1/tau``."""
    return 1.0 - h / tau + 0.5 * h * h / (tau * tau)


@njit(cache=True, error_model="numpy")
def _symmetrize(P):
    for i in range(15):
        for j in range(i + 1, 15):
            a = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = a
            P[j, i] = a


@njit(cache=True, error_model="numpy")
def _repair(P, st, L):
    """Keep P symmetric positive definite: clip negative eigenvalues, count the repair.
    ``L``: 15x15 workspace for the Cholesky test."""
    _symmetrize(P)
    ok = True
    for i in range(15):
        if not (P[i, i] > 0.0) or not math.isfinite(P[i, i]):
            ok = False
    if ok:
        ok = cholesky_into(P, 0, 15, L)  # a cheap test of positive definiteness
    if not ok:
        w, V = np.linalg.eigh(P)
        floor = 1e-12 * max(1.0, np.max(np.abs(w)))
        for i in range(15):
            if not (w[i] > floor):
                w[i] = floor
        P[:, :] = (V * w) @ V.T
        _symmetrize(P)
        st[S_N_REPAIRS] += 1.0


@njit(cache=True, error_model="numpy")
def _ins_predict(x, P, blk, fw, h, Qc, q_scale, cfg, ws3, wsf):
    """Covariance prediction with ``Ad = I + hA + (hA)^2/2`` (eqs. (38), (40)) and the INS
    propagation (eqs. (29)-(33)), from the prior-state blocks ``blk`` and sample ``fw``.

    The nonzero blocks of A: (p,v) = I, (v,ba) = -R, (v,th) = -R S(f), (ba,ba) = -I/Ta,
    (th,th) = -S(w), (th,bg) = -I, (bg,bg) = -I/Tg; of A^2: (p,ba) = -R, (p,th) = -R S(f),
    (v,ba) = R/Ta, (v,th) = R S(f) S(w), (v,bg) = R S(f), (ba,ba) = I/Ta^2, (th,th) = S(w)^2,
    (th,bg) = S(w) + I/Tg, (bg,bg) = I/Tg^2.
    """
    R, RSf, RSfSw, Sw, Sw2 = blk[INS_R], blk[INS_RSF], blk[INS_RSFSW], blk[INS_SW], blk[INS_SW2]
    G = ws3[W3_G:W3_G + W3_NG]
    hh = 0.5 * h * h
    t_acc, t_gyro = cfg[C_T_ACC], cfg[C_T_GYRO]
    for i in range(3):
        for j in range(3):
            G[0, i, j] = h if i == j else 0.0  # (p, v)
            G[1, i, j] = -hh * R[i, j]  # (p, ba)
            G[2, i, j] = -hh * RSf[i, j]  # (p, th)
            G[3, i, j] = -h * R[i, j] + hh * R[i, j] / t_acc  # (v, ba)
            G[4, i, j] = -h * RSf[i, j] + hh * RSfSw[i, j]  # (v, th)
            G[5, i, j] = hh * RSf[i, j]  # (v, bg)
            G[6, i, j] = -h * Sw[i, j] + hh * Sw2[i, j]  # (th, th) minus I
            G[7, i, j] = hh * Sw[i, j] + ((-h + hh / t_gyro) if i == j else 0.0)  # (th, bg)
    _propagate_cov(P, G, _decay(h, t_acc), _decay(h, t_gyro), wsf, PATTERN_INS)
    _noise(P, R, Qc, q_scale, h, True, cfg[C_Q_DIAG] == 1.0)
    ins_mechanise_into(x, R, fw[0], fw[1], h, cfg[C_G])


@njit(cache=True, error_model="numpy")
def _dvl_calibration_noise(P, R, vn0, vn1, vn2, st, h, cfg):
    """The position's share of the DVL's unestimated calibration (``[dvl] scale_sigma`` ``s``,
    ``misalignment_sigma_deg`` ``m``): constant errors of the body velocity, ``db = diag(v_b) ds
    - S(v_b) dphi``, integrate to the position error ``D ds - M dphi`` (less what absolute aids
    measured of it, :func:`_consider_update`), with ``D = int R diag(v_b) dt`` and ``M = int R S(v_b) dt`` along the path actually
    travelled (kept in ``st``). Its covariance ``s^2 D D' + m^2 M M'`` is added as it grows (a
    consider term: its correlation with the other states is not carried). Along a straight line
    this is ``T^2 R C_b R'``; where the vehicle turns, the errors of the legs partly cancel, as
    they do in truth. ``vn*``: the NED velocity. Allocates nothing (it runs every IMU sample)."""
    if st[S_HAVE_DVL] != 1.0 or (cfg[C_DVL_SCALE_VAR] == 0.0 and cfg[C_DVL_MIS_VAR] == 0.0):
        return
    sv, mv = cfg[C_DVL_SCALE_VAR], cfg[C_DVL_MIS_VAR]
    b0 = R[0, 0] * vn0 + R[1, 0] * vn1 + R[2, 0] * vn2  # v_b = R' v_n
    b1 = R[0, 1] * vn0 + R[1, 1] * vn1 + R[2, 1] * vn2
    b2 = R[0, 2] * vn0 + R[1, 2] * vn1 + R[2, 2] * vn2
    # A = R diag(v_b), B = R S(v_b) (S(v) = [[0, -v2, v1], [v2, 0, -v0], [-v1, v0, 0]]), row by row
    a00, a01, a02 = R[0, 0] * b0, R[0, 1] * b1, R[0, 2] * b2
    a10, a11, a12 = R[1, 0] * b0, R[1, 1] * b1, R[1, 2] * b2
    a20, a21, a22 = R[2, 0] * b0, R[2, 1] * b1, R[2, 2] * b2
    for i in range(3):
        for j in range(i, 3):
            ai0 = a00 if i == 0 else (a10 if i == 1 else a20)
            ai1 = a01 if i == 0 else (a11 if i == 1 else a21)
            ai2 = a02 if i == 0 else (a12 if i == 1 else a22)
            aj0 = a00 if j == 0 else (a10 if j == 1 else a20)
            aj1 = a01 if j == 0 else (a11 if j == 1 else a21)
            aj2 = a02 if j == 0 else (a12 if j == 1 else a22)
            ci0, ci1, ci2 = R[i, 1] * b2 - R[i, 2] * b1, R[i, 2] * b0 - R[i, 0] * b2, R[i, 0] * b1 - R[i, 1] * b0
            cj0, cj1, cj2 = R[j, 1] * b2 - R[j, 2] * b1, R[j, 2] * b0 - R[j, 0] * b2, R[j, 0] * b1 - R[j, 1] * b0
            di, dj, mi, mj = S_CAL_D + 3 * i, S_CAL_D + 3 * j, S_CAL_M + 3 * i, S_CAL_M + 3 * j
            # (D + hA)(D + hA)' - D D' = h (A D' + D A') + h^2 A A', and so for M with B
            ad = ai0 * st[dj] + ai1 * st[dj + 1] + ai2 * st[dj + 2] + st[di] * aj0 + st[di + 1] * aj1 + st[di + 2] * aj2
            aa = ai0 * aj0 + ai1 * aj1 + ai2 * aj2
            cm = ci0 * st[mj] + ci1 * st[mj + 1] + ci2 * st[mj + 2] + st[mi] * cj0 + st[mi + 1] * cj1 + st[mi + 2] * cj2
            cc = ci0 * cj0 + ci1 * cj1 + ci2 * cj2
            inc = sv * (h * ad + h * h * aa) + mv * (h * cm + h * h * cc)
            P[i, j] += inc
            if j != i:
                P[j, i] += inc
    for i in range(3):
        ai0 = a00 if i == 0 else (a10 if i == 1 else a20)
        ai1 = a01 if i == 0 else (a11 if i == 1 else a21)
        ai2 = a02 if i == 0 else (a12 if i == 1 else a22)
        st[S_CAL_D + 3 * i] += h * ai0
        st[S_CAL_D + 3 * i + 1] += h * ai1
        st[S_CAL_D + 3 * i + 2] += h * ai2
        st[S_CAL_M + 3 * i] += h * (R[i, 1] * b2 - R[i, 2] * b1)
        st[S_CAL_M + 3 * i + 1] += h * (R[i, 2] * b0 - R[i, 0] * b2)
        st[S_CAL_M + 3 * i + 2] += h * (R[i, 0] * b1 - R[i, 1] * b0)


@njit(cache=True, error_model="numpy")
def calibration_growth(out, k, c0, R, x, st, cfg):
    """``out[k, c0:c0 + 3]``: the horizontal ``n-n, n-e, e-e`` of ``s^2 (A D' + D A') + m^2 (B M'
    + M B')`` at the state's NED velocity (:func:`_dvl_calibration_noise`): the rate at which the
    consider term grows now beyond its ``T^2`` part (:func:`vanav.integrity.trust_time`)."""
    sv, mv = cfg[C_DVL_SCALE_VAR], cfg[C_DVL_MIS_VAR]
    b0 = R[0, 0] * x[3] + R[1, 0] * x[4] + R[2, 0] * x[5]
    b1 = R[0, 1] * x[3] + R[1, 1] * x[4] + R[2, 1] * x[5]
    b2 = R[0, 2] * x[3] + R[1, 2] * x[4] + R[2, 2] * x[5]
    c = c0
    for i in range(2):
        for j in range(i, 2):
            acc = sv * (R[i, 0] * b0 * st[S_CAL_D + 3 * j] + R[i, 1] * b1 * st[S_CAL_D + 3 * j + 1]
                        + R[i, 2] * b2 * st[S_CAL_D + 3 * j + 2] + st[S_CAL_D + 3 * i] * R[j, 0] * b0
                        + st[S_CAL_D + 3 * i + 1] * R[j, 1] * b1 + st[S_CAL_D + 3 * i + 2] * R[j, 2] * b2)
            ci0, ci1, ci2 = R[i, 1] * b2 - R[i, 2] * b1, R[i, 2] * b0 - R[i, 0] * b2, R[i, 0] * b1 - R[i, 1] * b0
            cj0, cj1, cj2 = R[j, 1] * b2 - R[j, 2] * b1, R[j, 2] * b0 - R[j, 0] * b2, R[j, 0] * b1 - R[j, 1] * b0
            acc += mv * (ci0 * st[S_CAL_M + 3 * j] + ci1 * st[S_CAL_M + 3 * j + 1] + ci2 * st[S_CAL_M + 3 * j + 2]
                         + st[S_CAL_M + 3 * i] * cj0 + st[S_CAL_M + 3 * i + 1] * cj1 + st[S_CAL_M + 3 * i + 2] * cj2)
            out[k, c] = acc
            c += 1


@njit(cache=True)
def _consider_update(st, base, row_stride, ncols, Kt, H):
    """A consider parameter's position sensitivity (a 3 x ``ncols`` matrix in ``st``, element
    ``(i, k)`` at ``base + i * row_stride + k``) through an update: the position error it left is
    ``(I - K H)`` of it afterwards (Schmidt), so that a tag or fix that measures the position well
    takes it all out and a weak one, as a far bundle pose, little."""
    m = H.shape[0]
    for k in range(ncols):
        c0, c1, c2 = st[base + k], st[base + row_stride + k], st[base + 2 * row_stride + k]
        if c0 == 0.0 and c1 == 0.0 and c2 == 0.0:
            continue
        d0 = d1 = d2 = 0.0
        for a in range(m):
            hc = H[a, 0] * c0 + H[a, 1] * c1 + H[a, 2] * c2
            d0 += Kt[a, 0] * hc
            d1 += Kt[a, 1] * hc
            d2 += Kt[a, 2] * hc
        st[base + k] = c0 - d0
        st[base + row_stride + k] = c1 - d1
        st[base + 2 * row_stride + k] = c2 - d2


@njit(cache=True, error_model="numpy")
def _lag_consider(P, st, a, b):
    """The hold's lag as a consider term of the position: ``P += (L + a)(L + a)' - (L + b)(L + b)'``
    with ``L`` the lags no ping made good, less what absolute aids measured of them (``S_LAG_SUM``)."""
    for i in range(3):
        for j in range(3):
            Li, Lj = st[S_LAG_SUM + i], st[S_LAG_SUM + j]
            P[i, j] += (Li + a[i]) * (Lj + a[j]) - (Li + b[i]) * (Lj + b[j])


@njit(cache=True, error_model="numpy")
def _dr_predict(x, P, blk, fw, vhold, st, h, Qc, q_scale, cfg, ws3, wsf):
    """DVL dead reckoning (Algorithm 2, lines 24-26) and, in vanav's default, its covariance.

    ``p <- p + h R(q) v_hold``, ``v <- R(q) v_hold``, ``q`` by the gyro. Error model
    (velocity slot = error of the held body velocity ``dvb``)::

        dp' = R dvb - R S(v_hold) dtheta,   dvb' = w_hold (PSD dr_accel_psd),
        dtheta' = -S(w_ins) dtheta - db_g - n_g,   db' = -db / T + n_b.

    So A: (p,v) = R, (p,th) = -R S(v_hold), (th,th) = -S(w), (th,bg) = -I and the bias decays;
    A^2: (p,th) = R S(v_hold) S(w), (p,bg) = R S(v_hold), (th,th) = S(w)^2, (th,bg) = S(w) + I/Tg.

    The hold's lag (``DR_PROPAGATE``): the body velocity moves on as the IMU measures it,
    ``dv_b/dt = f + R' g - w x v_b``, so by ``tau`` after a ping the held one is off by ``dv`` and
    the position by ``l = int R dv dt``. While the vehicle accelerates these lags have one sign
    from ping to ping and add up (as white noise they would not). The next ping makes the lag
    good instead (:func:`_refresh_hold`, the interval integrated by the trapezoid rule on the
    two pings). Once a gap outlasts :data:`LAG_GRACE_S` its lag is carried in the position
    covariance as a consider term, ``(L + l)(L + l)'`` with ``L`` the lags no ping made good since
    the last absolute aid (:func:`_lag_consider`): the estimate has that error until a ping makes
    it good (then the term goes) or, for pings more than :data:`TRAPEZOID_MAX_GAP_S` apart, for
    good. The IMU's ``dv`` bounds, it never moves the position: over a gap its tilt and bias
    errors would add up from ping to ping just the same.
    ``dr_accel_psd`` is a random walk of the held velocity beyond that.

    Constant acceleration: ``v_hold <- v_hold + h a`` while ``tau`` (the time since the ping) is
    within :data:`CA_HORIZON_S`, and the velocity slot grows by ``var(a) ((tau + h)^2 - tau^2)``:
    the extrapolation's error ``da tau`` (``var(a)``: two pings' noise over their spacing squared,
    times the smoothing's ``alpha / (2 - alpha)``).
    """
    R, Sw, Sw2 = blk[INS_R], blk[INS_SW], blk[INS_SW2]
    if cfg[C_DR_MODE] == DR_PROPAGATE or cfg[C_DR_MODE] == DR_CONST_ACCEL:
        G = ws3[W3_G:W3_G + W3_NG]
        RSv = ws3[W3_TMP]
        for i in range(3):  # R S(v_hold), column by column
            RSv[i, 0] = R[i, 1] * vhold[2] - R[i, 2] * vhold[1]
            RSv[i, 1] = R[i, 2] * vhold[0] - R[i, 0] * vhold[2]
            RSv[i, 2] = R[i, 0] * vhold[1] - R[i, 1] * vhold[0]
        hh = 0.5 * h * h
        t_gyro = cfg[C_T_GYRO]
        for i in range(3):
            for j in range(3):
                rsvsw = RSv[i, 0] * Sw[0, j] + RSv[i, 1] * Sw[1, j] + RSv[i, 2] * Sw[2, j]
                G[0, i, j] = h * R[i, j]  # (p, v)
                G[1, i, j] = -h * RSv[i, j] + hh * rsvsw  # (p, th)
                G[2, i, j] = hh * RSv[i, j]  # (p, bg)
                G[3, i, j] = -h * Sw[i, j] + hh * Sw2[i, j]  # (th, th) minus I
                G[4, i, j] = hh * Sw[i, j] + ((-h + hh / t_gyro) if i == j else 0.0)  # (th, bg)
        _propagate_cov(P, G, _decay(h, cfg[C_T_ACC]), _decay(h, t_gyro), wsf, PATTERN_DR)
        _noise(P, R, Qc, q_scale, h, False, cfg[C_Q_DIAG] == 1.0)
        f, w, g = fw[0], fw[1], cfg[C_G]
        for i in range(3):
            P[3 + i, 3 + i] += cfg[C_DR_ACCEL_PSD] * h
        if cfg[C_DR_MODE] == DR_PROPAGATE:
            dvm = ws3[W3_LAG, 0]  # the mean dv over the step
            for i in range(3):
                j, k = (i + 1) % 3, (i + 2) % 3
                dv = st[S_HOLD_DV + i]
                dv_next = dv + h * (f[i] + g * R[2, i] - (w[j] * vhold[k] - w[k] * vhold[j]))
                dvm[i] = 0.5 * (dv + dv_next)
                st[S_HOLD_DV + i] = dv_next
            lo = ws3[W3_LAG, 1]
            for i in range(3):
                lo[i] = st[S_HOLD_LAG + i] if st[S_TAU] > LAG_GRACE_S else 0.0
                st[S_HOLD_LAG + i] += h * (R[i, 0] * dvm[0] + R[i, 1] * dvm[1] + R[i, 2] * dvm[2])
            if st[S_TAU] + h > LAG_GRACE_S:  # a long gap: its lag is an error until a ping makes it good
                _lag_consider(P, st, st[S_HOLD_LAG:S_HOLD_LAG + 3], lo)
    for i in range(3):
        x[i] += h * (R[i, 0] * vhold[0] + R[i, 1] * vhold[1] + R[i, 2] * vhold[2])
    if cfg[C_DR_MODE] == DR_CONST_ACCEL and st[S_TAU] + h <= CA_HORIZON_S:
        tau = st[S_TAU]
        for i in range(3):
            vhold[i] += h * vhold[3 + i]
            P[3 + i, 3 + i] += vhold[9 + i] * ((tau + h) ** 2 - tau * tau)
    st[S_TAU] += h
    w = fw[1]
    quat_retract_into(x, w[0] * h, w[1] * h, w[2] * h)
    Rn = ws3[W3_TMP]
    quat_to_rot_into(x[9:13], Rn)
    for i in range(3):
        x[3 + i] = Rn[i, 0] * vhold[0] + Rn[i, 1] * vhold[1] + Rn[i, 2] * vhold[2]


@njit(cache=True, error_model="numpy")
def _dr_to_ins(P, R, vhold):
    """Map the velocity slot from ``dvb`` to the NED error ``dv_n = R dvb - R S(v_hold) dtheta``."""
    T = np.eye(15)
    T[3:6, 3:6] = R
    T[3:6, 9:12] = -R @ skew(vhold[0:3])
    P[:, :] = (T @ P) @ np.ascontiguousarray(T.T)


@njit(cache=True, error_model="numpy")
def _rotate_cov(Rd, C):
    """``Rd C Rd'`` for 3x3 matrices (the DVL-frame noise in the body frame)."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for a in range(3):
                for b in range(3):
                    acc += Rd[i, a] * C[a, b] * Rd[j, b]
            out[i, j] = acc
    return out


@njit(cache=True, error_model="numpy")
def _set_hold_block(P, Rv):
    for i in range(15):
        for j in range(3):
            P[3 + j, i] = 0.0
            P[i, 3 + j] = 0.0
    P[3:6, 3:6] = Rv


@njit(cache=True, error_model="numpy")
def velocity_cov_ned(P, x, vhold, mode):
    """3x3 covariance of the NED velocity error (mapping the dead-reckoning slot when needed)."""
    if mode == 0:
        return P[3:6, 3:6].copy()
    # dv_n = R dvb - R S(v_hold) dtheta: T = [R, -R S(v_hold)] on the (dvb, dtheta) columns
    R = quat_to_rot(x[9:13])
    RS = mm3(R, skew(vhold[0:3]))
    T = np.empty((3, 6))
    for i in range(3):
        for j in range(3):
            T[i, j] = R[i, j]
            T[i, 3 + j] = -RS[i, j]
    TP = np.zeros((3, 6))  # T P_sub, P_sub = P[(3:6, 9:12), (3:6, 9:12)]
    for i in range(3):
        for a in range(6):
            ka = 3 + a if a < 3 else 6 + a
            for b in range(6):
                kb = 3 + b if b < 3 else 6 + b
                TP[i, b] += T[i, a] * P[ka, kb]
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for b in range(6):
                out[i, j] += TP[i, b] * T[j, b]
    return out


@njit(cache=True, error_model="numpy")
def _nis_small(S, r, o, d):
    """``r' S^-1 r`` over the block ``o:o+d`` (d <= 3) by a small Cholesky; inf if not PD."""
    L = np.zeros((3, 3))
    if not cholesky_into(S, o, d, L):
        return np.inf
    nis = 0.0
    y = np.zeros(3)
    for i in range(d):
        acc = r[o + i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
        nis += y[i] * y[i]
    return nis


# The stacked update in loops over the rows of ``H P`` (m x 15, contiguous): for m <= ~10 rows a
# BLAS or LAPACK call costs more than the work, and row-wise loops vectorise.
@njit(cache=True, error_model="numpy", fastmath=_FM)
def _hp(H, P, HP):
    """``HP = H P`` (``H`` mostly zeros: the zero entries are skipped)."""
    for a in range(H.shape[0]):
        for j in range(15):
            HP[a, j] = 0.0
        for k in range(15):
            c = H[a, k]
            if c != 0.0:
                for j in range(15):
                    HP[a, j] += c * P[k, j]


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _innovation_cov(HP, H, R, S):
    """``S = (H P) H' + R``."""
    m = H.shape[0]
    for a in range(m):
        for b in range(m):
            acc = R[a, b]
            for k in range(15):
                acc += HP[a, k] * H[b, k]
            S[a, b] = acc


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _gain_t(HP, S):
    """``K' = S^-1 (H P)`` (m x 15; ``K = P H' S^-1``) by a Cholesky factorisation of the symmetric
    ``S``, all 15 right-hand sides at once; LU when ``S`` is not positive definite."""
    m = S.shape[0]
    L = np.zeros((m, m))
    if not cholesky_into(S, 0, m, L):
        return np.linalg.solve(S, HP)
    Kt = HP.copy()
    for i in range(m):  # L Y = HP
        for k in range(i):
            c = L[i, k]
            for j in range(15):
                Kt[i, j] -= c * Kt[k, j]
        c = 1.0 / L[i, i]
        for j in range(15):
            Kt[i, j] *= c
    for i in range(m - 1, -1, -1):  # L' K' = Y
        for k in range(i + 1, m):
            c = L[k, i]
            for j in range(15):
                Kt[i, j] -= c * Kt[k, j]
        c = 1.0 / L[i, i]
        for j in range(15):
            Kt[i, j] *= c
    return Kt


@njit(cache=True, error_model="numpy", fastmath=_FM)
def _joseph(P, Kt, H, Rm, HP, T):
    """Joseph form ``P <- (I - K H) P (I - K H)' + K R K'``, its products grouped so that the cost is
    ``O(n^2 m)`` rather than ``O(n^3)``: ``T = (I - K H) P = P - K (H P)``, then
    ``T (I - K H)' = T - (T H') K'``. The upper triangle is formed, then mirrored.
    ``Kt = K'`` and ``HP = H P`` (m x 15); ``T``: 15x15 workspace."""
    m = Kt.shape[0]
    for i in range(15):  # T = P - K (H P)
        for j in range(15):
            T[i, j] = P[i, j]
        for a in range(m):
            c = Kt[a, i]
            for j in range(15):
                T[i, j] -= c * HP[a, j]
    u = np.empty(m)
    for i in range(15):  # u = row i of T H' - K R, then P[i, j >= i] = T[i, j] - u . K'[:, j]
        for a in range(m):
            acc = 0.0
            for k in range(15):
                acc += T[i, k] * H[a, k]
            for b in range(m):
                acc -= Kt[b, i] * Rm[b, a]
            u[a] = acc
        for a in range(m):
            c = u[a]
            for j in range(i, 15):
                T[i, j] -= c * Kt[a, j]
    for i in range(15):
        for j in range(i, 15):
            P[i, j] = T[i, j]
            P[j, i] = T[i, j]


@njit(cache=True, error_model="numpy")
def step_core(x, P, P0, vhold, st, t, f, w, h, Qc, cfg,
              ev_typ, ev_z, ev_R, ev_lever, ev_Rd, ev_flag, ev_abs, ev_gate, j0, j1, ev_nis, ev_status,
              x_post, P_post, ws15, ws3, wsf):
    """One pass of Algorithm 2 at time ``t`` with the IMU sample ``(f, w)`` (body frame), then
    propagation over ``h`` to the next sample: :func:`update_core`, the posterior at ``t``
    copied to ``x_post`` / ``P_post``, then :func:`predict_core`; ``x`` / ``P`` end as the
    prediction at ``t + h``.
    """
    update_core(x, P, P0, vhold, st, t, f, w, cfg, ev_typ, ev_z, ev_R, ev_lever, ev_Rd, ev_flag, ev_abs, ev_gate,
                j0, j1, ev_nis, ev_status, ws15, ws3, wsf)
    x_post[:] = x
    P_post[:, :] = P
    predict_core(x, P, vhold, st, h, Qc, cfg, ws3, wsf)


@njit(cache=True, error_model="numpy")
def predict_core(x, P, vhold, st, h, Qc, cfg, ws3, wsf):
    """The prediction over ``h`` after :func:`update_core` (from the prior-state blocks it left in
    ``ws3``): INS (eqs. (29)-(33), (38)-(40)) or, in dropout, DVL dead reckoning.

    ``Qc`` is the 12x12 process noise in the order of eq. (34)'s ``w`` (accel, accel bias,
    gyro, gyro bias): a discrete ``Qd`` used as given, or (``cfg[C_Q_IS_PSD] == 1``) a power
    spectral density, for which ``Qd = Qc / h`` makes ``Ed Qd Ed' = h E Qc E'``.
    """
    if h > 0.0:
        blk = ws3[0:INS_NBLK]
        fw = ws3[W3_FW]
        q_scale = 1.0 / h if cfg[C_Q_IS_PSD] == 1.0 else 1.0
        R = blk[INS_R]
        if st[S_MODE] == 0.0:
            _dvl_calibration_noise(P, R, x[3], x[4], x[5], st, h, cfg)
            _ins_predict(x, P, blk, fw, h, Qc, q_scale, cfg, ws3, wsf)
        else:
            if cfg[C_DR_MODE] != DR_FREEZE:  # the paper's dead reckoning freezes the covariance
                _dvl_calibration_noise(P, R, R[0, 0] * vhold[0] + R[0, 1] * vhold[1] + R[0, 2] * vhold[2],
                                       R[1, 0] * vhold[0] + R[1, 1] * vhold[1] + R[1, 2] * vhold[2],
                                       R[2, 0] * vhold[0] + R[2, 1] * vhold[1] + R[2, 2] * vhold[2], st, h, cfg)
            _dr_predict(x, P, blk, fw, vhold, st, h, Qc, q_scale, cfg, ws3, wsf)
        if cfg[C_BIAS_DECAY] == 1.0:  # the estimates follow the biases' model, as their errors do
            da, dg = _decay(h, cfg[C_T_ACC]), _decay(h, cfg[C_T_GYRO])
            for i in range(3):
                x[6 + i] *= da
                x[13 + i] *= dg


@njit(cache=True, error_model="numpy")
def prior_blocks(x, f, w, ws3):
    """The prior quantities of the step (MSS order): ``R(q)``, ``f_ins``, ``w_ins`` and the blocks
    of the transition, into ``ws3``."""
    blk = ws3[0:INS_NBLK]
    fw = ws3[W3_FW]
    for i in range(3):
        fw[0, i] = f[i] - x[6 + i]
        fw[1, i] = w[i] - x[13 + i]
    quat_to_rot_into(x[9:13], blk[INS_R])
    ins_blocks_into(blk, fw[0], fw[1])


@njit(cache=True, error_model="numpy")
def enter_dropout(st, t, cfg, any_abs, P, x, vhold):
    """Enter dead reckoning when no absolute aid came for too long, a DVL exists and the gyro
    biases are known well enough to hold the attitude by the gyro alone (their largest variance
    within ``C_DR_MAX_BG_VAR``); leave it for the DVL-aided INS (the DVL fused in the error
    state, so that attitude and biases stay observable) when that variance has grown past four
    times the limit. The mode follows sensor availability and the covariance, never sample
    counts. True when dead reckoning starts at this step."""
    bg = max(P[12, 12], max(P[13, 13], P[14, 14]))
    if (st[S_MODE] == 0.0 and cfg[C_DR_MODE] != DR_OFF and st[S_HAVE_DVL] == 1.0 and not any_abs
            and t - st[S_LAST_ABS] > cfg[C_DROPOUT_AFTER] and bg <= cfg[C_DR_MAX_BG_VAR]):
        st[S_MODE] = 1.0
        # the hold's lag starts at what the INS's body velocity has gained since the ping
        R = quat_to_rot(x[9:13])
        st[S_DR_T] = t
        for i in range(3):
            st[S_HOLD_DV + i] = R[0, i] * x[3] + R[1, i] * x[4] + R[2, i] * x[5] - vhold[i]
            st[S_HOLD_LAG + i] = 0.0
        return True
    if st[S_MODE] == 1.0 and cfg[C_DR_MODE] != DR_FREEZE and bg > 4.0 * cfg[C_DR_MAX_BG_VAR]:
        _dr_to_ins(P, quat_to_rot(x[9:13]), vhold)
        st[S_MODE] = 0.0
    return False


@njit(cache=True, error_model="numpy")
def _refresh_hold(vhold, st, cfg, t, v_new, Rb, x, P, R):
    """A ping's body-origin velocity ``v_new`` (covariance ``Rb``, body frame) becomes the held one.

    In dead reckoning (``DR_PROPAGATE``) the position first makes good the held velocity's lag
    over the interval since the last ping, ``c = R (v_new - v_hold) dt / 2`` (the trapezoid rule
    on the two pings: what a velocity that changed linearly between them added); the gap's
    consider term (:func:`_dr_predict`) goes, and the vertical lag the IMU measured beyond ``c``
    (heave between the pings) enters the covariance as its square (horizontally the IMU's lag
    carries its tilt's leak of gravity and is not used). Pings further apart than
    :data:`TRAPEZOID_MAX_GAP_S` are not interpolated: the lag the IMU measured, ``l``, joins the
    sum ``L`` of lags no ping made good, whose consider term stays."""
    dtp = t - st[S_HOLD_T]
    lag = st[S_HOLD_LAG:S_HOLD_LAG + 3]
    if st[S_MODE] == 1.0 and cfg[C_DR_MODE] == DR_PROPAGATE and st[S_HAVE_DVL] == 1.0 and dtp > 0.0:
        if dtp <= TRAPEZOID_MAX_GAP_S:
            # held since the ping, or since dead reckoning began if later (the INS integrated before)
            t0 = min(max(st[S_DR_T] - st[S_HOLD_T], 0.0), dtp)
            k = 0.5 * (dtp * dtp - t0 * t0) / dtp
            if st[S_TAU] > LAG_GRACE_S:  # the long gap's consider term goes: the lag is made good
                _lag_consider(P, st, np.zeros(3), lag)
            for i in range(3):
                c = k * (R[i, 0] * (v_new[0] - vhold[0]) + R[i, 1] * (v_new[1] - vhold[1]) + R[i, 2] * (v_new[2] - vhold[2]))
                x[i] += c
                if i == 2:  # heave the two pings do not see: the vertical lag the IMU measured beyond c
                    P[2, 2] += (lag[2] - c) ** 2
        else:
            # a lag no ping made good stays an error of the position, and adds to the earlier ones
            # with its sign: the consider term of their sum L, in P since the gap grew long
            if st[S_TAU] <= LAG_GRACE_S:  # dead reckoning began late in the gap: not yet
                _lag_consider(P, st, lag, np.zeros(3))
            for i in range(3):
                st[S_LAG_SUM + i] += lag[i]
    st[S_HOLD_LAG:S_HOLD_LAG + 3] = 0.0
    if cfg[C_DR_MODE] == DR_CONST_ACCEL:  # the acceleration: smoothed differences of the pings
        ok = st[S_HAVE_DVL] == 1.0 and 0.0 < dtp <= CA_MAX_PING_GAP_S
        for i in range(3):
            a_new = (v_new[i] - vhold[6 + i]) / dtp if ok else 0.0
            vhold[3 + i] = vhold[3 + i] + CA_SMOOTHING * (a_new - vhold[3 + i]) if ok else 0.0
            vhold[9 + i] = CA_SMOOTHING / (2.0 - CA_SMOOTHING) * 2.0 * Rb[i, i] / (dtp * dtp) if ok else 0.0
            vhold[6 + i] = v_new[i]
    vhold[0:3] = v_new
    st[S_HAVE_DVL] = 1.0
    st[S_HOLD_T] = t
    st[S_TAU] = 0.0
    st[S_HOLD_DV:S_HOLD_DV + 3] = 0.0


@njit(cache=True, error_model="numpy")
def _hold_predicted(st, vhold, P, cfg, S, v_pred):
    """In dead reckoning, what the hold predicts of the body velocity now: the held one moved on
    by the change the IMU measured since its ping (``DR_PROPAGATE``; the others hold it as it
    is) into ``v_pred``, and its covariance into ``S``: the velocity slot (the held ping's noise
    and its random walk) and gravity's leak through the tilt error over the time since."""
    prop = cfg[C_DR_MODE] == DR_PROPAGATE
    leak = cfg[C_G] * cfg[C_G] * st[S_TAU] * st[S_TAU] * (P[9, 9] + P[10, 10])
    for i in range(3):
        v_pred[i] = vhold[i] + (st[S_HOLD_DV + i] if prop else 0.0)
        for j in range(3):
            S[i, j] = P[3 + i, 3 + j] + (leak if i == j and i < 2 else 0.0)


@njit(cache=True, error_model="numpy")
def _hold_gate(ev_typ, ev_z, ev_R, ev_Rd, ev_lever, ev_gate, j0, j1, w_ins, st, vhold, P, cfg, ev_nis, ev_status):
    """The chi-square gates of the DVL in dead reckoning, where its pings drive the position
    unfused: a ping (or a beam) whose innovation against :func:`_hold_predicted` passes its
    sensor's gate is marked ``EV_GATED`` (with that NIS) and holds nothing. Only with a gate set
    (``[mekf] gates``) and a ping held already."""
    if st[S_MODE] != 1.0 or st[S_HAVE_DVL] != 1.0:
        return
    S = np.zeros((3, 3))
    v_pred = np.zeros(3)
    _hold_predicted(st, vhold, P, cfg, S, v_pred)
    for j in range(j0, j1):
        if ev_gate[j] <= 0.0:
            continue
        if ev_typ[j] == AID_DVL:
            v = dvl_body_velocity(ev_z[j], ev_Rd[j], w_ins, ev_lever[j])
            C = S + _rotate_cov(ev_Rd[j], ev_R[j])
            r = v - v_pred
            nis = r @ np.linalg.solve(C, r)
        elif ev_typ[j] == AID_BEAM:
            d = ev_Rd[j][:, 0]
            u = v_pred + cross3(w_ins, ev_lever[j])  # the DVL point's velocity
            pred = d[0] * u[0] + d[1] * u[1] + d[2] * u[2]
            var = ev_R[j][0, 0]
            for a in range(3):
                for b in range(3):
                    var += d[a] * S[a, b] * d[b]
            nis = (ev_z[j][0] - pred) ** 2 / var
        else:
            continue
        if not math.isfinite(nis) or nis > ev_gate[j]:
            ev_nis[j] = nis
            ev_status[j] = EV_GATED


@njit(cache=True, error_model="numpy")
def _beam_solution(ev_typ, ev_z, ev_R, ev_Rd, ev_lever, j0, j1, w_ins, v_out, C, ev_status):
    """The beams of an instant (``AID_BEAM``; their body-frame directions the first column of
    ``ev_Rd``): with three or more, the weighted least-squares body-origin velocity goes into
    ``v_out`` (``v_b = A^-1 sum(d z / s^2) - w x l``, ``A = sum(d d' / s^2)``) and ``A^-1``
    into ``C``. Returns the number of beams (a solution only from three and a regular ``A``);
    beams the dead-reckoning gate refused (``EV_GATED``) are left out."""
    n = 0
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    lever = np.zeros(3)
    for j in range(j0, j1):
        if ev_typ[j] == AID_BEAM and ev_status[j] != EV_GATED:
            n += 1
            wgt = 1.0 / ev_R[j][0, 0]
            for a in range(3):
                rhs[a] += ev_Rd[j][a, 0] * ev_z[j][0] * wgt
                for b in range(3):
                    A[a, b] += ev_Rd[j][a, 0] * ev_Rd[j][b, 0] * wgt
            lever[:] = ev_lever[j]
    if n < 3:
        return n
    if abs(np.linalg.det(A)) < 1e-12 * max(1.0, np.abs(A).max()) ** 3:
        return 0
    Ai = np.linalg.inv(A)
    v = Ai @ rhs
    wl = np.array([w_ins[1] * lever[2] - w_ins[2] * lever[1], w_ins[2] * lever[0] - w_ins[0] * lever[2],
                   w_ins[0] * lever[1] - w_ins[1] * lever[0]])
    for a in range(3):
        v_out[a] = v[a] - wl[a]
        for b in range(3):
            C[a, b] = Ai[a, b]
    return n


@njit(cache=True, error_model="numpy")
def update_core(x, P, P0, vhold, st, t, f, w, cfg, ev_typ, ev_z, ev_R, ev_lever, ev_Rd, ev_flag, ev_abs, ev_gate,
                j0, j1, ev_nis, ev_status, ws15, ws3, wsf):
    """Algorithm 2 at time ``t`` up to the posterior: dropout recovery, the DVL hold, the dropout
    decision, and the stacked update of the aids ``j0..j1`` (or the dead-reckoning holds).
    Leaves the prior-state blocks of the coming prediction in ``ws3`` (MSS order).
    ``ws15``, ``ws3``, ``wsf``: the workspace of :func:`workspace` (a step without aids allocates nothing).
    """
    any_abs = False
    for j in range(j0, j1):
        if ev_abs[j]:
            any_abs = True
    # -- recovery from a dropout at the first absolute measurement (Algorithm 2, line 7)
    if st[S_MODE] == 1.0 and any_abs:
        if cfg[C_RESET] == 1.0 or cfg[C_DR_MODE] == DR_FREEZE:
            P[:, :] = P0
            st[S_N_RESETS] += 1.0
        else:
            _dr_to_ins(P, quat_to_rot(x[9:13]), vhold)
        st[S_MODE] = 0.0
    prior_blocks(x, f, w, ws3)
    w_ins = ws3[W3_FW, 1]
    # -- DVL samples refresh the held body velocity, eq. (4): v_b = R_d z - (w - b_g) x l; so do
    # three or more beams of a ping some beams lost (their least-squares solution)
    _hold_gate(ev_typ, ev_z, ev_R, ev_Rd, ev_lever, ev_gate, j0, j1, w_ins, st, vhold, P, cfg, ev_nis, ev_status)
    for j in range(j0, j1):
        if ev_typ[j] == AID_DVL and ev_status[j] != EV_GATED:
            _refresh_hold(vhold, st, cfg, t, dvl_body_velocity(ev_z[j], ev_Rd[j], w_ins, ev_lever[j]),
                          _rotate_cov(ev_Rd[j], ev_R[j]), x, P, ws3[INS_R])
    v_beams, C_beams = np.zeros(3), np.zeros((3, 3))
    n_beams = _beam_solution(ev_typ, ev_z, ev_R, ev_Rd, ev_lever, j0, j1, w_ins, v_beams, C_beams, ev_status)
    if n_beams >= 3:
        _refresh_hold(vhold, st, cfg, t, v_beams, C_beams, x, P, ws3[INS_R])
    if enter_dropout(st, t, cfg, any_abs, P, x, vhold):
        for j in range(j0, j1):
            if ev_typ[j] == AID_DVL:
                _set_hold_block(P, _rotate_cov(ev_Rd[j], ev_R[j]))
        if n_beams >= 3:
            _set_hold_block(P, C_beams)
    n_ev = j1 - j0
    if st[S_MODE] == 0.0 and n_ev > 0:
        # all aids of the instant: residuals, Jacobians, noise; S of the stack computed once
        Ha = np.zeros((3 * n_ev, 15))
        ra = np.zeros(3 * n_ev)
        Ra = np.zeros((3 * n_ev, 3 * n_ev))
        off = np.zeros(n_ev + 1, dtype=np.int64)
        h_ = np.zeros(3)
        r_ = np.zeros(3)
        H_ = np.zeros((3, 15))
        z_ = np.zeros(3)
        for e in range(n_ev):
            j = j0 + e
            z_[:] = ev_z[j]
            d = eval_aid_into(ev_typ[j], x, f, w, z_, ev_lever[j], ev_Rd[j], ev_flag[j], h_, r_, H_)
            o = off[e]
            Ha[o:o + d] = H_[:d]
            ra[o:o + d] = r_[:d]
            Ra[o:o + d, o:o + d] = ev_R[j][:d, :d]
            off[e + 1] = o + d
        ma = off[n_ev]
        Ha = Ha[:ma]
        Ra = Ra[:ma, :ma]
        HPa = np.empty((ma, 15))
        _hp(Ha, P, HPa)
        Sa = np.empty((ma, ma))
        _innovation_cov(HPa, Ha, Ra, Sa)
        # per-aid NIS from the diagonal blocks of S, and the chi-square gates
        keep = np.zeros(ma, dtype=np.bool_)
        for e in range(n_ev):
            j = j0 + e
            o, d = off[e], off[e + 1] - off[e]
            nis = _nis_small(Sa, ra, o, d)
            ev_nis[j] = nis
            if not math.isfinite(nis) or (ev_gate[j] > 0.0 and nis > ev_gate[j]):  # NaN/Inf: rejected too
                ev_status[j] = EV_GATED
                continue
            ev_status[j] = EV_ACCEPTED
            keep[o:o + d] = True
            if ev_abs[j]:
                st[S_LAST_ABS] = t
        m = int(np.sum(keep))
        if m > 0:
            if m == ma:
                H, rs, Rm, HP, S = Ha, ra[:ma], Ra, HPa, Sa
            else:
                idx = np.flatnonzero(keep)
                H = Ha[idx]
                rs = ra[idx]
                Rm = Ra[idx][:, idx]
                HP = HPa[idx]
                S = Sa[idx][:, idx]
            Kt = _gain_t(HP, S)  # K' = S^-1 H P
            # the consider terms' position errors (the DVL's calibration, the hold's lag) as far as
            # the update measured them (a velocity aid measures none of it)
            _consider_update(st, S_CAL_D, 3, 3, Kt, H)
            _consider_update(st, S_CAL_M, 3, 3, Kt, H)
            _consider_update(st, S_LAG_SUM, 1, 1, Kt, H)
            dx = np.zeros(15)
            for a in range(m):
                for i in range(15):
                    dx[i] += Kt[a, i] * rs[a]
            _joseph(P, Kt, H, Rm, HP, ws15[0])
            for i in range(3):
                x[i] += dx[i]
                x[3 + i] += dx[3 + i]
                x[6 + i] += dx[6 + i]
                x[13 + i] += dx[12 + i]
            da = dx[9:12]
            n = math.sqrt(4.0 + da[0] ** 2 + da[1] ** 2 + da[2] ** 2)
            dq = np.empty(4)  # eq. (11): dq = [2, da] / sqrt(4 + da'da)
            dq[0] = 2.0 / n
            dq[1:] = da / n
            q = quat_mul(x[9:13], dq)
            x[9:13] = q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
            _repair(P, st, ws15[1])
    elif st[S_MODE] == 1.0:
        for j in range(j0, j1):
            if ev_status[j] == EV_GATED:  # refused by the dead-reckoning gate: holds nothing
                continue
            if ev_typ[j] == AID_DVL:
                ev_status[j] = EV_HOLD
                if cfg[C_DR_MODE] == DR_PROPAGATE or cfg[C_DR_MODE] == DR_CONST_ACCEL:
                    _set_hold_block(P, _rotate_cov(ev_Rd[j], ev_R[j]))
            elif ev_typ[j] == AID_BEAM and n_beams >= 3:  # fewer beams cannot hold a velocity
                ev_status[j] = EV_HOLD
        if n_beams >= 3 and (cfg[C_DR_MODE] == DR_PROPAGATE or cfg[C_DR_MODE] == DR_CONST_ACCEL):
            _set_hold_block(P, C_beams)


@njit(cache=True, error_model="numpy")
def replay_core(t, f, w, x, P, P0, vhold, st, Qc, cfg, ev_k, ev_typ, ev_z, ev_R, ev_lever, ev_Rd, ev_flag, ev_abs,
                ev_gate, ev_nis, ev_status, out_x, out_sig, out_mode, out_ppa, out_hb, max_dt, Qgap):
    """Replay every IMU sample through :func:`update_core` and :func:`predict_core` (the steps of
    :func:`step_core`); events sorted by IMU index ``ev_k``.

    Intervals above ``max_dt`` (IMU gaps) are bridged in sub-steps holding the sample, with the
    process noise ``Qgap`` (``Qc`` plus the motion the held sample does not measure).
    Records the posterior at each sample time. Returns the number of bridged gaps.
    """
    n = t.size
    j = np.int64(0)  # not the literal 0: update_core is then compiled once, for int64, as step_core calls it
    n_ev = ev_k.size
    gaps = 0
    ws15, ws3, wsf = workspace()
    for k in range(n):
        j1 = j
        while j1 < n_ev and ev_k[j1] == k:
            j1 += 1
        h = t[k + 1] - t[k] if k + 1 < n else 0.0
        nsub = 1
        if h > max_dt:
            gaps += 1
            nsub = int(math.ceil(h / max_dt))
        hs = h / nsub
        if j1 > j:
            update_core(x, P, P0, vhold, st, t[k], f[k], w[k], cfg, ev_typ, ev_z, ev_R, ev_lever, ev_Rd, ev_flag,
                        ev_abs, ev_gate, j, j1, ev_nis, ev_status, ws15, ws3, wsf)
        else:  # what update_core does without aids (its long argument list costs per call)
            prior_blocks(x, f[k], w[k], ws3)
            enter_dropout(st, t[k], cfg, False, P, x, vhold)
        mode = int(st[S_MODE])
        out_x[k] = x
        out_mode[k] = mode
        record(out_sig, out_ppa, k, x, P, vhold, mode)
        record_heading_bias(out_hb, k, t[k], x, P, st, cfg, ws3)
        Qk = Qgap if nsub > 1 else Qc
        predict_core(x, P, vhold, st, hs, Qk, cfg, ws3, wsf)
        for s in range(1, nsub):
            prior_blocks(x, f[k], w[k], ws3)
            enter_dropout(st, t[k] + s * hs, cfg, False, P, x, vhold)
            predict_core(x, P, vhold, st, hs, Qk, cfg, ws3, wsf)
        j = j1
    return gaps


@njit(cache=True, error_model="numpy")
def record_heading_bias(out_hb, k, t, x, P, st, cfg, ws3):
    """What the trust time needs beyond the 6x6 (:func:`vanav.integrity.trust_time`): with
    ``u`` the third row of ``R(q)`` (the NED heading error is ``u . dtheta``, the heading-rate
    bias ``beta = u . db_g``), ``[var(beta), cov(psi, beta), cov(p_n, beta), cov(p_e, beta),
    time since the last absolute aid, the consider term's rate (3, :func:`calibration_growth`),
    the north and east rows of ``D`` and of ``M`` (6 each, row by row: the position's
    sensitivities to the DVL's calibration errors, :func:`_dvl_calibration_noise`)]``
    (:data:`N_HB` columns)."""
    R = ws3[W3_TMP]
    quat_to_rot_into(x[9:13], R)
    u0, u1, u2 = R[2, 0], R[2, 1], R[2, 2]
    vb, cpb, cnb, ceb = 0.0, 0.0, 0.0, 0.0
    for i in range(3):
        ui = u0 if i == 0 else (u1 if i == 1 else u2)
        for j in range(3):
            uj = u0 if j == 0 else (u1 if j == 1 else u2)
            vb += ui * P[12 + i, 12 + j] * uj
            cpb += ui * P[9 + i, 12 + j] * uj
        cnb += P[0, 12 + i] * ui
        ceb += P[1, 12 + i] * ui
    out_hb[k, 0], out_hb[k, 1], out_hb[k, 2], out_hb[k, 3] = vb, cpb, cnb, ceb
    out_hb[k, 4] = t - st[S_LAST_ABS]
    calibration_growth(out_hb, k, 5, R, x, st, cfg)
    for i in range(6):
        out_hb[k, 8 + i] = st[S_CAL_D + i]
        out_hb[k, 14 + i] = st[S_CAL_M + i]


@njit(cache=True, error_model="numpy")
def record(out_sig, out_ppa, k, x, P, vhold, mode):
    """1-sigma of position, NED velocity and attitude; the pos+att 6x6 covariance block's upper
    triangle (21, row by row: :class:`vanav.trajectory.CovarianceStack`)."""
    for i in range(3):
        out_sig[k, i] = math.sqrt(max(P[i, i], 0.0))
        out_sig[k, 6 + i] = math.sqrt(max(P[9 + i, 9 + i], 0.0))
    if mode == 0:
        for i in range(3):
            out_sig[k, 3 + i] = math.sqrt(max(P[3 + i, 3 + i], 0.0))
    else:
        Pv = velocity_cov_ned(P, x, vhold, mode)
        for i in range(3):
            out_sig[k, 3 + i] = math.sqrt(max(Pv[i, i], 0.0))
    c = 0
    for a in range(6):  # the upper triangle of [dp_n, dtheta]'s 6x6, row by row
        ia = a if a < 3 else 6 + a
        for b in range(a, 6):
            out_ppa[k, c] = P[ia, b if b < 3 else 6 + b]
            c += 1
