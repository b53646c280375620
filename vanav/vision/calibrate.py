"""Tag-bundle calibration from images: each tag's pose in the bundle frame, with its uncertainty.

From frames that see two tags or more at once, a GTSAM bundle adjustment estimates every tag's
pose ``T_tag_i^bundle`` and every frame's camera pose, the reference tag fixed (its frame is the
bundle frame: x right, y down, z into the wall, origin at its centre). Each detected tag gives
one factor: its four corners (AprilTag order, :func:`vanav.vision.bundle.tag_corners`) mapped
by the tag's pose and projected through the camera, against the detected corners, undistorted
first with the suite's lens model (so the projection is the pinhole ``K``) and weighted with the
corner noise (Huber-robust, a misread corner does not pull the rest).

The start: each detection's own pose by IPPE (the square tag's PnP); frames are chained from the
reference outwards (a frame's camera pose from its tags already placed, by PnP over all their
corners; a new tag's pose from the frame it appears largest in). The uncertainty: the marginal
covariance of each tag's pose, scaled by the corner noise the residuals show when that is larger
than the assumed one, and by the frames per distinct viewpoint (camera poses in 0.5 m, 5 deg
cells): frames from one viewpoint repeat one detector error, which the residuals cannot show.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vanav.errors import InputError
from vanav.geometry import rot_to_euler
from vanav.vision.bundle import tag_corners
from vanav.vision.detect import TagDetector
from vanav.vision.frontend import frame_problem, frames_until_damage

__all__ = ["TagEstimate", "BundleCalibration", "calibrate_bundle"]


@dataclass(frozen=True)
class TagEstimate:
    """One tag's pose in the bundle frame: centre [m], ZYX ``rpy_deg`` of ``R_tag^bundle``, and
    their 1-sigma (the position's in the bundle frame, the angles' about the tag's own axes)."""

    id: int
    centre: np.ndarray
    rpy_deg: np.ndarray
    sigma_pos_m: np.ndarray
    sigma_rot_deg: np.ndarray
    frames: int


@dataclass
class BundleCalibration:
    """The result: the reference tag, every tag placed, what was used and what was left out."""

    reference: int
    tags: dict
    frames_used: int
    frames_read: int
    rms_px: float
    not_connected: list = field(default_factory=list)  # IDs never seen with a placed tag
    unreadable: int = 0  # frames that were empty, corrupt or not grayscale images
    stopped: str = ""  # why the input ended early (a damaged bag), if it did
    wrong_size: int = 0  # frames of another size than the camera's (another camera's?)
    viewpoints: int = 0  # distinct camera poses among the frames used (0.5 m, 5 deg cells)
    inflation: float = 1.0  # the covariance's factor for frames that repeat a viewpoint

    def layout(self) -> tuple[dict, dict]:
        """``(centres, orientations)`` as ``[tags.layout]`` holds them (angles in degrees)."""
        return ({i: tuple(map(float, t.centre)) for i, t in self.tags.items()},
                {i: tuple(map(float, t.rpy_deg)) for i, t in self.tags.items() if i != self.reference})

    def toml(self, size_m: float, family: str = "tag36h11", bundle=None) -> str:
        """``[tags]`` with ``size_m``, ``family`` and the calibrated ``[tags.layout]`` (each tag
        ``[x, y, z, roll_deg, pitch_deg, yaw_deg]``; its 1-sigma and frame count as a comment), or,
        for ``bundle`` (a suite's :class:`~vanav.suite.BundleConfig`), its ``[[tags.bundle]]``
        entry with the calibrated layout."""
        lines = ["# vanav calibrate-tags: tag poses in the bundle frame of tag "
                 f"{self.reference} ({self.frames_used} of {self.frames_read} frames, {self.viewpoints} viewpoints, "
                 f"corner RMS {self.rms_px:.3f} px)", "[tags]", f"family = \"{family}\"", f"size_m = {float(size_m)!r}", ""]
        if bundle is None:
            lines.append("[tags.layout]")
        else:
            origin = ", ".join(repr(float(v)) for v in bundle.origin_n_m)
            lines += ["[[tags.bundle]]", f"name = \"{bundle.name}\"", f"psi_off_deg = {float(bundle.psi_off_deg)!r}",
                      f"origin_n_m = [{origin}]", "", "[tags.bundle.layout]"]
        for i in sorted(self.tags):
            t = self.tags[i]
            vals = ", ".join(f"{v:.6f}" for v in (*t.centre, *t.rpy_deg))
            sig = ("reference" if i == self.reference else
                   f"1-sigma {', '.join(f'{1e3 * s:.2f}' for s in t.sigma_pos_m)} mm, "
                   f"{', '.join(f'{s:.3f}' for s in t.sigma_rot_deg)} deg; {t.frames} frames")
            lines.append(f"\"{i}\" = [{vals}]  # {sig}")
        return "\n".join(lines) + "\n"


def _undistort(corners: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    if not np.any(dist):
        return corners
    return cv2.undistortPoints(corners.reshape(-1, 1, 2).astype(np.float64), K, dist, P=K).reshape(-1, 2)


def _pose_from(R: np.ndarray, t: np.ndarray):
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(np.asarray(R, dtype=float)), np.asarray(t, dtype=float).reshape(3))


def _tag_in_camera(local: np.ndarray, img: np.ndarray, K: np.ndarray):
    """``(R, t)`` of the tag in the camera (``x_cam = R x_tag + t``), IPPE's better solution."""
    ok, rvecs, tvecs, errs = cv2.solvePnPGeneric(local, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok or not rvecs:
        return None
    k = int(np.argmin(np.asarray(errs).ravel())) if errs is not None else 0
    return cv2.Rodrigues(rvecs[k])[0], tvecs[k].ravel()


def calibrate_bundle(frames, camera, size_m: float, reference: int | None = None, ids=None,
                     pixel_sigma: float | None = None, max_iterations: int = 50) -> BundleCalibration:
    """Calibrate a bundle from ``frames`` (``(t, gray or None, name)``, as
    :func:`vanav.vision.frontend.image_source` gives them) of a camera with the suite's
    ``camera`` intrinsics and tags of side ``size_m``. ``reference``: the tag whose frame is the
    bundle's (default: the one seen in most frames); ``ids``: only these tags."""
    import gtsam

    K = camera.K
    dist = np.asarray(camera.distortion, dtype=float)
    sigma = float(pixel_sigma if pixel_sigma is not None else camera.pixel_sigma)
    det = TagDetector(ids=ids)
    obs: list[dict] = []  # per usable frame: id -> undistorted corners (4, 2)
    read, unreadable, wrong_size = 0, 0, 0
    stopped: list = []  # why a damaged source ended (the frames before it are kept)
    size = tuple(int(v) for v in camera.image_size)
    for _, img, _ in frames_until_damage(frames, stopped):
        read += 1
        problem = frame_problem(img, size)
        if problem:
            unreadable += problem == "unreadable"
            wrong_size += problem == "wrong_size"
            continue
        found = {d.id: _undistort(d.corners, K, dist) for d in det.detect(img)}
        if len(found) >= 2:
            obs.append(found)
    if len(obs) < 2:
        why = ", ".join(w for w in (f"{unreadable} unreadable" if unreadable else "",
                                    f"{wrong_size} not of the camera's {size[0]}x{size[1]} pixels (another camera's?)"
                                    if wrong_size else "") if w)
        raise InputError(f"calibrate-tags: {len(obs)} of {read} frames see two tags or more"
                         f"{f' ({why})' if why else ''}; at least 2 are needed")
    seen: dict[int, int] = {}
    for o in obs:
        for i in o:
            seen[i] = seen.get(i, 0) + 1
    if reference is None:
        reference = max(sorted(seen), key=lambda i: seen[i])
    if reference not in seen:
        raise InputError(f"calibrate-tags: the reference tag {reference} is in none of the frames that see two tags "
                         f"(seen: {', '.join(map(str, sorted(seen)))})")
    local = tag_corners(np.zeros(3), size_m)

    # -- the start: chain frames and tags outwards from the reference --------------------------
    tag_pose = {reference: (np.eye(3), np.zeros(3))}  # R, t of tag in bundle
    cam_pose: dict[int, tuple] = {}  # frame -> (R, t) of the camera in the bundle
    single = [{i: _tag_in_camera(local, c, K) for i, c in o.items()} for o in obs]
    for _ in range(len(seen) + 1):
        progress = False
        for f, o in enumerate(obs):
            known = [i for i in o if i in tag_pose]
            if f in cam_pose or not known:
                continue
            pts = np.concatenate([local @ tag_pose[i][0].T + tag_pose[i][1] for i in known])
            img = np.concatenate([o[i] for i in known])
            sol = None
            if len(known) >= 2:
                ok, r, t = cv2.solvePnP(pts, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
                sol = (cv2.Rodrigues(r)[0], t.ravel()) if ok else None
            elif single[f][known[0]] is not None:  # one placed tag: bundle -> camera through it
                R_tc, t_tc = single[f][known[0]]
                R_tb, t_tb = tag_pose[known[0]]
                sol = (R_tc @ R_tb.T, t_tc - R_tc @ R_tb.T @ t_tb)
            if sol is None:
                continue
            R_bc, t_bc = sol  # bundle -> camera
            cam_pose[f] = (R_bc.T, -R_bc.T @ t_bc)
            progress = True
        best: dict[int, tuple] = {}  # a new tag from the frame it appears largest in
        for f, (R_cb, t_cb) in cam_pose.items():
            for i, c in obs[f].items():
                if i in tag_pose or single[f][i] is None:
                    continue
                area = abs(cv2.contourArea(c.astype(np.float32)))
                if i not in best or area > best[i][0]:
                    R_tc, t_tc = single[f][i]
                    best[i] = (area, (R_cb @ R_tc, R_cb @ t_tc + t_cb))
        for i, (_, pose) in best.items():
            tag_pose[i] = pose
            progress = True
        if not progress:
            break
    used = sorted(cam_pose)
    not_connected = sorted(set(seen) - set(tag_pose))

    # -- the bundle adjustment ---------------------------------------------------------------
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                           gtsam.noiseModel.Isotropic.Sigma(8, sigma))
    X = lambda f: gtsam.symbol("x", f)  # noqa: E731
    L = lambda i: gtsam.symbol("l", i)  # noqa: E731
    ref_pose = gtsam.Pose3()
    for f in used:
        values.insert(X(f), _pose_from(*cam_pose[f]))
    for i, (R, t) in tag_pose.items():
        if i != reference:
            values.insert(L(i), _pose_from(R, t))
    n_det = {i: 0 for i in tag_pose}

    def residual(cam_p, tag_p, z, H, with_tag):
        camera_ = gtsam.PinholeCameraCal3_S2(cam_p, cal)
        e = np.zeros(8)
        Jx, Jl = np.zeros((8, 6)), np.zeros((8, 6))
        for k in range(4):
            Ht = np.zeros((3, 6), order="F")
            P = tag_p.transformFrom(local[k], Ht)
            Dp, Dq, Dk = np.zeros((2, 6), order="F"), np.zeros((2, 3), order="F"), np.zeros((2, 5), order="F")
            try:
                uv = camera_.project(P, Dp, Dq, Dk)
            except RuntimeError:  # behind the camera: a large residual, no pull
                e[2 * k:2 * k + 2] = 1e3
                continue
            e[2 * k:2 * k + 2] = uv - z[k]
            Jx[2 * k:2 * k + 2] = Dp
            Jl[2 * k:2 * k + 2] = Dq @ Ht
        if H is not None:
            H[0] = Jx
            if with_tag:
                H[1] = Jl
        return e

    for f in used:
        for i, z in obs[f].items():
            if i not in tag_pose:
                continue
            n_det[i] += 1
            z = np.asarray(z, dtype=float)
            if i == reference:
                def err(this, v, H, z=z):
                    return residual(v.atPose3(this.keys()[0]), ref_pose, z, H, False)
                graph.add(gtsam.CustomFactor(noise, [X(f)], err))
            else:
                def err(this, v, H, z=z):
                    k = this.keys()
                    return residual(v.atPose3(k[0]), v.atPose3(k[1]), z, H, True)
                graph.add(gtsam.CustomFactor(noise, [X(f), L(i)], err))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()

    # -- residuals, the corner noise they show, the marginals -----------------------------------
    res = []
    for f in used:
        cp = result.atPose3(X(f))
        for i, z in obs[f].items():
            if i in tag_pose:
                tp = ref_pose if i == reference else result.atPose3(L(i))
                res.append(residual(cp, tp, np.asarray(z, dtype=float), None, False))
    res = np.concatenate(res)
    good = np.abs(res) < 100.0
    rms = float(np.sqrt(np.mean(res[good] ** 2))) if good.any() else float("nan")
    dof = max(1, int(good.sum()) - 6 * (len(used) + len(tag_pose) - 1))
    scale = max(1.0, float(np.sum(res[good] ** 2)) / dof / sigma**2)
    # frames from one viewpoint repeat one detector error (blur, the pixel grid): count distinct
    # camera poses (0.5 m, 5 deg cells) and scale the covariance by the frames per viewpoint
    cells = set()
    for f in used:
        cp = result.atPose3(X(f))
        axis = cp.rotation().matrix()[:, 2]
        cells.add((*np.floor(np.asarray(cp.translation()) / 0.5).astype(int),
                   *np.floor(np.degrees(np.arcsin(np.clip(axis[:2], -1, 1))) / 5.0).astype(int)))
    inflation = max(1.0, len(used) / max(1, len(cells)))
    scale *= inflation
    marg = gtsam.Marginals(graph, result)
    tags = {reference: TagEstimate(reference, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), n_det[reference])}
    for i in tag_pose:
        if i == reference:
            continue
        p = result.atPose3(L(i))
        C = marg.marginalCovariance(L(i)) * scale  # [rotation, translation] in the tag's own frame
        R = p.rotation().matrix()
        C_t = R @ C[3:, 3:] @ R.T
        tags[i] = TagEstimate(i, np.asarray(p.translation()), np.degrees(rot_to_euler(R)), np.sqrt(np.diag(C_t)),
                              np.degrees(np.sqrt(np.diag(C[:3, :3]))), n_det[i])
    return BundleCalibration(reference, tags, len(used), read, rms, not_connected, unreadable,
                             stopped[0] if stopped else "", wrong_size, len(cells), inflation)

