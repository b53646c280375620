"""Several tag regions (``[[tags.bundle]]``): the suite, eq. (1) per bundle against an analytic
case, the dataset and bag formats, detection of two bundles in one frame, and the whole-harbor
mission ``harbor-tour`` against its error and drift goals."""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import numpy as np
import pytest

import vanav
from vanav.cli import main
from vanav.errors import InputError
from vanav.evaluate import dock_metrics
from vanav.geometry import euler_to_rot, quat_to_rot
from vanav.measurements import collect_measurements, tag_model
from vanav.models import TagBundleModel, TagSite
from vanav.streams import Table
from vanav.suite import BundleConfig, load_suite, save_suite

TWO_DOCKS = """
[tags]
psi_off_deg = 228.5
[[tags.bundle]]
name = "north"
layout = { "0" = [0, 0, 0], "1" = [1, 0, 0] }
[[tags.bundle]]
name = "east"
psi_off_deg = 90.0
origin_n_m = [100.0, 50.0, 0.0]
layout = { "7" = [0, 0, 0], "8" = [0.8, 0, 0], "9" = [0, -0.7, 0] }
"""


def _suite(tmp_path, text=TWO_DOCKS):
    path = tmp_path / "suite.toml"
    path.write_text(text)
    return load_suite(path)


def test_bundles_are_read_written_back_and_the_single_layout_still_works(tmp_path):
    s = _suite(tmp_path)
    north, east = s.tags.bundles
    assert (north.name, north.psi_off_deg, north.origin_n_m) == ("north", 228.5, (0.0, 0.0, 0.0))
    assert (east.name, east.psi_off_deg, east.origin_n_m) == ("east", 90.0, (100.0, 50.0, 0.0))
    assert east.layout == {7: (0.0, 0.0, 0.0), 8: (0.8, 0.0, 0.0), 9: (0.0, -0.7, 0.0)}
    assert s.tags.all_ids == {0, 1, 7, 8, 9}
    save_suite(s, tmp_path / "again.toml")
    assert load_suite(tmp_path / "again.toml").tags == s.tags
    one = vanav.default_suite().tags  # today's single-bundle suite: one bundle at the NED origin
    (b,) = one.bundles
    assert b.layout == one.layout and b.origin_n_m == (0.0, 0.0, 0.0) and b.psi_off_deg == one.psi_off_deg


@pytest.fixture(scope="module")
def short_mission(tmp_path_factory):
    """5 s of exp1-s1 as a dataset directory (only read)."""
    folder = tmp_path_factory.mktemp("short") / "mission"
    vanav.simulate("exp1-s1", seed=0).between(0.0, 5.0).save(folder)
    return folder


@pytest.mark.parametrize("text, message", [
    ('[[tags.bundle]]\nname = "a"\nlayout = { "0" = [0, 0, 0], "1" = [1, 0, 0] }\n'
     '[[tags.bundle]]\nname = "b"\nlayout = { "1" = [0, 0, 0], "2" = [1, 0, 0] }\n',
     "'b' layout: tag id 1 is also in bundle 'a'"),
    ('[[tags.bundle]]\nname = "a"\nlayout = { "0" = [0, 0, 0] }\n', "'a' layout: 1 tag; a bundle needs at least two"),
    ('[tags]\n[tags.layout]\n"0" = [0, 0, 0]\n[[tags.bundle]]\nname = "a"\nlayout = { "3" = [0, 0, 0], "4" = [1, 0, 0] }\n',
     "[tags] layout: give the tags either"),
    ('[[tags.bundle]]\nlayout = { "3" = [0, 0, 0], "4" = [1, 0, 0] }\n', "#1: no name"),
    ('[[tags.bundle]]\nname = "a"\norigin = [0, 0, 0]\nlayout = { "3" = [0, 0, 0], "4" = [1, 0, 0] }\n',
     "unknown key 'origin' (did you mean origin_n_m?)"),
    ('[[tags.bundle]]\nname = "a"\norigin_n_m = [0, 0]\nlayout = { "3" = [0, 0, 0], "4" = [1, 0, 0] }\n',
     "origin_n_m: expected a list of 3 numbers"),
])
def test_a_bad_bundle_stops_with_one_line_naming_the_key(tmp_path, capsys, text, message, short_mission):
    with pytest.raises(InputError, match=re.escape(message)):
        _suite(tmp_path, text)
    ds = short_mission
    (tmp_path / "bad.toml").write_text(text)
    assert main(["run", str(ds), "--suite", str(tmp_path / "bad.toml"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "bad.toml" in err[0]


def test_eq1_per_bundle_against_an_analytic_case(tmp_path):
    """Bundle "east": wall at psi_off = 90 deg (its z axis, into the wall, points south), origin at
    (100, 50, 0). A level vehicle 5 m north of the origin heading south looks straight at it: the
    camera's axes are the bundle's, and ``t_b^cam`` (the body origin in camera coordinates,
    ``[0.06, 0.3115, 0.033]``) puts the camera at ``(0, 0, -5) - t_b^cam`` in the bundle frame."""
    s = _suite(tmp_path)
    site = TagSite.from_config(s.tags, s.camera)
    east = site[1]
    assert math.isclose(east.facing_yaw, math.pi) or math.isclose(east.facing_yaw, -math.pi)
    R_bn = euler_to_rot(0.0, 0.0, math.pi)
    p_n = np.array([105.0, 50.0, 0.0])
    R_ct, t_ct = east.camera_pose(p_n, R_bn)
    np.testing.assert_allclose(R_ct, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t_ct, [-0.06, -0.3115, -5.033], atol=1e-12)
    p_back, R_back = east.body_pose(R_ct, t_ct)
    np.testing.assert_allclose(p_back, p_n, atol=1e-12)
    np.testing.assert_allclose(R_back, R_bn, atol=1e-12)
    # tag 8 sits 0.8 m to the right of the origin as seen from the water: facing south, right is west
    np.testing.assert_allclose(east.tag_positions_n()[8], [100.0, 49.2, 0.0], atol=1e-12)
    # the same pose of bundle "north" is another place: the bundle decides
    assert np.linalg.norm(site[0].body_pose(R_ct, t_ct)[0] - p_n) > 50.0
    assert site.reject_reason(t_ct, 2, 2) == "unknown_bundle" and site.reject_reason(t_ct, 2, 1) is None


@functools.lru_cache(maxsize=1)
def _tour_slice():
    return vanav.simulate("harbor-tour", seed=1).between(150.0, 175.0)


def _two_bundle_dataset(tmp_path):
    """A slice of harbor-tour with, at some frames, a second pose of another bundle at the same
    stamp (a frame that sees two docks)."""
    ds = _tour_slice()
    tp = ds.tag_pose
    col = tp.columns.index("bundle")
    extra = tp.data[::5].copy()
    extra[:, col] = 2  # the same camera pose, read as one of dock C
    data = np.vstack([tp.data, extra])
    data = data[np.lexsort((data[:, col], data[:, 0]))]
    return dataclasses.replace(ds, tag_pose=Table(tp.columns, data))


@pytest.mark.parametrize("fmt", ["dir", "bag1", "mcap"])
def test_poses_of_several_bundles_in_one_frame_survive_the_dataset_and_the_bags(tmp_path, fmt):
    ds = _two_bundle_dataset(tmp_path)
    tp = ds.tag_pose
    assert np.any(np.diff(tp.t) == 0)  # repeated stamps: one per bundle
    if fmt == "dir":
        ds.save(tmp_path / "d")
        back = vanav.load(tmp_path / "d")
    else:
        from vanav.io.bagwrite import write_bag

        path = tmp_path / ("m.bag" if fmt == "bag1" else "m.mcap")
        write_bag(ds, path, fmt)
        back = vanav.load(path, suite=ds.suite)
    got = back.tag_pose
    assert got is not None and len(got) == len(tp)
    np.testing.assert_array_equal(got["bundle"], tp["bundle"])
    np.testing.assert_allclose(got[["x", "y", "z"]], tp[["x", "y", "z"]], atol=1e-9)
    if fmt != "dir":  # the bag's tag counts are those of each bundle's IDs among the frame's detections
        np.testing.assert_array_equal(got["n_tags"], tp["n_tags"])


def test_a_repeated_stamp_of_one_bundle_and_an_unknown_bundle(tmp_path):
    ds = _two_bundle_dataset(tmp_path)
    ds.save(tmp_path / "d")
    lines = (tmp_path / "d" / "tag_pose.csv").read_text().splitlines()
    lines.insert(3, lines[2])  # the same stamp and bundle twice
    (tmp_path / "d" / "tag_pose.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"tag_pose.csv: line 4, column 't': .* repeats"):
        vanav.load(tmp_path / "d")
    # poses of a bundle the suite does not have: counted, not used, the others unaffected
    tp = ds.tag_pose
    data = tp.data.copy()
    data[:10, tp.columns.index("bundle")] = 7
    bad = dataclasses.replace(ds, tag_pose=Table(tp.columns, data))
    items, counts, _ = collect_measurements(bad, ("tags",))
    assert counts["tags"].rejected["unknown_bundle"] == 10
    acc = tag_model(ds).accepted(tp)
    assert len(items) == 2 * (acc.sum() - acc[:10].sum())  # a position and a heading aid per pose


def test_a_frame_that_sees_two_bundles_gives_two_poses(tmp_path):
    from vanav.sim.render import FrameRenderer
    from vanav.vision.frontend import detect_poses

    base = vanav.default_suite()
    b0 = BundleConfig("left", {0: (0.0, 0.0, 0.0), 1: (1.0, 0.0, 0.0), 2: (0.0, -0.8, 0.0)}, 228.5, (0.0, 0.0, 0.0))
    model0 = TagBundleModel.from_config(dataclasses.replace(base.tags, bundle=(b0,)), base.camera)
    # a second bundle 2.5 m to the right along the same wall, with its own frame (origin there)
    right = model0.R_tag_n @ np.array([2.5, 0.0, 0.0])
    b1 = BundleConfig("right", {5: (0.0, 0.0, 0.0), 6: (0.9, 0.0, 0.0), 7: (0.9, -0.8, 0.0)}, 228.5,
                      tuple(map(float, right)))
    suite = base.replace(tags=dataclasses.replace(base.tags, bundle=(b0, b1)))
    site = TagSite.from_config(suite.tags, suite.camera)
    R_bn = euler_to_rot(0.0, 0.0, site[0].facing_yaw)
    p_n = site[0].body_pose(np.eye(3), np.array([1.5, 0.2, -5.0]))[0]  # 5 m off, between the two bundles
    frame = FrameRenderer(suite, seed=2).frame_at(p_n, R_bn)
    table, counts = detect_poses([(0.0, frame, "both")], suite)
    assert len(table) == 2 and list(table["bundle"]) == [0, 1] and counts.accepted == 2
    for row in table.data:
        b = int(row[-1])
        p, R = site[b].body_pose(quat_to_rot(row[4:8]), row[1:4])
        assert np.linalg.norm(p - p_n) < 0.1, (b, p - p_n)  # the bound of the front end's tests at 6 m
        other = site[1 - b].body_pose(quat_to_rot(row[4:8]), row[1:4])[0]
        assert np.linalg.norm(other - p_n) > 2.0  # read in the other bundle's frame it would be 2.5 m off


@pytest.fixture(scope="module")
def tour():
    return vanav.simulate("harbor-tour", seed=0)


def test_harbor_tour_has_three_docks_and_every_one_aids(tour):
    site = tag_model(tour)
    assert [b.name for b in site.bundles] == ["dock-a", "dock-b", "dock-c"]
    docks = [b.tag_positions_n()[min(b.layout)] for b in site.bundles]
    gaps = [np.linalg.norm(docks[i + 1] - docks[i]) for i in range(2)]
    assert all(100.0 <= g <= 200.0 for g in gaps), gaps
    assert tour.duration == pytest.approx(600.0, abs=0.1)
    items, counts, _ = collect_measurements(tour, ("tags",))
    t_acc = np.array([t for t, _ in items])
    rows = tour.tag_pose
    acc = site.accepted(rows)
    assert counts["tags"].total == len(rows)
    for b in range(3):  # accepted poses of every dock, each mapped to where the vehicle truly was
        m = acc & (rows["bundle"] == b)
        assert m.sum() > 100
        p = site.body_positions(rows.mask(m))
        k = np.searchsorted(tour.truth.t, rows.t[m]).clip(0, len(tour.truth) - 1)
        err = np.linalg.norm(p[:, :2] - tour.truth[["n", "e"]][k], axis=1)
        assert np.median(err) < 0.1, (b, np.median(err))
    assert t_acc.size == 2 * acc.sum()


def test_harbor_tour_mekf_is_within_dnv_near_every_dock_and_drifts_little_between(tour):
    tr = vanav.run(tour, "mekf")
    rep = vanav.evaluate(tr, tour.truth)
    m = dock_metrics(rep, tour.truth, tag_model(tour))
    assert m["near_p95_m"] < 0.2, m  # goal: under DNV's 1 m at 95 %
    assert all(v < 1.0 for v in m["near_p95_by_bundle"].values()), m  # each dock, arrivals included
    legs = [(leg["from"], leg["to"]) for leg in m["legs"]]
    assert legs == [("dock-a", "dock-b"), ("dock-b", "dock-c"), ("dock-c", "dock-b")], legs
    for leg in m["legs"]:
        assert 120.0 < leg["distance_m"] < 200.0 and leg["drift_pct"] < 1.0, leg
    assert 3.0 < rep.metrics["nees_mean"] < 9.0 and rep.metrics["hpl_exceeded"] < 0.07, rep.metrics


@pytest.mark.slow
def test_harbor_tour_batch_smoother_uses_every_dock(tour):
    ds = tour.between(0.0, 230.0)  # docks A and B
    tr = vanav.run(ds, "batch")
    rep = vanav.evaluate(tr, ds.truth)
    m = dock_metrics(rep, ds.truth, tag_model(ds))
    assert m["near_p95_by_bundle"]["dock-a"] < 0.1 and m["near_p95_by_bundle"]["dock-b"] < 0.1, m
    assert 2.0 < rep.metrics["nees_mean"] < 10.0, rep.metrics


def test_a_bag_pose_whose_frame_names_no_bundle_is_skipped_and_counted(tmp_path):
    from vanav.io.bagwrite import write_bag

    ds = _two_bundle_dataset(tmp_path)
    path = write_bag(ds, tmp_path / "m.mcap", "mcap")
    b = list(ds.suite.tags.bundles)
    b[2] = dataclasses.replace(b[2], name="dock-z")  # the suite calls dock C otherwise
    suite = ds.suite.replace(tags=dataclasses.replace(ds.suite.tags, bundle=tuple(b)))
    with pytest.warns(vanav.DataWarning, match=r"frame_id that names no \[\[tags.bundle\]\] \('dock-c'\)"):
        back = vanav.load(path, suite=suite)
    n_c = int(np.sum(ds.tag_pose["bundle"] == 2))
    assert n_c > 0 and len(back.tag_pose) == len(ds.tag_pose) - n_c
    assert not np.any(back.tag_pose["bundle"] == 2)
    (fault,) = [f for f in back.faults if "names no" in f.reason]
    assert len(fault.lines) == n_c


# -- several cameras ------------------------------------------------------------------------------------
TWO_CAMERAS = """
[[camera]]
name = "bow"
fx = 773.0
fy = 773.0
cx = 1104.0
cy = 621.0
[[camera]]
name = "stern"
fx = 640.0
fy = 640.0
cx = 640.0
cy = 360.0
image_size = [1280, 720]
rotation_rpy_deg = [0.0, 0.0, 180.0]
t_b_cam_m = [0.0, 0.3, -1.0]
"""


def test_cameras_are_read_written_back_and_a_camera_without_intrinsics_stops(tmp_path, capsys):
    s = _suite(tmp_path, TWO_CAMERAS)
    assert [c.name for c in s.cameras] == ["bow", "stern"] and s.camera.name == "bow"
    assert s.camera_topics(1) == ("/stern/image_rect_gray", "/stern/apriltag_bundle_pose", "/stern/tag_detections")
    save_suite(s, tmp_path / "again.toml")
    assert load_suite(tmp_path / "again.toml").cameras == s.cameras
    bad = TWO_CAMERAS.replace("fx = 640.0\nfy = 640.0\n", "")
    with pytest.raises(InputError, match=r"\[\[camera\]\] #2 'stern': no fx, fy \(each camera needs its intrinsics"):
        _suite(tmp_path, bad)
    with pytest.raises(InputError, match=r"\[\[camera\]\] #2 'bow' name: 'bow' is the name of another camera"):
        _suite(tmp_path, TWO_CAMERAS.replace('"stern"', '"bow"'))


def test_eq1_through_a_stern_camera_against_an_analytic_case(tmp_path):
    """A vehicle 6 m off the reference bundle with its stern to the wall: the aft camera's axes are
    the bundle's, and it sits 1 m nearer the wall and 0.3 m above the vehicle centre."""
    s = _suite(tmp_path, TWO_DOCKS + TWO_CAMERAS)
    site = TagSite.from_suite(s)
    stern, bow = site.bundle(0, 1), site.bundle(0, 0)
    R_bn = euler_to_rot(0.0, 0.0, bow.facing_yaw + math.pi)
    p_n = bow.R_tag_n @ np.array([0.0, 0.0, -6.0])
    R_ct, t_ct = stern.camera_pose(p_n, R_bn)
    np.testing.assert_allclose(R_ct, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t_ct, [0.0, -0.3, -5.0], atol=1e-12)
    np.testing.assert_allclose(stern.body_pose(R_ct, t_ct)[0], p_n, atol=1e-12)
    assert site.reject_reason(t_ct, 2, 0, 1) is None and site.reject_reason(t_ct, 2, 0, 2) == "unknown_camera"


@pytest.mark.parametrize("fmt", ["dir", "bag2"])
def test_poses_of_two_cameras_survive_the_dataset_and_the_bags(tmp_path, fmt, tour):
    ds = tour.between(555.0, 600.0)  # leaving dock B: the bow camera, then the stern camera
    tp = ds.tag_pose
    assert set(np.unique(tp["camera"])) == {0, 1}
    if fmt == "dir":
        ds.save(tmp_path / "d")
        back = vanav.load(tmp_path / "d")
    else:
        from vanav.io.bagwrite import write_bag

        back = vanav.load(write_bag(ds, tmp_path / "m", fmt), suite=ds.suite)
    got = back.tag_pose
    np.testing.assert_array_equal(got[["camera", "bundle", "n_tags"]], tp[["camera", "bundle", "n_tags"]])
    np.testing.assert_allclose(got[["x", "y", "z", "qw"]], tp[["x", "y", "z", "qw"]], atol=1e-9)


def test_the_stern_camera_keeps_the_tags_in_view_when_leaving_a_dock_bow_first(tour):
    site = tag_model(tour)
    tp = tour.tag_pose
    acc = site.accepted(tp)
    late = tp.t > 582.0  # turned, the stern to dock B, leaving at 1 m/s
    assert not np.any(acc & late & (tp["camera"] == 0))  # the bow camera sees nothing of it
    assert np.sum(acc & late & (tp["camera"] == 1)) > 100
    both = vanav.run(tour.between(500.0, 600.0))
    bow = vanav.run(dataclasses.replace(tour, tag_pose=tp.mask(tp["camera"] == 0)).between(500.0, 600.0))
    e_both = vanav.evaluate(both, tour.truth)
    e_bow = vanav.evaluate(bow, tour.truth)
    k = e_both.t > 585.0
    assert np.max(e_both.e_p[k]) < 0.05 and np.max(e_both.e_p[k]) < 0.7 * np.max(e_bow.e_p[k]), (
        np.max(e_both.e_p[k]), np.max(e_bow.e_p[k]))
    assert 2.0 < e_both.metrics["nees_mean"] < 10.0


def test_detect_through_the_stern_camera(tmp_path, tour, capsys):
    from vanav.sim.render import FrameRenderer

    suite = tour.suite
    site = tag_model(tour)
    dock_b = site.bundle(1, 1)
    R_bn = euler_to_rot(0.0, 0.0, dock_b.facing_yaw + math.pi)  # the stern to dock B, 7 m off its wall
    p_n = dock_b.R_tag_n @ np.array([0.6, 0.0, -7.0]) + dock_b.p_tag_n
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    r = FrameRenderer(suite, seed=4, camera=1)
    for k in range(3):
        cv2.imwrite(str(folder / f"f{k}.png"), r.frame_at(p_n, R_bn))
    vanav.save_suite(suite, tmp_path / "s.toml")
    assert main(["detect", str(folder), "--suite", str(tmp_path / "s.toml"), "--camera", "stern", "-o", str(tmp_path / "out")]) == 0
    from vanav.io import read_stream
    from vanav.streams import STREAMS

    got, _ = read_stream(tmp_path / "out" / "tag_pose.csv", STREAMS["tag_pose"])
    assert len(got) == 3 and np.all(got["camera"] == 1) and np.all(got["bundle"] == 1)
    p = site.body_positions(got)
    assert np.max(np.linalg.norm(p - p_n, axis=1)) < 0.1
    assert main(["detect", str(folder), "--suite", str(tmp_path / "s.toml"), "--camera", "aft", "-o", str(tmp_path / "o2")]) == 2
    assert "the suite's cameras are camera, stern" in capsys.readouterr().err


# -- what a hostile sweep found: each a one-line stop, or skipped and counted -----------------------
def test_poses_that_do_not_say_their_bundle_or_camera_stop(tmp_path, tour):
    ds = tour.between(150.0, 160.0)
    tp = ds.tag_pose
    keep = [c for c in tp.columns if c != "bundle"]
    with pytest.raises(InputError, match=r"tag_pose: no 'bundle' column, but the suite has 3 bundles \(dock-a, dock-b, dock-c\)"):
        vanav.run(dataclasses.replace(ds, tag_pose=Table(keep, tp[keep])))
    keep = [c for c in tp.columns if c != "camera"]
    ds.save(tmp_path / "d")
    lines = (tmp_path / "d" / "tag_pose.csv").read_text().splitlines()
    i = lines[0].split(",").index("camera")
    (tmp_path / "d" / "tag_pose.csv").write_text("\n".join(",".join(c for k, c in enumerate(ln.split(",")) if k != i)
                                                            for ln in lines) + "\n")
    with pytest.raises(InputError, match=r"tag_pose: no 'camera' column, but the suite has 2 cameras \(camera, stern\)"):
        vanav.load(tmp_path / "d")


def test_a_bag_of_several_bundles_read_with_a_suite_of_one_stops(tmp_path, tour):
    from vanav.io.bagwrite import write_bag

    ds = tour.between(0.0, 175.0)  # docks A and B
    path = write_bag(ds, tmp_path / "m.mcap", "mcap")
    a = ds.suite.tags.bundle[0]
    one = ds.suite.replace(tags=dataclasses.replace(ds.suite.tags, bundle=(), layout=a.layout))  # [tags.layout]
    with pytest.raises(InputError, match=r"bundle poses in 2 frames \(dock-a, dock-b\) but the suite has one bundle"):
        vanav.load(path, suite=one)
    named = ds.suite.replace(tags=dataclasses.replace(ds.suite.tags, bundle=(a,)))  # one named bundle: its poses only
    with pytest.warns(vanav.DataWarning, match=r"names no \[\[tags.bundle\]\] \('dock-b'\)"):
        back = vanav.load(path, suite=named)
    assert len(back.tag_pose) == int(np.sum(ds.tag_pose["bundle"] == 0))


@pytest.mark.parametrize("extra, message", [
    ('tag_pose_topic = "/apriltag_bundle_pose"\n', r"\[\[camera\]\] #2 tag_pose_topic: '/apriltag_bundle_pose' is also \[topics\] tag_pose"),
    ('image_topic = "/zed2i/zed_node/left/image_rect_gray"\n', r"\[\[camera\]\] #2 image_topic: .* is also \[topics\] images"),
])
def test_two_cameras_cannot_share_a_topic(tmp_path, extra, message):
    with pytest.raises(InputError, match=message):
        _suite(tmp_path, TWO_CAMERAS + extra)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('name = "bow"\n', 'name = "bow"\ntag_pose_topic = "/bow/pose"\n'),
     r"\[\[camera\]\] #1 'bow' tag_pose_topic: the first camera's topics are \[topics\] tag_pose"),
    (lambda t: t.replace('name = "stern"', 'name = ""'), r"\[\[camera\]\] #2 '' name: '' is not a name"),
    (lambda t: t.split("[[camera]]\nname = \"stern\"")[0].replace("fx = 773.0\n", ""),
     r"\[\[camera\]\] #1 'bow': no fx \(each camera needs its intrinsics"),
    (lambda t: t.replace("image_size = [1280, 720]", "image_size = [0, -5]"), r"image_size: .* must be 1 to 100000 pixels"),
])
def test_a_bad_camera_entry_stops_with_one_line(tmp_path, edit, message):
    with pytest.raises(InputError, match=message):
        _suite(tmp_path, edit(TWO_CAMERAS))


def test_frames_of_another_size_than_the_camera_are_counted_not_detected(tmp_path, tour, capsys):
    """The stern camera's frames read as the bow camera's (``--camera`` forgotten)."""
    from vanav.sim.render import FrameRenderer
    import cv2

    site = tag_model(tour)
    dock_b = site.bundle(1, 1)
    p_n = dock_b.R_tag_n @ np.array([0.6, 0.0, -7.0]) + dock_b.p_tag_n
    frame = FrameRenderer(tour.suite, seed=4, camera=1).frame_at(p_n, euler_to_rot(0.0, 0.0, dock_b.facing_yaw + math.pi))
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(2):
        cv2.imwrite(str(folder / f"f{k}.png"), frame)
    vanav.save_suite(tour.suite, tmp_path / "s.toml")
    assert main(["detect", str(folder), "--suite", str(tmp_path / "s.toml"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 of 1280x720 pixels, not the camera's" in err[0]
    assert main(["calibrate-tags", str(folder), "--suite", str(tmp_path / "s.toml"), "--bundle", "dock-b",
                 "-o", str(tmp_path / "b.toml")]) == 2
    assert "2 not of the camera's 2208x1242 pixels (another camera's?)" in capsys.readouterr().err


def test_calibrating_one_bundle_of_several_from_one_viewpoint(tmp_path, tour, capsys):
    """Frames of dock B through the stern camera, all from nearly one place: the result is that
    bundle's [[tags.bundle]] entry, and its uncertainty grows with the frames that repeat a view."""
    import tomllib

    from vanav.sim.render import FrameRenderer
    from vanav.suite import suite_from_dict
    import cv2

    site = tag_model(tour)
    dock_b = site.bundle(1, 1)
    r = FrameRenderer(tour.suite, seed=4, camera=1)
    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(3)
    for k in range(12):  # a boat holding 6 m off, rolling a little
        R_bn = euler_to_rot(*np.radians(rng.normal(0.0, [1.0, 0.5, 0.5])) + [0.0, 0.0, dock_b.facing_yaw + math.pi])
        p_n = dock_b.R_tag_n @ np.array([0.6 + rng.normal(0.0, 0.03), 0.0, -6.0]) + dock_b.p_tag_n
        cv2.imwrite(str(folder / f"f{k:02d}.png"), r.frame_at(p_n, R_bn))
    vanav.save_suite(tour.suite, tmp_path / "s.toml")
    out = tmp_path / "b.toml"
    assert main(["calibrate-tags", str(folder), "--suite", str(tmp_path / "s.toml"), "--camera", "stern",
                 "-o", str(out)]) == 2  # which bundle?
    assert "say which the frames are of with --bundle NAME" in capsys.readouterr().err
    assert main(["calibrate-tags", str(folder), "--suite", str(tmp_path / "s.toml"), "--camera", "stern",
                 "--bundle", "dock-b", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "its [[tags.bundle]] 'dock-b' replaces the suite's" in printed and "move around the bundle" in printed
    got = suite_from_dict(tomllib.loads(out.read_text())).tags
    (b,) = got.bundle
    assert b.name == "dock-b" and b.origin_n_m == pytest.approx(dock_b.p_tag_n) and set(b.layout) == {10, 11, 12}
    assert b.layout[10] == (0.0, 0.0, 0.0)  # the tag at the bundle's origin is the reference
    text = out.read_text()
    for i, c in ((11, (1.2, 0.0, 0.0)), (12, (0.0, -0.9, 0.0))):
        line = next(ln for ln in text.splitlines() if ln.startswith(f'"{i}"'))
        mm = np.array([float(v) for v in line.split("1-sigma ")[1].split(" mm")[0].split(",")])
        e = 1e3 * (np.array(b.layout[i]) - np.array(c))
        assert np.all(np.abs(e) < 3.5 * mm + 0.5), (i, e, mm)  # honest from one viewpoint too
