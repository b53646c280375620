"""The navigation system on the vehicle: sources in, the MEKF at every IMU sample, sinks out.

Sources (threads) hand over what arrives, processed at once in their thread under one lock (no
hand-over between threads stands between an IMU sample and its estimate):

* an IMU sample is the clock: the filter steps (:class:`~vanav.filters.RealtimeMekf`), and the
  estimate *at that sample* (the prediction from the previous one, corrected by any aid already
  known for it) is published at once -- ``ODOMETRY`` at ``[live] output_rate_hz``;
* a DVL report or a bundle pose becomes an aid by the shared sensor models and acceptance
  rules, exactly as offline (the same functions build them from the same rows), applied at its
  own time (a late one by rollback, up to ``[mekf] late_window_s``);
* a measurement whose clock disagrees with the IMU's by more than ``[live] max_clock_offset_s``
  is counted and not fused.

Every input is recorded as it arrived (``--record``: MCAP, on the suite's ``[topics]`` in the
recorded system's types, the ones ``vanav run`` reads) with the MEKF's estimate of each sample
once final (``/vanav/mekf/odometry``) and the health (``/vanav/health``, ``diagnostic_msgs``):
``vanav run REC.mcap`` on the recording reproduces the live trajectory.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
import os
import shutil
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from vanav.dataset import Dataset
from vanav.errors import InputError
from vanav.geometry import quat_to_rot, rot_to_euler
from vanav.io.bagwrite import ros_covariances
from vanav.io.rostypes import typestore
from vanav.live._kernels import odometry_covariances
from vanav.models import ImuModel, TagSite
from vanav.streams import Table
from vanav.suite import InitialStateConfig, Suite, save_suite

__all__ = ["LiveConfig", "LiveRuntime", "Health", "imu_cdr", "odometry_cdr"]

_PA = np.array([[0, 1, 2, 9, 10, 11]]).T  # the position and attitude rows of the error state
REPLAY_MAX_LATE_S = 4.0  # the widest late window of a fast replay [s of mission time]


def _ros_covariances(R: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Odometry covariances of one filter state (see :func:`vanav.io.bagwrite.ros_covariances`)."""
    Cp, Ct = ros_covariances(R[None], P[_PA, _PA.T][None], P[None, 3:6, 3:6])
    return Cp[0], Ct[0]


@dataclass(frozen=True)
class LiveConfig:
    """``[live]`` (vanav extension): rates, timeouts, clock tolerance of the live runtime."""

    output_rate_hz: float = 50.0  # ODOMETRY rate (up to the IMU rate)
    imu_timeout_s: float = 0.1  # a source silent for longer is stale (health)
    dvl_timeout_s: float = 2.0
    camera_timeout_s: float = 5.0
    max_clock_offset_s: float = 0.5  # a measurement further from the IMU's clock is not fused
    status_every_s: float = 1.0  # the terminal status line

    @classmethod
    def from_suite(cls, suite: Suite) -> "LiveConfig":
        from vanav.suite import check_settings, extension_table

        cfg = cls(**extension_table(suite, "live", cls))
        check_settings("live", cfg, {"output_rate_hz": (0.1, 10000.0), "max_clock_offset_s": (0.001, 3600.0)},
                       positive=("imu_timeout_s", "dvl_timeout_s", "camera_timeout_s", "status_every_s"))
        return cfg


@dataclass
class Health:
    """Per source: messages, last arrival, stale now, rejected, late, clock faults; the mode."""

    sources: dict = field(default_factory=lambda: {k: {"messages": 0, "stale": False, "rejected": 0,
                                                        "late": 0, "clock": 0} for k in ("imu", "dvl", "camera")})
    mode: str = "waiting"
    latency_us: list = field(default_factory=list)

    def summary(self) -> str:
        parts = []
        for k, s in self.sources.items():
            parts.append(f"{k} {s['messages']} msgs" + (" STALE" if s["stale"] else "")
                         + (f", {s['rejected']} rejected" if s["rejected"] else "") + (f", {s['late']} late" if s["late"] else "")
                         + (f", {s['clock']} off-clock" if s["clock"] else ""))
        lat = np.asarray(self.latency_us[-20000:])
        if lat.size:
            parts.append(f"latency IMU in -> estimate out p50 {np.percentile(lat, 50):.0f} us, p99 {np.percentile(lat, 99):.0f} us")
        return "; ".join(parts)


_IMU_TAIL = np.zeros(4 + 9 + 3 + 9 + 3 + 9)
_IMU_TAIL[3] = 1.0  # orientation (x, y, z, w) = identity: not provided ...
_IMU_TAIL[4] = -1.0  # ... as its covariance's first element -1 says (ROS)


def imu_cdr(ns: int, frame: str, f, w) -> bytes:
    """A ``sensor_msgs/msg/Imu`` serialised as ROS 2 CDR (little endian), straight from the
    numbers: what the type store's serialiser gives, at a fraction of its cost (the IMU is
    recorded at its full rate). Orientation not provided; covariances unknown (zero)."""
    name = frame.encode() + b"\x00"
    head = struct.pack("<4siII", b"\x00\x01\x00\x00", ns // 10**9, ns % 10**9, len(name)) + name
    pad = (-(len(head) - 4)) % 8  # float64 fields align to 8 from after the encapsulation header
    tail = _IMU_TAIL.copy()
    tail[13:16] = w
    tail[25:28] = f
    return head + b"\x00" * pad + tail.tobytes()


@njit(cache=True)
def _odometry_values(x, P, out):
    """The 85 float64 of a ``nav_msgs/Odometry`` after its header, from the 16-state ``x`` and its
    15x15 ``P``: position, orientation (x, y, z, w), the pose covariance about the parent's axes
    (``[dp_n, R dtheta]``), body velocity ``R' v_n``, zero rate, the twist covariance (velocity in
    the body's axes; the rate unknown: -1 on its diagonal), as :func:`_ros_covariances` gives them."""
    R = np.empty((3, 3))
    Cp = np.empty((6, 6))
    Cv = np.empty((3, 3))
    odometry_covariances(x, P, R, Cp, Cv)
    out[0:3] = x[0:3]
    out[3], out[4], out[5], out[6] = x[10], x[11], x[12], x[9]
    for i in range(6):
        for j in range(6):
            out[7 + 6 * i + j] = Cp[i, j]
    for i in range(3):
        out[43 + i] = R[0, i] * x[3] + R[1, i] * x[4] + R[2, i] * x[5]
        out[46 + i] = 0.0
    for i in range(6):
        for j in range(6):
            if i < 3 and j < 3:
                out[49 + 6 * i + j] = Cv[i, j]
            elif i >= 3 and j >= 3:
                out[49 + 6 * i + j] = -1.0 if i == j else -0.0  # -I (as numpy writes it, signed zeros)
            else:
                out[49 + 6 * i + j] = 0.0


def _cdr_string(s: bytes, offset: int) -> bytes:
    """A CDR string at ``offset`` (from after the encapsulation header): 4-aligned length, bytes, NUL."""
    pad = (-offset) % 4
    return b"\x00" * pad + struct.pack("<I", len(s) + 1) + s + b"\x00"


def warm_outputs() -> None:
    """The live outputs' compiled pieces loaded: the MAVLink IMU parser, the ``ODOMETRY`` frame and
    the recorded ``nav_msgs/Odometry`` (a frame is built for the discard port, not sent)."""
    from vanav.live.mav import OdometrySender, highres_imu_frame, parse_highres_imu

    x0 = np.zeros(16)
    x0[9] = 1.0
    parse_highres_imu(highres_imu_frame(0, 1, 1, 0, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)))
    odometry_cdr(0, "ned", "base_link_frd", x0, np.eye(15))
    sender = OdometrySender("udpout:127.0.0.1:9")
    try:
        sender.frame(0, x0, np.eye(15), np.zeros(3), 1.0, 0)  # compiled, not sent
    finally:
        sender.close()


def odometry_cdr(ns: int, frame: str, child: str, x, P, out: np.ndarray | None = None) -> bytes:
    """A ``nav_msgs/msg/Odometry`` of the state serialised as ROS 2 CDR straight from the numbers
    (what the type store's serialiser gives -- a test holds them equal -- at a fraction of its
    cost: the estimate is recorded at the output rate)."""
    vals = np.empty(85) if out is None else out
    _odometry_values(np.asarray(x, dtype=float), np.asarray(P, dtype=float), vals)
    body = struct.pack("<iI", ns // 10**9, ns % 10**9)
    body += _cdr_string(frame.encode(), len(body))
    body += _cdr_string(child.encode(), len(body))
    body += b"\x00" * ((-len(body)) % 8)
    return b"\x00\x01\x00\x00" + body + vals.tobytes()


def _types():
    return typestore(2).types


def _header(ns: int, frame: str):
    T = _types()
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id=frame)


def _vec(v):
    return _types()["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


class _Recorder:
    """Inputs and outputs into an MCAP file, chunk by chunk (a crash loses at most the open chunk).
    Written as ``PATH.part/`` and moved to ``PATH`` when closed."""

    def __init__(self, path: Path, suite: Suite):
        from rosbags.rosbag2 import StoragePlugin, Writer

        from vanav.io.outputs import claim_bag

        self.path = claim_bag(path)
        self.part = self.path.with_name(self.path.name + ".part")
        if self.part.exists():
            raise InputError(f"{self.part}: exists (an interrupted recording?); move it away first")
        self.store = typestore(2)
        self.T = self.store.types
        self.w = Writer(self.part, version=8, storage_plugin=StoragePlugin.MCAP)
        self.w.open()
        self.conns: dict = {}
        self.topics = suite.topics
        self.lock = threading.Lock()
        self.closed = False

    def write(self, topic: str, kind: str, msg, ns: int) -> None:
        self.write_raw(topic, kind, self.store.serialize_cdr(msg, kind), ns)

    def write_raw(self, topic: str, kind: str, data: bytes, ns: int) -> None:
        with self.lock:
            if self.closed:  # a source's last message after the recording closed: not recorded
                return
            if topic not in self.conns:
                self.conns[topic] = self.w.add_connection(topic, kind, typestore=self.store)
            self.w.write(self.conns[topic], ns, data)

    def close(self, suite: Suite) -> Path:
        with self.lock:
            self.closed = True
            self.w.close()
        (inner,) = self.part.glob("*.mcap")
        os.replace(inner, self.path)
        shutil.rmtree(self.part, ignore_errors=True)
        save_suite(suite, Path(str(self.path) + ".suite.toml"))
        from vanav.io.outputs import record_outputs

        record_outputs(self.path.parent, [self.path.name, self.path.name + ".suite.toml"])
        return self.path


class LiveRuntime:
    """The live loop. Feed it with :meth:`imu`, :meth:`dvl` and :meth:`pose` (from any thread;
    sources do), run :meth:`run` until :meth:`stop`. ``sink`` (an :class:`OdometrySender`) gets
    the estimate; ``record`` is the MCAP path or None."""

    def __init__(self, suite: Suite, sink=None, record: str | os.PathLike | None = None, status=None,
                 mekf_config=None, speed: float = 1.0, view=None, start_us: int | None = None,
                 keep_trajectory: bool = False, alongside: bool = False):
        from vanav.filters import MekfConfig

        self.suite = suite
        self.cfg = LiveConfig.from_suite(suite)
        from vanav.integrity import IntegrityConfig

        self.integrity_cfg = IntegrityConfig.from_suite(suite)
        self.integrity_now = None  # (hpl95_m, trust_s, alert) at the status rate, of the estimate at integrity_t
        self.integrity_t = None
        self.mekf_cfg = mekf_config or MekfConfig.from_suite(suite)
        self.imu_model = ImuModel.from_config(suite.imu)
        self._range = suite.imu.sensor_range()
        self._rate_var = self.imu_model.gyro_noise_density ** 2 * suite.imu.rate_hz  # ODOMETRY's rate variance
        self._odo = np.empty(85)  # the recorded Odometry's numbers
        self.gaps = 0  # IMU gaps longer than [imu] max_gap_s: the filter restarted after each
        self.sink_errors = 0
        self._warm_up()
        self.tags = TagSite.from_suite(suite) if suite.tags else None
        self._lock = threading.Lock()
        self._closing = False
        self.sink = sink
        self.view = view  # a LiveView (Foxglove) or None
        self.status = status  # a callable taking one status line, or None
        self.recorder = None
        if record:
            try:
                self.recorder = _Recorder(Path(record), suite)
            except OSError as exc:
                raise InputError(f"--record {record}: cannot write there ({exc.strerror or type(exc).__name__})") from None
        self.health = Health()
        self.rt = None
        self.t0_us: int | None = None
        self._stop = threading.Event()
        self._buffer: list = []  # IMU samples before the filter starts
        self._poses: list = []
        self._parked: list = []  # measurements that came before the filter could take them (see _park)
        # each sample's final estimate, kept in memory only when asked (a mission of hours would not
        # fit; the recording holds the estimate at the output rate)
        self.keep_trajectory = keep_trajectory
        self.final: list = []
        self._final_cov: list = []
        self.n_final = 0
        self.init_source = ""
        self._next_out = -math.inf
        self._next_rec = -math.inf
        self._next_status = 0.0
        self._last_imu = None  # (t_us, arrival)
        self._x0_t = None
        self.x0 = None
        self._restart_state = None
        self._tag_seen_t = -math.inf
        self.t_last = None
        self.speed = float(speed)
        # a replay at ``speed`` keeps the live tolerances in wall time: what a sensor's delivery
        # costs (a TCP read, the camera worker's queue) is the same, but mission time runs faster.
        # The late window widens with it up to REPLAY_MAX_LATE_S of mission time (a rollback re-runs
        # every sample of it, under the lock the IMU waits for)
        self._scale = max(1.0, self.speed)
        base = self.mekf_cfg.late_window_s
        self._late_window_s = max(base, min(base * self._scale, REPLAY_MAX_LATE_S))
        self.start_us = start_us  # a replay: the IMU stamp [us] the initial state holds at (offline's first sample)
        self._imu_seen = None
        self._arrived: dict = {}
        self._expected: dict = {}  # source -> when it was expected (it is stale if nothing comes)
        self.replay_speed: float | None = None  # a replay: the speed it actually played at (set at its end)
        self.progress = None  # a replay: (shared double, t0_ns) -- the dataset time of the newest IMU sample processed
        self._inbox: deque = deque()  # measurements waiting for the lock (see _take_inbox)
        self._batch: list = []  # their aids, applied together
        # the fixed-lag smoother alongside (its own process), fed what the MEKF is fed
        self.alongside = None
        self._fl_P = None
        if alongside:
            from vanav.live.smoother import SmootherProcess

            self._graph_aids = self._graph_settings()
            self.alongside = SmootherProcess(suite, self._on_keyframe, hold_s=0.3 * self._scale,
                                             max_behind_s=1.0 * self._scale).start()  # loading while the sources connect

    def _warm_up(self) -> None:
        """Load the filter's compiled kernels now, not at the first sample (a second's stall there
        would overflow the sockets' buffers)."""
        from vanav.filters.realtime import warm_up

        warm_up(self.suite, self.mekf_cfg)
        warm_outputs()

    # -- sources call these (any thread) -----------------------------------------------------
    def imu(self, t_us: int, f, w, arrival: float) -> None:
        self._imu_seen = (int(t_us), arrival)  # the IMU clock at an arrival time, for the clock check
        self._arrived["imu"] = arrival
        with self._lock:  # processed in the source's thread: no hand-over between threads before the estimate
            if not self._closing:
                self._on_imu(int(t_us), np.asarray(f, float), np.asarray(w, float), arrival)
        if self.progress is not None:  # a replay's devices pace themselves by it
            self.progress[0].value = (int(t_us) * 1000 - self.progress[1]) * 1e-9

    def dvl(self, report, arrival: float) -> None:
        """An A50 velocity report. Its message, its recording and its aids are made here, in the
        source's thread and outside the filter's lock (they need nothing of the filter), so that an
        IMU sample arriving meanwhile is not kept waiting; only their use is under the lock."""
        self._arrived["dvl"] = arrival
        imu_now = self._imu_clock(arrival)
        msg = self._dvl_message(report)
        if self.recorder is not None and not self._closing:
            self.recorder.write(self.suite.topics.dvl, "dvl_msgs/msg/DVL", msg, report.t_us * 1000)
        t0_us = self.t0_us
        built = self._dvl_aids(msg, report, t0_us) if t0_us is not None else None
        self._inbox.append(("dvl", report, msg, built, imu_now, arrival))
        self._take_inbox()

    def pose(self, stamp_ns: int | None, row, arrival: float) -> None:
        """A bundle pose ``[x, y, z, qw, qx, qy, qz, n_tags(, cov 21)]`` (``T_cam^tag``) exposed at
        ``stamp_ns``; None: at its arrival, on the IMU's clock (a camera without timestamps)."""
        self._arrived["camera"] = arrival
        imu_now = self._imu_clock(arrival)
        if stamp_ns is None:
            if imu_now is None:
                return  # no IMU yet to put the frame on its clock
            stamp_ns = imu_now * 1000
        row = np.asarray(row, float)
        stamp_ns = int(stamp_ns)
        if self.recorder is not None and not self._closing:
            self._record_pose(stamp_ns, row)
        t0_us, started = self.t0_us, self.rt is not None
        built = self._pose_aids(stamp_ns, row, t0_us) if t0_us is not None and started else None
        self._inbox.append(("pose", stamp_ns, row, built, imu_now, arrival))
        self._take_inbox()

    def _take_inbox(self) -> None:
        """Use the waiting measurements now if the filter is free; else the IMU thread uses them
        right after its sample's estimate has left (and the housekeeping loop, should the IMU
        stop). A source never waits for the IMU loop, and what queued up meanwhile costs one
        rollback, not one each: when the loop is busiest, late aids come in bunches and the work
        per aid falls instead of growing."""
        if not self._lock.acquire(blocking=False):
            return
        try:
            if not self._closing:
                self._drain_inbox()
        finally:
            self._lock.release()

    def _drain_inbox(self) -> None:
        """(Under the lock.) Every waiting measurement checked and its aids applied, in one go."""
        inbox = self._inbox
        if not inbox:
            return
        while inbox:
            item = inbox.popleft()
            self.health.sources["dvl" if item[0] == "dvl" else "camera"]["messages"] += 1
            self._dispatch(item)
        self._apply_batch()

    def _dispatch(self, item) -> None:
        if item[0] == "dvl":
            self._on_dvl(*item[1:])
        else:
            self._on_pose(*item[1:])

    def _park(self, item) -> None:
        """Keep a measurement the filter cannot take yet (no IMU sample has come, or not the one
        the filter starts at) instead of dropping it: one stamped after the start is the filter's,
        as offline, however the sources' deliveries interleaved. :meth:`_take_parked` takes them."""
        self._parked.append(item)
        del self._parked[:-256]

    def _take_parked(self) -> None:
        """(Once the filter has started.) The parked measurements, in their order of arrival."""
        parked, self._parked = self._parked, []
        for item in parked:
            self._dispatch(item)

    def _imu_now(self, imu_now_us, arrival):
        """The IMU's clock at a measurement's arrival; for one that came before any IMU sample,
        as it is known now."""
        return self._imu_clock(arrival) if imu_now_us is None else imu_now_us

    def _imu_clock(self, arrival: float) -> int | None:
        """The IMU's clock [us] at ``arrival``, from its newest sample (time runs ``speed`` times the wall's)."""
        seen = self._imu_seen
        if seen is None:
            return None
        return seen[0] + int((arrival - seen[1]) * self.speed * 1e6)

    def expect(self, source: str) -> None:
        """``source`` ("imu", "dvl", "camera") is configured: silent past its timeout, it is stale."""
        self._expected[source] = time.monotonic()

    def stop(self) -> None:
        self._stop.set()

    # -- the loop ---------------------------------------------------------------------------
    def run(self, until=None) -> None:
        """The housekeeping loop (health, status line, health records) until :meth:`stop` or
        ``until()``; the sources' threads do the estimation as their data arrive."""
        while not self._stop.wait(0.02):
            now = time.monotonic()
            with self._lock:
                if not self._closing:
                    self._drain_inbox()  # should the IMU have stopped
                self._check_health(now)
                if now >= self._next_status:
                    self._next_status = now + self.cfg.status_every_s
                    self._integrity()
                    line = self.status_line()
                    if self.status is not None:
                        self.status(line)
                    if self.recorder is not None:
                        self._write_health()
            if until is not None and until():
                break

    def close(self) -> Path | None:
        """Finalise the estimate, close the recording (moved into place), return its path."""
        with self._lock:
            self._drain_inbox()
            self._closing = True
        if self.rt is not None:
            self.rt.flush()
        if self.alongside is not None:
            self.alongside.stop()  # its last keyframes recorded before the recording closes
        if self.recorder is None:
            return None
        self._write_health()
        suite = self.suite
        if self.t0_us is not None:
            suite = suite.replace(dataset=dataclasses.replace(suite.dataset, t0_ns=self.t0_us * 1000))
            if self._x0_t is not None:
                x0 = self.x0
                init = suite.initial_state or InitialStateConfig()
                init = dataclasses.replace(init, t_s=float(self._x0_t), p_n_m=tuple(map(float, x0[0:3])),
                                           v_n_m_s=tuple(map(float, x0[3:6])),
                                           rpy_deg=tuple(float(v) for v in np.degrees(rot_to_euler(quat_to_rot(x0[9:13])))),
                                           b_acc=tuple(map(float, x0[6:9])), b_gyro=tuple(map(float, x0[13:16])))
                suite = suite.replace(initial_state=init)
        return self.recorder.close(suite)

    # -- handlers ---------------------------------------------------------------------------
    def _t(self, t_us: int) -> float:
        return (t_us - self.t0_us) * 1e-6

    def _on_imu(self, t_us, f, w, arrival) -> None:
        h = self.health.sources["imu"]
        h["messages"] += 1
        if self.t0_us is None:
            self.t0_us = t_us
        t = self._t(t_us)
        if self.t_last is not None and not t > self.t_last:
            h["rejected"] += 1  # a repeated or backward stamp
            return
        acc_lim, gyr_lim = self._range
        if not (-acc_lim <= f[0] <= acc_lim and -acc_lim <= f[1] <= acc_lim and -acc_lim <= f[2] <= acc_lim
                and -gyr_lim <= w[0] <= gyr_lim and -gyr_lim <= w[1] <= gyr_lim and -gyr_lim <= w[2] <= gyr_lim):
            h["rejected"] += 1  # beyond the sensor's range: dropped, as offline
            return
        if self.t_last is not None and t - self.t_last > self.suite.imu.max_gap_s:
            self._restart_after_gap(t - self.t_last)
        self.t_last = t
        self._last_imu = (t_us, arrival)
        f_b, w_b = self.imu_model.to_body(f, w)
        if self.rt is None:
            self._buffer.append((t, f_b, w_b))
            self._buffer = self._buffer[-2000:]
            self._try_start()
        else:  # the estimate first, the bookkeeping after
            rt = self.rt
            if rt.advance(t, f_b, w_b):
                if t >= self._next_out:
                    self._next_out = t + 1.0 / self.cfg.output_rate_hz - 1e-9
                    self._publish(t_us, w_b)
                    self.health.latency_us.append((time.monotonic() - arrival) * 1e6)
                    if len(self.health.latency_us) > 100_000:
                        del self.health.latency_us[:50_000]
                rt.settle()
            if self.alongside is not None:
                self.alongside.imu(t, f_b, w_b)
        if self._inbox:  # the measurements that came meanwhile, after this sample's estimate left
            self._drain_inbox()
        if self.recorder is not None:
            self._record_imu(t_us, f, w)

    def _restart_after_gap(self, gap_s: float) -> None:
        """No estimator bridges a gap longer than ``[imu] max_gap_s`` (a clock jump looks like one):
        the filter restarts at the next sample from its last estimate, its covariance grown by the
        initial one (as offline, ``restart``)."""
        self.gaps += 1
        self.health.sources["imu"]["gaps"] = self.gaps
        if self.rt is None:
            self._buffer = []
            return
        self.rt.flush()
        m = self.rt.mekf
        self.rt = None
        self._restart_state = (m.posterior_x.copy(), m.posterior_P + m.P0)

    def _try_start(self) -> None:
        """Start the filter: from ``[initial_state]`` at the first IMU sample (its ``t_s`` means
        nothing on a live clock), else at the first accepted bundle pose with roll and pitch from
        the accelerometer, as offline."""
        from vanav.filters import Mekf, RealtimeMekf
        from vanav.measurements import state_from_tag_pose

        init = self.suite.initial_state
        k0 = None
        if self._restart_state is not None:  # after a long gap: from the estimate before it
            x0, P0 = self._restart_state
            self._restart_state = None
            m = Mekf.from_suite(self.suite, x0, P0=P0, config=self.mekf_cfg, t0=self._buffer[0][0])
            self.rt = RealtimeMekf(m, self._late_window_s, stack_gravity=True, on_final=self._on_final)
            self._begin_alongside(self._buffer[0][0], x0, np.sqrt(np.diag(P0)), "restart")
            for t, f_b, w_b in self._buffer:
                self._add_imu(t, f_b, w_b)
            for t_pose, row in self._poses:
                self._apply_pose(t_pose, row)
            self._take_parked()
            self._apply_batch()
            self._buffer, self._poses = [], []
            return
        if init is not None and init.has_state:
            k0 = 0
            if self.start_us is not None:  # a replay starts where the offline run starts
                t_start = self._t(self.start_us)
                later = [i for i, smp in enumerate(self._buffer) if smp[0] >= t_start - 1e-9]
                if not later:
                    return
                k0 = later[0]
            x0, self.init_source = init.vector(), "initial_state"
        elif self._poses and self.tags is not None:
            t_pose, row = self._poses[0]
            later = [i for i, s in enumerate(self._buffer) if s[0] >= t_pose - 1e-9]
            if not later:
                return  # the IMU sample at the pose's time has not arrived yet
            k0 = later[0]
            x0 = state_from_tag_pose(self.tags.bundle(_row_bundle(row), _row_camera(row)), row[0:3], row[3:7],
                                     self._buffer[k0][1])  # as offline
            self.init_source = "tag"
        if k0 is None:
            return
        t_start = self._buffer[k0][0]
        self.x0, self._x0_t = x0.copy(), t_start
        m = Mekf.from_suite(self.suite, x0, config=self.mekf_cfg, t0=t_start)
        self.rt = RealtimeMekf(m, self._late_window_s, stack_gravity=True, on_final=self._on_final)
        self._begin_alongside(t_start, x0, (self.suite.initial_state or InitialStateConfig()).sigmas(), self.init_source)
        for t, f_b, w_b in self._buffer[k0:]:
            self._add_imu(t, f_b, w_b)
        for t_pose, row in self._poses:
            self._apply_pose(t_pose, row)
        self._take_parked()
        self._apply_batch()
        self._buffer, self._poses = [], []

    def _add_imu(self, t, f_b, w_b) -> None:
        self.rt.add_imu(t, f_b, w_b)
        if self.alongside is not None:
            self.alongside.imu(t, f_b, w_b)

    def _begin_alongside(self, t, x0, sig0, source) -> None:
        if self.alongside is not None:
            self.alongside.begin(t, x0, sig0, source)

    def _graph_settings(self):
        """None when the smoother takes the MEKF's aids, else the ``[graph]`` settings its own are built with."""
        from vanav.graph import GraphConfig

        g = GraphConfig.from_suite(self.suite)
        mine = (tuple(g.aids), g.use_front_end_cov, g.heading_gradient)
        m = self.mekf_cfg
        return None if mine == (tuple(m.aids), m.use_front_end_cov, m.heading_gradient) else mine

    def _on_keyframe(self, t, x, P) -> None:
        """A keyframe estimate of the fixed-lag smoother (from its pump thread): recorded beside
        the MEKF's (``/vanav/fixed_lag/odometry``, its covariance held from the last keyframe with
        marginals) and shown in the live view."""
        if P is not None:
            self._fl_P = P
        with self._lock:
            if self.t0_us is None:
                return
            ns = self.t0_us * 1000 + int(round(t * 1e9))
            if self.recorder is not None and self._fl_P is not None:
                self._record_odometry(t, x, self._fl_P, "/vanav/fixed_lag/odometry")
            if self.view is not None:
                self.view.publish_backend("fixed_lag", ns, x)

    def _on_final(self, t, x, P) -> None:
        self.n_final += 1
        if self.keep_trajectory:
            self.final.append((t, x))
            self._final_cov.append(P[_PA, _PA.T].copy())
        if self.recorder is not None and t >= self._next_rec:  # recorded at the output rate
            self._next_rec = t + 1.0 / self.cfg.output_rate_hz - 1e-9
            self._record_odometry(t, x, P)

    def _clock_ok(self, source: str, stamp_us: int, imu_now_us: int | None) -> bool:
        """A measurement is fused only when its stamp agrees with the IMU's clock at its arrival."""
        if imu_now_us is None:
            return False
        if abs(stamp_us - imu_now_us) > self.cfg.max_clock_offset_s * self._scale * 1e6:
            self.health.sources[source]["clock"] += 1
            return False
        return True

    def _on_dvl(self, rep, msg, built, imu_now_us, arrival) -> None:
        """A report checked against the IMU's clock and its aids kept (parked before the start)."""
        if self.rt is None:
            self._park(("dvl", rep, msg, built, imu_now_us, arrival))
            return
        if not self._clock_ok("dvl", rep.t_us, self._imu_now(imu_now_us, arrival)):
            return
        if built is None:  # the first IMU sample came after it
            built = self._dvl_aids(msg, rep, self.t0_us)
        self._use_aids(built, "dvl")

    def _dvl_aids(self, msg, rep, t0_us: int):
        """The report's aids, built by the offline code path from the message as recorded."""
        from vanav.io.bagread import _dvl_rows

        cols, rows = _dvl_rows([msg], "dvl_msgs/msg/DVL", [], "live")
        t = (rep.t_us * 1000 - t0_us * 1000) / 1e9
        return self._build_aids(dvl=Table(("t", *cols), np.array([[t, *rows[0]]])))

    def _dvl_message(self, rep):
        """The report as the A50's ROS 2 driver publishes it (``dvl_msgs/DVL``, with its covariance)."""
        T = typestore(2).types
        hdr = _header(rep.t_us * 1000, "dvl")
        beams = [T["dvl_msgs/msg/DVLBeam"](id=b[0], velocity=b[1], distance=b[2], rssi=b[3], nsd=b[4], valid=b[5])
                 for b in rep.beams]
        cov = rep.covariance.reshape(9) if rep.covariance is not None else np.zeros(0)
        return T["dvl_msgs/msg/DVL"](header=hdr, time=0.0, velocity=_vec(rep.v), fom=rep.fom,
                                     covariance=np.asarray(cov, dtype=float), altitude=rep.altitude, beams=beams,
                                     velocity_valid=rep.velocity_valid, status=rep.status,
                                     time_of_validity=rep.t_us, time_of_transmission=rep.t_transmit_us, form="json_v3.1")

    def _on_pose(self, stamp_ns, row, built, imu_now_us, arrival) -> None:
        if self.t0_us is None:
            self._park(("pose", stamp_ns, row, built, imu_now_us, arrival))
            return
        if not self._clock_ok("camera", stamp_ns // 1000, self._imu_now(imu_now_us, arrival)):
            return
        t = (stamp_ns - self.t0_us * 1000) / 1e9
        if self.rt is None:  # kept to start the filter from, and used once it has started
            if self.tags is not None and self.tags.reject_reason(row[0:3], int(row[7]), _row_bundle(row),
                                                                 _row_camera(row)) is None:
                self._poses.append((t, row))
                self._try_start()
            return
        self._use_aids(built if built is not None else self._pose_aids(stamp_ns, row, self.t0_us), "camera")

    def _apply_pose(self, t, row) -> None:
        self._use_aids(self._pose_table_aids(t, row), "camera")

    def _pose_aids(self, stamp_ns: int, row, t0_us: int):
        return self._pose_table_aids((stamp_ns - t0_us * 1000) / 1e9, row)

    def _pose_table_aids(self, t, row):
        """The bundle pose's aids, built by the offline code path from a one-row ``tag_pose``."""
        cov = row[8:29] if row.size >= 29 and np.any(row[8:29]) else None
        cols = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "n_tags")
        if cov is not None:
            from vanav.streams import TAG_COV_COLUMNS

            cols, vals = cols + TAG_COV_COLUMNS, [t, *row[0:8], *cov]
        else:
            vals = [t, *row[0:8]]
        tab = Table(cols + ("bundle", "camera"), np.array([vals + [_row_bundle(row), _row_camera(row)]]))
        return self._build_aids(tag_pose=tab)

    def _build_aids(self, **streams):
        """``(items, rejected, graph items)`` of one measurement, built by the offline code path
        from a one-row stream (pure: it touches nothing of the runtime)."""
        from vanav.measurements import collect_measurements

        ds = Dataset(suite=self.suite, imu=Table(("t", "ax", "ay", "az", "wx", "wy", "wz"), np.zeros((1, 7))), **streams)
        items, counts, _ = collect_measurements(ds, self.mekf_cfg.aids, self.mekf_cfg.use_front_end_cov,
                                                self.mekf_cfg.heading_gradient)
        rejected = sum(sum(c.rejected.values()) for c in counts.values())
        graph = None
        if self.alongside is not None and self._graph_aids is not None:
            graph = collect_measurements(ds, *self._graph_aids)[0]
        return items, rejected, graph

    def _use_aids(self, built, src: str) -> None:
        """Count the built aids and keep them for :meth:`_apply_batch` (under the lock)."""
        items, rejected, graph = built
        self.health.sources[src]["rejected"] += rejected
        if graph is not None and self.rt is not None:
            for tm, aid in graph:
                if tm >= self._x0_t - 1e-9:
                    self.alongside.aid(tm, aid)
        if self.rt is None:
            return
        # before the filter's first sample: not used (as offline)
        self._batch.extend((tm, aid, src) for tm, aid in items if tm >= self._x0_t - 1e-9)

    def _apply_batch(self) -> None:
        """The kept aids into the MEKF, one rollback for all; the smoother's alongside; the counts."""
        batch, self._batch = self._batch, []
        if not batch or self.rt is None:
            return
        oks = self.rt.add_aids([(tm, aid) for tm, aid, _ in batch])
        for (tm, aid, src), ok in zip(batch, oks):
            if not ok:
                self.health.sources[src]["late"] += 1
            if self.alongside is not None and self._graph_aids is None:
                self.alongside.aid(tm, aid)
            if aid.name.startswith("tag"):
                self._tag_seen_t = tm

    # -- outputs ----------------------------------------------------------------------------
    def _publish(self, t_us: int, w_b) -> None:
        if self.sink is None and self.view is None:
            return
        t, x, P = self.rt.current(copy=False)  # read at once, before the filter moves
        if self.view is not None:
            self.view.publish(t, t_us * 1000, x, P, self._health_json())
        if self.sink is None:
            return
        try:
            self.sink.send_state(t_us, x, P, w_b, self._rate_var, self.rt.mekf.n_resets + self.gaps)
        except (OverflowError, OSError, ValueError, struct.error):  # not representable in ODOMETRY's floats
            self.sink_errors += 1

    def _integrity(self) -> None:
        """(Under the lock, at the status rate.) ``hpl95_m``, ``trust_s`` and the alert of the
        present estimate, with the DVL's ping interval as measured so far."""
        from vanav.integrity import DriftModel

        if self.rt is None:
            self.integrity_now = None
            return
        m = self.rt.mekf
        n_dvl = self.health.sources["dvl"]["messages"]
        span = m.t - (self._x0_t or 0.0)
        interval = span / n_dvl if n_dvl > 10 and span > 0 else 0.125
        model = DriftModel.from_suite(self.suite, interval, hold_psd=self.mekf_cfg.hold_psd)
        self.integrity_now = m.integrity(model, self.integrity_cfg)
        self.integrity_t = m.t
        hpl, trust, alert = self.integrity_now
        if self.sink is not None and math.isfinite(hpl):  # to the autopilot beside ODOMETRY (inf: beyond the horizon)
            try:
                self.sink.send_named(int(m.t * 1000), {"hpl95_m": hpl, "trust_s": trust, "alert": float(alert)})
            except OSError:
                self.sink_errors += 1

    def _health_json(self) -> dict:
        out = {"mode": self.health.mode, **{k: dict(s) for k, s in self.health.sources.items()}}
        if self.integrity_now is not None:
            hpl, trust, alert = self.integrity_now
            out["integrity"] = {"hpl95_m": hpl if math.isfinite(hpl) else None,
                                "trust_s": trust if math.isfinite(trust) else None,  # null: beyond the horizon
                                "alert": alert, "limit_m": self.integrity_cfg.limit_m}
        if self.alongside is not None:
            out["fixed-lag"] = dict(self.alongside.health)
        return out

    def status_line(self) -> str:
        src = self.health.sources
        if self.rt is None:
            return f"vanav live: waiting to start (imu {src['imu']['messages']}, dvl {src['dvl']['messages']}, " \
                   f"camera {src['camera']['messages']} msgs)"
        m = self.rt.mekf
        tag = m.t - self._tag_seen_t <= 1.0
        mode = "tag-aided" if tag else ("DVL dead reckoning" if m.mode == "dead-reckoning" else
                                        "DVL-aided" if src["dvl"]["messages"] and not src["dvl"]["stale"] else "free INS")
        self.health.mode = mode
        s = np.sqrt(np.diag(m.P)[:2].sum())
        stale = [k for k, v in src.items() if v["stale"]]
        integ = ""
        if self.integrity_now is not None:
            hpl, trust, alert = self.integrity_now
            integ = f"hpl95 {hpl:.2f} m " + ("ALERT  " if alert else f"trust {trust:.0f} s  " if math.isfinite(trust) else "")
        return (f"vanav live: t {m.t:8.2f} s  {mode:18s} N {m.p[0]:8.2f} E {m.p[1]:8.2f} m  +-{s:.3f} m  {integ}"
                f"imu {src['imu']['messages']} dvl {src['dvl']['messages']} cam {src['camera']['messages']}"
                + (f"  STALE: {', '.join(stale)}" if stale else "") + f"  late {self.rt.dropped_late}"
                + (self._fl_status() if self.alongside is not None else ""))

    def _fl_status(self) -> str:
        h = self.alongside.health
        behind = h.get("behind_s", 0.0)
        return f"  FL kf {h['keyframes']}" + (f" BEHIND {behind:.1f} s" if behind > 1.0 else "") + \
            (f" skipped {h['keyframes_skipped']}" if h["keyframes_skipped"] else "")

    def _check_health(self, now: float) -> None:
        """A source is stale when nothing arrived from it for longer than its timeout (in mission
        time: a replay at ``speed`` shortens the wall-clock timeouts accordingly)."""
        for k, timeout in (("imu", self.cfg.imu_timeout_s), ("dvl", self.cfg.dvl_timeout_s),
                           ("camera", self.cfg.camera_timeout_s)):
            s = self.health.sources[k]
            last = self._arrived.get(k, self._expected.get(k))  # a source expected but silent from the start
            stale = last is not None and (now - last) * self.speed > timeout
            if stale and not s["stale"]:
                s["stale_events"] = s.get("stale_events", 0) + 1
            s["stale"] = stale

    # -- recording --------------------------------------------------------------------------
    def _record_imu(self, t_us, f, w) -> None:
        self.recorder.write_raw(self.suite.topics.imu, "sensor_msgs/msg/Imu", imu_cdr(t_us * 1000, "imu", f, w), t_us * 1000)

    def _record_pose(self, stamp_ns, row) -> None:
        T = self.recorder.T
        cov = np.zeros((6, 6))
        if row.size >= 29:
            iu = np.triu_indices(6)
            cov[iu] = row[8:29]
            cov = cov + np.triu(cov, 1).T
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=row[0], y=row[1], z=row[2]),
                                           orientation=T["geometry_msgs/msg/Quaternion"](w=row[3], x=row[4], y=row[5], z=row[6]))
        b, c = _row_bundle(row), _row_camera(row)
        bundles = self.suite.tags.bundles if self.suite.tags is not None else ()
        # as vanav's bags: with [[tags.bundle]] entries the frame_id names the bundle, each camera on its topics
        named = self.suite.tags is not None and bool(self.suite.tags.bundle)
        frame = bundles[b].name if named and b < len(bundles) else "camera"
        _, pose_topic, det_topic = self.suite.camera_topics(c if c < len(self.suite.cameras) else 0)
        ids = sorted(bundles[b].layout) if b < len(bundles) else [0]
        msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=_header(stamp_ns, frame), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov.reshape(36)))
        self.recorder.write(pose_topic, "geometry_msgs/msg/PoseWithCovarianceStamped", msg, stamp_ns)
        Det = T["apriltag_ros/msg/AprilTagDetection"]
        empty = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=_header(stamp_ns, "camera"), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)))
        dets = [Det(id=np.array([ids[k % len(ids)]], dtype=np.int32), size=np.array([0.0]), pose=empty)
                for k in range(int(row[7]))]
        self.recorder.write(det_topic, "apriltag_ros/msg/AprilTagDetectionArray",
                            T["apriltag_ros/msg/AprilTagDetectionArray"](header=_header(stamp_ns, "camera"), detections=dets),
                            stamp_ns)

    def _record_odometry(self, t, x, P, topic: str = "/vanav/mekf/odometry") -> None:
        ns = self.t0_us * 1000 + int(round(t * 1e9))
        self.recorder.write_raw(topic, "nav_msgs/msg/Odometry", odometry_cdr(ns, "ned", "base_link_frd", x, P, self._odo),
                                ns)

    def _write_health(self) -> None:
        if self.t0_us is None:
            return
        T = self.recorder.T
        KV = T["diagnostic_msgs/msg/KeyValue"]
        status = []
        for k, s in self.health.sources.items():
            values = [KV(key=n, value=str(v)) for n, v in s.items()]
            status.append(T["diagnostic_msgs/msg/DiagnosticStatus"](level=1 if s["stale"] else 0, name=f"vanav/{k}",
                                                                     message="stale" if s["stale"] else "ok",
                                                                     hardware_id=k, values=values))
        if self.integrity_now is not None:  # ERROR while hpl95_m exceeds [integrity] limit_m (or is unknown)
            from vanav.io.bagwrite import integrity_status

            hpl, trust, alert = self.integrity_now
            status.append(integrity_status(T.__getitem__, "vanav/integrity", "mekf", hpl, trust,
                                           self.integrity_cfg.limit_m, alert))
        ns = self._last_imu[0] * 1000 if self._last_imu else self.t0_us * 1000
        msg = T["diagnostic_msgs/msg/DiagnosticArray"](header=_header(ns, ""), status=status)
        self.recorder.write("/vanav/health", "diagnostic_msgs/msg/DiagnosticArray", msg, ns)

    def trajectory(self):
        """The live MEKF's final estimate of every sample, as a :class:`~vanav.trajectory.Trajectory`."""
        from vanav.trajectory import Trajectory

        if not self.final:
            raise InputError("vanav live: no trajectory kept (keep_trajectory=True), or the filter never started "
                             "(no initial state: [initial_state] or a tag pose)")
        t = np.array([f[0] for f in self.final])
        x = np.array([f[1] for f in self.final])
        C = np.array(self._final_cov)
        sig = np.column_stack([np.sqrt(C[:, [0, 1, 2], [0, 1, 2]]), np.full((len(t), 3), np.nan),
                               np.sqrt(C[:, [3, 4, 5], [3, 4, 5]])])
        return Trajectory(t, x, sig, np.full(len(t), "live").astype(str), "mekf", C,
                          (self.t0_us or 0) * 1000)


def _row_bundle(row) -> int:
    """The bundle number of a live bundle-pose row (:func:`vanav.models.tags.fixed_rows` after ``t``)."""
    return int(row[29]) if len(row) >= 31 else 0


def _row_camera(row) -> int:
    """The camera number of a live bundle-pose row."""
    return int(row[30]) if len(row) >= 31 else 0
