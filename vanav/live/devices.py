"""Simulated devices that play a recorded or simulated mission in real time (or ``speed`` times
faster) over the sensors' own protocols on 127.0.0.1: the IMU as MAVLink ``HIGHRES_IMU``, the DVL
as an A50 TCP JSON server, and the camera's bundle poses as the vision worker delivers them
(with their exposure time, ``latency_s`` after it). ``vanav live --replay`` and the tests use them.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from vanav.dataset import Dataset
from vanav.live.a50 import SimulatedA50
from vanav.live.mav import SimulatedImu
from vanav.live.worker import Worker

__all__ = ["ReplayClock", "free_udp_port", "ReplayDevices"]


class ReplayClock:
    """Mission time ``t`` happens at wall time ``start + (t - t_first) / speed`` (monotonic clock)."""

    def __init__(self, t_first: float, speed: float = 1.0, lead_s: float = 0.3):
        self.t_first = float(t_first)
        self.speed = float(speed)
        self.start = time.monotonic() + lead_s

    def wall(self, t: float) -> float:
        return self.start + (t - self.t_first) / self.speed

    def sleep_until(self, t: float, stop: threading.Event | None = None) -> bool:
        """Wait for mission time ``t``; False if ``stop`` was set meanwhile."""
        dt = self.wall(t) - time.monotonic()
        if dt > 0:
            if stop is not None:
                return not stop.wait(dt)
            time.sleep(dt)
        return stop is None or not stop.is_set()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _PoseFeeder(Worker):
    """The camera worker's output for a replay: each bundle pose row handed to ``on_pose(row,
    arrival)`` ``latency_s`` after its exposure time."""

    def __init__(self, rows: np.ndarray, clock: ReplayClock, on_pose, latency_s: float, faults: dict | None = None):
        self.rows, self.clock, self.on_pose, self.latency_s = rows, clock, on_pose, latency_s
        self.faults = faults or {}
        super().__init__("sim-camera")
        self.sent = 0
        self.done = threading.Event()

    def _run(self):
        stall = self.faults.get("stall")
        for row in self.rows:
            if not self.clock.sleep_until(row[0] + self.latency_s, self._stop):
                break
            if stall and stall[0] <= row[0] < stall[1]:
                continue  # the camera stalled: no frames
            self.on_pose(row, time.monotonic())
            self.sent += 1
        self.done.set()


class ReplayDevices:
    """The mission's IMU, DVL and camera as simulated devices. ``imu_port``: where the IMU
    datagrams go (the runtime's ``udpin`` port); :attr:`a50_port`: the A50 server's port.
    ``faults`` per device: ``{"imu": {...}, "dvl": {...}, "camera": {...}}`` (see each device)."""

    def __init__(self, ds: Dataset, imu_port: int, speed: float = 1.0, on_pose=None, camera_latency_s: float = 0.06,
                 faults: dict | None = None, t_end: float | None = None):
        faults = faults or {}
        imu = ds.imu.data
        if t_end is not None:
            imu = imu[imu[:, 0] <= t_end]
        self.t_first, self.t_last = float(imu[0, 0]), float(imu[-1, 0])
        self.clock = ReplayClock(self.t_first, speed)
        self.imu = SimulatedImu(imu, ds.t0_ns, self.clock, imu_port, faults.get("imu"))
        self.a50 = None
        if ds.dvl is not None:
            d = ds.dvl
            alt = d["altitude"] if "altitude" in d else np.ones(len(d))
            rows = np.column_stack([d.t, d[["vx", "vy", "vz"]], d["valid"], alt])
            sigma = ds.suite.dvl.sigma_m_s if ds.suite.dvl is not None else 0.01
            self.a50 = SimulatedA50(rows[rows[:, 0] <= self.t_last], ds.t0_ns, self.clock, faults=faults.get("dvl"),
                                    sigma_m_s=sigma)
        self.camera = None
        if ds.tag_pose is not None and on_pose is not None:
            tp = ds.tag_pose.data
            self.camera = _PoseFeeder(tp[tp[:, 0] <= self.t_last], self.clock, on_pose, camera_latency_s,
                                      faults.get("camera"))

    @property
    def a50_port(self) -> int | None:
        return None if self.a50 is None else self.a50.port

    def start(self) -> "ReplayDevices":
        for dev in (self.a50, self.camera, self.imu):
            if dev is not None:
                dev.start()
        return self

    def finished(self) -> bool:
        return self.imu.done.is_set()

    def stop(self) -> None:
        for dev in (self.imu, self.a50, self.camera):
            if dev is not None:
                dev.stop()
