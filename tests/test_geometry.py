"""Geometry identities, checked on random rotations and against SciPy as an independent reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from vanav import geometry as g

unit = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda t: np.linalg.norm(t) > 0.1).map(lambda t: np.array(t) / np.linalg.norm(t))
vecs = st.tuples(unit, unit, unit).map(np.array)


@given(quats)
def test_rotation_matrix_is_orthonormal_and_matches_scipy(q):
    R = g.quat_to_rot(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    ref = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # SciPy is scalar-last
    np.testing.assert_allclose(R, ref, atol=1e-12)


@given(quats, quats)
def test_hamilton_product_composes_rotations(p, q):
    np.testing.assert_allclose(g.quat_to_rot(g.quat_mul(p, q)), g.quat_to_rot(p) @ g.quat_to_rot(q), atol=1e-12)


@given(quats)
def test_conjugate_is_inverse(q):
    np.testing.assert_allclose(g.quat_mul(q, g.quat_conj(q)), [1, 0, 0, 0], atol=1e-12)


@given(quats)
def test_quaternion_matrix_round_trip(q):
    q2 = g.rot_to_quat(g.quat_to_rot(q))
    assert min(np.abs(q2 - q).max(), np.abs(q2 + q).max()) < 1e-10


@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.14, 3.14))
def test_euler_round_trip_and_zyx_order(roll, pitch, yaw):
    R = g.euler_to_rot(roll, pitch, yaw)
    np.testing.assert_allclose(R, g.rot_z(yaw) @ g.rot_y(pitch) @ g.rot_x(roll), atol=1e-12)
    np.testing.assert_allclose(g.rot_to_euler(R), [roll, pitch, yaw], atol=1e-9)
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)


@given(vecs.map(lambda v: 3.0 * v))
def test_exp_log_round_trip_and_scipy_rotvec(theta):
    if np.linalg.norm(theta) >= np.pi:
        theta = theta / np.linalg.norm(theta) * 3.0
    np.testing.assert_allclose(g.quat_log(g.quat_exp(theta)), theta, atol=1e-10)
    np.testing.assert_allclose(g.so3_exp(theta), Rotation.from_rotvec(theta).as_matrix(), atol=1e-12)


def test_exp_near_zero_is_first_order():
    th = np.array([1e-10, -2e-10, 3e-10])
    np.testing.assert_allclose(g.quat_exp(th), [1.0, *(0.5 * th)], atol=1e-20)
    np.testing.assert_allclose(g.quat_log(g.quat_exp(th)), th, rtol=1e-9)


@given(quats, vecs, st.floats(1e-4, 0.1))
def test_quaternion_propagation_is_the_matrix_exponential(q, w, h):
    w = 2.0 * w
    ref = expm(h * g.t_quat(w)) @ q  # Algorithm 2: q <- expm(h T(w)) q
    np.testing.assert_allclose(g.quat_propagate(q, w, h), ref / np.linalg.norm(ref), atol=1e-12)


@given(vecs, vecs)
def test_skew_is_cross_product(v, u):
    np.testing.assert_allclose(g.skew(v) @ u, np.cross(v, u), atol=1e-15)
    np.testing.assert_allclose(g.skew(v).T, -g.skew(v))


@given(quats)
def test_gibbs_round_trip_eq_11(q):
    q = q if q[0] > 0 else -q
    if q[0] < 1e-3:
        return
    a = g.gibbs_from_quat(q)
    np.testing.assert_allclose(g.quat_from_gibbs(a), q, atol=1e-10)


@given(quats)
def test_yaw_of_gibbs_vector_is_euler_yaw(q):
    q = q if q[0] > 0 else -q
    if q[0] < 1e-3 or abs(g.quat_to_rot(q)[2, 0]) > 0.99:  # yaw undefined at pitch +-90 deg
        return
    assert g.ssa(g.yaw_from_gibbs(g.gibbs_from_quat(q)) - g.quat_to_euler(q)[2]) == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=50)
@given(quats)
def test_eq27_gradient_is_derivative_of_yaw_wrt_gibbs_vector(q):
    q = q if q[0] > 0 else -q
    if q[0] < 0.2 or abs(g.quat_to_rot(q)[2, 0]) > 0.95:  # yaw ill-defined near pitch +-90 deg
        return
    a = g.gibbs_from_quat(q)
    eps = 1e-6
    num = np.array([g.ssa(g.yaw_from_gibbs(a + eps * e) - g.yaw_from_gibbs(a - eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(g.yaw_gradient_gibbs(a), num, atol=1e-6)


@settings(max_examples=50)
@given(quats)
def test_exact_yaw_jacobian_matches_body_perturbation(q):
    R = g.quat_to_rot(q)
    if abs(R[2, 0]) > 0.95:  # near gimbal lock yaw is ill-defined
        return
    eps = 1e-6
    yaw = lambda dth: g.rot_to_euler(R @ g.so3_exp(dth))[2]
    num = np.array([g.ssa(yaw(eps * e) - yaw(-eps * e)) / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(g.yaw_jacobian(R), num, atol=1e-6)


def test_paper_gradient_shrinks_with_yaw_as_cos_squared_half_yaw():
    for psi in np.radians([0.0, 45.0, 90.0, 170.0]):
        a = g.gibbs_from_quat(g.euler_to_quat(0.0, 0.0, psi))
        assert g.yaw_gradient_gibbs(a)[2] == pytest.approx(np.cos(psi / 2) ** 2, rel=1e-12)
        assert g.yaw_jacobian(g.euler_to_rot(0.0, 0.0, psi))[2] == pytest.approx(1.0, rel=1e-12)


@given(st.floats(-100.0, 100.0))
def test_ssa_wraps_into_half_open_interval(a):
    w = g.ssa(a)
    assert -np.pi < w <= np.pi
    assert np.cos(w) == pytest.approx(np.cos(a), abs=1e-9) and np.sin(w) == pytest.approx(np.sin(a), abs=1e-9)


def test_ssa_of_pi_is_pi():
    assert g.ssa(np.pi) == pytest.approx(np.pi)
    assert g.ssa(-np.pi) == pytest.approx(np.pi)


def test_stacked_inputs_broadcast():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = g.quat_to_rot(q)
    assert R.shape == (5, 3, 3)
    for i in range(5):
        np.testing.assert_allclose(R[i], g.quat_to_rot(q[i]))
    np.testing.assert_allclose(g.rot_to_quat(R), g.quat_normalize(q), atol=1e-12)
