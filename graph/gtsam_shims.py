"""Between vanav's arrays and GTSAM's types: keys, poses and biases from state vectors and back,
preintegration parameters in NED, and ``Values`` inserts that stay fast across binding versions.

State vectors are ``[p_n, v_n, b_acc, q, b_gyro]`` (16, the order of Algorithm 2); keyframe ``k``
is ``X(k)`` (Pose3 of the body in NED), ``V(k)`` (NED velocity), ``B(k)`` (IMU bias).
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vanav.geometry import rot_to_quat
from vanav.models import ImuModel

__all__ = ["C", "imu_params", "to_pose", "to_bias", "state_vector", "states_from_values", "insert_pose", "insert_vector",
           "insert_bias", "insert_keyframe", "insert_state"]

#: the key of the DVL calibration vector ``[scale (3), misalignment (3)]``
C = gtsam.symbol("c", 0)


def imu_params(imu: ImuModel, g: float, integration_sigma: float, combined: bool, extra_accel_psd: float = 0.0,
               extra_gyro_psd: float = 0.0):
    """GTSAM preintegration parameters in NED with the suite's densities (continuous-time), plus
    ``extra_*_psd`` (the motion a held sample does not measure, for intervals that bridge a gap)."""
    p = (gtsam.PreintegrationCombinedParams if combined else gtsam.PreintegrationParams).MakeSharedD(g)
    p.setAccelerometerCovariance(np.eye(3) * (imu.accel_noise_density**2 + extra_accel_psd))
    p.setGyroscopeCovariance(np.eye(3) * (imu.gyro_noise_density**2 + extra_gyro_psd))
    p.setIntegrationCovariance(np.eye(3) * integration_sigma**2)
    if combined:
        p.setBiasAccCovariance(np.eye(3) * max(imu.accel_random_walk, 1e-9) ** 2)
        p.setBiasOmegaCovariance(np.eye(3) * max(imu.gyro_random_walk, 1e-12) ** 2)
    return p


def to_pose(x) -> gtsam.Pose3:
    """``Pose3`` of a state 16-vector (its quaternion is unit: the filters and graphs keep it so)."""
    return gtsam.Pose3(gtsam.Rot3.Quaternion(float(x[9]), float(x[10]), float(x[11]), float(x[12])),
                       np.asarray(x[0:3], dtype=float))


def to_bias(x) -> gtsam.imuBias.ConstantBias:
    return gtsam.imuBias.ConstantBias(np.asarray(x[6:9], dtype=float), np.asarray(x[13:16], dtype=float))


def state_vector(pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias) -> np.ndarray:
    """The 16-vector ``[p, v, b_acc, q, b_gyro]`` of one keyframe."""
    q = pose.rotation().toQuaternion()
    s = 1.0 if q.w() >= 0.0 else -1.0
    b = bias.vector()
    out = np.empty(16)
    out[0:3] = pose.translation()
    out[3:6] = v
    out[6:9] = b[0:3]
    out[9:13] = (s * q.w(), s * q.x(), s * q.y(), s * q.z())
    out[13:16] = b[3:6]
    return out


def states_from_values(values: gtsam.Values, K: int) -> np.ndarray:
    """All keyframe states (K x 16) from a Values holding ``X(0..K-1), V, B``."""
    P = gtsam.utilities.extractPose3(values)  # rows: R row-major (9), t (3), in key order
    Vv = gtsam.utilities.extractVectors(values, "v")
    out = np.empty((K, 16))
    out[:, 0:3] = P[:, 9:12]
    out[:, 3:6] = Vv
    for k in range(K):
        b = values.atConstantBias(B(k)).vector()
        out[k, 6:9] = b[0:3]
        out[k, 13:16] = b[3:6]
    out[:, 9:13] = rot_to_quat(P[:, 0:9].reshape(K, 3, 3))
    return out


def _keyword_insert() -> bool:
    """Whether ``Values.insert`` takes its value by keyword (GTSAM 4.3's bindings do). Positional,
    pybind11 tries the overloads in order, converting the value for each: a ConstantBias (the 44th)
    then costs several times as much to insert as by keyword."""
    try:
        v = gtsam.Values()
        v.insert(0, pose3=gtsam.Pose3())
        v.insert(1, constant_bias=gtsam.imuBias.ConstantBias())
        v.insert(2, vector=np.zeros(3))
        return True
    except TypeError:
        return False


_BY_KEYWORD = _keyword_insert()


def insert_pose(values: gtsam.Values, key: int, pose: gtsam.Pose3) -> None:
    if _BY_KEYWORD:
        values.insert(key, pose3=pose)
    else:  # pragma: no cover - older bindings
        values.insert(key, pose)


def insert_vector(values: gtsam.Values, key: int, vec) -> None:
    if _BY_KEYWORD:
        values.insert(key, vector=np.asarray(vec, dtype=float))
    else:  # pragma: no cover
        values.insert(key, np.asarray(vec, dtype=float))


def insert_bias(values: gtsam.Values, key: int, bias: gtsam.imuBias.ConstantBias) -> None:
    if _BY_KEYWORD:
        values.insert(key, constant_bias=bias)
    else:  # pragma: no cover
        values.insert(key, bias)


def insert_keyframe(values: gtsam.Values, k: int, pose: gtsam.Pose3, v, bias: gtsam.imuBias.ConstantBias) -> None:
    """Insert keyframe ``k``'s ``X, V, B``."""
    insert_pose(values, X(k), pose)
    insert_vector(values, V(k), v)
    insert_bias(values, B(k), bias)


def insert_state(values: gtsam.Values, k: int, x) -> None:
    """Insert keyframe ``k``'s ``X, V, B`` from a state 16-vector."""
    insert_keyframe(values, k, to_pose(x), x[3:6], to_bias(x))
