"""The Water Linked DVL A50's TCP JSON protocol: the client vanav reads it with, and a simulated
A50 that speaks it (for tests and ``vanav live --replay``).

The A50 serves newline-terminated JSON objects on TCP port 16171. A ``"type": "velocity"`` report
holds ``vx, vy, vz`` [m/s] in the DVL's frame (x forward, y right, z down), ``fom`` [m/s],
``covariance`` (3x3, (m/s)^2), ``altitude`` [m], ``velocity_valid``, ``status``,
``time_of_validity`` and ``time_of_transmission`` (Unix microseconds) and ``transducers`` (per beam:
``id, velocity, distance, rssi, nsd, beam_valid``). ``position_local`` (the A50's own dead
reckoning) and ``response`` objects are not used. A malformed line, an unknown field or a
non-finite number is counted, never fatal; a dropped connection is retried with backoff.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vanav.live.worker import Worker
from vanav.models.dvl import A50_BEAMS, _TILT

__all__ = ["A50_PORT", "DvlReport", "parse_report", "A50Client", "SimulatedA50", "report_json"]

A50_PORT = 16171
_KNOWN = {"time", "vx", "vy", "vz", "fom", "covariance", "altitude", "transducers", "velocity_valid", "status",
          "format", "type", "time_of_validity", "time_of_transmission"}
_BEAM_KEYS = ("id", "velocity", "distance", "rssi", "nsd", "beam_valid")


@dataclass
class DvlReport:
    """One velocity report: ``t_us`` its time of validity (Unix microseconds), the velocity, the
    A50's own validity, altitude, figure of merit, covariance and beams ``(id, velocity, distance,
    rssi, nsd, valid)``."""

    t_us: int
    v: np.ndarray
    velocity_valid: bool
    altitude: float
    fom: float
    covariance: np.ndarray | None
    beams: list
    status: int = 0
    t_transmit_us: int = 0


@dataclass
class Counts:
    """What a DVL connection saw: reports, malformed lines, unknown fields, ignored objects,
    non-finite reports, connections and drops."""

    reports: int = 0
    malformed: int = 0
    unknown_fields: int = 0
    ignored: int = 0
    nonfinite: int = 0
    connects: int = 0
    drops: int = 0
    extra: dict = field(default_factory=dict)


def _int64(v) -> int:
    """An integer field that fits int64, else 0 (a diagnostic field, not worth a report)."""
    return int(v) if isinstance(v, int) and not isinstance(v, bool) and -2**63 < v < 2**63 else 0


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def parse_report(line: bytes | str, counts: Counts) -> DvlReport | None:
    """One line of the protocol: a :class:`DvlReport`, or None (counted) for anything else."""
    try:
        obj = json.loads(line)
    except (ValueError, UnicodeDecodeError, RecursionError):
        counts.malformed += 1
        return None
    if not isinstance(obj, dict):
        counts.malformed += 1
        return None
    kind = obj.get("type")
    if kind != "velocity":
        counts.ignored += 1  # position_local, response, anything newer
        return None
    try:
        v = [obj["vx"], obj["vy"], obj["vz"]]
        t_us = obj["time_of_validity"]
        valid = obj.get("velocity_valid", False)
        altitude = obj.get("altitude", -1.0)
        fom = obj.get("fom", 0.0)
        if not isinstance(t_us, int) or isinstance(t_us, bool) or not 0 < t_us < 2**62 or not isinstance(valid, bool) \
                or not all(_number(x) for x in (*v, altitude, fom)):
            raise TypeError
        if not _finite(*v, altitude, fom):
            counts.nonfinite += 1
            return None
        cov = obj.get("covariance")
        if cov is not None and not (isinstance(cov, list) and len(cov) == 3 and
                                    all(isinstance(r, list) and len(r) == 3 and all(_number(x) for x in r) for r in cov)):
            cov = None  # not a 3x3 of numbers: the report's covariance is not used
        cov = np.asarray(cov, dtype=float) if cov is not None else None
        if cov is not None and not np.all(np.isfinite(cov)):
            cov = None
        beams = []
        for b in obj.get("transducers", []):
            if not isinstance(b, dict) or any(k not in b for k in _BEAM_KEYS) or not _finite(b["velocity"], b["distance"]) \
                    or not (isinstance(b["id"], int) and 0 <= b["id"] < 256):
                raise TypeError
            beams.append((int(b["id"]), float(b["velocity"]), float(b["distance"]), float(b["rssi"]), float(b["nsd"]),
                          bool(b["beam_valid"])))
    except (KeyError, TypeError, ValueError):
        counts.malformed += 1
        return None
    counts.reports += 1
    counts.unknown_fields += len(set(obj) - _KNOWN)
    return DvlReport(int(t_us), np.array(v, dtype=float), valid, float(altitude), float(fom), cov, beams,
                     _int64(obj.get("status", 0)), _int64(obj.get("time_of_transmission", 0)))


class A50Client(Worker):
    """Reads velocity reports from an A50 at ``host:port`` in a thread; ``on_report(report,
    arrival_monotonic)`` for each. Reconnects with exponential backoff (0.1 s doubling to 2 s)
    when the connection fails or drops; :meth:`stop` ends it."""

    def __init__(self, host: str, port: int, on_report, timeout_s: float = 0.5):
        self.host, self.port = host, int(port)
        self.on_report = on_report
        self.timeout_s = timeout_s
        self.counts = Counts()
        super().__init__("a50-client")
        self.connected = False
        self._skipping = False

    def _run(self) -> None:
        backoff = 0.1
        while not self._stop.is_set():
            try:
                with socket.create_connection((self.host, self.port), timeout=self.timeout_s) as sock:
                    sock.settimeout(self.timeout_s)
                    self.connected = True
                    self.counts.connects += 1
                    backoff = 0.1
                    self._read(sock)
            except OSError:
                pass
            if self.connected:
                self.counts.drops += 1
            self.connected = False
            self._stop.wait(backoff)
            backoff = min(2.0 * backoff, 2.0)

    def _read(self, sock) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                data = sock.recv(65536)
            except socket.timeout:
                continue
            if not data:
                return  # the A50 closed the connection
            buf += data
            *lines, buf = buf.split(b"\n")
            if len(buf) > 1 << 20:  # a line that never ends: one malformed line, skipped to its end
                if not self._skipping:
                    self.counts.malformed += 1
                self._skipping = True
                buf = b""
            elif lines and self._skipping:
                self._skipping = False
                lines = lines[1:]  # the rest of the overlong line
            now = time.monotonic()
            for ln in lines:
                if ln.strip():
                    rep = parse_report(ln, self.counts)
                    if rep is not None:
                        try:
                            self.on_report(rep, now)
                        except Exception:  # noqa: BLE001 - a report the runtime cannot use: counted, never fatal
                            self.counts.malformed += 1


def report_json(t_us: int, v, valid: bool, altitude: float, fom: float = 0.002, cov=None, beams=None) -> str:
    """A velocity report as the A50 writes it, with the four beams the velocity implies, or the
    given ``beams`` (``(velocities (4), lock flags (4))``: a ping some beams lost)."""
    v = np.asarray(v, dtype=float)
    bv, bok = (A50_BEAMS @ v, [valid] * 4) if beams is None else beams
    beams = [{"id": k, "velocity": float(bv[k]) if bok[k] else 0.0, "distance": float(max(altitude, 0.0) / math.cos(_TILT)),
              "rssi": -40.0, "nsd": -90.0, "beam_valid": bool(bok[k])} for k in range(4)]
    cov = np.eye(3) * fom * fom if cov is None else np.asarray(cov)
    return json.dumps({"time": 100.0, "vx": float(v[0]), "vy": float(v[1]), "vz": float(v[2]), "fom": float(fom),
                       "covariance": cov.tolist(), "altitude": float(altitude), "transducers": beams,
                       "velocity_valid": bool(valid), "status": 0, "format": "json_v3.1", "type": "velocity",
                       "time_of_validity": int(t_us), "time_of_transmission": int(t_us) + 1000})


class SimulatedA50(Worker):
    """A TCP server on 127.0.0.1 that plays a dataset's DVL rows as A50 velocity reports, each at
    its time on ``clock`` (a :class:`vanav.live.devices.ReplayClock`), to one client at a time.
    ``faults``: ``{"drop_at": [t, ...]}`` closes the connection at those times (the client must
    reconnect), ``{"garbage_every": n}`` writes a malformed line after every n-th report,
    ``{"clock_jump": (t, dt)}`` stamps the reports from ``t`` on ``dt`` seconds off."""

    def __init__(self, rows: np.ndarray, t0_ns: int, clock, port: int = 0, faults: dict | None = None,
                 sigma_m_s: float = 0.01):
        self.rows = rows
        self.sigma = float(sigma_m_s)  # the covariance it reports: the mission's DVL noise
        self.t0_ns = t0_ns
        self.clock = clock
        self.faults = faults or {}
        self._srv = socket.create_server(("127.0.0.1", port))
        self._srv.settimeout(0.2)
        self.port = self._srv.getsockname()[1]
        super().__init__("sim-a50")
        self.sent = 0
        self.done = threading.Event()

    def _close(self) -> None:
        self._srv.close()

    def _run(self) -> None:
        i = 0
        drops = sorted(self.faults.get("drop_at", []))
        every = int(self.faults.get("garbage_every", 0))
        while i < len(self.rows) and not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except socket.timeout:
                continue
            with conn:
                while i < len(self.rows) and not self._stop.is_set():
                    row = self.rows[i]
                    if drops and row[0] >= drops[0]:
                        drops.pop(0)
                        break  # the connection drops; the rows until the client is back are lost
                    if not self.clock.sleep_until(row[0], self._stop):
                        return
                    t_us = (self.t0_ns + int(round(row[0] * 1e9))) // 1000
                    jump = self.faults.get("clock_jump")
                    if jump and row[0] >= jump[0]:
                        t_us += int(round(jump[1] * 1e6))
                    alt = float(row[5]) if row.size > 5 else 1.0
                    beams = (row[6:10], row[10:14] > 0.5) if row.size >= 14 else None  # the dataset's own beams
                    line = report_json(t_us, row[1:4], bool(row[4]), alt, fom=self.sigma, beams=beams) + "\n"
                    if every and (i + 1) % every == 0:
                        line += '{"type": "velocity", "vx": 0.1, "vy": \n'
                    try:
                        conn.sendall(line.encode())
                    except OSError:
                        break
                    self.sent += 1
                    i += 1
        self.done.set()
