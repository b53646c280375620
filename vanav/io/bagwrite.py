"""Writing bags: a Dataset with exactly the recorded system's topics and types, and estimates as
``nav_msgs/Odometry``. Every bag is written into a temporary sibling and renamed when complete."""

from __future__ import annotations

import math
import os
import contextlib
import shutil
import tempfile
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from vanav.earth import ned_to_llh
from vanav.errors import InputError
from vanav.geometry import FRD_FLU, NED_ENU, quat_to_euler, quat_to_rot, rot_to_quat
from vanav.io.outputs import claim_bag, record_outputs
from vanav.io.rostypes import typestore
from vanav.models.dvl import A50_BEAMS, _TILT
from vanav.models.tags import bundle_column, camera_column
from vanav.streams import REFERENCE_SIGMA_COLUMNS, TAG_CORNER_COLUMNS

__all__ = ["write_bag", "write_odometry", "bag_path", "BAG_FORMATS"]

BAG_FORMATS = ("bag1", "bag2", "mcap")


def _ns(t: float, t0_ns: int) -> int:
    return int(t0_ns + round(t * 1e9))


class _BagWriter:
    """One writer for the three formats: ROS1 .bag, ROS2 sqlite3, ROS2 MCAP."""

    def __init__(self, path: Path, fmt: str):
        if fmt not in BAG_FORMATS:
            raise InputError(f"unknown bag format {fmt!r} (one of {', '.join(BAG_FORMATS)})")
        self.fmt = fmt
        self.ros = 1 if fmt == "bag1" else 2
        self.store = typestore(self.ros)
        self.path = path
        if fmt == "bag1":
            self.w = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer2(path, version=8, storage_plugin=plugin)
        self.conns = {}
        self.seq = {}

    def __enter__(self):
        self.w.open()
        return self

    def __exit__(self, *exc):
        self.w.close()

    def T(self, name):
        return self.store.types[name]

    def header(self, t_ns: int, frame: str, topic: str):
        Time = self.T("builtin_interfaces/msg/Time")
        stamp = Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
        if self.ros == 1:
            self.seq[topic] = self.seq.get(topic, -1) + 1
            return self.T("std_msgs/msg/Header")(seq=self.seq[topic], stamp=stamp, frame_id=frame)
        return self.T("std_msgs/msg/Header")(stamp=stamp, frame_id=frame)

    def write(self, topic: str, msgtype: str, msg, t_ns: int):
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.store)
        data = self.store.serialize_ros1(msg, msgtype) if self.ros == 1 else self.store.serialize_cdr(msg, msgtype)
        self.w.write(self.conns[topic], t_ns, data)


def _vec3(w, v):
    return w.T("geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _pose_cov(w, t_vec, q, cov6):
    Pose = w.T("geometry_msgs/msg/Pose")
    Point = w.T("geometry_msgs/msg/Point")
    Quat = w.T("geometry_msgs/msg/Quaternion")
    pose = Pose(position=Point(x=float(t_vec[0]), y=float(t_vec[1]), z=float(t_vec[2])),
                orientation=Quat(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
    return w.T("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=np.asarray(cov6, dtype=np.float64).reshape(36))


def bag_path(path: str | os.PathLike, fmt: str) -> Path:
    """Where a bag of format ``fmt`` asked for at ``path`` is written (a ROS1 bag ends in ``.bag``)."""
    path = Path(path)
    return path.with_suffix(".bag") if fmt == "bag1" and path.suffix != ".bag" else path


@contextlib.contextmanager
def _atomic_bag(path: str | os.PathLike, fmt: str, overwrite: bool = False):
    """A writer for ``path`` that writes into a temporary sibling and renames it into place only
    when complete (an interrupted run leaves no bag that looks whole). Yields ``(writer, path)``.
    An existing path is replaced only with ``overwrite`` and when it is a bag (checked first)."""
    path = claim_bag(bag_path(path, fmt), overwrite, hint="overwrite=True")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    bare = fmt == "mcap" and path.suffix.lower() == ".mcap"  # m.mcap: the MCAP file itself, no bag folder
    tmp = tmpdir / (path.stem if bare else path.name)
    try:
        with _BagWriter(tmp, fmt) as w:
            yield w, path
        if bare:
            (inner,) = tmp.glob("*.mcap")
            os.replace(inner, tmpdir / path.name)
            tmp = tmpdir / path.name
        if path.exists():  # a bag, as claim_bag checked: moved aside, then removed once the new one is in place
            old = tmpdir / (path.name + ".old")
            os.replace(path, old)
        os.replace(tmp, path)
        record_outputs(path.parent, [path.name])
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


class _Queue:
    """Collects messages and writes them in time order, interleaved as a recorder would."""

    def __init__(self, writer: _BagWriter):
        self.bw = writer
        self.items = []

    def T(self, name):
        return self.bw.T(name)

    def header(self, t_ns, frame, topic):
        return self.bw.header(t_ns, frame, topic)

    def write(self, topic, msgtype, msg, t_ns):
        self.items.append((t_ns, len(self.items), topic, msgtype, msg))

    def flush(self):
        for t_ns, _, topic, msgtype, msg in sorted(self.items, key=lambda it: (it[0], it[1])):
            self.bw.write(topic, msgtype, msg, t_ns)
        self.items.clear()


def write_bag(ds, path: str | os.PathLike, fmt: str = "bag2", images=None, overwrite: bool = False) -> Path:
    """Write a Dataset with the recorded system's topics and types (atomically; an existing bag
    is replaced only with ``overwrite``, anything else at ``path`` never).

    ``images``: optional ``(t, gray uint8)`` camera frames (or ``{camera number: frames}``), written
    as ``sensor_msgs/Image`` (``mono8``) on ``[topics] images`` (or each camera's image topic), one
    at a time (a mission's frames do not fit in memory)."""
    with _atomic_bag(path, fmt, overwrite) as (bw, path):
        w = _Queue(bw)
        _write_imu(w, ds)
        if ds.dvl is not None:
            _write_dvl(w, ds)
        if ds.tag_pose is not None:
            _write_tag_poses(w, ds)
        if ds.tag_detections is not None:
            _write_tag_corners(w, ds)
        if ds.gnss is not None:
            _write_gnss(w, ds)
        ref = ds.rtk if ds.rtk is not None else ds.truth
        if ref is not None and ds.suite.site.origin_lat_deg is not None:
            _write_rtk(w, ds, ref)
        w.flush()
        if images is not None:
            _write_images(bw, ds, images)
    return path


def _write_imu(w, ds) -> None:
    """``sensor_msgs/Imu`` with the suite's white-noise variances (orientation not provided)."""
    topics, t0 = ds.suite.topics, ds.t0_ns
    Imu = w.T("sensor_msgs/msg/Imu")
    Q0 = w.T("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=0.0, w=1.0)
    cov_unknown = np.zeros(9)
    cov_unknown[0] = -1.0  # ROS: orientation not provided
    s_a = ds.suite.imu.accel_noise_density ** 2 * ds.suite.imu.rate_hz
    s_g = ds.suite.imu.gyro_noise_density ** 2 * ds.suite.imu.rate_hz
    for row in ds.imu.data:
        t_ns = _ns(row[0], t0)
        w.write(topics.imu, "sensor_msgs/msg/Imu", Imu(
            header=w.header(t_ns, "imu", topics.imu), orientation=Q0, orientation_covariance=cov_unknown,
            angular_velocity=_vec3(w, row[4:7]), angular_velocity_covariance=np.eye(3).reshape(9) * s_g,
            linear_acceleration=_vec3(w, row[1:4]), linear_acceleration_covariance=np.eye(3).reshape(9) * s_a), t_ns)


def _write_dvl(w, ds) -> None:
    """Water Linked A50 reports with their four beams: the dataset's own (``beam0..``, a ping
    some beams lost) or those the velocity implies."""
    topics, t0 = ds.suite.topics, ds.t0_ns
    DVL = w.T("waterlinked_a50_ros_driver/msg/DVL")
    Beam = w.T("waterlinked_a50_ros_driver/msg/DVLBeam")
    tab = ds.dvl
    alt = tab["altitude"] if "altitude" in tab else np.full(len(tab), -1.0)
    fom = tab["fom"] if "fom" in tab else np.zeros(len(tab))
    from vanav.streams import BEAM_COLUMNS

    if all(c in tab for c in BEAM_COLUMNS):
        bok = tab[list(BEAM_COLUMNS[4:])] > 0.5
        bvel = np.where(bok, tab[list(BEAM_COLUMNS[:4])], 0.0)
    else:  # the beams the velocity implies, locked as the ping
        bvel, bok = tab[["vx", "vy", "vz"]] @ A50_BEAMS.T, np.repeat(tab["valid"][:, None] > 0.5, 4, axis=1)
    prev = None
    for i, row in enumerate(tab.data):
        t_ns = _ns(row[0], t0)
        v = row[1:4]
        valid = bool(row[4])
        beams = [Beam(id=k, velocity=float(bvel[i, k]), distance=float(max(alt[i], 0.0) / math.cos(_TILT)),
                      rssi=-40.0, nsd=-90.0, valid=bool(bok[i, k])) for k in range(4)]
        dt_ms = 0.0 if prev is None else (row[0] - prev) * 1e3
        prev = row[0]
        w.write(topics.dvl, "waterlinked_a50_ros_driver/msg/DVL", DVL(
            header=w.header(t_ns, "dvl", topics.dvl), time=dt_ms, velocity=_vec3(w, v), fom=float(fom[i]),
            altitude=float(alt[i]), beams=beams, velocity_valid=valid, status=0, form="json_v2"), t_ns)


def _write_tag_poses(w, ds) -> None:
    """Bundle poses (``PoseWithCovarianceStamped``) and their detections (the tag count)."""
    t0 = ds.t0_ns
    tp = ds.tag_pose
    bundles = ds.suite.tags.bundles if ds.suite.tags else ()
    named = bool(ds.suite.tags.bundle) if ds.suite.tags else False  # [[tags.bundle]]: frame_id = its name
    ids = [sorted(b.layout) for b in bundles] or [[0, 1, 2]]
    size = ds.suite.tags.size_m if ds.suite.tags else 0.412
    b_of, c_of = bundle_column(tp), camera_column(tp)
    for c in np.unique(c_of):  # each camera's poses and detections on its own topics
        if not 0 <= c < max(1, len(ds.suite.cameras)):
            continue
        _, pose_topic, det_topic = ds.suite.camera_topics(int(c))
        _write_camera_poses(w, tp.mask(c_of == c), b_of[c_of == c], bundles, named, ids, size, t0, pose_topic, det_topic)


def _write_camera_poses(w, tp, b_of, bundles, named, ids, size, t0, pose_topic, det_topic) -> None:
    """One camera's bundle poses (a pose's frame_id its bundle's name when the suite names them,
    ``[[tags.bundle]]``) and a detection array per frame with the tags of every bundle it saw."""
    PWCS = w.T("geometry_msgs/msg/PoseWithCovarianceStamped")
    Det = w.T("apriltag_ros/msg/AprilTagDetection")
    DetArr = w.T("apriltag_ros/msg/AprilTagDetectionArray")
    iu = np.triu_indices(6)
    has_cov = "cov_x_x" in tp
    dets: list = []
    for i, row in enumerate(tp.data):
        t_ns = _ns(row[0], t0)
        cov = np.zeros((6, 6))
        if has_cov:
            cov[iu] = row[9:30]
            cov = cov + np.triu(cov, 1).T
        pwc = _pose_cov(w, row[1:4], row[4:8], cov)
        b = int(b_of[i]) if int(b_of[i]) < len(ids) else 0
        frame = bundles[b].name if named else "tag_bundle"
        w.write(pose_topic, "geometry_msgs/msg/PoseWithCovarianceStamped",
                PWCS(header=w.header(t_ns, frame, pose_topic), pose=pwc), t_ns)
        dets += [Det(id=np.array([ids[b][k % len(ids[b])]], dtype=np.int32), size=np.array([size]),
                     pose=PWCS(header=w.header(t_ns, "camera", det_topic + "/pose"), pose=pwc))
                 for k in range(int(row[8]))]
        if i + 1 == len(tp) or tp.data[i + 1, 0] != row[0]:  # one detection array per frame, every bundle's tags
            w.write(det_topic, "apriltag_ros/msg/AprilTagDetectionArray",
                    DetArr(header=w.header(t_ns, "camera", det_topic), detections=dets), t_ns)
            dets = []


def _write_tag_corners(w, ds) -> None:
    """Each camera's tag corners as ``apriltag_msgs/AprilTagDetectionArray``, one per frame (the
    ROS 2 AprilTag node's detections: family, id, centre, corners; no homography)."""
    Det = w.T("apriltag_msgs/msg/AprilTagDetection")
    Arr = w.T("apriltag_msgs/msg/AprilTagDetectionArray")
    Pt = w.T("apriltag_msgs/msg/Point")
    td, t0 = ds.tag_detections, ds.t0_ns
    family = ds.suite.tags.family if ds.suite.tags else "tag36h11"
    cam = td["camera"].astype(np.int64) if "camera" in td else np.zeros(len(td), dtype=np.int64)
    uv = td[list(TAG_CORNER_COLUMNS)].reshape(-1, 4, 2)
    for c in np.unique(cam).tolist():
        if not 0 <= c < max(1, len(ds.suite.cameras)):
            continue
        topic = ds.suite.corner_topic(c)
        rows = np.flatnonzero(cam == c)
        t = td.t[rows]
        for grp in np.split(rows, np.flatnonzero(np.diff(t) != 0) + 1):
            t_ns = _ns(td.t[grp[0]], t0)
            dets = [Det(family=family, id=int(td["id"][i]), hamming=0, goodness=0.0, decision_margin=0.0,
                        centre=Pt(x=float(uv[i, :, 0].mean()), y=float(uv[i, :, 1].mean())),
                        corners=[Pt(x=float(a), y=float(b)) for a, b in uv[i]], homography=np.zeros(9))
                    for i in grp.tolist()]
            w.write(topic, "apriltag_msgs/msg/AprilTagDetectionArray",
                    Arr(header=w.header(t_ns, "camera", topic), detections=dets), t_ns)


def _write_gnss(w, ds) -> None:
    """``sensor_msgs/NavSatFix`` with each fix's variance."""
    topics, t0 = ds.suite.topics, ds.t0_ns
    Fix = w.T("sensor_msgs/msg/NavSatFix")
    Status = w.T("sensor_msgs/msg/NavSatStatus")
    g = ds.gnss
    sig = g["sigma_m"] if "sigma_m" in g else np.full(len(g), ds.suite.position.sigma_m if ds.suite.position else 1.0)
    for i, row in enumerate(g.data):
        t_ns = _ns(row[0], t0)
        w.write(topics.gnss, "sensor_msgs/msg/NavSatFix", Fix(
            header=w.header(t_ns, "gnss", topics.gnss), status=Status(status=0, service=1),
            latitude=float(row[1]), longitude=float(row[2]), altitude=float(row[3]),
            position_covariance=np.eye(3).reshape(9) * sig[i] ** 2, position_covariance_type=2), t_ns)


def _write_rtk(w, ds, ref) -> None:
    """The RTK INS reference as ``sbg_driver`` navigation and attitude messages."""
    topics, t0 = ds.suite.topics, ds.t0_ns
    Nav = w.T("sbg_driver/msg/SbgEkfNav")
    Eul = w.T("sbg_driver/msg/SbgEkfEuler")
    Stat = w.T("sbg_driver/msg/SbgEkfStatus")
    flags = dict(attitude_valid=True, heading_valid=True, velocity_valid=True, position_valid=True,
                 vert_ref_used=True, mag_ref_used=False, gps1_vel_used=True, gps1_pos_used=True,
                 gps1_course_used=False, gps1_hdt_used=True, gps2_vel_used=False, gps2_pos_used=False,
                 gps2_course_used=False, gps2_hdt_used=False, odo_used=False)
    mu0, l0, h0 = ds.suite.site.origin_rad()
    llh = ned_to_llh(ref[["n", "e", "d"]], mu0, l0, h0)
    eul = quat_to_euler(ref[["qw", "qx", "qy", "qz"]] / np.linalg.norm(ref[["qw", "qx", "qy", "qz"]], axis=1, keepdims=True))
    n = len(ref)
    # the accuracies the INS reports: the reference's own sn..syaw (NaN where unknown: read back as
    # unknown); zeros (none: read back as an exact reference, as the table was taken) where it has none
    acc_p, acc_v, acc_a = (ref[list(g)] if g[0] in ref else np.zeros((n, 3)) for g in REFERENCE_SIGMA_COLUMNS)
    for i, row in enumerate(ref.data):
        t_ns = _ns(row[0], t0)
        us = np.uint32((t_ns // 1000) % (2**32))
        w.write(topics.rtk_nav, "sbg_driver/msg/SbgEkfNav", Nav(
            header=w.header(t_ns, "sbg", topics.rtk_nav), time_stamp=us, velocity=_vec3(w, row[4:7]),
            velocity_accuracy=_vec3(w, acc_v[i]), position=_vec3(w, [math.degrees(llh[i, 0]), math.degrees(llh[i, 1]), llh[i, 2]]),
            undulation=np.float32(0.0), position_accuracy=_vec3(w, acc_p[i]), status=Stat(solution_mode=4, **flags)), t_ns)
        w.write(topics.rtk_euler, "sbg_driver/msg/SbgEkfEuler", Eul(
            header=w.header(t_ns, "sbg", topics.rtk_euler), time_stamp=us, angle=_vec3(w, eul[i]),
            accuracy=_vec3(w, acc_a[i]), status=Stat(solution_mode=4, **flags)), t_ns)


def _write_images(bw, ds, images) -> None:
    """Camera frames as ``mono8`` ``sensor_msgs/Image``, straight to the bag (not queued):
    ``images`` the first camera's ``(t, frame)``, or ``{camera number: (t, frame) ...}``, each on
    its camera's image topic."""
    t0 = ds.t0_ns
    Image = bw.T("sensor_msgs/msg/Image")
    for c, frames in (images.items() if isinstance(images, dict) else [(0, images)]):
        topic = ds.suite.camera_topics(c)[0]
        frame_id = "zed2i_left_camera_optical_frame" if c == 0 else f"{ds.suite.cameras[c].name}_optical_frame"
        for t, img in frames:
            t_ns = _ns(t, t0)
            img = np.ascontiguousarray(img, dtype=np.uint8)
            h, wd = img.shape
            bw.write(topic, "sensor_msgs/msg/Image", Image(
                header=bw.header(t_ns, frame_id, topic), height=h, width=wd,
                encoding="mono8", is_bigendian=0, step=wd, data=img.ravel()), t_ns)


#: the frames of Odometry outputs: vanav's own axes, or REP-105/REP-103 (``map`` ENU, ``base_link`` FLU)
ODOMETRY_FRAMES = {"ned": ("ned", "base_link_frd"), "ros": ("map", "base_link")}


def ros_covariances(R: np.ndarray, C_pa: np.ndarray, P_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pose 6x6, twist 6x6)`` covariances of ``nav_msgs/Odometry`` from vanav's (stacks,
    ``(n, ...)``): ``C_pa`` of ``[dp_n, dtheta]`` (``dtheta`` a body-frame error, ``R = R_hat
    Exp(dtheta)``: about the parent's axes it is ``R dtheta``) and ``P_v`` of the NED velocity (into
    the body's axes for the twist); the twist's rate block left zero."""
    n = R.shape[0]
    J = np.zeros((n, 6, 6))
    J[:, 0:3, 0:3] = np.eye(3)
    J[:, 3:6, 3:6] = R
    Ctw = np.zeros((n, 6, 6))
    Ctw[:, 0:3, 0:3] = np.swapaxes(R, 1, 2) @ P_v @ R
    return J @ C_pa @ np.swapaxes(J, 1, 2), Ctw


def body_rates(ds, tr) -> tuple[np.ndarray, float]:
    """The bias-corrected angular rate in the body frame at the trajectory's times (the IMU's
    rate rotated into the body, nearest sample, minus the estimated gyro bias) and its per-axis
    variance (the gyro's white noise over one sample, ``gyro_noise_density^2 * rate``)."""
    imu = ds.imu
    w = imu[["wx", "wy", "wz"]] @ ds.suite.imu.R_imu_to_body.T
    k = np.clip(np.searchsorted(imu.t, tr.t - 1e-9), 0, len(imu) - 1)
    dt = np.diff(imu.t)
    rate = 1.0 / float(np.median(dt)) if dt.size else ds.suite.imu.rate_hz
    return w[k] - tr.b_gyro, ds.suite.imu.gyro_noise_density ** 2 * rate


def odometry_messages(tr, frames: str = "ned", omega=None, omega_var: float = 0.0):
    """Per row ``(p, q, v_child, w_child, pose_cov 6x6, twist_cov 6x6)`` of ``nav_msgs/Odometry`` in
    the convention ``frames`` (:data:`ODOMETRY_FRAMES`): pose in the parent frame with the
    orientation covariance about the parent's axes (as ROS defines it), twist in the child (body)
    frame with its covariance in the child's axes."""
    n = len(tr)
    R = quat_to_rot(tr.q)
    if tr.cov_pa is not None:
        C = tr.cov_pa[np.arange(n)]
    else:
        C = np.zeros((n, 6, 6))
        C[:, [0, 1, 2], [0, 1, 2]] = tr.sigma[:, 0:3] ** 2
        C[:, [3, 4, 5], [3, 4, 5]] = tr.sigma[:, 6:9] ** 2
    Pv = np.zeros((n, 3, 3))
    Pv[:, [0, 1, 2], [0, 1, 2]] = tr.sigma[:, 3:6] ** 2
    Cpose, Ctw = ros_covariances(R, C, Pv)
    v_b = np.einsum("nji,nj->ni", R, tr.v)  # R^T v
    w_b = np.zeros((n, 3)) if omega is None else np.asarray(omega, dtype=float)
    Ctw[:, [3, 4, 5], [3, 4, 5]] = omega_var if omega is not None else 0.0
    p, Rn = tr.p.copy(), R
    if frames == "ros":
        T6 = np.zeros((6, 6))
        T6[0:3, 0:3] = T6[3:6, 3:6] = NED_ENU
        D6 = np.zeros((6, 6))
        D6[0:3, 0:3] = D6[3:6, 3:6] = FRD_FLU
        p = p @ NED_ENU.T
        Rn = NED_ENU @ R @ FRD_FLU
        Cpose = T6 @ Cpose @ T6.T
        v_b, w_b = v_b @ FRD_FLU.T, w_b @ FRD_FLU.T
        Ctw = D6 @ Ctw @ D6.T
    elif frames != "ned":
        raise InputError(f"odometry frames {frames!r}: one of {', '.join(ODOMETRY_FRAMES)}")
    return p, rot_to_quat(Rn), v_b, w_b, Cpose, Ctw


def integrity_status(T, name: str, hardware_id: str, hpl: float, trust: float, limit: float, alert: bool):
    """One ``diagnostic_msgs/DiagnosticStatus`` of the integrity (``T``: the type by its name):
    level 2 while the alert is raised (``hpl95_m`` above the limit, or unknown), values
    ``hpl95_m``, ``trust_s``, ``limit_m``, ``alert``. The bags' integrity topics and the live
    health record both carry it."""
    KV = T("diagnostic_msgs/msg/KeyValue")
    values = [KV(key="hpl95_m", value=f"{hpl:.4g}"), KV(key="trust_s", value=f"{trust:.4g}"),
              KV(key="limit_m", value=f"{limit:g}"), KV(key="alert", value="1" if alert else "0")]
    why = "ALERT: hpl95_m above the limit" if math.isfinite(hpl) else "ALERT: hpl95_m unknown (no covariance)"
    return T("diagnostic_msgs/msg/DiagnosticStatus")(level=2 if alert else 0, name=name, message=why if alert else "ok",
                                                     hardware_id=hardware_id, values=values)


def _write_integrity(w, backend: str, tr) -> None:
    got = tr.trust()
    if got is None:
        return
    trust, alert = got
    hpl = tr.hpl95
    limit = tr.integrity[2]
    topic, name = f"/vanav/{backend.replace('-', '_')}/integrity", f"vanav/{backend}/integrity"
    Arr = w.T("diagnostic_msgs/msg/DiagnosticArray")
    next_t, last = -math.inf, None
    for k in range(len(tr)):
        if tr.mode[k] == "invalid" or (tr.t[k] < next_t and bool(alert[k]) == last):
            continue
        next_t, last = tr.t[k] + 1.0, bool(alert[k])
        t_ns = _ns(tr.t[k], tr.t0_ns)
        st = integrity_status(w.T, name, backend, float(hpl[k]), float(trust[k]), limit, last)
        w.write(topic, "diagnostic_msgs/msg/DiagnosticArray", Arr(header=w.header(t_ns, "", topic), status=[st]), t_ns)


def write_odometry(trajectories: dict, path: str | os.PathLike, fmt: str = "bag2", frames: str = "ned",
                   rates: dict | None = None, overwrite: bool = False) -> Path:
    """Estimates as ``nav_msgs/Odometry``, one topic per backend (``/vanav/<backend>/odometry``),
    with the same transform on ``/tf`` (``tf2_msgs/TFMessage``; child frame suffixed with the
    backend when there are several). ``frames``: ``"ned"`` (``ned`` / ``base_link_frd``) or
    ``"ros"`` (REP-105 ``map`` ENU / REP-103 ``base_link`` FLU); see :func:`odometry_messages`.
    ``rates``: per backend ``(omega (n, 3), variance)`` from :func:`body_rates`; without it the
    angular rate is unknown (covariance -1 on its diagonal, as ROS marks a field not provided).
    A trajectory that carries its integrity (:meth:`~vanav.trajectory.Trajectory.trust`) also
    goes out as ``diagnostic_msgs/DiagnosticArray`` on ``/vanav/<backend>/integrity`` (status
    ``vanav/<backend>/integrity``, level 2 while ``hpl95_m`` exceeds the limit or is unknown,
    values ``hpl95_m``, ``trust_s``, ``limit_m``, ``alert``) once a second and whenever the
    alert changes."""
    parent, child = ODOMETRY_FRAMES.get(frames, (None, None))
    if parent is None:
        raise InputError(f"odometry frames {frames!r}: one of {', '.join(ODOMETRY_FRAMES)}")
    with _atomic_bag(path, fmt, overwrite) as (bw, path):
        w = _Queue(bw)
        Odom = w.T("nav_msgs/msg/Odometry")
        TwC = w.T("geometry_msgs/msg/TwistWithCovariance")
        Tw = w.T("geometry_msgs/msg/Twist")
        TfS = w.T("geometry_msgs/msg/TransformStamped")
        Tf = w.T("geometry_msgs/msg/Transform")
        TfM = w.T("tf2_msgs/msg/TFMessage")
        Quat = w.T("geometry_msgs/msg/Quaternion")
        for backend, tr in trajectories.items():
            topic = f"/vanav/{backend.replace('-', '_')}/odometry"
            own_child = child if len(trajectories) == 1 else f"{child}_{backend.replace('-', '_')}"
            omega, var = (rates or {}).get(backend, (None, 0.0))
            p, q, v_b, w_b, Cp, Ct = odometry_messages(tr, frames, omega, var)
            if omega is None:
                Ct[:, [3, 4, 5], [3, 4, 5]] = -1.0
            for k in range(len(tr)):
                if tr.mode[k] == "invalid":
                    continue
                t_ns = _ns(tr.t[k], tr.t0_ns)
                twist = TwC(twist=Tw(linear=_vec3(w, v_b[k]), angular=_vec3(w, w_b[k])), covariance=Ct[k].reshape(36))
                w.write(topic, "nav_msgs/msg/Odometry", Odom(
                    header=w.header(t_ns, parent, topic), child_frame_id=own_child,
                    pose=_pose_cov(w, p[k], q[k], Cp[k]), twist=twist), t_ns)
                rot = Quat(x=float(q[k, 1]), y=float(q[k, 2]), z=float(q[k, 3]), w=float(q[k, 0]))
                tf = TfS(header=w.header(t_ns, parent, "/tf"), child_frame_id=own_child,
                         transform=Tf(translation=_vec3(w, p[k]), rotation=rot))
                w.write("/tf", "tf2_msgs/msg/TFMessage", TfM(transforms=[tf]), t_ns)
            _write_integrity(w, backend, tr)
        w.flush()
    return path
