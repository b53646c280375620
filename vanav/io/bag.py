"""ROS1 / ROS2 (sqlite3, MCAP) bags in and out, through rosbags (no ROS installation needed).

Reading maps the recorded system's topics (``[topics]`` of the suite) onto a
:class:`~vanav.dataset.Dataset`: header stamps, not receive times, are the measurement times;
duplicate and out-of-order messages are dropped per topic and reported. The RTK INS
(``sbg_driver``) becomes the ``truth`` and ``rtk`` streams, its latitude and longitude mapped to
NED with eqs. (6)-(9) about ``[site] origin_*``. Writing produces exactly those topics and types
from a Dataset (the simulator's missions), and estimates as ``nav_msgs/Odometry``.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np

from vanav.errors import DataWarning, InputError
from vanav.geometry import euler_to_quat, quat_to_euler, quat_to_rot, rot_to_quat
from vanav.io.rostypes import typestore
from vanav.io.table import TAG_COV_COLUMNS, Fault, Table

__all__ = ["read_bag", "write_bag", "write_odometry", "BAG_FORMATS", "A50_BEAMS"]

BAG_FORMATS = ("bag1", "bag2", "mcap")

# Waterlinked A50: four beams 22.5 deg off the z axis, at azimuths 45, 135, 225, 315 deg.
_TILT = math.radians(22.5)
A50_BEAMS = np.array([[math.sin(_TILT) * math.cos(a), math.sin(_TILT) * math.sin(a), math.cos(_TILT)]
                      for a in np.radians([45.0, 135.0, 225.0, 315.0])])
BEAM_TOLERANCE_M_S = 0.05  # reported velocity vs the beams' least-squares solution


def _ns(t: float, t0_ns: int) -> int:
    return int(t0_ns + round(t * 1e9))


# --------------------------------------------------------------------------------------------
# reading
def _stamp_ns(msg) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _in_order(stamps: np.ndarray, topic: str, faults: list, source: str) -> np.ndarray:
    """Keep-mask of messages in recording order whose header stamp is after the last kept one;
    repeated and backward stamps are reported as faults (message indices)."""
    keep = np.ones(stamps.size, dtype=bool)
    last = -(2**62)
    dup, back = [], []
    for i, st in enumerate(stamps.tolist()):
        if st == last:
            keep[i] = False
            dup.append(i)
        elif st < last:
            keep[i] = False
            back.append(i)
        else:
            last = st
    if dup:
        faults.append(Fault(f"{source}:{topic}", "a repeated header stamp", tuple(dup)))
    if back:
        faults.append(Fault(f"{source}:{topic}", "a header stamp earlier than the previous one", tuple(back)))
    return keep


def _raw_messages(reader, conns):
    """The raw messages of ``conns`` in file order, from one pass over the bag (cached)."""
    cache = getattr(reader, "_vanav_cache", None)
    if cache is None:
        cache = {}
        for conn, _, raw in reader.messages():
            cache.setdefault(id(conn) if not hasattr(conn, "id") else conn.id, []).append((conn, raw))
        reader._vanav_cache = cache
    out = []
    for c in conns:
        out.extend(cache.get(id(c) if not hasattr(c, "id") else c.id, []))
    return out


def _collect(reader, conns, name: str, faults: list, source: str):
    """Messages of one topic ordered by header stamp; duplicates and out-of-order dropped."""
    stamps, msgs = [], []
    for conn, raw in _raw_messages(reader, conns):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # a message the type store cannot decode
            raise InputError(f"{source}: topic {conn.topic}: cannot decode {conn.msgtype} ({exc})") from None
        stamps.append(_stamp_ns(msg))
        msgs.append(msg)
    if not stamps:
        return np.zeros(0, dtype=np.int64), []
    stamps = np.asarray(stamps, dtype=np.int64)
    keep = _in_order(stamps, conns[0].topic, faults, source)
    return stamps[keep], [m for m, k in zip(msgs, keep) if k]



# Fixed-layout messages (everything after the header has a fixed size) are decoded straight from
# their bytes with numpy: per-message deserialization costs tens of microseconds, and a 3-minute
# recording has ~60 000 of them. Layouts: (name, dtype, count) after std_msgs/Header.
_F8, _F4, _U4, _U1 = np.dtype("<f8"), np.dtype("<f4"), np.dtype("<u4"), np.dtype("<u1")
FIXED_LAYOUTS = {
    "sensor_msgs/msg/Imu": (("orientation", _F8, 4), ("orientation_covariance", _F8, 9), ("angular_velocity", _F8, 3),
                            ("angular_velocity_covariance", _F8, 9), ("linear_acceleration", _F8, 3),
                            ("linear_acceleration_covariance", _F8, 9)),
    "sbg_driver/msg/SbgEkfNav": (("time_stamp", _U4, 1), ("velocity", _F8, 3), ("velocity_accuracy", _F8, 3),
                                 ("position", _F8, 3), ("undulation", _F4, 1), ("position_accuracy", _F8, 3),
                                 ("status", _U1, 16)),
    "sbg_driver/msg/SbgEkfEuler": (("time_stamp", _U4, 1), ("angle", _F8, 3), ("accuracy", _F8, 3), ("status", _U1, 16)),
}


def _decode_fixed(raws: list, ros: int, layout) -> dict | None:
    """Decode messages of one fixed layout from their bytes; ``None`` if their sizes differ."""
    if not raws:
        return None
    n0 = len(raws[0])
    if any(len(r) != n0 for r in raws):
        return None
    buf = np.frombuffer(b"".join(bytes(r) for r in raws), dtype=np.uint8).reshape(len(raws), n0)
    if ros == 1:
        base = 0
        sec = buf[:, 4:8].copy().view("<u4")[:, 0].astype(np.int64)
        nsec = buf[:, 8:12].copy().view("<u4")[:, 0].astype(np.int64)
        slen = int(np.frombuffer(bytes(raws[0][12:16]), "<u4")[0])
        pos = 16 + slen
    else:
        base = 4  # CDR encapsulation header; alignment counts from after it
        sec = buf[:, 4:8].copy().view("<i4")[:, 0].astype(np.int64)
        nsec = buf[:, 8:12].copy().view("<u4")[:, 0].astype(np.int64)
        slen = int(np.frombuffer(bytes(raws[0][12:16]), "<u4")[0])
        pos = 16 + slen
    out = {"stamp": sec * 1_000_000_000 + nsec}
    for name, dt, count in layout:
        if ros == 2:
            a = dt.itemsize
            pos = base + ((pos - base + a - 1) // a) * a
        size = dt.itemsize * count
        if pos + size > n0:
            return None
        out[name] = buf[:, pos:pos + size].copy().view(dt).reshape(len(raws), count)
        pos += size
    return out if pos == n0 else None


def _collect_fixed(reader, conns, faults: list, source: str):
    """Like :func:`_collect` for a fixed-layout type: (stamps, fields) or None to fall back."""
    msgtype = conns[0].msgtype
    layout = FIXED_LAYOUTS.get(msgtype)
    if layout is None or any(c.msgtype != msgtype for c in conns):
        return None
    ros = 2 if reader.is2 else 1
    raws = [raw for _, raw in _raw_messages(reader, conns)]
    dec = _decode_fixed(raws, ros, layout)
    if dec is None:
        return None
    # check the byte decoding against the full deserializer on the first message
    first = reader.deserialize(raws[0], msgtype)
    if _stamp_ns(first) != dec["stamp"][0]:
        return None
    stamps = dec["stamp"]
    keep = _in_order(stamps, conns[0].topic, faults, source)
    return stamps[keep], {k: v[keep] for k, v in dec.items()}


def _scan_ros1(path: Path):
    """A complete ROS1 bag of known types, read by one sequential scan of its records (several
    times faster than the indexed reader); None to use the indexed reader instead."""
    from vanav.io.salvage import salvage

    try:
        bag = salvage(path, typestore)
    except Exception:
        return None
    if bag.end != bag.size or not bag.connections or any(c.msgtype not in bag.typestore.types for c in bag.connections):
        return None
    return bag


def _salvaged(path: Path, exc: Exception):
    """A bag the indexed reader refused: read what is intact, or stop with one line."""
    from vanav.io.salvage import salvage

    why = f"{type(exc).__name__}: {exc}"
    try:
        bag = salvage(path, typestore)
    except Exception:
        raise InputError(f"{path}: not a readable ROS bag ({why})") from None
    if len(bag) == 0:
        raise InputError(f"{path}: not a readable ROS bag ({why}); no intact message found")
    last = max(t for _, t, _ in bag._msgs)
    warnings.warn(f"{path}: truncated or damaged bag ({why}); read the {len(bag)} intact messages, which end at byte "
                  f"{bag.end} of {bag.size} (last message logged at {last} ns)", DataWarning, stacklevel=3)
    return bag


def read_bag(path: str | os.PathLike, suite=None):
    """Read a ROS1 ``.bag``, a ROS2 bag folder (sqlite3 or MCAP) or a bare ``.mcap`` / ``.db3``."""
    from rosbags.highlevel import AnyReader

    from vanav.dataset import Dataset
    from vanav.earth import llh_to_ned
    from vanav.suite import default_suite, load_suite

    path = Path(path)
    src = str(path)
    if suite is None:
        the_suite = default_suite()
        warnings.warn(f"{src}: no suite given; assuming the paper's sensor suite (vanav.suite.default_suite)", DataWarning, stacklevel=2)
    elif isinstance(suite, (str, os.PathLike)):
        the_suite = load_suite(suite)
    else:
        the_suite = suite
    topics = the_suite.topics
    ros = 1 if path.suffix == ".bag" else 2
    reader = _scan_ros1(path) if ros == 1 else None
    if reader is None:
        try:
            reader = AnyReader([path], default_typestore=typestore(ros))
            reader.open()
        except Exception as exc:
            reader = _salvaged(path, exc)
    faults: list[Fault] = []
    try:
        by_topic = {}
        for c in reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        if topics.imu not in by_topic:
            raise InputError(f"{src}: required topic {topics.imu} missing (topics in the bag: {', '.join(sorted(by_topic)) or 'none'})")
        for c in reader.connections:
            if c.msgtype not in reader.typestore.types:
                raise InputError(f"{src}: topic {c.topic}: unknown message type {c.msgtype} and no definition in the bag")
        expected = {topics.imu: "sensor_msgs/msg/Imu", topics.dvl: "waterlinked_a50_ros_driver/msg/DVL",
                    topics.tag_pose: "geometry_msgs/msg/PoseWithCovarianceStamped",
                    topics.tag_detections: "apriltag_ros/msg/AprilTagDetectionArray",
                    topics.rtk_nav: "sbg_driver/msg/SbgEkfNav", topics.rtk_euler: "sbg_driver/msg/SbgEkfEuler",
                    topics.gnss: "sensor_msgs/msg/NavSatFix"}
        for c in reader.connections:
            want = expected.get(c.topic)
            if want is not None and c.msgtype != want:
                raise InputError(f"{src}: topic {c.topic} has type {c.msgtype}, vanav reads it as {want} (see [topics])")

        def get(topic):
            return _collect(reader, by_topic[topic], topic, faults, src) if topic in by_topic else (np.zeros(0, np.int64), [])

        fast = _collect_fixed(reader, by_topic[topics.imu], faults, src)
        if fast is not None:
            s_imu, f = fast
            acc, gyr = f["linear_acceleration"], f["angular_velocity"]
        else:
            s_imu, m_imu = get(topics.imu)
            acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in m_imu])
            gyr = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in m_imu])
        if s_imu.size == 0:
            raise InputError(f"{src}: topic {topics.imu}: no messages")
        t0 = the_suite.dataset.t0_ns if the_suite.dataset.t0_ns else int(s_imu[0])

        def secs(stamps):
            return (stamps - t0) / 1e9

        streams = {"imu": Table(("t", "ax", "ay", "az", "wx", "wy", "wz"), np.column_stack([secs(s_imu), acc, gyr]))}

        s_dvl, m_dvl = get(topics.dvl)
        if m_dvl:
            rows = []
            inconsistent = []
            for i, m in enumerate(m_dvl):
                v = np.array([m.velocity.x, m.velocity.y, m.velocity.z])
                valid = bool(m.velocity_valid)
                beams = list(m.beams)
                if beams:
                    valid = valid and len(beams) == 4 and all(b.valid for b in beams)
                    if valid:
                        bv = np.array([b.velocity for b in sorted(beams, key=lambda b: b.id)])
                        v_ls = np.linalg.lstsq(A50_BEAMS, bv, rcond=None)[0]
                        if np.linalg.norm(v_ls - v) > BEAM_TOLERANCE_M_S:
                            valid = False
                            inconsistent.append(i)
                rows.append([*v, 1.0 if valid else 0.0, m.altitude, m.fom])
            if inconsistent:
                faults.append(Fault(f"{src}:{topics.dvl}", "a velocity inconsistent with its beams (marked invalid)", tuple(inconsistent)))
            streams["dvl"] = Table(("t", "vx", "vy", "vz", "valid", "altitude", "fom"), np.column_stack([secs(s_dvl), rows]))

        s_tag, m_tag = get(topics.tag_pose)
        if m_tag:
            s_det, m_det = get(topics.tag_detections)
            det_count = {int(s): len(m.detections) for s, m in zip(s_det, m_det)}
            if not det_count:
                warnings.warn(f"{src}: no {topics.tag_detections}; assuming {the_suite.tags.min_tags if the_suite.tags else 2} "
                              "tags in every bundle pose", DataWarning, stacklevel=2)
            n_default = the_suite.tags.min_tags if the_suite.tags else 2
            iu = np.triu_indices(6)
            rows = []
            for s, m in zip(s_tag, m_tag):
                p = m.pose.pose.position
                o = m.pose.pose.orientation
                t_vec = np.array([p.x, p.y, p.z])
                q = np.array([o.w, o.x, o.y, o.z])
                cov = np.asarray(m.pose.covariance, dtype=float).reshape(6, 6)
                if topics.tag_pose_convention == "bundle_in_camera":
                    R = quat_to_rot(q / np.linalg.norm(q))
                    t_vec = -R.T @ t_vec
                    q = rot_to_quat(R.T)
                rows.append([*t_vec, *q, det_count.get(int(s), n_default), *cov[iu]])
            streams["tag_pose"] = Table(("t", "x", "y", "z", "qw", "qx", "qy", "qz", "n_tags") + TAG_COV_COLUMNS,
                                        np.column_stack([secs(s_tag), rows]))

        s_gnss, m_gnss = get(topics.gnss)
        if m_gnss:
            streams["gnss"] = Table(("t", "lat_deg", "lon_deg", "alt_m", "sigma_m"), np.column_stack([
                secs(s_gnss), [[m.latitude, m.longitude, m.altitude,
                                math.sqrt(max(m.position_covariance[0], 0.0)) or float("nan")] for m in m_gnss]]))

        nav = _read_rtk(reader, by_topic, topics, faults, src)
        if nav is not None:
            s_nav, vel, llh, s_eul, ang = nav
            mu0, l0, h0 = the_suite.site.origin_rad()
            j = np.clip(np.searchsorted(s_eul, s_nav), 0, len(s_eul) - 1)
            jm = np.clip(j - 1, 0, len(s_eul) - 1)
            j = np.where(np.abs(s_eul[jm] - s_nav) < np.abs(s_eul[j] - s_nav), jm, j)
            ok = np.abs(s_eul[j] - s_nav) <= 20_000_000  # an attitude within 20 ms
            if np.any(ok):
                p = llh_to_ned(np.radians(llh[ok, 0]), np.radians(llh[ok, 1]), llh[ok, 2], mu0, l0, h0)
                a = ang[j[ok]]
                q = euler_to_quat(a[:, 0], a[:, 1], a[:, 2])
                rtk = Table(("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz"),
                            np.column_stack([secs(s_nav[ok]), p, vel[ok], q]))
                streams["rtk"] = rtk
                streams["truth"] = rtk
    except InputError:
        raise
    except Exception as exc:  # a truncated or corrupt bag: say so, with the topic counts read so far
        raise InputError(f"{src}: the bag ends early or is corrupt ({type(exc).__name__}: {exc})") from None
    finally:
        reader.close()
    for f in faults:
        warnings.warn(f.message(), DataWarning, stacklevel=2)
    info = the_suite.dataset
    if not info.t0_ns:
        import dataclasses

        info = dataclasses.replace(info, t0_ns=t0, name=info.name or path.stem)
    ds = Dataset(suite=the_suite.replace(dataset=info), faults=faults, source=src, **streams)
    return ds


def _read_rtk(reader, by_topic, topics, faults, src):
    """``(nav stamps, NED velocity, lat/lon/alt, euler stamps, roll/pitch/yaw)`` or None."""
    if topics.rtk_nav not in by_topic or topics.rtk_euler not in by_topic:
        return None
    nav = _collect_fixed(reader, by_topic[topics.rtk_nav], faults, src)
    eul = _collect_fixed(reader, by_topic[topics.rtk_euler], faults, src)
    if nav is None:
        s, msgs = _collect(reader, by_topic[topics.rtk_nav], topics.rtk_nav, faults, src)
        nav = (s, {"velocity": np.array([[m.velocity.x, m.velocity.y, m.velocity.z] for m in msgs]).reshape(-1, 3),
                   "position": np.array([[m.position.x, m.position.y, m.position.z] for m in msgs]).reshape(-1, 3)})
    if eul is None:
        s, msgs = _collect(reader, by_topic[topics.rtk_euler], topics.rtk_euler, faults, src)
        eul = (s, {"angle": np.array([[m.angle.x, m.angle.y, m.angle.z] for m in msgs]).reshape(-1, 3)})
    if nav[0].size == 0 or eul[0].size == 0:
        return None
    return nav[0], nav[1]["velocity"], nav[1]["position"], eul[0], eul[1]["angle"]


# --------------------------------------------------------------------------------------------
# writing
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
            from rosbags.rosbag1 import Writer

            self.w = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(path, version=8, storage_plugin=plugin)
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


@contextlib.contextmanager
def _atomic_bag(path: str | os.PathLike, fmt: str):
    """A writer for ``path`` that writes into a temporary sibling and renames it into place only
    when complete (an interrupted run leaves no bag that looks whole). Yields ``(writer, path)``."""
    path = Path(path)
    if fmt == "bag1" and path.suffix != ".bag":
        path = path.with_suffix(".bag")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    tmp = tmpdir / path.name
    try:
        with _BagWriter(tmp, fmt) as w:
            yield w, path
        if path.exists():
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink()
        os.replace(tmp, path)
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


def write_bag(ds, path: str | os.PathLike, fmt: str = "bag2") -> Path:
    """Write a Dataset with the recorded system's topics and types (atomically)."""
    from vanav.earth import ned_to_llh

    topics = ds.suite.topics
    t0 = ds.t0_ns
    with _atomic_bag(path, fmt) as (bw, path):
        w = _Queue(bw)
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
        if ds.dvl is not None:
            DVL = w.T("waterlinked_a50_ros_driver/msg/DVL")
            Beam = w.T("waterlinked_a50_ros_driver/msg/DVLBeam")
            tab = ds.dvl
            alt = tab["altitude"] if "altitude" in tab else np.full(len(tab), -1.0)
            fom = tab["fom"] if "fom" in tab else np.zeros(len(tab))
            prev = None
            for i, row in enumerate(tab.data):
                t_ns = _ns(row[0], t0)
                v = row[1:4]
                valid = bool(row[4])
                beams = [Beam(id=k, velocity=float(A50_BEAMS[k] @ v), distance=float(max(alt[i], 0.0) / math.cos(_TILT)),
                              rssi=-40.0, nsd=-90.0, valid=valid) for k in range(4)]
                dt_ms = 0.0 if prev is None else (row[0] - prev) * 1e3
                prev = row[0]
                w.write(topics.dvl, "waterlinked_a50_ros_driver/msg/DVL", DVL(
                    header=w.header(t_ns, "dvl", topics.dvl), time=dt_ms, velocity=_vec3(w, v), fom=float(fom[i]),
                    altitude=float(alt[i]), beams=beams, velocity_valid=valid, status=0, form="json_v2"), t_ns)
        if ds.tag_pose is not None:
            PWCS = w.T("geometry_msgs/msg/PoseWithCovarianceStamped")
            Det = w.T("apriltag_ros/msg/AprilTagDetection")
            DetArr = w.T("apriltag_ros/msg/AprilTagDetectionArray")
            tp = ds.tag_pose
            ids = sorted(ds.suite.tags.layout) if ds.suite.tags else [0, 1, 2]
            size = ds.suite.tags.size_m if ds.suite.tags else 0.412
            iu = np.triu_indices(6)
            has_cov = "cov_x_x" in tp
            for row in tp.data:
                t_ns = _ns(row[0], t0)
                cov = np.zeros((6, 6))
                if has_cov:
                    cov[iu] = row[9:30]
                    cov = cov + np.triu(cov, 1).T
                pwc = _pose_cov(w, row[1:4], row[4:8], cov)
                w.write(topics.tag_pose, "geometry_msgs/msg/PoseWithCovarianceStamped",
                        PWCS(header=w.header(t_ns, "tag_bundle", topics.tag_pose), pose=pwc), t_ns)
                n = int(row[8])
                dets = [Det(id=np.array([ids[k % len(ids)]], dtype=np.int32), size=np.array([size]),
                            pose=PWCS(header=w.header(t_ns, "camera", topics.tag_detections + "/pose"), pose=pwc))
                        for k in range(n)]
                w.write(topics.tag_detections, "apriltag_ros/msg/AprilTagDetectionArray",
                        DetArr(header=w.header(t_ns, "camera", topics.tag_detections), detections=dets), t_ns)
        if ds.gnss is not None:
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
        ref = ds.rtk if ds.rtk is not None else ds.truth
        if ref is not None and ds.suite.site.origin_lat_deg is not None:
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
            for i, row in enumerate(ref.data):
                t_ns = _ns(row[0], t0)
                us = np.uint32((t_ns // 1000) % (2**32))
                w.write(topics.rtk_nav, "sbg_driver/msg/SbgEkfNav", Nav(
                    header=w.header(t_ns, "sbg", topics.rtk_nav), time_stamp=us, velocity=_vec3(w, row[4:7]),
                    velocity_accuracy=_vec3(w, [0.03] * 3), position=_vec3(w, [math.degrees(llh[i, 0]), math.degrees(llh[i, 1]), llh[i, 2]]),
                    undulation=np.float32(0.0), position_accuracy=_vec3(w, [0.04, 0.04, 0.1]), status=Stat(solution_mode=4, **flags)), t_ns)
                w.write(topics.rtk_euler, "sbg_driver/msg/SbgEkfEuler", Eul(
                    header=w.header(t_ns, "sbg", topics.rtk_euler), time_stamp=us, angle=_vec3(w, eul[i]),
                    accuracy=_vec3(w, np.radians([0.05, 0.05, 0.2])), status=Stat(solution_mode=4, **flags)), t_ns)
        w.flush()
    return path


def write_odometry(trajectories: dict, path: str | os.PathLike, fmt: str = "bag2", frame_id: str = "ned",
                   child_frame_id: str = "base_link") -> Path:
    """Estimates as ``nav_msgs/Odometry`` (pose and twist with covariance), one topic per backend
    (``/vanav/<backend>/odometry``). Pose in the NED frame; twist in the body frame, as ROS defines
    Odometry's twist (in ``child_frame_id``)."""
    with _atomic_bag(path, fmt) as (w, path):
        Odom = w.T("nav_msgs/msg/Odometry")
        TwC = w.T("geometry_msgs/msg/TwistWithCovariance")
        Tw = w.T("geometry_msgs/msg/Twist")
        for backend, tr in trajectories.items():
            topic = f"/vanav/{backend.replace('-', '_')}/odometry"
            R = quat_to_rot(tr.q)
            for k in range(len(tr)):
                t_ns = _ns(tr.t[k], tr.t0_ns)
                cov = np.zeros((6, 6))
                if tr.cov_pa is not None:
                    cov = tr.cov_pa[k]
                else:
                    cov[np.arange(3), np.arange(3)] = tr.sigma[k, 0:3] ** 2
                    cov[np.arange(3, 6), np.arange(3, 6)] = tr.sigma[k, 6:9] ** 2
                v_b = R[k].T @ tr.v[k]
                tcov = np.zeros((6, 6))
                tcov[np.arange(3), np.arange(3)] = tr.sigma[k, 3:6] ** 2
                twist = TwC(twist=Tw(linear=_vec3(w, v_b), angular=_vec3(w, [0.0, 0.0, 0.0])), covariance=tcov.reshape(36))
                w.write(topic, "nav_msgs/msg/Odometry", Odom(
                    header=w.header(t_ns, frame_id, topic), child_frame_id=child_frame_id,
                    pose=_pose_cov(w, tr.p[k], tr.q[k], cov), twist=twist), t_ns)
    return path
