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
]


def test_every_compiled_kernel_has_a_twin_here():
    public = set(k.__all__) - {n for n in k.__all__ if n.startswith(("AID_", "INS_"))} - {"eval_aid_into"}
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
