"""Benchmark: the fiducial front end on rendered 2208 x 1242 frames of the three-tag bundle.

1. Speed and agreement against the AprilTag 3 C library (``pupil-apriltags``, a benchmark-only
   dependency: ``pip install pupil-apriltags``) on frames of ``exp2`` where the bundle is in view
   (3-20 m): median time per frame of our detection plus bundle pose, and of pupil's detection
   (full resolution, ``quad_decimate=1``, and its default 2); recall of the bundle's tags; corner
   difference to pupil's corners on the tags both find.
2. Pose error against distance (2-25 m, static poses facing the bundle with random attitude
   and offset, several noise draws each): position and attitude RMS error, 1-sigma of the
   covariance, mean and median NEES (6 dof), Algorithm 1 acceptance; a figure.

    python benchmarks/bench_vision.py [--repeat 3] [--draws 12] [--figure benchmarks/figures/vision-distance.png]

3. ``--calibrate N``: ``vanav calibrate-tags`` on N rendered frames (the ZED's 2208 x 1242, its
   intrinsics) of a five-tag bundle whose tags sit off their nominal grid by centimetres and are
   turned by degrees: each tag's position and angle error, its stated 1-sigma, and the time of
   the bundle adjustment (median of ``--repeat`` runs, against the detection of the same frames).

    python benchmarks/bench_vision.py --calibrate 200

4. ``--conditions N``: what a harbor camera sees, N rendered frames per condition (the ZED's
   2208 x 1242; the three-tag bundle): nominal (6-12 m, facing), small tags (12-20 px a side,
   16-26 m), oblique views (60-70 deg off the tags' normal), the motion blur of a rolling boat
   (0.15-0.4 rad/s over a 15 ms exposure), low contrast, glare (a saturated sun reflection over
   the bundle), a mooring line hanging across one tag near its edge, and frames without tags
   (water and quay wall);
   per condition and detector (vanav, and the AprilTag C library with ``quad_decimate=1``):
   the recall of the tags fully in view, the tags the C library found that vanav missed, the
   false detections (an ID not in view, or corners over 5 px from the true ones), and the median
   distance of each one's corners from the true ones (tags both find).

    python benchmarks/bench_vision.py --conditions 40

5. ``--real DIR [DIR ...]``: real photographs (every ``.png``/``.jpg`` under each folder), tag for
   tag against the C library (``quad_decimate=1``): the tags it finds, how many of them vanav
   finds (and finds without its quad finder, and with OpenCV's first pass alone), the tags only
   vanav finds,
   the corner difference, and the median time per image of each. The sets measured (public
   repositories; fetch them at these commits): swatbotics/apriltag 427a42c ``images/`` (BSD-2:
   the lamp-lit room ``mapping_feb_2014``, the webcam ``clipboard``, ``hallway``),
   amarburg/apriltags d3f89ac ``test/data`` (DSLR, 2592 x 3872, oblique and fisheye),
   PhotonVision/photonvision e2a2c73 ``test-resources/testimages`` (FRC fields, glare),
   lagadic/visp-images ca09c52 ``AprilTag``, and the duckietown set of ``pupil-apriltags``.

    python benchmarks/bench_vision.py --real DIR [DIR ...]

6. ``--negatives N``: false detections of vanav and of the C library on N frames without a tag
   (2208 x 1242): harbor clutter drawn at random -- a quay wall of bricks, dark and bright boxes
   and windows (hulls, fenders, signs), checkerboard-like grids, mooring lines, ripples and
   sensor noise, then blurred by up to 1.5 px -- every one of them a source of quads (the C
   library, at 0.6 s a frame, on the first 200 frames only).

    python benchmarks/bench_vision.py --negatives 2000
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np

import vanav
from vanav.geometry import so3_exp, so3_log
from vanav.models import TagBundleModel
from vanav.sim import trajectory
from vanav.sim.render import FrameRenderer
from vanav.vision import TagDetector
from vanav.vision.bundle import BundleLayout, estimate_bundle_pose
from vanav.vision.detect import APRILTAG_TO_OPENCV_SHIFT


_C_LIBRARY: dict = {}  # kept for the whole run: see main()


def _c_library(quad_decimate: float = 1.0, optional: bool = False):
    """The AprilTag 3 C library's detector as every part compares against (``pupil-apriltags``:
    tag36h11, one thread, edge refinement); ``None`` when ``optional`` and it is not installed."""
    if quad_decimate in _C_LIBRARY:
        return _C_LIBRARY[quad_decimate]
    try:
        import pupil_apriltags
    except ImportError:
        if not optional:
            raise
        print("pupil-apriltags is not installed (pip install pupil-apriltags): the C library's column is left out")
        return None
    det = pupil_apriltags.Detector("tag36h11", nthreads=1, quad_decimate=quad_decimate, refine_edges=1)
    _C_LIBRARY[quad_decimate] = det
    return det


def _median_ms(fn, frames, repeat):
    per = []
    for img in frames:
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn(img)
            ts.append(time.perf_counter() - t0)
        per.append(min(ts))
    return 1e3 * statistics.median(per)


def speed_and_agreement(suite, repeat):
    cam = suite.camera
    layout = BundleLayout.from_config(suite.tags)
    model = TagBundleModel.from_config(suite.tags, cam)
    r = FrameRenderer(suite, seed=7)
    times = np.arange(43.0, 110.0, 1.7)
    truth = trajectory("exp2", suite).sample(times)
    frames = [r.frame_at(truth.p[i], truth.R[i], truth.w_b[i]) for i in range(times.size)]
    dist = [float(np.linalg.norm(model.camera_pose(truth.p[i], truth.R[i])[1])) for i in range(times.size)]
    ours = TagDetector(ids=layout.ids)

    def ours_fn(img):
        return estimate_bundle_pose(ours.detect(img), layout, cam.K, cam.distortion, cam.pixel_sigma, cam.tag_sigma_px)

    p1, p2 = _c_library(1.0), _c_library(2.0)
    t_ours = _median_ms(ours_fn, frames, repeat)
    t_p1 = _median_ms(p1.detect, frames, repeat)
    t_p2 = _median_ms(p2.detect, frames, repeat)
    found = {"ours": 0, "pupil q1": 0, "pupil q2": 0}
    diffs = []
    for img in frames:
        o = {d.id: d.corners + APRILTAG_TO_OPENCV_SHIFT for d in ours.detect(img)}
        a = {d.tag_id: d.corners for d in p1.detect(img) if d.tag_id in layout.ids}
        b = {d.tag_id for d in p2.detect(img) if d.tag_id in layout.ids}
        found["ours"] += len(o)
        found["pupil q1"] += len(a)
        found["pupil q2"] += len(b)
        for k in set(o) & set(a):
            diffs.append(np.linalg.norm(o[k] - a[k], axis=1))
    d = np.concatenate(diffs)
    n = len(frames)
    print(f"{n} rendered frames 2208x1242 of exp2, {min(dist):.1f}-{max(dist):.1f} m from the bundle, one core; "
          f"median of per-frame best of {repeat}")
    print(f"vanav detection + bundle pose:   {t_ours:6.1f} ms/frame   tags found {found['ours']}")
    print(f"pupil-apriltags quad_decimate=1: {t_p1:6.1f} ms/frame   tags found {found['pupil q1']}   "
          f"ratio {t_p1 / t_ours:.1f}x")
    print(f"pupil-apriltags quad_decimate=2: {t_p2:6.1f} ms/frame   tags found {found['pupil q2']}   "
          f"ratio {t_p2 / t_ours:.1f}x")
    print(f"corners vs pupil (q1), {d.size} corners: median {np.median(d):.3f} px, 90% {np.percentile(d, 90):.3f} px, "
          f"share within 0.3 px {np.mean(d < 0.3):.0%}")


def error_vs_distance(suite, draws, figure):
    cam = suite.camera
    layout = BundleLayout.from_config(suite.tags)
    model = TagBundleModel.from_config(suite.tags, cam)
    r = FrameRenderer(suite, seed=11)
    det = TagDetector(ids=layout.ids)
    rng = np.random.default_rng(5)
    rows = []
    for d in (2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 18.0, 20.0, 22.0, 25.0):
        ep, ea, sp, nees, acc, found = [], [], [], [], 0, 0
        for _ in range(draws):
            R = so3_exp(np.radians(rng.normal(0.0, [3.0, 12.0, 2.0])))
            t = np.array([1.0 + rng.normal(0.0, 0.15 * d), rng.normal(0.3, 0.1), -d])
            p = estimate_bundle_pose(det.detect(r.render(R, t)), layout, cam.K, cam.distortion, cam.pixel_sigma,
                                     cam.tag_sigma_px)
            if p is None:
                continue
            found += 1
            e = np.concatenate([p.t - t, so3_log(R.T @ p.R)])
            ep.append(np.linalg.norm(e[:3]))
            ea.append(np.degrees(np.linalg.norm(e[3:])))
            sp.append(np.sqrt(np.trace(p.cov[:3, :3])))
            nees.append(float(e @ np.linalg.solve(p.cov, e)))
            acc += model.reject_reason(p.t, p.n_tags) is None
        rows.append((d, found, acc, *(np.sqrt(np.mean(np.square(x))) if x else np.nan for x in (ep, ea, sp)),
                     np.mean(nees) if nees else np.nan, np.median(nees) if nees else np.nan))
    print(f"\npose error against distance ({draws} draws each; 6-dof NEES; accepted = Algorithm 1, d_thres "
          f"{suite.tags.d_thres_m:g} m, >= {suite.tags.min_tags} tags)")
    print("| distance [m] | poses | accepted | RMS position error [m] | RMS attitude error [deg] | RMS 1-sigma position [m] "
          "| mean NEES | median NEES |")
    print("|---|---|---|---|---|---|---|---|")
    for d, f, a, e1, e2, s1, n1, n2 in rows:
        print(f"| {d:g} | {f}/{draws} | {a} | {e1:.3f} | {e2:.2f} | {s1:.3f} | {n1:.1f} | {n2:.1f} |")
    if figure:
        from vanav.plots import pyplot, save_figure

        plt = pyplot()
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
        arr = np.array([[x if x is not None else np.nan for x in row] for row in rows], dtype=float)
        ax.semilogy(arr[:, 0], arr[:, 3], "o-", label="RMS position error")
        ax.semilogy(arr[:, 0], arr[:, 5], "s--", label="RMS 1-sigma (covariance)")
        ax.axvline(suite.tags.d_thres_m, color="r", ls=":", label="d_thres (Algorithm 1)")
        ax.set_xlabel("distance to the bundle [m]")
        ax.set_ylabel("[m]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title("bundle pose from rendered frames: position")
        ax2.semilogy(arr[:, 0], arr[:, 6], "o-", label="mean NEES")
        ax2.semilogy(arr[:, 0], arr[:, 7], "s-", label="median NEES")
        ax2.axhline(6.0, color="k", ls=":", label="6 (its dimension)")
        ax2.axvline(suite.tags.d_thres_m, color="r", ls=":")
        ax2.set_xlabel("distance to the bundle [m]")
        ax2.grid(True, alpha=0.3)
        ax2.legend(fontsize=8)
        ax2.set_title("consistency of the pose covariance")
        print(f"wrote {save_figure(fig, figure)}")


#: the irregular five-tag bundle of ``--calibrate`` (centres [m], ZYX angles [deg] of each tag)
CAL_TRUE = {0: (0.0, 0.0, 0.0), 1: (1.013, 0.021, 0.012), 2: (2.034, -0.018, -0.025), 3: (0.021, -0.95, 0.03),
            4: (1.07, -1.02, -0.04)}
CAL_TURNED = {1: (1.5, -2.0, 3.0), 2: (-2.5, 1.0, -1.5), 3: (0.8, 2.2, 0.5), 4: (-1.2, -1.8, 2.5)}


def calibrate(n: int, repeat: int) -> None:
    import dataclasses
    import math

    from vanav.geometry import euler_to_rot
    from vanav.vision.calibrate import calibrate_bundle

    base = vanav.default_suite()
    suite = base.replace(tags=dataclasses.replace(base.tags, layout=CAL_TRUE, orientation=CAL_TURNED, size_m=0.3))
    r = FrameRenderer(suite, seed=1)
    rng = np.random.default_rng(0)
    frames = []
    for k in range(n):  # 2.5-8 m off, looking at the bundle from the side and from below and above
        R = so3_exp(np.radians(rng.normal(0.0, [8.0, 20.0, 5.0])))
        t = np.array([1.0 + rng.normal(0, 0.8), -0.5 + rng.normal(0, 0.4), -rng.uniform(2.5, 8.0)])
        frames.append((float(k), r.render(R, t), str(k)))
    det = TagDetector()
    t_det = statistics.median(_timed(lambda: [det.detect(f[1]) for f in frames]) for _ in range(repeat))
    times, cal = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        cal = calibrate_bundle(frames, suite.camera, 0.3, reference=0)
        times.append(time.perf_counter() - t0)
    t_cal = statistics.median(times)
    print(f"calibrate-tags on {n} rendered 2208x1242 frames: {cal.frames_used} used, corner RMS {cal.rms_px:.3f} px; "
          f"{t_cal:.2f} s in all (median of {repeat}), {t_cal / t_det:.2f}x the detection of the same frames "
          f"({t_det:.2f} s), i.e. the adjustment itself {t_cal - t_det:.2f} s")
    print("| tag | position error [mm] | 1-sigma [mm] | angle error [deg] | 1-sigma [deg] | frames |")
    print("|---|---|---|---|---|---|")
    for i in sorted(CAL_TRUE):
        t = cal.tags[i]
        e = 1e3 * (t.centre - np.array(CAL_TRUE[i]))
        R_t = euler_to_rot(*np.radians(CAL_TURNED.get(i, (0.0, 0.0, 0.0))))
        R_e = euler_to_rot(*np.radians(t.rpy_deg))
        ang = math.degrees(np.linalg.norm(so3_log(R_t.T @ R_e)))
        print(f"| {i} | {', '.join(f'{v:+.2f}' for v in e)} | {', '.join(f'{1e3 * v:.2f}' for v in t.sigma_pos_m)} | "
              f"{ang:.3f} | {', '.join(f'{v:.3f}' for v in t.sigma_rot_deg)} | {t.frames} |")


def _condition_frames(suite, name: str, n: int, rng):
    """``(frame, {id: true corners (4, 2)})`` of one condition (see the module doc)."""
    import cv2

    from vanav.sim.render import RenderSettings

    cam = suite.camera
    layout = BundleLayout.from_config(suite.tags)
    settings = RenderSettings(exposure_s=0.015) if name == "motion blur" else None
    r = FrameRenderer(suite, seed=int(rng.integers(1 << 30)), settings=settings)
    K = cam.K
    for _ in range(n):
        w_cam = None
        if name == "small tags (12-20 px)":
            d = cam.fx * suite.tags.size_m / rng.uniform(12.0, 20.0)
            R, t = so3_exp(np.radians(rng.normal(0.0, [3.0, 6.0, 2.0]))), np.array([1.0 + rng.normal(0, 1.0), 0.2, -d])
        elif name == "oblique (60-70 deg)":
            a = math.radians(rng.uniform(60.0, 70.0)) * rng.choice([-1.0, 1.0])
            d = rng.uniform(4.0, 7.0)
            R = so3_exp(np.array([0.0, a, 0.0]))  # the camera turned about its vertical axis ...
            t = np.array([1.0 - d * math.sin(a), 0.3, -d * math.cos(a)])  # ... looking at the bundle's middle
        elif name == "no tags (water, quay)":
            R, t = so3_exp(np.radians([0.0, rng.choice([-1.0, 1.0]) * rng.uniform(75.0, 110.0), 0.0])), np.array([1.0, 0.3, -8.0])
        else:
            R, t = so3_exp(np.radians(rng.normal(0.0, [3.0, 10.0, 2.0]))), np.array([1.0 + rng.normal(0, 0.8), 0.3, -rng.uniform(6.0, 12.0)])
            if name == "motion blur":
                w_cam = np.array([rng.uniform(0.15, 0.4) * rng.choice([-1.0, 1.0]), rng.normal(0, 0.1), 0.0])
        img = r.render(R, t, w_cam).astype(np.float32)
        truth = {}
        R_tc, t_tc = R.T, -R.T @ t
        for tid in layout.ids:
            pts = layout.object_points(tid) @ R_tc.T + t_tc
            if np.any(pts[:, 2] <= 0.3):
                continue
            px = (pts[:, :2] / pts[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            if np.all((px >= 2) & (px < np.array(cam.image_size) - 2)):
                truth[tid] = px
        if name == "low contrast":
            img = 100.0 + 0.25 * (img - 100.0)
        elif name == "glare" and truth:
            c = np.mean(np.concatenate(list(truth.values())), axis=0) + rng.normal(0, 30.0, 2)
            yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
            s2 = (0.5 * np.ptp(np.concatenate(list(truth.values()))[:, 0]) + 20.0) ** 2
            img = img + 180.0 * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2.0 * s2))
        elif name == "mooring line" and truth:  # a rope hanging down across one tag, near its edge
            c = truth[int(rng.choice(list(truth)))]
            w = np.ptp(c[:, 0])
            x = c[:, 0].min() + rng.uniform(0.1, 0.25) * w if rng.random() < 0.5 else c[:, 0].max() - rng.uniform(0.1, 0.25) * w
            side = max(2, int(round(0.04 * w)))  # about 4 % of the tag's side
            cv2.line(img, (int(x - 0.1 * w), 0), (int(x + 0.1 * w), img.shape[0] - 1), 25.0, side)
        yield np.clip(img, 0, 255).astype(np.uint8), truth


CONDITIONS = ("nominal", "small tags (12-20 px)", "oblique (60-70 deg)", "motion blur", "low contrast", "glare",
              "mooring line", "no tags (water, quay)")


def conditions(n: int) -> None:
    ref = _c_library(optional=True)
    suite = vanav.default_suite()
    ours, first, no_quads = TagDetector(), TagDetector(second_look=False, quad_finder=False), TagDetector(quad_finder=False)
    rng = np.random.default_rng(11)
    print(f"{n} rendered 2208x1242 frames per condition; recall of the tags fully in view; "
          "'C only': tags the C library found and vanav missed; false: detections of a tag not in view or 5 px off")
    print("| condition | tags in view | vanav recall | without the quad finder | first pass alone | C library recall | C only | vanav false | C library false "
          "| corner error median [px]: vanav, C library |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in CONDITIONS:
        tot = {"view": 0, "ours": 0, "ref": 0, "ref_only": 0, "fp_ours": 0, "fp_ref": 0, "first": 0, "no_quads": 0}
        err = {"ours": [], "ref": []}  # distance to the true corners, tags both find
        for img, truth in _condition_frames(suite, name, n, rng):
            tot["view"] += len(truth)
            got_o = {d.id: d.corners + APRILTAG_TO_OPENCV_SHIFT for d in ours.detect(img)}
            got_r = {d.tag_id: d.corners for d in ref.detect(img)} if ref else {}
            for got, key in ((got_o, "ours"), (got_r, "ref")):
                for tid, c in got.items():
                    # AprilTag's pixel centres are at +0.5 of OpenCV's (integer) ones, both compared in AprilTag's
                    ok = tid in truth and np.max(np.linalg.norm(c - (truth[tid] + 0.5), axis=1)) < 5.0
                    tot[key] += ok
                    tot["fp_" + key] += not ok
            tot["ref_only"] += len((set(got_r) & set(truth)) - set(got_o))
            for tid in set(got_o) & set(got_r) & set(truth):
                err["ours"].append(np.linalg.norm(got_o[tid] - (truth[tid] + 0.5), axis=1))
                err["ref"].append(np.linalg.norm(got_r[tid] - (truth[tid] + 0.5), axis=1))
            tot["first"] += len({d.id for d in first.detect(img)} & set(truth))
            tot["no_quads"] += len({d.id for d in no_quads.detect(img)} & set(truth))
        v = max(tot["view"], 1)
        pct = (lambda x: f"{100 * x / v:.1f} %") if tot["view"] else (lambda x: "-")
        cref = pct(tot["ref"]) if ref else "-"
        med = (f"{np.median(np.concatenate(err['ours'])):.2f}, {np.median(np.concatenate(err['ref'])):.2f}"
               if err["ours"] else "-")
        print(f"| {name} | {tot['view']} | {pct(tot['ours'])} | {pct(tot['no_quads'])} | {pct(tot['first'])} | {cref} | {tot['ref_only'] if ref else '-'} | "
              f"{tot['fp_ours']} | {tot['fp_ref'] if ref else '-'} | {med} |")


def real_sets(folders) -> None:
    import cv2

    from pathlib import Path

    ref = _c_library()
    ours = TagDetector()
    no_quads, first = TagDetector(quad_finder=False), TagDetector(second_look=False, quad_finder=False)
    print("| image set | images | C library tags | vanav finds | without the quad finder | first pass alone | vanav only | "
          "corners: median, share < 0.3 px | ms per image: vanav, C library |")
    print("|---|---|---|---|---|---|---|---|---|")
    missed = []
    for folder in folders:
        files = sorted(f for f in Path(folder).rglob("*") if f.suffix.lower() in (".png", ".jpg", ".jpeg"))
        n = {"ref": 0, "ours": 0, "first": 0, "no_quads": 0, "only": 0}
        diffs, t_o, t_r = [], [], []
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                continue
            t0 = time.perf_counter()
            found = ref.detect(img)
            t1 = time.perf_counter()
            # an ID the scene shows more than once (a stress-test mosaic): vanav reports it once;
            # its corners are compared with the nearest of the C library's
            every: dict = {}
            for det in found:
                every.setdefault(det.tag_id, []).append(det.corners)
            r = {i: c[0] for i, c in every.items()}
            got = {d.id: d.corners + APRILTAG_TO_OPENCV_SHIFT for d in ours.detect(img)}
            t2 = time.perf_counter()
            t_r.append(t1 - t0)
            t_o.append(t2 - t1)
            n["ref"] += len(r)
            n["ours"] += len(set(r) & set(got))
            n["first"] += len(set(r) & {d.id for d in first.detect(img)})
            n["no_quads"] += len(set(r) & {d.id for d in no_quads.detect(img)})
            n["only"] += len(set(got) - set(r))
            diffs += [min((np.linalg.norm(got[i] - c, axis=1) for c in every[i]), key=np.max) for i in set(r) & set(got)]
            missed += [(f.name, i, r[i]) for i in sorted(set(r) - set(got))]
        d = np.concatenate(diffs) if diffs else np.array([np.nan])
        print(f"| {folder} | {len(t_o)} | {n['ref']} | {n['ours']} | {n['no_quads']} | {n['first']} | {n['only']} | "
              f"{np.median(d):.2f} px, {np.mean(d < 0.3):.0%} | {1e3 * np.median(t_o):.1f}, {1e3 * np.median(t_r):.1f} |")
    for name, i, c in missed:
        print(f"missed: {name} tag {i}, the C library's corners {np.round(c, 1).tolist()}")


def _clutter_frame(rng, size=(2208, 1242)):
    """One tag-free frame of harbor clutter (see the module doc)."""
    import cv2

    w, h = size
    ax, ay = np.arange(w, dtype=np.float32) / rng.uniform(20, 200), np.arange(h, dtype=np.float32) / rng.uniform(30, 300)
    img = (90.0 + 60.0 * rng.random() * np.linspace(0, 1, h, dtype=np.float32))[:, None] + 25.0 * (
        np.outer(np.cos(ay), np.sin(ax)) + np.outer(np.sin(ay), np.cos(ax)))  # ripples: sin(ax + ay)
    if rng.random() < 0.6:  # a quay wall of bricks
        bw, bh = rng.uniform(20, 90), rng.uniform(10, 40)
        top = int(rng.uniform(0, 0.5) * h)
        for r in range(top, h, int(bh)):
            off = (r // int(bh)) % 2 * bw / 2
            for c in np.arange(-off, w, bw):
                cv2.rectangle(img, (int(c), r), (int(c + bw) - 3, r + int(bh) - 3), float(rng.uniform(40, 200)), -1)
    for _ in range(int(rng.integers(20, 80))):  # boxes, windows, fenders, signs; some framed
        cx, cy, a, b = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(8, 150), rng.uniform(8, 150)
        box = cv2.boxPoints(((cx, cy), (a, b), rng.uniform(0, 90))).astype(np.int32)
        cv2.fillConvexPoly(img, box, float(rng.choice([rng.uniform(0, 50), rng.uniform(180, 255)])))
        if rng.random() < 0.3:
            inner = cv2.boxPoints(((cx, cy), (0.6 * a, 0.6 * b), rng.uniform(0, 90))).astype(np.int32)
            cv2.fillConvexPoly(img, inner, float(rng.uniform(0, 255)))
    for _ in range(int(rng.integers(0, 4))):  # grids: railings, nets, checkerboard-like panels
        x0, y0, n, cell = rng.uniform(0, w), rng.uniform(0, h), int(rng.integers(3, 10)), rng.uniform(6, 30)
        for i in range(n):
            for j in range(n):
                if (i + j) % 2 == 0 or rng.random() < 0.2:
                    cv2.rectangle(img, (int(x0 + i * cell), int(y0 + j * cell)),
                                  (int(x0 + (i + 1) * cell), int(y0 + (j + 1) * cell)), 20.0, -1)
    for _ in range(int(rng.integers(0, 5))):  # mooring lines
        cv2.line(img, (int(rng.uniform(0, w)), 0), (int(rng.uniform(0, w)), h - 1), 25.0, int(rng.integers(2, 9)))
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.5)) + np.float32(rng.uniform(1, 6)) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def negatives(n: int) -> None:
    ref = _c_library(optional=True)
    ours = TagDetector()
    rng = np.random.default_rng(23)
    fp_o = fp_r = frames_o = 0
    for k in range(n):
        img = _clutter_frame(rng)
        d = ours.detect(img)
        fp_o += len(d)
        frames_o += bool(d)
        if ref is not None and k < 200:  # the C library (0.6 s a frame) on the first 200
            fp_r += len(ref.detect(img))
        if (k + 1) % 200 == 0:
            print(f"  {k + 1}/{n} frames: vanav {fp_o} false, C library {fp_r if ref else '-'}", flush=True)
    print(f"{n} tag-free clutter frames 2208x1242: vanav {fp_o} false detections (in {frames_o} frames); "
          f"C library {fp_r if ref else '-'} on the first {min(n, 200)}")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--draws", type=int, default=12)
    ap.add_argument("--figure", default=None)
    ap.add_argument("--calibrate", type=int, default=0, metavar="N", help="only the bundle calibration, on N frames")
    ap.add_argument("--conditions", type=int, default=0, metavar="N",
                    help="only recall and false detections per harbor condition, N frames each")
    ap.add_argument("--real", nargs="+", default=None, metavar="DIR",
                    help="only real photographs, tag for tag against the C library")
    ap.add_argument("--negatives", type=int, default=0, metavar="N", help="only false detections on N tag-free frames")
    args = ap.parse_args()
    if args.negatives:
        return negatives(args.negatives)
    if args.real:
        return real_sets(args.real)
    if args.conditions:
        return conditions(args.conditions)
    if args.calibrate:
        return calibrate(args.calibrate, args.repeat)
    suite = vanav.default_suite()
    speed_and_agreement(suite, args.repeat)
    error_vs_distance(suite, args.draws, args.figure)


if __name__ == "__main__":
    main()
    # pupil-apriltags' Detector.__del__ (apriltag_detector_destroy) can crash the interpreter after
    # detecting large frames: it took the buffered output of a part that ran after a freed
    # detector with it. The detectors live until here; the output is flushed; no destructor runs.
    sys.stdout.flush()
    os._exit(0)
