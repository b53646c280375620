"""The fixed-lag smoother fed sample by sample (vanav.graph.OnlineFixedLag): the offline
smoother's keyframes exactly, late aids counted, keyframes skipped when it falls behind."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import vanav
from vanav.errors import InputError
from vanav.graph import OnlineFixedLag
from vanav.graph.fixed_lag import FixedLagRun
from vanav.graph.problem import build_problem
from vanav.measurements import collect_measurements, prepare
from vanav.models import ImuModel

pytestmark = pytest.mark.filterwarnings("ignore::vanav.DataWarning")


@pytest.fixture(scope="module")
def mission():
    """30 s of exp2: DVL throughout, the tags from about 35 s, the approach and the turn (the
    bundle poses: the online smoother is fed the live system's aids, not tag corners)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = vanav.simulate("exp2", seed=0).between(40.0, 70.0).without("tag_detections")
        prob = build_problem(ds)
    return ds, prob


def _feed(ds, prob, on, aid_delay_s=0.0, behind_from=None):
    """The mission's body-frame samples and aids in time order (each aid handed over ``aid_delay_s``
    after its time), as a live source gives them."""
    dsp = prepare(ds)
    imu = ImuModel.from_config(dsp.suite.imu)
    f, w = imu.to_body(dsp.imu[["ax", "ay", "az"]], dsp.imu[["wx", "wy", "wz"]])
    k0 = int(np.searchsorted(dsp.imu.t, prob.t_imu[0]))
    cfg = prob.cfg
    items, _, _ = collect_measurements(dsp, cfg.aids, cfg.use_front_end_cov, cfg.heading_gradient,
                                       t_min=prob.kf_t[0], t_max=prob.kf_t[-1])
    on.start(prob.t_imu[0], prob.x0, prob.sig0)
    j = 0
    used = 0
    for i in range(k0, dsp.imu.t.size):
        t = dsp.imu.t[i]
        while j < len(items) and items[j][0] + aid_delay_s <= t:
            used += on.add_aid(*items[j])
            j += 1
        if behind_from is not None and t >= behind_from:
            on.behind(t + 2.0)  # the caller's queue holds 2 s more than this
        on.add_imu(t, f[i], w[i])
    for item in items[j:]:
        used += on.add_aid(*item)
    on.finish()
    return len(items), used


def test_fed_sample_by_sample_it_is_the_offline_smoother_exactly(mission):
    ds, prob = mission
    off = FixedLagRun(prob).run()
    got, smoothed = {}, {}
    on = OnlineFixedLag(ds.suite, prob.cfg, on_keyframe=lambda e: got.__setitem__(e.k, e),
                        on_smoothed=lambda e: smoothed.__setitem__(e.k, e))
    n, used = _feed(ds, prob, on)
    assert used == n and on.stats.too_late == 0 and on.stats.keyframes_skipped == 0
    assert sorted(got) == list(range(prob.K)) and sorted(smoothed) == list(range(prob.K))
    # the same factors in the same updates: the same numbers, to the last bit
    np.testing.assert_array_equal(np.array([got[k].x for k in range(prob.K)]), off.xk)
    np.testing.assert_array_equal(np.array([smoothed[k].x for k in range(prob.K)]), off.xs)
    have = [k for k in range(prob.K) if got[k].P is not None]
    assert have == [k for k in range(prob.K) if np.isfinite(off.cov_X[k, 0, 0])]
    k = have[len(have) // 2]
    R = vanav.geometry.quat_to_rot(off.xk[k, 9:13])
    np.testing.assert_allclose(got[k].P[0:3, 0:3], R @ off.cov_X[k, 3:6, 3:6] @ R.T, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(got[k].P[3:6, 3:6], off.cov_V[k])
    # and honest: NEES of the horizontal position against the truth, NIS per sensor near its dimension
    tr = ds.truth
    t = np.array([got[k].t for k in have])
    e = np.array([got[k].x[0:2] for k in have]) - np.column_stack([np.interp(t, tr.t, tr["n"]),
                                                                   np.interp(t, tr.t, tr["e"])])
    nees = np.array([ek @ np.linalg.solve(got[k].P[0:2, 0:2], ek) for ek, k in zip(e, have)])
    assert np.max(np.linalg.norm(e, axis=1)) < 0.15 and 0.5 < nees.mean() < 4.0
    nis = on.nis_mean()
    assert set(nis) == {"dvl", "tag_position", "tag_heading"}
    assert 1.0 < nis["dvl"] < 6.0 and 0.3 < nis["tag_heading"] < 3.0


def test_aids_later_than_the_hold_are_counted_not_used(mission):
    ds, prob = mission
    on = OnlineFixedLag(ds.suite, prob.cfg, hold_s=0.1)
    n, used = _feed(ds, prob, on, aid_delay_s=0.25)  # every aid 0.25 s late: past its keyframe's 0.1 s hold
    assert on.stats.too_late == n - used and 0.5 * n < on.stats.too_late
    on2 = OnlineFixedLag(ds.suite, prob.cfg, hold_s=0.4)
    n2, used2 = _feed(ds, prob, on2, aid_delay_s=0.25)  # within a 0.4 s hold: all used
    assert used2 == n2 and on2.stats.too_late == 0


def test_behind_the_data_it_skips_keyframes_and_stays_on_track(mission):
    ds, prob = mission
    got = []
    on = OnlineFixedLag(ds.suite, prob.cfg, max_behind_s=1.0, on_keyframe=got.append)
    _feed(ds, prob, on, behind_from=55.0)
    st = on.stats
    # from 55 s on every grid point is skipped: keyframes at 10 Hz to 55 s, then only the end
    assert st.keyframes_skipped >= 140 and st.keyframes == prob.K - st.keyframes_skipped
    assert got[-1].t == pytest.approx(prob.kf_t[-1])
    tr = ds.truth
    e = got[-1].x[0:2] - [np.interp(got[-1].t, tr.t, tr["n"]), np.interp(got[-1].t, tr.t, tr["e"])]
    assert np.linalg.norm(e) < 0.5  # one 15-s interval with its DVL and tag factors


def test_bad_use_is_one_clear_error(mission):
    ds, prob = mission
    on = OnlineFixedLag(ds.suite, prob.cfg)
    with pytest.raises(RuntimeError, match="start"):
        on.add_imu(0.0, np.zeros(3), np.zeros(3))
    on.start(prob.t_imu[0], prob.x0)
    with pytest.raises(InputError, match="first IMU sample"):
        on.add_imu(prob.t_imu[0] + 1.0, np.zeros(3), np.zeros(3))
    with pytest.raises(InputError, match="16 finite"):
        on.start(0.0, np.full(16, np.nan))
    with pytest.raises(InputError, match="hold_s"):
        OnlineFixedLag(ds.suite, prob.cfg, hold_s=-1.0)
    bad_q = prob.x0.copy()
    bad_q[9] = 2.0
    for args, why in (((0.0, bad_q), "norm"), ((np.nan, prob.x0), "finite"), ((0.0, prob.x0, np.ones(3)), "15 finite"),
                      ((0.0, prob.x0, np.full(15, np.nan)), "15 finite")):
        with pytest.raises(InputError, match=why):
            OnlineFixedLag(ds.suite, prob.cfg).start(*args)


def test_samples_it_cannot_use_are_counted_and_never_poison_it(mission):
    """A NaN or Inf sample, a repeated stamp, an aid at a non-finite time or after the end: counted
    in ``skipped``, and the estimate is the one without them."""
    ds, prob = mission
    clean = OnlineFixedLag(ds.suite, prob.cfg)
    _feed(ds, prob, clean)
    dirty = OnlineFixedLag(ds.suite, prob.cfg)
    orig = dirty.add_imu
    n = {"k": 0}

    def add_imu(t, f, w):  # every 100th sample preceded by a poisoned copy of it and followed by a repeat
        n["k"] += 1
        if n["k"] % 100 == 50:
            orig(t, np.array([np.nan, 0.0, 0.0]), w)
            orig(t, f, np.array([np.inf, 0.0, 0.0]))
        orig(t, f, w)
        if n["k"] % 100 == 50:
            orig(t, f, w)

    dirty.add_imu = add_imu
    _feed(ds, prob, dirty)
    assert dirty.skipped["imu_nonfinite"] == 2 * (n["k"] // 100 + (n["k"] % 100 >= 50))
    assert dirty.skipped["imu_out_of_order"] == dirty.skipped["imu_nonfinite"] // 2
    np.testing.assert_array_equal(dirty.estimate().x, clean.estimate().x)
    with pytest.raises(RuntimeError, match="finished"):
        dirty.add_imu(prob.t_imu[-1] + 1.0, np.zeros(3), np.zeros(3))
    from vanav.models import DvlModel

    late = OnlineFixedLag(ds.suite, prob.cfg)
    late.start(prob.t_imu[0], prob.x0)
    late.add_imu(prob.t_imu[0], np.array([0.0, 0.0, -9.8]), np.zeros(3))
    aid = DvlModel.from_config(ds.suite.dvl).aid(np.zeros(3))
    assert not late.add_aid(np.nan, aid) and late.add_aid(prob.t_imu[0] + 1e6, aid)
    late.finish()
    assert late.skipped["aid_nonfinite"] == 1 and late.skipped["aid_after_end"] == 1
