"""The factor-graph backends: factors against numerical differentiation, asynchronous
measurements, accuracy ordering and NEES consistency against the MEKF, DVL-only agreement with
the MEKF's dead reckoning, robust noise, and surviving the smoother's failure modes."""

from __future__ import annotations

import dataclasses
import warnings

import gtsam
import numpy as np
import pytest

import vanav
from vanav.errors import InputError
from vanav.streams import Table
from vanav.filters import run_mekf
from vanav.graph import GraphConfig, run_batch, run_fixed_lag
from vanav.graph.gtsam_shims import state_vector, to_bias, to_pose
from vanav.graph.problem import build_problem
from vanav.models import DvlModel
from vanav.sim import trajectory as truth_trajectory
from vanav.sim.sensors import SensorSettings
from vanav.stats import nees_band

SEEDS = range(4)  # 4 seeds x 148 grid times; the NEES band below is for 4 (it widens as they fall)
GRID = np.arange(1.0, 149.0, 1.0)


def _retract(x, d):
    pose = to_pose(x).retract(d[0:6])
    return state_vector(pose, x[3:6] + d[6:9], to_bias(x).retract(d[9:15]))


def _truth_states(ds, traj, t):
    """Exact states at times ``t``: the manoeuvre's kinematics, the simulated biases interpolated."""
    s = traj.sample(t)
    tr = ds.truth
    ba = np.column_stack([np.interp(t, tr.t, tr[c]) for c in ("bax", "bay", "baz")])
    bg = np.column_stack([np.interp(t, tr.t, tr[c]) for c in ("bgx", "bgy", "bgz")])
    return np.column_stack([s.p, s.v, ba, s.q, bg])


#: each tag factor and the sensors it gives (beside the DVL's)
TAG_SENSORS = {"bundle-pose": ("tag_position", "tag_heading"), "corners": ("tag_corners",), "full-pose": ("tag_pose",)}


#: everything the calibration vector can hold: the DVL's, both clocks, the camera's T_b^cam, the lever arm
_ALL_CAL = dict(clock_offsets="estimate", camera_extrinsics="estimate", dvl_lever_arm="estimate")


@pytest.fixture(scope="module", params=[*TAG_SENSORS, "corners+calibration"])
def short_problem(request):
    ds = vanav.simulate("exp2", seed=1).between(50.0, 58.0)
    kind = request.param.split("+")[0]
    cfg = GraphConfig(tag_factor=kind, huber={"tag_corners": 0.0}, **(_ALL_CAL if "+" in request.param else {}))
    prob = build_problem(ds, cfg)
    ds_tr = run_mekf(ds)
    xk = ds_tr.x[np.searchsorted(ds_tr.t, prob.kf_t - 1e-9)].copy()
    return prob, xk, TAG_SENSORS[kind]


def test_factor_jacobians_match_numerical_differentiation(short_problem):
    """Every factor's Jacobian (the keyframe's tangents and the calibration vector) against central
    differences of its own residual, for each tag factor: bundle pose, the corners, the 6-DoF pose;
    and the corners with everything estimated (clock offsets, camera extrinsics, lever arm)."""
    prob, xk, tag_sensors = short_problem
    m = prob.meas
    assert prob.cal_sigma is not None and {"dvl", *tag_sensors} == set(m.sensor)
    cal = np.array([0.002, -0.001, 0.003, 0.001, -0.002, 0.0015])
    if prob.n_cal > 6:  # offsets of 30 / 20 ms, a 1-deg / 3-cm camera, a 4-cm lever-arm error
        assert prob.n_cal == 6 + 2 + 6 + 3 and prob.clocks == ("dvl", "camera")
        cal = np.concatenate([cal, [0.03, 0.02], np.radians([0.5, -0.6, 0.5]), [0.03, -0.02, 0.01], [0.04, -0.02, 0.01]])
    nc = 15 + cal.size
    A, b, e2, wt, dim = prob.linearize(xk, cal=cal)
    assert np.all(dim > 0) and np.all(wt == 1.0)
    np.testing.assert_allclose(e2, np.sum(b**2, axis=1))
    np.testing.assert_array_equal(dim, [{"tag_corners": 8, "tag_pose": 6, "tag_heading": 1}.get(s, 3) for s in m.sensor])
    worst = {}
    for e in range(0, len(m), 7):
        k, d = m.anchor[e], dim[e]
        sub = m.subset([e])
        N = np.zeros((d, nc))
        for c in range(nc):
            r = []
            for sgn in (1.0, -1.0):
                dd = np.zeros(nc)
                dd[c] = sgn * 1e-6
                xp = xk.copy()
                xp[k] = _retract(xk[k], dd[:15])
                r.append(prob.linearize(xp, sub, want_jac=False, cal=cal + dd[15:])[1][0, :d])
            N[:, c] = -(r[0] - r[1]) / 2e-6  # b = L^-1 (z - h): A = -db/dx
        scale = max(1.0, np.abs(N).max())
        worst[m.sensor[e]] = max(worst.get(m.sensor[e], 0.0), np.abs(N - A[e, :d]).max() / scale)
    # exact but for the second-order transition over the <= 0.1 s to the measurement (<= 0.35 s
    # anchored early for a clock offset)
    assert all(worst[s] < 1e-3 for s in tag_sensors) and worst["dvl"] < 5e-3, worst


def test_a_ping_40ms_after_a_keyframe_is_predicted_at_its_own_time():
    """A noise-free DVL ping 40 ms after a keyframe, while the vehicle accelerates and turns:
    the factor's residual at the true keyframe state is at the IMU-noise level, where tying the
    ping to the keyframe's own state (no propagation) is off by the motion of those 40 ms."""
    ds = vanav.simulate("exp2", seed=0, settings=SensorSettings(dvl_scale_sigma=0.0, dvl_misalignment_sigma_rad=0.0))
    ds = ds.between(150.0 - 10.0, 150.0)  # the hard acceleration at the end
    prob = build_problem(ds, GraphConfig(dvl_calibration="off"))
    truth = truth_trajectory("exp2", ds.suite)
    dvl = DvlModel.from_config(ds.suite.dvl)
    ks = np.arange(10, prob.K - 2, 7)
    t_m = prob.kf_t[ks] + 0.040
    s = truth.sample(t_m)
    z = dvl.measure(s.v_b, s.w_b)
    xk = _truth_states(ds, truth, prob.kf_t)
    m = prob.meas.subset(np.flatnonzero(prob.meas.sensor == "dvl")[: ks.size])
    m.t[:] = t_m
    m.anchor[:] = ks
    m.z[:] = z
    _, b, *_ = prob.linearize(xk, m, want_jac=False)
    sigma = np.sqrt(m.R[0, 0, 0])
    resid = np.abs(b) * sigma  # back to m/s
    # naive: the same pings tied to the keyframe time itself
    m0 = m.subset(slice(None))
    m0.t[:] = prob.kf_t[ks]
    _, b0, *_ = prob.linearize(xk, m0, want_jac=False)
    naive = np.abs(b0) * sigma
    assert np.max(resid) < 1e-3, np.max(resid)  # IMU white noise over 40 ms: ~1e-4 m/s
    assert np.median(np.max(naive, axis=1)) > 3e-3  # what the shift would cost at 0.5 m/s^2


def _run_all(scenario: str):
    out = {"mekf": [], "fixed-lag": [], "fixed-lag-smoothed": [], "batch": []}
    nees = {k: [] for k in out}
    for seed in SEEDS:
        ds = vanav.simulate(scenario, seed=seed)
        m = run_mekf(ds)
        fl = run_fixed_lag(ds)
        b = run_batch(ds, init=m)
        for T in (m, fl, fl.variants["smoothed"], b):
            r = vanav.evaluate(T, ds.truth)
            out[T.backend].append(r.metrics["pos_rmse_m"])
            nees[T.backend].append(r.nees[np.clip(np.searchsorted(r.t, GRID), 0, r.t.size - 1)])
        assert fl.stats.smoother_restarts == 0 and b.stats.converged
    return {k: np.array(v) for k, v in out.items()}, {k: np.mean(v, axis=0) for k, v in nees.items()}


@pytest.fixture(scope="module", params=["exp2", "exp2-dropout"])
def seeds_run(request):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return request.param, *_run_all(request.param)


@pytest.mark.slow
def test_batch_beats_fixed_lag_beats_mekf_in_rmse(seeds_run):
    name, rmse, _ = seeds_run
    mean = {k: v.mean() for k, v in rmse.items()}
    # batch <= fixed-lag (online and smoothed) <= MEKF, each within 10 % (stated margin)
    assert mean["batch"] <= 1.1 * mean["fixed-lag-smoothed"], mean
    assert mean["fixed-lag-smoothed"] <= 1.1 * mean["fixed-lag"], mean
    assert mean["fixed-lag"] <= 1.1 * mean["mekf"], mean
    assert mean["batch"] < 0.6 * mean["mekf"], mean  # and the smoother is much better
    assert np.all(rmse["batch"] < 0.05), rmse["batch"]


@pytest.mark.slow
def test_mean_nees_of_each_backend_is_inside_the_95_band(seeds_run):
    name, _, anees = seeds_run
    lo, hi = nees_band(6, len(SEEDS))
    for backend, a in anees.items():
        assert lo < a.mean() < hi, (name, backend, a.mean(), (lo, hi))
        assert np.mean((a > lo) & (a < hi)) > 0.6, (name, backend)


@pytest.mark.slow
def test_dvl_only_stretch_agrees_with_mekf_dead_reckoning():
    ds = vanav.simulate("exp1-s2", seed=3).between(0.0, 90.0)
    m = run_mekf(ds)
    assert set(np.unique(m.mode)) <= {"dead-reckoning", "ins", "dvl"}
    for T in (run_batch(ds, init=m), run_fixed_lag(ds)):
        j = np.clip(np.searchsorted(m.t, T.t), 0, len(m) - 1)
        d = np.hypot(*(T.p[:, :2] - m.p[j, :2]).T)
        s = np.hypot(m.sigma[j, 0], m.sigma[j, 1])
        assert np.all(d[T.t > 1.0] < 3.0 * s[T.t > 1.0]), (T.backend, np.max(d / s))
        assert np.max(d) > 0.0


@pytest.mark.slow
def test_huber_noise_resists_unflagged_dvl_outliers():
    ds = vanav.simulate("exp2", seed=4).between(40.0, 100.0)
    rng = np.random.default_rng(0)
    dvl = ds.dvl.data.copy()
    bad = rng.random(len(dvl)) < 0.05
    dvl[bad, 1:4] += rng.normal(0.0, 0.4, (int(bad.sum()), 3))  # valid flag kept: the DVL does not know
    ds = dataclasses.replace(ds, dvl=Table(ds.dvl.columns, dvl))
    gauss = run_batch(ds, GraphConfig(init="imu"))
    robust = run_batch(ds, GraphConfig(init="imu", huber={"dvl": 1.345}))
    eg = vanav.evaluate(gauss, ds.truth).metrics["pos_rmse_m"]
    er = vanav.evaluate(robust, ds.truth).metrics["pos_rmse_m"]
    assert robust.stats.robust_downweighted >= 0.8 * bad.sum()
    assert er < 0.7 * eg, (er, eg)


class _FailingSmoother:
    """A real smoother that throws on chosen updates (counted over every smoother made), as
    GTSAM does on an indeterminate system."""

    calls = 0

    def __init__(self, inner, fail_at):
        self.inner, self.fail_at = inner, fail_at

    def update(self, *args):
        _FailingSmoother.calls += 1
        if _FailingSmoother.calls in self.fail_at:
            raise RuntimeError("Indeterminate linear system detected while working near variable x42 (injected)")
        return self.inner.update(*args)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_fixed_lag_survives_failed_updates_and_reports_them():
    ds = vanav.simulate("exp2", seed=2).between(44.0, 64.0)
    _FailingSmoother.calls = 0

    def factory(lag):
        p = gtsam.ISAM2Params()
        p.setFactorization("QR")
        return _FailingSmoother(gtsam.IncrementalFixedLagSmoother(lag, p), {40, 90})

    with pytest.warns(vanav.DataWarning, match="restarted 2 time"):
        tr = run_fixed_lag(ds, smoother_factory=factory)
    assert tr.stats.smoother_restarts == 2
    assert all("Indeterminate" in r for r in tr.stats.restart_reasons)
    assert np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.sigma))
    r = vanav.evaluate(tr, ds.truth)
    assert r.metrics["pos_rmse_m"] < 0.1 and r.metrics["nees_mean"] < 20.0


@pytest.mark.slow
def test_marginals_of_a_key_gone_from_the_window_are_counted_not_raised():
    """iSAM2 raises IndexError (not RuntimeError) for a marginal of a key that is not in its Bayes
    tree; a restart with Cholesky once asked for one and the run crashed."""
    from vanav.graph.fixed_lag import FixedLagRun

    ds = vanav.simulate("exp2", seed=2).between(44.0, 54.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = FixedLagRun(build_problem(ds)).run()
    before = run.stats.marginal_failures
    assert run.marginals(0) == (None, None)  # keyframe 0 left the 5-7.5 s window of this 10-s run
    assert run.stats.marginal_failures == before + 1
    cX, cV = run.marginals(run.prob.K - 1)  # the newest is there
    assert np.all(np.linalg.eigvalsh(cX) > 0) and np.all(np.linalg.eigvalsh(cV) > 0)
    # Cholesky with the DVL calibration calls this mission's systems indeterminate after 30 s
    # (the bias steps carry 1e13 of information): restarts, each reported, and no crash
    ds = vanav.simulate("exp1-s1", seed=0).between(20.0, 40.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_fixed_lag(ds, GraphConfig(factorization="cholesky"))
    assert len(tr.stats.restart_reasons) == tr.stats.smoother_restarts
    assert np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.sigma))


def test_a_lag_shorter_than_the_keyframe_interval_does_not_crash():
    ds = vanav.simulate("exp2", seed=2).between(44.0, 50.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_fixed_lag(ds, GraphConfig(lag_s=0.05))
    assert np.all(np.isfinite(tr.x))
    assert vanav.evaluate(tr, ds.truth).metrics["pos_rmse_m"] < 0.2


def test_graph_settings_are_checked():
    suite = vanav.default_suite()
    with pytest.raises(InputError, match=r"\[graph\]: unknown key"):
        GraphConfig.from_suite(suite.replace(extra={"graph": {"lag": 5}}))
    with pytest.raises(InputError, match="optimizer"):
        GraphConfig(optimizer="dogleg")
    with pytest.raises(InputError, match="huber.dvl"):
        GraphConfig(huber={"dvl": -1})
    assert GraphConfig.from_suite(suite.replace(extra={"graph": {"lag_s": 2.0}})).lag_s == 2.0


def test_outputs_at_imu_rate_with_honest_columns():
    ds = vanav.simulate("exp2", seed=0).between(40.0, 50.0)
    b = vanav.run(ds, "batch")
    k = vanav.run(ds, "batch", config=GraphConfig(output="keyframes"))
    assert len(b) == ds.imu.t[ds.imu.t >= b.t[0]].size and len(k) == b.stats.keyframes
    assert np.all(b.sigma > 0) and b.cov_pa.shape == (len(b), 6, 6)
    j = np.searchsorted(b.t, k.t)
    np.testing.assert_allclose(b.p[j], k.p, atol=1e-9)  # the IMU-rate output passes through the keyframes
    assert np.max(np.linalg.norm(np.diff(b.p, axis=0), axis=1)) < 0.02  # and is continuous between them


@pytest.mark.slow
def test_gnss_fixes_bound_the_drift_of_a_dvl_only_mission():
    ds = vanav.simulate("exp1-s1", seed=2).between(0.0, 120.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        free = run_batch(ds, GraphConfig(init="imu"))
        fixed = run_batch(ds, GraphConfig(init="imu", aids=("dvl", "gnss")))
        online = run_fixed_lag(ds, GraphConfig(aids=("dvl", "gnss")))
    e_free = vanav.evaluate(free, ds.truth).metrics
    e_fix = vanav.evaluate(fixed, ds.truth).metrics
    e_on = vanav.evaluate(online, ds.truth).metrics
    assert fixed.stats.updates["gnss"] == 120
    # 1.5-m fixes at 1 Hz: the smoothed track within a few decimetres, far below one fix's error
    assert e_fix["pos_rmse_m"] < 0.5 and e_on["pos_rmse_m"] < 1.0
    assert e_fix["nees_mean"] < 12.0 and e_on["nees_mean"] < 12.0
    assert e_free["pos_rmse_m"] > 0.0 and fixed.sigma[-1, 0] < free.sigma[-1, 0]


@pytest.mark.slow
def test_block_marginalisation_keeps_the_online_estimate_and_survives_relinearisation():
    """Marginalising 2.5 s of keyframes at a time (the default) instead of one per update:
    marginalisation is exact on the linearised system, so the online estimate and its covariance
    are those of per-update marginalisation (measured: equal to 1e-13); the relinearisation step
    skips keys that already left the window (this mission once restarted the smoother at t = 66 s
    when it did not). The smoothed values are taken as keyframes leave the window, after 5-7.5 s
    instead of 5 s: measured on the whole of exp2 / exp2-dropout, seeds 0-3, 3-6 % lower smoothed
    RMSE at the same NEES. Over this segment's first 10 s (the filter converging from the cut's
    initial state) which keyframes a block's later recording helps or hurts is down to chance,
    so the comparison is made after it (measured: 2.5 vs 2.9 mm, NEES 2.99 vs 3.02). Measured
    with the bundle-pose factor; the corners' (5.4 vs 5.0 mm here) only the equality holds for."""
    ds = vanav.simulate("exp2", seed=1).between(30.0, 90.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        every = run_fixed_lag(ds, GraphConfig(marginalize_every_s=0.0, tag_factor="bundle-pose"))
        block = run_fixed_lag(ds, GraphConfig(tag_factor="bundle-pose"))
    assert block.stats.smoother_restarts == 0
    np.testing.assert_allclose(block.x[:, :3], every.x[:, :3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(block.sigma, every.sigma, rtol=1e-6)
    rb = vanav.evaluate(block.variants["smoothed"], ds.truth)
    re_ = vanav.evaluate(every.variants["smoothed"], ds.truth)
    late = rb.t >= rb.t[0] + 10.0
    rmse_b, rmse_e = (float(np.sqrt(np.mean(r.e_p[late] ** 2))) for r in (rb, re_))
    assert rmse_b <= rmse_e + 1e-4
    nees_b, nees_e = (float(np.mean(r.nees[late])) for r in (rb, re_))
    assert abs(nees_b - nees_e) < 0.1 * nees_e

@pytest.mark.slow
@pytest.mark.parametrize("block_s", [0.0, 1.0, 2.5])
def test_smoothed_values_are_recorded_in_the_last_update_before_their_keyframe_leaves(block_s):
    """After every update the window holds exactly the keyframes whose smoothed value is not
    recorded yet: none is recorded while the smoother still holds it (that happened when the lag
    was a multiple of the block and the smoother's ``stamp < newest - lag`` test fell on a rounding
    error), none leaves unrecorded. The window spans lag_s to lag_s + block."""
    from gtsam.symbol_shorthand import X

    from vanav.graph.fixed_lag import FixedLagRun

    seen = []

    class Checked(FixedLagRun):
        def newest(self, k):
            est = self.smoother.calculateEstimate()
            held = [j for j in range(self.prob.K) if est.exists(X(j))]
            seen.append((held == list(range(self.next_smooth, k + 1)), self.prob.kf_t[k] - self.prob.kf_t[held[0]]))
            return super().newest(k)

    ds = vanav.simulate("exp2", seed=0).between(40.0, 60.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = Checked(build_problem(ds, GraphConfig(marginalize_every_s=block_s))).run()
    assert run.stats.smoother_restarts == 0 and len(seen) == run.prob.K - 1
    assert all(ok for ok, _ in seen)
    span = np.array([s for _, s in seen])[60:]  # once the window is full; keyframes 0.1 s apart
    assert span.min() >= 5.0 - 0.1 and span.max() <= 5.0 + block_s + 0.1
    if block_s:
        assert span.max() > 5.0 + block_s - 0.2  # the window does grow by a block before it shrinks

