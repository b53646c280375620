"""The fiducial front end: real images against the AprilTag C library, the rotation series,
rendered frames against their true poses, Algorithm 1 at the threshold, and the command line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

import vanav
from vanav.cli import main
from vanav.geometry import rot_to_quat, quat_to_rot, so3_exp, so3_log
from vanav.io import read_stream
from vanav.streams import STREAMS
from vanav.models import TagBundleModel
from vanav.sim.render import FrameRenderer, render_mission
from vanav.vision import TagDetector, detect_tags
from vanav.vision.bundle import BundleLayout, estimate_bundle_pose
from vanav.vision.detect import APRILTAG_TO_OPENCV_SHIFT
from vanav.vision.frontend import decode_image, detect_poses, image_source

def _shared_data() -> Path:
    """``shared/data/apriltag-duckietown`` (real images nobody here wrote, kept outside the
    repository): ``$VANAV_SHARED_DATA``, else beside any parent folder of this checkout."""
    import os

    env = os.environ.get("VANAV_SHARED_DATA")
    if env:
        return Path(env) / "apriltag-duckietown"
    for parent in Path(__file__).resolve().parents:
        cand = parent / "shared" / "data" / "apriltag-duckietown"
        if cand.exists():
            return cand
    return Path("/work/shared/data/apriltag-duckietown")


DATA = _shared_data()
needs_data = pytest.mark.skipif(not DATA.exists(), reason="shared/data/apriltag-duckietown not found")


@needs_data
def test_detector_finds_the_reference_tags_with_sub_pixel_agreement():
    ref = json.loads((DATA / "pupil_apriltags_reference_detections.json").read_text())
    det = TagDetector()
    found, total, diffs = 0, 0, []
    for name, tags in ref.items():
        img = cv2.imread(str(DATA / name), cv2.IMREAD_GRAYSCALE)
        got = {d.id: d.corners + APRILTAG_TO_OPENCV_SHIFT for d in det.detect(img)}
        for tid, corners in tags.items():
            total += 1
            if int(tid) in got:
                found += 1
                diffs.append(np.linalg.norm(got[int(tid)] - np.asarray(corners), axis=1))
    d = np.concatenate(diffs)
    assert total == 71 and found == 71  # every tag the C library finds (the 70-deg view: by the quad finder)
    assert np.median(d) < 0.15 and np.percentile(d, 90) < 0.4, (np.median(d), np.percentile(d, 90))  # 0.085, 0.25


REAL = Path(__file__).parent / "data" / "real_tags"


def test_on_real_photographs_vanav_finds_every_tag_the_c_library_finds():
    """Real photographs nobody here made (``tests/data/real_tags``, with the C library's detections
    and the photographs' own ground-truth IDs): in the lamp-lit room and on the webcam's grid of
    10-px tags (below the 12-20 px of a far harbor tag) vanav finds every tag the C library finds,
    tag for tag, and no ID that is not there. OpenCV's first pass alone finds markedly fewer; the
    second look at its rejected candidates closes most of the gap, the quad finder of the
    AprilTag library's kind the rest (a 10-px grid tag OpenCV never proposes)."""
    ref = json.loads((REAL / "reference.json").read_text())
    det = TagDetector()
    first = TagDetector(second_look=False, quad_finder=False)
    second = TagDetector(quad_finder=False)
    tally = {"room": [0, 0, 0, 0], "grid": [0, 0, 0, 0]}  # C library's tags, vanav's, first pass's, second look's
    diffs = []
    for name, tags in ref["c_library"].items():
        img = cv2.imread(str(REAL / name), cv2.IMREAD_GRAYSCALE)
        got = {d.id: d.corners + APRILTAG_TO_OPENCV_SHIFT for d in det.detect(img)}
        got0, got1 = {d.id for d in first.detect(img)}, {d.id for d in second.detect(img)}
        ids = {int(t) for t in tags}
        room = name in ref["groundtruth_ids"]
        t = tally["room" if room else "grid"]
        t[:] = [t[0] + len(ids), t[1] + len(ids & set(got)), t[2] + len(ids & got0), t[3] + len(ids & got1)]
        truth = set(ref["groundtruth_ids"][name]) if room else set(range(30))
        assert set(got) <= truth, (name, set(got) - truth)  # no false IDs
        assert ids <= set(got), (name, ids - set(got))  # tag for tag
        if room:
            diffs += [np.linalg.norm(got[int(i)] - np.asarray(c), axis=1) for i, c in tags.items()]
    assert tally["room"][0] == 56 and tally["room"][2] <= 49, tally  # the first pass misses 7 of them
    # the first pass alone 235; the second look 268; the quad finder the last one
    assert tally["grid"][0] == 269 and tally["grid"][2] <= 240 and tally["grid"][3] < tally["grid"][1], tally
    d = np.concatenate(diffs)
    assert np.median(d) < 0.15, np.median(d)  # 0.09 px (0.30 px with the edge peak alone, before its centroid pass)
    # the other corner refinements find the same tags, and report their own corners for all of them
    img = cv2.imread(str(REAL / "IMG_1428.JPG"), cv2.IMREAD_GRAYSCALE)
    edges = {t.id: t.corners for t in det.detect(img)}
    for refine in ("none", "subpix"):
        other = {t.id: t.corners for t in TagDetector(refine=refine).detect(img)}
        assert set(other) == set(edges) and 17 in other  # 17: found by the second look only
        assert np.max(np.abs(other[17] - edges[17])) > 0.2


@needs_data
def test_rotation_series_recovers_the_turn_of_the_tag():
    K = np.array([329.8729619143081, 0.0, 528.0, 0.0, 332.94611303946357, 396.0, 0.0, 0.0, 1.0]).reshape(3, 3)
    layout = BundleLayout(0.065, {76: np.zeros(3)})
    R = {}
    for f in sorted(DATA.glob("test_image_rotation_*.png")):
        angle = int(re.search(r"rotation_(-?\d+)", f.name).group(1))
        pose = estimate_bundle_pose(detect_tags(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)), layout, K)
        if pose is not None:
            R[angle] = pose.R
    assert len(R) >= 14 and 0 in R  # 70 deg is too oblique for the detector
    err = {a: abs(np.degrees(np.linalg.norm(so3_log(R[0].T @ R[a]))) - abs(a)) for a in R}
    assert max(err.values()) < 4.0 and np.median(list(err.values())) < 2.5, err
    # one axis for the whole series: the tag turns about a fixed axis
    axes = np.array([so3_log(R[0].T @ R[a]) * np.sign(a) / np.linalg.norm(so3_log(R[0].T @ R[a])) for a in R if abs(a) >= 30])
    assert np.all(axes @ axes.mean(axis=0) / np.linalg.norm(axes.mean(axis=0)) > 0.99)


@pytest.fixture(scope="module")
def renderer():
    suite = vanav.default_suite()
    return suite, FrameRenderer(suite, seed=3), BundleLayout.from_config(suite.tags)


def _pose_facing(rng, d):
    R = so3_exp(np.radians(rng.normal(0.0, [3.0, 12.0, 2.0])))
    return R, np.array([1.0 + rng.normal(0.0, 0.2 * d), rng.normal(0.3, 0.1), -d])


@pytest.mark.slow
def test_rendered_poses_are_accurate_and_their_covariance_honest(renderer):
    suite, r, layout = renderer
    det = TagDetector(ids=layout.ids)
    rng = np.random.default_rng(1)
    stats = {}
    for d in (3.0, 6.0, 10.0):
        errs, nees = [], []
        for _ in range(8):
            R, t = _pose_facing(rng, d)
            p = estimate_bundle_pose(det.detect(r.render(R, t)), layout, suite.camera.K, None, suite.camera.pixel_sigma,
                                     suite.camera.tag_sigma_px)
            assert p is not None and p.n_tags == 3
            e = np.concatenate([p.t - t, so3_log(R.T @ p.R)])
            errs.append(np.linalg.norm(e[:3]))
            nees.append(e @ np.linalg.solve(p.cov, e))
        stats[d] = (np.mean(errs), np.mean(nees))
    assert stats[3.0][0] < 0.02 and stats[6.0][0] < 0.1 and stats[10.0][0] < 0.5, stats
    assert stats[3.0][0] < stats[6.0][0] < stats[10.0][0]  # error grows with distance
    mean_nees = np.mean([v[1] for v in stats.values()])
    assert 0.5 < mean_nees < 12.0, stats  # 6 dof; conservative close in, see the README for far range


def test_detected_corners_are_the_camera_models_within_their_stated_noise(renderer):
    """The corners ``vanav detect`` writes (``tag_detections``) against the true corners through
    the corner factors' camera model (the renderer's truth, an independent reference): at 3-20 m
    the 8-dof NIS under ``corner_sigma_px`` and ``tag_sigma_px`` is honest to conservative (mean
    <= 8 * 1.25) and the corner order is the model's (a swapped order would be tens of pixels)."""
    from vanav.models import TagCornerModel

    suite, r, layout = renderer
    model = TagBundleModel.from_config(suite.tags, suite.camera)
    corners = TagCornerModel.from_suite(suite)
    rng = np.random.default_rng(4)
    for d in (3.0, 10.0, 20.0):
        frames, poses = [], []
        for k in range(6):
            R, t = _pose_facing(rng, d)
            frames.append((float(k), r.render(R, t), f"{d}-{k}"))
            poses.append((R, t))
        out: list = []
        _, counts = detect_poses(iter(frames), suite, corners=out)
        td = out[0]
        assert td.columns == ("t", "id", "u0", "v0", "u1", "v1", "u2", "v2", "u3", "v3") and len(td) >= 15, (d, counts)
        nis, worst = [], 0.0
        for row in td.data:
            p_n, R_bn = model.body_pose(*poses[int(row[0])])
            x = np.zeros(16)
            x[0:3], x[9:13] = p_n, rot_to_quat(R_bn)
            res = row[2:10] - corners.predict(x, int(row[1])).ravel()
            worst = max(worst, float(np.abs(res).max()))
            nis.append(res @ np.linalg.solve(corners.covariance(0), res))
        assert worst < 2.0 and np.mean(nis) < 8 * 1.25, (d, worst, np.mean(nis))


def test_algorithm1_accepts_at_19_m_and_rejects_beyond_the_20_m_threshold(renderer):
    suite, r, layout = renderer
    model = TagBundleModel.from_config(suite.tags, suite.camera)
    frames = []
    for k, d in enumerate((12.0, 19.0, 21.0, 23.0)):
        frames.append((float(k), r.render(so3_exp(np.radians([0.0, 2.0, 0.0])), np.array([1.0, 0.3, -d])), f"{d}"))
    table, counts = detect_poses(iter(frames), suite)
    dist = [model.horizontal_distance(row[1:4]) for row in table.data]
    verdict = {round(d): model.reject_reason(row[1:4], int(row[8])) for d, row in zip(dist, table.data)}
    assert verdict.get(12) is None and verdict.get(19) is None
    assert all(v is not None for k, v in verdict.items() if k > 20)
    assert counts.accepted == 2 and counts.frames == 4 and sum(counts.rejected.values()) >= 1


@pytest.mark.slow
def test_images_to_poses_to_filter_end_to_end(tmp_path):
    ds = vanav.simulate("exp2", seed=0)
    n = render_mission("exp2", ds.suite, tmp_path / "images", 44.0, 49.0, seed=0)
    assert n == 75 and (tmp_path / "images" / "index.csv").exists()
    table, counts = detect_poses(image_source(tmp_path / "images"), ds.suite)
    assert counts.frames == 75 and counts.accepted >= 70, counts
    # the poses against the truth, within their covariance
    model = TagBundleModel.from_config(ds.suite.tags, ds.suite.camera)
    truth = vanav.sim.trajectory("exp2", ds.suite).sample(table.t)
    z = []
    for k, row in enumerate(table.data):
        R_ct, t_ct = model.camera_pose(truth.p[k], truth.R[k])
        C = np.zeros((6, 6))
        C[np.triu_indices(6)] = row[9:30]
        C = C + np.triu(C, 1).T
        e = np.concatenate([row[1:4] - t_ct, so3_log(R_ct.T @ quat_to_rot(row[4:8]))])
        z.append(np.abs(e) / np.sqrt(np.diag(C)))
    z = np.array(z)
    assert np.all(np.mean(z[:, :3] < 3.0, axis=0) > 0.9), np.mean(z < 3.0, axis=0)  # 11-18 m from the tags
    assert np.all(np.mean(z[:, 3:] < 3.0, axis=0) > 0.75), np.mean(z < 3.0, axis=0)  # attitude: see the README
    # and into the MEKF in place of the simulated poses
    import dataclasses

    cut = dataclasses.replace(ds, tag_pose=table).between(40.0, 60.0)
    r = vanav.evaluate(vanav.run(cut), cut.truth)
    assert r.metrics["pos_rmse_m"] < 0.3


def test_detect_from_the_command_line_and_bad_frames(tmp_path, renderer, capsys):
    suite, r, layout = renderer
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(3):
        cv2.imwrite(str(folder / f"cam_{10.0 + k / 15:.4f}.png"), r.render(np.eye(3), np.array([1.0, 0.3, -6.0 - k])))
    (folder / "cam_10.9000.png").write_bytes(b"not a png")
    vanav.save_suite(suite, tmp_path / "suite.toml")
    assert main(["detect", str(folder), "--suite", str(tmp_path / "suite.toml"), "-o", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "4 frames (1 unreadable" in out and "3 accepted" in out
    tp, _ = read_stream(tmp_path / "out" / "tag_pose.csv", STREAMS["tag_pose"])
    assert len(tp) == 3 and "cov_x_x" in tp and np.all(tp["n_tags"] == 3)
    np.testing.assert_allclose(tp.t, [10.0, 10.0667, 10.1333], atol=1e-4)
    assert main(["detect", str(tmp_path / "nowhere"), "-o", str(tmp_path / "o2")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["detect", str(tmp_path / "empty"), "--suite", str(tmp_path / "suite.toml"), "-o", str(tmp_path / "o3")]) == 2
    assert "no images" in capsys.readouterr().err


class _Msg:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def test_ros_image_messages_decode_to_grayscale():
    gray = (np.arange(12 * 10) % 251).astype(np.uint8).reshape(10, 12)
    assert np.array_equal(decode_image(_Msg(encoding="mono8", height=10, width=12, step=16,
                                             data=np.pad(gray, ((0, 0), (0, 4))).ravel())), gray)
    bgr = np.dstack([gray, gray, gray])
    assert np.array_equal(decode_image(_Msg(encoding="bgr8", height=10, width=12, step=36, data=bgr.ravel())), gray)
    ok, png = cv2.imencode(".png", gray)
    assert np.array_equal(decode_image(_Msg(format="png", data=png.ravel())), gray)
    assert decode_image(_Msg(encoding="32FC1", height=10, width=12, step=48, data=np.zeros(480, np.uint8))) is None


@pytest.mark.slow
def test_detect_reads_camera_frames_from_a_bag_on_the_dataset_clock(tmp_path):
    bag = tmp_path / "mission"
    assert main(["simulate", "exp2", "-o", str(bag), "--format", "bag2", "--images", "--images-between", "66", "67"]) == 0
    assert main(["detect", str(bag), "-o", str(tmp_path / "out")]) == 0  # the suite beside the bag is found
    tp, _ = read_stream(tmp_path / "out" / "tag_pose.csv", STREAMS["tag_pose"])
    assert len(tp) == 15 and np.all(tp["n_tags"] >= 2)
    ds = vanav.load(bag, suite=vanav.load_suite(str(bag) + ".suite.toml"))
    # on the clock of vanav.load(bag): the poses agree with that dataset's own (simulated) ones
    assert tp.t[0] == pytest.approx(66.0 + 1 / 30, abs=1e-6) and ds.imu.t[0] == pytest.approx(0.0, abs=1e-6)
    truth = vanav.sim.trajectory("exp2", ds.suite).sample(tp.t)
    model = TagBundleModel.from_config(ds.suite.tags, ds.suite.camera)
    err = [np.linalg.norm(row[1:4] - model.camera_pose(truth.p[k], truth.R[k])[1]) for k, row in enumerate(tp.data)]
    assert np.median(err) < 0.1  # about 4 m off the quay


def test_one_misplaced_tag_does_not_spoil_the_bundle_pose():
    suite = vanav.default_suite()
    r = FrameRenderer(suite, seed=3)
    # a bundle whose table puts tag 2 half a metre from where it hangs (a mis-surveyed tag)
    import dataclasses

    wrong = BundleLayout(suite.tags.size_m, {0: np.zeros(3), 1: np.array([1.0, 0, 0]), 2: np.array([2.5, 0, 0])})
    R, t = so3_exp(np.radians([2.0, 5.0, 0.0])), np.array([1.0, 0.3, -5.0])
    dets = TagDetector(ids={0, 1, 2}).detect(r.render(R, t))
    p = estimate_bundle_pose(dets, wrong, suite.camera.K, None, suite.camera.pixel_sigma, suite.camera.tag_sigma_px)
    assert p.ids == (0, 1) and p.rms_px < 0.5
    assert np.all(np.abs(p.t - t) < 3.0 * np.sqrt(np.diag(p.cov)[:3])) and np.linalg.norm(p.t - t) < 0.3
    assert dataclasses.is_dataclass(p)


def test_a_source_that_breaks_part_way_keeps_the_frames_before(renderer):
    suite, r, _ = renderer
    img = r.render(np.eye(3), np.array([1.0, 0.3, -6.0]))

    def frames():
        yield 1.0, img, "a"
        yield 1.1, img, "b"
        raise vanav.InputError("mission.bag: cannot read the bag (truncated chunk)")

    table, counts = detect_poses(frames(), suite)
    assert len(table) == 2 and counts.stopped.startswith("mission.bag") and "STOPPED EARLY" in str(counts)

    def broken():
        raise vanav.InputError("x.bag: cannot read the bag")
        yield  # pragma: no cover

    with pytest.raises(vanav.InputError, match="x.bag"):
        detect_poses(broken(), suite)


@pytest.mark.slow
def test_a_truncated_bag_stops_with_one_line_naming_it(tmp_path, capsys):
    bag = tmp_path / "m.bag"
    assert main(["simulate", "exp2", "-o", str(bag), "--format", "bag1", "--images", "--images-between", "66", "66.5"]) == 0
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: int(bag.stat().st_size * 0.7)])
    capsys.readouterr()
    assert main(["detect", str(cut), "--suite", str(bag) + ".suite.toml", "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cut.bag" in err[0] and not (tmp_path / "out" / "tag_pose.csv").exists()


def test_a_real_tag_whose_corner_the_frame_cuts_off_is_found_as_the_c_library_finds_it():
    """amarburg's oblique tag 45 (``tests/data/real_tags_lgpl``): the C library reports it with a
    corner 23 px beyond the frame, where the lines of its visible sides meet; vanav finds it as
    well, with that corner there, and the measurement layer then drops it (a corner over 2 px
    outside the image). The two side corners of so slanted a tag are ill-defined (their sides
    meet at 163 and 156 deg): the C library's own move by 7 px when the picture is cropped
    differently, so the check is 2 px."""
    from vanav.models.tags import off_image

    img = cv2.imread(str(Path(__file__).parent / "data" / "real_tags_lgpl" / "oblique_tag45_cut.png"), cv2.IMREAD_GRAYSCALE)
    c_lib = np.array([[145.493, 481.763], [166.239, 237.555], [109.343, -23.083], [73.907, 220.921]]) - 0.5
    got = TagDetector().detect(img)
    assert [d.id for d in got] == [45]
    err = np.linalg.norm(got[0].corners - c_lib, axis=1)
    assert np.all(err < 2.0), err  # 0.08, 1.8, 0.9, 0.4 px
    assert got[0].corners[2, 1] < -20.0
    assert off_image(got[0].corners[None], np.array([[img.shape[1], img.shape[0]]]))[0]
