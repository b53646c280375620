"""Compiled camera kernels: a tag's corners through the camera model, with their Jacobians.

The camera model is the suite's ``[camera]``: a pinhole ``fx, fy, cx, cy`` with OpenCV's
radial-tangential distortion ``(k1, k2, p1, p2, k3)`` (the model of ``cv2.projectPoints``), packed
as the 9-vector ``cam = [fx, fy, cx, cy, k1, k2, p1, p2, k3]``. The camera sits on the body by
``T_b^cam``: ``x_cam = R_b^cam x_b + t_b^cam``.

A tag corner ``P_n`` (NED) seen from the state ``x`` (Algorithm 2's 16-vector) is at
``x_b = R^T (P_n - p)`` in the body frame; with the body-frame attitude error of the error state
(``R = R_hat Exp(dtheta)``) its Jacobian is ``dx_b/dp = -R^T``, ``dx_b/dtheta = S(x_b)``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from vanav.models.kernels.rotation import quat_to_rot

__all__ = ["CAM_PARAMS", "project_into", "corner_rows_into"]

#: the packed camera: ``[fx, fy, cx, cy, k1, k2, p1, p2, k3]``, then ``R_b^cam`` (9, row by row), ``t_b^cam`` (3)
CAM_PARAMS = 21


@njit(cache=True)
def project_into(pc, cam, uv, J):
    """Pixel ``uv`` (2) of the camera-frame point ``pc`` and ``J = d uv / d pc`` (2x3); False when
    the point is not in front of the camera (``z <= 1e-6`` m), ``uv`` and ``J`` then untouched."""
    Z = pc[2]
    if not Z > 1e-6:
        return False
    iz = 1.0 / Z
    x = pc[0] * iz
    y = pc[1] * iz
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    k1, k2, p1, p2, k3 = cam[4], cam[5], cam[6], cam[7], cam[8]
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d rad / d r2
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    a = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x  # d xd / dx
    b = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y  # d xd / dy = d yd / dx
    c = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x  # d yd / dy
    uv[0] = fx * xd + cx
    uv[1] = fy * yd + cy
    J[0, 0] = fx * a * iz
    J[0, 1] = fx * b * iz
    J[0, 2] = -fx * (a * x + b * y) * iz
    J[1, 0] = fy * b * iz
    J[1, 1] = fy * c * iz
    J[1, 2] = -fy * (b * x + c * y) * iz
    return True


@njit(cache=True)
def corner_rows_into(x, pts, camp, h, H, dpc, rot):
    """Prediction ``h`` (8: ``u0, v0, ..., u3, v3``) of the four corners ``pts`` (4x3, NED) of one
    tag and ``H`` (8x15, error-state columns ``[dp, dv, db_a, dtheta, db_g]``); ``dpc`` (8x3) gets
    ``d uv / d x_cam`` of each corner and ``rot`` (4x3) each corner's ``R_b^cam x_b`` (for the
    camera's own extrinsics). ``camp``: the packed camera (:data:`CAM_PARAMS`). False when a corner
    is not in front of the camera."""
    R = quat_to_rot(x[9:13])
    Rbc = camp[9:18].reshape(3, 3)
    tbc = camp[18:21]
    xb = np.empty(3)
    pc = np.empty(3)
    uv = np.empty(2)
    J = np.empty((2, 3))
    for i in range(8):
        for j in range(15):
            H[i, j] = 0.0
    for k in range(4):
        for i in range(3):
            acc = 0.0
            for j in range(3):
                acc += R[j, i] * (pts[k, j] - x[j])
            xb[i] = acc
        for i in range(3):
            rot[k, i] = Rbc[i, 0] * xb[0] + Rbc[i, 1] * xb[1] + Rbc[i, 2] * xb[2]
            pc[i] = tbc[i] + rot[k, i]
        if not project_into(pc, camp, uv, J):
            return False
        # G = J R_b^cam (2x3): d uv / d x_b
        for r in range(2):
            h[2 * k + r] = uv[r]
            g0 = J[r, 0] * Rbc[0, 0] + J[r, 1] * Rbc[1, 0] + J[r, 2] * Rbc[2, 0]
            g1 = J[r, 0] * Rbc[0, 1] + J[r, 1] * Rbc[1, 1] + J[r, 2] * Rbc[2, 1]
            g2 = J[r, 0] * Rbc[0, 2] + J[r, 1] * Rbc[1, 2] + J[r, 2] * Rbc[2, 2]
            for c in range(3):
                dpc[2 * k + r, c] = J[r, c]
                # dp: -G R^T ; dtheta: G S(x_b)
                H[2 * k + r, c] = -(g0 * R[c, 0] + g1 * R[c, 1] + g2 * R[c, 2])
            H[2 * k + r, 9] = g1 * xb[2] - g2 * xb[1]
            H[2 * k + r, 10] = g2 * xb[0] - g0 * xb[2]
            H[2 * k + r, 11] = g0 * xb[1] - g1 * xb[0]
    return True
