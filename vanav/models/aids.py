"""Aiding measurements: each one's prediction, Jacobian, residual and noise, written once.

An aid is one measurement at one instant. Both backends call the same three verbs:

* ``predict(x, imu)`` -> ``h(x)``;
* ``jacobian(x, imu)`` -> ``dh/d dx`` (``dim x 15``, error state of :mod:`vanav.models.state`);
* ``residual(x, imu)`` -> ``z - h(x)`` (angles wrapped with ``ssa``);

and ``R`` is the noise covariance (``var`` may be a scalar, a per-axis sequence or a
full matrix). ``imu`` is the IMU sample of that instant (body frame, biases not
removed); only the DVL (lever-arm rate) and gravity aids read it.

The math itself is in :func:`vanav.models.kernels.eval_aid_into` (compiled, shared with the
MEKF's replay loop); these classes hold one measurement and its noise.
Equation numbers refer to Volden et al., Ocean Engineering 280 (2023) 114675.
"""

from __future__ import annotations

import math

import numpy as np

from vanav.models.kernels import (
    AID_BEAM,
    AID_DVL,
    AID_GRAVITY,
    AID_HEADING,
    AID_POSITION,
    AID_VELOCITY,
    dvl_body_velocity,
    eval_aid_into,
)
from vanav.models.state import ImuSample, NavState

__all__ = ["Aid", "PositionAid", "VelocityAid", "DvlAid", "BeamAid", "GravityAid", "HeadingAid", "noise_matrix"]

V01 = np.array([0.0, 0.0, 1.0])  # eq. (20): normalised gravity direction in NED


def noise_matrix(var, dim: int) -> np.ndarray:
    """Covariance from a scalar variance, a per-axis sequence of variances or a full matrix."""
    a = np.asarray(var, dtype=float)
    if a.ndim == 0:
        v = float(a)
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError("measurement variances must be finite and > 0")
        out = np.eye(dim) * v
    elif a.shape == (dim,):
        out = np.diag(a)
    elif a.shape == (dim, dim):
        out = a.copy()
    else:
        raise ValueError(f"variance of shape {a.shape} does not fit a {dim}-dimensional measurement")
    # (a sum is finite only if every term is; ndarray methods skip numpy's Python-level wrappers,
    # this runs once per measurement)
    if not math.isfinite(float(out.sum())) or not float(out.diagonal().min()) > 0.0:
        raise ValueError("measurement variances must be finite and > 0")
    return out


class Aid:
    """One measurement: ``typ`` (kernel code), ``z``, noise ``R`` and the aid's extrinsics."""

    name: str = "aid"
    dim: int = 0
    typ: int = -1
    absolute: bool = False  # fixes position (ends a DVL dead-reckoning dropout)
    camera: int | None = None  # a camera's aid: the suite's camera number (its clock, in the smoothers)

    def __init__(self, z, var, lever_arm=(0.0, 0.0, 0.0), R_d=None, flag: int = 0):
        self.z = np.asarray(z, dtype=float).reshape(self.dim)
        self.R = noise_matrix(var, self.dim)
        self.lever_arm = np.asarray(lever_arm, dtype=float).reshape(3)
        self.R_d = np.eye(3) if R_d is None else np.asarray(R_d, dtype=float).reshape(3, 3)
        self.flag = int(flag)

    def _eval(self, x: NavState, imu: ImuSample | None):
        z = np.zeros(3)
        z[: self.dim] = self.z
        h, r, H = np.zeros(3), np.zeros(3), np.zeros((3, 15))
        f = np.zeros(3) if imu is None else np.asarray(imu.f, dtype=float)
        w = np.zeros(3) if imu is None else np.asarray(imu.w, dtype=float)
        flag = self.kernel_flag(imu is not None)
        d = eval_aid_into(self.typ, x.to_vector(), f, w, z, self.lever_arm, self.R_d, flag, h, r, H)
        return z[:d], h[:d], r[:d], H[:d]

    def kernel_flag(self, imu_present: bool = True) -> int:
        """The variant code :func:`~vanav.models.kernels.eval_aid_into` takes for this aid (e.g. the
        heading's gradient, whether the DVL's lever-arm rate term applies)."""
        return self.flag

    def measured(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        """The measurement vector (fixed for most aids; the gravity aid derives it from the IMU)."""
        return self._eval(x, imu)[0]

    def predict(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        return self._eval(x, imu)[1]

    def residual(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        return self._eval(x, imu)[2]

    def jacobian(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        return self._eval(x, imu)[3]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(z={np.array2string(self.z, precision=4)})"


class PositionAid(Aid):
    """NED position of a point at ``lever_arm`` (body frame): ``h = p_n + R l``, eq. (18).

    Tag-bundle and generic position fixes use ``lever_arm = 0`` (``h = p_n``); a GNSS
    antenna uses its lever arm. Jacobian: ``[I, 0, 0, -R S(l), 0]``.
    """

    name = "position"
    dim = 3
    typ = AID_POSITION
    absolute = True

    def __init__(self, p_n, var, lever_arm=(0.0, 0.0, 0.0), name: str = "position"):
        super().__init__(p_n, var, lever_arm)
        self.name = name


class VelocityAid(Aid):
    """NED velocity: ``h = v_n``, eq. (19). Jacobian ``[0, I, 0, 0, 0]``."""

    name = "velocity"
    dim = 3
    typ = AID_VELOCITY

    def __init__(self, v_n, var, name: str = "velocity"):
        super().__init__(v_n, var)
        self.name = name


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
    typ = AID_DVL

    def __init__(self, v_dvl, var, lever_arm=(0.0, 0.0, 0.0), R_dvl_to_body=None):
        super().__init__(v_dvl, var, lever_arm, R_dvl_to_body)

    def kernel_flag(self, imu_present: bool = True) -> int:
        return 1 if imu_present else 0

    def body_velocity(self, x: NavState, imu: ImuSample | None = None) -> np.ndarray:
        """Eq. (4): the body-origin velocity ``v_b = R_d z - (w - b_g) x l`` implied by the sample."""
        rate = np.zeros(3) if imu is None else np.asarray(imu.w, dtype=float) - x.b_gyro
        return dvl_body_velocity(self.z, self.R_d, rate, self.lever_arm)


class BeamAid(Aid):
    """One DVL beam's velocity: the DVL point's velocity along the beam, for a ping on which some
    beams lost bottom lock (the others still measure). With ``d`` the beam's unit direction in
    the DVL frame and ``d_b = R_d d`` in the body frame::

        h = d_b . (R(q)^T v_n + (w_imu - b_gyro) x l)

    Jacobian: ``d_b`` projects the DVL aid's rows. Three or more beams of one ping hold the
    information of the 3-D sample they were solved from."""

    name = "dvl_beam"
    dim = 1
    typ = AID_BEAM

    def __init__(self, velocity, var, direction_dvl, lever_arm=(0.0, 0.0, 0.0), R_dvl_to_body=None):
        Rd = np.eye(3) if R_dvl_to_body is None else np.asarray(R_dvl_to_body, dtype=float).reshape(3, 3)
        d = np.asarray(direction_dvl, dtype=float).reshape(3)
        B = np.zeros((3, 3))
        B[:, 0] = Rd @ (d / np.linalg.norm(d))  # the beam matrix of the kernel
        super().__init__([float(velocity)], var, lever_arm, B)
        self.direction_dvl = d

    def kernel_flag(self, imu_present: bool = True) -> int:
        return 1 if imu_present else 0


class GravityAid(Aid):
    """Gravity reference vector, eqs. (20)-(22): the accelerometer as an inclinometer.

    Measurement ``z = -f_ins / |f_ins|`` with ``f_ins = f_imu - b_acc`` (the direction of
    gravity in the body frame when the vehicle does not accelerate); prediction
    ``h = R(q)^T v01`` with ``v01 = [0, 0, 1]``; Jacobian ``dh/dtheta = S(R^T v01)``.
    As in the paper (and MSS), ``z`` is treated as data: no Jacobian on ``b_acc``.
    """

    name = "gravity"
    dim = 3
    typ = AID_GRAVITY

    def __init__(self, var):
        super().__init__(np.zeros(3), var)

    def _eval(self, x, imu):
        if imu is None:
            raise ValueError("GravityAid needs the IMU sample of its instant")
        return super()._eval(x, imu)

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
    typ = AID_HEADING
    absolute = False

    def __init__(self, psi, var, gradient: str = "exact", name: str = "heading"):
        if gradient not in ("exact", "paper"):
            raise ValueError(f"HeadingAid: gradient must be 'exact' or 'paper', not {gradient!r}")
        super().__init__([float(psi)], var, flag=1 if gradient == "paper" else 0)
        self.gradient = gradient
        self.name = name
