"""Rotation geometry: the one place where attitude conventions live.

Convention, stated once for the whole package:

* Quaternions are **Hamilton, scalar first**, ``q = [qw, qx, qy, qz]``, and a
  quaternion ``q_b^n`` rotates body (FRD) vectors into the navigation (NED)
  frame: ``v_n = R(q) v_b`` (eq. (2) of Volden et al. 2023; Fossen's ``Rquat``).
* Euler angles are ZYX roll/pitch/yaw, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
* Small attitude errors are **body-frame (right) perturbations**:
  ``R_true = R_hat Exp(dtheta)``, ``q_true = q_hat (x) dq``. The paper's
  ``da = 2 x Gibbs vector`` of ``dq`` equals ``dtheta`` to first order.

Every function accepts a single quaternion/vector or a stack ``(..., 4)`` /
``(..., 3)`` unless its docstring says otherwise.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "NED_ENU",
    "FRD_FLU",
    "skew",
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_to_rot",
    "rot_to_quat",
    "euler_to_quat",
    "quat_to_euler",
    "euler_to_rot",
    "rot_to_euler",
    "quat_exp",
    "quat_log",
    "so3_exp",
    "so3_log",
    "t_quat",
    "quat_propagate",
    "gibbs_from_quat",
    "quat_from_gibbs",
    "yaw_from_gibbs",
    "yaw_gradient_gibbs",
    "yaw_jacobian",
    "rot_x",
    "rot_y",
    "rot_z",
    "ssa",
    "so3_left_jacobian",
]

#: NED <-> ENU axes (x east, y north, z up) and FRD <-> FLU body axes (ROS's REP-103/105): each its own inverse
NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FRD_FLU = np.diag([1.0, -1.0, -1.0])


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``S(v)`` with ``S(v) u = v x u``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p (x) q`` (Fossen's ``quatprod``)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative scalar part (a unique representative)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R(q)`` of eq. (2): ``v_n = R(q) v_b``."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (scalar part >= 0) of a rotation matrix, for one matrix or a stack.

    Uses the numerically robust branch on the largest of ``qw, qx, qy, qz``.
    """
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    r00, r11, r22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = r00 + r11 + r22
    k = np.argmax(np.stack([tr, r00, r11, r22], axis=1), axis=1)
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    out = np.empty((m.shape[0], 4))
    with np.errstate(invalid="ignore", divide="ignore"):  # each branch is used only where it is sound
        for branch, diag, cols in (
            (0, 1.0 + tr, lambda s: (0.25 * s, d21 / s, d02 / s, d10 / s)),
            (1, 1.0 + r00 - r11 - r22, lambda s: (d21 / s, 0.25 * s, s01 / s, s02 / s)),
            (2, 1.0 + r11 - r00 - r22, lambda s: (d02 / s, s01 / s, 0.25 * s, s12 / s)),
            (3, 1.0 + r22 - r00 - r11, lambda s: (d10 / s, s02 / s, s12 / s, 0.25 * s)),
        ):
            sel = k == branch
            if sel.any():
                out[sel] = np.stack(cols(2.0 * np.sqrt(diag)), axis=1)[sel]
    return quat_normalize(out).reshape(R.shape[:-2] + (4,))


def euler_to_quat(roll, pitch, yaw) -> np.ndarray:
    """Quaternion of ZYX Euler angles (Fossen's ``euler2q``), scalar part >= 0."""
    cr, sr = np.cos(np.multiply(roll, 0.5)), np.sin(np.multiply(roll, 0.5))
    cp, sp = np.cos(np.multiply(pitch, 0.5)), np.sin(np.multiply(pitch, 0.5))
    cy, sy = np.cos(np.multiply(yaw, 0.5)), np.sin(np.multiply(yaw, 0.5))
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return quat_normalize(q)


def rot_to_euler(R: np.ndarray) -> np.ndarray:
    """ZYX ``[roll, pitch, yaw]`` of a rotation matrix; yaw in (-pi, pi]."""
    R = np.asarray(R, dtype=float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, ssa(yaw)], axis=-1)


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """ZYX ``[roll, pitch, yaw]`` of a quaternion (Fossen's ``q2euler``)."""
    return rot_to_euler(quat_to_rot(q))


def rot_x(a) -> np.ndarray:
    """Elementary rotation about x by ``a`` (vectors, right-handed)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a) -> np.ndarray:
    """Elementary rotation about y by ``a``."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a) -> np.ndarray:
    """Elementary rotation about z by ``a``."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_rot(roll, pitch, yaw) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` for scalar angles or stacks."""
    return quat_to_rot(euler_to_quat(roll, pitch, yaw))


def quat_exp(theta: np.ndarray) -> np.ndarray:
    """Unit quaternion of the rotation vector ``theta`` (angle-axis)."""
    theta = np.asarray(theta, dtype=float)
    angle = np.linalg.norm(theta, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle with its Taylor series near zero.
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * theta], axis=-1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector of a unit quaternion, angle in [0, pi]."""
    q = quat_normalize(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-12
    k = np.where(small, 2.0 / np.where(small, q[..., :1], 1.0), angle / np.where(small, 1.0, s))
    return k * v


def so3_exp(theta: np.ndarray) -> np.ndarray:
    """Rotation matrix ``Exp(theta)``."""
    return quat_to_rot(quat_exp(theta))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``Log(R)``."""
    return quat_log(rot_to_quat(R))


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """The left Jacobian of SO(3), ``Exp(phi + d) = Exp(Jl(phi) d) Exp(phi)`` to first order:
    ``I + (1 - cos a)/a^2 S + (a - sin a)/a^3 S^2`` (``S = skew(phi)``, ``a = |phi|``)."""
    phi = np.asarray(phi, dtype=float)
    a = float(np.linalg.norm(phi))
    S = skew(phi)
    if a < 1e-5:
        return np.eye(3) + 0.5 * S + S @ S / 6.0
    return np.eye(3) + (1.0 - np.cos(a)) / a**2 * S + (a - np.sin(a)) / a**3 * S @ S


def t_quat(w: np.ndarray) -> np.ndarray:
    """``T(w)`` with ``q_dot = T(w) q = 1/2 q (x) [0, w]`` (Fossen's ``Tquat``), 4x4."""
    wx, wy, wz = np.asarray(w, dtype=float)
    return 0.5 * np.array(
        [
            [0.0, -wx, -wy, -wz],
            [wx, 0.0, wz, -wy],
            [wy, -wz, 0.0, wx],
            [wz, wy, -wx, 0.0],
        ]
    )


def quat_propagate(q: np.ndarray, w: np.ndarray, h: float) -> np.ndarray:
    """Exact discretisation ``q <- expm(h T(w)) q`` for a body rate ``w`` held over ``h``.

    Closed form of the matrix exponential: ``expm(h T(w)) q = q (x) Exp(h w)``,
    followed by normalisation, as in Algorithm 2.
    """
    out = quat_mul(q, quat_exp(np.asarray(w, dtype=float) * h))
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def gibbs_from_quat(q: np.ndarray) -> np.ndarray:
    """``a = 2 x Gibbs vector = 2 q_v / q_w`` (inverse of eq. (11)); needs ``q_w != 0``."""
    q = np.asarray(q, dtype=float)
    return 2.0 * q[..., 1:] / q[..., :1]


def quat_from_gibbs(a: np.ndarray) -> np.ndarray:
    """Eq. (11): ``dq = [2; a] / sqrt(4 + a'a)``."""
    a = np.asarray(a, dtype=float)
    n = np.sqrt(4.0 + np.sum(a * a, axis=-1, keepdims=True))
    return np.concatenate([2.0 / n, a / n], axis=-1)


def _yaw_parts(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a1, a2, a3 = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    u_y = 2.0 * (a1 * a2 + 2.0 * a3)  # eq. (24)
    u_x = 4.0 + a1**2 - a2**2 - a3**2  # eq. (24)
    return u_y, u_x


def yaw_from_gibbs(a: np.ndarray) -> np.ndarray:
    """Yaw ``psi = atan2(u_y, u_x)`` of the scaled Gibbs vector ``a``, eqs. (23)-(25)."""
    u_y, u_x = _yaw_parts(a)
    return np.arctan2(u_y, u_x)


def yaw_gradient_gibbs(a: np.ndarray) -> np.ndarray:
    """Gradient ``d psi / d a`` of eq. (27), the row the paper (and MSS) put in C_d.

    This is the derivative of yaw with respect to the *whole* scaled Gibbs vector
    of the attitude, evaluated at the current estimate; the paper uses it as the
    heading row with respect to the attitude error ``da``. For the exact Jacobian
    with respect to a body-frame error see :func:`yaw_jacobian`.
    """
    a1, a2, a3 = np.asarray(a, dtype=float)
    u_y, u_x = _yaw_parts(a)
    # The paper's factor (1 / (1 + u^2)) / u_x^2 with u = u_y / u_x, written without the
    # division by u_x so that it stays finite at yaw = +-90 deg (same value elsewhere).
    scale = 1.0 / (u_x * u_x + u_y * u_y)
    return scale * np.array(
        [
            -2.0 * ((a1**2 + a3**2 - 4.0) * a2 + a2**3 + 4.0 * a1 * a3),
            2.0 * ((a2**2 - a3**2 + 4.0) * a1 + a1**3 + 4.0 * a2 * a3),
            4.0 * (a3**2 + a1 * a2 * a3 + a1**2 - a2**2 + 4.0),
        ]
    )


def yaw_jacobian(R: np.ndarray) -> np.ndarray:
    """Exact ``d yaw / d dtheta`` for the body-frame perturbation ``R Exp(dtheta)`` (one matrix or
    a stack: ``(..., 3, 3) -> (..., 3)``).

    With ``yaw = atan2(R21, R11)`` and ``dR = R S(dtheta)``:
    ``dR11 = R12 dth3 - R13 dth2`` and ``dR21 = R22 dth3 - R23 dth2``.
    """
    R = np.asarray(R, dtype=float)
    r11, r21 = R[..., 0, 0, None], R[..., 1, 0, None]
    den = r11 * r11 + r21 * r21
    zero = np.zeros_like(R[..., 0, 2])
    d_r11 = np.stack([zero, -R[..., 0, 2], R[..., 0, 1]], axis=-1)
    d_r21 = np.stack([zero, -R[..., 1, 2], R[..., 1, 1]], axis=-1)
    return (r11 * d_r21 - r21 * d_r11) / den


def ssa(angle):
    """Smallest signed angle: wrap to (-pi, pi] (Fossen's ``ssa``)."""
    a = np.asarray(angle, dtype=float)
    out = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return out if out.ndim else float(out)
