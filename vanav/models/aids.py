"""Aiding measurements: each one's prediction, Jacobian, residual and noise, written once.

An aid is one measurement at one instant. Both backends call the same three verbs:

* ``predict(x, imu)`` -> ``h(x)``;
* ``jacobian(x, imu)`` -> ``dh/d dx`` (``dim x 15``, error state of :mod:`vanav.models.state`);
* ``residual(x, imu)`` -> ``z - h(x)`` (angles wrapped with ``ssa``);

and ``R`` is the noise covariance (``var`` may be a scalar, a per-axis sequence or a
full matrix). ``imu`` is the IMU sample of that instant (body frame, biases not
removed); only the DVL (lever-arm rate) and gravity aids read it.

Equation numbers refer to Volden et al., Ocean Engineering 280 (2023) 114675.
"""

from __future__ import annotations

import numpy as np

from vanav.geometry import gibbs_from_quat, skew, ssa, yaw_from_gibbs, yaw_gradient_gibbs, yaw_jacobian
from vanav.models.state import IDX_BG, IDX_P, IDX_TH, IDX_V, N_ERR, ImuSample, NavState

__all__ = ["Aid", "PositionAid", "VelocityAid", "DvlAid", "GravityAid", "HeadingAid", "noise_matrix"]

V01 = np.array([0.0, 0.0, 1.0])  # eq. (20): normalised gravity direction in NED


def noise_matrix(var, dim: int) -> np.ndarray:
    """Covariance from a scalar variance, a per-axis sequence of variances or a full matrix."""
    a = np.asarray(var, dtype=float)
    if a.ndim == 0:
        out = np.eye(dim) * float(a)
    elif a.shape == (dim,):
        out = np.diag(a)
    elif a.shape == (dim, dim):
        out = a.copy()
    else:
        raise ValueError(f"variance of shape {a.shape} does not fit a {dim}-dimensional measurement")
    if not np.all(np.isfinite(out)) or np.any(np.diag(out) <= 0.0):
        raise ValueError("measurement variances must be finite and > 0")
    return out


class Aid:
    """Base class: subclasses set ``name``, ``dim``, ``z`` and implement predict/jacobian."""

    name: str = "aid"
    dim: int = 0
    z: np.ndarray

    def __init__(self, var):
        self.R = noise_matrix(var, self.dim)

    def predict(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        raise NotImplementedError

    def jacobian(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        raise NotImplementedError

    def measured(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        """The measurement vector (fixed for most aids; the gravity aid derives it from the IMU)."""
        return self.z

    def residual(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        return self.measured(x, imu) - self.predict(x, imu)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(z={np.array2string(self.z, precision=4)})"


class PositionAid(Aid):
    """NED position of a point at ``lever_arm`` (body frame): ``h = p_n + R l``, eq. (18).

    Tag-bundle and generic position fixes use ``lever_arm = 0`` (``h = p_n``); a GNSS
    antenna uses its lever arm. Jacobian: ``[I, 0, 0, -R S(l), 0]``.
    """

    name = "position"
    dim = 3

    def __init__(self, p_n, var, lever_arm=(0.0, 0.0, 0.0), name: str = "position"):
        super().__init__(var)
        self.z = np.asarray(p_n, dtype=float).reshape(3)
        self.lever_arm = np.asarray(lever_arm, dtype=float).reshape(3)
        self.name = name

    def predict(self, x, imu=None):
        return x.p + x.R @ self.lever_arm

    def jacobian(self, x, imu=None):
        H = np.zeros((3, N_ERR))
        H[:, IDX_P] = np.eye(3)
        if np.any(self.lever_arm):
            H[:, IDX_TH] = -x.R @ skew(self.lever_arm)
        return H


class VelocityAid(Aid):
    """NED velocity: ``h = v_n``, eq. (19). Jacobian ``[0, I, 0, 0, 0]``."""

    name = "velocity"
    dim = 3

    def __init__(self, v_n, var, name: str = "velocity"):
        super().__init__(var)
        self.z = np.asarray(v_n, dtype=float).reshape(3)
        self.name = name

    def predict(self, x, imu=None):
        return x.v.copy()

    def jacobian(self, x, imu=None):
        H = np.zeros((3, N_ERR))
        H[:, IDX_V] = np.eye(3)
        return H


class DvlAid(Aid):
    """DVL velocity in the DVL frame, eqs. (4)-(5) with the lever arm ``l`` (DVL position, body frame).

    The DVL point moves at ``v_b + w x l``, so (eq. (4) with vanav's sign convention)::

        h = R_d^T (R(q)^T v_n + (w_imu - b_gyro) x l)

    where ``R_d`` rotates the DVL frame into the body frame (identity if aligned).
    Jacobian: ``dh/dv_n = R_d^T R^T``, ``dh/dtheta = R_d^T S(R^T v_n)``,
    ``dh/db_gyro = R_d^T S(l)``. Without an IMU sample the rate term is dropped.
    """

    name = "dvl"
    dim = 3

    def __init__(self, v_dvl, var, lever_arm=(0.0, 0.0, 0.0), R_dvl_to_body=None):
        super().__init__(var)
        self.z = np.asarray(v_dvl, dtype=float).reshape(3)
        self.lever_arm = np.asarray(lever_arm, dtype=float).reshape(3)
        self.R_d = np.eye(3) if R_dvl_to_body is None else np.asarray(R_dvl_to_body, dtype=float)

    def _rate(self, x, imu):
        return np.zeros(3) if imu is None else np.asarray(imu.w, dtype=float) - x.b_gyro

    def predict(self, x, imu=None):
        v_b = x.R.T @ x.v + np.cross(self._rate(x, imu), self.lever_arm)
        return self.R_d.T @ v_b

    def jacobian(self, x, imu=None):
        H = np.zeros((3, N_ERR))
        Rt = x.R.T
        H[:, IDX_V] = self.R_d.T @ Rt
        H[:, IDX_TH] = self.R_d.T @ skew(Rt @ x.v)
        if imu is not None:
            H[:, IDX_BG] = self.R_d.T @ skew(self.lever_arm)
        return H

    def body_velocity(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        """Eq. (4): the body-origin velocity ``v_b = R_d z - (w - b_g) x l`` implied by the sample."""
        return self.R_d @ self.z - np.cross(self._rate(x, imu), self.lever_arm)


class GravityAid(Aid):
    """Gravity reference vector, eqs. (20)-(22): the accelerometer as an inclinometer.

    Measurement ``z = -f_ins / |f_ins|`` with ``f_ins = f_imu - b_acc`` (the direction of
    gravity in the body frame when the vehicle does not accelerate); prediction
    ``h = R(q)^T v01`` with ``v01 = [0, 0, 1]``; Jacobian ``dh/dtheta = S(R^T v01)``.
    As in the paper (and MSS), ``z`` is treated as data: no Jacobian on ``b_acc``.
    """

    name = "gravity"
    dim = 3

    def __init__(self, var):
        super().__init__(var)

    def measured(self, x, imu=None):
        if imu is None or x is None:
            raise ValueError("GravityAid needs the IMU sample of its instant")
        f_ins = np.asarray(imu.f, dtype=float) - x.b_acc
        n = np.linalg.norm(f_ins)
        if n < 1e-6:
            return V01.copy()  # free fall: no direction; fall back on the reference
        return -f_ins / n

    def predict(self, x, imu=None):
        return x.R.T @ V01

    def jacobian(self, x, imu=None):
        H = np.zeros((3, N_ERR))
        H[:, IDX_TH] = skew(x.R.T @ V01)
        return H

    def __repr__(self) -> str:
        return "GravityAid()"


class HeadingAid(Aid):
    """Heading (yaw from true north), eqs. (23)-(27).

    ``h = atan2(u_y, u_x)`` of the scaled Gibbs vector ``a = 2 q_v / q_w`` (eqs. 23-25);
    the residual is wrapped with ``ssa``. Two Jacobians:

    * ``gradient="exact"`` (default): the true derivative with respect to the
      body-frame error ``dtheta`` (:func:`vanav.geometry.yaw_jacobian`);
    * ``gradient="paper"``: eq. (27), ``d psi / d a`` at the estimate, as the paper
      and MSS ``ins_mekf_psi.m`` use it. It equals the exact one at zero roll, pitch
      and yaw but shrinks as ``cos^2(psi/2)`` with yaw (it vanishes at psi = 180 deg),
      so it is kept only for reproducing the reference filter.
    """

    name = "heading"
    dim = 1

    def __init__(self, psi, var, gradient: str = "exact", name: str = "heading"):
        super().__init__(var)
        if gradient not in ("exact", "paper"):
            raise ValueError(f"HeadingAid: gradient must be 'exact' or 'paper', not {gradient!r}")
        self.z = np.array([float(psi)])
        self.gradient = gradient
        self.name = name

    def predict(self, x, imu=None):
        q = x.q if x.q[0] >= 0 else -x.q
        if abs(q[0]) < 1e-9:  # Gibbs vector undefined at 180 deg of rotation: same yaw from R
            R = x.R
            return np.array([np.arctan2(R[1, 0], R[0, 0])])
        return np.array([yaw_from_gibbs(gibbs_from_quat(q))])

    def residual(self, x, imu=None):
        return np.array([ssa(self.z[0] - self.predict(x, imu)[0])])

    def jacobian(self, x, imu=None):
        H = np.zeros((1, N_ERR))
        if self.gradient == "paper":
            H[0, IDX_TH] = yaw_gradient_gibbs(gibbs_from_quat(x.q))
        else:
            H[0, IDX_TH] = yaw_jacobian(x.R)
        return H
