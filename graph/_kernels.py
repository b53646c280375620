"""Compiled pieces of the factor graphs: measurement factors linearised at their true time.

A measurement at ``t`` between keyframes ``k`` (at ``t_k``) and ``k+1`` is tied to keyframe
``k`` through the IMU: the keyframe's state is propagated over the IMU samples from ``t_k`` to
``t`` exactly (the last sample only for the fraction of its interval up to ``t``) with the INS
mechanisation of the MEKF and constant biases, the shared aid kernel
:func:`vanav.models.kernels.eval_aid_into` is evaluated there, and its Jacobian is carried back to
the keyframe with the product of the per-sample transition matrices. So a DVL ping 40 ms after
a keyframe sees the motion of those 40 ms (no time-quantisation bias), and the factor is a
function of ``X(k), V(k), B(k)`` only.

Jacobians come out in GTSAM's tangent spaces, key by key: ``X`` (Pose3) ``[omega, v_body]``
with ``R <- R Exp(omega)``, ``t <- t + R v_body``; ``V`` the NED velocity; ``B``
(``imuBias.ConstantBias``) ``[acc, gyro]``. In the 15 columns: 0:6 X, 6:9 V, 9:15 B.
Columns 15:21: the DVL calibration ``C`` (``[scale s (3), misalignment mu (3)]``, a vector):
the sensed velocity is ``diag(1 + s) Exp(mu) h`` for the DVL model's ``h``.
Rows are whitened by the measurement noise and, with a Huber threshold, by the robust weight.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vanav.models.kernels import (AID_BEAM, AID_CORNERS, AID_DVL, AID_POSE, INS_NBLK, INS_R, cholesky_into,
                                  corner_rows_into, eval_aid_into, ins_blocks_into, ins_mechanise_into, pose_rows_into,
                                  quat_exp, quat_log, quat_mul, quat_to_rot, quat_to_rot_into, skew)
from vanav.models.kernels import drop_stale_caches

drop_stale_caches(__file__)  # before any of the kernels below loads from the cache

N_COLS = 21

D_MAX = 8  # the widest measurement: one tag's four corners

MAX_STEPS = 512  # IMU sub-steps from a keyframe to a measurement (the interval, with gap sub-steps)


@njit(cache=True, error_model="numpy")
def _step(x, fv, wv, h, g, blk, fw):
    """One INS step of length ``h`` with the sample ``(fv, wv)`` (biases removed, biases constant),
    in place and without allocation, by the shared mechanisation
    :func:`vanav.models.kernels.ins_mechanise_into`. ``blk`` (5x3x3) gets the blocks of this step's
    transition ``I + hA + (hA)^2/2`` (see :func:`_back_step`): ``R``, ``R S(f)``, ``R S(f) S(w)``,
    ``S(w)``, ``S(w)^2``; ``fw`` (2x3) the bias-compensated sample."""
    for i in range(3):
        fw[0, i] = fv[i] - x[6 + i]
        fw[1, i] = wv[i] - x[13 + i]
    quat_to_rot_into(x[9:13], blk[INS_R])
    ins_blocks_into(blk, fw[0], fw[1])
    ins_mechanise_into(x, blk[INS_R], fw[0], fw[1], h, g)


@njit(cache=True, error_model="numpy")
def _back_step(H, d, blk, h, out):
    """``out = H Phi`` for one step's transition (MEKF's eq. (38) with constant biases):
    columns p: ``H_p``; v: ``h H_p + H_v``; ba: ``-h^2/2 H_p R - h H_v R + H_ba``;
    th: ``-h^2/2 H_p RSf + H_v (-h RSf + h^2/2 RSfSw) + H_th (I - h Sw + h^2/2 Sw^2)``;
    bg: ``h^2/2 H_v RSf + H_th (-h I + h^2/2 Sw) + H_bg``."""
    R, RSf, RSfSw, Sw, Sw2 = blk[0], blk[1], blk[2], blk[3], blk[4]
    hh = 0.5 * h * h
    for i in range(d):
        for c in range(3):
            hp_R = H[i, 0] * R[0, c] + H[i, 1] * R[1, c] + H[i, 2] * R[2, c]
            hv_R = H[i, 3] * R[0, c] + H[i, 4] * R[1, c] + H[i, 5] * R[2, c]
            hp_RSf = H[i, 0] * RSf[0, c] + H[i, 1] * RSf[1, c] + H[i, 2] * RSf[2, c]
            hv_RSf = H[i, 3] * RSf[0, c] + H[i, 4] * RSf[1, c] + H[i, 5] * RSf[2, c]
            hv_RSfSw = H[i, 3] * RSfSw[0, c] + H[i, 4] * RSfSw[1, c] + H[i, 5] * RSfSw[2, c]
            ht_Sw = H[i, 9] * Sw[0, c] + H[i, 10] * Sw[1, c] + H[i, 11] * Sw[2, c]
            ht_Sw2 = H[i, 9] * Sw2[0, c] + H[i, 10] * Sw2[1, c] + H[i, 11] * Sw2[2, c]
            out[i, c] = H[i, c]
            out[i, 3 + c] = h * H[i, c] + H[i, 3 + c]
            out[i, 6 + c] = -hh * hp_R - h * hv_R + H[i, 6 + c]
            out[i, 9 + c] = -hh * hp_RSf - h * hv_RSf + hh * hv_RSfSw + H[i, 9 + c] - h * ht_Sw + hh * ht_Sw2
            out[i, 12 + c] = hh * hv_RSf - h * H[i, 9 + c] + hh * ht_Sw + H[i, 12 + c]


@njit(cache=True, error_model="numpy")
def propagate(x, t_imu, f, w, i0, t0, t_end, g, max_dt, blks, hs):
    """Propagate ``x`` (16, in place) from ``t0`` (in sample ``i0``'s interval) to ``t_end``.

    Stores each step's transition blocks in ``blks`` and length in ``hs`` (when ``blks`` is not
    empty) and returns ``(n_steps, j)``: ``j`` is the IMU sample active at ``t_end``
    (``n_steps = -1`` when ``blks`` is too short).
    """
    n = t_imu.size
    i = i0
    tc = t0
    steps = 0
    scratch = np.empty((INS_NBLK, 3, 3))
    fw = np.empty((2, 3))
    while i + 1 < n and t_imu[i + 1] <= tc + 1e-12:
        i += 1
    while tc < t_end - 1e-12:
        t_next = t_imu[i + 1] if i + 1 < n else math.inf
        h = min(t_next, t_end, tc + max_dt) - tc
        if blks.shape[0] > 0:
            if steps >= blks.shape[0]:
                return -1, i
            _step(x, f[i], w[i], h, g, blks[steps], fw)
            hs[steps] = h
        else:
            _step(x, f[i], w[i], h, g, scratch, fw)
        tc += h
        steps += 1
        if i + 1 < n and tc >= t_imu[i + 1] - 1e-12:
            i += 1
    return steps, i


@njit(cache=True, error_model="numpy")
def linearize(xk, kf_t, kf_i, t_imu, f, w, g, max_dt, anchor, t_meas, typ, z, Rn, lever, Rd, flag, huber,
              cal, use_cal, R_dvl, pts, cams, ext_col, cam_jl, clk, lev_col, want_jac, out_A, out_b, out_e2, out_wt,
              out_dim):
    """Whitened Jacobian ``A`` (d x 15, keyframe tangents) and residual ``b = z - h`` per measurement.

    ``xk``: keyframe states (K x 16, Algorithm 2 order); ``kf_t``/``kf_i``: their times and the IMU
    sample each lies in. ``out_e2``: squared Mahalanobis norm of the residual (before the robust
    weight), ``out_wt``: the Huber weight applied to the rows (1 inside the threshold).
    ``cal``: the DVL calibration estimate, applied to DVL measurements when ``use_cal`` (to a
    beam ``z = d . diag(1+s) M h_dvl``, ``d = R_dvl' d_b`` its direction in the DVL frame, the
    DVL's rotation ``R_dvl``).
    A tag's corners (``AID_CORNERS``, 8 rows): ``z`` the pixels, ``pts[e]`` the corner points
    (NED), ``flag`` the camera's row of ``cams`` (packed cameras); a 6-DoF pose (``AID_POSE``):
    ``z[:3]`` the position, ``Rd`` the attitude. The widths of ``z``, ``Rn``, ``out_A``, ``out_b``
    (3, or :data:`D_MAX` with those) bound the measurement's dimension.
    ``clk[e] >= 0``: the measurement's stamp is late by the clock offset ``cal[6 + clk[e]]``: it is
    evaluated at ``t_meas - offset`` (after its keyframe: the caller anchors it so), and the
    offset's column ``15 + 6 + clk[e]`` is ``dh/d offset = -dh/dt``, the prediction's rate from
    the error-state Jacobian and the state's own rates (``v``, ``R (f - b_a) + g``, ``w - b_g``).
    A camera whose ``ext_col[c] >= 0`` has its extrinsics estimated: ``cams`` holds them at ``cal``
    (``R_b^cam = Exp(phi) R0``, ``t_b^cam = t0 + dt``, ``C[ext_col[c]:+6] = [phi, dt]``) and its
    corners get the columns ``dh/dphi = -J S(R_b^cam x_b) Jl(phi)`` (``cam_jl[c]``), ``dh/ddt = J``.
    ``lev_col >= 0``: the DVL's lever arm is the measurement's plus ``C[lev_col:+3]``, whose columns
    are ``dh/dl = R_d^T S(w - b_g)`` (scaled as the calibration scales the prediction).
    ``out_A`` has ``15 + len(cal)`` columns (at least 21).
    Returns the number of measurements that could not be evaluated (left with zero rows).
    """
    W = out_b.shape[1]
    NC = out_A.shape[2]
    Mcal = quat_to_rot(quat_exp(cal[3:6]))
    Hcal = np.zeros((3, 6))
    Hc = np.zeros((D_MAX, 15))
    Hn = np.zeros((D_MAX, 15))
    dpc = np.zeros((D_MAX, 3))
    rot4 = np.zeros((4, 3))
    lv = np.zeros(3)
    Hl = np.zeros((3, 3))
    dvec = np.zeros(3)
    SJ = np.zeros((3, 3))
    h3, r3, H3, z3 = np.zeros(3), np.zeros(3), np.zeros((3, 15)), np.zeros(3)
    m = anchor.size
    blks = np.empty((MAX_STEPS if want_jac else 0, 5, 3, 3))
    hs = np.empty(MAX_STEPS)
    x = np.empty(16)
    hh = np.zeros(D_MAX)
    r = np.zeros(D_MAX)
    H = np.zeros((D_MAX, 15))
    L = np.zeros((D_MAX, D_MAX))
    zz = np.zeros(D_MAX)
    xt = np.empty(16)
    bad = 0
    steps, j = 0, 0
    Rk = np.eye(3)
    for e in range(m):
        k = anchor[e]
        # measurements of one instant (a tag pose's position and heading) share one propagation
        t_e = t_meas[e] - (cal[6 + clk[e]] if clk[e] >= 0 else 0.0)
        if e == 0 or anchor[e - 1] != k or t_meas[e - 1] != t_meas[e] or clk[e - 1] != clk[e]:
            xt[:] = xk[k]
            Rk = quat_to_rot(xk[k, 9:13])
            steps, j = propagate(xt, t_imu, f, w, kf_i[k], kf_t[k], t_e, g, max_dt, blks, hs)
        x[:] = xt
        for i in range(W):
            zz[i] = z[e, i]
        ok = True
        if typ[e] == AID_CORNERS:
            d = 8
            ok = corner_rows_into(x, pts[e], cams[flag[e]], hh, H, dpc, rot4)
            for i in range(8):
                r[i] = zz[i] - hh[i]
        elif typ[e] == AID_POSE:
            d = pose_rows_into(x, zz, Rd[e], r, H)
        else:
            is_dvl = typ[e] == AID_DVL or typ[e] == AID_BEAM
            for i in range(3):
                lv[i] = lever[e, i] + (cal[lev_col + i] if lev_col >= 0 and is_dvl else 0.0)
            d = eval_aid_into(typ[e], x, f[j], w[j], zz, lv, Rd[e], flag[e], hh, r, H)
        out_dim[e] = d
        calibrated = use_cal and (typ[e] == AID_DVL or typ[e] == AID_BEAM)
        if calibrated and typ[e] == AID_BEAM:  # the beam of the calibrated velocity, from the DVL's 3-D prediction
            eval_aid_into(AID_DVL, x, f[j], w[j], z3, lv, R_dvl, flag[e], h3, r3, H3)
            dvec[:] = 0.0  # R_dvl' d_b, and M H3 by loops (no BLAS on strided views)
            for i in range(3):
                for c in range(3):
                    dvec[i] += R_dvl[c, i] * Rd[e, c, 0]
            Mh = Mcal @ h3
            SMS = Mcal @ skew(h3.copy())
            MH = np.zeros((3, 15))
            for i in range(3):
                for c in range(15):
                    for kk in range(3):
                        MH[i, c] += Mcal[i, kk] * H3[kk, c]
            pred = 0.0
            for c in range(6):
                Hcal[0, c] = 0.0
            for c in range(15):
                H[0, c] = 0.0
            for i in range(3):
                k1 = dvec[i] * (1.0 + cal[i])
                pred += k1 * Mh[i]
                Hcal[0, i] = dvec[i] * Mh[i]
                for c in range(3):
                    Hcal[0, 3 + c] -= k1 * SMS[i, c]
                for c in range(15):
                    H[0, c] += k1 * MH[i, c]
            r[0] = zz[0] - pred
        elif calibrated:  # z = diag(1+s) M h: residual, Jacobians wrt x (scaled) and wrt C
            Mh = Mcal @ hh[:3].copy()
            SMS = Mcal @ skew(hh[:3].copy())
            for i in range(3):
                r[i] = zz[i] - (1.0 + cal[i]) * Mh[i]
                for c in range(6):
                    Hcal[i, c] = 0.0
                Hcal[i, i] = Mh[i]
                for c in range(3):
                    Hcal[i, 3 + c] = -(1.0 + cal[i]) * SMS[i, c]
            H[:3] = (np.diag(1.0 + cal[0:3]) @ Mcal) @ H[:3]
        lever_rows = lev_col >= 0 and flag[e] == 1 and (typ[e] == AID_DVL or typ[e] == AID_BEAM)
        if lever_rows:  # dh/dl = R_d^T S(w - b_g), through the calibration where it applies
            Sw = skew(w[j] - x[13:16])
            Rsrc = R_dvl if (calibrated and typ[e] == AID_BEAM) else np.ascontiguousarray(Rd[e])
            G = np.ascontiguousarray(Rsrc.T) @ Sw
            if calibrated:
                G = Mcal @ G
            for i in range(3):
                for c in range(3):
                    Hl[i, c] = 0.0
            if typ[e] == AID_BEAM and calibrated:
                for c in range(3):
                    for i in range(3):
                        Hl[0, c] += dvec[i] * (1.0 + cal[i]) * G[i, c]
            elif typ[e] == AID_BEAM:
                for c in range(3):
                    Hl[0, c] = G[0, c]
            else:
                for i in range(3):
                    for c in range(3):
                        Hl[i, c] = (1.0 + cal[i]) * G[i, c] if calibrated else G[i, c]
        if steps < 0 or not ok or d > W or not cholesky_into(Rn[e], 0, d, L):
            bad += 1
            out_dim[e] = 0  # not evaluated: no rows
            out_A[e] = 0.0
            out_b[e] = 0.0
            out_e2[e] = 0.0
            out_wt[e] = 0.0
            continue
        # whiten: L^-1 r, L^-1 H (forward substitution)
        e2 = 0.0
        for i in range(d):
            s = r[i]
            for kk in range(i):
                s -= L[i, kk] * out_b[e, kk]
            out_b[e, i] = s / L[i, i]
            e2 += out_b[e, i] ** 2
        for i in range(d, W):
            out_b[e, i] = 0.0
        out_e2[e] = e2
        wt = 1.0
        if huber[e] > 0.0 and e2 > huber[e] * huber[e]:
            wt = huber[e] / math.sqrt(e2)
        out_wt[e] = wt
        sw = math.sqrt(wt)
        for i in range(d):
            out_b[e, i] *= sw
        if not want_jac:
            continue
        # carry H back to the keyframe: H <- H Phi_{n-1} ... Phi_0 (preallocated buffers)
        for i in range(d):
            for c in range(15):
                Hc[i, c] = H[i, c]
        for s_ in range(steps - 1, -1, -1):
            _back_step(Hc, d, blks[s_], hs[s_], Hn)
            for i in range(d):
                for c in range(15):
                    Hc[i, c] = Hn[i, c]
        # error state [dp, dv, dba, dth, dbg] -> tangents [X: omega, v_body | V | B: acc, gyro]
        Ht = np.zeros((D_MAX, 15))
        for i in range(d):
            for c in range(3):
                Ht[i, c] = Hc[i, 9 + c]
                acc = 0.0
                for kk in range(3):
                    acc += Hc[i, kk] * Rk[kk, c]
                Ht[i, 3 + c] = acc
                Ht[i, 6 + c] = Hc[i, 3 + c]
                Ht[i, 9 + c] = Hc[i, 6 + c]
                Ht[i, 12 + c] = Hc[i, 12 + c]
        Ht2 = np.zeros((D_MAX, NC))
        Ht2[:, :15] = Ht
        if calibrated:
            Ht2[:3, 15:21] = Hcal
        if clk[e] >= 0:  # dh/d offset = -(H_p v + H_v a + H_th w) at the measurement's time
            Rm = quat_to_rot(x[9:13])
            acc_n = np.zeros(3)
            for i in range(3):
                for c in range(3):
                    acc_n[i] += Rm[i, c] * (f[j, c] - x[6 + c])
            acc_n[2] += g
            col = 21 + clk[e]
            for i in range(d):
                hd = 0.0
                for c in range(3):
                    hd += H[i, c] * x[3 + c] + H[i, 3 + c] * acc_n[c] + H[i, 9 + c] * (w[j, c] - x[13 + c])
                Ht2[i, col] = -hd
        if lever_rows:
            for i in range(d):
                for c in range(3):
                    Ht2[i, 15 + lev_col + c] = Hl[i, c]
        if typ[e] == AID_CORNERS and ext_col[flag[e]] >= 0:
            col = 15 + ext_col[flag[e]]
            Jl = cam_jl[flag[e]]
            for kc in range(4):
                S = skew(rot4[kc].copy())
                for a in range(3):
                    for b_ in range(3):
                        acc = 0.0
                        for q in range(3):
                            acc += S[a, q] * Jl[q, b_]
                        SJ[a, b_] = acc
                for r_ in range(2):
                    i = 2 * kc + r_
                    for b_ in range(3):
                        acc = 0.0
                        for a in range(3):
                            acc += dpc[i, a] * SJ[a, b_]
                        Ht2[i, col + b_] = -acc
                        Ht2[i, col + 3 + b_] = dpc[i, b_]
        for i in range(d):
            for c in range(NC):
                s = Ht2[i, c]
                for kk in range(i):
                    s -= L[i, kk] * out_A[e, kk, c]
                out_A[e, i, c] = s / L[i, i]
        for i in range(d):
            for c in range(NC):
                out_A[e, i, c] *= sw
        for i in range(d, W):
            out_A[e, i, :] = 0.0
    return bad


@njit(cache=True, error_model="numpy")
def robust_cost(e2, huber, dim):
    """``sum rho(e)``: ``e^2/2`` inside the Huber threshold, ``k|e| - k^2/2`` outside."""
    total = 0.0
    for e in range(e2.size):
        if dim[e] == 0:
            continue
        k = huber[e]
        if k > 0.0 and e2[e] > k * k:
            total += k * math.sqrt(e2[e]) - 0.5 * k * k
        else:
            total += 0.5 * e2[e]
    return total


@njit(cache=True, error_model="numpy")
def fill_outputs(xk, kf_t, kf_i, xk_next, blend, t_imu, f, w, g, max_dt, out_x, out_kf):
    """States at every IMU sample from ``kf_i[k]`` to the next keyframe's sample, propagated from
    keyframe ``k``; with ``blend`` the mismatch to keyframe ``k+1``'s estimate ``xk_next[k]`` is
    spread linearly over the interval (position, velocity, biases; attitude by its rotation vector),
    so that a smoothed trajectory is continuous. ``out_kf[i]``: the keyframe each row comes from."""
    K = kf_t.size
    n = t_imu.size
    empty = np.empty((0, 5, 3, 3))
    hs = np.empty(0)
    x = np.empty(16)
    for k in range(K):
        i_end = kf_i[k + 1] if k + 1 < K else n
        x[:] = xk[k]
        tc = kf_t[k]
        i0 = kf_i[k]
        start = x.copy()
        # mismatch at the next keyframe
        corr = np.zeros(15)
        if blend and k + 1 < K:
            xe = start.copy()
            propagate(xe, t_imu, f, w, i0, tc, kf_t[k + 1], g, max_dt, empty, hs)
            for c in range(9):
                corr[c] = xk_next[k, c] - xe[c]
            for c in range(3):
                corr[12 + c] = xk_next[k, 13 + c] - xe[13 + c]
            # attitude: rotation vector of q_fwd^-1 q_next
            qa = xe[9:13]
            qb = xk_next[k, 9:13]
            qc = np.array([qa[0], -qa[1], -qa[2], -qa[3]])
            corr[9:12] = quat_log(quat_mul(qc, qb))
        span = (kf_t[k + 1] - kf_t[k]) if k + 1 < K else 1.0
        for i in range(i0, i_end):
            if i > i0 or t_imu[i] > tc:
                propagate(x, t_imu, f, w, i0 if i == i0 else i - 1, tc, t_imu[i], g, max_dt, empty, hs)
                tc = t_imu[i]
            out_x[i] = x
            out_kf[i] = k
            if blend and k + 1 < K:
                a = (t_imu[i] - kf_t[k]) / span
                for c in range(9):
                    out_x[i, c] += a * corr[c]
                for c in range(3):
                    out_x[i, 13 + c] += a * corr[12 + c]
                q = quat_mul(x[9:13], quat_exp(a * corr[9:12]))
                out_x[i, 9:13] = q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
