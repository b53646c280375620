"""vanav live on this machine: the loop's cost per IMU sample, the latency from an IMU sample's
arrival to its ODOMETRY leaving while the camera worker detects full-size frames, CPU shares,
and a long replay's memory.

1. Cost per IMU sample of the live loop (no network; the same samples): ``Mekf.step`` alone (the
   baseline), ``RealtimeMekf.add_imu`` (snapshots for rollback), the runtime without and with the
   MCAP recording -- medians of several runs, as ratios to the baseline.
2. ``vanav live`` on ``--seconds`` of ``exp2`` at real time, its IMU (MAVLink) and DVL (A50 TCP)
   played by simulated devices in a process of their own that also receives the ODOMETRY at 250 Hz
   (``[live] output_rate_hz`` = 250, so every sample is measured), while the camera worker detects
   2208x1242 frames written into its folder at 15 Hz: latency p50 / p99, the camera's frame read ->
   pose handed over, and each process's CPU share.
3. A replay at ``--speed`` for ``--long`` mission seconds of ``--long-scenario`` (``station-2h``:
   two hours): resident memory at start, a tenth in and at the end, the speed actually played
   (the devices wait rather than outrun the estimator), the recording's message counts, late and
   dropped aids, the recorded estimate's error against the truth.

    python benchmarks/bench_live.py [--seconds 30] [--speed 4] [--long 600] [--long-scenario station-2h]
        [--parts cost,latency,long]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import statistics
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

import vanav


def rss_mb(pid: int | None = None) -> float:
    with open(f"/proc/{pid or os.getpid()}/status") as fh:
        for ln in fh:
            if ln.startswith("VmRSS:"):
                return int(ln.split()[1]) / 1024.0
    return float("nan")


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def loop_cost(ds, repeat: int = 5) -> dict:
    from vanav.filters import Mekf, RealtimeMekf
    from vanav.live.app import _replay_suite
    from vanav.live.runtime import LiveRuntime
    from vanav.models import ImuModel

    suite, _, _ = _replay_suite(ds)
    imu = ds.imu.data[:3000]
    model = ImuModel.from_config(suite.imu)
    f_b, w_b = model.to_body(imu[:, 1:4], imu[:, 4:7])
    x0 = suite.initial_state.vector()

    def mekf():
        m = Mekf.from_suite(suite, x0, t0=imu[0, 0])
        for k in range(len(imu) - 1):
            m.step(f_b[k], w_b[k], imu[k + 1, 0] - imu[k, 0])

    def realtime():
        rt = RealtimeMekf(Mekf.from_suite(suite, x0, t0=imu[0, 0]), stack_gravity=True)
        for k in range(len(imu)):
            rt.add_imu(imu[k, 0], f_b[k], w_b[k])

    def runtime(record):
        def go():
            path = None
            if record:
                path = Path(tempfile.mkdtemp()) / "r.mcap"
            rt = LiveRuntime(suite, record=path)
            for row in imu:
                rt._on_imu(ds.t0_ns // 1000 + int(round(row[0] * 1e6)), row[1:4], row[4:7], time.monotonic())
            rt.close()
            if path is not None:
                shutil.rmtree(path.parent, ignore_errors=True)
        return go

    out = {}
    for name, fn in (("Mekf.step (baseline)", mekf), ("RealtimeMekf.add_imu", realtime),
                     ("live loop", runtime(False)), ("live loop + MCAP recording", runtime(True))):
        fn()  # compiled kernels loaded, caches warm
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        out[name] = statistics.median(times) / len(imu) * 1e6
    return out


def _devices(folder: str, imu_port: int, odo_port: int, speed: float, out) -> None:
    """A process of its own playing the sensors (IMU over MAVLink, A50 over TCP) and listening to
    ODOMETRY, as the boat's hardware and autopilot would: nothing of it competes for the live
    process's interpreter."""
    warnings.simplefilter("ignore")
    from vanav.live.a50 import SimulatedA50
    from vanav.live.devices import ReplayClock
    from vanav.live.mav import OdometryListener, SimulatedImu

    ds = vanav.load(folder)
    listener = OdometryListener(odo_port).start()
    clock = ReplayClock(float(ds.imu.t[0]), speed, lead_s=2.0)
    d = ds.dvl
    a50 = SimulatedA50(np.column_stack([d.t, d[["vx", "vy", "vz"]], d["valid"], d["altitude"]]), ds.t0_ns, clock).start()
    out.put(a50.port)
    imu = SimulatedImu(ds.imu.data, ds.t0_ns, clock, imu_port).start()
    imu.done.wait()
    time.sleep(0.5)
    out.put(len(listener.messages))
    for dev in (imu, a50, listener):
        dev.stop()


def wake_floor(seconds: float) -> dict:
    """The baseline: one 245-byte datagram (an ``ODOMETRY``'s size) sent by a thread woken every 4 ms,
    timed from the wake to the send's return -- what this machine charges any process for the least
    a sample's estimate needs, under the same load as the live run."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    data = bytes(245)
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(0.004)
        t0 = time.perf_counter()
        sock.sendto(data, ("127.0.0.1", 9))
        out.append(time.perf_counter() - t0)
    sock.close()
    us = np.asarray(out) * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}


def latency_under_camera_load(seconds: float) -> dict:
    import multiprocessing as mp

    from vanav.live.app import LiveOptions, _replay_suite, run_live
    from vanav.live.camera import CameraWorker
    from vanav.live.devices import free_udp_port
    from vanav.sim.render import render_mission

    tmp = Path(tempfile.mkdtemp())
    ds = vanav.simulate("exp2", seed=0).between(40.0, 40.0 + seconds)
    suite, _, _ = _replay_suite(ds)
    suite = suite.replace(extra=dict(suite.extra, live={"output_rate_hz": 250.0}))
    ds = dataclasses.replace(ds, suite=suite)
    ds.save(tmp / "m")
    render_mission("exp2", ds.suite, tmp / "src", 60.0, 61.0, seed=0)  # 15 full-size frames, written in a loop
    frames = sorted((tmp / "src").glob("*.png"))
    watch = tmp / "watch"
    watch.mkdir()
    applied = []
    camera = CameraWorker(str(watch), ds.suite, lambda s, r, a: applied.append(time.monotonic() - a)).start()
    stop = threading.Event()

    def writer():
        k = 0
        while not stop.is_set():
            shutil.copy(frames[k % len(frames)], watch / f"f_{k:06d}.png")
            k += 1
            stop.wait(1.0 / 15.0)

    time.sleep(3.0)  # the worker process is up
    th = threading.Thread(target=writer, daemon=True)
    th.start()
    floor = wake_floor(5.0)  # the machine's own cost of the least a sample's ODOMETRY needs, in the same minutes
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    imu_port, odo_port = free_udp_port(), free_udp_port()
    dev = ctx.Process(target=_devices, args=(str(tmp / "m"), imu_port, odo_port, 1.0, q), daemon=True)
    dev.start()
    a50_port = q.get(timeout=60)
    c0 = {"main": cpu_s(os.getpid()), "camera": cpu_s(camera.proc.pid), "devices": cpu_s(dev.pid)}
    w0 = time.monotonic()
    rt = run_live(LiveOptions(suite=ds.suite, imu=f"mavlink:udpin:127.0.0.1:{imu_port}", dvl=f"a50:127.0.0.1:{a50_port}",
                              mavlink_out=f"udpout:127.0.0.1:{odo_port}", duration=seconds + 2.0, status=False,
                              keep_trajectory=True))
    wall = time.monotonic() - w0
    c1 = {"main": cpu_s(os.getpid()), "camera": cpu_s(camera.proc.pid), "devices": cpu_s(dev.pid)}
    received = q.get(timeout=30)
    dev.join(timeout=10)
    stop.set()
    th.join()
    camera.stop()
    shutil.rmtree(tmp, ignore_errors=True)
    lat = np.asarray(rt.health.latency_us[250:])  # after the first second
    return {"p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99)), "n": int(lat.size),
            "camera_frames": camera.counts["frames"], "camera_read_to_applied_ms_p95":
                float(np.percentile(np.asarray(applied) * 1e3, 95)) if applied else float("nan"),
            "cpu": {k: (c1[k] - c0[k]) / wall for k in c0}, "odometry": received, "floor": floor}


def long_replay(speed: float, seconds: float, scenario: str = "exp2") -> dict:
    """A replay recorded to MCAP, nothing kept in memory: RSS at start and end (sampled every
    second while it runs); the accuracy from the recorded estimate (``/vanav/mekf/odometry`` at the
    output rate) against the truth; the recording's message counts against what was sent."""
    from rosbags.highlevel import AnyReader

    from vanav.io.bagread import read_poses
    from vanav.live.app import LiveOptions, run_live

    ds = vanav.simulate(scenario, seed=0)
    if seconds < ds.duration:
        ds = ds.between(0.0, seconds)
    tmp = Path(tempfile.mkdtemp())
    r0 = rss_mb()
    trace = []
    done = threading.Event()

    def sample():
        while not done.wait(1.0):
            trace.append(rss_mb())

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    w0 = time.monotonic()
    rt = run_live(LiveOptions(suite=ds.suite, replay=ds, speed=speed, status=False, record=str(tmp / "r.mcap")))
    wall = time.monotonic() - w0
    done.set()
    r1 = rss_mb()
    est = read_poses(tmp / "r.mcap", "/vanav/mekf/odometry")
    with AnyReader([tmp / "r.mcap"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    t = est.t - ds.t0_ns * 1e-9
    truth = ds.truth
    err = np.hypot(est["n"] - np.interp(t, truth.t, truth["n"]), est["e"] - np.interp(t, truth.t, truth["e"]))
    shutil.rmtree(tmp, ignore_errors=True)
    n = len(trace)
    return {"rss_start_mb": r0, "rss_end_mb": r1, "rss_10pct_mb": trace[n // 10] if n else r0,
            "rss_max_mb": max(trace, default=r1), "late_dropped": rt.rt.dropped_late, "rolled_back": rt.rt.rolled_back,
            "max_error_m": float(err.max()), "p95_error_m": float(np.percentile(err, 95)), "samples": rt.n_final,
            "imu_sent": len(ds.imu), "imu_recorded": counts.get(ds.suite.topics.imu, 0),
            "dvl_sent": len(ds.dvl), "dvl_recorded": counts.get(ds.suite.topics.dvl, 0),
            "speed": rt.replay_speed or speed, "wall_s": wall, "mission_s": ds.duration}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--speed", type=float, default=4.0)
    ap.add_argument("--long", type=float, default=150.0, help="mission seconds of the long replay")
    ap.add_argument("--long-scenario", default="exp2", help="its scenario (station-2h: two hours)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--parts", default="cost,latency,long", help="which of cost, latency, long to run")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    warnings.simplefilter("ignore")
    if "cost" in parts:
        ds = vanav.simulate("exp2", seed=0)
        cost = loop_cost(ds, args.repeat)
        base = cost["Mekf.step (baseline)"]
        print(f"cost per IMU sample (median of {args.repeat} runs of 3000 samples):")
        for k, v in cost.items():
            print(f"  {k:28s} {v:7.1f} us  ({v / base:.2f}x the baseline)")
    if "latency" in parts:
        latency_part(args.seconds)
    if "long" in parts:
        long_part(args.speed, args.long, args.long_scenario)


def latency_part(seconds: float) -> None:
    lat = latency_under_camera_load(seconds)
    print(f"latency IMU sample in -> ODOMETRY out, {lat['n']} samples at 250 Hz over {seconds:g} s, "
          f"camera worker on {lat['camera_frames']} 2208x1242 frames at 15 Hz:")
    print(f"  p50 {lat['p50_us']:.0f} us, p99 {lat['p99_us']:.0f} us; camera frame read -> pose handed over p95 "
          f"{lat['camera_read_to_applied_ms_p95']:.0f} ms; CPU (of one core): live process {100 * lat['cpu']['main']:.0f} %, "
          f"camera worker {100 * lat['cpu']['camera']:.0f} %, simulated devices {100 * lat['cpu']['devices']:.0f} %; "
          f"ODOMETRY received {lat['odometry']}")
    fl = lat["floor"]
    print(f"  baseline, a bare 245-byte datagram sent on waking every 4 ms (same load): p50 {fl['p50_us']:.0f} us, "
          f"p99 {fl['p99_us']:.0f} us; latency / baseline: p50 {lat['p50_us'] / fl['p50_us']:.1f}x, "
          f"p99 {lat['p99_us'] / fl['p99_us']:.1f}x")


def long_part(speed: float, seconds: float, scenario: str = "exp2") -> None:
    lr = long_replay(speed, seconds, scenario)
    print(f"replay of {lr['mission_s']:g} s of {scenario} at {speed:g}x asked, {lr['speed']:.1f}x played "
          f"({lr['wall_s']:.0f} s wall): RSS {lr['rss_start_mb']:.0f} MB at start, {lr['rss_10pct_mb']:.0f} MB a tenth in, "
          f"{lr['rss_end_mb']:.0f} MB at the end (max {lr['rss_max_mb']:.0f}); {lr['samples']} estimates of "
          f"{lr['imu_sent']} IMU samples; recorded {lr['imu_recorded']} of {lr['imu_sent']} IMU, {lr['dvl_recorded']} of "
          f"{lr['dvl_sent']} DVL; late aids dropped {lr['late_dropped']} (rolled back {lr['rolled_back']}); "
          f"horizontal error p95 {lr['p95_error_m']:.3f} m, max {lr['max_error_m']:.3f} m")


if __name__ == "__main__":
    main()
