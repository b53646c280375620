"""The navigation state and the one error-state convention of the sensor-model layer.

Error state (15), in this order, used by every Jacobian in :mod:`vanav.models`::

    dx = [dp_n (3), dv_n (3), db_acc (3), dtheta (3), db_gyro (3)]

* ``dp_n``, ``dv_n``: additive, NED frame: ``p = p_hat + dp_n``;
* ``db_acc``, ``db_gyro``: additive, body (FRD) frame;
* ``dtheta``: body-frame (right) rotation error, ``R = R_hat Exp(dtheta)``.
  The MEKF's ``da = 2 x Gibbs vector`` of Volden et al. eq. (11) equals ``dtheta`` to
  first order, so the MEKF uses these Jacobians unchanged. GTSAM's ``Pose3`` also
  perturbs rotation on the right; the graph maps its ``[dtheta, R^T dp]`` ordering.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vanav.geometry import quat_exp, quat_mul, quat_normalize, quat_to_rot

__all__ = ["NavState", "ImuSample", "IDX_P", "IDX_V", "IDX_BA", "IDX_TH", "IDX_BG", "N_ERR"]

IDX_P = slice(0, 3)
IDX_V = slice(3, 6)
IDX_BA = slice(6, 9)
IDX_TH = slice(9, 12)
IDX_BG = slice(12, 15)
N_ERR = 15


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample in the body frame: specific force ``f`` [m/s^2], angular rate ``w`` [rad/s]."""

    f: np.ndarray
    w: np.ndarray


@dataclass(frozen=True)
class NavState:
    """INS state ``[p_n, v_n, b_acc, q_b^n, b_gyro]`` (the order of Algorithm 2)."""

    p: np.ndarray
    v: np.ndarray
    b_acc: np.ndarray
    q: np.ndarray
    b_gyro: np.ndarray

    @classmethod
    def from_vector(cls, x: np.ndarray) -> "NavState":
        """From the 16-vector ``[p(3), v(3), b_acc(3), q(4), b_gyro(3)]``."""
        x = np.asarray(x, dtype=float)
        if x.shape != (16,):
            raise ValueError(f"NavState.from_vector: expected 16 values, got shape {x.shape}")
        return cls(x[0:3].copy(), x[3:6].copy(), x[6:9].copy(), quat_normalize(x[9:13]), x[13:16].copy())

    def to_vector(self) -> np.ndarray:
        return np.concatenate([self.p, self.v, self.b_acc, self.q, self.b_gyro])

    @property
    def R(self) -> np.ndarray:
        """``R(q)``: body -> NED."""
        return quat_to_rot(self.q)

    def retract(self, dx: np.ndarray) -> "NavState":
        """The state ``x_hat (+) dx`` of the error-state convention above."""
        dx = np.asarray(dx, dtype=float)
        return NavState(
            self.p + dx[IDX_P],
            self.v + dx[IDX_V],
            self.b_acc + dx[IDX_BA],
            quat_normalize(quat_mul(self.q, quat_exp(dx[IDX_TH]))),
            self.b_gyro + dx[IDX_BG],
        )
