"""Simulated devices that play a recorded or simulated mission in real time (or ``speed`` times
faster) over the sensors' own protocols on 127.0.0.1: the IMU as MAVLink ``HIGHRES_IMU``, the DVL
as an A50 TCP JSON server, and the camera's bundle poses as the vision worker delivers them
(with their exposure time, ``latency_s`` after it). ``vanav live --replay`` and the tests use them.

:class:`ReplayDevices` runs them in a process of their own, as the vehicle's hardware is outside
the navigation process: nothing of the playing competes for the live process's interpreter, and
the poses come back through a queue as the camera worker's do.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import socket
import threading
import time

import numpy as np

from vanav.dataset import Dataset
from vanav.live.a50 import SimulatedA50
from vanav.live.mav import SimulatedImu
from vanav.live.worker import Worker, ignore_stop_signals, orphaned, start_shielded

__all__ = ["ReplayClock", "free_udp_port", "LocalDevices", "ReplayDevices"]


class ReplayClock:
    """Mission time ``t`` happens at wall time ``start + (t - t_first) / speed`` (monotonic clock).

    ``progress`` (a shared double, or None): the mission time the consumer has processed. The
    clock then never runs more than ``max_ahead_s`` of mission time ahead of it: it waits, and its
    start moves on by the wait, so that a consumer that cannot keep up with ``speed`` sets the pace
    instead of losing data (``waited_s`` totals it)."""

    def __init__(self, t_first: float, speed: float = 1.0, lead_s: float = 0.3, progress=None,
                 max_ahead_s: float = 1.0):
        self.t_first = float(t_first)
        self.speed = float(speed)
        self.start = time.monotonic() + lead_s
        self.progress = progress
        self.max_ahead_s = float(max_ahead_s)
        self.waited_s = 0.0
        self._lock = threading.Lock()

    def wall(self, t: float) -> float:
        return self.start + (t - self.t_first) / self.speed

    def _hold(self, t: float, stop) -> None:
        """Wait while ``t`` is more than ``max_ahead_s`` ahead of the consumer's progress, then
        move the start on so that ``t`` is now. Each device waits on its own (the IMU, whose
        samples are the progress, must never wait for a device that runs ahead of it); the start
        only ever moves forward, so devices waiting together move it once."""
        p = self.progress
        if p is None or p.value < -1e299 or t - p.value <= self.max_ahead_s:  # (-1e300: nothing processed yet)
            return
        t0 = time.monotonic()
        while t - p.value > self.max_ahead_s and not (stop is not None and stop.is_set()):
            time.sleep(0.001)
            if time.monotonic() - t0 > 5.0:  # the consumer stopped: play on
                break
        with self._lock:
            start = time.monotonic() - (t - self.t_first) / self.speed
            if start > self.start:
                self.waited_s += start - self.start
                self.start = start

    def sleep_until(self, t: float, stop: threading.Event | None = None) -> bool:
        """Wait for mission time ``t``; False if ``stop`` was set meanwhile."""
        self._hold(t, stop)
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


class LocalDevices:
    """The mission's IMU, DVL and camera as simulated devices, in this process (threads).
    ``imu_port``: where the IMU datagrams go (the runtime's ``udpin`` port); :attr:`a50_port`: the
    A50 server's port. ``faults`` per device: ``{"imu": {...}, "dvl": {...}, "camera": {...}}``
    (see each device)."""

    def __init__(self, ds: Dataset, imu_port: int, speed: float = 1.0, on_pose=None, camera_latency_s: float = 0.06,
                 faults: dict | None = None, t_end: float | None = None):
        faults = faults or {}
        imu = ds.imu.data
        if t_end is not None:
            imu = imu[imu[:, 0] <= t_end]
        self.t_first, self.t_last = float(imu[0, 0]), float(imu[-1, 0])
        self.speed = float(speed)
        self.clock = ReplayClock(self.t_first, speed)  # replaced by start()'s
        self.imu = SimulatedImu(imu, ds.t0_ns, self.clock, imu_port, faults.get("imu"))
        self.a50 = None
        if ds.dvl is not None:
            d = ds.dvl
            alt = d["altitude"] if "altitude" in d else np.ones(len(d))
            rows = np.column_stack([d.t, d[["vx", "vy", "vz"]], d["valid"], alt])
            from vanav.streams import BEAM_COLUMNS

            if all(c in d for c in BEAM_COLUMNS):  # a partial lock plays as the A50 reports it
                rows = np.column_stack([rows, np.nan_to_num(d[list(BEAM_COLUMNS)])])
            sigma = ds.suite.dvl.sigma_m_s if ds.suite.dvl is not None else 0.01
            self.a50 = SimulatedA50(rows[rows[:, 0] <= self.t_last], ds.t0_ns, self.clock, faults=faults.get("dvl"),
                                    sigma_m_s=sigma)
        self.camera = None
        if ds.tag_pose is not None and on_pose is not None:
            from vanav.models.tags import fixed_rows

            tp = fixed_rows(ds.tag_pose)
            self.camera = _PoseFeeder(tp[tp[:, 0] <= self.t_last], self.clock, on_pose, camera_latency_s,
                                      faults.get("camera"))

    @property
    def a50_port(self) -> int | None:
        return None if self.a50 is None else self.a50.port

    def start(self, progress=None) -> "LocalDevices":
        """Play from now on (``progress``: see :class:`ReplayClock`)."""
        self.clock = ReplayClock(self.t_first, self.speed, progress=progress)
        for dev in (self.a50, self.camera, self.imu):
            if dev is not None:
                dev.clock = self.clock
                dev.start()
        return self

    def finished(self) -> bool:
        return self.imu.done.is_set()

    def stop(self) -> None:
        for dev in (self.imu, self.a50, self.camera):
            if dev is not None:
                dev.stop()


def _serve(ds, imu_port, speed, camera_latency_s, faults, t_end, with_camera, ctl, poses, go, done, stop,
           progress=None, waited=None) -> None:
    """The devices' process: report the A50's port, play on ``go``, set ``done`` when the IMU has
    played everything, serve until ``stop``."""
    ignore_stop_signals()
    try:
        on_pose = (lambda row, arrival: poses.put((row, arrival))) if with_camera else None
        dev = LocalDevices(ds, imu_port, speed, on_pose, camera_latency_s, faults, t_end)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, one line
        ctl.put(("error", f"replay devices: {type(exc).__name__}: {exc}"))
        return
    ctl.put(("ready", dev.a50_port, dev.camera is not None))
    while not go.wait(0.1):
        if stop.is_set() or orphaned():
            return
    dev.start(progress)
    while not stop.wait(0.05):
        if orphaned():
            break
        if waited is not None:
            waited.value = dev.clock.waited_s
        if dev.finished() and not done.is_set():
            done.set()
    dev.stop()


class ReplayDevices:
    """:class:`LocalDevices` in a process of their own (the arguments are the same): the IMU and
    the A50 on their sockets, the camera's poses handed to ``on_pose(row, arrival)`` by a thread
    of this process as they come back.

    Set :attr:`progress` ``.value`` to the mission time processed (the dataset's clock) and the
    devices never lead it by more than a second of mission time: a replay faster than the runtime can
    follow slows down instead of dropping data; :attr:`waited_s` says by how much."""

    def __init__(self, ds: Dataset, imu_port: int, speed: float = 1.0, on_pose=None, camera_latency_s: float = 0.06,
                 faults: dict | None = None, t_end: float | None = None):
        from vanav.errors import InputError

        ctx = mp.get_context("spawn")  # no fork of a process with threads
        self._go, self._stop, self._done = ctx.Event(), ctx.Event(), ctx.Event()
        ctl = ctx.Queue()
        self._poses = ctx.Queue()
        self.progress = ctx.Value("d", -1e300, lock=False)  # the consumer's processed mission time
        self._waited = ctx.Value("d", 0.0, lock=False)
        self.proc = ctx.Process(target=_serve, args=(ds, imu_port, speed, camera_latency_s, faults, t_end,
                                                     on_pose is not None, ctl, self._poses, self._go, self._done,
                                                     self._stop, self.progress, self._waited),
                                name="vanav-replay-devices", daemon=True)
        start_shielded(self.proc)
        try:
            msg = ctl.get(timeout=120.0)
        except queue.Empty:
            self.proc.terminate()
            raise InputError("replay: the simulated devices did not start") from None
        if msg[0] == "error":
            raise InputError(msg[1])
        self._a50_port, self.has_camera = msg[1], msg[2]
        self.on_pose = on_pose
        self._pump = threading.Thread(target=self._pump_poses, name="replay-camera-pump", daemon=True)

    @property
    def a50_port(self) -> int | None:
        return self._a50_port

    @property
    def a50(self):  # truthy when the mission has a DVL (as LocalDevices.a50)
        return self._a50_port

    def start(self) -> "ReplayDevices":
        if self.has_camera:
            self._pump.start()
        self._go.set()
        return self

    def _pump_poses(self) -> None:
        while not self._stop.is_set():
            try:
                row, arrival = self._poses.get(timeout=0.1)
            except queue.Empty:
                continue
            self.on_pose(row, arrival)

    def finished(self) -> bool:
        return self._done.is_set()

    @property
    def waited_s(self) -> float:
        """Wall time the devices waited for the runtime (0: it kept up with the speed asked)."""
        return float(self._waited.value)

    def stop(self) -> None:
        self._stop.set()
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.terminate()
        if self._pump.is_alive():
            self._pump.join(timeout=1.0)
