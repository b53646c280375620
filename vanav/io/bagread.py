"""Reading ROS1 / ROS2 (sqlite3, MCAP) bags of the recorded system into the stream model.

Header stamps, not receive times, are the measurement times; duplicate and out-of-order
messages are dropped per topic and reported. The RTK INS (``sbg_driver``) becomes the ``truth``
and ``rtk`` streams, its latitude and longitude mapped to NED with eqs. (6)-(9) about
``[site] origin_*``. Fixed-layout messages are decoded straight from their bytes.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from vanav.earth import llh_to_ned
from vanav.errors import DataWarning, InputError
from vanav.geometry import euler_to_quat, quat_to_rot, rot_to_quat
from vanav.io.rostypes import typestore
from vanav.io.salvage import salvage
from vanav.models.dvl import A50_BEAMS
from vanav.streams import STREAMS, TAG_COV_COLUMNS, Fault, Table, validate_rows
from vanav.suite import Suite

__all__ = ["read_bag", "BEAM_TOLERANCE_M_S", "TOPIC_TYPES"]

BEAM_TOLERANCE_M_S = 0.05  # reported velocity vs the beams' least-squares solution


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
        faults.append(Fault(f"{source}:{topic}", "a repeated header stamp", tuple(dup), "message"))
    if back:
        faults.append(Fault(f"{source}:{topic}", "a header stamp earlier than the previous one", tuple(back), "message"))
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


#: the message type vanav reads on each of the suite's ``[topics]``
TOPIC_TYPES = {"imu": "sensor_msgs/msg/Imu", "dvl": "waterlinked_a50_ros_driver/msg/DVL",
               "tag_pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
               "tag_detections": "apriltag_ros/msg/AprilTagDetectionArray",
               "rtk_nav": "sbg_driver/msg/SbgEkfNav", "rtk_euler": "sbg_driver/msg/SbgEkfEuler",
               "gnss": "sensor_msgs/msg/NavSatFix"}


def read_bag(path: str | os.PathLike, suite: Suite) -> tuple[dict[str, Table], list[Fault], int]:
    """Read a ROS1 ``.bag``, a ROS2 bag folder (sqlite3 or MCAP) or a bare ``.mcap`` / ``.db3``
    with the topics of ``suite.topics``: ``(streams, faults, t0_ns)``, the streams on the clock
    ``t0_ns`` (the suite's, else the first IMU stamp). :func:`vanav.load` makes the Dataset."""
    path = Path(path)
    src = str(path)
    topics = suite.topics
    reader = _open(path)
    faults: list[Fault] = []
    try:
        by_topic = _check_topics(reader, topics, src)

        def get(topic):
            return _collect(reader, by_topic[topic], topic, faults, src) if topic in by_topic else (np.zeros(0, np.int64), [])

        s_imu, imu = _read_imu(reader, by_topic, topics.imu, get, faults, src)
        t0 = suite.dataset.t0_ns if suite.dataset.t0_ns else int(s_imu[0])

        def secs(stamps):
            return (stamps - t0) / 1e9

        streams = {"imu": Table(("t", "ax", "ay", "az", "wx", "wy", "wz"), np.column_stack([secs(s_imu), imu]))}
        s_dvl, m_dvl = get(topics.dvl)
        if m_dvl:
            streams["dvl"] = Table(("t", "vx", "vy", "vz", "valid", "altitude", "fom"),
                                   np.column_stack([secs(s_dvl), _dvl_rows(m_dvl, faults, f"{src}:{topics.dvl}")]))
        s_tag, m_tag = get(topics.tag_pose)
        if m_tag:
            rows = np.asarray(_tag_rows(s_tag, m_tag, get, suite, src), dtype=float).reshape(len(m_tag), -1)
            columns = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "n_tags") + TAG_COV_COLUMNS
            if not np.any(rows[:, 8:]):  # ROS: an all-zero covariance is "not known" -- the suite's sigmas apply
                rows, columns = rows[:, :8], columns[:9]
            streams["tag_pose"] = Table(columns, np.column_stack([secs(s_tag), rows]))
        s_gnss, m_gnss = get(topics.gnss)
        if m_gnss:
            streams["gnss"] = Table(("t", "lat_deg", "lon_deg", "alt_m", "sigma_m"), np.column_stack([
                secs(s_gnss), [[m.latitude, m.longitude, m.altitude,
                                math.sqrt(max(m.position_covariance[0], 0.0)) or float("nan")] for m in m_gnss]]))
        rtk = _rtk_rows(reader, by_topic, topics, faults, src, suite)
        if rtk is not None:
            streams["rtk"] = streams["truth"] = Table(("t", "n", "e", "d", "vn", "ve", "vd", "qw", "qx", "qy", "qz"),
                                                      np.column_stack([secs(rtk[0]), rtk[1]]))
    except InputError:
        raise
    except Exception as exc:  # a truncated or corrupt bag: say so, with the topic counts read so far
        raise InputError(f"{src}: the bag ends early or is corrupt ({type(exc).__name__}: {exc})") from None
    finally:
        reader.close()
    return _validated(streams, faults, suite, src), faults, t0


def _validated(streams: dict[str, Table], faults: list[Fault], suite: Suite, src: str) -> dict[str, Table]:
    """Every stream through the stream model's row checks, exactly as a CSV file's (rows are
    numbered by message in their topic, duplicates already dropped)."""
    topic = {"imu": suite.topics.imu, "dvl": suite.topics.dvl, "tag_pose": suite.topics.tag_pose,
             "gnss": suite.topics.gnss, "truth": suite.topics.rtk_nav, "rtk": suite.topics.rtk_nav}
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


def _check_topics(reader, topics, src: str) -> dict:
    """The bag's connections by topic, after checking that the IMU topic is there and that every
    topic vanav reads has the type it reads it as."""
    by_topic: dict = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    if topics.imu not in by_topic:
        raise InputError(f"{src}: required topic {topics.imu} missing (topics in the bag: {', '.join(sorted(by_topic)) or 'none'})")
    for c in reader.connections:
        if c.msgtype not in reader.typestore.types:
            raise InputError(f"{src}: topic {c.topic}: unknown message type {c.msgtype} and no definition in the bag")
    expected = {getattr(topics, key): want for key, want in TOPIC_TYPES.items()}
    for c in reader.connections:
        want = expected.get(c.topic)
        if want is not None and c.msgtype != want:
            raise InputError(f"{src}: topic {c.topic} has type {c.msgtype}, vanav reads it as {want} (see [topics])")
    # a sensor whose topic is not there is left out: say so, it may be a misspelt [topics] entry
    present = {k: getattr(topics, k) for k in ("dvl", "tag_pose", "gnss")}
    if not any(c.msgtype == TOPIC_TYPES["imu"] for c in reader.connections if c.topic != topics.imu):
        for key, topic in present.items():
            if topic not in by_topic:
                others = [t for t, cs in by_topic.items() if cs[0].msgtype == TOPIC_TYPES[key]]
                if others:
                    warnings.warn(f"{src}: no topic {topic} ([topics] {key}), but {', '.join(sorted(others))} has its "
                                  f"type {TOPIC_TYPES[key]}: the {key} stream is left out (set [topics] {key})",
                                  DataWarning, stacklevel=4)
    return by_topic


def _read_imu(reader, by_topic, topic: str, get, faults: list, src: str):
    """``(stamps, [f(3), w(3)] rows)`` of the IMU topic, decoded from the bytes where the layout allows."""
    fast = _collect_fixed(reader, by_topic[topic], faults, src)
    if fast is not None:
        s_imu, f = fast
        acc, gyr = f["linear_acceleration"], f["angular_velocity"]
    else:
        s_imu, m_imu = get(topic)
        acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in m_imu])
        gyr = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in m_imu])
    if s_imu.size == 0:
        raise InputError(f"{src}: topic {topic}: no messages")
    return s_imu, np.column_stack([acc, gyr])


def _dvl_rows(msgs, faults: list, source: str) -> list:
    """``[vx, vy, vz, valid, altitude, fom]`` per A50 report; valid only with all four beams
    locked and the reported velocity consistent with the beams' least-squares solution."""
    rows = []
    inconsistent = []
    for i, m in enumerate(msgs):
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
        faults.append(Fault(source, "a velocity inconsistent with its beams (marked invalid)", tuple(inconsistent), "message"))
    return rows


def _tag_rows(stamps, msgs, get, suite: Suite, src: str) -> list:
    """``[x, y, z, qw, qx, qy, qz, n_tags, cov(21)]`` per bundle pose, as ``T_cam^tag``; the tag
    count from the detections topic at the same stamp."""
    topics = suite.topics
    s_det, m_det = get(topics.tag_detections)
    det_count = {int(s): len(m.detections) for s, m in zip(s_det, m_det)}
    n_default = suite.tags.min_tags if suite.tags else 2
    if not det_count:
        warnings.warn(f"{src}: no {topics.tag_detections}; assuming {n_default} tags in every bundle pose",
                      DataWarning, stacklevel=4)
    iu = np.triu_indices(6)
    rows = []
    for s, m in zip(stamps, msgs):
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
    return rows


def _rtk_rows(reader, by_topic, topics, faults: list, src: str, suite: Suite):
    """``(stamps, [n, e, d, vn, ve, vd, qw, qx, qy, qz] rows)`` of the RTK INS, each navigation
    solution paired with the attitude within 20 ms; None without both topics."""
    nav = _read_rtk(reader, by_topic, topics, faults, src)
    if nav is None:
        return None
    s_nav, vel, llh, s_eul, ang = nav
    mu0, l0, h0 = suite.site.origin_rad()
    j = np.clip(np.searchsorted(s_eul, s_nav), 0, len(s_eul) - 1)
    jm = np.clip(j - 1, 0, len(s_eul) - 1)
    j = np.where(np.abs(s_eul[jm] - s_nav) < np.abs(s_eul[j] - s_nav), jm, j)
    ok = np.abs(s_eul[j] - s_nav) <= 20_000_000  # an attitude within 20 ms
    if not np.any(ok):
        return None
    p = llh_to_ned(np.radians(llh[ok, 0]), np.radians(llh[ok, 1]), llh[ok, 2], mu0, l0, h0)
    a = ang[j[ok]]
    q = euler_to_quat(a[:, 0], a[:, 1], a[:, 2])
    return s_nav[ok], np.column_stack([p, vel[ok], q])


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


