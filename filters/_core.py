"""The compiled core of the MEKF: one pass of Algorithm 2 for one IMU sample.

Both the streaming :class:`vanav.filters.Mekf` and the batch replay loop call
:func:`step_core`, so there is one implementation of the filter. Measurements come in as
packed events (type code, z, R, lever arm, DVL rotation, flag, absolute?, gate) and are
evaluated by the shared kernel :func:`vanav.models.kernels.eval_aid`.

Ordering (Algorithm 2 leaves it open; vanav follows MSS ``ins_mekf_psi.m``, Aug. 2022):
``R(q)``, ``f_ins = f - b_acc`` and ``w_ins = w - b_gyro`` are computed from the prior state,
then the stacked update (Joseph form, Gibbs reset ``q <- q (x) dq``, normalisation), then
the covariance prediction ``P = Ad P Ad' + Ed Qd Ed'`` and the INS propagation, both with
the *prior* ``R``, ``f_ins`` and ``w_ins``.

Modes (``st[0]``): 0 = INS (accelerometer-driven, eqs. (29)-(33), covariance propagated);
1 = DVL dead reckoning (Algorithm 2 lines 24-26: position from the held DVL body velocity
rotated by the gyro-driven attitude). In dead reckoning the velocity slot of the error state
holds the error of the held body velocity ``dvb`` (see ``_dr_predict``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from vanav.models.kernels import AID_DVL, dvl_body_velocity, eval_aid, k_quat_exp, k_quat_mul, k_quat_to_rot, k_skew

# cfg indices
C_DROPOUT_AFTER, C_DR_MODE, C_RESET, C_DR_ACCEL_PSD, C_Q_IS_PSD, C_T_ACC, C_T_GYRO, C_G, C_Q_DIAG = range(9)
N_CFG = 9
# st indices
S_MODE, S_LAST_ABS, S_HAVE_DVL, S_HOLD_T, S_N_RESETS, S_N_REPAIRS = range(6)
N_ST = 6
# dead-reckoning covariance modes
DR_OFF, DR_PROPAGATE, DR_FREEZE = 0, 1, 2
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


# Block sparsity of Ad = I + hA + (hA)^2/2 (5x5 blocks of 3: p, v, b_acc, theta, b_gyro)
_PATTERN_INS = np.array([[1, 1, 1, 1, 0], [0, 1, 1, 1, 1], [0, 0, 1, 0, 0], [0, 0, 0, 1, 1], [0, 0, 0, 0, 1]], dtype=np.int64)
_PATTERN_DR = np.array([[1, 1, 0, 1, 1], [0, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 1], [0, 0, 0, 0, 1]], dtype=np.int64)


@njit(cache=True, fastmath=True)
def _block_left_multiply(Phi, pattern, X, out, upper):
    """``out = Phi X`` for a block-sparse 15x15 ``Phi`` (blocks marked in ``pattern``);
    with ``upper`` only the upper triangle ``j >= i`` of ``out`` is formed."""
    out[:, :] = 0.0
    for bi in range(5):
        for bk in range(5):
            if pattern[bi, bk] == 0:
                continue
            for r in range(3):
                i = 3 * bi + r
                j0 = i if upper else 0
                for c in range(3):
                    a = Phi[i, 3 * bk + c]
                    if a != 0.0:
                        k = 3 * bk + c
                        for j in range(j0, 15):
                            out[i, j] += a * X[k, j]


@njit(cache=True, error_model="numpy")
def _propagate(P, Phi, pattern):
    """``P <- Phi P Phi'`` as ``Phi (Phi P)'``: two block-sparse products, the second one
    for the upper triangle only (P is symmetric), then mirrored."""
    M = np.empty((15, 15))
    _block_left_multiply(Phi, pattern, P, M, False)
    MT = M.T.copy()
    _block_left_multiply(Phi, pattern, MT, P, True)
    for i in range(15):
        for j in range(i + 1, 15):
            P[j, i] = P[i, j]


@njit(cache=True, error_model="numpy")
def _phi_blocks(Phi, A, h):
    """``Phi = I + hA + (hA)^2/2`` for the block-sparse ``A`` (dense product, 15x15)."""
    hA = h * A
    Phi[:, :] = hA + 0.5 * (hA @ hA)
    for i in range(15):
        Phi[i, i] += 1.0


@njit(cache=True, error_model="numpy")
def _symmetrize(P):
    for i in range(15):
        for j in range(i + 1, 15):
            a = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = a
            P[j, i] = a


@njit(cache=True, error_model="numpy")
def _repair(P, st):
    """Keep P symmetric positive definite: clip negative eigenvalues, count the repair."""
    _symmetrize(P)
    ok = True
    for i in range(15):
        if not (P[i, i] > 0.0) or not math.isfinite(P[i, i]):
            ok = False
    if ok:
        # a cheap PD test: Cholesky
        L = np.zeros((15, 15))
        for i in range(15):
            for j in range(i + 1):
                s = P[i, j]
                for k in range(j):
                    s -= L[i, k] * L[j, k]
                if i == j:
                    if s <= 0.0:
                        ok = False
                        break
                    L[i, i] = math.sqrt(s)
                else:
                    L[i, j] = s / L[j, j]
            if not ok:
                break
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
def _mm3(A, B):
    """3x3 product without a BLAS call (small products dominate the per-sample cost)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@njit(cache=True, error_model="numpy")
def _phi_ins(Phi, R, f_ins, w_ins, h, t_acc, t_gyro):
    """``Ad = I + hA + (hA)^2/2`` of eq. (38) block by block (the nonzero blocks of A and A^2):

    A: (p,v) = I, (v,ba) = -R, (v,th) = -R S(f), (ba,ba) = -I/Ta, (th,th) = -S(w), (th,bg) = -I,
    (bg,bg) = -I/Tg. A^2: (p,ba) = -R, (p,th) = -R S(f), (v,ba) = R/Ta, (v,th) = R S(f) S(w),
    (v,bg) = R S(f), (ba,ba) = I/Ta^2, (th,th) = S(w)^2, (th,bg) = S(w) + I/Tg, (bg,bg) = I/Tg^2.
    """
    Phi[:, :] = 0.0
    Sf = k_skew(f_ins)
    Sw = k_skew(w_ins)
    RSf = _mm3(R, Sf)
    RSfSw = _mm3(RSf, Sw)
    Sw2 = _mm3(Sw, Sw)
    hh = 0.5 * h * h
    ca = 1.0 - h / t_acc + hh / (t_acc * t_acc)
    cg = 1.0 - h / t_gyro + hh / (t_gyro * t_gyro)
    for i in range(3):
        Phi[i, i] = 1.0
        Phi[i, 3 + i] = h
        Phi[3 + i, 3 + i] = 1.0
        Phi[6 + i, 6 + i] = ca
        Phi[12 + i, 12 + i] = cg
        Phi[9 + i, 9 + i] = 1.0
        Phi[9 + i, 12 + i] = -h + hh / t_gyro
        for j in range(3):
            Phi[i, 6 + j] = -hh * R[i, j]
            Phi[i, 9 + j] = -hh * RSf[i, j]
            Phi[3 + i, 6 + j] = -h * R[i, j] + hh * R[i, j] / t_acc
            Phi[3 + i, 9 + j] = -h * RSf[i, j] + hh * RSfSw[i, j]
            Phi[3 + i, 12 + j] = hh * RSf[i, j]
            Phi[9 + i, 9 + j] += -h * Sw[i, j] + hh * Sw2[i, j]
            Phi[9 + i, 12 + j] += hh * Sw[i, j]


@njit(cache=True, error_model="numpy")
def _ins_predict(x, P, R, f_ins, w_ins, h, Qc, q_scale, cfg):
    """Covariance prediction with Ad = I + hA + (hA)^2/2 (eqs. (38), (40)) and INS propagation."""
    Phi = np.empty((15, 15))
    _phi_ins(Phi, R, f_ins, w_ins, h, cfg[C_T_ACC], cfg[C_T_GYRO])
    _propagate(P, Phi, _PATTERN_INS)
    _noise(P, R, Qc, q_scale, h, True, cfg[C_Q_DIAG] == 1.0)
    # eqs. (29)-(33): exact discretisation of p, v; exponential map for q
    a = np.empty(3)
    for i in range(3):
        a[i] = R[i, 0] * f_ins[0] + R[i, 1] * f_ins[1] + R[i, 2] * f_ins[2]
    a[2] += cfg[C_G]
    for i in range(3):
        x[i] += h * x[3 + i] + 0.5 * h * h * a[i]
        x[3 + i] += h * a[i]
    q = k_quat_mul(x[9:13], k_quat_exp(w_ins * h))
    x[9:13] = q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@njit(cache=True, error_model="numpy")
def _dr_predict(x, P, R, w_ins, vhold, h, Qc, q_scale, cfg):
    """DVL dead reckoning (Algorithm 2, lines 24-26) and, in vanav's default, its covariance.

    ``p <- p + h R(q) v_hold``, ``v <- R(q) v_hold``, ``q`` by the gyro. Error model
    (velocity slot = error of the held body velocity ``dvb``)::

        dp' = R dvb - R S(v_hold) dtheta,   dvb' = w_hold (PSD dr_accel_psd),
        dtheta' = -S(w_ins) dtheta - db_g - n_g,   db' = -db / T + n_b.
    """
    if cfg[C_DR_MODE] == DR_PROPAGATE:
        A = np.zeros((15, 15))
        A[0:3, 3:6] = R
        A[0:3, 9:12] = -R @ k_skew(vhold)
        for i in range(3):
            A[6 + i, 6 + i] = -1.0 / cfg[C_T_ACC]
            A[9 + i, 12 + i] = -1.0
            A[12 + i, 12 + i] = -1.0 / cfg[C_T_GYRO]
        A[9:12, 9:12] = -k_skew(w_ins)
        Phi = np.empty((15, 15))
        _phi_blocks(Phi, A, h)
        _propagate(P, Phi, _PATTERN_DR)
        _noise(P, R, Qc, q_scale, h, False, cfg[C_Q_DIAG] == 1.0)
        for i in range(3):
            P[3 + i, 3 + i] += cfg[C_DR_ACCEL_PSD] * h
    vn = R @ vhold
    for i in range(3):
        x[i] += h * vn[i]
    q = k_quat_mul(x[9:13], k_quat_exp(w_ins * h))
    x[9:13] = q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    x[3:6] = k_quat_to_rot(x[9:13]) @ vhold


@njit(cache=True, error_model="numpy")
def _dr_to_ins(P, R, vhold):
    """Map the velocity slot from ``dvb`` to the NED error ``dv_n = R dvb - R S(v_hold) dtheta``."""
    T = np.eye(15)
    T[3:6, 3:6] = R
    T[3:6, 9:12] = -R @ k_skew(vhold)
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
    R = k_quat_to_rot(x[9:13])
    Tv = np.zeros((3, 15))
    Tv[:, 3:6] = R
    Tv[:, 9:12] = -R @ k_skew(vhold)
    return (Tv @ P) @ np.ascontiguousarray(Tv.T)


@njit(cache=True, error_model="numpy")
def _nis_small(S, r, o, d):
    """``r' S^-1 r`` over the block ``o:o+d`` (d <= 3) by a small Cholesky; inf if not PD."""
    L = np.zeros((3, 3))
    for i in range(d):
        for j in range(i + 1):
            acc = S[o + i, o + j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not acc > 0.0:
                    return np.inf
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    nis = 0.0
    y = np.zeros(3)
    for i in range(d):
        acc = r[o + i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
        nis += y[i] * y[i]
    return nis


@njit(cache=True, error_model="numpy")
def step_core(x, P, P0, vhold, st, t, f, w, h, Qc, cfg,
              ev_typ, ev_z, ev_R, ev_lever, ev_Rd, ev_flag, ev_abs, ev_gate, j0, j1, ev_nis, ev_status,
              x_post, P_post):
    """One pass of Algorithm 2 at time ``t`` with the IMU sample ``(f, w)`` (body frame), then
    propagation over ``h`` to the next sample. Events ``j0..j1`` are the aids of this instant.
    The posterior at ``t`` (after the update, before the prediction) is copied to
    ``x_post`` / ``P_post``; ``x`` / ``P`` end as the prediction at ``t + h``.

    ``Qc`` is the 12x12 process noise in the order of eq. (34)'s ``w`` (accel, accel bias,
    gyro, gyro bias): a discrete ``Qd`` used as given, or (``cfg[C_Q_IS_PSD] == 1``) a power
    spectral density, for which ``Qd = Qc / h`` makes ``Ed Qd Ed' = h E Qc E'``.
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
            _dr_to_ins(P, k_quat_to_rot(x[9:13]), vhold)
        st[S_MODE] = 0.0
    # -- prior quantities (MSS order)
    R = k_quat_to_rot(x[9:13])
    f_ins = f - x[6:9]
    w_ins = w - x[13:16]
    # -- DVL samples refresh the held body velocity, eq. (4): v_b = R_d z - (w - b_g) x l
    for j in range(j0, j1):
        if ev_typ[j] == AID_DVL:
            vhold[:] = dvl_body_velocity(ev_z[j], ev_Rd[j], w_ins, ev_lever[j])
            st[S_HAVE_DVL] = 1.0
            st[S_HOLD_T] = t
    # -- enter dead reckoning when no absolute aid came for too long and a DVL exists
    if (st[S_MODE] == 0.0 and cfg[C_DR_MODE] != DR_OFF and st[S_HAVE_DVL] == 1.0 and not any_abs
            and t - st[S_LAST_ABS] > cfg[C_DROPOUT_AFTER]):
        st[S_MODE] = 1.0
        for j in range(j0, j1):
            if ev_typ[j] == AID_DVL:
                _set_hold_block(P, _rotate_cov(ev_Rd[j], ev_R[j]))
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
            d = eval_aid(ev_typ[j], x, f, w, z_, ev_lever[j], ev_Rd[j], ev_flag[j], h_, r_, H_)
            o = off[e]
            Ha[o:o + d] = H_[:d]
            ra[o:o + d] = r_[:d]
            Ra[o:o + d, o:o + d] = ev_R[j][:d, :d]
            off[e + 1] = o + d
        ma = off[n_ev]
        Ha = np.ascontiguousarray(Ha[:ma])  # contiguous operands keep '@' on the fast BLAS path
        Ra = np.ascontiguousarray(Ra[:ma, :ma])
        PHa = P @ np.ascontiguousarray(Ha.T)
        Sa = Ha @ PHa + Ra
        # per-aid NIS from the diagonal blocks of S, and the chi-square gates
        keep = np.zeros(ma, dtype=np.bool_)
        for e in range(n_ev):
            j = j0 + e
            o, d = off[e], off[e + 1] - off[e]
            nis = _nis_small(Sa, ra, o, d)
            ev_nis[j] = nis
            if ev_gate[j] > 0.0 and nis > ev_gate[j]:
                ev_status[j] = EV_GATED
                continue
            ev_status[j] = EV_ACCEPTED
            keep[o:o + d] = True
            if ev_abs[j]:
                st[S_LAST_ABS] = t
        m = int(np.sum(keep))
        if m > 0:
            if m == ma:
                H, rs, Rm, PHt, S = Ha, ra[:ma], Ra, PHa, Sa
            else:
                idx = np.flatnonzero(keep)
                H = Ha[idx]
                rs = ra[idx]
                Rm = Ra[idx][:, idx]
                PHt = PHa[:, idx]
                S = Sa[idx][:, idx]
            K = np.ascontiguousarray(np.linalg.solve(S, np.ascontiguousarray(PHt.T)).T)  # K = P H' S^-1
            dx = K @ rs
            IKH = np.eye(15) - K @ H
            Kt = np.ascontiguousarray(K.T)
            P[:, :] = (IKH @ P) @ np.ascontiguousarray(IKH.T) + (K @ Rm) @ Kt  # Joseph form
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
            q = k_quat_mul(x[9:13], dq)
            x[9:13] = q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
            _repair(P, st)
    elif st[S_MODE] == 1.0:
        for j in range(j0, j1):
            if ev_typ[j] == AID_DVL:
                ev_status[j] = EV_HOLD
                if cfg[C_DR_MODE] == DR_PROPAGATE:
                    _set_hold_block(P, _rotate_cov(ev_Rd[j], ev_R[j]))
    x_post[:] = x
    P_post[:, :] = P
    # -- prediction to the next sample
    if h > 0.0:
        q_scale = 1.0 / h if cfg[C_Q_IS_PSD] == 1.0 else 1.0
        if st[S_MODE] == 0.0:
            _ins_predict(x, P, R, f_ins, w_ins, h, Qc, q_scale, cfg)
        else:
            _dr_predict(x, P, R, w_ins, vhold, h, Qc, q_scale, cfg)


@njit(cache=True, error_model="numpy")
def replay_core(t, f, w, x, P, P0, vhold, st, Qc, cfg, ev_k, ev_typ, ev_z, ev_R, ev_lever, ev_Rd, ev_flag, ev_abs,
                ev_gate, ev_nis, ev_status, out_x, out_sig, out_mode, out_ppa, max_dt):
    """Replay every IMU sample through :func:`step_core`; events sorted by IMU index ``ev_k``.

    Intervals above ``max_dt`` (IMU gaps) are bridged in sub-steps holding the sample.
    Records the posterior at each sample time. Returns the number of bridged gaps.
    """
    n = t.size
    j = 0
    n_ev = ev_k.size
    gaps = 0
    xp = np.empty(16)
    Pp = np.empty((15, 15))
    xs = np.empty(16)
    Ps = np.empty((15, 15))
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
        step_core(x, P, P0, vhold, st, t[k], f[k], w[k], hs, Qc, cfg, ev_typ, ev_z, ev_R, ev_lever, ev_Rd,
                  ev_flag, ev_abs, ev_gate, j, j1, ev_nis, ev_status, xp, Pp)
        mode = int(st[S_MODE])
        vh = vhold.copy()
        for s in range(1, nsub):
            step_core(x, P, P0, vhold, st, t[k] + s * hs, f[k], w[k], hs, Qc, cfg, ev_typ, ev_z, ev_R, ev_lever,
                      ev_Rd, ev_flag, ev_abs, ev_gate, j1, j1, ev_nis, ev_status, xs, Ps)
        out_x[k] = xp
        out_mode[k] = mode
        record(out_sig, out_ppa, k, xp, Pp, vh, mode)
        j = j1
    return gaps


@njit(cache=True, error_model="numpy")
def record(out_sig, out_ppa, k, x, P, vhold, mode):
    """1-sigma of position, NED velocity and attitude; the pos+att 6x6 covariance block."""
    for i in range(3):
        out_sig[k, i] = math.sqrt(max(P[i, i], 0.0))
        out_sig[k, 6 + i] = math.sqrt(max(P[9 + i, 9 + i], 0.0))
    Pv = velocity_cov_ned(P, x, vhold, mode)
    for i in range(3):
        out_sig[k, 3 + i] = math.sqrt(max(Pv[i, i], 0.0))
    for a in range(3):
        for b in range(3):
            out_ppa[k, a, b] = P[a, b]
            out_ppa[k, a, 3 + b] = P[a, 9 + b]
            out_ppa[k, 3 + a, b] = P[9 + a, b]
            out_ppa[k, 3 + a, 3 + b] = P[9 + a, 9 + b]
