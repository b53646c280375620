"""Every compiled kernel of the shared layer against its vanav.geometry (or NumPy) twin, on the
same random inputs, in one parametrised test: one convention, one set of formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vanav import geometry as g
from vanav.models import kernels as k
from vanav.models.state import IDX_TH

RNG = np.random.default_rng(20231)
N = 25  # inputs per kernel


def _quat():
    q = RNG.normal(size=4)
    return q / np.linalg.norm(q)


def _vec(scale=1.0):
    return RNG.normal(size=3) * scale


def _spd(n):
    A = RNG.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def _into(fn, shape):
    def run(*args):
        out = np.zeros(shape)
        fn(*args, out)
        return out
    return run


def _ins_reference(x, R, f, w, h, gn):
    a = R @ f + np.array([0.0, 0.0, gn])
    out = x.copy()
    out[0:3] = x[0:3] + h * x[3:6] + 0.5 * h * h * a
    out[3:6] = x[3:6] + h * a
    out[9:13] = _unit(g.quat_mul(x[9:13], g.quat_exp(w * h)))
    return out


def _unit(q):
    """``q / |q|`` in the hemisphere it is in (the kernels keep it; geometry.quat_normalize picks qw >= 0)."""
    return q / np.linalg.norm(q)


def _ins_kernel(x, R, f, w, h, gn):
    out = x.copy()
    k.ins_mechanise_into(out, R, f, w, h, gn)
    return out


def _retract_kernel(x, th):
    out = x.copy()
    k.quat_retract_into(out, th[0], th[1], th[2])
    return out[9:13]


def _blocks_kernel(R, f, w):
    blk = np.zeros((k.INS_NBLK, 3, 3))
    blk[k.INS_R] = R
    k.ins_blocks_into(blk, f, w)
    return blk


def _blocks_reference(R, f, w):
    Sw = g.skew(w)
    return np.stack([R, R @ g.skew(f), R @ g.skew(f) @ Sw, Sw, Sw @ Sw])


def _cholesky_kernel(A):
    L = np.zeros_like(A)
    assert k.cholesky_into(A, 0, A.shape[0], L)
    return np.tril(L)


def _state():
    x = np.zeros(16)
    x[0:9] = RNG.normal(size=9)
    x[9:13] = _quat()
    x[13:16] = RNG.normal(size=3) * 0.01
    return x


def _yaw_exact(R):
    H = np.zeros((1, 15))
    k.yaw_exact_row_into(R, H)
    return H[0, IDX_TH]


def _yaw_paper(a):
    H = np.zeros((1, 15))
    k.yaw_paper_row_into(a, H)
    return H[0, IDX_TH]


def _small_rotation():
    return _vec(10.0 ** RNG.uniform(-12, -7))


_CAM = np.array([773.0, 780.0, 1104.0, 621.0, -0.05, 0.01, 0.001, -0.002, 0.003])
_K = np.array([[773.0, 0.0, 1104.0], [0.0, 780.0, 621.0], [0.0, 0.0, 1.0]])


def _point_in_view():
    return np.array([RNG.normal(0.0, 2.0), RNG.normal(0.0, 1.0), RNG.uniform(3.0, 25.0)])


def _project_kernel(pc):
    uv, J = np.zeros(2), np.zeros((2, 3))
    assert k.project_into(pc, _CAM, uv, J)
    return np.concatenate([uv, J.ravel()])


def _project_opencv(pc):
    """OpenCV's projectPoints: the point itself as the translation, so d uv / d t is d uv / d pc."""
    import cv2

    uv, J = cv2.projectPoints(np.zeros((1, 3)), np.zeros(3), pc, _K, _CAM[4:9])
    return np.concatenate([uv.ravel(), J[:, 3:6].ravel()])


def _corner_case():
    """A state, four corner points 5-20 m ahead of its camera, and the packed camera."""
    x = _state()
    R_bc = g.quat_to_rot(g.quat_mul(np.array([0.5, 0.5, 0.5, 0.5]), _unit(np.r_[1.0, _vec(0.02)])))
    t_bc = _vec(0.3)
    camp = np.concatenate([_CAM, R_bc.ravel(), t_bc])
    R = g.quat_to_rot(x[9:13])
    pts = np.array([x[0:3] + R @ (R_bc.T @ (_point_in_view() - t_bc)) for _ in range(4)])
    return x, pts, camp


def _corners_kernel(x, pts, camp):
    h, H, dpc, rot = np.zeros(8), np.zeros((8, 15)), np.zeros((8, 3)), np.zeros((4, 3))
    assert k.corner_rows_into(x, pts, camp, h, H, dpc, rot)
    return np.concatenate([h, H.ravel(), dpc.ravel(), rot.ravel()])


def _corners_reference(x, pts, camp):
    """The corners through OpenCV's projectPoints, the Jacobian by the chain rule in NumPy."""
    R, R_bc, t_bc = g.quat_to_rot(x[9:13]), camp[9:18].reshape(3, 3), camp[18:21]
    h, H, dpc, rot = np.zeros(8), np.zeros((8, 15)), np.zeros((8, 3)), np.zeros((4, 3))
    for i, P in enumerate(pts):
        xb = R.T @ (P - x[0:3])
        rot[i] = R_bc @ xb
        out = _project_opencv(R_bc @ xb + t_bc)
        J = out[2:].reshape(2, 3)
        h[2 * i:2 * i + 2], dpc[2 * i:2 * i + 2] = out[:2], J
        H[2 * i:2 * i + 2, 0:3] = -J @ R_bc @ R.T
        H[2 * i:2 * i + 2, IDX_TH] = J @ R_bc @ g.skew(xb)
    return np.concatenate([h, H.ravel(), dpc.ravel(), rot.ravel()])


def _pose_case():
    x = _state()
    return x, _vec(), g.quat_to_rot(x[9:13]) @ g.so3_exp(_vec(0.5))


def _pose_kernel(x, z, R_z):
    r, H = np.zeros(6), np.zeros((6, 15))
    k.pose_rows_into(x, z, R_z, r, H)
    return np.concatenate([r, H.ravel()])


def _pose_reference(x, z, R_z):
    """``[z - p, Log(R^T R_z)]`` by vanav.geometry; ``H = -dr/d(error state)`` by central differences."""
    R = g.quat_to_rot(x[9:13])

    def resid(d):
        Rd = R @ g.so3_exp(d[IDX_TH])
        return np.concatenate([z - (x[0:3] + d[0:3]), g.so3_log(Rd.T @ R_z)])

    H = np.zeros((6, 15))
    for c in range(15):
        d = np.zeros(15)
        d[c] = 1e-6
        H[:, c] = -(resid(d) - resid(-d)) / 2e-6
    return np.concatenate([resid(np.zeros(15)), H.ravel()])


#: (name, kernel, twin, input maker, tolerance)
TWINS = [
    ("skew", k.skew, g.skew, lambda: (_vec(),), 0.0),
    ("mv3", k.mv3, np.matmul, lambda: (RNG.normal(size=(3, 3)), _vec()), 1e-15),
    ("mm3", k.mm3, np.matmul, lambda: (RNG.normal(size=(3, 3)), RNG.normal(size=(3, 3))), 1e-15),
    ("cross3", k.cross3, np.cross, lambda: (_vec(), _vec()), 1e-15),
    ("cholesky_into", _cholesky_kernel, np.linalg.cholesky, lambda: (_spd(6),), 1e-14),
    ("quat_to_rot", k.quat_to_rot, g.quat_to_rot, lambda: (_quat(),), 1e-15),
    ("quat_to_rot_into", _into(k.quat_to_rot_into, (3, 3)), g.quat_to_rot, lambda: (_quat(),), 1e-15),
    ("quat_mul", k.quat_mul, g.quat_mul, lambda: (_quat(), _quat()), 1e-15),
    ("quat_exp", k.quat_exp, g.quat_exp, lambda: (_vec(),), 1e-15),
    ("quat_exp small", k.quat_exp, g.quat_exp, lambda: (_small_rotation(),), 1e-15),
    ("quat_log", k.quat_log, lambda q: g.quat_log(q if q[0] >= 0 else -q), lambda: (_quat(),), 1e-14),
    ("quat_retract_into", _retract_kernel, lambda x, th: _unit(g.quat_mul(x[9:13], g.quat_exp(th))),
     lambda: (_state(), _vec()), 1e-15),
    ("ssa", k.ssa, g.ssa, lambda: (RNG.uniform(-20.0, 20.0),), 1e-15),
    ("half_sinc", k.half_sinc, lambda a: math.sin(0.5 * a) / a, lambda: (10.0 ** RNG.uniform(-7.9, 0.5),), 1e-15),
    ("ins_blocks_into", _blocks_kernel, _blocks_reference, lambda: (g.quat_to_rot(_quat()), _vec(9.0), _vec()), 1e-14),
    ("ins_mechanise_into", _ins_kernel, _ins_reference,
     lambda: (_state(), g.quat_to_rot(_quat()), _vec(9.0), _vec(), 0.004, 9.82), 1e-14),
    ("dvl_body_velocity", k.dvl_body_velocity, lambda z, Rd, w, l: Rd @ z - np.cross(w, l),
     lambda: (_vec(), g.quat_to_rot(_quat()), _vec(), _vec()), 1e-15),
    ("yaw_exact_row_into", _yaw_exact, g.yaw_jacobian, lambda: (g.quat_to_rot(_quat()),), 1e-12),
    ("yaw_paper_row_into", _yaw_paper, g.yaw_gradient_gibbs, lambda: (g.gibbs_from_quat(_quat()),), 1e-12),
    ("project_into", _project_kernel, _project_opencv, lambda: (_point_in_view(),), 1e-13),
    ("corner_rows_into", _corners_kernel, _corners_reference, _corner_case, 1e-12),
    ("pose_rows_into", _pose_kernel, _pose_reference, _pose_case, 1e-8),
]


def test_every_compiled_kernel_has_a_twin_here():
    public = set(k.__all__) - {n for n in k.__all__ if n.startswith(("AID_", "INS_"))} - {"eval_aid_into", "CAM_PARAMS"}
    assert public == {name.split()[0] for name, *_ in TWINS}


@pytest.mark.parametrize("name,kernel,twin,make,tol", TWINS, ids=[t[0] for t in TWINS])
def test_compiled_kernel_equals_its_twin(name, kernel, twin, make, tol):
    for _ in range(N):
        args = make()
        got = np.asarray(kernel(*args), dtype=float)
        want = np.asarray(twin(*args), dtype=float)
        assert got.shape == want.shape
        scale = max(1.0, float(np.max(np.abs(want))))
        np.testing.assert_allclose(got, want, rtol=0, atol=tol * scale, err_msg=name)
