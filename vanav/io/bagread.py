"""Reading ROS1 / ROS2 (sqlite3, MCAP) bags of the recorded system into the stream model.

Header stamps, not receive times, are the measurement times; duplicate and out-of-order
messages are dropped per topic and reported. The RTK INS (``sbg_driver``) becomes the ``truth``
and ``rtk`` streams, its latitude and longitude mapped to NED with eqs. (6)-(9) about
``[site] origin_*``. Fixed-layout messages are decoded straight from their bytes.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from vanav.earth import llh_to_ned
from vanav.errors import DataWarning, InputError
from vanav.geometry import FRD_FLU, NED_ENU, euler_to_quat, quat_to_rot, rot_to_quat
from vanav.io.rostypes import typestore
from vanav.io.salvage import salvage
from vanav.models.dvl import A50_BEAMS
from vanav.streams import (QUAT_NORM_TOL, REFERENCE_SIGMA_COLUMNS, STREAMS, TAG_CORNER_COLUMNS, TAG_COV_COLUMNS, Fault, Table,
                           validate_rows)
from vanav.suite import Suite

__all__ = ["read_bag", "read_poses", "list_topics", "POSE_TYPES", "BagInfo", "BEAM_TOLERANCE_M_S", "TOPIC_TYPES", "ros_to_ned"]

_IU3, _IU6 = np.triu_indices(3), np.triu_indices(6)  # upper-triangle indices of the covariances

BEAM_TOLERANCE_M_S = 0.05  # reported velocity vs the beams' least-squares solution


def _stamp_ns(msg) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def _in_order(stamps: np.ndarray, topic: str, faults: list, source: str, keys=None) -> np.ndarray:
    """Keep-mask of messages in recording order whose header stamp is after the last kept one;
    repeated and backward stamps are reported as faults (message indices). With ``keys`` (one per
    message, e.g. the bundle a pose is of) a repeated stamp is kept when its key is new at it."""
    keep = np.ones(stamps.size, dtype=bool)
    last = -(2**62)
    at_last: set = set()
    dup, back = [], []
    for i, st in enumerate(stamps.tolist()):
        if st == last:
            if keys is not None and keys[i] not in at_last:
                at_last.add(keys[i])
                continue
            keep[i] = False
            dup.append(i)
        elif st < last:
            keep[i] = False
            back.append(i)
        else:
            last = st
            at_last = {keys[i]} if keys is not None else set()
    if dup:
        faults.append(Fault(f"{source}:{topic}", "a repeated header stamp", tuple(dup), "message"))
    if back:
        faults.append(Fault(f"{source}:{topic}", "a header stamp earlier than the previous one", tuple(back), "message"))
    return keep


def _raw_messages(reader, conns):
    """The raw messages of ``conns`` in file order, from one pass over the bag (cached) that
    reads only the topics vanav uses (``reader._vanav_wanted``; an image topic is never read)."""
    cache = getattr(reader, "_vanav_cache", None)
    if cache is None:
        cache = {}
        wanted = getattr(reader, "_vanav_wanted", None)
        for conn, _, raw in (reader.messages(connections=wanted) if wanted else reader.messages()):
            cache.setdefault(id(conn) if not hasattr(conn, "id") else conn.id, []).append((conn, raw))
        reader._vanav_cache = cache
    out = []
    for c in conns:
        out.extend(cache.get(id(c) if not hasattr(c, "id") else c.id, []))
    return out


def _collect(reader, conns, name: str, faults: list, source: str, key=None):
    """Messages of one topic ordered by header stamp; duplicates and out-of-order dropped
    (``key(msg)``: messages of one stamp with different keys are not duplicates)."""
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
    keep = _in_order(stamps, conns[0].topic, faults, source, None if key is None else [key(m) for m in msgs])
    return stamps[keep], [m for m, k in zip(msgs, keep) if k]



# Fixed-layout messages (everything after the header has a fixed size) are decoded straight from
# their bytes with numpy: per-message deserialization is slow from Python, and a 3-minute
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
    try:
        bag = salvage(path, typestore)
    except Exception:
        return None
    if bag.end != bag.size or not bag.connections or any(c.msgtype not in bag.typestore.types for c in bag.connections):
        return None
    return bag


def _salvaged(path: Path, exc: Exception):
    """A bag the indexed reader refused: read what is intact, or stop with one line."""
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


#: the message types vanav reads on each of the suite's ``[topics]`` (the recorded system's first)
TOPIC_TYPES: dict[str, tuple[str, ...]] = {
    "imu": ("sensor_msgs/msg/Imu",),
    "dvl": ("waterlinked_a50_ros_driver/msg/DVL", "dvl_msgs/msg/DVL", "marine_acoustic_msgs/msg/Dvl",
            "geometry_msgs/msg/TwistWithCovarianceStamped",
            "geometry_msgs/msg/TwistStamped"),
    "tag_pose": ("geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/PoseStamped"),
    "tag_detections": ("apriltag_ros/msg/AprilTagDetectionArray",),
    "tag_corners": ("apriltag_msgs/msg/AprilTagDetectionArray",),
    "rtk_nav": ("sbg_driver/msg/SbgEkfNav",),
    "rtk_euler": ("sbg_driver/msg/SbgEkfEuler",),
    "gnss": ("sensor_msgs/msg/NavSatFix",),
    "reference": ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"),
}


@dataclass
class BagInfo:
    """What a bag holds: ``topics`` rows ``(topic, type, messages, use)`` (``use`` the stream
    vanav reads it as, or ``""``), and what the IMU messages say of themselves."""

    topics: list = field(default_factory=list)
    imu_frame_id: str = ""
    imu_variances: tuple | None = None  # (accel, gyro) per-sample variances the messages report

    def table(self) -> str:
        if not self.topics:
            return "  (no topics)"
        w = max(len(t[0]) for t in self.topics)
        wt = max(len(t[1]) for t in self.topics)
        return "\n".join(f"  {t:{w}s}  {ty:{wt}s} {n:7d}  {('read as ' + use) if use else 'not used'}"
                         for t, ty, n, use in self.topics)


def read_bag(path: str | os.PathLike, suite: Suite) -> tuple[dict[str, Table], list[Fault], int, BagInfo]:
    """Read a ROS1 ``.bag``, a ROS2 bag folder (sqlite3 or MCAP) or a bare ``.mcap`` / ``.db3``
    with the topics of ``suite.topics``, each in any of its :data:`TOPIC_TYPES` (detected from
    the bag): ``(streams, faults, t0_ns, info)``, the streams on the clock ``t0_ns`` (the suite's,
    else the first IMU stamp). Topics not asked for are not read, whatever their type.
    :func:`vanav.load` makes the Dataset."""
    path = Path(path)
    src = str(path)
    topics = suite.topics
    reader = _open(path)
    faults: list[Fault] = []
    info = BagInfo()
    try:
        more = [(t, k) for c in range(1, len(suite.cameras)) for t, k in zip(suite.camera_topics(c)[1:], ("tag_pose", "tag_detections"))]
        more += [(suite.corner_topic(c), "tag_corners") for c in range(1, len(suite.cameras))]
        by_topic, use = _check_topics(reader, topics, src, more)
        info.topics = _topic_rows(by_topic, use)
        reader._vanav_wanted = [c for t in use for c in by_topic[t]]

        def get(topic, key=None):
            if topic not in by_topic:
                return np.zeros(0, np.int64), []
            return _collect(reader, by_topic[topic], topic, faults, src, key)

        def kind(topic):
            return by_topic[topic][0].msgtype if topic in by_topic else ""

        s_imu, imu = _read_imu(reader, by_topic, topics.imu, get, faults, src, suite, info)
        t0 = suite.dataset.t0_ns if suite.dataset.t0_ns else int(s_imu[0])

        def secs(stamps):
            return (stamps - t0) / 1e9

        streams = {"imu": Table(("t", "ax", "ay", "az", "wx", "wy", "wz"), np.column_stack([secs(s_imu), imu]))}
        s_dvl, m_dvl = get(topics.dvl)
        if m_dvl:
            cols, rows = _dvl_rows(m_dvl, kind(topics.dvl), faults, f"{src}:{topics.dvl}", topics.frames)
            streams["dvl"] = Table(("t", *cols), np.column_stack([secs(s_dvl), rows]))
        several = suite.tags is not None and len(suite.tags.bundles) > 1  # a frame's poses of several bundles
        cams = len(suite.cameras) > 1  # the bundle poses of each camera on its own topic
        stamps, rows = [], []
        for c in range(max(1, len(suite.cameras))):
            _, topic, det_topic = suite.camera_topics(c)
            s_tag, m_tag = get(topic, (lambda m: str(m.header.frame_id)) if several else None)
            if m_tag:
                keep, r = _tag_rows(s_tag, m_tag, get(det_topic), suite, src, faults, topic, det_topic)
                if not r:
                    continue
                stamps.append(s_tag[keep])
                rows.append(np.column_stack([np.asarray(r, dtype=float).reshape(len(r), -1), np.full(len(r), c)]))
        if rows:
            s_tag, rows = np.concatenate(stamps), np.concatenate(rows)
            order = np.lexsort((rows[:, 29], rows[:, 30], s_tag))  # by stamp, camera, bundle
            s_tag, rows = s_tag[order], rows[order]
            columns = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "n_tags") + TAG_COV_COLUMNS
            index = rows[:, 29:31]
            rows = rows[:, :29]
            if not np.any(rows[:, 8:]):  # ROS: an all-zero covariance is "not known" -- the suite's sigmas apply
                rows, columns = rows[:, :8], columns[:9]
            if several:
                rows, columns = np.column_stack([rows, index[:, 0]]), columns + ("bundle",)
            if cams:
                rows, columns = np.column_stack([rows, index[:, 1]]), columns + ("camera",)
            if len(rows):
                streams["tag_pose"] = Table(columns, np.column_stack([secs(s_tag), rows]))
        corners = [_corner_rows(secs(s), m, c, faults, f"{src}:{suite.corner_topic(c)}")
                   for c in range(max(1, len(suite.cameras))) for s, m in [get(suite.corner_topic(c))] if m]
        if corners:
            rows = np.concatenate(corners)
            rows = rows[np.lexsort((rows[:, 1], rows[:, -1], rows[:, 0]))]  # by time, camera, id
            columns = ("t", "id") + TAG_CORNER_COLUMNS
            if cams:
                columns += ("camera",)
            else:
                rows = rows[:, :-1]
            if len(rows):
                streams["tag_detections"] = Table(columns, rows)
        s_gnss, m_gnss = get(topics.gnss)
        if m_gnss:
            g = _gnss_table(secs(s_gnss), m_gnss, faults, f"{src}:{topics.gnss}")
            if len(g):
                streams["gnss"] = g
            else:
                warnings.warn(f"{src}:{topics.gnss}: no fix in any of its {len(m_gnss)} messages (status -1): the gnss "
                              "stream is left out", DataWarning, stacklevel=2)
        if topics.reference:
            s_ref, m_ref = get(topics.reference)
            if not m_ref:
                raise InputError(f"{src}: [topics] reference = {topics.reference!r}: no such topic with messages "
                                 f"(topics: {', '.join(sorted(by_topic))})")
            streams["truth"] = _reference_table(secs(s_ref), m_ref, kind(topics.reference), topics.frames,
                                                f"{src}:{topics.reference}")
        else:
            rtk = _rtk_rows(reader, by_topic, topics, faults, src, suite)
            if rtk is not None:
                streams["rtk"] = streams["truth"] = Table(_RTK_COLUMNS, np.column_stack([secs(rtk[0]), rtk[1]]))
    except InputError:
        raise
    except Exception as exc:  # a truncated or corrupt bag: say so, with the topic counts read so far
        raise InputError(f"{src}: the bag ends early or is corrupt ({type(exc).__name__}: {exc})") from None
    finally:
        reader.close()
    return _validated(streams, faults, suite, src), faults, t0, info


def _validated(streams: dict[str, Table], faults: list[Fault], suite: Suite, src: str) -> dict[str, Table]:
    """Every stream through the stream model's row checks, exactly as a CSV file's (rows are
    numbered by message in their topic, duplicates already dropped)."""
    topic = {"imu": suite.topics.imu, "dvl": suite.topics.dvl, "tag_pose": suite.topics.tag_pose,
             "tag_detections": suite.topics.tag_corners,
             "gnss": suite.topics.gnss, "truth": suite.topics.reference or suite.topics.rtk_nav, "rtk": suite.topics.rtk_nav}
    out = {}
    for name, tab in streams.items():
        if name == "truth" and "rtk" in out:  # one table, the RTK INS, serves as both
            out[name] = out["rtk"]
            continue
        limits = suite.imu.sensor_range() if name == "imu" else None
        out[name], fl = validate_rows(STREAMS[name], tab.columns, tab.data, np.arange(len(tab)), f"{src}:{topic[name]}",
                                      imu_limits=limits, row_word="message")
        faults.extend(fl)
    return out


def _open(path: Path):
    """A reader over the bag: one sequential scan for a complete ROS1 bag, rosbags' reader
    otherwise, and the salvaged intact part of a bag that reader refuses."""
    reader = _scan_ros1(path) if path.suffix == ".bag" else None
    if reader is None:
        try:
            reader = AnyReader([path], default_typestore=typestore(1 if path.suffix == ".bag" else 2))
            reader.open()
        except Exception as exc:
            reader = _salvaged(path, exc)
    return reader


def _by_topic(reader) -> dict:
    by_topic: dict = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    return by_topic


def _topic_rows(by_topic: dict, use: dict) -> list:
    """``BagInfo.topics``: ``(topic, type, messages, stream read as)`` per topic."""
    return [(t, cs[0].msgtype, sum(getattr(c, "msgcount", 0) or 0 for c in cs), use.get(t, ""))
            for t, cs in sorted(by_topic.items())]


def _check_topics(reader, topics, src: str, more=()) -> tuple[dict, dict]:
    """``(connections by topic, {topic: stream it is read as})`` after checking that the IMU
    topic is there and that every topic vanav reads has a type it reads it as; the other
    topics are not looked at."""
    by_topic = _by_topic(reader)

    def typed(kinds):
        return sorted(t for t, cs in by_topic.items() if cs[0].msgtype in kinds)

    if topics.imu not in by_topic:
        alt = typed(TOPIC_TYPES["imu"])
        hint = f"; {', '.join(alt)} has type sensor_msgs/msg/Imu: set [topics] imu = {alt[0]!r}" if alt else ""
        raise InputError(f"{src}: required topic {topics.imu} ([topics] imu) missing (topics in the bag: "
                         f"{', '.join(sorted(by_topic)) or 'none'}){hint}")
    use = {}
    for key, kinds in TOPIC_TYPES.items():
        topic = getattr(topics, key)
        if not topic or topic not in by_topic:
            continue
        for c in by_topic[topic]:
            if c.msgtype not in kinds:
                raise InputError(f"{src}: topic {topic} ([topics] {key}) has type {c.msgtype}; vanav reads {key} from "
                                 f"{' or '.join(kinds)} (map another topic in [topics] {key})")
            if c.msgtype not in reader.typestore.types:
                raise InputError(f"{src}: topic {topic}: no definition of {c.msgtype} in the bag")
        use[topic] = key
    for topic, key in more:  # the bundle poses of the second and later cameras
        if topic in by_topic:
            bad = [c.msgtype for c in by_topic[topic] if c.msgtype not in TOPIC_TYPES[key]]
            if bad:
                raise InputError(f"{src}: topic {topic} (a [[camera]] {key} topic) has type {bad[0]}; vanav reads "
                                 f"{key} from {' or '.join(TOPIC_TYPES[key])}")
            use[topic] = key
    # a sensor whose topic is not there is left out: say so, it may be a misspelt [topics] entry
    for key in ("dvl", "tag_pose", "gnss"):
        topic = getattr(topics, key)
        if topic not in by_topic:
            others = [t for t in typed(TOPIC_TYPES[key]) if t not in use]
            if others:
                warnings.warn(f"{src}: no topic {topic} ([topics] {key}), but {', '.join(others)} has a type vanav "
                              f"reads as {key}: the {key} stream is left out (set [topics] {key} = {others[0]!r})",
                              DataWarning, stacklevel=4)
    return by_topic, use


def _read_imu(reader, by_topic, topic: str, get, faults: list, src: str, suite: Suite, info: BagInfo):
    """``(stamps, [f(3), w(3)] rows)`` of the IMU topic, decoded from the bytes where the layout
    allows; the messages' frame_id checked against ``[imu] frame_id`` and their covariances kept."""
    fast = _collect_fixed(reader, by_topic[topic], faults, src)
    if fast is not None:
        s_imu, f = fast
        acc, gyr = f["linear_acceleration"], f["angular_velocity"]
        acc_cov, gyr_cov = f["linear_acceleration_covariance"], f["angular_velocity_covariance"]
        raws = _raw_messages(reader, by_topic[topic][:1])
        first = reader.deserialize(raws[0][1], raws[0][0].msgtype) if raws else None
    else:
        s_imu, m_imu = get(topic)
        acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in m_imu])
        gyr = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in m_imu])
        acc_cov = np.array([np.asarray(m.linear_acceleration_covariance, float) for m in m_imu]).reshape(-1, 9)
        gyr_cov = np.array([np.asarray(m.angular_velocity_covariance, float) for m in m_imu]).reshape(-1, 9)
        first = m_imu[0] if m_imu else None
    if s_imu.size == 0:
        raise InputError(f"{src}: topic {topic}: no messages")
    info.imu_frame_id = str(first.header.frame_id) if first is not None else ""
    want = suite.imu.frame_id
    if want and info.imu_frame_id != want:
        raise InputError(f"{src}: topic {topic}: frame_id {info.imu_frame_id!r}, but [imu] frame_id is {want!r} (the frame "
                         "[imu] rotation_rpy_deg is given for): set [imu] frame_id and rotation_rpy_deg for this IMU")
    va, vg = np.median(acc_cov[:, [0, 4, 8]], axis=0), np.median(gyr_cov[:, [0, 4, 8]], axis=0)
    if np.all(va > 0) and np.all(vg > 0) and np.all(np.isfinite(va)) and np.all(np.isfinite(vg)):
        info.imu_variances = (float(np.mean(va)), float(np.mean(vg)))
    return s_imu, np.column_stack([acc, gyr])


def _dvl_rows(msgs, msgtype: str, faults: list, source: str, frames: str = "auto") -> tuple[tuple[str, ...], list]:
    """``(columns, rows)`` of the dvl stream from DVL messages of ``msgtype``: velocity in the
    DVL's frame, ``valid`` only with bottom lock on all four beams (the A50 drivers' messages,
    their velocity checked against the beams' least-squares solution where beams are reported),
    and altitude and figure of merit where the type has them. A twist is valid when finite
    (a covariance whose first element is -1 marks it invalid, the ROS convention); its axes are
    REP-103's (FLU, made FRD here) unless its frame name holds ``frd`` (or ``[topics] frames =
    "ned"``); then ``[dvl] rotation_rpy_deg`` takes it into the body frame."""
    covs = []  # each sample's 3x3 covariance where the type carries one
    if msgtype.startswith("geometry_msgs/"):
        rows = []
        _, axes = frame_convention("", msgs[0].header.frame_id or "dvl", frames)
        flip = np.array([1.0, -1.0, -1.0]) if axes == "flu" else np.ones(3)
        for m in msgs:
            tw = m.twist.twist if msgtype.endswith("WithCovarianceStamped") else m.twist
            v = (np.array([tw.linear.x, tw.linear.y, tw.linear.z]) * flip).tolist()
            cov0 = float(m.twist.covariance[0]) if msgtype.endswith("WithCovarianceStamped") else 0.0
            rows.append([*v, 1.0 if np.all(np.isfinite(v)) and cov0 != -1.0 else 0.0])
            if msgtype.endswith("WithCovarianceStamped"):
                C = np.asarray(m.twist.covariance, dtype=float).reshape(6, 6)[:3, :3]
                covs.append(flip[:, None] * C * flip[None, :])
        marked = sum(1 for r in rows if r[3] == 0.0)
        if marked:
            warnings.warn(f"{source}: {marked} of {len(rows)} twists marked invalid (covariance[0] = -1, the ROS mark of a "
                          "velocity not measured): not used", DataWarning, stacklevel=4)
        return _with_covariance(("vx", "vy", "vz", "valid"), rows, covs)
    rows = []
    inconsistent = []
    beam_rows = []  # per message: 4 beam velocities and 4 lock flags (NaN, 0 where not reported)
    for i, m in enumerate(msgs):
        v = np.array([m.velocity.x, m.velocity.y, m.velocity.z])
        if msgtype == "marine_acoustic_msgs/msg/Dvl":
            valid = bool(m.beam_velocities_valid) and int(m.num_good_beams) == 4
            cov = np.asarray(m.velocity_covar, dtype=float)
            fom = math.sqrt(max(cov[0], cov[4], cov[8])) if np.all(cov[[0, 4, 8]] > 0) else 0.0
            rows.append([*v, 1.0 if valid else 0.0, m.altitude if valid else -1.0, fom])
            covs.append(cov.reshape(3, 3))
            continue
        if msgtype == "dvl_msgs/msg/DVL":
            c = np.asarray(m.covariance, dtype=float)
            covs.append(c.reshape(3, 3) if c.size == 9 else None)
        valid = bool(m.velocity_valid)
        beams = list(m.beams)
        br = [math.nan] * 4 + [0.0] * 4
        for b in beams:
            if 0 <= int(b.id) < 4:
                br[int(b.id)], br[4 + int(b.id)] = float(b.velocity), 1.0 if b.valid else 0.0
        beam_rows.append(br)
        if beams:
            valid = valid and len(beams) == 4 and all(b.valid for b in beams)
            if valid:
                bv = np.array([b.velocity for b in sorted(beams, key=lambda b: b.id)])
                v_ls = np.linalg.lstsq(A50_BEAMS, bv, rcond=None)[0]
                if np.linalg.norm(v_ls - v) > BEAM_TOLERANCE_M_S:
                    valid = False
                    inconsistent.append(i)
                    br[4:] = [0.0] * 4  # neither the velocity nor its beams: the ping contradicts itself
        rows.append([*v, 1.0 if valid else 0.0, m.altitude, m.fom])
    if inconsistent:
        faults.append(Fault(source, "a velocity inconsistent with its beams (marked invalid, beams and all; the rows kept)",
                            tuple(inconsistent), "message", kept=True))
    cols, rows = _with_covariance(("vx", "vy", "vz", "valid", "altitude", "fom"), rows, covs)
    # the beams join the stream where some ping lost only some of them (a partial lock, used beam by beam)
    if any(r[3] == 0.0 and 0 < sum(b[4:]) for r, b in zip(rows, beam_rows)):
        from vanav.streams import BEAM_COLUMNS

        cols, rows = cols + BEAM_COLUMNS, [list(r) + b for r, b in zip(rows, beam_rows)]
    return cols, rows


def _with_covariance(cols: tuple, rows: list, covs: list) -> tuple[tuple, list]:
    """The rows with each sample's covariance (upper triangle) when every sample has a usable one:
    finite, not all zero, no -1 ("not known") in front; else without (the suite's sigma applies)."""
    if not covs or len(covs) != len(rows):
        return cols, rows
    usable = [c is not None and np.all(np.isfinite(c)) and np.any(c) and c[0, 0] != -1.0 for c in covs]
    if not all(usable):
        return cols, rows
    valid = [r[3] == 1.0 for r in rows]
    with np.errstate(invalid="ignore"):
        pd = [np.linalg.eigvalsh(0.5 * (c + c.T))[0] > 0 for c in covs]
    if not all(p for p, v in zip(pd, valid) if v):
        n = sum(1 for p, v in zip(pd, valid) if v and not p)
        warnings.warn(f"DVL covariances not positive definite in {n} of {sum(valid)} valid samples (e.g. only the "
                      "first element filled): not used, [dvl] sigma_m_s applies", DataWarning, stacklevel=4)
        return cols, rows
    from vanav.streams import DVL_COV_COLUMNS

    iu = _IU3
    return cols + DVL_COV_COLUMNS, [list(r) + [float(v) for v in np.asarray(c)[iu]] for r, c in zip(rows, covs)]


def _gnss_table(t: np.ndarray, msgs, faults: list, source: str) -> Table:
    """``gnss`` rows of NavSatFix messages: fixes with ``status.status`` below 0 (no fix) are
    dropped and counted; ``sigma_m`` from the position covariance where its type is known."""
    keep = np.array([int(m.status.status) >= 0 for m in msgs], dtype=bool)
    if not np.all(keep):
        faults.append(Fault(source, "no fix (status -1)", tuple(np.flatnonzero(~keep).tolist()), "message"))
    rows = []
    for m in msgs:
        cov = np.asarray(m.position_covariance, dtype=float)
        known = int(m.position_covariance_type) > 0 and cov[0] > 0 and cov[4] > 0
        rows.append([m.latitude, m.longitude, m.altitude, math.sqrt(0.5 * (cov[0] + cov[4])) if known else float("nan")])
    rows = np.asarray(rows, dtype=float).reshape(-1, 4)[keep]
    cols = ("t", "lat_deg", "lon_deg", "alt_m", "sigma_m")
    if np.all(np.isnan(rows[:, 3])):
        return Table(cols[:4], np.column_stack([t[keep], rows[:, :3]]))
    return Table(cols, np.column_stack([t[keep], rows]))




def frame_convention(parent: str, child: str, setting: str = "auto") -> tuple[str, str]:
    """``(world, body)`` axes of a ROS pose: ``("ned", "frd")`` or ``("enu", "flu")``. ``setting``
    ``"ned"`` / ``"enu"`` says so for every topic; ``"auto"`` reads the frame names: a name holding
    ``ned`` (``frd``) is NED (FRD), any other follows REP-103/105 (``map``, ``odom``: ENU;
    ``base_link``: FLU)."""
    if setting in ("ned", "enu"):
        return (setting, "frd" if setting == "ned" else "flu")
    world = "ned" if "ned" in parent.lower() else "enu"
    body = "frd" if "frd" in child.lower() else ("flu" if child else ("frd" if world == "ned" else "flu"))
    return world, body


def ros_to_ned(p, q, world: str, body: str, v_body=None):
    """Position, attitude (``q_b^n``, scalar first) and, given ``v_body``, the NED velocity of
    ROS poses in ``world``/``body`` axes (see :func:`frame_convention`), as vanav's NED/FRD."""
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    bad = ~(np.abs(np.linalg.norm(q, axis=1) - 1.0) <= QUAT_NORM_TOL)
    q = np.where(bad[:, None], np.nan, q)  # not a rotation: the row becomes NaN, dropped by the row checks
    R = quat_to_rot(q)
    if world == "enu":
        p = p @ NED_ENU.T
        R = NED_ENU @ R
    if body == "flu":
        R = R @ FRD_FLU
    q_n = rot_to_quat(R)
    if v_body is None:
        return p, q_n, None
    v = np.asarray(v_body, dtype=float).reshape(-1, 3)
    if body == "flu":
        v = v @ FRD_FLU.T
    return p, q_n, np.einsum("nij,nj->ni", quat_to_rot(q_n), v)


def _reference_table(t: np.ndarray, msgs, msgtype: str, setting: str, source: str) -> Table:
    """The ``truth`` stream (the evaluation reference) from Odometry or pose messages: NED
    position and velocity, ``q_b^n``; a pose without a twist gets the velocity of its positions'
    central differences."""
    pose = [m.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else m.pose for m in msgs]
    p = [[x.position.x, x.position.y, x.position.z] for x in pose]
    q = [[x.orientation.w, x.orientation.x, x.orientation.y, x.orientation.z] for x in pose]
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    near = np.abs(norm - 1.0) <= QUAT_NORM_TOL  # a float32 driver's rounding: made exact; the others the row checks drop
    q[near] = q[near] / norm[near, None]
    child = msgs[0].child_frame_id if msgtype == "nav_msgs/msg/Odometry" else ""
    world, body = frame_convention(msgs[0].header.frame_id, child, setting)
    if msgtype == "nav_msgs/msg/Odometry":
        vb = [[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs]
        p, q, v = ros_to_ned(p, q, world, body, vb)
    else:
        p, q, _ = ros_to_ned(p, q, world, body)
        v = np.column_stack([np.gradient(p[:, i], t) for i in range(3)]) if len(t) > 1 else np.full((len(t), 3), np.nan)
    cols = ("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz")
    data = np.column_stack([t, p, v, q])
    if msgtype != "geometry_msgs/msg/PoseStamped":  # the pose covariance, as vanav's [dp_n, dtheta] (body)
        C = np.array([np.asarray(m.pose.covariance, dtype=float).reshape(6, 6) for m in msgs])
        if np.any(np.nan_to_num(C)):  # all zeros: none reported
            with np.errstate(invalid="ignore"):
                asym = np.max(np.abs(C - np.swapaxes(C, 1, 2)), axis=(1, 2)) > 1e-9 * np.max(np.abs(C), axis=(1, 2))
            if np.any(asym):
                warnings.warn(f"{source}: {int(asym.sum())} message(s) with a pose covariance that is not symmetric: "
                              "the mean of it and its transpose used", DataWarning, stacklevel=4)
                C = 0.5 * (C + np.swapaxes(C, 1, 2))
            W = NED_ENU if world == "enu" else np.eye(3)
            Rt = np.swapaxes(quat_to_rot(np.nan_to_num(q)), 1, 2)
            J = np.zeros((len(t), 6, 6))
            J[:, 0:3, 0:3] = W
            J[:, 3:6, 3:6] = Rt @ W  # about the parent's axes -> about the body's
            C = J @ C @ np.swapaxes(J, 1, 2)
            iu = _IU6
            from vanav.streams import TRAJECTORY_COV_COLUMNS

            cols, data = cols + TRAJECTORY_COV_COLUMNS, np.column_stack([data, C[:, iu[0], iu[1]]])
    return Table(cols, data)


def _corner_rows(t: np.ndarray, msgs: list, camera: int, faults: list, src: str) -> np.ndarray:
    """``tag_detections`` rows ``[t, id, u0, v0, ..., u3, v3, camera]`` of one camera's
    ``apriltag_msgs/AprilTagDetectionArray`` messages (times ``t``); a tag ID seen twice in one
    frame (two tags printed with one ID, or a misread) is ambiguous: both left out, counted."""
    rows, twice = [], []
    for i, (tm, m) in enumerate(zip(t.tolist(), msgs)):
        ids = [int(d.id) for d in m.detections]
        for d in m.detections:
            if ids.count(int(d.id)) > 1:
                twice.append(i)
                continue
            rows.append([tm, float(d.id), *(v for p in d.corners for v in (p.x, p.y)), float(camera)])
    if twice:
        faults.append(Fault(src, "a tag ID seen twice in one frame (those detections left out; the others kept)",
                            tuple(sorted(set(twice))), "message", kept=True))
    return np.array(rows, dtype=float).reshape(-1, 11)


def _tag_rows(stamps, msgs, detections, suite: Suite, src: str, faults: list, topic: str,
              det_topic: str) -> tuple[np.ndarray, list]:
    """``(kept, rows)``: the indices of the bundle poses read and ``[x, y, z, qw, qx, qy, qz,
    n_tags, cov(21), bundle]`` for each, as ``T_cam^tag``; the tag count from the detections
    topic at the same stamp (a pose without one, where the topic has others, is left out and
    counted: Algorithm 1 needs the count).

    With several ``[[tags.bundle]]`` the pose's ``frame_id`` names its bundle (as apriltag_ros
    names a bundle's frame), the tag count is that of the bundle's IDs among the detections, and a
    pose of an unknown frame is a fault (skipped, counted)."""
    s_det, m_det = detections
    # named bundles ([[tags.bundle]], even one): a pose's frame_id must name its bundle
    several = suite.tags is not None and bool(suite.tags.bundle)
    names = {b.name: i for i, b in enumerate(suite.tags.bundles)} if several else {}
    det_ids = {int(s): [int(i) for d in m.detections for i in np.atleast_1d(d.id)] for s, m in zip(s_det, m_det)}
    if several:
        ids_of = [set(b.layout) for b in suite.tags.bundles]
        det_count = {(s, b): sum(i in ids_of[b] for i in ids) for s, ids in det_ids.items() for b in range(len(ids_of))}
    else:
        frames = sorted({str(m.header.frame_id) for m in msgs})
        if len(frames) > 1:  # poses of several bundles, read as of the one the suite has: the wrong docks
            raise InputError(f"{src}: topic {topic}: bundle poses in {len(frames)} frames ({', '.join(frames[:4])}) but the "
                             "suite has one bundle ([tags.layout]): give a [[tags.bundle]] for each, named as its frame_id")
        layout = set(suite.tags.bundles[0].layout) if suite.tags is not None else set()
        mine = any(i in layout for ids in det_ids.values() for i in ids)
        # the detections of the suite's tags (all of them when none is: the IDs say nothing)
        det_count = {int(s): (sum(any(int(i) in layout for i in np.atleast_1d(d.id)) for d in m.detections) if mine
                              else len(m.detections)) for s, m in zip(s_det, m_det)}
    n_default = suite.tags.min_tags if suite.tags else 2
    if not det_count:
        warnings.warn(f"{src}: no {det_topic}; assuming {n_default} tags in every bundle pose of {topic}",
                      DataWarning, stacklevel=4)
    iu = _IU6
    rows, kept, unknown, uncounted = [], [], [], []
    for k, (s, m) in enumerate(zip(stamps, msgs)):
        b = 0
        if several:
            b = names.get(str(m.header.frame_id))
            if b is None:
                unknown.append(k)
                continue
        if det_count and int(s) not in det_ids:  # its detections lost (a truncated bag): Algorithm 1 cannot count
            uncounted.append(k)
            continue
        kept.append(k)
        with_cov = hasattr(m.pose, "covariance")  # PoseWithCovarianceStamped; a PoseStamped has none
        pose = m.pose.pose if with_cov else m.pose
        p, o = pose.position, pose.orientation
        t_vec = np.array([p.x, p.y, p.z])
        q = np.array([o.w, o.x, o.y, o.z])
        cov = np.asarray(m.pose.covariance, dtype=float).reshape(6, 6) if with_cov else np.zeros((6, 6))
        if suite.topics.tag_pose_convention == "bundle_in_camera":
            R = quat_to_rot(q / np.linalg.norm(q))
            t_vec = -R.T @ t_vec
            q = rot_to_quat(R.T)
        n = det_count.get((int(s), b) if several else int(s), n_default)
        rows.append([*t_vec, *q, n, *cov[iu], b])
    if unknown:
        frames = sorted({str(msgs[k].header.frame_id) for k in unknown})
        faults.append(Fault(f"{src}:{topic}", f"a frame_id that names no [[tags.bundle]] ({', '.join(map(repr, frames[:3]))})",
                            tuple(unknown), "message"))
    if uncounted:
        faults.append(Fault(f"{src}:{topic}", f"no {det_topic} message at its stamp (its tag count unknown)",
                            tuple(uncounted), "message"))
    return np.asarray(kept, dtype=np.int64), rows


#: the columns of the RTK INS as :func:`_rtk_rows` gives them (after ``t``): pose, velocity and reported accuracy
_RTK_COLUMNS = STREAMS["rtk"].required + sum(REFERENCE_SIGMA_COLUMNS, ())


def _rtk_rows(reader, by_topic, topics, faults: list, src: str, suite: Suite):
    """``(stamps, [n, e, d, vn, ve, vd, qw, qx, qy, qz, sn, se, sd, svn, sve, svd, sroll, spitch,
    syaw] rows)`` of the RTK INS, each navigation solution paired with the attitude within 20 ms,
    with the 1-sigma accuracies it reports; None without both topics."""
    nav = _read_rtk(reader, by_topic, topics, faults, src)
    if nav is None:
        return None
    s_nav, nav_f, s_eul, eul_f = nav
    mu0, l0, h0 = suite.site.origin_rad()
    j = np.clip(np.searchsorted(s_eul, s_nav), 0, len(s_eul) - 1)
    jm = np.clip(j - 1, 0, len(s_eul) - 1)
    j = np.where(np.abs(s_eul[jm] - s_nav) < np.abs(s_eul[j] - s_nav), jm, j)
    ok = np.abs(s_eul[j] - s_nav) <= 20_000_000  # an attitude within 20 ms
    if not np.any(ok):
        return None
    llh = nav_f["position"][ok]
    p = llh_to_ned(np.radians(llh[:, 0]), np.radians(llh[:, 1]), llh[:, 2], mu0, l0, h0)
    a = eul_f["angle"][j[ok]]
    q = euler_to_quat(a[:, 0], a[:, 1], a[:, 2])
    # position_accuracy is (latitude, longitude, altitude) in metres: north, east, down
    acc = [nav_f["position_accuracy"][ok], nav_f["velocity_accuracy"][ok], eul_f["accuracy"][j[ok]]]
    return s_nav[ok], np.column_stack([p, nav_f["velocity"][ok], q, *acc])


def _read_rtk(reader, by_topic, topics, faults, src):
    """``(nav stamps, nav fields, euler stamps, euler fields)`` or None; the fields by name
    (``velocity``, ``position`` (lat, lon, alt), ``velocity_accuracy``, ``position_accuracy``;
    ``angle``, ``accuracy``)."""
    if topics.rtk_nav not in by_topic or topics.rtk_euler not in by_topic:
        return None
    nav = _collect_fixed(reader, by_topic[topics.rtk_nav], faults, src)
    eul = _collect_fixed(reader, by_topic[topics.rtk_euler], faults, src)

    def vec(msgs, name):
        return np.array([[getattr(m, name).x, getattr(m, name).y, getattr(m, name).z] for m in msgs]).reshape(-1, 3)

    if nav is None:
        s, msgs = _collect(reader, by_topic[topics.rtk_nav], topics.rtk_nav, faults, src)
        nav = (s, {k: vec(msgs, k) for k in ("velocity", "position", "velocity_accuracy", "position_accuracy")})
    if eul is None:
        s, msgs = _collect(reader, by_topic[topics.rtk_euler], topics.rtk_euler, faults, src)
        eul = (s, {k: vec(msgs, k) for k in ("angle", "accuracy")})
    if nav[0].size == 0 or eul[0].size == 0:
        return None
    return nav[0], nav[1], eul[0], eul[1]




def list_topics(path: str | os.PathLike) -> BagInfo:
    """The bag's topics with their types and message counts (what ``vanav info`` lists)."""
    path = Path(path)
    reader = _open(path)
    try:
        return BagInfo(_topic_rows(_by_topic(reader), {}))
    finally:
        reader.close()


def _rtk_reference(reader, topic: str, faults: list, src: str, suite: Suite | None) -> Table:
    """The RTK INS of a bag as a reference: ``topic`` (SbgEkfNav) with the attitude topic of the
    suite's ``[topics] rtk_euler``, with the accuracies it reports (``sn..syaw``)."""
    if suite is None or suite.site.origin_lat_deg is None:
        raise InputError(f"{src}: topic {topic} is an RTK INS in latitude and longitude: give a suite with [site] "
                         "origin_lat_deg, origin_lon_deg and origin_alt_m (the NED origin) to compare with it")
    topics = dataclasses.replace(suite.topics, rtk_nav=topic)
    by_topic = _by_topic(reader)
    if topics.rtk_euler not in by_topic:
        raise InputError(f"{src}: no attitude topic {topics.rtk_euler} beside {topic} ([topics] rtk_euler)")
    reader._vanav_wanted = by_topic[topic] + by_topic[topics.rtk_euler]
    rtk = _rtk_rows(reader, by_topic, topics, faults, src, suite)
    if rtk is None:
        raise InputError(f"{src}: {topic} and {topics.rtk_euler}: no navigation solution with an attitude within 20 ms")
    tab = Table(_RTK_COLUMNS, np.column_stack([rtk[0] / 1e9, rtk[1]]))
    out, fl = validate_rows(STREAMS["rtk"], tab.columns, tab.data, np.arange(len(tab)), f"{src}:{topic}", row_word="message")
    for f in faults + fl:
        warnings.warn(f.message(), DataWarning, stacklevel=3)
    return out


#: the types a single topic may have to be read as poses (:func:`read_poses`)
POSE_TYPES = TOPIC_TYPES["reference"] + ("sensor_msgs/msg/NavSatFix",)


def read_poses(path: str | os.PathLike, topic: str, frames: str = "auto", suite: Suite | None = None) -> Table:
    """One topic of a bag as a reference-like table on the epoch clock (``t`` in seconds since
    1970): ``t,n,e,d,vn,ve,vd,qw,qx,qy,qz`` from Odometry or poses (axes by ``frames``, see
    :func:`frame_convention`), ``t,n,e,d`` from NavSatFix (NED about ``[site] origin_*``)."""
    path = Path(path)
    src = str(path)
    reader = _open(path)
    faults: list[Fault] = []
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            have = sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections if c.msgtype in POSE_TYPES)
            raise InputError(f"{src}: no topic {topic} (pose topics in the bag: {', '.join(have) or 'none'})")
        kind = conns[0].msgtype
        if kind == "sbg_driver/msg/SbgEkfNav":  # an RTK INS: its navigation and attitude topics together
            return _rtk_reference(reader, topic, faults, src, suite)
        if kind not in POSE_TYPES:
            raise InputError(f"{src}: topic {topic} has type {kind}; vanav reads poses from {' or '.join(POSE_TYPES)}"
                             " or an sbg_driver SbgEkfNav")
        reader._vanav_wanted = conns
        stamps, msgs = _collect(reader, conns, topic, faults, src)
    finally:
        reader.close()
    if not msgs:
        raise InputError(f"{src}: topic {topic}: no messages")
    t = stamps / 1e9
    if kind == "sensor_msgs/msg/NavSatFix":
        if suite is None or suite.site.origin_lat_deg is None:
            raise InputError(f"{src}: topic {topic} holds GNSS fixes: give a suite with [site] origin_lat_deg, "
                             "origin_lon_deg and origin_alt_m (the NED origin) to compare with them")
        g = _gnss_table(t, msgs, faults, f"{src}:{topic}")
        if len(g) == 0:
            raise InputError(f"{src}: topic {topic}: no fix in any of its {len(msgs)} messages (status -1)")
        mu0, l0, h0 = suite.site.origin_rad()
        p = llh_to_ned(np.radians(g["lat_deg"]), np.radians(g["lon_deg"]), g["alt_m"], mu0, l0, h0)
        # the receiver's reported accuracy (ENU covariance diagonal -> NED 1-sigma), per fix: unknown
        # (NaN, no NEES there) where its type is 0 or a variance not above 0; the row checks (soft)
        # count those and any that cannot be squared
        fixed = [m for m in msgs if int(m.status.status) >= 0]
        var = np.array([np.asarray(m.position_covariance, dtype=float)[[4, 0, 8]] for m in fixed]).reshape(-1, 3)
        known = np.array([int(m.position_covariance_type) > 0 for m in fixed], dtype=bool)
        usable = known & np.all(var > 0, axis=1)  # (NaN is not above 0)
        tab = Table(("t", "n", "e", "d"), np.column_stack([g.t, p]))
        if var.shape[0] == len(tab) and np.any(known):  # reported, even if none of it usable: unknown
            sig = np.where(usable[:, None], np.sqrt(np.where(usable[:, None], var, 1.0)), np.nan)
            tab = Table(tab.columns + ("sn", "se", "sd"), np.column_stack([tab.data, sig]))
        spec = dataclasses.replace(STREAMS["position"], soft=(("sn", "se", "sd"),))
    else:
        tab = _reference_table(t, msgs, kind, frames, f"{src}:{topic}")
        spec = STREAMS["truth"]
    out, fl = validate_rows(spec, tab.columns, tab.data, np.arange(len(tab)), f"{src}:{topic}", row_word="message")
    for f in faults + fl:
        warnings.warn(f.message(), DataWarning, stacklevel=2)
    return out
