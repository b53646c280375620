"""Compiled pieces of the live path's outputs (the ODOMETRY message and the recorded Odometry)."""

from __future__ import annotations

import numpy as np
from numba import njit

from vanav.models.kernels.rotation import quat_to_rot_into
from vanav.models.kernels import drop_stale_caches

drop_stale_caches(__file__)  # before any of the kernels below loads from the cache

__all__ = ["odometry_covariances"]


@njit(cache=True)
def odometry_covariances(x, P, R, Cp, Cv):
    """``R = R(q)`` of the 16-state ``x``; ``Cp`` the 6x6 pose covariance ``[dp_n, R dtheta]`` (the
    attitude error about the parent's axes) and ``Cv`` the 3x3 body-frame velocity covariance
    ``R' P_v R``, from the 15x15 error covariance ``P`` (as :func:`vanav.io.bagwrite.ros_covariances`)."""
    quat_to_rot_into(x[9:13], R)
    idx = (0, 1, 2, 9, 10, 11)
    C = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            C[i, j] = P[idx[i], idx[j]]
    J = np.zeros((6, 6))
    for i in range(3):
        J[i, i] = 1.0
        for j in range(3):
            J[3 + i, 3 + j] = R[i, j]
    Cp[:, :] = (J @ C) @ J.T
    Pv = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Pv[i, j] = P[3 + i, 3 + j]
    Cv[:, :] = R.T @ Pv @ R
