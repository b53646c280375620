"""``vanav live``: wire the sources, the runtime and the sinks; run until a signal, the end of a
replay or ``--duration``; close the recording; report the health."""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from vanav.errors import InputError
from vanav.live.a50 import A50_PORT, A50Client
from vanav.live.mav import MavlinkImu, OdometrySender
from vanav.live.runtime import LiveRuntime

__all__ = ["LiveOptions", "run_live", "parse_source"]


@dataclass
class LiveOptions:
    suite: object = None  # a Suite
    imu: str | None = None  # mavlink:udpin:HOST:PORT
    dvl: str | None = None  # a50:HOST[:PORT]
    record: str | None = None
    mavlink_out: str | None = None
    duration: float | None = None
    replay: object = None  # a Dataset to play through simulated devices
    speed: float = 1.0
    status: bool = True
    foxglove: str | None = None  # HOST:PORT of the live view
    camera: str | None = None  # a VideoCapture source or a folder frames are written into
    keep_trajectory: bool = False  # keep every sample's final estimate in memory (tests, comparisons)
    faults: dict | None = None  # replay: faults of the simulated devices (tests)
    backends: tuple = ("mekf",)  # ("mekf", "fixed-lag"): the fixed-lag smoother alongside, in its own process


def parse_source(text: str, kind: str) -> tuple:
    """``mavlink:udpin:HOST:PORT`` -> ("mavlink", "udpin:HOST:PORT"); ``a50:HOST[:PORT]`` -> ("a50", HOST, PORT)."""
    scheme, _, rest = text.partition(":")
    if kind == "imu":
        if scheme != "mavlink" or not rest.startswith(("udpin:", "udpout:", "tcp:")):
            raise InputError(f"--imu {text}: give mavlink:udpin:HOST:PORT (the autopilot's MAVLink stream)")
        return ("mavlink", rest)
    if scheme != "a50" or not rest:
        raise InputError(f"--dvl {text}: give a50:HOST[:PORT] (the A50's TCP JSON, port {A50_PORT} by default)")
    host, _, port = rest.partition(":")
    try:
        port = int(port) if port else A50_PORT
    except ValueError:
        raise InputError(f"--dvl {text}: the port is not a number") from None
    if not host or not 0 < port < 65536:
        raise InputError(f"--dvl {text}: give a50:HOST[:PORT] with a port from 1 to 65535")
    return ("a50", host, port)


def _replay_suite(ds):
    """A replayed mission starts where ``vanav run`` would: the suite's state, else the dataset's."""
    from vanav.geometry import quat_to_euler
    from vanav.measurements import initial_state, tag_model
    from vanav.models import ImuModel
    from vanav.suite import InitialStateConfig

    suite = ds.suite
    imu = ImuModel.from_config(suite.imu)
    f_b, _ = imu.to_body(ds.imu[["ax", "ay", "az"]], ds.imu[["wx", "wy", "wz"]])
    k0, x0, source = initial_state(ds, tag_model(ds), f_b)
    start_us = (ds.t0_ns + int(round(ds.imu.t[k0] * 1e9))) // 1000
    if source == "initial_state":
        return suite, source, start_us
    if source != "truth":
        return suite, source, None
    init = dataclasses.replace(suite.initial_state or InitialStateConfig(), p_n_m=tuple(map(float, x0[0:3])),
                               v_n_m_s=tuple(map(float, x0[3:6])),
                               rpy_deg=tuple(float(v) for v in np.degrees(quat_to_euler(x0[9:13]))),
                               b_acc=(0.0, 0.0, 0.0), b_gyro=(0.0, 0.0, 0.0))
    return suite.replace(initial_state=init), "truth", start_us


def run_live(opts: LiveOptions, out=sys.stderr) -> LiveRuntime:
    """Run the live system; returns the runtime (its health, its final trajectory). SIGINT and
    SIGTERM stop it cleanly from its first line on: one during the start (workers loading) ends
    the run as soon as it is up, with the recording closed and the summary printed."""
    stop = threading.Event()
    held: dict = {}
    old = {}

    def on_signal(signum, frame):
        stop.set()
        if "rt" in held:
            held["rt"].stop()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
    try:
        return _run_live(opts, out, stop, held)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _run_live(opts: LiveOptions, out, stop: threading.Event, held: dict) -> LiveRuntime:
    from vanav.live.devices import ReplayDevices, free_udp_port

    suite = opts.suite
    if "fixed-lag" in opts.backends:  # its [graph] settings checked before any work
        from vanav.graph import GraphConfig

        GraphConfig.from_suite(suite)
    devices = None
    start_us = None
    if opts.replay is not None:
        suite, source, start_us = _replay_suite(opts.replay)
        port = free_udp_port()
        opts = dataclasses.replace(opts, imu=f"mavlink:udpin:127.0.0.1:{port}")
        print(f"vanav live: replaying {opts.replay.name} ({opts.replay.duration:.0f} s) at {opts.speed:g}x through "
              f"simulated devices on 127.0.0.1 (IMU: MAVLink HIGHRES_IMU to UDP {port}; DVL: A50 TCP JSON), "
              f"starting from {source}", file=out)
    elif suite.initial_state is not None and suite.initial_state.has_state and suite.initial_state.t_s is not None:
        print("vanav live: [initial_state] t_s is ignored on a live clock: the state is taken at the first IMU sample",
              file=out)
    if opts.imu is None:
        raise InputError("vanav live: give --imu mavlink:udpin:HOST:PORT (or --replay DATASET)")
    sink = OdometrySender(opts.mavlink_out) if opts.mavlink_out else None
    status = (lambda line: print(line, file=out, flush=True)) if opts.status else None
    view = None
    if opts.foxglove:
        from vanav.live.view import LiveView
        from vanav.models import TagSite

        host, _, port = opts.foxglove.rpartition(":")
        try:
            port = int(port)
        except ValueError:
            raise InputError(f"--foxglove {opts.foxglove}: give HOST:PORT (e.g. 127.0.0.1:8765)") from None
        view = LiveView(host or "127.0.0.1", port, tags=TagSite.from_config(suite.tags, suite.camera)
                        if suite.tags else None)
        print(f"vanav live: live view at {view.address} (open it in Foxglove: Open connection -> Foxglove WebSocket)",
              file=out)
    rt = LiveRuntime(suite, sink=sink, record=opts.record, status=status,
                     speed=opts.speed if opts.replay is not None else 1.0, view=view, start_us=start_us,
                     keep_trajectory=opts.keep_trajectory, alongside="fixed-lag" in opts.backends)
    held["rt"] = rt
    if stop.is_set():  # a signal while it was made
        rt.stop()
    if rt.alongside is not None:  # loaded before the first sample, so that it does not start behind
        if not rt.alongside.wait_ready(abort=stop.is_set):
            if not stop.is_set():
                print(f"vanav live: the fixed-lag smoother did not start ({rt.alongside.error or 'no answer'}); "
                      "the MEKF runs alone", file=out)
            rt.alongside.stop(timeout=1.0)
            rt.alongside = None
        elif opts.status:
            print("vanav live: the fixed-lag smoother runs alongside (its own process)", file=out)
    _, url = parse_source(opts.imu, "imu")
    imu = MavlinkImu(url, rt.imu)
    dvl = None
    if opts.replay is not None:
        devices = ReplayDevices(opts.replay, int(url.rsplit(":", 1)[1]), opts.speed, faults=opts.faults,
                                on_pose=lambda row, arr, t0=opts.replay.t0_ns: rt.pose(t0 + int(round(row[0] * 1e9)), row[1:], arr))
        rt.progress = (devices.progress, opts.replay.t0_ns)  # the devices never run ahead of the runtime
        if devices.a50 is not None:
            dvl = A50Client("127.0.0.1", devices.a50_port, rt.dvl)
    elif opts.dvl:
        _, host, port = parse_source(opts.dvl, "dvl")
        dvl = A50Client(host, port, rt.dvl)
    camera = None
    if opts.camera and opts.replay is None:
        from vanav.live.camera import CameraWorker

        if suite.camera is None or suite.tags is None:
            raise InputError("--camera: the suite needs [camera] (intrinsics) and [tags] (the bundle)")
        camera = CameraWorker(opts.camera, suite, rt.pose)
    try:
        imu.start()
        rt.expect("imu")
        if dvl is not None:
            dvl.start()
            rt.expect("dvl")
        if camera is not None:
            camera.start()
        if devices is not None:
            devices.start()

        def finished():
            if devices is not None and devices.finished():
                if not hasattr(finished, "at"):
                    finished.at = time.monotonic()
                return time.monotonic() - finished.at > 0.5  # the last datagrams in flight
            return False

        if opts.duration is not None:
            timer = threading.Timer(opts.duration, rt.stop)
            timer.daemon = True
            timer.start()
        rt.run(until=finished)
    finally:
        if devices is not None:
            devices.stop()
        imu.stop()
        if dvl is not None:
            dvl.stop()
        if camera is not None:
            camera.stop()
        path = rt.close()
        if sink is not None:
            sink.close()
        if view is not None:
            view.close()
    counts = [f"IMU {imu.counts['samples']} samples ({imu.counts['bad']} garbage, {imu.counts['other']} other, "
              f"{imu.counts['nonfinite']} non-finite, {rt.health.sources['imu']['rejected']} out of order or range, "
              f"{rt.gaps} gaps restarted after)"]
    if dvl is not None:
        c = dvl.counts
        counts.append(f"DVL {c.reports} reports ({c.malformed} malformed, {c.nonfinite} non-finite, {c.unknown_fields} "
                      f"unknown fields, {c.drops} drops, {c.connects} connections)")
    if camera is not None:
        counts.append(f"camera {camera.counts['frames']} frames, {camera.counts['poses']} bundle poses"
                      + (f" ({camera.error})" if camera.error else ""))
    rt.source_counts = {"imu": dict(imu.counts), "dvl": dataclasses.asdict(dvl.counts) if dvl else {},
                        "camera": dict(camera.counts) if camera else {}}
    print("vanav live: " + "; ".join(counts), file=out)
    print("vanav live: health: " + rt.health.summary(), file=out)
    if devices is not None and opts.replay is not None:
        played = rt.progress[0].value - float(opts.replay.imu.t[0])  # the mission time played (--duration may end it early)
        wall = played / opts.speed + devices.waited_s
        rt.replay_speed = played / wall if wall > 0 else float("nan")
        if played > 0 and devices.waited_s > 0.05 * played / opts.speed:
            print(f"vanav live: replayed at {rt.replay_speed:.1f}x of the {opts.speed:g}x asked: the devices waited "
                  f"{devices.waited_s:.1f} s for the estimator (they never lead it by more than 1 s of mission)", file=out)
    if rt.rt is not None:
        print(f"vanav live: {rt.n_final} estimates; late aids applied by rollback {rt.rt.rolled_back}, dropped "
              f"{rt.rt.dropped_late}; ODOMETRY sent {sink.sent if sink else 0}", file=out)
    if rt.alongside is not None:
        print("vanav live: " + rt.alongside.summary(), file=out)
    if path is not None:
        if rt.t0_us is None:
            print(f"vanav live: wrote {path}, which holds no IMU sample (none arrived): nothing to replay", file=out)
        else:
            print(f"vanav live: wrote {path} (vanav run {path} replays it)", file=out)
    if rt.sink_errors:
        print(f"vanav live: {rt.sink_errors} estimates not sent as ODOMETRY (not representable in its float32 fields)",
              file=out)
    return rt
