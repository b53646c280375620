"""The MEKF on the paper's simulated missions: accuracy, dropout behaviour, consistency,
the streaming and batch paths, gates and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

import vanav
from vanav import geometry as g
from vanav.filters import Mekf, MekfConfig, initial_state, run_mekf, schedule_aids, stream_mekf
from vanav.models import DvlAid, ImuModel, PositionAid, TagBundleModel
from vanav.stats import nees_band


@pytest.fixture(scope="module")
def exp2_run():
    ds = vanav.simulate("exp2", seed=0)
    return ds, vanav.run(ds)


def _first_accepted_tag_time(ds):
    model = TagBundleModel.from_config(ds.suite.tags, ds.suite.camera)
    for row in ds.tag_pose.data:
        if model.reject_reason(row[1:4], int(row[8])) is None:
            return row[0]


def test_exp2_error_collapses_at_the_first_tag_pose_and_stays_below_1m(exp2_run):
    ds, tr = exp2_run
    r = vanav.evaluate(tr, ds.truth)
    t1 = _first_accepted_tag_time(ds)
    assert 40.0 < t1 < 46.0
    before = r.e_p[(r.t > t1 - 2) & (r.t < t1)].mean()
    after = r.e_p[(r.t > t1 + 3) & (r.t < t1 + 10)].mean()
    assert after < 0.5 * before
    tagged = r.t > t1 + 3
    assert np.percentile(r.e_p[tagged], 95) < 0.1  # far inside DNV's 1 m at 95 %
    assert r.metrics["pos_max_m"] < 1.0 and r.metrics["dnv_1m_95"]
    assert np.degrees(np.abs(r.e_psi[tagged])).max() < 0.3
    assert set(tr.mode[(tr.t > 2) & (tr.t < t1 - 1)]) == {"dead-reckoning"}  # no absolute aid: DVL dead reckoning
    assert set(tr.mode[(tr.t > t1 + 3) & (tr.t < 130)]) == {"tag"}
    assert tr.stats.streams["tags"].rejected["too_far"] > 0 and tr.stats.streams["tags"].rejected["too_few_tags"] > 0
    assert tr.stats.covariance_resets == 0  # the default propagates the dead-reckoning covariance


@pytest.mark.slow
def test_dropout_grows_linearly_with_dvl_dead_reckoning_and_quadratically_without():
    """exp2-dropout's 40 s without tags, seeds 0-2: the paper's DVL hold (``freeze``) drifts
    linearly, a free INS quadratically and 5 times further; vanav's hold, its lag made good at
    each ping, ends a fifth closer than the paper's (0.032 against 0.040 m)."""
    tt = np.arange(110.0, 149.9, 0.5)
    dr, paper, ins = [], [], []
    for seed in range(3):
        ds = vanav.simulate("exp2-dropout", seed=seed)
        for out, cfg in ((dr, MekfConfig()), (paper, MekfConfig(dead_reckoning="freeze"))):
            r = vanav.evaluate(vanav.run(ds, config=cfg), ds.truth)
            out.append(np.interp(tt, r.t, r.e_p))
        r2 = vanav.evaluate(vanav.run(ds.without("dvl"), config=MekfConfig(dead_reckoning="off")), ds.truth)
        ins.append(np.interp(tt, r2.t, r2.e_p))
    A = np.column_stack([np.ones_like(tt), tt - 110.0, (tt - 110.0) ** 2])
    c_paper = np.linalg.lstsq(A, np.mean(paper, axis=0), rcond=None)[0]
    c_ins = np.linalg.lstsq(A, np.mean(ins, axis=0), rcond=None)[0]
    assert abs(c_paper[2]) * 40**2 < c_paper[1] * 40  # dead reckoning: the linear term dominates
    assert c_ins[2] * 40**2 > 3 * abs(c_ins[1]) * 40  # free INS: the quadratic term dominates
    end_dr, end_paper = np.mean(dr, axis=0)[-1], np.mean(paper, axis=0)[-1]
    assert end_dr < 0.9 * end_paper < 0.3 and np.mean(ins, axis=0)[-1] > 5 * end_paper


@pytest.mark.slow
def test_experiment1_scenario3_drifts_more_than_2_which_drifts_more_than_1():
    """The paper's Experiment 1 with its dead reckoning (the DVL hold, ``freeze``), seeds 0-5:
    scenario 3 (hard acceleration with outliers) drifts most, then 2, then 1. vanav's hold makes
    the lag good at each ping and takes the most off scenario 3."""
    drift = {}
    paper = MekfConfig(dead_reckoning="freeze")
    for name in ("exp1-s1", "exp1-s2", "exp1-s3"):
        errs = []
        for seed in range(6):
            ds = vanav.simulate(name, seed=seed)
            tr = vanav.run(ds, config=paper)
            assert ds.tag_pose is None and "tag" not in set(tr.mode)
            errs.append(vanav.evaluate(tr, ds.truth).metrics["pos_max_m"])
            if name == "exp1-s3":
                errs[-1] = (errs[-1], vanav.evaluate(vanav.run(ds), ds.truth).metrics["pos_max_m"])
        drift[name] = np.mean(errs, axis=0)
    assert drift["exp1-s3"][0] > drift["exp1-s2"] > drift["exp1-s1"]
    assert drift["exp1-s3"][0] < 5.0  # about 1 % of the distance travelled at most
    assert drift["exp1-s3"][1] < 0.9 * drift["exp1-s3"][0]


@pytest.mark.slow
def test_average_nees_over_20_seeds_is_inside_the_95_band():
    grid = np.arange(1.0, 149.0, 1.0)
    runs = []
    for seed in range(20):
        ds = vanav.simulate("exp2", seed=seed)
        r = vanav.evaluate(vanav.run(ds), ds.truth)
        runs.append(r.nees[np.clip(np.searchsorted(r.t, grid), 0, r.t.size - 1)])
    anees = np.mean(runs, axis=0)
    lo, hi = nees_band(6, 20)
    assert lo < anees.mean() < hi
    assert np.mean((anees > lo) & (anees < hi)) > 0.6


def test_paper_mode_freezes_covariance_and_resets_to_p0_on_recovery():
    ds = vanav.simulate("exp2", seed=0).between(0.0, 60.0)
    tr = run_mekf(ds, MekfConfig.paper())
    assert tr.stats.covariance_resets == 1
    t1 = _first_accepted_tag_time(ds)
    dr = (tr.t > 5.0) & (tr.t < t1 - 0.1)
    assert np.ptp(tr.sigma[dr][:, 0]) == 0.0  # frozen while dead reckoning
    k = int(np.searchsorted(tr.t, t1))
    assert tr.sigma[k + 1, 0] < tr.sigma[k - 1, 0]  # the tag update right after the reset
    r = vanav.evaluate(tr, ds.truth)
    assert r.e_p[r.t > t1 + 5].max() < 0.2


def test_gnss_only_data_is_an_ordinary_ins_with_covariance_between_fixes():
    ds = vanav.simulate("exp2", seed=1).without("dvl", "tag_pose")
    tr = run_mekf(ds, MekfConfig(aids=("gnss",)))
    assert "dead-reckoning" not in set(tr.mode) and tr.stats.covariance_resets == 0
    r = vanav.evaluate(tr, ds.truth)
    assert r.metrics["pos_rmse_m"] < 1.5  # GNSS of 1.5 m, smoothed by the INS
    # the covariance grows between 1 Hz fixes and shrinks at each
    s = tr.sigma[:, 0]
    sel = (tr.t > 60) & (tr.t < 62)
    assert np.max(np.diff(s[sel])) > 0 and np.min(np.diff(s[sel])) < 0
    assert 2.0 < r.metrics["nees_mean"] < 12.0


def test_streaming_step_and_batch_replay_are_the_same_filter():
    ds = vanav.simulate("exp2", seed=2).between(35.0, 50.0)
    cfg = MekfConfig()
    batch = run_mekf(ds, cfg)
    imu = ImuModel.from_config(ds.suite.imu)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    k0, x0, _ = initial_state(ds, TagBundleModel.from_config(ds.suite.tags, ds.suite.camera), f_b)
    items, _ = schedule_aids(ds, cfg, ds.imu.t, k0)
    by_k = {}
    for k, aid in items:
        by_k.setdefault(k, []).append(aid)
    m = Mekf.from_suite(ds.suite, x0, config=cfg, t0=ds.imu.t[k0])
    t = ds.imu.t
    for k in range(k0, t.size):
        h = t[k + 1] - t[k] if k + 1 < t.size else 0.0
        if h == 0.0:
            break
        m.step(f_b[k], w_b[k], h, by_k.get(k, []))
        np.testing.assert_allclose(m.posterior_x, batch.x[k - k0], atol=1e-12)
    assert np.abs(np.sqrt(np.diag(m.posterior_P)[:3]) - batch.sigma[t.size - 2 - k0, :3]).max() < 1e-12


@pytest.mark.slow
def test_chi_square_gate_rejects_dvl_outliers_that_claim_bottom_lock():
    ds = vanav.simulate("exp2", seed=3)
    dvl = ds.dvl.data.copy()
    bad = np.flatnonzero((dvl[:, 0] > 60) & (dvl[:, 0] < 100) & (dvl[:, 4] == 1))[::10][:20]
    dvl[bad, 1] += 1.5  # 1.5 m/s off, flagged valid
    import dataclasses

    ds_bad = dataclasses.replace(ds, dvl=vanav.streams.Table(ds.dvl.columns, dvl))
    gated = run_mekf(ds_bad, MekfConfig(gates={"dvl": 0.999}))
    open_ = run_mekf(ds_bad, MekfConfig())
    clean = run_mekf(ds, MekfConfig(gates={"dvl": 0.999}))
    assert len(bad) <= gated.stats.gated["dvl"] < len(bad) + 10
    e = {k: vanav.evaluate(tr, ds.truth).metrics["vel_rmse_m_s"] for k, tr in (("g", gated), ("o", open_), ("c", clean))}
    assert e["g"] < 1.1 * e["c"] and e["o"] > 1.5 * e["c"]
    series = gated.nis["dvl"]
    nis, acc = series.value, series.accepted
    assert np.mean(nis[acc]) == pytest.approx(3.0, rel=0.5)  # NIS of accepted samples ~ dim


def test_in_dead_reckoning_the_gate_keeps_a_corrupted_ping_out_of_the_hold():
    """Without tags (exp2-dropout after 110 s) the DVL's pings drive the position unfused, so the
    update's gate never sees them. With ``gates.dvl`` each ping is checked against what the hold
    predicts (the held velocity moved on by the IMU): three valid-flagged pings 0.8 m/s off at
    125 s push the error from 0.027 to 0.28 m ungated; gated, exactly those three are refused and
    the error stays within 1 cm of the clean run's. Clean, the gate refuses none of 429 holds."""
    import dataclasses

    ds = vanav.simulate("exp2-dropout", seed=0).between(100.0, 150.0)
    dvl = ds.dvl.data.copy()
    k = np.flatnonzero((dvl[:, 0] > 125.0) & (dvl[:, 4] == 1))[:3]
    dvl[k, 1] += 0.8
    bad = dataclasses.replace(ds, dvl=vanav.streams.Table(ds.dvl.columns, dvl))
    gate = MekfConfig(gates={"dvl": 0.999})
    err = {}
    for name, d, cfg in (("clean", ds, MekfConfig()), ("open", bad, MekfConfig()), ("gated", bad, gate), ("clean-gated", ds, gate)):
        tr = run_mekf(d, cfg)
        r = vanav.evaluate(tr, ds.truth)
        err[name] = (float(r.e_p[r.t > 125.0].max()), tr.stats.gated.get("dvl", 0), tr.stats.dead_reckoning_holds)
    assert err["open"][0] > 0.2 and err["clean"][0] < 0.03, err
    assert err["gated"][1] == 3 and err["gated"][0] < err["clean"][0] + 0.01, err
    assert err["clean-gated"][1] == 0 and err["clean-gated"][2] == err["clean"][2] > 400, err
    series = run_mekf(bad, gate).nis["dvl"]
    assert np.sum(~series.accepted) == 3 and np.all(series.value[~series.accepted] > 100.0)  # logged with their NIS


def test_in_dead_reckoning_a_corrupted_beam_is_gated_and_the_others_hold_nothing_alone():
    """The DVL-only exp1-partial-lock: 15 of its three-beam pings with one beam 0.6 m/s off
    raise the position RMSE from 0.17 to 1.05 m; with ``gates.dvl_beam`` exactly those beams are
    refused (two beams left hold nothing) and the mission is the clean one to the millimetre."""
    import dataclasses

    ds = vanav.simulate("exp1-partial-lock", seed=0).between(0.0, 90.0)
    data, cols = ds.dvl.data.copy(), list(ds.dvl.columns)
    lock = data[:, [cols.index(f"beam{i}_valid") for i in range(4)]]
    k = np.flatnonzero((data[:, cols.index("valid")] < 0.5) & (lock[:, 0] > 0.5) & (lock.sum(axis=1) == 3)
                       & (data[:, 0] > 30.0))[::5][:15]
    data[k, cols.index("beam0")] += 0.6
    bad = dataclasses.replace(ds, dvl=vanav.streams.Table(ds.dvl.columns, data))
    rmse = {}
    for name, d, cfg in (("clean", ds, MekfConfig()), ("open", bad, MekfConfig()),
                         ("gated", bad, MekfConfig(gates={"dvl_beam": 0.999}))):
        tr = run_mekf(d, cfg)
        e = vanav.evaluate(tr, ds.truth).e_p
        rmse[name] = (float(np.sqrt(np.mean(e ** 2))), tr.stats.gated.get("dvl_beam", 0))
    assert rmse["open"][0] > 4.0 * rmse["clean"][0], rmse
    assert rmse["gated"][1] == 15 and rmse["gated"][0] == pytest.approx(rmse["clean"][0], abs=0.002), rmse


def test_dvl_samples_are_rejected_and_counted_by_reason(exp2_run):
    ds, tr = exp2_run
    c = tr.stats.streams["dvl"]
    assert c.total == len(ds.dvl) and c.rejected["no_bottom_lock"] == int(np.sum(ds.dvl["valid"] == 0))
    dvl = ds.dvl.data.copy()
    dvl[100, 1] = 3.9  # beyond the A50's 3.75 m/s
    import dataclasses

    tr2 = run_mekf(dataclasses.replace(ds.between(0, 30), dvl=vanav.streams.Table(ds.dvl.columns, dvl).between(0, 30)))
    assert tr2.stats.streams["dvl"].rejected["over_speed"] == 1


def test_bad_imu_samples_in_streaming_use_are_skipped_and_counted():
    x0 = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0])
    m = Mekf(x0, np.eye(15) * 1e-4, np.eye(12) * 1e-6)
    f = np.array([0.0, 0.0, -m.g])
    w = np.zeros(3)
    m.step(f, w, 0.004)
    m.step([np.nan, 0, 0], w, 0.004)
    m.step(f, w, -0.004)
    m.step(f, w, 0.5)  # a gap: bridged in sub-steps
    assert m.counts == {"imu_nonfinite": 1, "imu_bad_interval": 1, "imu_gap_bridged": 1}
    np.testing.assert_allclose(m.p, 0.0, atol=1e-9)  # at rest it stays put
    assert m.t == pytest.approx(0.508)
    assert np.all(np.isfinite(m.P))


def test_lever_arm_dvl_update_in_a_turn_has_no_bias():
    # A vehicle yawing at 0.3 rad/s, at rest at its centre: a bow DVL sees the lever-arm velocity;
    # with the lever arm in the model the update leaves the velocity at zero.
    x0 = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0])
    m = Mekf(x0, np.eye(15) * 1e-2, np.eye(12) * 1e-8, config=MekfConfig(dead_reckoning="off"))
    lever = np.array([0.8, 0.0, 0.35])
    for _ in range(200):
        w = np.array([0.0, 0.0, 0.3])
        R = g.quat_to_rot(m.q)
        f = R.T @ np.array([0, 0, -m.g])
        z = np.cross(w, lever)  # the DVL point's velocity (body = DVL frame)
        m.step(f, w, 0.004, [DvlAid(z, 1e-4, lever_arm=lever)])
    assert np.abs(m.v).max() < 0.01


def test_initialisation_from_the_first_accepted_tag_pose():
    ds = vanav.simulate("exp2", seed=4)
    import dataclasses

    ds2 = dataclasses.replace(ds, suite=ds.suite.replace(initial_state=None), truth=None)
    tr = run_mekf(ds2)
    assert tr.stats.initialised_from == "tag"
    assert tr.t[0] == pytest.approx(_first_accepted_tag_time(ds), abs=0.005)
    r = vanav.evaluate(tr, ds.truth)
    assert r.e_p[r.t > tr.t[0] + 10].max() < 0.3


def test_trajectory_files_round_trip_and_tum_is_on_the_original_clock(exp2_run, tmp_path):
    ds, tr = exp2_run
    csv, tum = tr.every(25).save(tmp_path)
    back = vanav.load_trajectory(tmp_path)
    np.testing.assert_array_equal(back.x, tr.x[::25])
    np.testing.assert_array_equal(back.sigma, tr.sigma[::25])
    assert list(back.mode) == list(tr.mode[::25])
    first = tum.read_text().splitlines()[0].split()
    assert float(first[0]) == pytest.approx(ds.t0_ns * 1e-9 + tr.t[0], abs=1e-6)
    np.testing.assert_allclose([float(v) for v in first[1:4]], tr.p[0], atol=1e-12)
    np.testing.assert_allclose([float(v) for v in first[4:8]], [*tr.q[0, 1:], tr.q[0, 0]], atol=1e-12)


def _stream_inputs(seed=2, t0=38.0, t1=48.0):
    ds = vanav.simulate("exp2", seed=seed).between(t0, t1)
    cfg = MekfConfig()
    imu = ImuModel.from_config(ds.suite.imu)
    f_b, w_b = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    k0, x0, _ = initial_state(ds, TagBundleModel.from_config(ds.suite.tags, ds.suite.camera), f_b)
    items, _ = schedule_aids(ds, cfg, ds.imu.t, k0)
    t = ds.imu.t
    aids = [(t[k] - 1e-4, aid) for k, aid in items]  # measured just before the sample that closes their interval
    return ds, cfg, f_b, w_b, k0, x0, t, aids


def _feed(delay_s, window_s):
    from vanav.filters import RealtimeMekf

    ds, cfg, f_b, w_b, k0, x0, t, aids = _stream_inputs()
    rt = RealtimeMekf(Mekf.from_suite(ds.suite, x0, config=cfg, t0=t[k0]), late_window_s=window_s)
    queue = sorted(aids, key=lambda a: a[0] + (delay_s if a[1].name.startswith("tag") else 0.0))
    arrive = [a[0] + (delay_s if a[1].name.startswith("tag") else 0.0) for a in queue]
    j = 0
    for k in range(k0, t.size):
        while j < len(queue) and arrive[j] <= t[k]:
            rt.add_aid(*queue[j])
            j += 1
        rt.add_imu(t[k], f_b[k], w_b[k])
    for a in queue[j:]:  # still in flight at the end
        rt.add_aid(*a)
    return rt


@pytest.mark.slow
def test_late_tag_poses_are_applied_at_their_own_time():
    on_time = _feed(0.0, 0.2)
    late = _feed(0.08, 0.2)  # tag poses arrive 80 ms after they were taken
    assert late.rolled_back > 50 and late.dropped_late == 0 and on_time.rolled_back == 0
    np.testing.assert_allclose(late.mekf.posterior_x, on_time.mekf.posterior_x, atol=1e-12)
    np.testing.assert_allclose(late.mekf.posterior_P, on_time.mekf.posterior_P, atol=1e-15)
    too_late = _feed(0.5, 0.2)
    assert too_late.dropped_late > 50  # beyond the window: dropped and counted


def test_a_covariance_that_is_not_positive_definite_is_repaired_and_counted():
    x0 = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0])
    P0 = np.eye(15) * 1e-4
    P0[0, 1] = P0[1, 0] = 2e-4  # indefinite: eigenvalue -1e-4
    m = Mekf(x0, P0, np.eye(12) * 1e-8)
    m.step(np.array([0, 0, -m.g]), np.zeros(3), 0.004, [PositionAid(np.zeros(3), 1e-2)])
    assert m.n_repairs == 1
    assert np.linalg.eigvalsh(m.posterior_P).min() > 0.0


def test_a_stream_without_its_suite_section_is_used_with_defaults_and_a_warning():
    import dataclasses

    from vanav.errors import DataWarning

    ds = vanav.simulate("exp2", seed=7).between(0.0, 20.0)
    bare = dataclasses.replace(ds, suite=ds.suite.replace(dvl=None))
    with pytest.warns(DataWarning, match=r"dvl data but no \[dvl\] section"):
        tr = run_mekf(bare)
    assert tr.stats.streams["dvl"].total == len(ds.dvl) and tr.stats.updates.get("dvl", 0) + tr.stats.dead_reckoning_holds > 0


def _dense_transition(kind, R, f, w, vhold, h, t_acc, t_gyro):
    """Ad = I + hA + (hA)^2/2 from the dense 15x15 A of eq. (38) (INS) or of the dead-reckoning
    error model (velocity slot = held body velocity), built from the equations, not the blocks."""
    A = np.zeros((15, 15))
    I3 = np.eye(3)
    if kind == "ins":
        A[0:3, 3:6] = I3
        A[3:6, 6:9] = -R
        A[3:6, 9:12] = -R @ g.skew(f)
    else:
        A[0:3, 3:6] = R
        A[0:3, 9:12] = -R @ g.skew(vhold)
    A[6:9, 6:9] = -I3 / t_acc
    A[9:12, 9:12] = -g.skew(w)
    A[9:12, 12:15] = -I3
    A[12:15, 12:15] = -I3 / t_gyro
    hA = h * A
    return np.eye(15) + hA + 0.5 * hA @ hA


@pytest.mark.parametrize("kind", ["ins", "dr"])
def test_compiled_covariance_prediction_equals_the_dense_transition(kind):
    # the compiled core's pieces have no public API: they are tested here directly
    from vanav.filters import _core as core

    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x = np.zeros(16)
        x[9:13] = q
        x[6:9] = rng.normal(size=3) * 0.01
        x[13:16] = rng.normal(size=3) * 0.001
        f, w = np.array([0.3, -0.2, -9.8]) + rng.normal(size=3), rng.normal(size=3) * 0.3
        vhold = rng.normal(size=3)
        h, t_acc, t_gyro = 0.004 + 0.01 * rng.random(), 300.0, 900.0
        B = rng.normal(size=(15, 15))
        P = B @ B.T * 1e-2 + np.eye(15) * 1e-4
        cfg = np.zeros(core.N_CFG)
        cfg[core.C_T_ACC], cfg[core.C_T_GYRO], cfg[core.C_G], cfg[core.C_Q_DIAG] = t_acc, t_gyro, 9.81, 1.0
        cfg[core.C_DR_MODE] = core.DR_PROPAGATE
        st = np.zeros(core.N_ST)
        st[core.S_MODE] = 0.0 if kind == "ins" else 1.0
        ws15, ws3, wsf = core.workspace()
        core.prior_blocks(x, f, w, ws3)
        Pc = P.copy()
        core.predict_core(x.copy(), Pc, vhold, st, h, np.zeros((12, 12)), cfg, ws3, wsf)  # no process noise
        Phi = _dense_transition(kind, g.quat_to_rot(q), f - x[6:9], w - x[13:16], vhold, h, t_acc, t_gyro)
        ref = Phi @ P @ Phi.T
        np.testing.assert_allclose(Pc, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
        if kind == "dr":  # the hold's lag: the body velocity's change the IMU measures, integrated
            R = g.quat_to_rot(q)
            dv = h * ((f - x[6:9]) + 9.81 * R[2, :] - np.cross(w - x[13:16], vhold))
            np.testing.assert_allclose(st[core.S_HOLD_DV:core.S_HOLD_DV + 3], dv, rtol=1e-12)
            np.testing.assert_allclose(st[core.S_HOLD_LAG:core.S_HOLD_LAG + 3], h * R @ (dv / 2), rtol=1e-12)
        assert np.array_equal(Pc, Pc.T)


def test_compiled_stacked_update_equals_the_textbook_joseph_form():
    # the compiled core's pieces have no public API: they are tested here directly
    from vanav.filters import _core as core

    rng = np.random.default_rng(5)
    for m in (1, 3, 7, 10):
        B = rng.normal(size=(15, 15))
        P = B @ B.T * 1e-2 + np.eye(15) * 1e-4
        H = rng.normal(size=(m, 15)) * (rng.random((m, 15)) < 0.4)
        C = rng.normal(size=(m, m))
        Rm = C @ C.T * 1e-3 + np.eye(m) * 1e-3
        HP = np.empty((m, 15))
        core._hp(H, P, HP)
        S = np.empty((m, m))
        core._innovation_cov(HP, H, Rm, S)
        Kt = core._gain_t(HP, S)
        Pc = P.copy()
        core._joseph(Pc, Kt, H, Rm, HP, np.empty((15, 15)))
        S_ref = H @ P @ H.T + Rm
        K_ref = P @ H.T @ np.linalg.inv(S_ref)
        IKH = np.eye(15) - K_ref @ H
        P_ref = IKH @ P @ IKH.T + K_ref @ Rm @ K_ref.T
        np.testing.assert_allclose(S, S_ref, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(Kt.T, K_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Pc, P_ref, rtol=0, atol=1e-12 * np.abs(P_ref).max())
        assert np.array_equal(Pc, Pc.T)


def test_a_non_finite_measurement_is_rejected_and_counted_not_fused():
    x0 = np.zeros(16)
    x0[9] = 1.0
    m = Mekf.from_suite(vanav.default_suite(), x0)
    P_before = m.P.copy()
    bad = PositionAid(np.array([np.nan, 0.0, 0.0]), np.eye(3))
    good = DvlAid(np.array([0.5, 0.0, 0.0]), np.eye(3) * 1e-4)
    m.step(np.array([0.0, 0.0, -9.82]), np.zeros(3), 0.004, [bad, good])
    assert np.all(np.isfinite(m.x)) and np.all(np.isfinite(m.P))
    assert m.rejected == {bad.name: 1}
    assert m.posterior_P[3, 3] < P_before[3, 3]  # the finite DVL sample was still used


def test_the_gravity_reference_is_off_by_default_because_at_its_sigma_it_adds_nothing():
    """Why ``[mekf] gravity_aid`` defaults to "never" (the paper stacks it with every absolute aid):
    on exp2 with a 4-deg initial tilt error, the DVL's velocity alone brings roll and pitch back,
    and the paper's gravity reference changes neither the position nor the attitude; its NIS is
    about 0.01 against 3 -- its 1-sigma, wide enough for an accelerating vehicle, is over ten times
    what the residual shows on a boat -- so it claims information it does not deliver."""
    import dataclasses

    ds = vanav.simulate("exp2", seed=0)
    ini = ds.suite.initial_state
    tilted = dataclasses.replace(ini, rpy_deg=(ini.rpy_deg[0] + 4.0, ini.rpy_deg[1] - 4.0, ini.rpy_deg[2]),
                                 sigma_rpy_deg=(5.0, 5.0, ini.sigma_rpy_deg[2]))
    ds = dataclasses.replace(ds, suite=ds.suite.replace(initial_state=tilted))
    assert MekfConfig().gravity_aid == "never" and MekfConfig.paper().gravity_aid == "with-absolute"
    off, on = vanav.run(ds), vanav.run(ds, config=MekfConfig(gravity_aid="with-absolute"))
    assert "gravity" not in off.nis and 0.0 < on.nis["gravity"].value.mean() < 0.05
    k = np.searchsorted(off.t, ds.truth.t[ds.truth.t > 10.0])
    q_true = ds.truth[["qw", "qx", "qy", "qz"]][ds.truth.t > 10.0]
    for tr in (off, on):  # roll and pitch recovered by the DVL within 10 s, with or without it
        e = np.degrees(np.abs(g.quat_to_euler(tr.q[k])[:, :2] - g.quat_to_euler(q_true)[:, :2]))
        assert np.percentile(e, 95) < 0.3
    a, b = vanav.evaluate(off, ds.truth).metrics, vanav.evaluate(on, ds.truth).metrics
    assert abs(a["pos_rmse_m"] - b["pos_rmse_m"]) < 1e-3 and abs(a["yaw_rmse_deg"] - b["yaw_rmse_deg"]) < 1e-3
    assert np.max(np.abs(off.q[k] - on.q[k])) < 1e-3


def _accelerating(config, a, v0, rate, dt_ping, t_end, pings_until=math.inf):
    """A level vehicle accelerating at ``a`` along north from ``v0``, exact IMU, an exact DVL
    every ``dt_ping`` until ``pings_until``, no absolute aid: the filter after ``t_end`` and
    its along-track error."""
    x0 = np.array([0, 0, 0, v0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0])
    m = Mekf(x0, np.eye(15) * 1e-6, np.eye(12) * 1e-12, config=config)
    h = 1.0 / rate
    n = int(round(t_end * rate))
    every = int(round(dt_ping * rate))
    for k in range(n):
        t = k * h
        aids = [DvlAid(np.array([v0 + a * t, 0.0, 0.0]), 1e-6)] if (k % every == 0 and t < pings_until) else []
        m.step(np.array([a, 0.0, -m.g]), np.zeros(3), h, aids)
    t_end = n * h
    return m, (v0 * t_end + 0.5 * a * t_end**2) - m.p[0]


@pytest.mark.parametrize("dr", ["freeze", "propagate", "constant-acceleration"])
def test_dead_reckoning_of_a_steady_acceleration_hold_lags_by_half_a_dt2_per_ping(dr):
    """A level vehicle accelerating at 0.2 m/s^2 along north for 20 s, exact IMU and 5-Hz DVL,
    no absolute aid: the paper's nearest-neighbour hold (Algorithm 2, ``freeze``) falls behind by
    ``a dt^2 / 2`` each ping interval -- 0.004 m, 0.38 m after 95 intervals. vanav's hold makes
    each interval's lag good at the next ping (the trapezoid rule), so only the last interval's
    is left; the paper's proposed constant-acceleration model extrapolates the last two pings."""
    a, dt_ping, t_end = 0.2, 0.2, 20.0
    m, err = _accelerating(MekfConfig(dead_reckoning=dr), a, 0.5, 250.0, dt_ping, t_end)
    assert m.mode == "dead-reckoning"
    if dr == "freeze":
        lag = 0.5 * a * dt_ping**2 * (t_end - 1.0) / dt_ping  # from the entry into dead reckoning at 1 s
        assert err == pytest.approx(lag, rel=0.1)
    elif dr == "propagate":
        assert 0.0 <= err <= 0.5 * a * dt_ping**2 + 1e-6  # the lag since the last ping, no more
    else:
        assert abs(err) < 0.02
    assert abs(m.p[1]) < 1e-9 and m.P[0, 0] > 0.0


def test_when_the_pings_stop_the_lag_the_imu_measures_is_in_the_covariance():
    """Accelerating at 0.2 m/s^2, the 5-Hz DVL stops at 10 s (a bottom lost, or a ping of two
    beams): by 14 s the held velocity is 0.84 m/s behind and the position 1.76 m. Before the
    next ping could make it good the covariance carries that lag (it held 4.5 mm), so a fix
    would be weighed as it should, not gated."""
    a = 0.2
    m, err = _accelerating(MekfConfig(), a, 0.5, 100.0, 0.2, 14.0, pings_until=10.0)
    assert err == pytest.approx(0.5 * a * 4.2**2, rel=1e-3)  # since the last ping, at 9.8 s
    assert math.sqrt(m.P[0, 0]) == pytest.approx(err, rel=0.02)


def test_a_lag_no_ping_made_good_adds_up_in_the_covariance_with_its_sign():
    """Pings 6 s apart (beyond the trapezoid's reach) while accelerating at 0.2 m/s^2: each gap
    leaves the hold 3.6 m behind, the errors add with one sign, and so does the position's
    variance: after n gaps it holds the square of their sum, not n times 3.6^2 m^2."""
    from vanav.filters._core import TRAPEZOID_MAX_GAP_S

    a, dt_ping = 0.2, 6.0
    assert dt_ping > TRAPEZOID_MAX_GAP_S
    m, err = _accelerating(MekfConfig(dr_accel_psd=0.0), a, 0.5, 100.0, dt_ping, 4 * dt_ping + 0.01)
    assert m.mode == "dead-reckoning"
    # dead reckoning from 1 s: the first gap loses int_1^6 a t dt = 3.5 m, the next three 3.6 m
    # each, the last step since the ping a h^2 / 2
    assert err == pytest.approx(0.5 * a * (dt_ping**2 - 1.0) + 3 * 0.5 * a * dt_ping**2, rel=1e-3)
    assert math.sqrt(m.P[0, 0]) == pytest.approx(err, rel=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("true_bias", [1e-4, 5e-3])
def test_a_dvl_only_mission_with_an_unknown_gyro_bias_keeps_roll_and_pitch(true_bias):
    """A DVL-only mission (exp1-s3: 180 s, no tags) started with a 0.02 rad/s gyro-bias sigma, as
    on a vehicle whose bias nobody measured. Dead reckoning at once (the former rule) never fuses
    the DVL: the bias stays unknown and roll and pitch wander by degrees. Now the filter dead
    reckons only once the gyro biases are known to ``dr_max_gyro_bias_sigma``; until then the DVL
    is fused in the error state and the biases are estimated: roll and pitch stay within half a
    degree, and the attitude and bias errors are as their covariance says (mean NEES, 3 dof each,
    below 6) -- also for gyro biases of 5e-3 rad/s, which before the estimates followed their
    Gauss-Markov model left both NEES in the thousands."""
    import dataclasses

    from vanav.sim import SensorSettings

    for seed in range(2):
        ds = vanav.simulate("exp1-s3", seed=seed, settings=SensorSettings(gyro_bias0_sigma=true_bias))
        ini = ds.suite.initial_state
        ds = dataclasses.replace(ds, suite=ds.suite.replace(initial_state=dataclasses.replace(ini, sigma_b_gyro=0.02)))
        tr = ds.truth
        for rule, cfg in (("new", MekfConfig()), ("old", MekfConfig(dr_max_gyro_bias_sigma=10.0))):
            res = list(stream_mekf(ds, cfg, every=250))
            i = np.clip(np.searchsorted(tr.t, [r[0] for r in res]), 0, len(tr) - 1)
            X, P = np.array([r[1] for r in res]), np.array([r[2] for r in res])
            q_true = tr[["qw", "qx", "qy", "qz"]][i]
            rp = np.degrees(np.abs(g.quat_to_euler(X[:, 9:13]) - g.quat_to_euler(q_true)))[:, :2]
            if rule == "old":
                assert rp.max() > 5.0, seed
                continue
            assert rp.max() < 0.5, seed
            assert 0.5 < np.mean([r[3] == "dead-reckoning" for r in res]) < 0.95  # it did dead reckon, later
            dth = g.quat_log(g.quat_mul(g.quat_conj(X[:, 9:13]), q_true))
            eb = tr[["bgx", "bgy", "bgz"]][i] - X[:, 13:16]
            nees_att = np.einsum("ni,ni->n", dth, np.linalg.solve(P[:, 9:12, 9:12], dth[..., None])[..., 0])
            nees_bias = np.einsum("ni,ni->n", eb, np.linalg.solve(P[:, 12:15, 12:15], eb[..., None])[..., 0])
            assert np.mean(nees_att) < 6.0 and np.mean(nees_bias) < 6.0, (seed, nees_att.mean(), nees_bias.mean())
