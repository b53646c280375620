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
import threading
import time

os.environ.setdefault("MAVLINK20", "1")  # ODOMETRY needs MAVLink 2

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from vanav.errors import InputError  # noqa: E402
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


class MavlinkImu(Worker):
    """Reads IMU messages from ``url`` (e.g. ``udpin:127.0.0.1:14550``) in a thread;
    ``on_sample(t_us, f, w, arrival_monotonic)`` for each. Bytes that are not MAVLink, and
    messages of other types, are counted."""

    def __init__(self, url: str, on_sample):
        self.conn = connection(url)
        import socket as _socket

        port = getattr(self.conn, "port", None)
        if port is not None:
            try:  # room for a few seconds of a 1 kHz IMU should the reader ever pause
                port.setsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF, 4 << 20)
            except OSError:
                pass
        self.on_sample = on_sample
        self.counts = {"samples": 0, "other": 0, "bad": 0, "nonfinite": 0}
        super().__init__("mavlink-imu")

    def _close(self) -> None:
        self.conn.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except Exception:  # a datagram pymavlink cannot parse
                self.counts["bad"] += 1
                continue
            if msg is None:
                continue
            if msg.get_type() == "BAD_DATA":
                self.counts["bad"] += 1
                continue
            s = imu_from_message(msg)
            if s is None:
                self.counts["other"] += 1
                continue
            if not (np.all(np.isfinite(s[1])) and np.all(np.isfinite(s[2]))):
                self.counts["nonfinite"] += 1
                continue
            self.counts["samples"] += 1
            try:
                self.on_sample(s[0], s[1], s[2], time.monotonic())
            except Exception:  # noqa: BLE001 - a sample the runtime cannot use: counted, never fatal
                self.counts["errors"] = self.counts.get("errors", 0) + 1


_IU = np.triu_indices(6)


def _upper(C: np.ndarray) -> list[float]:
    return np.asarray(C, dtype=float)[_IU].tolist()


class OdometrySender:
    """``ODOMETRY`` to ``url`` (``udpout:HOST:PORT``), one per :meth:`send`."""

    def __init__(self, url: str):
        if not url.startswith("udpout:"):
            raise InputError(f"--mavlink-out {url}: give udpout:HOST:PORT")
        self.conn = connection(url, source_system=1, source_component=197)  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
        self.sent = 0

    def send(self, t_us: int, p, q, v_b, w_b, pose_cov: np.ndarray, vel_cov: np.ndarray, reset_counter: int) -> None:
        p, v_b, w_b = np.asarray(p, float).tolist(), np.asarray(v_b, float).tolist(), np.asarray(w_b, float).tolist()
        self.conn.mav.odometry_send(int(t_us), MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
                                    np.asarray(q, float).tolist(), v_b[0], v_b[1], v_b[2], w_b[0], w_b[1], w_b[2],
                                    _upper(pose_cov), _upper(vel_cov),
                                    int(reset_counter) % 256, MAV_ESTIMATOR_TYPE_VIO, 100)
        self.sent += 1

    def close(self) -> None:
        self.conn.close()


class SimulatedImu(Worker):
    """Plays a dataset's IMU rows as ``HIGHRES_IMU`` to ``udpout:127.0.0.1:PORT``, each at its time
    on ``clock``; ``faults``: ``{"gap": (t0, t1)}`` sends nothing in between, ``{"garbage_every":
    n}`` sends a datagram of junk after every n-th sample."""

    def __init__(self, rows: np.ndarray, t0_ns: int, clock, port: int, faults: dict | None = None):
        self.rows, self.t0_ns, self.clock = rows, t0_ns, clock
        self.conn = connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.faults = faults or {}
        super().__init__("sim-imu")
        self.sent = 0
        self.done = threading.Event()

    def _close(self) -> None:
        self.conn.close()

    def _run(self) -> None:
        gap = self.faults.get("gap")
        every = int(self.faults.get("garbage_every", 0))
        for i, row in enumerate(self.rows):
            if self._stop.is_set() or not self.clock.sleep_until(row[0], self._stop):
                break
            if gap and gap[0] <= row[0] < gap[1]:
                continue
            t_us = (self.t0_ns + int(round(row[0] * 1e9))) // 1000
            self.conn.mav.highres_imu_send(t_us, *(float(v) for v in row[1:7]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                           0b111111)
            self.sent += 1
            if every and (i + 1) % every == 0:
                self.conn.write(b"\xfe\x09garbage-not-mavlink")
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
        super().__init__("odometry-listener")

    def _close(self) -> None:
        self.conn.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type="ODOMETRY", blocking=True, timeout=0.1)
            if msg is not None:
                self.messages.append((time.monotonic(), msg))
