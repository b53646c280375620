"""The shared sensor models: Jacobians against numerical differentiation, analytic cases,
the tag chain of eq. (1), Algorithm 1 and the noise conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vanav import geometry as g
from vanav.models import (
    DvlAid,
    DvlModel,
    GravityAid,
    HeadingAid,
    ImuModel,
    ImuSample,
    NavState,
    PositionAid,
    TagBundleModel,
    VelocityAid,
    gauss_markov_step,
)
from vanav.suite import default_suite


def _state(rng, roll_pitch_max=0.5):
    q = g.euler_to_quat(*rng.uniform(-roll_pitch_max, roll_pitch_max, 2), rng.uniform(-math.pi, math.pi))
    return NavState(rng.normal(0, 10, 3), rng.normal(0, 1, 3), rng.normal(0, 0.01, 3), q, rng.normal(0, 0.01, 3))


def _numeric_jacobian(aid, x, imu, eps=1e-6):
    H = np.zeros((aid.dim, 15))
    for i in range(15):
        dx = np.zeros(15)
        dx[i] = eps
        hp, hm = aid.predict(x.retract(dx), imu), aid.predict(x.retract(-dx), imu)
        d = hp - hm
        if aid.name.endswith("heading"):
            d = np.array([g.ssa(d[0])])
        H[:, i] = d / (2 * eps)
    return H


def _aids(rng):
    lever = rng.normal(0, 1, 3)
    R_d = g.euler_to_rot(*rng.uniform(-0.3, 0.3, 3))
    return [
        PositionAid(np.zeros(3), 0.01),
        PositionAid(np.zeros(3), [0.01, 0.02, 0.03], lever_arm=lever),
        VelocityAid(np.zeros(3), 1e-4),
        DvlAid(np.zeros(3), 1e-4, lever_arm=lever),
        DvlAid(np.zeros(3), 1e-4, lever_arm=lever, R_dvl_to_body=R_d),
        GravityAid(1e-3),
        HeadingAid(0.0, 1e-4),
    ]


@pytest.mark.parametrize("trial", range(20))
def test_every_aid_jacobian_matches_numerical_differentiation(trial):
    rng = np.random.default_rng(trial)
    x = _state(rng)
    imu = ImuSample(rng.normal(0, 1, 3) + [0, 0, -9.8], rng.normal(0, 0.3, 3))
    for aid in _aids(rng):
        np.testing.assert_allclose(aid.jacobian(x, imu), _numeric_jacobian(aid, x, imu), atol=2e-6, err_msg=type(aid).__name__)


def test_paper_heading_gradient_equals_exact_one_at_level_north():
    x = NavState(np.zeros(3), np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    exact = HeadingAid(0.0, 1e-4).jacobian(x)
    paper = HeadingAid(0.0, 1e-4, gradient="paper").jacobian(x)
    np.testing.assert_allclose(paper, exact, atol=1e-15)
    np.testing.assert_allclose(exact[0, 9:12], [0, 0, 1], atol=1e-15)


def test_heading_residual_wraps():
    x = NavState(np.zeros(3), np.zeros(3), np.zeros(3), g.euler_to_quat(0, 0, math.radians(179)), np.zeros(3))
    r = HeadingAid(math.radians(-179), 1e-4).residual(x)
    assert r[0] == pytest.approx(math.radians(2), abs=1e-12)


def test_dvl_on_a_yawing_vehicle_sees_the_lever_arm_velocity():
    # At rest but yawing at r: a DVL 1 m ahead of the centre moves to starboard at r m/s.
    r = 0.2
    x = NavState(np.zeros(3), np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    aid = DvlAid(np.zeros(3), 1e-4, lever_arm=[1.0, 0, 0])
    np.testing.assert_allclose(aid.predict(x, ImuSample(np.zeros(3), np.array([0, 0, r]))), [0, r, 0], atol=1e-15)


def test_dvl_eq4_recovers_body_velocity():
    rng = np.random.default_rng(3)
    model = DvlModel(lever_arm=np.array([0.8, 0.0, 0.35]), R_dvl_to_body=g.euler_to_rot(0.0, 0.0, math.radians(45)))
    v_b, w_b = rng.normal(0, 1, 3), rng.normal(0, 0.2, 3)
    z = model.measure(v_b, w_b)
    x = NavState(np.zeros(3), np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    np.testing.assert_allclose(model.aid(z).body_velocity(x, ImuSample(np.zeros(3), w_b)), v_b, atol=1e-14)


def test_dvl_acceptance_rules():
    m = DvlModel.from_config(default_suite().dvl)
    assert m.reject_reason(np.array([1.0, 0, 0]), True, 3.0) is None
    assert m.reject_reason(np.array([1.0, 0, 0]), False, 3.0) == "no_bottom_lock"
    assert m.reject_reason(np.array([3.76, 0, 0]), True, 3.0) == "over_speed"
    assert m.reject_reason(np.array([1.0, 0, 0]), True, 0.02) == "altitude"
    assert m.reject_reason(np.array([1.0, 0, 0]), True, 51.0) == "altitude"


def test_gravity_aid_has_zero_residual_for_a_vehicle_at_rest():
    rng = np.random.default_rng(4)
    x = _state(rng)
    f = x.R.T @ np.array([0, 0, -9.82]) + x.b_acc  # f = R^T (a - g), a = 0, plus the bias
    np.testing.assert_allclose(GravityAid(1e-3).residual(x, ImuSample(f, np.zeros(3))), 0.0, atol=1e-15)


def test_noise_given_as_scalar_axes_or_matrix():
    assert np.allclose(PositionAid(np.zeros(3), 2.0).R, 2 * np.eye(3))
    assert np.allclose(PositionAid(np.zeros(3), [1, 2, 3]).R, np.diag([1, 2, 3]))
    with pytest.raises(ValueError):
        PositionAid(np.zeros(3), -1.0)
    with pytest.raises(ValueError):
        PositionAid(np.zeros(3), [1, 2])


# --- the tag chain -----------------------------------------------------------------------
def _level_facing(model, d, y_right=0.0):
    """A level vehicle looking straight at the bundle from d m out, y_right m to the right of tag 0."""
    yaw = model.facing_yaw
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    return -d * fwd + y_right * right, g.euler_to_rot(0.0, 0.0, yaw)


def test_tag_chain_of_a_vehicle_facing_the_bundle_is_analytic():
    # Camera at the body origin: the camera looks along tag z, its axes are the tag's axes,
    # and it sits d metres out on the tag's -z axis (eq. (1), Fig. 3).
    model = TagBundleModel(t_b_cam=np.zeros(3))
    assert math.degrees(model.facing_yaw) == pytest.approx(41.5)  # psi_off = 228.5 deg
    p, R = _level_facing(model, 12.0, y_right=1.0)
    R_ct, t_ct = model.camera_pose(p, R)
    np.testing.assert_allclose(R_ct, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t_ct, [1.0, 0.0, -12.0], atol=1e-12)
    # and the chain maps the measurement back to the body pose
    p2, R2 = model.body_pose(R_ct, t_ct)
    np.testing.assert_allclose(p2, p, atol=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)


def test_tag_chain_round_trip_with_extrinsics():
    rng = np.random.default_rng(5)
    model = TagBundleModel.from_config(default_suite().tags, default_suite().camera)
    for _ in range(20):
        x = _state(rng)
        R_ct, t_ct = model.camera_pose(x.p, x.R)
        p, R = model.body_pose(R_ct, t_ct)
        np.testing.assert_allclose(p, x.p, atol=1e-10)
        np.testing.assert_allclose(R, x.R, atol=1e-12)


def test_camera_offset_moves_the_body_not_the_camera():
    # t_b_cam = body origin in the camera frame: the default puts the body 0.31 m below the camera.
    model = TagBundleModel()
    p, R = model.body_pose(np.eye(3), np.array([0.0, 0.0, -10.0]))
    cam_n = model.R_tag_n @ np.array([0.0, 0.0, -10.0])
    assert p[2] - cam_n[2] == pytest.approx(0.3115, abs=1e-12)


def test_algorithm1_acceptance():
    model = TagBundleModel.from_config(default_suite().tags)
    assert model.reject_reason(np.array([1.0, 0.0, -19.9]), 3) is None
    assert model.reject_reason(np.array([1.0, 0.0, -19.99]), 2) == "too_far"  # sqrt(1 + 19.99^2) > 20
    assert model.reject_reason(np.array([0.0, 0.0, -5.0]), 1) == "too_few_tags"
    assert model.reject_reason(np.array([0.0, 50.0, -5.0]), 2) is None  # only x and z count
    assert model.known_ids([0, 2, 17, 1]) == [0, 2, 1]


def test_tag_aids_use_suite_sigmas_or_propagated_covariance():
    model = TagBundleModel.from_config(default_suite().tags)
    p, R = _level_facing(model, 10.0)
    R_ct, t_ct = model.camera_pose(p, R)
    pos, head = model.aids(R_ct, t_ct)
    np.testing.assert_allclose(pos.z, p, atol=1e-12)
    assert head.z[0] == pytest.approx(model.facing_yaw)
    assert pos.R[0, 0] == pytest.approx(0.01) and head.R[0, 0] == pytest.approx(math.radians(1) ** 2)
    cov = np.diag([0.01, 0.01, 0.04, 1e-4, 1e-4, 1e-5])
    pos2, head2 = model.aids(R_ct, t_ct, cov, use_front_end_cov=True)
    assert not np.allclose(pos2.R, pos.R)


def test_tag_aids_of_a_stack_follow_eq_1_pose_by_pose():
    """The stacked chain (used for a whole tag_pose.csv at once) against eq. (1) written out for
    each pose, and the yaw variance against a numerical yaw derivative."""
    rng = np.random.default_rng(11)
    model = TagBundleModel.from_config(default_suite().tags, default_suite().camera)
    n = 7
    R_ct = np.stack([g.so3_exp(rng.normal(0, 0.5, 3)) for _ in range(n)])
    t_ct = rng.normal(0, 3, (n, 3))
    A = rng.normal(0, 1, (n, 6, 6))
    cov = 1e-4 * (A @ np.swapaxes(A, 1, 2) + np.eye(6))
    pairs = model.aids_many(R_ct, t_ct, cov, use_front_end_cov=True)
    R_tn, R_bc, t_bc = model.R_tag_n, model.R_b_cam, model.t_b_cam
    for i, (pos, head) in enumerate(pairs):
        R_bn = R_tn @ R_ct[i] @ R_bc
        np.testing.assert_allclose(pos.z, R_tn @ (R_ct[i] @ t_bc + t_ct[i]), atol=1e-12)
        assert head.z[0] == pytest.approx(math.atan2(R_bn[1, 0], R_bn[0, 0]), abs=1e-12)
        C_b = model.body_pose_covariance(R_ct[i], cov[i])
        np.testing.assert_allclose(pos.R, C_b[:3, :3], rtol=1e-12, atol=1e-18)
        h = 1e-6
        J = np.array([(g.rot_to_euler(R_bn @ g.so3_exp(h * e))[2] - g.rot_to_euler(R_bn @ g.so3_exp(-h * e))[2]) / (2 * h)
                      for e in np.eye(3)])
        assert head.R[0, 0] == pytest.approx(J @ C_b[3:, 3:] @ J, rel=1e-6)
    one = model.aids(R_ct[3], t_ct[3], cov[3], use_front_end_cov=True)
    np.testing.assert_allclose(one[0].z, pairs[3][0].z, rtol=0, atol=0)


@pytest.mark.slow
def test_body_pose_covariance_matches_monte_carlo():
    rng = np.random.default_rng(6)
    model = TagBundleModel.from_config(default_suite().tags, default_suite().camera)
    x = _state(rng, 0.1)
    R_ct, t_ct = model.camera_pose(x.p, x.R)
    A = rng.normal(0, 1, (6, 6))
    cov = 1e-4 * (A @ A.T + np.eye(6))
    n = 20000
    e = rng.multivariate_normal(np.zeros(6), cov, n)
    errs = np.empty((n, 6))
    for i in range(n):
        p, R = model.body_pose(R_ct @ g.so3_exp(e[i, 3:]), t_ct + e[i, :3])
        errs[i, :3] = p - x.p
        errs[i, 3:] = g.so3_log(x.R.T @ R)
    pred = model.body_pose_covariance(R_ct, cov)
    sample = np.cov(errs.T)
    np.testing.assert_allclose(np.sqrt(np.diag(sample)), np.sqrt(np.diag(pred)), rtol=0.05)


# --- IMU -------------------------------------------------------------------------------------
def test_imu_frame_rotation_round_trip_and_yaw_pi_mount():
    m = ImuModel.from_config(default_suite().imu.__class__(rotation_rpy_deg=(0.0, 0.0, 180.0)))
    f_b, w_b = m.to_body(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(f_b, [-1.0, -2.0, 3.0], atol=1e-12)
    f_i, w_i = m.from_body(f_b, w_b)
    np.testing.assert_allclose(w_i, [0.1, 0.2, 0.3], atol=1e-12)


def test_gauss_markov_discretisation_has_the_stationary_variance():
    T, q, h = 100.0, 1e-3, 0.004
    phi, s = gauss_markov_step(T, q, h)
    assert phi == pytest.approx(math.exp(-h / T))
    assert s**2 / (1 - phi**2) == pytest.approx(q * q * T / 2, rel=1e-12)


def test_imu_range_check():
    m = ImuModel.from_config(default_suite().imu)
    ok = m.in_range(np.array([[0, 0, -9.8], [0, 0, -90.0]]), np.array([[0, 0, 0.1], [0, 0, 0.1]]))
    assert ok.tolist() == [True, False]


def test_a_dvl_sample_s_own_covariance_is_its_noise_unless_the_suite_fixes_it():
    import dataclasses

    import vanav
    from vanav.measurements import collect_measurements
    from vanav.streams import DVL_COV_COLUMNS, Table

    ds = vanav.simulate("exp2", seed=1).between(60.0, 61.0)
    d = ds.dvl
    C = np.array([[4e-4, 1e-5, 0.0], [1e-5, 9e-4, 2e-5], [0.0, 2e-5, 2.5e-3]])
    iu = np.triu_indices(3)
    tab = Table(d.columns + DVL_COV_COLUMNS, np.column_stack([d.data, np.tile(C[iu], (len(d), 1))]))
    with_cov = dataclasses.replace(ds, dvl=tab)
    items, _, _ = collect_measurements(with_cov, ("dvl",))
    assert items and all(np.array_equal(a.R, C) for _, a in items)
    fixed = dataclasses.replace(with_cov, suite=ds.suite.replace(dvl=dataclasses.replace(ds.suite.dvl, covariance="fixed")))
    items, _, _ = collect_measurements(fixed, ("dvl",))
    assert all(np.allclose(a.R, np.eye(3) * ds.suite.dvl.sigma_m_s ** 2) for _, a in items)
