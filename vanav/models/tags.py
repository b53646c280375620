"""The camera tag-bundle model: the chain of eq. (1) and Algorithm 1's acceptance test.

Transforms are written ``T_a^b`` = pose of frame a in frame b, mapping a-coordinates into
b-coordinates (``x_b = R_a^b x_a + t_a^b``). Frames:

* ``n``: NED, origin at the centre of the reference tag (or the site origin);
* ``tag``: a bundle frame of the fiducial front end (x right, y down, z into the wall,
  as seen from the water), origin at the bundle's reference point;
* ``cam``: the optical frame (x right, y down, z along the optical axis);
* ``b``: the body frame (FRD).

Eq. (1): ``T_b^n = T_tag^n T_cam^tag T_b^cam`` with ``T_tag^n = [R_z(-psi_off) R_x(pi/2), p_tag^n]``
(the paper's single bundle has ``p_tag^n = 0``). The front end measures ``T_cam^tag``
(``tag_pose.csv``); ``T_b^cam`` comes from the suite. A harbor with several tag regions has one
:class:`TagBundleModel` per ``[[tags.bundle]]``, each with its own ``T_tag^n``, gathered in a
:class:`TagSite` (one model per bundle and camera: ``T_b^cam`` is each camera's); a bundle pose
names its bundle and camera by their indices in the suite.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from vanav.geometry import quat_to_rot, rot_to_euler, rot_x, rot_z, skew, yaw_jacobian
from vanav.models.aids import HeadingAid, PositionAid
from vanav.suite import CameraConfig, TagsConfig

__all__ = ["TagBundleModel", "TagSite", "TagPose", "TagCornerModel", "tag_corner_points", "CORNER_REJECT_REASONS", "bundle_column", "camera_column", "fixed_rows", "R_OPTICAL_FROM_FORWARD", "TAG_REJECT_REASONS"]

#: ``x_cam = P x_fwd``: a forward-looking (FRD-like) mount frame -> the optical frame.
R_OPTICAL_FROM_FORWARD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])

TAG_REJECT_REASONS = ("too_few_tags", "too_far", "unknown_bundle", "unknown_camera")


def _yaw_variance(R_bn: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Variance of the yaw of ``R_bn`` from the ``[dp_n, dtheta]`` covariance (one or a stack)."""
    J = yaw_jacobian(R_bn)
    return np.einsum("...i,...ij,...j->...", J, cov[..., 3:, 3:], J)


@dataclass(frozen=True)
class TagPose:
    """A body pose in NED derived from one bundle pose, with its covariance.

    ``cov`` is 6x6 over ``[dp_n, dtheta]`` (NED position, body-frame attitude error),
    propagated from the front end's covariance of ``T_cam^tag``.
    """

    p_n: np.ndarray
    R_bn: np.ndarray
    cov: np.ndarray

    @property
    def yaw(self) -> float:
        return float(rot_to_euler(self.R_bn)[2])

    def yaw_variance(self) -> float:
        return float(_yaw_variance(self.R_bn, self.cov))


@dataclass(frozen=True)
class TagBundleModel:
    """The dockside tag bundle as seen from the body-fixed camera."""

    psi_off: float = math.radians(228.5)
    t_b_cam: np.ndarray = field(default_factory=lambda: np.array([0.06, 0.3115, 0.033]))
    R_b_cam: np.ndarray = field(default_factory=lambda: R_OPTICAL_FROM_FORWARD.copy())
    d_thres: float = 20.0
    min_tags: int = 2
    layout: dict = field(default_factory=lambda: {0: (0.0, 0.0, 0.0), 1: (1.0, 0.0, 0.0), 2: (2.0, 0.0, 0.0)})
    sigma_pos_m: float = 0.1
    sigma_yaw_rad: float = math.radians(1.0)
    size_m: float = 0.412
    p_tag_n: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the bundle frame's origin in NED
    name: str = "bundle"

    @classmethod
    def from_config(cls, tags: TagsConfig, camera: CameraConfig | None = None, bundle: int = 0) -> "TagBundleModel":
        """The model of the suite's bundle number ``bundle`` (in ``[[tags.bundle]]`` order; the
        one bundle of ``[tags] layout`` is number 0)."""
        camera = camera or CameraConfig()
        R_mount = camera.R_mount_to_body
        region = tags.bundles[bundle]
        return cls(
            psi_off=region.psi_off_rad,
            t_b_cam=np.asarray(camera.t_b_cam_m, dtype=float),
            R_b_cam=R_OPTICAL_FROM_FORWARD @ R_mount.T,
            d_thres=tags.d_thres_m,
            min_tags=tags.min_tags,
            layout=dict(region.layout),
            sigma_pos_m=tags.sigma_pos_m,
            sigma_yaw_rad=tags.sigma_yaw_rad,
            size_m=tags.size_m,
            p_tag_n=np.asarray(region.origin_n_m, dtype=float),
            name=region.name,
        )

    def tag_positions_n(self) -> dict[int, np.ndarray]:
        """Each tag centre's NED position (id -> 3-vector)."""
        return {i: self.R_tag_n @ np.asarray(c, dtype=float) + self.p_tag_n for i, c in sorted(self.layout.items())}

    # --- eq. (1) -------------------------------------------------------------------------
    @functools.cached_property
    def R_tag_n(self) -> np.ndarray:
        """Rotation of ``T_tag^n``: ``R_z(-psi_off) R_x(pi/2)`` (computed once per model)."""
        R = rot_z(-self.psi_off) @ rot_x(math.pi / 2.0)
        R.setflags(write=False)
        return R

    @property
    def facing_yaw(self) -> float:
        """Heading [rad] of a vehicle whose forward camera looks straight at the tags (along tag z)."""
        z_n = self.R_tag_n @ np.array([0.0, 0.0, 1.0])
        return math.atan2(z_n[1], z_n[0])

    def body_pose(self, R_cam_tag: np.ndarray, t_cam_tag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T_b^n = T_tag^n T_cam^tag T_b^cam`` -> ``(p_n, R_b^n)``, for one pose or a stack
        (``R_cam_tag`` ``(..., 3, 3)``, ``t_cam_tag`` ``(..., 3)``)."""
        R_tn = self.R_tag_n
        R_cam_tag = np.asarray(R_cam_tag, dtype=float)
        R_bn = R_tn @ R_cam_tag @ self.R_b_cam
        t_tag = (R_cam_tag @ self.t_b_cam + np.asarray(t_cam_tag, dtype=float))[..., None]
        return (R_tn @ t_tag)[..., 0] + self.p_tag_n, R_bn

    def camera_pose(self, p_n: np.ndarray, R_bn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse chain, ``T_cam^tag = (T_tag^n)^-1 T_b^n (T_b^cam)^-1`` -> ``(R_cam^tag, t_cam^tag)``."""
        R_nt = self.R_tag_n.T
        R_ct = R_nt @ R_bn @ self.R_b_cam.T
        t_ct = R_nt @ (np.asarray(p_n, dtype=float) - self.p_tag_n) - R_ct @ self.t_b_cam
        return R_ct, t_ct

    def body_pose_covariance(self, R_cam_tag: np.ndarray, cov_cam_tag: np.ndarray) -> np.ndarray:
        """Propagate a 6x6 covariance of ``T_cam^tag`` to ``[dp_n, dtheta]`` of the body (one pose
        or a stack).

        Front-end convention: ``[dt (tag frame), dphi]`` with ``R = R_hat Exp(dphi)`` (camera
        frame). Then ``dp_n = R_tag^n dt - R_tag^n R_cam^tag S(t_b^cam) dphi`` and
        ``dtheta = (R_b^cam)^T dphi``.
        """
        R_tn = self.R_tag_n
        R_cam_tag = np.asarray(R_cam_tag, dtype=float)
        J = np.zeros(R_cam_tag.shape[:-2] + (6, 6))
        J[..., :3, :3] = R_tn
        J[..., :3, 3:] = -R_tn @ R_cam_tag @ skew(self.t_b_cam)
        J[..., 3:, 3:] = self.R_b_cam.T
        return J @ np.asarray(cov_cam_tag, dtype=float) @ np.swapaxes(J, -1, -2)

    # --- Algorithm 1 ----------------------------------------------------------------------
    def known_ids(self, ids) -> list[int]:
        """The detected IDs that are in the lookup table (the others are ignored)."""
        return [int(i) for i in ids if int(i) in self.layout]

    @staticmethod
    def horizontal_distance(t_cam_tag: np.ndarray) -> float:
        """``sqrt(x^2 + z^2)`` of the camera-tag translation (x right, z out of the wall)."""
        t = np.asarray(t_cam_tag, dtype=float)
        return float(math.hypot(t[0], t[2]))

    def reject_reason(self, t_cam_tag: np.ndarray, n_tags: int) -> str | None:
        """Algorithm 1: ``None`` if the bundle pose is accepted, else why not."""
        if n_tags < self.min_tags:
            return "too_few_tags"
        if not self.horizontal_distance(t_cam_tag) < self.d_thres:
            return "too_far"
        return None

    # --- aids -----------------------------------------------------------------------------
    def tag_pose(self, R_cam_tag: np.ndarray, t_cam_tag: np.ndarray, cov_cam_tag: np.ndarray | None = None) -> TagPose:
        """Body pose and its covariance; without a front-end covariance the suite's sigmas are used."""
        p_n, R_bn = self.body_pose(R_cam_tag, t_cam_tag)
        if cov_cam_tag is None:
            cov = np.diag([self.sigma_pos_m**2] * 3 + [self.sigma_yaw_rad**2] * 3)
        else:
            cov = self.body_pose_covariance(R_cam_tag, np.asarray(cov_cam_tag, dtype=float))
        return TagPose(p_n, R_bn, cov)

    def aids(self, R_cam_tag, t_cam_tag, cov_cam_tag=None, use_front_end_cov: bool = False, gradient: str = "exact"):
        """Position and heading aids of the paper (Section 2.4.1, eq. (28)).

        With ``use_front_end_cov`` the position block and the yaw variance come from the
        propagated front-end covariance (distance-dependent); otherwise from
        ``sigma_pos_m`` / ``sigma_yaw_deg`` of the suite, as the paper does.
        """
        cov = None if cov_cam_tag is None else np.asarray(cov_cam_tag, dtype=float)[None]
        return self.aids_many(np.asarray(R_cam_tag, dtype=float)[None], np.asarray(t_cam_tag, dtype=float)[None],
                              cov, use_front_end_cov, gradient)[0]

    def aids_many(self, R_cam_tag, t_cam_tag, cov_cam_tag=None, use_front_end_cov: bool = False,
                  gradient: str = "exact") -> list[list]:
        """:meth:`aids` of a stack of bundle poses (``(n, 3, 3)``, ``(n, 3)``, ``(n, 6, 6)`` or
        None), the chain evaluated for all of them at once: ``[[position, heading], ...]``."""
        p_n, R_bn = self.body_pose(R_cam_tag, t_cam_tag)
        yaw = rot_to_euler(R_bn)[:, 2]
        n = p_n.shape[0]
        if use_front_end_cov and cov_cam_tag is not None:
            cov = self.body_pose_covariance(R_cam_tag, cov_cam_tag)
            pos_var, yaw_var = cov[:, :3, :3], _yaw_variance(R_bn, cov)
        else:
            pos_var = np.full(n, self.sigma_pos_m**2)
            yaw_var = np.full(n, self.sigma_yaw_rad**2)
        return [[PositionAid(p_n[i], pos_var[i], name="tag_position"),
                 HeadingAid(float(yaw[i]), float(yaw_var[i]), gradient=gradient, name="tag_heading")]
                for i in range(n)]


@dataclass(frozen=True)
class TagSite:
    """Every tag region of a suite, as each camera sees it: one :class:`TagBundleModel` per
    bundle and camera (``by_camera[c][b]``), in the suite's orders. ``tag_pose.csv``'s ``bundle``
    and ``camera`` columns index them (absent: 0). Algorithm 1 applies to each bundle on its own."""

    by_camera: tuple

    @classmethod
    def from_config(cls, tags: TagsConfig, camera: CameraConfig | None = None, cameras=None) -> "TagSite":
        cams = tuple(cameras) if cameras else (camera,)
        return cls(tuple(tuple(TagBundleModel.from_config(tags, c, i) for i in range(len(tags.bundles))) for c in cams))

    @classmethod
    def from_suite(cls, suite) -> "TagSite":
        """Every bundle of ``suite.tags`` through every camera of the suite."""
        return cls.from_config(suite.tags, suite.camera, suite.cameras)

    @property
    def bundles(self) -> tuple:
        """The bundles as the first camera sees them."""
        return self.by_camera[0]

    def __len__(self) -> int:
        return len(self.bundles)

    def __getitem__(self, index: int) -> TagBundleModel:
        return self.bundles[index]

    @property
    def n_cameras(self) -> int:
        return len(self.by_camera)

    def bundle(self, index, camera=0) -> TagBundleModel | None:
        """Bundle number ``index`` seen by camera number ``camera``; ``None`` if there is none."""
        b, c = int(index), int(camera)
        if not (b == index and c == camera and 0 <= c < len(self.by_camera) and 0 <= b < len(self.by_camera[c])):
            return None
        return self.by_camera[c][b]

    def reject_reason(self, t_cam_tag: np.ndarray, n_tags: int, bundle: int = 0, camera: int = 0) -> str | None:
        """Algorithm 1 for a pose of bundle number ``bundle`` from camera number ``camera``;
        ``"unknown_bundle"`` / ``"unknown_camera"`` when the suite has no such bundle or camera."""
        if not (int(camera) == camera and 0 <= camera < self.n_cameras):
            return "unknown_camera"
        model = self.bundle(bundle, camera)
        if model is None:
            return "unknown_bundle"
        return model.reject_reason(t_cam_tag, n_tags)

    def tag_points_n(self) -> np.ndarray:
        """Every tag centre of every bundle in NED, ``(n, 3)``."""
        return np.array([p for b in self.bundles for p in b.tag_positions_n().values()]).reshape(-1, 3)

    def accepted(self, tp) -> np.ndarray:
        """Algorithm 1's verdict on each row of a ``tag_pose`` table (True: accepted)."""
        return np.array([self.reject_reason(r[1:4], int(r[8]), b, c) is None
                         for r, b, c in zip(tp.data, bundle_column(tp), camera_column(tp))], dtype=bool)

    def body_positions(self, tp) -> np.ndarray:
        """The body position in NED of each row of a ``tag_pose`` table, ``(n, 3)`` (NaN for a row of
        a bundle or camera the suite does not have)."""
        out = np.full((len(tp), 3), np.nan)
        key = np.column_stack([bundle_column(tp), camera_column(tp)])
        q = tp[["qw", "qx", "qy", "qz"]]
        R_ct = quat_to_rot(q / np.linalg.norm(q, axis=1)[:, None])
        for b, c in np.unique(key, axis=0) if len(tp) else ():
            model = self.bundle(b, c)
            if model is not None:
                m = (key[:, 0] == b) & (key[:, 1] == c)
                out[m] = model.body_pose(R_ct[m], tp[["x", "y", "z"]][m])[0]
        return out


def bundle_column(tp) -> np.ndarray:
    """The bundle number of each row of a ``tag_pose`` table (0 without a ``bundle`` column)."""
    return tp["bundle"].astype(np.int64) if "bundle" in tp else np.zeros(len(tp), dtype=np.int64)


def camera_column(tp) -> np.ndarray:
    """The camera number of each row of a ``tag_pose`` table (0 without a ``camera`` column)."""
    return tp["camera"].astype(np.int64) if "camera" in tp else np.zeros(len(tp), dtype=np.int64)


def fixed_rows(tp) -> np.ndarray:
    """The rows of a ``tag_pose`` table in one fixed layout, whatever its optional columns:
    ``t, x, y, z, qw, qx, qy, qz, n_tags``, the 21 covariance cells (zeros: none given), ``bundle``,
    ``camera`` (the live system's rows)."""
    n = len(tp)
    cov = tp.data[:, 9:30] if "cov_x_x" in tp else np.zeros((n, 21))
    return np.column_stack([tp.data[:, :9], cov, bundle_column(tp), camera_column(tp)]).reshape(n, 32)


#: why a detected tag's corners are not used (``tag_detections``)
CORNER_REJECT_REASONS = ("unknown_tag", "unknown_camera", "off_image", "bad_quad")


def off_image(uv: np.ndarray, wh: np.ndarray) -> np.ndarray:
    """Per tag (``uv``: n x 4 x 2 corners, ``wh``: n x 2 image sizes): a corner more than 2 px
    outside its camera's image."""
    u, v = uv[..., 0], uv[..., 1]
    w, h = wh[:, :1], wh[:, 1:]
    return np.any((u < -2.0) | (u > w + 2.0) | (v < -2.0) | (v > h + 2.0), axis=1)


def bad_quad(uv: np.ndarray) -> np.ndarray:
    """Per tag (``uv``: n x 4 x 2): four corners that are not a convex quadrilateral of a pixel or
    more wound as a tag seen from its front is (the corners in the wrong order, mirrored, or
    collapsed). AprilTag's order runs counter-clockwise on screen (y down): negative area, every
    turn negative."""
    nxt = np.roll(uv, -1, axis=1)
    e = nxt - uv
    e1 = np.roll(e, -1, axis=1)
    turn = e[..., 0] * e1[..., 1] - e[..., 1] * e1[..., 0]
    area = 0.5 * np.sum(uv[..., 0] * nxt[..., 1] - nxt[..., 0] * uv[..., 1], axis=1)
    return ~((area <= -1.0) & np.all(turn < 0.0, axis=1))


@dataclass(frozen=True)
class TagCornerModel:
    """Each detected tag's four corners as a measurement: the known corner points in NED (from
    the bundle layout, with each tag's orientation in it) seen through camera ``c``'s model and
    extrinsics (``T_b^cam``), with the front end's corner noise.

    ``points``: tag id -> its 4 corners in NED (4x3, AprilTag's order, see
    :func:`tag_corner_points`); ``cameras``: one packed camera per suite camera
    (:data:`vanav.models.kernels.CAM_PARAMS`: intrinsics, distortion, ``R_b^cam``, ``t_b^cam``);
    ``pixel_sigma`` the independent noise of one corner coordinate (``[camera] corner_sigma_px``)
    and ``tag_sigma`` the error common to a tag's four corners, per axis (``tag_sigma_px``), both
    in pixels: the 8x8 covariance of one tag is ``pixel_sigma^2 I + tag_sigma^2 (1 1^T (x) I_2)``.
    """

    points: dict
    cameras: np.ndarray
    pixel_sigma: np.ndarray  # per camera
    tag_sigma: np.ndarray  # per camera
    image_size: np.ndarray  # per camera: width, height [px] (inf: not given)

    @classmethod
    def from_suite(cls, suite) -> "TagCornerModel":
        tags = suite.tags
        site = TagSite.from_suite(suite)
        points = {}
        for b, region in enumerate(tags.bundles):
            model = site.by_camera[0][b]
            for tag_id, centre in region.layout.items():
                local = tag_corner_points(centre, tags.size_m, region.tag_rotation(int(tag_id)))
                points[int(tag_id)] = local @ model.R_tag_n.T + model.p_tag_n
        cams = suite.cameras or (CameraConfig(),)
        packed = np.zeros((len(cams), 21))
        for c, cam in enumerate(cams):
            chain = site.by_camera[c][0]  # the camera's T_b^cam as eq. (1) has it
            packed[c, 0:4] = (cam.fx, cam.fy, cam.cx, cam.cy)
            packed[c, 4:9] = np.asarray(cam.distortion, dtype=float)
            packed[c, 9:18] = chain.R_b_cam.ravel()
            packed[c, 18:21] = chain.t_b_cam
        size = np.array([c.image_size if c.image_size is not None else (np.inf, np.inf) for c in cams],
                        dtype=float).reshape(-1, 2)
        return cls(points, packed, np.array([c.corner_sigma_px for c in cams]), np.array([c.tag_sigma_px for c in cams]),
                   size)

    def reject_reasons(self, ids: np.ndarray, cameras: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Per detected tag (``ids``, ``cameras``; ``uv``: n x 4 x 2 corners), why its corners are
        not used, ``""`` when they are: the first of :data:`CORNER_REJECT_REASONS` that applies in
        the order camera, tag, image, quadrilateral -- a camera the suite lacks, a tag of no bundle,
        a corner more than 2 px outside its camera's image (``image_size``; unknown: no test), four
        corners that are no tag's as AprilTag orders them (see :func:`bad_quad`)."""
        ids, cameras = np.asarray(ids, dtype=np.int64), np.asarray(cameras, dtype=np.int64)
        n_cam = self.cameras.shape[0]
        why = np.full(ids.size, "", dtype=object)
        known_cam = (cameras >= 0) & (cameras < n_cam)
        why[~known_cam] = "unknown_camera"
        known_tag = np.isin(ids, np.fromiter(self.points, dtype=np.int64, count=len(self.points)))
        why[(why == "") & ~known_tag] = "unknown_tag"
        wh = self.image_size[np.where(known_cam, cameras, 0)] if n_cam else np.full((ids.size, 2), np.inf)
        why[(why == "") & off_image(uv, wh)] = "off_image"
        why[(why == "") & bad_quad(uv)] = "bad_quad"
        return why

    def covariance(self, camera: int) -> np.ndarray:
        """The 8x8 covariance of one tag's corners ``[u0, v0, ..., u3, v3]`` from camera ``camera``."""
        s, t = float(self.pixel_sigma[camera]), float(self.tag_sigma[camera])
        return s * s * np.eye(8) + t * t * np.kron(np.ones((4, 4)), np.eye(2))

    def predict(self, x: np.ndarray, tag_id: int, camera: int = 0) -> np.ndarray | None:
        """The corners (4x2 pixels) of tag ``tag_id`` seen from the state 16-vector ``x``; None
        when a corner is behind the camera."""
        from vanav.models.kernels import corner_rows_into

        h, H, d = np.zeros(8), np.zeros((8, 15)), np.zeros((8, 3))
        ok = corner_rows_into(np.asarray(x, dtype=float), self.points[int(tag_id)], self.cameras[camera], h, H, d,
                              np.zeros((4, 3)))
        return h.reshape(4, 2) if ok else None


def tag_corner_points(centre, size: float, R_tag_bundle: np.ndarray | None = None) -> np.ndarray:
    """The 4 corners (4x3) of a tag of side ``size`` centred at ``centre`` in its bundle's frame,
    turned by ``R_tag_bundle`` (None: not turned), in AprilTag's order: the tag's own
    ``(-s/2, +s/2), (+s/2, +s/2), (+s/2, -s/2), (-s/2, -s/2)`` in its x-y plane."""
    h = 0.5 * size
    local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    if R_tag_bundle is not None:
        local = local @ np.asarray(R_tag_bundle, dtype=float).T
    return np.asarray(centre, dtype=float)[None, :] + local
