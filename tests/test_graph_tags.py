"""The factor graphs' tag factors (corners, bundle pose, 6-DoF pose) and the calibrations they
estimate (clock offsets, camera extrinsics, the DVL lever arm), on simulated missions whose
streams are drawn from the noise their models state."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import vanav
from vanav.errors import InputError
from vanav.filters import run_mekf
from vanav.graph import GraphConfig, run_batch, run_fixed_lag
from vanav.graph.problem import build_problem
from vanav.sim.sensors import SensorSettings
from vanav.streams import Table


def _window_stats(tr, truth, t0: float, t1: float):
    r = vanav.evaluate(tr, truth)
    m = (r.t >= t0) & (r.t < t1)
    return float(np.sqrt(np.mean(r.e_p[m] ** 2))), float(np.nanmean(r.nees[m]))


@pytest.fixture(scope="module")
def tagged_mission():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = vanav.simulate("exp2", seed=2)
        return ds, run_mekf(ds)


@pytest.mark.parametrize("kind", ["corners", "full-pose", "bundle-pose"])
def test_each_tag_factor_fixes_the_position_with_an_honest_covariance(tagged_mission, kind):
    """exp2 batch while the tags are in view (40-130 s): millimetres, and a 6-dof NEES in the
    honest-to-conservative range (the simulator draws each stream from the noise its model states).
    The 6-DoF pose also pins roll and pitch from every frame, to 0.002 deg: there the estimate is
    overconfident (measured on this mission: NEES 10.8, roll's 4.2 per axis, position's 3.4), the
    only factor whose bound is wider."""
    ds, mekf = tagged_mission
    tr = run_batch(ds, GraphConfig(tag_factor=kind), init=mekf)
    sensors = {"corners": {"tag_corners"}, "full-pose": {"tag_pose"}, "bundle-pose": {"tag_position", "tag_heading"}}[kind]
    assert sensors <= set(tr.stats.updates) and "tags" in tr.stats.streams
    rmse, nees = _window_stats(tr, ds.truth, 40.0, 130.0)
    assert rmse < 0.01 and 1.5 < nees < (12.0 if kind == "full-pose" else 9.0), (rmse, nees)


def test_one_tag_in_view_now_contributes(tagged_mission):
    """Only one tag's corners, no bundle poses (Algorithm 1 would take none: two tags or more): the
    corner factors alone hold the position to centimetres while the tags are in view, where the
    DVL alone drifts by decimetres; the covariance stays honest."""
    ds, mekf = tagged_mission
    td = ds.tag_detections
    one = dataclasses.replace(ds, tag_pose=None, tag_detections=td.mask(td["id"] == 1))
    tr = run_batch(one, GraphConfig(), init=mekf)
    assert tr.stats.updates["tag_corners"] == int(np.sum(td["id"] == 1)) > 1000
    rmse, nees = _window_stats(tr, ds.truth, 40.0, 130.0)
    dvl = run_batch(ds.without("tag_pose", "tag_detections"), GraphConfig(), init=mekf)
    rmse_dvl, _ = _window_stats(dvl, ds.truth, 40.0, 130.0)
    assert rmse < 0.03 and rmse_dvl > 5 * rmse and 1.5 < nees < 9.0, (rmse, rmse_dvl, nees)


def test_corner_factors_without_detections_are_refused_in_one_line():
    ds = vanav.simulate("exp2", seed=0).between(40.0, 50.0).without("tag_detections")
    with pytest.raises(InputError, match=r'tag_factor = "corners" needs each tag\'s corners'):
        build_problem(ds, GraphConfig(tag_factor="corners"))


def test_clock_offsets_are_recovered_and_the_errors_they_caused_disappear():
    """The camera's stamps 30 ms and the DVL's 50 ms late against the IMU (Kalibr finds 20-50 ms on
    real suites): ignored, the batch's NEES is in the hundreds; estimated (``[graph] clock_offsets
    = "estimate"``), both smoothers recover each offset within 3 ms, inside 3 of its reported
    sigmas, and the batch's error and NEES are those of the mission without offsets."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clean = vanav.simulate("exp2", seed=0)
        late = vanav.simulate("exp2", seed=0, settings=SensorSettings(cam_clock_offset_s=0.030, dvl_clock_offset_s=0.050))
        m_clean, m_late = run_mekf(clean), run_mekf(late)
        est = GraphConfig(clock_offsets="estimate")
        ref = vanav.evaluate(run_batch(clean, GraphConfig(), init=m_clean), clean.truth).metrics
        ignored = vanav.evaluate(run_batch(late, GraphConfig(), init=m_late), late.truth).metrics
        batch = run_batch(late, est, init=m_late)
        fixed = run_fixed_lag(late, est)
    for tr in (batch, fixed):
        got = tr.stats.clock_offsets
        assert set(got) == {"dvl", "camera"}
        for name, truth in (("camera", 0.030), ("dvl", 0.050)):
            value, sigma = got[name]
            assert abs(value - truth) < 0.003 and abs(value - truth) < 3.0 * sigma + 1e-4, (name, got)
    fixed_m = vanav.evaluate(batch, late.truth).metrics
    assert ignored["nees_mean"] > 50.0
    assert fixed_m["pos_rmse_m"] < 1.1 * ref["pos_rmse_m"] + 5e-4 and fixed_m["nees_mean"] < 1.2 * ref["nees_mean"]
    assert "clock offsets (stamps late by): dvl +5" in batch.stats.summary(batch.t, batch.mode)


@pytest.mark.slow
def test_each_of_two_cameras_has_its_own_clock_offset():
    """harbor-tour leaving dock B (500-600 s): the bow camera's stamps 30 ms late, the stern
    camera's 10 ms, the DVL's 50 ms. One offset for both cameras would settle between the two;
    each camera's own (``camera:<name>``) is recovered within 3 ms, inside 3 of its sigmas, by the
    batch on the corners and on the bundle poses and by the fixed-lag smoother."""
    truth = {"camera:camera": 0.030, "camera:stern": 0.010, "dvl": 0.050}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = vanav.simulate("harbor-tour", seed=0, settings=SensorSettings(cam_clock_offset_s=(0.030, 0.010),
                                                                           dvl_clock_offset_s=0.050)).between(500.0, 600.0)
        assert set(np.unique(ds.tag_pose["camera"])) == {0, 1}
        runs = [vanav.run(ds, "batch", config=GraphConfig(clock_offsets="estimate", tag_factor=kind))
                for kind in ("corners", "bundle-pose")]
        runs.append(run_fixed_lag(ds, GraphConfig(clock_offsets="estimate")))
    for tr in runs:
        got = tr.stats.clock_offsets
        assert list(got) == ["dvl", "camera:camera", "camera:stern"], got
        for name, value in truth.items():
            est, sigma = got[name]
            assert abs(est - value) < 0.003 and abs(est - value) < 3.0 * sigma, (name, got)
    assert runs[0].stats.clock_offsets["camera:stern"][1] < 0.001  # the corners pin each camera's to under a ms


def test_camera_extrinsics_are_recovered_from_one_tag_aided_mission():
    """The suite's camera wrong by 1 deg (0.6, -0.5, 0.6 deg about its mount axes) and 5.2 cm:
    with the corner factors and ``[graph] camera_extrinsics = "estimate"`` the batch recovers the
    rotation within 0.1 deg and the translation within 1 cm per axis from the 3-minute exp1-s3
    (measured: 0.02 deg, 5 mm), each inside 3 of its reported sigmas, and the position error
    comes back from 25 cm to that of the correct suite (16.7 -> 18.2 mm measured)."""
    from vanav.geometry import so3_log
    from vanav.models import TagSite

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = vanav.simulate("exp1-s3", seed=0, with_tags=True)
        cam = ds.suite.camera
        wrong_cam = dataclasses.replace(cam, rotation_rpy_deg=tuple(np.add(cam.rotation_rpy_deg, (0.6, -0.5, 0.6))),
                                        t_b_cam_m=tuple(np.add(cam.t_b_cam_m, (0.03, -0.03, 0.03))))
        wrong = dataclasses.replace(ds, suite=ds.suite.replace(camera=wrong_cam))
        mekf = run_mekf(ds)
        right = vanav.evaluate(run_batch(ds, GraphConfig(), init=mekf), ds.truth).metrics
        as_is = vanav.evaluate(run_batch(wrong, GraphConfig(), init=mekf), ds.truth).metrics
        tr = run_batch(wrong, GraphConfig(camera_extrinsics="estimate"), init=mekf)
    R_true = TagSite.from_suite(ds.suite).by_camera[0][0].R_b_cam
    R_wrong = TagSite.from_suite(wrong.suite).by_camera[0][0].R_b_cam
    phi = np.degrees(so3_log(R_true @ R_wrong.T))  # R_b^cam = Exp(phi) R_b^cam(suite)
    e = tr.stats.camera_extrinsics[cam.name]
    rot_err = np.abs(np.asarray(e["rotation_deg"]) - phi)
    tr_err = np.abs(np.asarray(e["translation_m"]) - np.subtract(cam.t_b_cam_m, wrong_cam.t_b_cam_m))
    assert np.all(rot_err < 0.1) and np.all(rot_err < 3 * np.asarray(e["rotation_sigma_deg"]) + 1e-3), (rot_err, e)
    assert np.all(tr_err < 0.01) and np.all(tr_err < 3 * np.asarray(e["translation_sigma_m"]) + 1e-3), (tr_err, e)
    m = vanav.evaluate(tr, ds.truth).metrics
    assert as_is["pos_rmse_m"] > 10 * right["pos_rmse_m"]
    assert m["pos_rmse_m"] < 1.2 * right["pos_rmse_m"] and m["nees_mean"] < 9.0, (m["pos_rmse_m"], right["pos_rmse_m"])


def test_the_dvl_lever_arm_is_recovered():
    """The suite's DVL lever arm wrong by 5 cm on each axis: estimated (``[graph] dvl_lever_arm =
    "estimate"``) on the 3-minute exp1-s3 the batch puts it within 1 cm of the true (0.8, 0, 0.35) m
    (measured: 3 mm), inside 3 of its sigmas, and the error and NEES the wrong arm caused go."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = vanav.simulate("exp1-s3", seed=0, with_tags=True)
        dv = ds.suite.dvl
        wrong = dataclasses.replace(ds, suite=ds.suite.replace(
            dvl=dataclasses.replace(dv, lever_arm_m=tuple(np.add(dv.lever_arm_m, (0.05, -0.05, 0.05))))))
        mekf = run_mekf(ds)
        right = vanav.evaluate(run_batch(ds, GraphConfig(), init=mekf), ds.truth).metrics
        as_is = vanav.evaluate(run_batch(wrong, GraphConfig(), init=mekf), ds.truth).metrics
        tr = run_batch(wrong, GraphConfig(dvl_lever_arm="estimate"), init=mekf)
    la = tr.stats.dvl_lever_arm
    err = np.abs(np.subtract(la["lever_arm_m"], dv.lever_arm_m))
    assert np.all(err < 0.01) and np.all(err < 3 * np.asarray(la["sigma_m"])), la
    m = vanav.evaluate(tr, ds.truth).metrics
    assert as_is["nees_mean"] > 2 * right["nees_mean"] and as_is["pos_rmse_m"] > 2 * right["pos_rmse_m"]
    assert m["pos_rmse_m"] < 1.1 * right["pos_rmse_m"] and m["nees_mean"] < 1.2 * right["nees_mean"]


def test_bad_corners_are_rejected_or_outweighed_and_counted():
    """Corners no detector would give are left out and counted (off the image: 3000 px; mirrored:
    the wrong winding), plausible-looking wrong ones (300 and 50 px off) are outweighed by the
    default Huber threshold of the corner factors: the error is that of the clean mission."""
    from vanav.measurements import collect_tag_corners

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = vanav.simulate("exp2", seed=0).between(0.0, 60.0)
        td = ds.tag_detections
        d = td.data.copy()
        d[200, 2::2] += 3000.0
        d[300, 2::2] += 300.0
        d[400, 2::2] += 50.0
        d[500, 2:10] = d[500, [4, 5, 2, 3, 8, 9, 6, 7]]  # corners 0<->1, 2<->3: mirrored
        bad = dataclasses.replace(ds, tag_detections=Table(td.columns, d))
        _, counts = collect_tag_corners(bad)
        assert counts.rejected["off_image"] == 1 and counts.rejected["bad_quad"] == 1
        clean = vanav.evaluate(vanav.run(ds, "batch"), ds.truth).metrics
        for backend in ("batch", "fixed-lag"):
            m = vanav.evaluate(vanav.run(bad, backend), ds.truth).metrics
            ref = clean if backend == "batch" else vanav.evaluate(vanav.run(ds, backend), ds.truth).metrics
            assert m["pos_max_m"] < ref["pos_max_m"] + 0.005, (backend, m["pos_max_m"], ref["pos_max_m"])


def test_auto_falls_back_to_the_bundle_poses_when_no_corner_can_be_used():
    ds = vanav.simulate("exp2", seed=0).between(40.0, 60.0)
    td = ds.tag_detections
    d = td.data.copy()
    d[:, 1] += 100  # every tag of no bundle
    odd = dataclasses.replace(ds, tag_detections=Table(td.columns, d))
    with pytest.warns(vanav.errors.DataWarning, match="none of the .* tags' corners could be used .*unknown_tag"):
        prob = build_problem(odd, GraphConfig())
    assert {"tag_position", "tag_heading"} <= set(prob.meas.sensor)
