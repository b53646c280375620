"""The sensor suite: ``suite.toml`` <-> typed configuration.

Configuration is data. Each TOML section maps onto one frozen dataclass; the key
names carry their unit (``_deg``, ``_m``, ``_s``, ``_m_s``). Loading checks types,
lengths and physical ranges and fails with one line naming the key. Unknown keys
are kept (``extra``) so that a suite written back is the suite that was read.

Also here: :func:`imu_noise_from_datasheet`, the one documented conversion from
IMU datasheet figures to the Kalibr/GTSAM noise densities.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import tomllib
import types
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from vanav.errors import DataWarning, InputError
from vanav.geometry import euler_to_quat, euler_to_rot
from vanav.io.atomic import atomic_write

__all__ = ["describe_suite", 
    "SiteConfig",
    "ImuConfig",
    "DvlConfig",
    "CameraConfig",
    "TagsConfig",
    "BundleConfig",
    "PositionConfig",
    "InitialStateConfig",
    "DatasetInfo",
    "TopicsConfig",
    "Suite",
    "load_suite",
    "save_suite",
    "imu_noise_from_datasheet",
    "default_suite",
]

Vec3 = tuple[float, float, float]


def _finite_nonneg(v: float) -> str | None:
    return None if v >= 0.0 else "must be >= 0"


def _positive(v: float) -> str | None:
    return None if v > 0.0 else "must be > 0"


def _within(lo: float, hi: float, positive: bool = False, unit: str = ""):
    """A check that a value lies in ``[lo, hi]`` (``(0, hi]`` with ``positive``): bounds beyond any
    sensor or mission, so that a typo (a missing minus, ``1e308``) is an error, not an overflow."""
    unit = f" {unit}" if unit else ""

    def check(v) -> str | None:
        values = v if isinstance(v, tuple) else (v,)
        for x in values:
            if positive and not x > 0.0:
                return "must be > 0"
            if not lo <= x <= hi:
                return f"must be in [{lo:g}, {hi:g}]{unit}"
        return None
    return check


_DENSITY = _within(0.0, 10.0)  # IMU noise densities and random walks: 10 is beyond any IMU
_ANGLES = _within(-360.0, 360.0, unit="degrees")


_ROTATIONS: dict = {}


def _rpy_to_rot(rpy_deg) -> np.ndarray:
    """The rotation of a ``rotation_rpy_deg`` key (ZYX, degrees): sensor frame -> body frame
    (read-only: one array per angle triple, as the live path asks for it with every measurement)."""
    key = tuple(float(a) for a in rpy_deg)
    R = _ROTATIONS.get(key)
    if R is None:
        R = euler_to_rot(*np.radians(key))
        R.setflags(write=False)
        if len(_ROTATIONS) < 1024:
            _ROTATIONS[key] = R
    return R


def _meta(check=None, length: int | None = None) -> dict:
    return {"check": check, "length": length}


@dataclass(frozen=True)
class SiteConfig:
    """``[site]``: where the mission is; the NED origin of ``gnss.csv``."""

    latitude_deg: float = 63.4396
    origin_lat_deg: float | None = field(default=None, metadata=_meta(lambda v: None if -90 <= v <= 90 else "must be in [-90, 90] degrees"))
    origin_lon_deg: float | None = field(default=None, metadata=_meta(lambda v: None if -180 <= v <= 360 else "must be in [-180, 360] degrees"))
    origin_alt_m: float | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if not -90.0 <= self.latitude_deg <= 90.0:
            raise InputError(f"[site] latitude_deg: {self.latitude_deg} is not a latitude in degrees (-90..90)")

    @property
    def latitude_rad(self) -> float:
        return math.radians(self.latitude_deg)

    def origin_rad(self) -> tuple[float, float, float]:
        """``(mu0, l0, h0)`` of the NED origin; the error names the missing key."""
        for k in ("origin_lat_deg", "origin_lon_deg", "origin_alt_m"):
            if getattr(self, k) is None:
                raise InputError(f"[site] {k}: needed to convert gnss.csv to NED, but not set")
        return math.radians(self.origin_lat_deg), math.radians(self.origin_lon_deg), float(self.origin_alt_m)


@dataclass(frozen=True)
class ImuConfig:
    """``[imu]``: IMU noise (Kalibr/GTSAM densities), bias time constants, frame, range."""

    rotation_rpy_deg: Vec3 = field(default=(0.0, 0.0, 0.0), metadata=_meta(_ANGLES, length=3))
    accel_noise_density: float = field(default=1.333e-4, metadata=_meta(_DENSITY))  # m/s^2/sqrt(Hz)
    gyro_noise_density: float = field(default=2.618e-5, metadata=_meta(_DENSITY))  # rad/s/sqrt(Hz)
    accel_random_walk: float = field(default=1.58e-6, metadata=_meta(_DENSITY))  # m/s^3/sqrt(Hz)
    gyro_random_walk: float = field(default=3.9e-7, metadata=_meta(_DENSITY))  # rad/s^2/sqrt(Hz)
    t_acc_s: float = field(default=1000.0, metadata=_meta(_within(1.0, 1e9, positive=True, unit="s")))
    t_gyro_s: float = field(default=1000.0, metadata=_meta(_within(1.0, 1e9, positive=True, unit="s")))
    rate_hz: float = field(default=250.0, metadata=_meta(_within(0.0, 1e5, positive=True, unit="Hz")))
    accel_range_m_s2: float = field(default=8.0 * 9.80665, metadata=_meta(_positive))  # ADIS16490: +-8 g
    gyro_range_deg_s: float = field(default=100.0, metadata=_meta(_positive))  # ADIS16490: +-100 deg/s
    gap_factor: float = field(default=5.0, metadata=_meta(_within(1.0, 1e6)))  # gap = dt > gap_factor / rate_hz
    frame_id: str = ""  # the frame rotation_rpy_deg is for: IMU messages from another frame are refused
    # a gap longer than this is not bridged: the estimate restarts after it (vanav.run)
    max_gap_s: float = field(default=1.0, metadata=_meta(_within(0.0, 86400.0, positive=True, unit="s")))
    extra: dict = field(default_factory=dict)

    def sensor_range(self) -> tuple[float, float]:
        """``(specific force [m/s^2], angular rate [rad/s])`` beyond which a sample is not a reading."""
        return float(self.accel_range_m_s2), math.radians(self.gyro_range_deg_s)

    @property
    def R_imu_to_body(self) -> np.ndarray:
        return _rpy_to_rot(self.rotation_rpy_deg)


@dataclass(frozen=True)
class DvlConfig:
    """``[dvl]``: lever arm (the DVL's position in the body frame), frame, noise, limits."""

    lever_arm_m: Vec3 = field(default=(0.0, 0.0, 0.0), metadata=_meta(_within(-100.0, 100.0, unit="m"), length=3))
    rotation_rpy_deg: Vec3 = field(default=(0.0, 0.0, 0.0), metadata=_meta(_ANGLES, length=3))  # DVL frame -> body
    sigma_m_s: float = field(default=0.01, metadata=_meta(_within(0.0, 10.0, positive=True, unit="m/s")))
    max_speed_m_s: float = field(default=3.75, metadata=_meta(_positive))  # Waterlinked A50
    min_altitude_m: float = field(default=0.05, metadata=_meta(_finite_nonneg))
    max_altitude_m: float = field(default=50.0, metadata=_meta(_positive))
    # residual calibration error after calibration (1-sigma): per-axis scale factor and mounting
    # misalignment; the factor graphs estimate both when they are given (0 = perfectly calibrated)
    scale_sigma: float = field(default=0.0, metadata=_meta(_within(0.0, 1.0)))
    misalignment_sigma_deg: float = field(default=0.0, metadata=_meta(_within(0.0, 180.0, unit="degrees")))
    # "report": a sample's own covariance (the A50 reports one) where the stream carries it; "fixed": sigma_m_s
    covariance: str = field(default="report", metadata=_meta(
        lambda v: None if v in ("report", "fixed") else "is not report or fixed"))
    # a ping some beams lost (valid false, per-beam columns): "beams" aids with each valid beam;
    # "drop" discards it (the paper's all-beam rule)
    partial_lock: str = field(default="beams", metadata=_meta(
        lambda v: None if v in ("beams", "drop") else "is not beams or drop"))
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if not self.min_altitude_m < self.max_altitude_m:
            raise InputError(f"[dvl] min_altitude_m = {self.min_altitude_m:g} is not below max_altitude_m = "
                             f"{self.max_altitude_m:g}: every sample would be rejected")

    @property
    def R_dvl_to_body(self) -> np.ndarray:
        return _rpy_to_rot(self.rotation_rpy_deg)


@dataclass(frozen=True)
class CameraConfig:
    """``[camera]``: the extrinsic ``T_b^cam`` of eq. (1) and the pinhole intrinsics.

    ``t_b_cam_m`` is the translation of ``T_b^cam`` (the body origin expressed in
    the camera frame). The camera frame is the optical one (x right, y down, z
    along the optical axis); with ``rotation_rpy_deg`` zero the optical axis is
    the body x axis (forward-looking camera), otherwise ``rotation_rpy_deg``
    rotates the camera's forward-looking mount frame into the body frame.

    Several cameras are ``[[camera]]`` entries, each with these keys and its own intrinsics
    (``fx``, ``fy``, ``cx``, ``cy`` required), extrinsics and rate; ``name`` tells them apart,
    ``image_topic`` / ``tag_pose_topic`` are the topics of the second and later cameras in a bag
    (empty: ``/<name>/image_rect_gray`` / ``/<name>/apriltag_bundle_pose``; its detections on
    ``/<name>/tag_detections``; the first camera's are ``[topics]``'). The first is
    :attr:`Suite.camera`.
    """

    name: str = "camera"
    image_topic: str = ""
    tag_pose_topic: str = ""
    t_b_cam_m: Vec3 = field(default=(0.06, 0.3115, 0.033), metadata=_meta(_within(-100.0, 100.0, unit="m"), length=3))
    rotation_rpy_deg: Vec3 = field(default=(0.0, 0.0, 0.0), metadata=_meta(_ANGLES, length=3))
    image_size: tuple[int, int] = field(default=(2208, 1242), metadata=_meta(
        lambda v: None if all(1 <= x <= 100_000 for x in v) else "must be 1 to 100000 pixels", length=2))
    fx: float = field(default=773.0, metadata=_meta(_positive))
    fy: float = field(default=773.0, metadata=_meta(_positive))
    cx: float = field(default=1104.0, metadata=_meta(_within(-1e5, 1e5, unit="px")))
    cy: float = field(default=621.0, metadata=_meta(_within(-1e5, 1e5, unit="px")))
    distortion: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0), metadata=_meta(length=5))
    rate_hz: float = field(default=15.0, metadata=_meta(_positive))
    pixel_sigma: float = field(default=0.2, metadata=_meta(_positive))  # corner noise floor [px] (vision front end)
    tag_sigma_px: float = field(default=0.3, metadata=_meta(_finite_nonneg))  # error common to a tag's 4 corners [px]
    # one corner coordinate's own noise in the graphs' corner factors [px] (the detector's scatter
    # on rendered frames: 0.19 px on 110-px tags, 0.3 px on 14-33 px ones)
    corner_sigma_px: float = field(default=0.3, metadata=_meta(_positive))
    extra: dict = field(default_factory=dict)

    @property
    def R_mount_to_body(self) -> np.ndarray:
        """The camera's forward-looking mount frame -> body."""
        return _rpy_to_rot(self.rotation_rpy_deg)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan2(0.5 * self.image_size[0], self.fx)

    @property
    def vfov_rad(self) -> float:
        return 2.0 * math.atan2(0.5 * self.image_size[1], self.fy)


def _default_layout() -> dict[int, Vec3]:
    # Three coplanar tags about 1 m apart; the leftmost (id 0) is the reference, at the origin.
    return {0: (0.0, 0.0, 0.0), 1: (1.0, 0.0, 0.0), 2: (2.0, 0.0, 0.0)}


@dataclass(frozen=True)
class BundleConfig:
    """One ``[[tags.bundle]]`` entry: a tag region (a dock) with its own pose in NED.

    ``layout`` maps tag id -> tag-centre position in this bundle's frame [m] (x right, y down,
    z into the wall, as seen from the water); ``origin_n_m`` is the NED position of the bundle
    frame's origin and ``psi_off_deg`` its wall's orientation, so that
    ``T_tag^n = [R_z(-psi_off) R_x(pi/2), origin_n_m]``. ``name`` identifies the bundle in bags
    (a bundle pose's ``frame_id``) and reports.
    """

    name: str
    layout: dict
    psi_off_deg: float = 228.5
    origin_n_m: Vec3 = (0.0, 0.0, 0.0)
    orientation: dict = field(default_factory=dict)  # id -> (roll, pitch, yaw) [deg] of a turned tag

    @property
    def psi_off_rad(self) -> float:
        return math.radians(self.psi_off_deg)

    def tag_rotation(self, tag_id: int) -> np.ndarray:
        """``R_tag_i^bundle``: the rotation of tag ``tag_id`` in the bundle frame (identity unless
        the layout gives its angles)."""
        return _rpy_to_rot(self.orientation.get(tag_id, (0.0, 0.0, 0.0)))


@dataclass(frozen=True)
class TagsConfig:
    """``[tags]``: the dockside bundle(s), Algorithm 1's thresholds and the tag-aid noise.

    ``layout`` maps tag id -> tag-centre position in the bundle (tag) frame [m]
    (x right, y down, z into the wall, as seen from the water); it is also the
    ID lookup table of Algorithm 1. In TOML: ``[tags.layout]`` with ``"0" = [0, 0, 0]``.
    Its bundle's frame has its origin at the NED origin and its wall at ``psi_off_deg``.

    Several tag regions are ``[[tags.bundle]]`` entries instead (:class:`BundleConfig`), each
    with its own layout and pose in NED; tag IDs are unique across them, and Algorithm 1 and the
    thresholds here apply to each bundle on its own. :attr:`bundles` gives the regions either way.
    """

    psi_off_deg: float = field(default=228.5, metadata=_meta(_ANGLES))
    d_thres_m: float = field(default=20.0, metadata=_meta(_within(0.0, 1e4, positive=True, unit="m")))
    min_tags: int = field(default=2, metadata=_meta(lambda v: None if v >= 1 else "must be >= 1"))
    sigma_pos_m: float = field(default=0.1, metadata=_meta(_within(0.0, 1e3, positive=True, unit="m")))
    sigma_yaw_deg: float = field(default=1.0, metadata=_meta(_within(0.0, 180.0, positive=True, unit="degrees")))
    family: str = "tag36h11"
    size_m: float = field(default=0.412, metadata=_meta(_positive))
    layout: dict = field(default_factory=_default_layout)
    #: id -> (roll, pitch, yaw) [deg] of tags turned in the bundle frame (the 6-number layout entries)
    orientation: dict = field(default_factory=dict)
    bundle: tuple = ()  # the [[tags.bundle]] entries (BundleConfig); empty: the one bundle of `layout`
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.bundle:  # the tags are the bundles'; `layout` is not a second source of them
            object.__setattr__(self, "layout", {})
        seen: dict[int, str] = {}
        names: set[str] = set()
        for b in self.bundle:
            if b.name in names:
                raise InputError(f"[[tags.bundle]] name {b.name!r}: two bundles have this name")
            names.add(b.name)
            for tag_id in b.layout:
                if tag_id in seen:
                    raise InputError(f"[[tags.bundle]] {b.name!r} layout: tag id {tag_id} is also in bundle "
                                     f"{seen[tag_id]!r} (tag IDs must be unique across the suite)")
                seen[tag_id] = b.name

    @property
    def psi_off_rad(self) -> float:
        return math.radians(self.psi_off_deg)

    @property
    def bundles(self) -> tuple[BundleConfig, ...]:
        """The tag regions: the ``[[tags.bundle]]`` entries, else the one bundle of ``layout``
        (named ``"bundle"``, origin at the NED origin, wall at ``psi_off_deg``)."""
        if self.bundle:
            return self.bundle
        return (BundleConfig("bundle", dict(self.layout), self.psi_off_deg, (0.0, 0.0, 0.0), dict(self.orientation)),)

    @property
    def all_ids(self) -> set[int]:
        """Every tag ID of the suite (of every bundle)."""
        return {i for b in self.bundles for i in b.layout}

    @property
    def sigma_yaw_rad(self) -> float:
        return math.radians(self.sigma_yaw_deg)


@dataclass(frozen=True)
class PositionConfig:
    """``[position]``: noise of ``gnss.csv`` / ``position.csv`` fixes without ``sigma_m``."""

    sigma_m: float = field(default=1.0, metadata=_meta(_within(0.0, 1e4, positive=True, unit="m")))
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class InitialStateConfig:
    """``[initial_state]``: the INS state at ``t_s`` and its 1-sigma (P0).

    A section with only ``sigma_*`` keys sets P0 and leaves the state to the next source
    (the first truth sample, else the first accepted tag pose).
    """

    t_s: float | None = None
    p_n_m: Vec3 | None = field(default=None, metadata=_meta(_within(-1e7, 1e7, unit="m"), length=3))
    v_n_m_s: Vec3 | None = field(default=None, metadata=_meta(_within(-100.0, 100.0, unit="m/s"), length=3))
    rpy_deg: Vec3 | None = field(default=None, metadata=_meta(_ANGLES, length=3))
    b_acc: Vec3 | None = field(default=None, metadata=_meta(_within(-10.0, 10.0, unit="m/s^2"), length=3))
    b_gyro: Vec3 | None = field(default=None, metadata=_meta(_within(-1.0, 1.0, unit="rad/s"), length=3))
    sigma_p_m: float = field(default=0.1, metadata=_meta(_within(0.0, 1e4, positive=True, unit="m")))
    sigma_v_m_s: float = field(default=0.1, metadata=_meta(_within(0.0, 100.0, positive=True, unit="m/s")))
    sigma_rpy_deg: Vec3 = field(default=(1.0, 1.0, 3.0), metadata=_meta(_within(0.0, 180.0, positive=True, unit="degrees"), length=3))
    sigma_b_acc: float = field(default=0.01, metadata=_meta(_within(0.0, 10.0, positive=True, unit="m/s^2")))
    sigma_b_gyro: float = field(default=0.001, metadata=_meta(_within(0.0, 1.0, positive=True, unit="rad/s")))
    extra: dict = field(default_factory=dict)

    @property
    def has_state(self) -> bool:
        """True when the section gives the state itself (else it only sets P0's sigmas)."""
        return any(getattr(self, k) is not None for k in ("p_n_m", "v_n_m_s", "rpy_deg"))

    def vector(self) -> np.ndarray:
        """The 16-vector ``[p, v, b_acc, q, b_gyro]`` (missing parts zero)."""
        z = (0.0, 0.0, 0.0)
        q = euler_to_quat(*np.radians(self.rpy_deg or z))
        return np.concatenate([self.p_n_m or z, self.v_n_m_s or z, self.b_acc or z, q, self.b_gyro or z])

    def sigmas(self) -> np.ndarray:
        """The 15 one-sigma values in the error-state order ``[dp, dv, db_acc, dtheta, db_gyro]``."""
        return np.concatenate(
            [
                np.full(3, self.sigma_p_m),
                np.full(3, self.sigma_v_m_s),
                np.full(3, self.sigma_b_acc),
                np.radians(self.sigma_rpy_deg),
                np.full(3, self.sigma_b_gyro),
            ]
        )


@dataclass(frozen=True)
class TopicsConfig:
    """``[topics]`` (vanav extension): where the bag reader finds each stream.

    Defaults are the topics of the authors' recorded system; each may be of any type the bag
    reader knows for its stream (``vanav.io.bagread.TOPIC_TYPES``). ``reference`` names an
    Odometry or pose topic that is the evaluation reference; ``frames`` the axes of ROS poses:
    ``"auto"`` (by frame name: ``*ned*`` / ``*frd*``, else REP-103/105 ENU and FLU), ``"ned"`` or
    ``"enu"``. ``tag_pose_convention`` says
    what the bundle-pose topic holds: ``"camera_in_bundle"`` (``T_cam^tag``, as tag_pose.csv) or
    ``"bundle_in_camera"`` (``T_tag^cam``, as apriltag_ros publishes detections).
    """

    imu: str = "/adis_imu"
    dvl: str = "/dvl/data"
    tag_pose: str = "/apriltag_bundle_pose"
    tag_detections: str = "/tag_detections"
    tag_corners: str = "/apriltag/detections"  # apriltag_msgs/AprilTagDetectionArray: each tag's corners
    rtk_nav: str = "/sbg/ekf_nav"
    rtk_euler: str = "/sbg/ekf_euler"
    gnss: str = "/gps/fix"
    images: str = "/zed2i/zed_node/left/image_rect_gray"  # sensor_msgs/Image or CompressedImage (vanav detect)
    tag_pose_convention: str = field(default="camera_in_bundle", metadata=_meta(
        lambda v: None if v in ("camera_in_bundle", "bundle_in_camera") else "is not camera_in_bundle or bundle_in_camera"))
    reference: str = ""  # nav_msgs/Odometry or a pose topic to evaluate against (instead of the RTK INS)
    frames: str = field(default="auto", metadata=_meta(
        lambda v: None if v in ("auto", "ned", "enu") else "is not auto, ned or enu"))
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class DatasetInfo:
    """``[dataset]`` (vanav extension): where the data came from and its clock.

    ``t0_ns`` is the original clock (int64 ns) of ``t = 0`` in the CSV files.
    """

    name: str = ""
    t0_ns: int = 0
    seed: int | None = None
    scenario: str = ""
    description: str = ""
    extra: dict = field(default_factory=dict)


_SECTIONS: dict[str, type] = {
    "dataset": DatasetInfo,
    "site": SiteConfig,
    "imu": ImuConfig,
    "dvl": DvlConfig,
    "camera": CameraConfig,
    "tags": TagsConfig,
    "position": PositionConfig,
    "initial_state": InitialStateConfig,
    "topics": TopicsConfig,
}

_UNIT_SUFFIXES = ("_deg", "_rad", "_m", "_cm", "_mm", "_s", "_ms", "_ns", "_m_s", "_hz", "_m_s2", "_deg_s", "_rad_s", "_g", "_ug", "_mg")


@dataclass(frozen=True)
class Suite:
    """The whole sensor suite. Optional sections are ``None`` when absent."""

    site: SiteConfig = field(default_factory=SiteConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    dvl: DvlConfig | None = None
    camera: CameraConfig | None = None
    tags: TagsConfig | None = None
    position: PositionConfig | None = None
    initial_state: InitialStateConfig | None = None
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    dataset: DatasetInfo = field(default_factory=DatasetInfo)
    extra: dict = field(default_factory=dict)  # unknown sections, kept for the round trip
    #: the second and later ``[[camera]]`` entries (the first is ``camera``)
    extra_cameras: tuple = ()
    #: the sections a suite file gave (the others are defaults); a suite made in Python gives all
    sections_given: frozenset = field(default=frozenset({"site", "imu", "dvl", "camera", "tags", "position",
                                                         "initial_state", "topics", "dataset"}), compare=False, repr=False)
    #: ``"section.key"`` of every value a suite file gave, and that file (for :func:`describe_suite`)
    keys_given: frozenset | None = field(default=None, compare=False, repr=False)
    source: str = field(default="", compare=False, repr=False)
    #: ``"section.key"`` -> where a value came from other than the file (e.g. a bag's messages)
    value_sources: dict = field(default_factory=dict, compare=False, repr=False)

    def replace(self, **changes) -> "Suite":
        return dataclasses.replace(self, **changes)

    @property
    def cameras(self) -> tuple:
        """Every camera: ``camera`` then ``extra_cameras`` (empty without ``[camera]``)."""
        return ((self.camera,) if self.camera is not None else ()) + tuple(self.extra_cameras)

    def camera_topics(self, index: int) -> tuple[str, str, str]:
        """``(image, tag-pose, tag-detections topic)`` of camera number ``index`` in a bag (the
        first camera's, or a suite's without ``[camera]``: ``[topics]``')."""
        if index == 0:
            return self.topics.images, self.topics.tag_pose, self.topics.tag_detections
        cam = self.cameras[index]
        return (cam.image_topic or f"/{cam.name}/image_rect_gray", cam.tag_pose_topic or f"/{cam.name}/apriltag_bundle_pose",
                f"/{cam.name}/tag_detections")

    def corner_topic(self, index: int) -> str:
        """The topic of camera number ``index``'s tag detections with corners
        (``apriltag_msgs/AprilTagDetectionArray``): ``[topics] tag_corners`` for the first,
        ``/<name>/apriltag/detections`` for the others."""
        if index == 0:
            return self.topics.tag_corners
        return f"/{self.cameras[index].name}/apriltag/detections"

    def to_dict(self) -> dict:
        """The TOML-ready dictionary (``None`` values left out)."""
        out: dict[str, Any] = {}
        for name in _SECTIONS:
            sec = getattr(self, name)
            if sec is None:
                continue
            out[name] = _section_to_dict(sec)
        if self.extra_cameras and "camera" in out:
            out["camera"] = [out["camera"]] + [_section_to_dict(c) for c in self.extra_cameras]
        out.update(self.extra)
        return out


def _section_to_dict(sec) -> dict:
    d: dict[str, Any] = {}
    for f in dataclasses.fields(sec):
        if f.name == "extra":
            continue
        v = getattr(sec, f.name)
        if v is None:
            continue
        if f.name == "layout":
            if getattr(sec, "bundle", ()):
                continue  # the layouts are the bundles'
            v = _layout_to_dict(v, sec.orientation)
        elif f.name == "orientation":
            continue  # in the layout's entries
        elif f.name == "bundle":
            if not v:
                continue
            v = [{"name": b.name, "psi_off_deg": float(b.psi_off_deg), "origin_n_m": [float(x) for x in b.origin_n_m],
                  "layout": _layout_to_dict(b.layout, b.orientation)} for b in v]
        elif isinstance(v, tuple):
            v = list(v)
        d[f.name] = v
    d.update(sec.extra)
    return d


def _layout_to_dict(layout: dict, orientation: dict | None = None) -> dict:
    orientation = orientation or {}
    return {str(k): [float(x) for x in (*xyz, *orientation.get(k, ()))] for k, xyz in sorted(layout.items())}


def _type_error(where: str, expected: str, value) -> InputError:
    return InputError(f"{where}: expected {expected}, got {value!r}")


def _convert(where: str, hint, value, meta: dict):
    """Check and convert one TOML value against a dataclass field's type hint."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(where, inner, value, meta)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _type_error(where, "a number", value)
        value = float(value)
        if not math.isfinite(value):
            raise InputError(f"{where}: must be finite, got {value!r}")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(where, "an integer", value)
    elif hint is str:
        if not isinstance(value, str):
            raise _type_error(where, "a string", value)
    elif origin is tuple:
        n = meta.get("length") or len(args)
        if not isinstance(value, list) or len(value) != n:
            raise _type_error(where, f"a list of {n} numbers", value)
        elem = args[0]
        value = tuple(_convert(f"{where}[{i}]", elem, x, {}) for i, x in enumerate(value))
    elif hint is dict:
        if not isinstance(value, dict):
            raise _type_error(where, "a table", value)
    check = meta.get("check")
    if check is not None:
        msg = check(value)
        if msg:
            raise InputError(f"{where}: {value!r} {msg}")
    return value


def _stem(key: str) -> str:
    for suf in sorted(_UNIT_SUFFIXES, key=len, reverse=True):
        if key.endswith(suf):
            return key[: -len(suf)]
    return key


def _parse_layout(where: str, value) -> tuple[dict[int, Vec3], dict[int, Vec3]]:
    """``(centres, orientations)``: each tag's ``[x, y, z]`` [m], or ``[x, y, z, roll_deg,
    pitch_deg, yaw_deg]`` for a tag turned in the bundle frame (ZYX angles of its rotation; a
    calibrated layout, ``vanav calibrate-tags``)."""
    if not isinstance(value, dict) or not value:
        raise _type_error(where, 'a table of tag id -> [x, y, z] in metres, e.g. "0" = [0, 0, 0]', value)
    out: dict[int, Vec3] = {}
    orient: dict[int, Vec3] = {}
    for k, xyz in value.items():
        try:
            tag_id = int(k)
        except ValueError:
            raise InputError(f"{where}: tag id {k!r} is not an integer") from None
        if tag_id < 0:
            raise InputError(f"{where}: tag id {tag_id} is negative")
        if tag_id in out:
            raise InputError(f'{where}: tag id {tag_id} appears twice (as "{tag_id}" and "{k}")')
        if isinstance(xyz, list) and len(xyz) == 6:
            out[tag_id] = _convert(f'{where}."{k}"', Vec3, xyz[:3], {"length": 3, "check": _within(-1e4, 1e4, unit="m")})
            orient[tag_id] = _convert(f'{where}."{k}" angles', Vec3, xyz[3:], {"length": 3, "check": _ANGLES})
            continue
        if isinstance(xyz, list) and len(xyz) not in (3, 6):
            raise _type_error(f'{where}."{k}"', "[x, y, z] or [x, y, z, roll_deg, pitch_deg, yaw_deg]", xyz)
        out[tag_id] = _convert(f'{where}."{k}"', Vec3, xyz, {"length": 3, "check": _within(-1e4, 1e4, unit="m")})
    return out, orient


_BUNDLE_KEYS = ("name", "layout", "psi_off_deg", "origin_n_m")


def _parse_bundles(where: str, value, tags_table: dict) -> tuple[BundleConfig, ...]:
    """The ``[[tags.bundle]]`` entries: each a name, a layout of at least two tags (Algorithm 1
    needs two in one frame), the wall's ``psi_off_deg`` (default: ``[tags] psi_off_deg``) and the
    origin's NED position."""
    if not isinstance(value, list) or not value or not all(isinstance(b, dict) for b in value):
        raise _type_error(where, "one or more [[tags.bundle]] tables", value)
    psi_default = tags_table.get("psi_off_deg", TagsConfig.__dataclass_fields__["psi_off_deg"].default)
    out = []
    for i, b in enumerate(value):
        here = f"{where} #{i + 1}"
        bad = sorted(set(b) - set(_BUNDLE_KEYS))
        if bad:
            raise InputError(f"{here}: unknown key {bad[0]!r}{_did_you_mean(bad[0], _BUNDLE_KEYS)}")
        for key in ("name", "layout"):
            if key not in b:
                raise InputError(f"{here}: no {key} (every bundle needs a name and a layout)")
        name = _convert(f"{here} name", str, b["name"], {})
        if not name.strip():
            raise InputError(f"{here} name: must not be empty")
        layout, orient = _parse_layout(f"{where} {name!r} layout", b["layout"])
        if len(layout) < 2:
            raise InputError(f"{where} {name!r} layout: {len(layout)} tag; a bundle needs at least two "
                             "(Algorithm 1 accepts a pose from two tags of one bundle)")
        psi = _convert(f"{here} psi_off_deg", float, b.get("psi_off_deg", psi_default), {"check": _ANGLES})
        origin = _convert(f"{here} origin_n_m", Vec3, b.get("origin_n_m", [0.0, 0.0, 0.0]),
                          {"length": 3, "check": _within(-1e7, 1e7, unit="m")})
        out.append(BundleConfig(name, layout, psi, origin, orient))
    return tuple(out)


def _build_section(cls, name: str, table: dict, source: str):
    if not isinstance(table, dict):
        raise _type_error(f"{source}: [{name}]", "a table", table)
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.name != "extra"}
    kwargs: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    for key, value in table.items():
        where = f"{source}: [{name}] {key}"
        if key in known:
            f = known[key]
            if key == "layout":
                kwargs[key], orient = _parse_layout(where, value)
                if orient:
                    kwargs["orientation"] = orient
            elif key == "bundle" and cls is TagsConfig:
                if "layout" in table:
                    raise InputError(f"{source}: [tags] layout: give the tags either in [tags.layout] (one bundle) "
                                     "or in [[tags.bundle]] entries, not both")
                kwargs[key] = _parse_bundles(f"{source}: [[tags.bundle]]", value, table)
            else:
                kwargs[key] = _convert(where, hints[key], value, dict(f.metadata))
            continue
        # A known quantity under another unit is a unit error, not an extension.
        stem = _stem(key)
        twins = [k for k in known if _stem(k) == stem and k != key and stem != k]
        if twins and stem != key:
            raise InputError(f"{where}: wrong unit; vanav reads this quantity as {twins[0]}")
        warnings.warn(f"{where}: unknown key, kept but not used{_did_you_mean(key, known)}", DataWarning, stacklevel=4)
        extra[key] = value
    try:
        return cls(**kwargs, extra=extra)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None


def _did_you_mean(key: str, known) -> str:
    near = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return f" (did you mean {near[0]}?)" if near else ""


def check_settings(section: str, obj, bounds: dict[str, tuple[float, float]], positive: tuple[str, ...] = ()) -> None:
    """Type and range checks of a backend's settings dataclass, where it is built: every number
    field must be a finite number of its type (not a string, not a bool), each of ``bounds`` in
    ``[lo, hi]`` and each of ``positive`` above zero -- a setting that makes no sense stops with
    one line naming ``[section] key`` instead of misbehaving later."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        hint = hints[f.name]
        where = f"[{section}] {f.name}"
        if hint is float or hint is int or (hint == (float | None) and v is not None):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (hint is int and not float(v).is_integer()):
                raise _type_error(where, "an integer" if hint is int else "a number", v)
            if not math.isfinite(v):
                raise InputError(f"{where}: must be finite, got {v!r}")
        elif hint is bool or hint == (bool | None):
            if v is not None and not isinstance(v, bool):
                raise _type_error(where, "true or false", v)
        elif hint is str and not isinstance(v, str):
            raise _type_error(where, "a string", v)
        if f.name in positive and not v > 0:
            raise InputError(f"{where}: {v!r} must be > 0")
        if f.name in bounds and v is not None:
            lo, hi = bounds[f.name]
            if not lo <= v <= hi:
                raise InputError(f"{where}: {v!r} must be in [{lo:g}, {hi:g}]")


def extension_table(suite: Suite, section: str, cls) -> dict:
    """The keyword arguments of a backend's settings dataclass ``cls`` from the suite's extension
    section (``[mekf]``, ``[graph]``): unknown keys are an error, ``aids`` becomes a tuple."""
    raw = suite.extra.get(section, {})
    if not isinstance(raw, dict):
        raise _type_error(f"suite [{section}]", "a table ([" + section + "] with key = value lines)", raw)
    table = dict(raw)
    names = [f.name for f in dataclasses.fields(cls)]
    bad = sorted(set(table) - set(names))
    if bad:
        raise InputError(f"suite [{section}]: unknown key(s) {', '.join(bad)}{_did_you_mean(bad[0], names)}")
    if "aids" in table:
        if not isinstance(table["aids"], list):
            raise _type_error(f"suite [{section}] aids", 'a list of stream names, e.g. ["dvl", "tags"]', table["aids"])
        table["aids"] = tuple(table["aids"])
    return table


_INTRINSICS = ("fx", "fy", "cx", "cy")


def _parse_cameras(entries: list, source: str) -> tuple:
    """The ``[[camera]]`` entries: each a camera of its own, with its intrinsics given and a name
    no other camera has."""
    if not entries or not all(isinstance(c, dict) for c in entries):
        raise _type_error(f"{source}: [[camera]]", "one or more [[camera]] tables", entries)
    cams, names = [], set()
    for i, table in enumerate(entries):
        missing = [k for k in _INTRINSICS if k not in table]
        label = f"[[camera]] #{i + 1}" + (f" {table['name']!r}" if isinstance(table.get("name"), str) else "")
        if missing:
            raise InputError(f"{source}: {label}: no {', '.join(missing)} (each camera needs its intrinsics "
                             "fx, fy, cx, cy)")
        if i == 0:
            for key in ("image_topic", "tag_pose_topic"):
                if table.get(key):
                    raise InputError(f"{source}: {label} {key}: the first camera's topics are [topics] "
                                     f"{'images' if key == 'image_topic' else 'tag_pose'}; set them there")
        cam = _build_section(CameraConfig, f"camera #{i + 1}", table, source)
        if not cam.name.strip() or "/" in cam.name:
            raise InputError(f"{source}: {label} name: {cam.name!r} is not a name (not empty, no '/')")
        if cam.name in names:
            raise InputError(f"{source}: {label} name: {cam.name!r} is the name of another camera")
        names.add(cam.name)
        cams.append(cam)
    return tuple(cams)


def _check_camera_topics(suite: "Suite", source: str) -> None:
    """Each camera's image and tag-pose topics its own (one topic read for two cameras would use
    every pose twice, through both cameras' extrinsics)."""
    seen: dict[str, str] = {}
    for c in range(len(suite.cameras)):
        image, pose, _ = suite.camera_topics(c)
        for key, topic in (("image_topic", image), ("tag_pose_topic", pose)):
            where = f"[[camera]] #{c + 1} {key}"
            if topic in seen:
                raise InputError(f"{source}: {where}: {topic!r} is also {seen[topic]}")
            seen[topic] = where if c else f"[topics] {'images' if key == 'image_topic' else 'tag_pose'}"


def suite_from_dict(data: dict, source: str = "suite") -> Suite:
    """Build a :class:`Suite` from a parsed TOML dictionary, checking every key."""
    kwargs: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    data = dict(data)
    if isinstance(data.get("camera"), list):
        cams = _parse_cameras(data["camera"], source)
        kwargs["extra_cameras"] = cams[1:]
        data["camera"] = data["camera"][0]
        kwargs["camera"] = cams[0]
    for name, table in data.items():
        if name == "camera" and "camera" in kwargs:
            continue
        if name in _SECTIONS:
            kwargs[name] = _build_section(_SECTIONS[name], name, table, source)
        else:
            extra[name] = table
    given = frozenset(f"{name}.{key}" for name, table in data.items() if name in _SECTIONS and isinstance(table, dict)
                      for key in table)
    suite = Suite(**kwargs, extra=extra, sections_given=frozenset(k for k in kwargs if k != "extra_cameras"),
                  keys_given=given, source=source)
    if suite.extra_cameras:
        _check_camera_topics(suite, source)
    return suite


def describe_suite(suite: Suite, settings=()) -> str:
    """The effective suite, one ``[section] key = value`` line a value, each with where it came
    from: the suite file, or ``default`` (a section or key the file left out). Unknown keys the
    file gave are listed as not used."""
    src = suite.source or "given in Python"
    lines = [f"effective suite ({suite.source or 'built in Python'}):"]
    width = 0
    rows = []
    for name, cls in _SECTIONS.items():
        sec = getattr(suite, name)
        if sec is None:
            rows.append((f"[{name}]", "(absent: the streams it describes are not used)", ""))
            continue
        for f in dataclasses.fields(sec):
            if f.name == "extra":
                continue
            v = getattr(sec, f.name)
            if f.name == "layout" and isinstance(v, dict):
                if sec.bundle if isinstance(sec, TagsConfig) else False:
                    continue  # the layouts are the bundles'
                v = {int(k): list(xyz) for k, xyz in sorted(v.items())}
            elif f.name == "orientation":
                if not v:
                    continue
                v = {int(k): list(a) for k, a in sorted(v.items())}
            elif f.name == "bundle":
                if not v:
                    continue
                v = "; ".join(f"{b.name}: ids {sorted(b.layout)} at {list(b.origin_n_m)} m, psi_off {b.psi_off_deg:g} deg"
                              for b in v)
            elif isinstance(v, tuple):
                v = list(v)
            given = suite.keys_given is None or f"{name}.{f.name}" in suite.keys_given
            origin = suite.value_sources.get(f"{name}.{f.name}") or (src if given else "default")
            rows.append((f"[{name}] {f.name}", repr(v) if isinstance(v, str) else str(v), origin))
        for k, v in sec.extra.items():
            rows.append((f"[{name}] {k}", str(v), f"{src}: unknown key, not used"))
    for i, cam in enumerate(suite.extra_cameras):
        rows.append((f"[[camera]] #{i + 2}", f"{cam.name!r}: fx {cam.fx:g}, fy {cam.fy:g}, cx {cam.cx:g}, cy {cam.cy:g}, "
                     f"t_b_cam_m {list(cam.t_b_cam_m)}, rotation_rpy_deg {list(cam.rotation_rpy_deg)}, "
                     f"{cam.rate_hz:g} Hz", src))
    rows.extend(settings)  # an extension's effective settings its owner describes ([integrity])
    shown = {r[0].split("]")[0] + "]" for r in settings}
    for name in suite.extra:
        if f"[{name}]" not in shown:
            rows.append((f"[{name}]", "(a section for a backend or an extension)", src))
    width = max(len(r[0]) for r in rows)
    lines += [f"  {a:{width}s} = {b}" + (f"   ({c})" if c else "") for a, b, c in rows]
    return "\n".join(lines)


def load_suite(path: str | os.PathLike) -> Suite:
    """Read ``suite.toml``; raises :class:`InputError` with a one-line message."""
    path = Path(path)
    if path.exists() and not path.is_file() and not path.is_dir():
        raise InputError(f"{path}: not a regular file (a pipe, device or socket cannot be read as a suite)")
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        what = "a symbolic link to nothing" if os.path.islink(path) else "no such suite file"
        raise InputError(f"{path}: {what}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:  # a directory, a symbolic-link loop, no permission
        raise InputError(f"{path}: cannot be read ({exc.strerror or type(exc).__name__})") from None
    return suite_from_dict(data, source=str(path))


def save_suite(suite: Suite, path: str | os.PathLike) -> None:
    """Write ``suite.toml`` atomically (a temporary file renamed into place)."""
    with atomic_write(path, "wb") as fh:
        tomli_w.dump(suite.to_dict(), fh)


def default_suite() -> Suite:
    """The paper's sensor suite (Otter USV, ADIS16490, A50 at the bow, ZED 2i, 3 tags)."""
    return Suite(
        site=SiteConfig(
            latitude_deg=63.4396,
            origin_lat_deg=math.degrees(1.10723532),
            origin_lon_deg=math.degrees(0.18151398),
            origin_alt_m=42.166,
        ),
        imu=ImuConfig(**imu_noise_from_datasheet(0.09, 0.008, 1.8, 3.6, correlation_time_s=1000.0), t_acc_s=1000.0, t_gyro_s=1000.0),
        # 1 cm/s white noise plus the residuals of an imperfect calibration (scale, alignment)
        dvl=DvlConfig(lever_arm_m=(0.8, 0.0, 0.35), sigma_m_s=0.012, scale_sigma=0.003, misalignment_sigma_deg=0.1),
        camera=CameraConfig(),
        tags=TagsConfig(),
        position=PositionConfig(sigma_m=1.5),
    )


def imu_noise_from_datasheet(
    arw_deg_sqrt_h: float,
    vrw_m_s_sqrt_h: float,
    gyro_bias_instability_deg_h: float,
    accel_bias_instability_ug: float,
    correlation_time_s: float = 1000.0,
) -> dict[str, float]:
    """Datasheet figures -> Kalibr/GTSAM noise densities (the only place this is done).

    * white noise: ``gyro_noise_density = ARW [deg/sqrt(h)] * pi/180 / 60`` [rad/s/sqrt(Hz)],
      ``accel_noise_density = VRW [m/s/sqrt(h)] / 60`` [m/s^2/sqrt(Hz)] (1 sqrt(h) = 60 sqrt(s));
    * bias: the in-run bias instability ``sigma_b`` is taken as the stationary 1-sigma of a
      first-order Gauss-Markov bias with time constant ``T`` (eqs. (15), (17)), whose driving
      noise density is ``sigma_b sqrt(2 / T)``; that is the ``*_random_walk`` density
      (for ``T -> inf`` the process tends to a random walk of that density).

    For the ADIS16490 (0.09 deg/sqrt(h), 0.008 m/s/sqrt(h), 1.8 deg/h, 3.6 ug, T = 1000 s):
    2.618e-5 rad/s/sqrt(Hz), 1.333e-4 m/s^2/sqrt(Hz), 3.90e-7 rad/s^2/sqrt(Hz), 1.58e-6 m/s^3/sqrt(Hz).
    """
    g0 = 9.80665
    for name, v in (("arw_deg_sqrt_h", arw_deg_sqrt_h), ("vrw_m_s_sqrt_h", vrw_m_s_sqrt_h),
                    ("gyro_bias_instability_deg_h", gyro_bias_instability_deg_h),
                    ("accel_bias_instability_ug", accel_bias_instability_ug)):
        if not (math.isfinite(v) and v >= 0):
            raise InputError(f"imu_noise_from_datasheet: {name} = {v!r} must be finite and >= 0")
    if not correlation_time_s > 0:
        raise InputError(f"imu_noise_from_datasheet: correlation_time_s = {correlation_time_s!r} must be > 0")
    k = math.sqrt(2.0 / correlation_time_s)
    return {
        "gyro_noise_density": math.radians(arw_deg_sqrt_h) / 60.0,
        "accel_noise_density": vrw_m_s_sqrt_h / 60.0,
        "gyro_random_walk": math.radians(gyro_bias_instability_deg_h) / 3600.0 * k,
        "accel_random_walk": accel_bias_instability_ug * 1e-6 * g0 * k,
    }
