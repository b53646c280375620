"""The horizontal protection level: exact radii of Gaussian errors, the trajectory column, and
how often a known Gaussian error exceeds it."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy import stats as sps

import vanav
from vanav.geometry import euler_to_quat
from vanav.integrity import horizontal_radius, hpl95
from vanav.streams import Table
from vanav.trajectory import Trajectory


def test_the_radius_of_a_circular_and_of_a_one_axis_error_are_the_closed_forms():
    for s in (0.01, 1.0, 30.0):
        assert hpl95(np.eye(2) * s * s) == pytest.approx(s * math.sqrt(-2.0 * math.log(0.05)), rel=1e-7)
        assert hpl95(np.diag([s * s, 0.0])) == pytest.approx(s * sps.norm.ppf(0.975), rel=1e-7)
        assert hpl95(np.diag([0.0, s * s])) == pytest.approx(s * sps.norm.ppf(0.975), rel=1e-7)
    for p in (0.5, 0.99):  # a circle at any probability: the Rayleigh quantile
        assert horizontal_radius(np.eye(2), p) == pytest.approx(math.sqrt(-2.0 * math.log(1.0 - p)), rel=1e-7)
    assert np.isnan(hpl95(np.full((2, 2), np.nan)))
    with pytest.raises(ValueError):
        horizontal_radius(np.eye(2), 1.0)


def test_a_gaussian_error_leaves_the_radius_in_five_percent_of_samples():
    """Random covariances (rotated, from circular to nearly one-axis): 400,000 samples each leave
    the 95 % radius 5 % of the time, to the binomial's sampling noise."""
    rng = np.random.default_rng(3)
    n = 400_000
    for ratio in (1.0, 0.3, 0.05, 1e-4):
        a = rng.uniform(0, np.pi)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        C = R @ np.diag([4.0, 4.0 * ratio]) @ R.T
        e = rng.multivariate_normal(np.zeros(2), C, n)
        share = np.mean(np.hypot(e[:, 0], e[:, 1]) > hpl95(C))
        assert share == pytest.approx(0.05, abs=4 * math.sqrt(0.05 * 0.95 / n)), ratio


def test_trajectory_csv_carries_hpl95_and_eval_counts_its_exceedances(tmp_path):
    """A synthetic estimate whose errors are drawn from its own covariance: the file's ``hpl95_m``
    is the covariance's radius, and the evaluation finds the true error outside it in 5 % of the
    samples; an estimate four times too confident is outside it most of the time."""
    rng = np.random.default_rng(11)
    n = 4000
    t = np.arange(n) * 0.5
    A = rng.normal(size=(n, 2, 2)) * 0.1
    Ch = A @ np.swapaxes(A, 1, 2) + np.eye(2) * 1e-4
    cov = np.tile(np.eye(6) * 1e-6, (n, 1, 1))
    cov[:, :2, :2] = Ch
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(Ch), rng.normal(size=(n, 2)))
    q = np.array([euler_to_quat(0.0, 0.0, 0.0)] * n)
    x = np.column_stack([np.zeros((n, 6)), np.zeros((n, 3)), q, np.zeros((n, 3))])
    sig = np.sqrt(np.column_stack([np.einsum("nii->ni", cov[:, :3, :3]), np.full((n, 3), 1e-3), np.einsum("nii->ni", cov[:, 3:, 3:])]))
    tr = Trajectory(t, x, sig, np.full(n, "ins"), "test", cov)
    truth = Table(("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz"),
                  np.column_stack([t, e, np.zeros((n, 4)), q]))
    csv, _ = tr.save(tmp_path / "out")
    header = csv.read_text().splitlines()[0].split(",")
    col = np.loadtxt(csv, delimiter=",", skiprows=1, usecols=header.index("hpl95_m"))
    np.testing.assert_allclose(col, hpl95(Ch), rtol=1e-5)
    back = vanav.load_trajectory(tmp_path / "out")
    np.testing.assert_allclose(back.hpl95, tr.hpl95, rtol=1e-9)
    m = vanav.evaluate(tr, truth).metrics
    assert m["hpl_exceeded"] == pytest.approx(0.05, abs=4 * math.sqrt(0.05 * 0.95 / n))
    tight = Trajectory(t, x, sig / 4.0, np.full(n, "ins"), "test", cov / 16.0)
    assert vanav.evaluate(tight, truth).metrics["hpl_exceeded"] > 0.6


def test_a_reference_with_some_unusable_accuracies_keeps_its_poses_and_says_so():
    """Reported 1-sigma that are negative or NaN make that row's covariance unknown: its pose still
    counts for the errors, its NEES is left out and counted; the rest use theirs."""
    from vanav.streams import STREAMS, validate_rows

    rng = np.random.default_rng(5)
    n = 1000
    t = np.arange(n) * 0.1
    sig = np.array([0.05, 0.05, 0.1, 0.03, 0.03, 0.03, 0.001, 0.001, 0.003])
    q = np.array([euler_to_quat(0.0, 0.0, 0.3)] * n)
    dp = rng.normal(size=(n, 3)) * sig[:3]
    cols = ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz", "sn", "se", "sd", "svn", "sve", "svd",
            "sroll", "spitch", "syaw")
    data = np.column_stack([t, dp, np.zeros((n, 3)), q, np.tile(sig, (n, 1))])
    data[::10, 11] = -1.0  # 100 rows with a negative north sigma
    data[5::10, 18] = np.nan  # 100 with an unknown heading sigma
    ref, faults = validate_rows(STREAMS["truth"], cols, data, np.arange(n), "ref.csv")
    assert len(ref) == n and len(faults) == 2 and all(f.kept for f in faults)
    x = np.column_stack([np.zeros((n, 6)), np.zeros((n, 3)), q, np.zeros((n, 3))])
    est = Trajectory(t, x, np.full((n, 9), 1e-4), np.full(n, "ins"), "test", np.tile(np.eye(6) * 1e-8, (n, 1, 1)))
    m = vanav.evaluate(est, ref).metrics
    assert m["samples"] == n and m["nees_reference_unknown"] == 200 and m["nees_skipped"] == 200
    assert m["pos_rmse_m"] == pytest.approx(float(np.sqrt(np.mean(dp[:, 0] ** 2 + dp[:, 1] ** 2))), rel=1e-12)
    assert 2.6 < m["nees_mean"] < 3.4  # the reference's own position noise: 3 of the 6 dof (attitude exact)


def test_an_aligned_estimate_is_judged_with_its_covariance_rotated_alike():
    """``align="yaw"`` rotates the estimate's positions; its position covariance turns with them,
    so an estimate and the same estimate turned by 90 deg (covariance turned too) get one NEES."""
    rng = np.random.default_rng(9)
    n = 500
    t = np.arange(n) * 0.2
    path = np.column_stack([np.cos(t / 10.0) * 20.0, np.sin(t / 10.0) * 20.0, np.zeros(n)])
    C = np.diag([0.04, 0.0004, 0.01, 1e-6, 1e-6, 1e-6])  # long in north, thin in east
    err = rng.multivariate_normal(np.zeros(6), C, n)
    q = np.array([euler_to_quat(0.0, 0.0, 0.0)] * n)
    truth = Table(("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz"), np.column_stack([t, path, np.zeros((n, 3)), q]))
    out = []
    for yaw in (0.0, np.pi / 2):
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        J = np.eye(6)
        J[:3, :3] = R
        p = (path - err[:, :3]) @ R.T
        qq = np.array([euler_to_quat(0.0, 0.0, yaw)] * n)
        x = np.column_stack([p, np.zeros((n, 6)), qq, np.zeros((n, 3))])
        est = Trajectory(t, x, np.full((n, 9), 0.1), np.full(n, "ins"), "test", np.tile(J @ C @ J.T, (n, 1, 1)))
        out.append(vanav.evaluate(est, truth, align="yaw").metrics["nees_mean"])
    assert out[0] == pytest.approx(out[1], rel=1e-6)


def test_the_simulated_rtk_ins_judged_as_an_estimate_is_exactly_as_good_as_it_says():
    """The simulator's RTK INS draws its noise from the 1-sigma it reports (Euler angles, NED
    position): taken as an estimate against the exact truth, its NEES is chi-square with 6 dof
    and its error leaves ``hpl95_m`` 5 % of the time -- through the reported-accuracy columns,
    the Euler-to-body mapping and the protection level, independently of any filter."""
    from vanav.references import as_trajectory

    ds = vanav.simulate("exp2", seed=4)
    m = vanav.evaluate(as_trajectory(ds.rtk, "rtk"), ds.truth).metrics
    n = m["samples"]
    assert n > 7000
    assert m["nees_mean"] == pytest.approx(6.0, abs=4 * math.sqrt(12.0 / n))
    assert m["nees_in_band"] == pytest.approx(0.95, abs=0.015)
    assert m["hpl_exceeded"] == pytest.approx(0.05, abs=4 * math.sqrt(0.05 * 0.95 / n))


def _fix_bag(path, ds, covariances, cov_type=2):
    """The mission's GNSS fixes as NavSatFix messages with the given 3x3 diagonals (MCAP)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    st = get_typestore(Stores.ROS2_HUMBLE)
    T = st.types
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/fix", "sensor_msgs/msg/NavSatFix", typestore=st)
        for row, var in zip(ds.gnss.data, covariances):
            ns = int(ds.t0_ns + round(row[0] * 1e9))
            h = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                         frame_id="gnss")
            msg = T["sensor_msgs/msg/NavSatFix"](header=h, status=T["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
                                                 latitude=row[1], longitude=row[2], altitude=row[3],
                                                 position_covariance=np.diag(var).reshape(9), position_covariance_type=cov_type)
            w.write(conn, ns, st.serialize_cdr(msg, "sensor_msgs/msg/NavSatFix"))
    return path


def test_fix_covariances_are_taken_fix_by_fix_and_unusable_ones_are_unknown(tmp_path):
    """A NavSatFix reference: one fix with a negative variance is unknown (its NEES left out,
    counted), the others keep theirs; a topic whose every reported covariance is unusable has no
    NEES at all, and says so, rather than passing as an exact reference."""
    from vanav.io.bagread import read_poses
    from vanav.references import on_clock

    ds = vanav.simulate("exp2", seed=2).between(40.0, 100.0)
    tr = vanav.run(ds)
    n = len(ds.gnss)
    good = np.tile([2.25, 2.25, 9.0], (n, 1))
    one_bad = good.copy()
    one_bad[7] = [-2.25, 2.25, 9.0]
    for name, covs, unknown in (("one", one_bad, 1), ("all", -good, n)):
        with pytest.warns(vanav.errors.DataWarning, match=f"{unknown} row\\(s\\) with an unusable reported uncertainty"):
            ref = read_poses(_fix_bag(tmp_path / name, ds, covs), "/fix", suite=ds.suite)
        rep = vanav.evaluate(tr, on_clock(ref, 0, ds.t0_ns))
        assert rep.metrics["samples"] == n and rep.metrics["nees_reference_unknown"] == unknown
        if unknown < n:
            assert np.isfinite(rep.metrics["nees_mean"]) and rep.metrics["reference_cov"]
        else:
            assert np.isnan(rep.metrics["nees_mean"]) and "unknown in every sample" in str(rep)


def test_unknown_rtk_accuracies_stay_unknown_through_a_bag(tmp_path):
    """An RTK INS row whose reported accuracy is unknown (NaN) is written to the bag as NaN and read
    back as unknown -- not as 0, which would claim an exact reference."""
    import dataclasses

    from vanav.io.bag import write_bag

    ds = vanav.simulate("exp2", seed=1).between(40.0, 50.0)
    rtk = ds.rtk.data.copy()
    j = list(ds.rtk.columns).index("syaw")
    rtk[::5, j] = np.nan
    ds = dataclasses.replace(ds, rtk=Table(ds.rtk.columns, rtk))
    with pytest.warns(vanav.errors.DataWarning, match="unusable reported uncertainty in sroll..syaw"):
        back = vanav.load(write_bag(ds, tmp_path / "m", "mcap"), suite=ds.suite)
    assert len(back.rtk) == len(ds.rtk)
    unknown = ~np.isfinite(back.rtk["syaw"])
    np.testing.assert_array_equal(unknown, ~np.isfinite(rtk[:, j]))
    assert np.all(back.rtk["sn"][~unknown] > 0)


# -- the trust time ------------------------------------------------------------------------------
def _model(**kw):
    from vanav.integrity import DriftModel

    base = dict(q_pos=0.0, scale_var=0.0, mis_var=0.0, q_heading=0.0, q_bias=0.0, bias_var=0.0)
    return DriftModel(**{**base, **kw})


def _trust(C0, v, heading, model, limit, K1=None, K2=None):
    from vanav.integrity import trust_time

    C0 = np.asarray(C0, float)[None]
    Z = np.zeros((1, 2, 2))
    return float(trust_time(C0, np.asarray(v, float)[None], np.asarray(heading, float)[None],
                            Z if K1 is None else K1, Z if K2 is None else K2, model, limit)[0])


def test_the_trust_time_is_the_closed_form_of_each_growth_on_its_own():
    """Each term alone, where the time to the limit has a closed form: a circular random walk
    (``hpl95 = g(1) sqrt(c0 + q T)``), a heading error carried into cross-track by the speed,
    fully correlated with the position error it adds to (``(s_p + v T s_psi)`` along one axis),
    a heading-rate bias (``v b T^2 / 2``) and the calibration's ``T^2`` term along the track."""
    g1, g0 = math.sqrt(-2.0 * math.log(0.05)), sps.norm.ppf(0.975)
    c0, q, L = 0.01, 2e-3, 1.0
    assert _trust(np.eye(2) * c0, [0.0, 0.0], [0, 0, 0, 0, 0, 0, 0], _model(q_pos=q), L) == pytest.approx(
        (L * L / g1 ** 2 - c0) / q, rel=2e-3)
    sp, spsi, v = 0.05, math.radians(0.5), 1.5  # north at 1.5 m/s: the heading error moves it east
    h = [spsi ** 2, 0, 0, 0, sp * spsi, 0, 0]  # cov(p_e, psi) = s_p s_psi: correlation 1
    got = _trust(np.diag([1e-12, sp * sp]), [v, 0.0], h, _model(), L)
    assert got == pytest.approx((L / g0 - sp) / (v * spsi), rel=2e-3)
    b = 1e-4  # a heading-rate bias alone: v b T^2 / 2 along east
    got = _trust(np.eye(2) * 1e-12, [0.0, -v], [0, b * b, 0, 0, 0, 0, 0], _model(), L)
    assert got == pytest.approx(math.sqrt(2.0 * L / (g0 * v * b)), rel=2e-3)
    K2 = np.diag([1e-4, 0.0])[None]  # the calibration along north: s v T
    assert _trust(np.eye(2) * 1e-12, [v, 0.0], [0] * 7, _model(), L, K2=K2) == pytest.approx(L / g0 / 1e-2, rel=2e-3)
    # already beyond: 0; never within the horizon: inf; no covariance: NaN
    assert _trust(np.eye(2) * 4.0, [0, 0], [0] * 7, _model(q_pos=q), L) == 0.0
    assert _trust(np.eye(2) * 1e-4, [0, 0], [0] * 7, _model(), L) == math.inf
    assert math.isnan(_trust(np.full((2, 2), np.nan), [0, 0], [0] * 7, _model(q_pos=q), L))


def test_the_mekf_predicts_its_own_dead_reckoning_covariance():
    """From an instant of a straight dead-reckoning leg (the tag dropout of exp2-dropout), the
    predicted hpl95 some seconds ahead is the one the filter's own covariance reaches there (its
    compiled propagation, independent of the closed form), within 3 %; and ``trust_s`` counts
    down at one second per second while nothing changes but time."""
    from vanav.geometry import quat_to_rot
    from vanav.integrity import _predicted, consider_terms

    ds = vanav.simulate("exp2-dropout", seed=1).between(100.0, 140.0)
    tr = vanav.run(ds)
    model, _ = tr.integrity_model
    for t0 in (120.0, 128.0):
        k = int(np.searchsorted(tr.t, t0))
        one = tr.rows(slice(k, k + 1))
        P, R = one.cov_pa[slice(None)], quat_to_rot(one.q)
        u = R[:, 2, :]
        hb = one.heading_bias
        tags = tr.nis["tag_position"]
        assert hb[0, 4] == pytest.approx(one.t[0] - tags.t[tags.accepted & (tags.t <= t0)].max(), abs=0.005)  # since the last fix
        hd = np.column_stack([np.einsum("ni,nij,nj->n", u, P[:, 3:, 3:], u), hb[:, 0], hb[:, 1],
                              np.einsum("nij,nj->ni", P[:, 0:2, 3:], u), hb[:, 2:4]])
        K1, K2 = consider_terms(R, one.v, model, hb[:, 4], hb[:, 5:8])
        sp = np.hypot(*one.v[0, :2])
        for T in (5.0, 10.0):
            C = _predicted(np.array([T]), one.horizontal_cov(), one.v[:, :2] / sp, np.array([sp]), hd, model, K1, K2)
            assert hpl95(C)[0] == pytest.approx(tr.hpl95[np.searchsorted(tr.t, t0 + T)], rel=0.03), (t0, T)
    from vanav.integrity import IntegrityConfig

    trust, alert = tr.predict_integrity(model, IntegrityConfig(limit_m=0.2))
    k1, k2 = np.searchsorted(tr.t, [124.0, 126.0])
    assert trust[k1] - trust[k2] == pytest.approx(2.0, abs=0.5) and not alert[k1]  # the boat speeds up a little
    assert np.all(alert == (tr.hpl95 > 0.2))


def test_trust_time_and_alert_travel_in_trajectory_csv(tmp_path):
    ds = vanav.simulate("exp2-dropout", seed=2).between(105.0, 125.0)
    tr = vanav.run(ds)
    trust, alert = tr.trust()
    assert np.all(np.isfinite(trust)) and np.all(trust > 0) and not alert.any()  # the 1-m default limit
    tr.save(tmp_path / "o")
    back = vanav.load_trajectory(tmp_path / "o")
    np.testing.assert_allclose(back.integrity[0], trust, rtol=1e-5)
    np.testing.assert_array_equal(back.integrity[1], alert)
    # a trajectory made without a run predicts nothing: the columns are empty, and read as absent
    bare = Trajectory(tr.t, tr.x, tr.sigma, tr.mode, "x", tr.cov_pa)
    csv, _ = bare.save(tmp_path / "b")
    assert csv.read_text().splitlines()[1].endswith(",,")
    assert vanav.load_trajectory(tmp_path / "b").integrity is None


@pytest.mark.parametrize("table, message", [
    ({"limit_m": -1.0}, r"\[integrity\] limit_m: -1.0 must be in"),
    ({"limit_m": float("nan")}, r"\[integrity\] limit_m: must be finite"),
    ({"preset": "imo-z"}, r"\[integrity\] preset: 'imo-z' is not one of dnv, imo-c, imo-d"),
    ({"preset": "imo-d", "limit_m": 1.0}, r"\[integrity\] limit_m: 1.0 disagrees with preset 'imo-d'"),
    ({"horizon_s": 0.0}, r"\[integrity\] horizon_s"),
    ({"limit": 1.0}, r"suite \[integrity\]: unknown key\(s\) limit"),
])
def test_integrity_settings_out_of_range_stop_with_one_line_naming_the_key(table, message):
    from vanav.integrity import IntegrityConfig

    suite = vanav.simulate("exp2", seed=0).between(0.0, 1.0).suite
    bad = suite.replace(extra={**suite.extra, "integrity": table})
    with pytest.raises(vanav.InputError, match=message):
        IntegrityConfig.from_suite(bad)
    assert IntegrityConfig.from_suite(suite.replace(extra={**suite.extra, "integrity": {"preset": "imo-d"}})).limit_m == 0.1


def test_integrity_without_any_absolute_aid_and_with_unknown_covariances(tmp_path):
    """A DVL-only mission (no absolute aid ever: the time since the start stands in) predicts for
    a trajectory read back from its file as for the run's own; rows without a covariance have
    no bound, and that raises the alert (fail safe); the preset applies in Python too."""
    from vanav.integrity import IntegrityConfig

    ds = vanav.simulate("exp1-s1", seed=0).between(0.0, 30.0)
    tr = vanav.run(ds)
    tr.save(tmp_path / "o")
    back = vanav.load_trajectory(tmp_path / "o")
    back.integrity = None
    trust, alert = back.predict_integrity(tr.integrity_model[0], IntegrityConfig())
    assert np.all(np.isfinite(trust)) and not alert.any()
    tr.cov_pa.packed[100:110] = np.nan
    tr.integrity = None
    trust, alert = tr.trust()
    assert alert[100:110].all() and np.isnan(trust[100:110]).all() and not alert[:100].any()
    assert IntegrityConfig(preset="imo-d").limit_m == 0.1
    with pytest.raises(vanav.InputError, match="disagrees with preset"):
        IntegrityConfig(limit_m=0.5, preset="imo-d")


@pytest.mark.parametrize("cell, message", [("2", "column 'alert': '2' is not 0 or 1"), ("x", "column 'alert': 'x' is not a number")])
def test_a_malformed_integrity_column_is_named_with_its_line(tmp_path, cell, message):
    ds = vanav.simulate("exp2-dropout", seed=2).between(105.0, 106.0)
    csv, _ = vanav.run(ds).save(tmp_path / "o")
    lines = csv.read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 1)[0] + "," + cell
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(vanav.InputError, match=rf"line 6, {message}"):
        vanav.load_trajectory(csv)


def test_the_effective_suite_shows_the_limit_a_preset_gives(tmp_path, capsys):
    from vanav.cli import main

    path = tmp_path / "s.toml"
    path.write_text('[integrity]\npreset = "imo-d"\n')
    assert main(["suite", "show", str(path)]) == 0
    out = capsys.readouterr().out
    assert "[integrity] limit_m" in out and "= 0.1   (preset 'imo-d')" in out and "[integrity] horizon_s" in out


def test_along_the_plan_the_trust_time_is_when_the_filters_own_bound_reaches_the_limit():
    """exp2-dropout at 112 s: the boat creeps at 0.08 m/s and speeds up to 0.4 m/s within the
    next 3 s. At the present velocity the trust time is 1.7-2.3x the time the filter's own
    covariance (its compiled propagation along the path it then travels) takes to reach the
    limit; along the commanded manoeuvre (``vanav.sim.plan``) it is that time within 3 %. Once
    the speed is steady both agree; and a plan of the present velocity held is the closed form."""
    import vanav.sim
    from vanav.integrity import IntegrityConfig, Plan

    ds = vanav.simulate("exp2-dropout", seed=1).between(100.0, 150.0)
    tr = vanav.run(ds)
    model, _ = tr.integrity_model
    plan = vanav.sim.plan("exp2-dropout")
    for t0, speeding_up in ((112.0, True), (120.0, False)):
        k = int(np.searchsorted(tr.t, t0))
        one = tr.rows(slice(k, k + 1))
        for limit in (0.05, 0.1):
            own = tr.t[np.flatnonzero((tr.t >= t0) & (tr.hpl95 >= limit))[0]] - t0
            cfg = IntegrityConfig(limit_m=limit)
            along = one.predict_integrity(model, cfg, plan=plan)[0][0]
            present = one.predict_integrity(model, cfg)[0][0]
            assert along == pytest.approx(own, rel=0.03), (t0, limit, along, own)  # 14.1 / 13.8 s, 32.7 / 32.9 s
            if speeding_up:
                assert present > 1.6 * own, (t0, limit, present, own)  # 22.9 s, 74.4 s
            else:
                assert present == pytest.approx(own, rel=0.05), (t0, limit, present, own)
            held = Plan.along(one.t, one.v[:, :2])
            assert one.predict_integrity(model, cfg, plan=held)[0][0] == pytest.approx(present, rel=0.01)


def test_a_plan_file_is_read_with_its_heading_and_bad_rows_are_named(tmp_path):
    from vanav.integrity import Plan, read_plan

    p = tmp_path / "plan.csv"
    p.write_text("t,vn,ve\n0,0,0\n10,1,0\n20,0,1\n30,0.01,0\n")
    plan = read_plan(p)
    # the heading along the velocity, held where the vehicle (nearly) stops; the first rows take the first heading
    np.testing.assert_allclose(plan.yaw, [0.0, 0.0, np.pi / 2, np.pi / 2])
    p.write_text("t,vn,ve,yaw\n0,1,0,3.1\n1,1,0,-3.1\n")
    np.testing.assert_allclose(read_plan(p).yaw, [3.1, 2 * np.pi - 3.1])  # unwrapped: no turn through zero
    for text, message in [("t,vn\n0,1\n", "plan column 've' missing"), ("t,vn,ve\n0,1,0\n0,1,0\n", "line 3: time 0 does not increase"),
                          ("t,vn,ve\n0,1,0\n1,x,0\n", "line 3: a cell of t,vn,ve is missing or not a number"),
                          ("t,vn,ve\n0,nan,0\n", "line 2: a non-finite value"), ("", "empty plan file"), ("t,vn,ve\n", "the plan has no rows"),
                          ("t,vn,ve\n0,1,0\n1,0,200\n", "line 3: speed 200 m/s is beyond 100 m/s")]:
        p.write_text(text)
        with pytest.raises(vanav.InputError, match=re.escape(message)):
            read_plan(p)
    p.write_bytes(b"\xef\xbb\xbft,vn,ve\r\n0,1,0\r\n1,1,0\r\n")  # a byte-order mark, CRLF line ends
    np.testing.assert_allclose(read_plan(p).t, [0.0, 1.0])
    with pytest.raises(vanav.InputError, match="times must increase"):
        Plan([0.0, 0.0], [[1.0, 0.0], [1.0, 0.0]], [0.0, 0.0])


def test_vanav_run_predicts_the_trust_time_along_a_plan_file(tmp_path, capsys):
    """``vanav simulate --plan`` writes the manoeuvre as commanded; ``vanav run --plan`` writes
    the trust time predicted along it into trajectory.csv (the Python API's, to the file's
    rounding), and a plan that cannot be read stops before anything runs."""
    import vanav.sim
    from vanav.cli import main
    from vanav.integrity import read_plan, write_plan

    ds = vanav.simulate("exp2-dropout", seed=3).between(100.0, 135.0)
    ds.save(tmp_path / "sim")
    write_plan(vanav.sim.plan("exp2-dropout"), tmp_path / "plan.csv")
    plan = read_plan(tmp_path / "plan.csv")
    assert main(["run", str(tmp_path / "sim"), "--plan", str(tmp_path / "plan.csv"), "-o", str(tmp_path / "o"), "-q"]) == 0
    assert "trust_s predicted along the plan" in capsys.readouterr().out
    back = vanav.load_trajectory(tmp_path / "o")
    tr = vanav.run(vanav.load(tmp_path / "sim"))
    along = tr.predict_integrity(*tr.integrity_model, plan=plan)[0].copy()
    present = tr.predict_integrity(*tr.integrity_model)[0]
    np.testing.assert_allclose(back.integrity[0], along, rtol=1e-4)
    k = np.searchsorted(tr.t, 112.0)
    assert present[k] > 1.5 * along[k]  # the boat speeds up just after 112 s (limit 1 m)
    (tmp_path / "bad.csv").write_text("t,vn,ve\n0,1,0\n-1,1,0\n")
    assert main(["run", str(tmp_path / "sim"), "--plan", str(tmp_path / "bad.csv"), "-o", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"vanav: error: {tmp_path / 'bad.csv'}: line 3: time -1 does not increase (previous 0)"] and not (tmp_path / "o2").exists()
    assert main(["simulate", "exp1-s1", "-o", str(tmp_path / "s1"), "--plan", str(tmp_path / "s1-plan.csv")]) == 0
    p1 = read_plan(tmp_path / "s1-plan.csv")
    np.testing.assert_allclose(p1.v_ne[::100], vanav.sim.plan("exp1-s1").v_ne[::100], atol=1e-6)


def test_along_a_plan_each_row_is_predicted_anew_where_its_state_changes():
    """The plan-based prediction runs for the first row of each 0.1 s and counts down over the
    rest; a row whose covariance becomes unknown, or that leaves the alert, starts afresh (it
    does not take its neighbour's NaN or 0), and rows out of time order are each predicted."""
    from vanav.integrity import DriftModel, Plan, trust_time_along

    model = DriftModel(q_pos=1e-4, scale_var=1e-4, mis_var=1e-5, q_heading=1e-8, q_bias=1e-12, bias_var=1e-10)
    plan = Plan.along([0.0], [[1.0, 0.0]])
    t = np.array([0.00, 0.02, 0.04, 0.06])
    C = np.repeat(np.eye(2)[None] * 1e-4, 4, axis=0)
    args = (np.repeat(np.eye(3)[None], 4, axis=0), np.zeros((4, 7)), np.zeros((4, 2, 3)), np.zeros((4, 2, 3)), model, 0.5)
    base = trust_time_along(plan, t, C, *args)
    assert np.all(np.isfinite(base)) and np.allclose(base[0] - base, t, atol=1e-9)  # counts down a second per second
    bad = C.copy()
    bad[0] = np.nan
    got = trust_time_along(plan, t, bad, *args)
    assert np.isnan(got[0]) and np.allclose(got[1:], base[1:], rtol=1e-3)
    alert = C.copy()
    alert[0] = np.eye(2)
    got = trust_time_along(plan, t, alert, *args)
    assert got[0] == 0.0 and np.allclose(got[1:], base[1:], rtol=1e-3)
    back = trust_time_along(plan, t[::-1], C, *args)
    one = [trust_time_along(plan, t[i:i + 1], C[:1], *(a[:1] if isinstance(a, np.ndarray) else a for a in args))[0] for i in range(4)]
    np.testing.assert_allclose(back, one[::-1], rtol=1e-9)
