"""Tag-bundle pose from the corners of every detected tag: robust PnP, refinement, covariance.

The bundle frame is the suite's ``[tags]`` frame (x right, y down, z into the wall, as seen from
the water; origin at the reference tag's centre); ``layout`` gives each tag's centre and
``size_m`` the black square's side. A tag's corners, in AprilTag's order (see
:mod:`vanav.vision.detect`), sit at ``centre + (-s/2, +s/2), (+s/2, +s/2), (+s/2, -s/2),
(-s/2, -s/2)`` in the bundle's x-y plane.

All 4n corners enter one PnP: IPPE for the initial guess (both of its solutions when the bundle
is planar -- the planar-pose ambiguity -- or SQPnP when it is not), then Levenberg-Marquardt over
all corners with the camera matrix and radial-tangential distortion; the solution with the lower
reprojection error wins. The 6x6 covariance is ``sigma^2 (J^T J)^-1`` from the reprojection
Jacobian, with ``sigma`` the pixel noise (the residual's own estimate, at least ``pixel_sigma``),
plus the effect of an error common to each tag's four corners (``tag_sigma``, per axis: a tag's
edges found a little out, in or shifted together, which the residual cannot show), mapped to the
convention of ``tag_pose.csv``: ``[dt (camera position, bundle frame), dphi
(camera-frame rotation error, R = R_hat Exp(dphi))]``. Its growth with distance comes from the
geometry itself -- the paper's named future work, a distance-dependent R.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vanav.geometry import rot_to_quat, so3_log
from vanav.models.tags import tag_corner_points
from vanav.vision.detect import Detection

__all__ = ["BundleLayout", "BundlePose", "estimate_bundle_pose", "tag_corners"]


def tag_corners(centre, size: float) -> np.ndarray:
    """The 4 corners (AprilTag order) of a tag centred at ``centre`` in the bundle frame."""
    return tag_corner_points(centre, size)


@dataclass(frozen=True)
class BundleLayout:
    """The bundle: tag side ``size_m``, ``centres`` (id -> 3-vector, bundle frame) and the
    ``rotations`` of tags turned in the bundle frame (id -> ``R_tag^bundle``; absent: identity)."""

    size_m: float
    centres: dict
    rotations: dict = None

    @classmethod
    def from_config(cls, tags, bundle: int = 0) -> "BundleLayout":
        """The layout of the suite's bundle number ``bundle`` (``[tags]``'s ``bundles`` order)."""
        b = tags.bundles[bundle]
        rot = {int(k): b.tag_rotation(int(k)) for k in b.orientation}
        return cls(float(tags.size_m), {int(k): np.asarray(v, dtype=float) for k, v in b.layout.items()}, rot)

    @property
    def ids(self) -> set:
        return set(self.centres)

    def rotation(self, tag_id: int) -> np.ndarray:
        return (self.rotations or {}).get(tag_id, np.eye(3))

    def object_points(self, tag_id: int, size: float | None = None) -> np.ndarray:
        """The 4 corners (AprilTag order) of tag ``tag_id`` in the bundle frame (``size``: of
        another square about its centre, e.g. with the white margin)."""
        local = tag_corners(np.zeros(3), self.size_m if size is None else size)
        return self.centres[tag_id][None, :] + local @ self.rotation(tag_id).T

    @property
    def planar(self) -> bool:
        c = np.array(list(self.centres.values()))
        turned = any(not np.allclose(self.rotation(i)[:, 2], [0.0, 0.0, 1.0]) for i in self.centres)
        return bool(np.ptp(c[:, 2]) < 1e-9) and not turned


@dataclass(frozen=True)
class BundlePose:
    """``T_cam^tag``: camera position ``t`` and orientation ``R`` in the bundle frame."""

    t: np.ndarray
    R: np.ndarray
    cov: np.ndarray
    ids: tuple
    rms_px: float
    sigma_px: float

    @property
    def n_tags(self) -> int:
        return len(self.ids)

    @property
    def q(self) -> np.ndarray:
        return rot_to_quat(self.R)

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(self.t))


def _project(obj, rvec, tvec, K, dist):
    pts, J = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return pts.reshape(-1, 2), J[:, :6]


def _camera_in_bundle(rvec, tvec):
    Rtc = cv2.Rodrigues(rvec)[0]  # bundle -> camera
    return -Rtc.T @ tvec.ravel(), Rtc.T


def estimate_bundle_pose(detections: list[Detection], layout: BundleLayout, K, dist=None,
                         pixel_sigma: float = 0.3, tag_sigma: float = 0.0, outlier_px: float = 3.0) -> BundlePose | None:
    """The bundle pose from the detections of the bundle's tags (others are ignored); ``None``
    without any. Robust to one bad tag (a misread ID, a corner on a reflection, a mis-surveyed
    tag): with three or more tags and a reprojection RMS above ``outlier_px``, each tag is left
    out in turn, and the best of those poses replaces the full one if it fits four times better."""
    dets = [d for d in detections if d.id in layout.centres]
    if not dets:
        return None
    pose = _solve(dets, layout, K, dist, pixel_sigma, tag_sigma)
    if pose is None or len(dets) < 3 or pose.rms_px <= outlier_px:
        return pose
    # leave one tag out: a bad tag shows as a solution that fits the others far better
    best = None
    for i in range(len(dets)):
        p = _solve(dets[:i] + dets[i + 1:], layout, K, dist, pixel_sigma, tag_sigma)
        if p is not None and (best is None or p.rms_px < best.rms_px):
            best = p
    return best if best is not None and best.rms_px < 0.25 * pose.rms_px else pose


def _solve(dets, layout, K, dist, pixel_sigma, tag_sigma) -> BundlePose | None:
    obj = np.concatenate([layout.object_points(d.id) for d in dets]).astype(np.float64)
    img = np.concatenate([d.corners for d in dets]).astype(np.float64)
    K = np.asarray(K, dtype=np.float64)
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    cands = []
    if len(dets) == 1:
        c0, R0 = layout.centres[dets[0].id], layout.rotation(dets[0].id)
        local = tag_corners(np.zeros(3), layout.size_m)
        ok, rvecs, tvecs, _ = cv2.solvePnPGeneric(local, img, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        for r, t in zip(rvecs, tvecs) if ok else []:
            R = cv2.Rodrigues(r)[0] @ R0.T  # the tag's pose -> the bundle origin's
            cands.append((cv2.Rodrigues(R)[0], (t.ravel() - R @ c0).reshape(3, 1)))
    elif layout.planar:
        ok, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
        cands += list(zip(rvecs, tvecs)) if ok else []
    else:
        ok, r, t = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            cands.append((r, t))
    best = None
    sols = []
    for r, t in cands:
        r, t = cv2.solvePnPRefineLM(obj, img, K, dist, r.copy(), t.copy(),
                                    criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-10))
        proj, _ = _project(obj, r, t, K, dist)
        ssr = float(np.sum((proj - img) ** 2))
        R = cv2.Rodrigues(r)[0]
        in_front = np.all((obj @ R.T + t.ravel())[:, 2] > 0)
        if in_front:
            sols.append((ssr, r, t))
        if in_front and (best is None or ssr < best[0]):
            best = (ssr, r, t)
    if best is None:
        return None
    ssr, rvec, tvec = best
    n = img.shape[0]
    proj, J = _project(obj, rvec, tvec, K, dist)
    dof = 2 * n - 6
    sigma = max(pixel_sigma, math.sqrt(ssr / dof)) if dof > 0 else pixel_sigma
    try:
        JtJ_inv = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return None
    C_rt = sigma**2 * JtJ_inv
    if tag_sigma > 0.0:
        # an error common to the four corners of one tag (x and y apart): a tag's edges found a
        # little out or in, or shifted, all together -- invisible in the residual, which the pose
        # absorbs; the least-squares estimate's covariance is then the sandwich (J'J)^-1 J'S J (J'J)^-1
        Jx, Jy = J[0::2], J[1::2]
        M = np.zeros((6, 6))
        for i in range(len(dets)):
            for Jc in (Jx, Jy):
                s = Jc[4 * i:4 * i + 4].sum(axis=0)
                M += np.outer(s, s)
        C_rt = C_rt + tag_sigma**2 * JtJ_inv @ M @ JtJ_inv
    t_ct, R_ct = _camera_in_bundle(rvec, tvec)
    G = np.empty((6, 6))  # d[dt, dphi] / d[rvec, tvec], central differences
    eps = 1e-7
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        tp, Rp = _camera_in_bundle(rvec + d[:3, None], tvec + d[3:, None])
        tm, Rm = _camera_in_bundle(rvec - d[:3, None], tvec - d[3:, None])
        G[0:3, j] = (tp - tm) / (2 * eps)
        G[3:6, j] = (so3_log(R_ct.T @ Rp) - so3_log(R_ct.T @ Rm)) / (2 * eps)
    cov = G @ C_rt @ G.T
    # the planar-pose ambiguity: a second solution that fits nearly as well is a second mode of
    # the pose's distribution; the covariance then covers it, weighted by its likelihood ratio
    for ssr2, r2, t2 in sols:
        if ssr2 <= ssr or np.allclose(r2, rvec) and np.allclose(t2, tvec):
            continue
        w = math.exp(-0.5 * (ssr2 - ssr) / sigma**2)
        if w < 1e-6:
            continue
        t_2, R_2 = _camera_in_bundle(r2, t2)
        d = np.concatenate([t_2 - t_ct, so3_log(R_ct.T @ R_2)])
        cov = cov + (w / (1.0 + w)) * np.outer(d, d)
    rms = math.sqrt(ssr / n)
    return BundlePose(t_ct, R_ct, 0.5 * (cov + cov.T), tuple(d.id for d in dets), rms, sigma)

