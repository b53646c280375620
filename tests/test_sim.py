"""The harbor simulator: consistent truth, sensor statistics as configured, the paper's scenarios."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import vanav
from vanav import geometry as g
from vanav.earth import gravity, llh_to_ned
from vanav.models import DvlModel, TagBundleModel
from vanav.sim import SCENARIOS, SensorSettings, simulation_suite, trajectory
from vanav.sim.sensors import simulate_imu
from vanav.sim.trajectory import HarborTrajectory, SmoothSteps

QUIET = SensorSettings(imu_jitter_s=0.0, accel_bias0_sigma=0.0, gyro_bias0_sigma=0.0)


def _noiseless_suite():
    s = simulation_suite()
    imu = dataclasses.replace(s.imu, accel_noise_density=0.0, gyro_noise_density=0.0, accel_random_walk=0.0, gyro_random_walk=0.0)
    return s.replace(imu=imu)


def _strapdown(t, f_b, w_b, p0, v0, q0, g_mag):
    """An independent second-order strapdown integrator (trapezoidal in f and w)."""
    n = t.size
    p, v, q = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 4))
    p[0], v[0], q[0] = p0, v0, q0
    gn = np.array([0.0, 0.0, g_mag])
    for k in range(n - 1):
        h = t[k + 1] - t[k]
        q[k + 1] = g.quat_propagate(q[k], 0.5 * (w_b[k] + w_b[k + 1]), h)
        a0 = g.quat_to_rot(q[k]) @ f_b[k] + gn
        a1 = g.quat_to_rot(q[k + 1]) @ f_b[k + 1] + gn
        v[k + 1] = v[k] + 0.5 * h * (a0 + a1)
        p[k + 1] = p[k] + 0.5 * h * (v[k] + v[k + 1])
    return p, v, q


def test_noiseless_imu_integrated_reproduces_the_truth():
    suite = _noiseless_suite()
    traj = trajectory("exp1-s3", suite)
    imu, truth, _, _ = simulate_imu(traj, suite, 60.0, np.random.default_rng(0), QUIET)
    f_b = imu[["ax", "ay", "az"]] @ suite.imu.R_imu_to_body.T  # the yaw = pi mount undone
    w_b = imu[["wx", "wy", "wz"]] @ suite.imu.R_imu_to_body.T
    p, v, q = _strapdown(imu.t, f_b, w_b, truth.p[0], truth.v[0], truth.q[0], traj.g)
    att_err = np.degrees(np.linalg.norm(g.quat_log(g.quat_mul(g.quat_conj(truth.q), q)), axis=1))
    assert att_err.max() < 1e-3  # deg after 60 s
    assert np.abs(v - truth.v).max() < 1e-3  # m/s
    assert np.abs(p - truth.p).max() < 0.02  # m after 60 s of free inertial navigation


def test_truth_derivatives_are_consistent():
    traj = trajectory("exp2")
    t = np.linspace(1.0, 179.0, 400)
    h = 1e-4
    s, sp, sm = traj.sample(t), traj.sample(t + h), traj.sample(t - h)
    np.testing.assert_allclose((sp.p - sm.p) / (2 * h), s.v, atol=1e-6)
    np.testing.assert_allclose((sp.v - sm.v) / (2 * h), s.a, atol=1e-5)
    # body rate: q(t+h) = q(t-h) (x) Exp(2 h w_b)
    w_num = g.quat_log(g.quat_mul(g.quat_conj(sm.q), sp.q)) / (2 * h)
    np.testing.assert_allclose(w_num, s.w_b, atol=1e-6)
    # specific force
    np.testing.assert_allclose(np.einsum("nij,nj->ni", s.R, s.f_b) + [0, 0, traj.g], s.a, atol=1e-12)


def test_exp1_s3_motion_is_an_otter_in_a_harbor():
    traj = trajectory("exp1-s3")
    s = traj.sample(np.arange(0.0, 180.0, 0.1))
    u = s.v_b[:, 0]
    assert u.min() > -0.6 and u.max() > 2.0  # surge -0.5 to 1 m/s with a burst over 2 m/s
    assert u[np.arange(0, 1800) < 1450].max() < 1.5
    assert np.degrees(np.abs(s.euler[:, :2])).max() < 10.0  # waves: a few degrees
    assert 1.0 < np.degrees(np.abs(s.euler[:, 0])).max()
    assert np.abs(s.p[:, 2]).max() < 0.1  # heave of centimetres


def test_static_imu_noise_matches_the_configured_densities():
    suite = simulation_suite()
    imu_cfg = dataclasses.replace(suite.imu, accel_random_walk=0.0, gyro_random_walk=0.0)
    suite = suite.replace(imu=imu_cfg)
    still = HarborTrajectory(SmoothSteps(0.0), SmoothSteps(0.3), (0.0, 0.0, 0.0), 200.0, g=gravity(suite.site.latitude_rad))
    imu, truth, _, _ = simulate_imu(still, suite, 200.0, np.random.default_rng(1), QUIET)
    h = 1.0 / imu_cfg.rate_hz
    f = imu[["ax", "ay", "az"]] @ suite.imu.R_imu_to_body.T - truth.f_b
    w = imu[["wx", "wy", "wz"]] @ suite.imu.R_imu_to_body.T - truth.w_b
    np.testing.assert_allclose(f.std(axis=0), imu_cfg.accel_noise_density / math.sqrt(h), rtol=0.1)
    np.testing.assert_allclose(w.std(axis=0), imu_cfg.gyro_noise_density / math.sqrt(h), rtol=0.1)
    # Allan deviation of white noise at tau = 1 s equals the noise density.
    m = int(round(1.0 / h))
    means = w[: (len(w) // m) * m].reshape(-1, m, 3).mean(axis=1)
    adev = np.sqrt(0.5 * np.mean(np.diff(means, axis=0) ** 2, axis=0))
    np.testing.assert_allclose(adev, imu_cfg.gyro_noise_density, rtol=0.1)


def test_gauss_markov_biases_have_the_configured_stationary_spread():
    suite = simulation_suite()
    cfg = dataclasses.replace(suite.imu, t_acc_s=2.0, t_gyro_s=2.0)
    st = dataclasses.replace(QUIET, accel_bias0_sigma=cfg.accel_random_walk, gyro_bias0_sigma=cfg.gyro_random_walk)
    still = HarborTrajectory(SmoothSteps(0.0), SmoothSteps(0.0), (0.0, 0.0, 0.0), 400.0)
    _, _, b_acc, b_gyr = simulate_imu(still, suite.replace(imu=cfg), 400.0, np.random.default_rng(2), st)
    # stationary sigma of b' = -b/T + w: q sqrt(T/2)
    assert b_gyr[2500:].std() == pytest.approx(cfg.gyro_random_walk * math.sqrt(1.0), rel=0.1)
    assert b_acc[2500:].std() == pytest.approx(cfg.accel_random_walk * math.sqrt(1.0), rel=0.1)


@pytest.mark.slow
def test_same_seed_same_mission_other_seed_other_noise(sim):
    a, b, c = sim("exp2", 0), vanav.simulate("exp2", seed=0), sim("exp2", 1)
    assert a.equals(b)
    assert not np.array_equal(a.imu.data, c.imu.data)
    # the same manoeuvre (the truth is sampled at each run's own jittered IMU times)
    np.testing.assert_allclose(np.interp(c.truth.t, a.truth.t, a.truth["n"]), c.truth["n"], atol=1e-3)


def test_exp2_is_the_first_150_s_of_scenario_3(sim):
    s3, e2 = sim("exp1-s3"), sim("exp2")
    assert e2.duration == pytest.approx(150.0, abs=0.01) and s3.duration == pytest.approx(180.0, abs=0.01)
    assert s3.between(0.0, 150.0).imu.equals(e2.imu)
    assert s3.between(0.0, 150.0).dvl.equals(e2.dvl)
    assert s3.tag_pose is None and e2.tag_pose is not None  # experiment 1 is DVL + gyro only


def test_dvl_rate_noise_and_lever_arm(sim):
    ds = sim("exp1-s1")
    dt = np.diff(ds.dvl.t)
    assert 1 / 15.5 < dt.min() and dt.max() < 1 / 3.5
    model = DvlModel.from_config(ds.suite.dvl)
    traj = trajectory("exp1-s1")
    s = traj.sample(ds.dvl.t)
    ideal = model.measure(s.v_b, s.w_b)
    ok = ds.dvl["valid"] == 1
    err = ds.dvl[["vx", "vy", "vz"]][ok] - ideal[ok]
    # white noise plus the constant scale/misalignment errors, inside the suite's stated budget
    np.testing.assert_allclose(err.std(axis=0), SensorSettings().dvl_white_sigma_m_s, rtol=0.15)
    assert np.all(err.std(axis=0) < ds.suite.dvl.sigma_m_s)
    # the lever arm matters: the point velocity differs from the body-origin one in turns
    assert np.abs(ideal - s.v_b).max() > 0.02
    alt = ds.dvl["altitude"][ok]
    assert 0.2 <= alt.min() and alt.max() <= 8.5


@pytest.mark.parametrize("name, window, low, high", [("exp1-s1", (0, 180), 0.0, 0.04), ("exp1-s2", (0, 40), 0.45, 0.75),
                                                     ("exp1-s2", (45, 180), 0.0, 0.04), ("exp1-s3", (150, 180), 0.45, 0.75)])
def test_dvl_outlier_schedule(sim, name, window, low, high):
    dvl = sim(name).dvl
    sel = (dvl.t >= window[0]) & (dvl.t < window[1])
    frac = float(np.mean(dvl["valid"][sel] == 0))
    assert low <= frac <= high


def test_tag_poses_only_in_view_and_with_honest_covariance(sim):
    ds = sim("exp2")
    model = TagBundleModel.from_config(ds.suite.tags, ds.suite.camera)
    tp = ds.tag_pose
    traj = trajectory("exp2")
    s = traj.sample(tp.t)
    n = tp["n_tags"]
    assert set(np.unique(n)) <= {1.0, 2.0, 3.0} and np.mean(n == 1) > 0.01
    iu = np.triu_indices(6)
    nees = []
    for k in range(len(tp)):
        R_ct, t_ct = model.camera_pose(s.p[k], s.R[k])
        assert math.hypot(t_ct[0], t_ct[2]) < 32.0  # nothing is detected far beyond the tag range
        q = tp[["qw", "qx", "qy", "qz"]][k]
        e = np.concatenate([tp[["x", "y", "z"]][k] - t_ct, g.so3_log(R_ct.T @ g.quat_to_rot(q))])
        cov = np.zeros((6, 6))
        cov[iu] = tp.data[k, 9:]
        cov = cov + np.triu(cov, 1).T
        nees.append(e @ np.linalg.solve(cov, e))
    assert np.mean(nees) == pytest.approx(6.0, rel=0.1)  # NEES of the pose covariance ~ its dimension


def test_exp2_has_42_s_without_accepted_tags_then_tag_aiding(sim):
    ds = sim("exp2")
    model = TagBundleModel.from_config(ds.suite.tags, ds.suite.camera)
    acc = np.array([model.reject_reason(r[1:4], int(r[8])) is None for r in ds.tag_pose.data])
    t_acc = ds.tag_pose.t[acc]
    assert 38.0 <= t_acc[0] <= 46.0
    assert len(t_acc) > 1000  # about 15 Hz while the bundle is in view
    drop = sim("exp2-dropout").tag_pose
    assert drop.t.max() < 110.0
    assert sim("exp2-dropout").between(0, 110).tag_pose.equals(ds.between(0, 110).tag_pose)


def test_gnss_and_rtk_are_near_truth(sim):
    ds = sim("exp2")
    mu0, l0, h0 = ds.suite.site.origin_rad()
    p = llh_to_ned(np.radians(ds.gnss["lat_deg"]), np.radians(ds.gnss["lon_deg"]), ds.gnss["alt_m"], mu0, l0, h0)
    s = trajectory("exp2").sample(ds.gnss.t)
    assert np.std(p - s.p) == pytest.approx(1.5, rel=0.15)
    truth_at = np.column_stack([np.interp(ds.rtk.t, ds.truth.t, ds.truth[c]) for c in ("n", "e")])
    assert np.sqrt(np.mean(np.sum((ds.rtk[["n", "e"]] - truth_at) ** 2, axis=1))) == pytest.approx(0.056, rel=0.1)


def test_every_scenario_is_listed_and_simulates():
    assert list(SCENARIOS) == ["exp1-s1", "exp1-s2", "exp1-s3", "exp2", "exp2-dropout", "exp1-partial-lock", "exp1-shoal", "harbor-tour", "station-2h"]
    with pytest.raises(vanav.InputError, match="unknown scenario 'exp3'"):
        vanav.simulate("exp3")


def test_long_schedules_are_the_same_function_summed_faster():
    """A two-hour schedule (hundreds of steps) is evaluated step by step only where each ramps;
    against the plain sum over every step it agrees to rounding, derivatives included."""
    from vanav.sim.trajectory import SmoothSteps, _smoothstep

    steps = tuple((60.0 * k + 20.0, 6.0 + k % 3, 0.25 * (-1) ** k) for k in range(80))
    sched = SmoothSteps(0.3, steps)
    t = np.linspace(-5.0, 5000.0, 100_001)
    got = sched.eval(t)
    x, dx, ddx = np.full_like(t, 0.3), np.zeros_like(t), np.zeros_like(t)
    for t_k, T, d in steps:
        s, ds, dds = _smoothstep((t - t_k) / T)
        x, dx, ddx = x + d * s, dx + d * ds / T, ddx + d * dds / (T * T)
    for a, b in zip(got, (x, dx, ddx)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_the_two_hour_station_keeps_its_station():
    """station-2h: 8 m off the quay facing the tags for two hours, creeping in and out each minute."""
    from vanav.sim.scenarios import scenario_trajectory

    traj = scenario_trajectory("station-2h")
    s = traj.sample(np.arange(0.0, 7200.0, 7.0))
    dist = np.linalg.norm(s.p[:, :2], axis=1)  # from the bundle at the NED origin
    assert 5.0 < dist.min() and dist.max() < 11.0
    assert np.max(np.abs(np.linalg.norm(s.v[:, :2], axis=1))) < 0.4
