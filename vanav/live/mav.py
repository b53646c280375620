"""MAVLink (with pymavlink): the IMU as an autopilot or an IMU bridge sends it, vanav's estimate
as ``ODOMETRY`` for the vehicle's navigation system, and simulated peers of both on 127.0.0.1.

IMU messages read, in FRD axes as MAVLink defines them:

* ``HIGHRES_IMU``: ``time_usec``, ``xacc..zacc`` [m/s^2], ``xgyro..zgyro`` [rad/s];
* ``SCALED_IMU`` / ``SCALED_IMU2`` / ``SCALED_IMU3``: ``time_boot_ms``, accelerations [mG],
  rates [mrad/s] (converted: 1 mG = 9.80665e-3 m/s^2);
* ``RAW_IMU``: ``time_usec`` and the autopilot's raw values, taken in ArduPilot's units
  (mG and mrad/s) -- another autopilot's raw counts need its own scale.

The IMU's time is the filter's clock. ``ODOMETRY`` (MAVLink 2): frame ``MAV_FRAME_LOCAL_NED``,
child ``MAV_FRAME_BODY_FRD``; position, quaternion (w, x, y, z), body velocity and rates, the
upper triangles of the pose covariance (x, y, z, roll, pitch, yaw: the attitude error about the
NED axes) and of the velocity covariance (body axes), ``reset_counter`` (incremented at every
covariance reset), ``estimator_type`` ``MAV_ESTIMATOR_TYPE_VIO``.
"""

from __future__ import annotations

import os
import socket
import struct
import threading
import time

os.environ.setdefault("MAVLINK20", "1")  # ODOMETRY needs MAVLink 2

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from vanav.errors import InputError  # noqa: E402
from vanav.live._kernels import odometry_covariances  # noqa: E402
from vanav.live.worker import Worker  # noqa: E402

__all__ = ["ImuSample", "imu_from_message", "MavlinkImu", "OdometrySender", "SimulatedImu", "OdometryListener",
           "connection"]

G0 = 9.80665
IMU_TYPES = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU")
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, MAV_ESTIMATOR_TYPE_VIO = 1, 12, 3


def connection(url: str, source_system: int = 1, **kw):
    """A pymavlink connection on ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (MAVLink 2, common dialect)."""
    kind = url.split(":", 1)[0]
    if kind not in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        raise InputError(f"{url}: a MAVLink address is udpin:HOST:PORT or udpout:HOST:PORT")
    port = url.rsplit(":", 1)[-1]
    if not (port.isdigit() and 0 < int(port) < 65536) or url.count(":") < 2:
        raise InputError(f"{url}: the port must be a number from 1 to 65535 (udpin:HOST:PORT)")
    try:
        return mavutil.mavlink_connection(url, dialect="common", source_system=source_system, **kw)
    except (OSError, ValueError) as exc:
        raise InputError(f"{url}: cannot open ({exc})") from None


class ImuSample(tuple):
    """``(t_us, f (3), w (3))``: one IMU sample, time in microseconds of the IMU's clock."""


def imu_from_message(msg, boot_offset_us: int = 0):
    """``(t_us, f, w)`` of an IMU message in SI units, or None for another message."""
    kind = msg.get_type()
    if kind == "HIGHRES_IMU":
        return (int(msg.time_usec), np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float),
                np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float))
    if kind in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU"):
        t_us = int(msg.time_usec) if kind == "RAW_IMU" else int(msg.time_boot_ms) * 1000 + boot_offset_us
        return (t_us, np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float) * (G0 * 1e-3),
                np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float) * 1e-3)
    return None


_HIGHRES = struct.Struct("<Q13fHB")  # HIGHRES_IMU's payload in wire order (63 bytes)
_HIGHRES_ID, _HIGHRES_CRC_EXTRA = 105, 93
_MAV2_HEADER = struct.Struct("<BBBBBBBHB")  # STX, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)


def highres_imu_frame(seq: int, sysid: int, compid: int, t_us: int, f, w, fields_updated: int = 0b111111) -> bytes:
    """One MAVLink 2 ``HIGHRES_IMU`` frame (``f`` m/s^2, ``w`` rad/s, FRD; the rest zero), its
    payload's trailing zeros dropped as MAVLink 2 sends it."""
    payload = _HIGHRES.pack(int(t_us), *f, *w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, fields_updated, 0).rstrip(b"\0") or b"\0"
    head = _MAV2_HEADER.pack(0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid, _HIGHRES_ID, 0)
    frame = head + payload
    crc = _x25(np.frombuffer(frame, dtype=np.uint8), len(frame), _HIGHRES_CRC_EXTRA)
    return frame + struct.pack("<H", crc)


def parse_highres_imu(data: bytes):
    """``(t_us, f, w)`` when ``data`` is exactly one unsigned MAVLink 2 ``HIGHRES_IMU`` frame with
    a good checksum (what an IMU bridge sends, one per datagram), else None (for pymavlink's
    parser: MAVLink 1, signed frames, several frames, other messages, garbage)."""
    n = len(data)
    if n < 12 or data[0] != 0xFD or data[2] != 0 or n != 12 + data[1] or data[1] > 63:
        return None
    if data[7] != _HIGHRES_ID or data[8] != 0 or data[9] != 0:
        return None
    buf = np.frombuffer(data, dtype=np.uint8)
    if _x25(buf, n - 2, _HIGHRES_CRC_EXTRA) != data[n - 2] | (data[n - 1] << 8):
        return None
    v = _HIGHRES.unpack(data[10:n - 2].ljust(63, b"\0"))
    return v[0], np.array(v[1:4]), np.array(v[4:7])


class MavlinkImu(Worker):
    """Reads IMU messages from ``url`` (e.g. ``udpin:127.0.0.1:14550``) in a thread;
    ``on_sample(t_us, f, w, arrival_monotonic)`` for each. Bytes that are not MAVLink, and
    messages of other types, are counted.

    On ``udpin`` the datagrams are read from a socket of its own: one ``HIGHRES_IMU`` per datagram
    is decoded at once (:func:`parse_highres_imu`, checksum checked), anything else goes through
    pymavlink's parser; other connections (``udpout``, ``tcp``) are pymavlink's throughout."""

    def __init__(self, url: str, on_sample):
        self.sock = None
        self.conn = None
        kind, _, rest = url.partition(":")
        if kind == "udpin":
            from pymavlink.dialects.v20 import common as dialect

            connection(url).close()  # the address checked as for any MAVLink connection
            host, _, port = rest.rpartition(":")
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:  # room for a few seconds of a 1 kHz IMU should the reader ever pause
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            except OSError:
                pass
            try:
                self.sock.bind((host or "0.0.0.0", int(port)))
            except OSError as exc:
                self.sock.close()
                raise InputError(f"{url}: cannot listen there ({exc.strerror or exc})") from None
            self.sock.settimeout(0.1)
            self.mav = dialect.MAVLink(None)
            self.mav.robust_parsing = True
        else:
            self.conn = connection(url)
        self.on_sample = on_sample
        self.counts = {"samples": 0, "other": 0, "bad": 0, "nonfinite": 0}
        parse_highres_imu(highres_imu_frame(0, 1, 1, 0, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))  # compiled before samples come
        super().__init__("mavlink-imu")

    def _close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.conn is not None:
            self.conn.close()

    def _messages(self):
        """The next datagram's samples and messages: ``[(sample or None, message or None)]``."""
        if self.conn is not None:
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except Exception:  # a datagram pymavlink cannot parse
                self.counts["bad"] += 1
                return []
            return [] if msg is None else [(None, msg)]
        try:
            data = self.sock.recv(65536)
        except (socket.timeout, BlockingIOError):
            return []
        except OSError:
            return []
        s = parse_highres_imu(data)
        if s is not None:
            return [(s, None)]
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - whatever pymavlink raises on junk: counted
            self.counts["bad"] += 1
            return []
        return [(None, m) for m in msgs]

    def _run(self) -> None:
        while not self._stop.is_set():
            for s, msg in self._messages():
                if s is None:
                    if msg.get_type() == "BAD_DATA":
                        self.counts["bad"] += 1
                        continue
                    s = imu_from_message(msg)
                    if s is None:
                        self.counts["other"] += 1
                        continue
                if not (np.isfinite(s[1]).all() and np.isfinite(s[2]).all()):
                    self.counts["nonfinite"] += 1
                    continue
                self.counts["samples"] += 1
                try:
                    self.on_sample(s[0], s[1], s[2], time.monotonic())
                except Exception:  # noqa: BLE001 - a sample the runtime cannot use: counted, never fatal
                    self.counts["errors"] = self.counts.get("errors", 0) + 1


_ODOMETRY_ID, _ODOMETRY_CRC_EXTRA = 331, 91  # the common dialect's ODOMETRY and its CRC seed
_PAYLOAD = 233  # bytes: time_usec, 55 floats, frame_id, child_frame_id, reset_counter, estimator_type, quality
_F32_MAX = float(np.finfo(np.float32).max)


@njit(cache=True)
def odometry_fields(x, P, w_b, rate_var, out):
    """The 55 float fields of ``ODOMETRY`` (``p_n``; ``q`` w-x-y-z; body velocity ``R' v_n``;
    body rates ``w_b - b_gyro``; pose covariance ``[dp_n, R dtheta]`` and velocity covariance
    ``[R' P_v R, rate_var I]`` upper triangles, row-major) from the 16-state ``x``, its 15x15 error
    covariance ``P`` and the bias-uncorrected body rate ``w_b``, into ``out``."""
    R = np.empty((3, 3))
    Cp = np.empty((6, 6))
    Cv = np.empty((3, 3))
    odometry_covariances(x, P, R, Cp, Cv)
    for i in range(3):
        out[i] = x[i]
    for i in range(4):
        out[3 + i] = x[9 + i]
    for i in range(3):
        out[7 + i] = R[0, i] * x[3] + R[1, i] * x[4] + R[2, i] * x[5]
        out[10 + i] = w_b[i] - x[13 + i]
    k = 13
    for i in range(6):
        for j in range(i, 6):
            out[k] = Cp[i, j]
            k += 1
    for i in range(6):
        for j in range(i, 6):
            out[k] = Cv[i, j] if i < 3 and j < 3 else (rate_var if i == j else 0.0)
            k += 1


@njit(cache=True)
def _x25(buf, n, extra):
    """MAVLink's CRC-16/MCRF4XX of ``buf[1:n]`` (the frame after its STX) and the message's CRC seed."""
    crc = 0xFFFF
    for k in range(1, n + 1):
        b = buf[k] if k < n else extra
        tmp = (b ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True)
def odometry_frame(x, P, w_b, rate_var, t_us, reset_counter, seq, sysid, compid, fields, pay, pay_t, pay_f, frame):
    """One MAVLink 2 ``ODOMETRY`` frame of the state into ``frame`` (its length returned; -1: a
    field not representable as float32). ``pay`` is the payload buffer, ``pay_t`` / ``pay_f`` its
    uint64 and float32 views (the wire order: fields by size, extensions last). Trailing zero bytes
    of the payload are dropped, as MAVLink 2 sends it."""
    odometry_fields(x, P, w_b, rate_var, fields)
    for i in range(55):
        v = fields[i]
        if abs(v) > _F32_MAX and v == v and abs(v) != np.inf:
            return -1
        pay_f[i] = v
    pay_t[0] = t_us
    pay[228] = MAV_FRAME_LOCAL_NED
    pay[229] = MAV_FRAME_BODY_FRD
    pay[230] = reset_counter % 256
    pay[231] = MAV_ESTIMATOR_TYPE_VIO
    pay[232] = 100  # quality (int8), percent
    n = 233
    while n > 1 and pay[n - 1] == 0:
        n -= 1
    frame[0] = 0xFD
    frame[1] = n
    frame[2] = 0
    frame[3] = 0
    frame[4] = seq
    frame[5] = sysid
    frame[6] = compid
    frame[7] = _ODOMETRY_ID & 0xFF
    frame[8] = (_ODOMETRY_ID >> 8) & 0xFF
    frame[9] = _ODOMETRY_ID >> 16
    for i in range(n):
        frame[10 + i] = pay[i]
    crc = _x25(frame, 10 + n, _ODOMETRY_CRC_EXTRA)
    frame[10 + n] = crc & 0xFF
    frame[11 + n] = crc >> 8
    return 12 + n


class OdometrySender:
    """``ODOMETRY`` (MAVLink 2, common dialect) to ``url`` (``udpout:HOST:PORT``), one per
    :meth:`send_state`: the fields and the frame made by one compiled call (byte for byte what
    pymavlink packs: a test holds them equal), sent from a socket of its own -- the least work
    between an IMU sample's estimate and its ``ODOMETRY`` on the wire."""

    def __init__(self, url: str, source_system: int = 1, source_component: int = 197):  # VISUAL_INERTIAL_ODOMETRY
        kind, _, rest = url.partition(":")
        host, _, port = rest.rpartition(":")
        if kind != "udpout" or not host or not (port.isdigit() and 0 < int(port) < 65536):
            raise InputError(f"--mavlink-out {url}: give udpout:HOST:PORT (a port from 1 to 65535)")
        try:
            self.addr = socket.getaddrinfo(host, int(port), socket.AF_INET, socket.SOCK_DGRAM)[0][4]
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as exc:
            raise InputError(f"--mavlink-out {url}: cannot open ({exc.strerror or exc})") from None
        self.sysid, self.compid = int(source_system), int(source_component)
        self.seq = 0
        self.sent = 0
        self._fields = np.empty(55)
        self._pay = np.zeros(_PAYLOAD, dtype=np.uint8)
        self._pay_t = self._pay[0:8].view(np.uint64)
        self._pay_f = self._pay[8:228].view(np.float32)
        self._frame = np.zeros(12 + _PAYLOAD, dtype=np.uint8)
        self._view = memoryview(self._frame)

    def frame(self, t_us: int, x, P, w_b, rate_var: float, reset_counter: int) -> bytes:
        """The frame :meth:`send_state` sends (raises ValueError for a field beyond float32)."""
        n = odometry_frame(np.asarray(x, dtype=float), np.asarray(P, dtype=float), np.asarray(w_b, dtype=float),
                           float(rate_var), int(t_us), int(reset_counter), self.seq, self.sysid, self.compid,
                           self._fields, self._pay, self._pay_t, self._pay_f, self._frame)
        if n < 0:
            raise ValueError("ODOMETRY: a field is beyond float32's range")
        self.seq = (self.seq + 1) & 0xFF
        return self._view[:n]

    def send_named(self, t_boot_ms: int, values: dict) -> None:
        """``NAMED_VALUE_FLOAT`` per entry (names of up to 10 characters: ``hpl95_m``,
        ``trust_s``, ``alert``), as ground stations and autopilot scripts read named values."""
        from pymavlink.dialects.v20 import common as m

        mav = m.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        for name, value in values.items():
            mav.seq = self.seq
            frame = m.MAVLink_named_value_float_message(int(t_boot_ms) & 0xFFFFFFFF, name.encode()[:10],
                                                        float(value)).pack(mav)
            self.seq = (self.seq + 1) & 0xFF
            self.sock.sendto(frame, self.addr)

    def send_state(self, t_us: int, x, P, w_b, rate_var: float, reset_counter: int) -> None:
        """The estimate ``x``, ``P`` (16-state, 15x15) at ``t_us`` with the bias-uncorrected body
        rate ``w_b`` and the rate's variance."""
        self.sock.sendto(self.frame(t_us, x, P, w_b, rate_var, reset_counter), self.addr)
        self.sent += 1

    def close(self) -> None:
        self.sock.close()


class SimulatedImu(Worker):
    """Plays a dataset's IMU rows as ``HIGHRES_IMU`` (MAVLink 2, one frame per datagram, as an IMU
    bridge sends them) to 127.0.0.1:PORT, each at its time on ``clock``; ``faults``: ``{"gap": (t0,
    t1)}`` sends nothing in between, ``{"garbage_every": n}`` sends a datagram of junk after every
    n-th sample."""

    def __init__(self, rows: np.ndarray, t0_ns: int, clock, port: int, faults: dict | None = None):
        self.rows, self.t0_ns, self.clock = rows, t0_ns, clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", int(port))
        self.faults = faults or {}
        highres_imu_frame(0, 1, 1, 0, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0))  # compiled before the clock starts
        super().__init__("sim-imu")
        self.sent = 0
        self.done = threading.Event()

    def _close(self) -> None:
        self.sock.close()

    def _run(self) -> None:
        gap = self.faults.get("gap")
        every = int(self.faults.get("garbage_every", 0))
        rows = self.rows
        t_us = (self.t0_ns + np.round(rows[:, 0] * 1e9).astype(np.int64)) // 1000
        for i, row in enumerate(rows):
            if self._stop.is_set() or not self.clock.sleep_until(row[0], self._stop):
                break
            if gap and gap[0] <= row[0] < gap[1]:
                continue
            try:
                self.sock.sendto(highres_imu_frame(i, 1, 1, int(t_us[i]), row[1:4].tolist(), row[4:7].tolist()), self.addr)
                if every and (i + 1) % every == 0:
                    self.sock.sendto(b"\xfe\x09garbage-not-mavlink", self.addr)
            except OSError:  # the receiver's socket not there (yet or any more): as on a wire
                pass
            self.sent += 1
        self.done.set()


class OdometryListener(Worker):
    """Receives ``ODOMETRY`` on ``udpin:127.0.0.1:PORT`` (a port of its own choosing) in a thread:
    what the vehicle's navigation system would get (tests and ``--replay``)."""

    def __init__(self, port: int = 0):
        import socket

        if port == 0:  # a free port: bind, read it, release it for pymavlink
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
            s.close()
        self.port = port
        self.conn = connection(f"udpin:127.0.0.1:{port}")
        self.messages: list = []
        self.named: list = []  # (arrival, NAMED_VALUE_FLOAT)
        super().__init__("odometry-listener")

    def _close(self) -> None:
        self.conn.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type=["ODOMETRY", "NAMED_VALUE_FLOAT"], blocking=True, timeout=0.1)
            if msg is not None:
                (self.messages if msg.get_type() == "ODOMETRY" else self.named).append((time.monotonic(), msg))
